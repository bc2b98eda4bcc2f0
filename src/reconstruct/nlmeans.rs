//! NL-means refinement of the depth map (the paper's [30], Buades et al.): each pixel becomes
//! the weighted mean of pixels in a search window whose surrounding patches of the map look
//! alike, which removes isolated block-matching errors while keeping depth edges.

use rayon::prelude::*;
use serde::Serialize;

/// Parameters of the NL-means filter.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NlMeansParams {
    /// Patch radius (patch = 2r+1 square).
    pub patch_radius: usize,
    /// Search window radius.
    pub search_radius: usize,
    /// Filtering strength h as a multiple of the estimated noise σ of the map.
    pub h_factor: f32,
}

impl Default for NlMeansParams {
    fn default() -> Self {
        NlMeansParams {
            patch_radius: 1,
            search_radius: 4,
            h_factor: 1.5,
        }
    }
}

/// Robust noise σ of a map from the median absolute horizontal difference (σ ≈ 1.4826·MAD/√2).
pub fn noise_sigma(map: &[f32], w: usize) -> f32 {
    let d: Vec<f32> = map
        .par_chunks(w)
        .flat_map_iter(|r| {
            r.windows(2)
                .map(|p| (p[1] - p[0]).abs())
                .filter(|v| v.is_finite())
        })
        .collect();
    super::direct::median(&d) * 1.4826 / std::f32::consts::SQRT_2
}

/// Filter `map` (w×h). Non-finite values pass through and are never used as neighbours.
pub fn denoise(map: &[f32], w: usize, h: usize, p: &NlMeansParams) -> Vec<f32> {
    let sigma = noise_sigma(map, w);
    if sigma.is_nan()
        || sigma <= 0.0
        || p.h_factor.is_nan()
        || p.h_factor <= 0.0
        || w == 0
        || h == 0
    {
        return map.to_vec();
    }
    let hh = (p.h_factor * sigma).powi(2).max(1e-20);
    let r = p.patch_radius as isize;
    let sr = p.search_radius as isize;
    let npatch = ((2 * r + 1) * (2 * r + 1)) as f32;
    let at = |x: isize, y: isize| -> f32 {
        let v =
            map[(y.clamp(0, h as isize - 1) as usize) * w + x.clamp(0, w as isize - 1) as usize];
        if v.is_finite() {
            v
        } else {
            0.0
        }
    };
    let mut out = vec![0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let y = y as isize;
        for (x, o) in row.iter_mut().enumerate() {
            let x = x as isize;
            let c = map[y as usize * w + x as usize];
            if !c.is_finite() {
                *o = c;
                continue;
            }
            let (mut num, mut den) = (0f32, 0f32);
            for dy in -sr..=sr {
                for dx in -sr..=sr {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                        continue;
                    }
                    let v = map[ny as usize * w + nx as usize];
                    if !v.is_finite() {
                        continue;
                    }
                    let mut dist = 0f32;
                    for py in -r..=r {
                        for px in -r..=r {
                            let d = at(x + px, y + py) - at(nx + px, ny + py);
                            dist += d * d;
                        }
                    }
                    let wgt = (-(dist / npatch - 2.0 * sigma * sigma).max(0.0) / hh).exp();
                    num += wgt * v;
                    den += wgt;
                }
            }
            *o = if den > 0.0 { num / den } else { c };
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn removes_noise_keeps_a_step() {
        let (w, h) = (32, 24);
        let truth: Vec<f32> = (0..w * h)
            .map(|i| if i % w < 16 { 1.0 } else { 2.0 })
            .collect();
        let noisy: Vec<f32> = truth
            .iter()
            .enumerate()
            .map(|(i, t)| {
                t + 0.05 * (((i as u64).wrapping_mul(2654435761) % 1000) as f32 / 500.0 - 1.0)
            })
            .collect();
        let out = denoise(&noisy, w, h, &NlMeansParams::default());
        let err = |a: &[f32]| {
            a.iter()
                .zip(&truth)
                .map(|(p, q)| (p - q).abs())
                .sum::<f32>()
        };
        assert!(
            err(&out) < 0.6 * err(&noisy),
            "{} vs {}",
            err(&out),
            err(&noisy)
        );
        assert!((out[10 * w + 15] - 1.0).abs() < 0.1 && (out[10 * w + 16] - 2.0).abs() < 0.1);
    }
}

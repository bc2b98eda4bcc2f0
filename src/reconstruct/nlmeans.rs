//! NL-means refinement of the depth map (the paper's [30], Buades et al.): each pixel becomes
//! the weighted mean of pixels in a search window whose surrounding patches of the map look
//! alike, which removes isolated block-matching errors while keeping depth edges.

use rayon::prelude::*;
use serde::Serialize;

/// Parameters of the NL-means filter.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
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
///
/// Offset-major: for each search offset the squared difference of the map and its shifted
/// copy is box-summed into every pixel's patch distance at once (O(1) per pixel and offset
/// instead of O(patch)), in row bands run in parallel. Same result as the textbook loop
/// (patches clamp at the border, non-finite samples count as 0 in patch distances).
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
    let r = p.patch_radius;
    let sr = p.search_radius as isize;
    let npatch = ((2 * r + 1) * (2 * r + 1)) as f32;
    let bias = 2.0 * sigma * sigma;
    // Edge-replicated copy, non-finite → 0, with a margin covering patch + search reach.
    let m = r + p.search_radius;
    let (pw, ph) = (w + 2 * m, h + 2 * m);
    let mut padded = vec![0f32; pw * ph];
    padded.par_chunks_mut(pw).enumerate().for_each(|(py, row)| {
        let y = (py as isize - m as isize).clamp(0, h as isize - 1) as usize;
        for (px, o) in row.iter_mut().enumerate() {
            let x = (px as isize - m as isize).clamp(0, w as isize - 1) as usize;
            let v = map[y * w + x];
            *o = if v.is_finite() { v } else { 0.0 };
        }
    });
    const BAND: usize = 16;
    let mut out = vec![0f32; w * h];
    out.par_chunks_mut(BAND * w)
        .enumerate()
        .for_each(|(band, out_rows)| {
            let y0 = band * BAND;
            let rows = out_rows.len() / w;
            let ext = rows + 2 * r;
            let mut num = vec![0f32; rows * w];
            let mut den = vec![0f32; rows * w];
            let mut hs = vec![0f32; ext * w];
            let mut sq = vec![0f32; w + 2 * r];
            for dy in -sr..=sr {
                for dx in -sr..=sr {
                    // Horizontal patch sums of (P(u) − P(u + d))² for the band's rows ± r.
                    for e in 0..ext {
                        let py = y0 + e + m - r; // padded row of map row y0 + e − r
                        let qy = (py as isize + dy) as usize;
                        let a = &padded[py * pw + m - r..py * pw + m + w + r];
                        let qx = (m as isize - r as isize + dx) as usize;
                        let b = &padded[qy * pw + qx..qy * pw + qx + w + 2 * r];
                        for ((s, &a), &b) in sq.iter_mut().zip(a).zip(b) {
                            let d = a - b;
                            *s = d * d;
                        }
                        // Running sum in f64: an f32 one keeps the rounding of every large
                        // term it passes (depth steps, holes) in the small sums after it.
                        let row = &mut hs[e * w..(e + 1) * w];
                        let mut acc: f64 = sq[..2 * r].iter().map(|&v| v as f64).sum();
                        for (x, o) in row.iter_mut().enumerate() {
                            acc += sq[x + 2 * r] as f64;
                            *o = acc as f32;
                            acc -= sq[x] as f64;
                        }
                    }
                    for yy in 0..rows {
                        let y = y0 + yy;
                        let ny = y as isize + dy;
                        if ny < 0 || ny >= h as isize {
                            continue;
                        }
                        let nrow = &map[ny as usize * w..(ny as usize + 1) * w];
                        let (n_out, d_out) = (
                            &mut num[yy * w..(yy + 1) * w],
                            &mut den[yy * w..(yy + 1) * w],
                        );
                        let x_lo = (-dx).max(0) as usize;
                        let x_hi = (w as isize - dx.max(0)).max(0) as usize;
                        for x in x_lo..x_hi.max(x_lo) {
                            let v = nrow[(x as isize + dx) as usize];
                            if !v.is_finite() {
                                continue;
                            }
                            let mut dist = 0f32;
                            for e in yy..=yy + 2 * r {
                                dist += hs[e * w + x];
                            }
                            let wgt = (-(dist / npatch - bias).max(0.0) / hh).exp();
                            n_out[x] += wgt * v;
                            d_out[x] += wgt;
                        }
                    }
                }
            }
            for (i, o) in out_rows.iter_mut().enumerate() {
                let c = map[y0 * w + i];
                *o = if !c.is_finite() {
                    c
                } else if den[i] > 0.0 {
                    num[i] / den[i]
                } else {
                    c
                };
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The textbook loop, the reference for [`denoise`].
    fn denoise_reference(map: &[f32], w: usize, h: usize, p: &NlMeansParams) -> Vec<f32> {
        let sigma = noise_sigma(map, w);
        let hh = (p.h_factor * sigma).powi(2).max(1e-20);
        let r = p.patch_radius as isize;
        let sr = p.search_radius as isize;
        let npatch = ((2 * r + 1) * (2 * r + 1)) as f32;
        let at = |x: isize, y: isize| -> f32 {
            let v = map
                [(y.clamp(0, h as isize - 1) as usize) * w + x.clamp(0, w as isize - 1) as usize];
            if v.is_finite() {
                v
            } else {
                0.0
            }
        };
        let mut out = vec![0f32; w * h];
        for y in 0..h as isize {
            for x in 0..w as isize {
                let c = map[y as usize * w + x as usize];
                if !c.is_finite() {
                    out[y as usize * w + x as usize] = c;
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
                out[y as usize * w + x as usize] = if den > 0.0 { num / den } else { c };
            }
        }
        out
    }

    #[test]
    fn offset_major_equals_the_textbook_loop() {
        let (w, h) = (37, 29);
        let mut s = 12345u64;
        let mut map: Vec<f32> = (0..w * h)
            .map(|i| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (i % w) as f32 * 0.01 + ((s >> 40) as f32 / (1u64 << 24) as f32) * 0.05
            })
            .collect();
        map[5 * w + 7] = f32::NAN;
        map[w - 1] = f32::NAN;
        for p in [
            NlMeansParams::default(),
            NlMeansParams {
                patch_radius: 2,
                search_radius: 3,
                h_factor: 2.0,
            },
        ] {
            let fast = denoise(&map, w, h, &p);
            let slow = denoise_reference(&map, w, h, &p);
            for (i, (a, b)) in fast.iter().zip(&slow).enumerate() {
                assert!(
                    (a.is_nan() && b.is_nan()) || (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                    "{i}: {a} vs {b}"
                );
            }
        }
    }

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

//! Disparity from the reconstructed light field (eqs. 9–11).
//!
//! 1. Matching term E(dis): for each candidate slope κ (px per aperture, fine steps), the
//!    angular variance of the views re-aligned by κ (view o sampled at x − o·κ; each view
//!    weighted by its share of the aperture, so dim edge views count as little as their light),
//!    summed over a block (3×3 or 5×5). The views are compared after removing their local mean
//!    (see [`DisparityParams::highpass_radius`]; the paper does not say what is matched). The argmin, refined by a parabola, is the initial disparity.
//! 2. Confidence and label (eq. 10): a pixel *matches* when its cost minimum stands out
//!    (1 − min/mean > `match_ratio`); conf = fraction of matching pixels in its neighbourhood.
//!    Label = 0 (accurate) where conf ≥ τ1; otherwise 1 (smooth mismatch: low cost, i.e. weak
//!    texture) when E < τ2, −1 (occlusion: high cost) when E ≥ τ2.
//! 3. Minimise E + α·Label + β·TV (eqs. 9, 11) as a weighted TV-L2 problem by a primal–dual
//!    (Chambolle–Pock) solver: the data weight is the peak sharpness, scaled by α for labelled
//!    (mismatched) pixels, and the TV weight β is lowered across centre-view edges.

use rayon::prelude::*;
use serde::Serialize;

use super::direct::box_filter;
use super::views::LightField;

/// Parameters of the disparity stage.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DisparityParams {
    /// Block radius of the matching term (1 → 3×3, 2 → 5×5).
    pub block_radius: usize,
    /// Views are matched after removing their local mean over (2r+1)² px (0 = raw views). A
    /// light field reconstructed from a focus stack is exact where a frame is in focus but
    /// spreads each frame's out-of-focus light (smooth, low-frequency) with that frame's
    /// parallax, which pulls a raw match toward the middle of the stack's slopes; the texture
    /// (high frequencies) carries the scene's own parallax.
    pub highpass_radius: usize,
    /// Candidate step: largest view shift change between candidates (px).
    pub step_px: f32,
    pub match_ratio: f32,
    /// τ1 on the neighbourhood confidence.
    pub tau1: f32,
    /// τ2 as a multiple of the median matching cost.
    pub tau2_factor: f32,
    /// α: data weight kept on labelled (mismatched) pixels.
    pub alpha: f32,
    /// β: TV weight (in units of the candidate range).
    pub beta: f32,
    pub tv_iterations: usize,
}

impl Default for DisparityParams {
    fn default() -> Self {
        DisparityParams {
            block_radius: 2,
            highpass_radius: 8,
            step_px: 0.25,
            match_ratio: 0.5,
            tau1: 0.5,
            tau2_factor: 2.0,
            alpha: 0.1,
            beta: 0.01,
            tv_iterations: 150,
        }
    }
}

/// Result: slope per pixel (px per aperture), confidence in [0, 1], and a log.
pub struct Disparity {
    pub slope: Vec<f32>,
    pub initial_slope: Vec<f32>,
    pub confidence: Vec<f32>,
    pub label: Vec<i8>,
    pub log: serde_json::Value,
}

/// Estimate the slope map of `lf` between `kmin` and `kmax`.
pub fn estimate(lf: &LightField, kmin: f32, kmax: f32, p: &DisparityParams) -> Disparity {
    let (w, h) = (lf.width, lf.height);
    let a = lf.views_per_side;
    let omax = lf
        .offsets
        .iter()
        .fold(0f32, |m, o| m.max(o.abs()))
        .max(1e-6);
    let span = (kmax - kmin).max(1e-3);
    let (k0, k1) = (kmin - 0.05 * span, kmax + 0.05 * span);
    let nc = (((k1 - k0) * omax / p.step_px).ceil() as usize + 1).clamp(8, 512);
    let cand: Vec<f32> = (0..nc)
        .map(|j| k0 + (k1 - k0) * j as f32 / (nc - 1) as f32)
        .collect();
    let n = w * h;
    let hp_r = p.highpass_radius;
    let hp_views: Vec<Vec<f32>> = if hp_r > 0 {
        let k = ((2 * hp_r + 1) * (2 * hp_r + 1)) as f32;
        lf.views
            .iter()
            .map(|v| {
                let b = box_filter(v, w, h, hp_r);
                v.iter().zip(&b).map(|(a, b)| a - b / k).collect()
            })
            .collect()
    } else {
        Vec::new()
    };
    let views = if hp_r > 0 { &hp_views } else { &lf.views };
    let mut best = vec![f32::INFINITY; n];
    let mut best_j = vec![0u16; n];
    let mut prev = vec![f32::NAN; n];
    let mut next = vec![f32::NAN; n];
    let mut last = vec![f32::NAN; n];
    let mut sum = vec![0f32; n];
    for (j, &k) in cand.iter().enumerate() {
        // Integer and fractional shift of each view (constant over the image).
        let shifts: Vec<(isize, isize, f32, f32)> = (0..a * a)
            .map(|v| {
                let (oy, ox) = (lf.offsets[v / a], lf.offsets[v % a]);
                let (sx, sy) = (-ox * k, -oy * k);
                (
                    sx.floor() as isize,
                    sy.floor() as isize,
                    sx - sx.floor(),
                    sy - sy.floor(),
                )
            })
            .collect();
        let mut cost = vec![0f32; n];
        cost.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let mut s1 = vec![0f32; w];
            let mut s2 = vec![0f32; w];
            for (v, &(ix, iy, fx, fy)) in shifts.iter().enumerate() {
                let wv = lf.weights[v];
                if wv <= 0.0 {
                    continue;
                }
                let img = &views[v];
                let y0 = (y as isize + iy).clamp(0, h as isize - 1) as usize;
                let y1 = (y as isize + iy + 1).clamp(0, h as isize - 1) as usize;
                let (r0, r1) = (&img[y0 * w..(y0 + 1) * w], &img[y1 * w..(y1 + 1) * w]);
                let sample = |x: usize| {
                    let x0 = (x as isize + ix).clamp(0, w as isize - 1) as usize;
                    let x1 = (x as isize + ix + 1).clamp(0, w as isize - 1) as usize;
                    let t = r0[x0] + fx * (r0[x1] - r0[x0]);
                    let b = r1[x0] + fx * (r1[x1] - r1[x0]);
                    t + fy * (b - t)
                };
                // Interior [lo, hi): both taps inside the row, no clamping (vectorises).
                let lo = (-ix).clamp(0, w as isize) as usize;
                let hi = (w as isize - 1 - ix).clamp(lo as isize, w as isize) as usize;
                for x in (0..lo).chain(hi..w) {
                    let val = sample(x);
                    s1[x] += wv * val;
                    s2[x] += wv * val * val;
                }
                if hi > lo {
                    let (a, b) = ((lo as isize + ix) as usize, (hi as isize + ix) as usize);
                    let taps = r0[a..b]
                        .iter()
                        .zip(&r0[a + 1..b + 1])
                        .zip(r1[a..b].iter().zip(&r1[a + 1..b + 1]));
                    let acc = s1[lo..hi].iter_mut().zip(s2[lo..hi].iter_mut());
                    for ((m1, m2), ((&p00, &p01), (&p10, &p11))) in acc.zip(taps) {
                        let t = p00 + fx * (p01 - p00);
                        let bt = p10 + fx * (p11 - p10);
                        let val = t + fy * (bt - t);
                        *m1 += wv * val;
                        *m2 += wv * val * val;
                    }
                }
            }
            for x in 0..w {
                let m = s1[x];
                row[x] = (s2[x] - m * m).max(0.0);
            }
        });
        let block = box_filter(&cost, w, h, p.block_radius);
        // Streaming argmin over the candidates, row-parallel.
        best.par_chunks_mut(w)
            .zip(best_j.par_chunks_mut(w))
            .zip(prev.par_chunks_mut(w))
            .zip(next.par_chunks_mut(w))
            .zip(last.par_chunks_mut(w))
            .zip(sum.par_chunks_mut(w))
            .zip(block.par_chunks(w))
            .for_each(|((((((best, best_j), prev), next), last), sum), block)| {
                for i in 0..block.len() {
                    let c = block[i];
                    if j > 0 && best_j[i] as usize == j - 1 {
                        next[i] = c;
                    }
                    if c < best[i] {
                        best[i] = c;
                        best_j[i] = j as u16;
                        prev[i] = last[i];
                        next[i] = f32::NAN;
                    }
                    last[i] = c;
                    sum[i] += c;
                }
            });
    }
    let step = (k1 - k0) / (nc - 1) as f32;
    let mut initial = vec![0f32; n];
    let mut sharp = vec![0f32; n];
    initial
        .par_iter_mut()
        .zip(sharp.par_iter_mut())
        .enumerate()
        .for_each(|(i, (d, s))| {
            let j = best_j[i] as f32;
            let (c0, c1, c2) = (prev[i], best[i], next[i]);
            let mut off = 0.0;
            if c0.is_finite() && c2.is_finite() {
                let den = c0 - 2.0 * c1 + c2;
                if den > 0.0 {
                    off = (0.5 * (c0 - c2) / den).clamp(-0.5, 0.5);
                }
            }
            *d = k0 + (j + off) * step;
            let mean = sum[i] / nc as f32;
            *s = (1.0 - c1 / (mean + 1e-12)).clamp(0.0, 1.0);
        });
    // Label term (eq. 10).
    let matched: Vec<f32> = sharp
        .iter()
        .map(|&s| if s > p.match_ratio { 1.0 } else { 0.0 })
        .collect();
    let conf_n: Vec<f32> = box_filter(&matched, w, h, 2)
        .iter()
        .map(|v| v / 25.0)
        .collect();
    let tau2 = super::direct::median(&best) * p.tau2_factor;
    let label: Vec<i8> = (0..n)
        .map(|i| {
            if conf_n[i] >= p.tau1 {
                0
            } else if best[i] < tau2 {
                1
            } else {
                -1
            }
        })
        .collect();
    let lambda: Vec<f32> = (0..n)
        .map(|i| sharp[i] * if label[i] == 0 { 1.0 } else { p.alpha })
        .collect();
    // Edge weights from the centre view.
    let c = &lf.views[(a * a) / 2];
    let grad: Vec<f32> = (0..n)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let gx = if x + 1 < w { c[i + 1] - c[i] } else { 0.0 };
            let gy = if y + 1 < h { c[i + w] - c[i] } else { 0.0 };
            (gx * gx + gy * gy).sqrt()
        })
        .collect();
    let gs = super::direct::median(&grad).max(1e-4) * 4.0;
    let edge: Vec<f32> = grad.iter().map(|g| (-g / gs).exp()).collect();
    // TV in normalised units (candidate range = 1).
    let f: Vec<f32> = initial.iter().map(|d| (d - k0) / (k1 - k0)).collect();
    let u = tv_l2(&f, &lambda, &edge, w, h, p.beta, p.tv_iterations);
    let slope: Vec<f32> = u.iter().map(|v| k0 + v * (k1 - k0)).collect();
    let counts = [1i8, 0, -1].map(|l| label.iter().filter(|&&x| x == l).count());
    let log = serde_json::json!({
        "candidates": nc,
        "slope_range": [k0, k1],
        "label_counts": {"smooth_mismatch": counts[0], "accurate": counts[1], "occlusion": counts[2]},
        "tau2": tau2,
    });
    let confidence: Vec<f32> = (0..n)
        .map(|i| sharp[i] * if label[i] == 0 { 1.0 } else { 0.5 })
        .collect();
    Disparity {
        slope,
        initial_slope: initial,
        confidence,
        label,
        log,
    }
}

/// Chambolle–Pock for min_u Σ β·g·|∇u| + ½ Σ λ (u − f)².
pub fn tv_l2(
    f: &[f32],
    lambda: &[f32],
    g: &[f32],
    w: usize,
    h: usize,
    beta: f32,
    iters: usize,
) -> Vec<f32> {
    let n = w * h;
    let mut u = f.to_vec();
    let mut ub = u.clone();
    let mut px = vec![0f32; n];
    let mut py = vec![0f32; n];
    let (tau, sigma) = (0.35f32, 0.35f32);
    for _ in 0..iters {
        // Dual ascent + projection onto |p| ≤ β g.
        px.par_chunks_mut(w)
            .zip(py.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, (rx, ry))| {
                for x in 0..w {
                    let i = y * w + x;
                    let gx = if x + 1 < w { ub[i + 1] - ub[i] } else { 0.0 };
                    let gy = if y + 1 < h { ub[i + w] - ub[i] } else { 0.0 };
                    let (nx, ny) = (rx[x] + sigma * gx, ry[x] + sigma * gy);
                    let lim = (beta * g[i]).max(1e-12);
                    let s = ((nx * nx + ny * ny).sqrt() / lim).max(1.0);
                    rx[x] = nx / s;
                    ry[x] = ny / s;
                }
            });
        // Primal descent.
        let old = u.clone();
        u.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for (x, ux) in row.iter_mut().enumerate() {
                let i = y * w + x;
                let dx =
                    (if x + 1 < w { px[i] } else { 0.0 }) - if x > 0 { px[i - 1] } else { 0.0 };
                let dy =
                    (if y + 1 < h { py[i] } else { 0.0 }) - if y > 0 { py[i - w] } else { 0.0 };
                let l = lambda[i];
                *ux = (*ux + tau * (dx + dy) + tau * l * f[i]) / (1.0 + tau * l);
            }
        });
        ub.par_iter_mut()
            .zip(u.par_iter().zip(&old))
            .for_each(|(b, (n, o))| *b = 2.0 * n - o);
    }
    u
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A light field with uniform view weights whose view at offset (ox, oy) is
    /// `value(x, y, ox, oy)`.
    fn light_field(
        w: usize,
        h: usize,
        offsets: Vec<f32>,
        value: impl Fn(f32, f32, f32, f32) -> f32,
    ) -> LightField {
        let a = offsets.len();
        let views = (0..a * a)
            .map(|v| {
                let (oy, ox) = (offsets[v / a], offsets[v % a]);
                (0..w * h)
                    .map(|i| value((i % w) as f32, (i / w) as f32, ox, oy))
                    .collect()
            })
            .collect();
        LightField {
            views_per_side: a,
            width: w,
            height: h,
            weights: vec![1.0 / (a * a) as f32; a * a],
            offsets,
            views,
        }
    }

    #[test]
    fn block_matching_finds_a_fronto_parallel_slope() {
        let (w, h) = (40, 30);
        let offsets = vec![-0.2f32, 0.0, 0.2];
        let k = 6.0f32;
        let tex = |x: f32, y: f32| (x * 0.9).sin() * (y * 0.7).cos() + (x * 0.31 + y * 0.53).sin();
        // View o shows the centre texture at x + o·κ.
        let lf = light_field(w, h, offsets, |x, y, ox, oy| tex(x + ox * k, y + oy * k));
        let d = estimate(&lf, -10.0, 10.0, &DisparityParams::default());
        let i = 15 * w + 20;
        assert!(
            (d.initial_slope[i] - k).abs() < 0.3,
            "{}",
            d.initial_slope[i]
        );
        assert!((d.slope[i] - k).abs() < 0.3, "{}", d.slope[i]);
        assert!(d.confidence[i] > 0.5);
    }

    #[test]
    fn matching_the_texture_ignores_smooth_light_with_another_parallax() {
        // Views = texture at the scene's slope κ = 6 + a strong smooth component at κ = 0
        // (what a stack's out-of-focus light becomes in the reconstruction).
        let (w, h, a) = (96, 64, 5);
        let offsets: Vec<f32> = (0..a).map(|k| (k as f32 - 2.0) * 0.2).collect();
        let tex = |x: f32, y: f32| (x * 0.9).sin() * (y * 0.7).cos() + (x * 0.31 + y * 0.53).sin();
        let smooth = |x: f32, y: f32| 4.0 * (x * 0.05).sin() + 3.0 * (y * 0.06).cos();
        let lf = light_field(w, h, offsets, |x, y, ox, oy| {
            0.2 * tex(x + ox * 6.0, y + oy * 6.0) + smooth(x, y)
        });
        let centre_err = |p: &DisparityParams| {
            let d = estimate(&lf, -10.0, 10.0, p);
            let mut e: Vec<f32> = (16..h - 16)
                .flat_map(|y| (16..w - 16).map(move |x| y * w + x))
                .map(|i| (d.initial_slope[i] - 6.0).abs())
                .collect();
            e.sort_by(f32::total_cmp);
            e[e.len() / 2]
        };
        let raw = centre_err(&DisparityParams {
            highpass_radius: 0,
            ..DisparityParams::default()
        });
        let hp = centre_err(&DisparityParams::default());
        assert!(hp < 0.3, "high-passed median error {hp}");
        assert!(raw > 2.0 * hp, "raw {raw} vs high-passed {hp}");
    }

    #[test]
    fn tv_fills_unweighted_pixels_from_neighbours() {
        let (w, h) = (10, 8);
        let f: Vec<f32> = (0..w * h)
            .map(|i| if i == 35 { 9.0 } else { 1.0 })
            .collect();
        let lambda: Vec<f32> = (0..w * h)
            .map(|i| if i == 35 { 0.0 } else { 1.0 })
            .collect();
        let u = tv_l2(&f, &lambda, &vec![1.0; w * h], w, h, 0.5, 200);
        assert!((u[35] - 1.0).abs() < 0.05, "{}", u[35]);
    }
}

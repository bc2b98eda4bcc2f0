//! Metrics of a reconstruction against ground truth: depth (RMSE, AbsRel, MAE, δ<1.25,
//! bumpiness), HCI disparity (MSE×100, BadPix) on the interior, all-in-focus PSNR / SSIM with
//! the per-pixel oracle for comparison, and light-field PSNR per view.

use std::path::{Path, PathBuf};

use serde::Serialize;
use thiserror::Error;

use crate::imageio::{self, Image, ImageIoError};
use crate::reconstruct::hci::LightfieldManifest;
use crate::reconstruct::register::Warp;
use crate::reconstruct::{ReconstructError, StackGeometry};
use crate::stack::Stack;

#[derive(Debug, Error)]
pub enum EvalError {
    #[error(transparent)]
    Image(#[from] ImageIoError),
    #[error(transparent)]
    Reconstruct(#[from] ReconstructError),
    #[error("{0}")]
    Mismatch(String),
}

/// Depth metrics over pixels where both maps are valid.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct DepthMetrics {
    pub rmse_m: f64,
    pub abs_rel: f64,
    pub abs_rel_median: f64,
    pub mae_m: f64,
    pub delta_1_25: f64,
    /// Mean Frobenius norm of the Hessian of (pred − truth), clipped at 0.05, ×100 (metres).
    pub bumpiness: f64,
    /// Fraction of compared pixels whose AbsRel exceeds 5 % (the outliers that float in a
    /// point cloud) and 25 %.
    pub bad_5pct: f64,
    pub bad_25pct: f64,
    /// Fraction of truth-valid pixels with a valid prediction.
    pub coverage: f64,
    pub pixels: usize,
}

/// Another tool's all-in-focus image (enfuse's, say) scored against a stack's truth with the
/// same PSNR and SSIM as focusd's own (`allfocus.compared` in `focusd eval`'s report).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct AllfocusScore {
    pub file: String,
    /// `null` in JSON where the image equals the truth (infinite PSNR).
    pub psnr_db: f64,
    pub ssim: f64,
}

/// Scores the all-in-focus image at `path` (PNG, TIFF or JPEG; 8 or 16 bit; an alpha channel is
/// dropped) against the truth all-in-focus image `truth` (`t`: its samples in [0, 1]). It must
/// have the truth's size and channels: another tool's result of the same frames, in the
/// reference frame's geometry.
fn score_allfocus(truth: &Image, t: &[f32], path: &Path) -> Result<AllfocusScore, EvalError> {
    let img = imageio::read_image(path)?;
    if (img.width, img.height, img.channels) != (truth.width, truth.height, truth.channels) {
        return Err(EvalError::Mismatch(format!(
            "{} is {}x{} with {} channel(s), the truth all-in-focus image {}x{} with {}",
            path.display(),
            img.width,
            img.height,
            img.channels,
            truth.width,
            truth.height,
            truth.channels
        )));
    }
    let a = img.to_f32();
    Ok(AllfocusScore {
        file: path.display().to_string(),
        psnr_db: psnr(&a, t),
        ssim: ssim(&a, t, truth.width, truth.height, truth.channels),
    })
}

/// Default edges (m) of the distance bands `focusd eval` reports depth in: the bands the
/// paper's outdoor setup is judged on (1.2–2, 2–3.5, 3.5–5.5 m), closed by 0 and infinity.
pub const DEFAULT_BANDS_M: [f64; 6] = [0.0, 1.2, 2.0, 3.5, 5.5, f64::INFINITY];

/// Depth metrics of one band of true distance [lo_m, hi_m), over all and textured pixels.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct BandMetrics {
    pub lo_m: f64,
    /// `null` for an open band (infinity).
    pub hi_m: Option<f64>,
    pub all: DepthMetrics,
    /// Textured pixels only (absent where the truth has no all-in-focus image).
    pub textured: Option<DepthMetrics>,
}

/// Depth metrics per band of true distance; `edges_m` increasing (n edges → n − 1 bands).
pub fn depth_by_distance(
    pred: &[f32],
    truth: &[f32],
    w: usize,
    h: usize,
    textured: Option<&[bool]>,
    edges_m: &[f64],
) -> Vec<BandMetrics> {
    edges_m
        .windows(2)
        .map(|e| {
            let (lo, hi) = (e[0], e[1]);
            let band: Vec<bool> = truth
                .iter()
                .map(|&t| (t as f64) >= lo && (t as f64) < hi)
                .collect();
            let tex = textured.map(|m| {
                let both: Vec<bool> = band.iter().zip(m).map(|(&b, &t)| b && t).collect();
                depth_metrics(pred, truth, w, h, Some(&both))
            });
            BandMetrics {
                lo_m: lo,
                hi_m: hi.is_finite().then_some(hi),
                all: depth_metrics(pred, truth, w, h, Some(&band)),
                textured: tex,
            }
        })
        .collect()
}

/// HCI-benchmark disparity metrics on the interior (border excluded).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct DisparityMetrics {
    pub mse_x100: f64,
    pub badpix_0_07: f64,
    pub badpix_0_03: f64,
    pub badpix_0_01: f64,
    pub bumpiness: f64,
    pub border_px: usize,
}

/// Mean Frobenius norm of the Hessian of `e` (central differences), clipped at `clip`, ×100,
/// over `mask` pixels away from the image edge.
fn bumpiness(e: &[f64], mask: &[bool], w: usize, h: usize, clip: f64) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            let i = y * w + x;
            let nb = [
                i - 1,
                i + 1,
                i - w,
                i + w,
                i - w - 1,
                i - w + 1,
                i + w - 1,
                i + w + 1,
            ];
            if !mask[i] || nb.iter().any(|&j| !mask[j]) {
                continue;
            }
            let dxx = e[i - 1] - 2.0 * e[i] + e[i + 1];
            let dyy = e[i - w] - 2.0 * e[i] + e[i + w];
            let dxy = (e[i + w + 1] - e[i + w - 1] - e[i - w + 1] + e[i - w - 1]) / 4.0;
            s += (dxx * dxx + dyy * dyy + 2.0 * dxy * dxy).sqrt().min(clip);
            n += 1;
        }
    }
    if n == 0 {
        0.0
    } else {
        100.0 * s / n as f64
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let m = v.len() / 2;
    v.select_nth_unstable_by(m, f64::total_cmp);
    v[m]
}

/// Depth metrics; `mask` (optional) restricts the pixels (e.g. textured ones).
pub fn depth_metrics(
    pred: &[f32],
    truth: &[f32],
    w: usize,
    h: usize,
    mask: Option<&[bool]>,
) -> DepthMetrics {
    let sel = |i: usize| match mask {
        None => true,
        Some(m) => m[i],
    };
    let truth_ok = |i: usize| truth[i].is_finite() && truth[i] > 0.0 && sel(i);
    let both: Vec<bool> = (0..w * h)
        .map(|i| truth_ok(i) && pred[i].is_finite() && pred[i] > 0.0)
        .collect();
    let nt = (0..w * h).filter(|&i| truth_ok(i)).count();
    let idx: Vec<usize> = (0..w * h).filter(|&i| both[i]).collect();
    let n = idx.len().max(1) as f64;
    let (mut se, mut ae, mut rel, mut d125) = (0.0, 0.0, 0.0, 0usize);
    let (mut bad5, mut bad25) = (0usize, 0usize);
    let mut rels = Vec::with_capacity(idx.len());
    for &i in &idx {
        let (p, t) = (pred[i] as f64, truth[i] as f64);
        se += (p - t) * (p - t);
        ae += (p - t).abs();
        rel += (p - t).abs() / t;
        rels.push((p - t).abs() / t);
        bad5 += usize::from((p - t).abs() / t > 0.05);
        bad25 += usize::from((p - t).abs() / t > 0.25);
        if (p / t).max(t / p) < 1.25 {
            d125 += 1;
        }
    }
    let e: Vec<f64> = (0..w * h)
        .map(|i| {
            if both[i] {
                (pred[i] - truth[i]) as f64
            } else {
                0.0
            }
        })
        .collect();
    DepthMetrics {
        rmse_m: (se / n).sqrt(),
        abs_rel: rel / n,
        abs_rel_median: median(rels),
        mae_m: ae / n,
        delta_1_25: d125 as f64 / n,
        bumpiness: bumpiness(&e, &both, w, h, 0.05),
        bad_5pct: bad5 as f64 / n,
        bad_25pct: bad25 as f64 / n,
        coverage: idx.len() as f64 / nt.max(1) as f64,
        pixels: idx.len(),
    }
}

/// Depth-edge sharpness (the "no halo wider than the blur"): how far from the true
/// depth edges the estimate stays wrong, against the defocus blur those edges get in the stack.
#[derive(Debug, Clone, Serialize)]
pub struct EdgeMetrics {
    /// Pixels on a true depth edge (a 4-neighbour more than `EDGE_JUMP` deeper or shallower).
    pub edge_pixels: usize,
    /// Halo width (px): the smallest distance d₀ from the edges beyond which every 1-px band
    /// has a bad-pixel rate (AbsRel > `BAD_ABS_REL`) at most 5 points above the far field's.
    pub halo_width_px: usize,
    /// Median over edge pixels of the blur-circle diameter (px) of the near side when the far
    /// side is in focus: D·s·|1/z_near − 1/z_far| / pitch (thin lens).
    pub blur_diameter_px: f64,
    /// Bad-pixel rate far from edges (distance, rounded, ≥ `FAR_PX`).
    pub far_field_bad_rate: f64,
    /// Bad-pixel rate per distance band, bands 0..`FAR_PX`.
    /// (null where a band holds no pixels).
    pub bad_rate_by_distance: Vec<Option<f64>>,
    /// The bands of `bad_rate_by_distance`: band k holds the pixels whose distance from the
    /// nearest depth edge rounds to `bad_rate_distance_px[k]` px (i.e. lies in [k − ½, k + ½)).
    pub bad_rate_distance_px: Vec<usize>,
}

/// Relative depth jump between 4-neighbours that makes a depth edge.
pub const EDGE_JUMP: f64 = 0.05;
/// AbsRel above which a pixel counts as bad in the halo profile.
pub const BAD_ABS_REL: f64 = 0.05;
/// Distance (px) beyond which pixels are far from every edge.
pub const FAR_PX: usize = 48;

/// Halo width against blur on a depth map with true depth edges; None when the truth has no
/// edges (a plane) or no pixels far from them. The profile counts only `mask` pixels (the
/// textured ones: where there is no texture, depth from focus is unknown at any distance
/// from an edge, which says nothing about halos).
#[allow(clippy::too_many_arguments)]
pub fn edge_metrics(
    pred: &[f32],
    truth: &[f32],
    mask: Option<&[bool]>,
    w: usize,
    h: usize,
    aperture_mm: f64,
    focal_length_mm: f64,
    pixel_pitch_um: f64,
) -> Option<EdgeMetrics> {
    let ok = |i: usize| truth[i].is_finite() && truth[i] > 0.0;
    let mut edge = vec![false; w * h];
    let mut blur = Vec::new();
    let f_m = focal_length_mm / 1000.0;
    let (d_m, pitch_m) = (aperture_mm / 1000.0, pixel_pitch_um * 1e-6);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if !ok(i) {
                continue;
            }
            let nb = [
                (x > 0).then(|| i - 1),
                (x + 1 < w).then(|| i + 1),
                (y > 0).then(|| i - w),
                (y + 1 < h).then(|| i + w),
            ];
            let zi = truth[i] as f64;
            let mut jump = None::<(f64, f64)>;
            for j in nb.into_iter().flatten().filter(|&j| ok(j)) {
                let zj = truth[j] as f64;
                let (near, far) = (zi.min(zj), zi.max(zj));
                if far - near > EDGE_JUMP * near && jump.is_none_or(|(n, f)| f / n < far / near) {
                    jump = Some((near, far));
                }
            }
            if let Some((near, far)) = jump {
                edge[i] = true;
                if far > f_m {
                    let s = f_m * far / (far - f_m);
                    blur.push(d_m * s * (1.0 / near - 1.0 / far) / pitch_m);
                }
            }
        }
    }
    let edge_pixels = edge.iter().filter(|&&e| e).count();
    if edge_pixels == 0 {
        return None;
    }
    let dist = chamfer_distance(&edge, w, h);
    let mut bad = vec![0usize; FAR_PX + 1];
    let mut all = vec![0usize; FAR_PX + 1];
    for i in 0..w * h {
        if !ok(i) || mask.is_some_and(|m| !m[i]) {
            continue;
        }
        let b = usize::from(
            !pred[i].is_finite() || ((pred[i] - truth[i]) / truth[i]).abs() as f64 > BAD_ABS_REL,
        );
        let k = (dist[i].round() as usize).min(FAR_PX);
        bad[k] += b;
        all[k] += 1;
    }
    if all[FAR_PX] == 0 {
        return None;
    }
    let far = bad[FAR_PX] as f64 / all[FAR_PX] as f64;
    let rate: Vec<Option<f64>> = (0..FAR_PX)
        .map(|k| (all[k] > 0).then(|| bad[k] as f64 / all[k] as f64))
        .collect();
    let halo = (0..FAR_PX)
        .rev()
        .find(|&k| rate[k].is_some_and(|r| r > far + 0.05))
        .map_or(0, |k| k + 1);
    Some(EdgeMetrics {
        edge_pixels,
        halo_width_px: halo,
        blur_diameter_px: median(blur),
        far_field_bad_rate: far,
        bad_rate_by_distance: rate,
        bad_rate_distance_px: (0..FAR_PX).collect(),
    })
}

/// Distance (px, 3-4 chamfer ≈ Euclidean) from every pixel to the nearest `seed` pixel.
fn chamfer_distance(seed: &[bool], w: usize, h: usize) -> Vec<f32> {
    let big = 1e9f32;
    let mut d: Vec<f32> = seed.iter().map(|&s| if s { 0.0 } else { big }).collect();
    let (a, b) = (1.0f32, 4.0 / 3.0);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let mut v = d[i];
            if x > 0 {
                v = v.min(d[i - 1] + a);
            }
            if y > 0 {
                v = v.min(d[i - w] + a);
                if x > 0 {
                    v = v.min(d[i - w - 1] + b);
                }
                if x + 1 < w {
                    v = v.min(d[i - w + 1] + b);
                }
            }
            d[i] = v;
        }
    }
    for y in (0..h).rev() {
        for x in (0..w).rev() {
            let i = y * w + x;
            let mut v = d[i];
            if x + 1 < w {
                v = v.min(d[i + 1] + a);
            }
            if y + 1 < h {
                v = v.min(d[i + w] + a);
                if x + 1 < w {
                    v = v.min(d[i + w + 1] + b);
                }
                if x > 0 {
                    v = v.min(d[i + w - 1] + b);
                }
            }
            d[i] = v;
        }
    }
    d
}

/// HCI disparity metrics ignoring `border` pixels on each side. Invalid predictions count as
/// bad pixels with error 0 in the MSE (they are reported through coverage elsewhere).
pub fn disparity_metrics(
    pred: &[f32],
    gt: &[f32],
    w: usize,
    h: usize,
    border: usize,
) -> DisparityMetrics {
    let (mut se, mut n) = (0.0, 0usize);
    let mut bad = [0usize; 3];
    let mut e = vec![0f64; w * h];
    let mut mask = vec![false; w * h];
    for y in border..h.saturating_sub(border) {
        for x in border..w.saturating_sub(border) {
            let i = y * w + x;
            if !gt[i].is_finite() {
                continue;
            }
            n += 1;
            if !pred[i].is_finite() {
                bad.iter_mut().for_each(|b| *b += 1);
                continue;
            }
            let d = (pred[i] - gt[i]) as f64;
            se += d * d;
            e[i] = d;
            mask[i] = true;
            for (b, t) in bad.iter_mut().zip([0.07, 0.03, 0.01]) {
                if d.abs() > t {
                    *b += 1;
                }
            }
        }
    }
    let n = n.max(1) as f64;
    DisparityMetrics {
        mse_x100: 100.0 * se / n,
        badpix_0_07: 100.0 * bad[0] as f64 / n,
        badpix_0_03: 100.0 * bad[1] as f64 / n,
        badpix_0_01: 100.0 * bad[2] as f64 / n,
        bumpiness: bumpiness(&e, &mask, w, h, 0.05),
        border_px: border,
    }
}

/// PSNR (dB) of samples normalised to [0, 1].
pub fn psnr(a: &[f32], b: &[f32]) -> f64 {
    let mse: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        / a.len().max(1) as f64;
    if mse <= 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / mse).log10()
    }
}

fn gauss_blur(v: &[f64], w: usize, h: usize) -> Vec<f64> {
    // 11-tap Gaussian, σ = 1.5 (Wang et al. 2004), clamped borders.
    let k: Vec<f64> = (-5i32..=5)
        .map(|i| (-(i * i) as f64 / (2.0 * 2.25)).exp())
        .collect();
    let s: f64 = k.iter().sum();
    let k: Vec<f64> = k.iter().map(|x| x / s).collect();
    let mut t = vec![0f64; w * h];
    for y in 0..h {
        for x in 0..w {
            t[y * w + x] = (0..11)
                .map(|j| {
                    k[j] * v[y * w + (x as i64 + j as i64 - 5).clamp(0, w as i64 - 1) as usize]
                })
                .sum();
        }
    }
    let mut o = vec![0f64; w * h];
    for y in 0..h {
        for x in 0..w {
            o[y * w + x] = (0..11)
                .map(|j| {
                    k[j] * t[(y as i64 + j as i64 - 5).clamp(0, h as i64 - 1) as usize * w + x]
                })
                .sum();
        }
    }
    o
}

/// Mean SSIM (Gaussian window σ = 1.5, K1 = 0.01, K2 = 0.03, L = 1), averaged over channels.
pub fn ssim(a: &[f32], b: &[f32], w: usize, h: usize, channels: usize) -> f64 {
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let mut total = 0.0;
    for c in 0..channels {
        let x: Vec<f64> = (0..w * h).map(|i| a[i * channels + c] as f64).collect();
        let y: Vec<f64> = (0..w * h).map(|i| b[i * channels + c] as f64).collect();
        let mx = gauss_blur(&x, w, h);
        let my = gauss_blur(&y, w, h);
        let xx = gauss_blur(&x.iter().map(|v| v * v).collect::<Vec<_>>(), w, h);
        let yy = gauss_blur(&y.iter().map(|v| v * v).collect::<Vec<_>>(), w, h);
        let xy = gauss_blur(
            &x.iter().zip(&y).map(|(p, q)| p * q).collect::<Vec<_>>(),
            w,
            h,
        );
        let s: f64 = (0..w * h)
            .map(|i| {
                let (sx, sy, sxy) = (
                    xx[i] - mx[i] * mx[i],
                    yy[i] - my[i] * my[i],
                    xy[i] - mx[i] * my[i],
                );
                ((2.0 * mx[i] * my[i] + c1) * (2.0 * sxy + c2))
                    / ((mx[i] * mx[i] + my[i] * my[i] + c1) * (sx + sy + c2))
            })
            .sum();
        total += s / (w * h) as f64;
    }
    total / channels.max(1) as f64
}

/// Least-squares fit 1/Z = a + b·d over pixels where both are finite (the thin-lens and
/// camera-array relation between depth and disparity is affine in dioptres).
pub fn fit_dioptres_vs_disparity(depth_m: &[f32], disp: &[f32]) -> Option<(f64, f64)> {
    let (mut n, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (&z, &d) in depth_m.iter().zip(disp) {
        if z.is_finite() && z > 0.0 && d.is_finite() {
            let (x, y) = (d as f64, 1.0 / z as f64);
            n += 1.0;
            sx += x;
            sy += y;
            sxx += x * x;
            sxy += x * y;
        }
    }
    let den = n * sxx - sx * sx;
    if n < 2.0 || den.abs() < 1e-300 {
        return None;
    }
    let b = (n * sxy - sx * sy) / den;
    Some(((sy - b * sx) / n, b))
}

/// Textured pixels: local standard deviation (5×5) of the luma above `threshold`.
pub fn texture_mask(luma: &[f32], w: usize, h: usize, threshold: f32) -> Vec<bool> {
    let mut out = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let (mut s, mut s2, mut n) = (0f32, 0f32, 0f32);
            for yy in y.saturating_sub(2)..(y + 3).min(h) {
                for xx in x.saturating_sub(2)..(x + 3).min(w) {
                    let v = luma[yy * w + xx];
                    s += v;
                    s2 += v * v;
                    n += 1.0;
                }
            }
            let m = s / n;
            out[y * w + x] = (s2 / n - m * m).max(0.0).sqrt() > threshold;
        }
    }
    out
}

/// Evaluate the reconstruction in `out_dir` against the truth of `stack`, with depth also
/// reported per band of true distance between `bands_m` (increasing edges), and each of
/// `compare_allfocus` (another tool's all-in-focus image) scored beside focusd's own
/// (`allfocus.compared`). JSON-ready.
pub fn evaluate(
    out_dir: &Path,
    stack: &Stack,
    bands_m: &[f64],
    compare_allfocus: &[PathBuf],
) -> Result<serde_json::Value, EvalError> {
    use serde_json::json;
    let (w, h) = (stack.camera.width_px, stack.camera.height_px);
    let truth = stack.truth.clone().unwrap_or_default();
    let mut report = serde_json::Map::new();
    let pred_depth = imageio::read_depth_m(&out_dir.join("depth_m.pfm"))?;
    // The warps the reconstruction registered its frames with (report.json), read once.
    let registered = registered_warps(out_dir);
    if (pred_depth.width, pred_depth.height) != (w, h) {
        return Err(EvalError::Mismatch(format!(
            "depth_m.pfm is {}x{}, the stack is {w}x{h}",
            pred_depth.width, pred_depth.height
        )));
    }
    let truth_af = match &truth.allfocus {
        Some(p) => Some(imageio::read_image(p)?),
        None => None,
    };
    if let Some(af) = &truth_af {
        if (af.width, af.height) != (w, h) {
            return Err(EvalError::Mismatch(format!(
                "truth all-in-focus image is {}x{}, the stack is {w}x{h}",
                af.width, af.height
            )));
        }
    }
    let truth_depth = match &truth.depth_m {
        Some(p) => Some(imageio::read_depth_m(p)?),
        None => None,
    };
    if let Some(td) = &truth_depth {
        if (td.width, td.height) != (w, h) {
            return Err(EvalError::Mismatch(
                "truth depth size differs from the stack".into(),
            ));
        }
        report.insert(
            "depth".into(),
            json!(depth_metrics(&pred_depth.data, &td.data, w, h, None)),
        );
        let c = &stack.camera;
        let mask = truth_af
            .as_ref()
            .map(|af| texture_mask(&af.to_luma_f32(), w, h, 0.02));
        if let Some(e) = edge_metrics(
            &pred_depth.data,
            &td.data,
            mask.as_deref(),
            w,
            h,
            c.aperture_mm(),
            c.focal_length_mm,
            c.pixel_pitch_um,
        ) {
            report.insert("depth_edges".into(), json!(e));
        }
        if let Some(mask) = &mask {
            report.insert(
                "depth_textured".into(),
                json!(depth_metrics(&pred_depth.data, &td.data, w, h, Some(mask))),
            );
            report.insert(
                "textured_fraction".into(),
                json!(mask.iter().filter(|&&m| m).count() as f64 / (w * h) as f64),
            );
        }
        report.insert(
            "depth_by_distance".into(),
            json!(depth_by_distance(
                &pred_depth.data,
                &td.data,
                w,
                h,
                mask.as_deref(),
                bands_m
            )),
        );
        // Split by whether the frame in focus at the true depth sees the pixel at all.
        let g = StackGeometry::from_stack(stack)?;
        let warps = registered
            .clone()
            .filter(|v| v.len() == g.frames.len())
            .unwrap_or_else(|| g.warps());
        // A split of the pixels by `mask`: its share, and the depth metrics on either side.
        let mut split = |mask: &[bool], share: &str, inside: &str, outside: &str| {
            let rest: Vec<bool> = mask.iter().map(|&m| !m).collect();
            let count = mask.iter().filter(|&&m| m).count();
            let metrics =
                |m: &[bool]| json!(depth_metrics(&pred_depth.data, &td.data, w, h, Some(m)));
            report.insert(share.into(), json!(count as f64 / (w * h).max(1) as f64));
            report.insert(inside.into(), metrics(mask));
            report.insert(outside.into(), metrics(&rest));
        };
        split(
            &unseen_in_focus(&td.data, &g.dioptres(), &warps, w, h),
            "unseen_in_focus_fraction",
            "depth_unseen_in_focus",
            "depth_seen_in_focus",
        );
        // Split by whether every frame sees the pixel: the border strip outside the most
        // magnified frame's field holds weaker evidence whatever its true depth.
        split(
            &seen_by_every_frame(&warps, w, h),
            "common_field_fraction",
            "depth_common_field",
            "depth_outside_common_field",
        );
    }
    if let Some(p) = &truth.disparity_px {
        let gt = imageio::read_pfm(p)?;
        // Convert the predicted depth to disparity with the truth's own depth↔disparity relation.
        let fit = truth_depth
            .as_ref()
            .and_then(|td| fit_dioptres_vs_disparity(&td.data, &gt.data));
        match fit {
            Some((a, b)) if (gt.width, gt.height) == (w, h) => {
                let pred_disp: Vec<f32> = pred_depth
                    .data
                    .iter()
                    .map(|&z| ((1.0 / z as f64 - a) / b) as f32)
                    .collect();
                report.insert(
                    "disparity".into(),
                    json!(disparity_metrics(&pred_disp, &gt.data, w, h, 15)),
                );
            }
            _ => {
                report.insert(
                    "disparity".into(),
                    json!({"error": "needs truth depth_m and disparity_px of the stack's size"}),
                );
            }
        }
    }
    if let Some(af) = &truth_af {
        let pred = imageio::read_image(&out_dir.join("allfocus.png"))?;
        if (pred.width, pred.height, pred.channels) != (af.width, af.height, af.channels) {
            return Err(EvalError::Mismatch(
                "allfocus.png and the truth differ in size".into(),
            ));
        }
        let (p, t) = (pred.to_f32(), af.to_f32());
        let mut afj = json!({
            "psnr_db": psnr(&p, &t),
            "ssim": ssim(&p, &t, w, h, af.channels),
        });
        if let Some(td) = &truth_depth {
            let oracle = oracle_allfocus(stack, &td.data, registered.as_deref())?;
            afj["oracle_psnr_db"] = json!(psnr(&oracle, &t));
            afj["oracle_ssim"] = json!(ssim(&oracle, &t, w, h, af.channels));
            afj["reference_frame_psnr_db"] = json!(psnr(
                &stack
                    .load_frame(stack.reference)
                    .map_err(ReconstructError::from)?
                    .to_f32(),
                &t
            ));
        }
        if !compare_allfocus.is_empty() {
            let compared = compare_allfocus
                .iter()
                .map(|p| score_allfocus(af, &t, p))
                .collect::<Result<Vec<_>, _>>()?;
            afj["compared"] = json!(compared);
        }
        report.insert("allfocus".into(), afj);
    } else if !compare_allfocus.is_empty() {
        return Err(EvalError::Mismatch(
            "the stack's [truth] has no all-in-focus image to score against".into(),
        ));
    }
    if let Some(lf) = LightfieldManifest::load(&stack.dir)? {
        if let Some(a) = lf.truth_views_per_side.filter(|&a| a > 0) {
            let mut per_view = Vec::new();
            // Baseline: every view = the centre view (the all-in-focus truth of an HCI stack).
            let centre = truth_af.as_ref().map(|c| c.to_luma_f32());
            let mut trivial = Vec::new();
            let ours_at = view_matcher(out_dir, a, lf.views_per_side);
            for (k, file) in lf.truth_views.iter().enumerate() {
                let (r, c) = (k / a, k % a);
                let Some(ours) = ours_at(r, c) else { continue };
                if !ours.exists() {
                    continue;
                }
                let t = imageio::read_image(&stack.dir.join(file))?;
                let o = imageio::read_image(&ours)?;
                let (tl, ol) = (t.to_luma_f32(), o.to_luma_f32());
                if tl.len() == ol.len() {
                    let ours = psnr(&ol, &tl);
                    per_view.push(json!({"row": r, "col": c, "psnr_db": ours}));
                    // The centre view itself is exact for the baseline (infinite PSNR): the
                    // comparison runs over the other views.
                    if let Some(c) = centre.as_ref().filter(|c| c.len() == tl.len()) {
                        let base = psnr(c, &tl);
                        if base.is_finite() {
                            trivial.push((ours, base));
                        }
                    }
                }
            }
            if !per_view.is_empty() {
                let mean = per_view
                    .iter()
                    .filter_map(|v| v["psnr_db"].as_f64())
                    .sum::<f64>()
                    / per_view.len() as f64;
                report.insert(
                    "lightfield".into(),
                    json!({
                        "mean_view_psnr_db": mean,
                        "mean_view_psnr_db_off_centre": trivial.iter().map(|t| t.0).sum::<f64>() / trivial.len().max(1) as f64,
                        "centre_view_everywhere_mean_psnr_db": trivial.iter().map(|t| t.1).sum::<f64>() / trivial.len().max(1) as f64,
                        "views": per_view,
                        "note": "luma PSNR against the true inner views; off_centre and the centre-view baseline exclude the centre view"
                    }),
                );
            }
        }
    }
    report.insert(
        "units".into(),
        json!({
            "rmse_m, mae_m": "metres",
            "abs_rel, abs_rel_median, bad_5pct, bad_25pct, delta_1_25, coverage": "fractions (0–1)",
            "depth bumpiness": "mean Frobenius norm of the Hessian of the depth error (m per px², central differences), each clipped at 0.05, ×100",
            "disparity bumpiness": "the same on the disparity error (px per px²)",
            "mse_x100": "mean squared disparity error (px²) ×100",
            "badpix_*": "percent of pixels whose disparity error exceeds the threshold (px)",
            "unseen_in_focus_fraction, depth_unseen_in_focus, depth_seen_in_focus": "pixels that the frame focused nearest to their true depth does not cover (under the registered warps), their share, and depth metrics over them and over the rest",
            "common_field_fraction, depth_common_field, depth_outside_common_field": "pixels that every frame covers (under the registered warps), their share, and depth metrics over them and over the border strip outside them",
            "depth_edges": "halo_width_px and blur_diameter_px in pixels; bad_rate_by_distance[k] is the bad-pixel rate at bad_rate_distance_px[k] px from the nearest depth edge",
            "psnr_db": "decibels (peak 1)",
        }),
    );
    Ok(serde_json::Value::Object(report))
}

/// Our view file for the truth's inner view (r, c) of `a` per side on an `n`-view grid. Where
/// the reconstruction wrote `views/views.json`, views are matched by aperture position (truth
/// view (r, c) sits at ((c − (a−1)/2)/n, (r − (a−1)/2)/n)), so a 9×9 reconstruction is scored
/// on its inner 5×5; without it, by grid index.
fn view_matcher(
    out_dir: &Path,
    a: usize,
    n: usize,
) -> impl Fn(usize, usize) -> Option<std::path::PathBuf> + '_ {
    let offsets: Option<Vec<f64>> = std::fs::read(out_dir.join("views/views.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| {
            v["offsets_aperture"]
                .as_array()
                .map(|o| o.iter().filter_map(|x| x.as_f64()).collect())
        });
    let index = move |k: usize| -> Option<usize> {
        match &offsets {
            None => Some(k),
            Some(o) => {
                let want = (k as f64 - (a as f64 - 1.0) / 2.0) / n.max(1) as f64;
                let tol = 0.25 / n.max(1) as f64;
                o.iter().position(|&x| (x - want).abs() < tol)
            }
        }
    };
    move |r, c| {
        let (i, j) = (index(r)?, index(c)?);
        Some(out_dir.join(format!("views/view_{i}_{j}.png")))
    }
}

/// The warps a reconstruction registered its frames with (its report.json), if it measured
/// them.
fn registered_warps(out_dir: &Path) -> Option<Vec<Warp>> {
    let text = std::fs::read_to_string(out_dir.join("report.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    let pp = v["geometry"]["principal_point_px"].as_array()?;
    let pp = [pp.first()?.as_f64()?, pp.get(1)?.as_f64()?];
    v["registration"]["frames"]
        .as_array()?
        .iter()
        .map(|f| {
            let s = f["shift_px"].as_array()?;
            Some(Warp {
                scale: f["scale"].as_f64()?,
                principal_point_px: pp,
                shift_px: [s.first()?.as_f64()?, s.get(1)?.as_f64()?],
            })
        })
        .collect()
}

/// The frame focused nearest (in dioptres `d`) to true depth `z_m`; None where the truth has
/// no depth.
fn nearest_focus(z_m: f32, d: &[f64]) -> Option<usize> {
    if !(z_m.is_finite() && z_m > 0.0) {
        return None;
    }
    let dz = 1.0 / z_m as f64;
    (0..d.len()).min_by(|&a, &b| (d[a] - dz).abs().total_cmp(&(d[b] - dz).abs()))
}

/// Pixels that the frame focused nearest to their true depth does not see (a magnified frame
/// sees less of the scene than the reference; `warps` map reference pixels into the frames):
/// focus cannot measure their depth, only bound it or fill it in from neighbours. Choosing the
/// widest frame as the reference keeps the whole field of view at this price.
pub fn unseen_in_focus(
    truth_depth_m: &[f32],
    dioptres: &[f64],
    warps: &[Warp],
    w: usize,
    h: usize,
) -> Vec<bool> {
    truth_depth_m
        .iter()
        .enumerate()
        .map(|(i, &z)| {
            nearest_focus(z, dioptres)
                .and_then(|k| warps.get(k))
                .is_some_and(|wp| !wp.covers(i % w, i / w, w, h))
        })
        .collect()
}

/// Pixels that every frame sees (`warps` map reference pixels into the frames): the field
/// common to the stack. Outside it, a pixel's focus curve lacks the frames that miss it.
pub fn seen_by_every_frame(warps: &[Warp], w: usize, h: usize) -> Vec<bool> {
    (0..w * h)
        .map(|i| warps.iter().all(|wp| wp.covers(i % w, i / w, w, h)))
        .collect()
}

/// The per-pixel oracle all-in-focus image: each pixel from the registered frame whose focus
/// (in dioptres) is nearest to the true depth, registered as the reconstruction did (`warps`,
/// else the manifest's optics).
pub fn oracle_allfocus(
    stack: &Stack,
    truth_depth_m: &[f32],
    warps: Option<&[Warp]>,
) -> Result<Vec<f32>, EvalError> {
    let g = StackGeometry::from_stack(stack)?;
    let warps = match warps {
        Some(w) if w.len() == g.frames.len() => w.to_vec(),
        _ => g.warps(),
    };
    let d = g.dioptres();
    let frames: Vec<Image> = (0..g.frames.len())
        .map(|i| stack.load_frame(i))
        .collect::<Result<_, _>>()
        .map_err(ReconstructError::from)?;
    // Each pixel reads the frame focused nearest (in dioptres) to its true depth, through the
    // same registration and interpolation as the reconstruction's composition.
    let nearest: Vec<f32> = truth_depth_m
        .iter()
        .map(|&z| nearest_focus(z, &d).map_or(f32::NAN, |k| d[k] as f32))
        .collect();
    Ok(crate::reconstruct::allfocus::compose(
        &frames,
        &warps,
        &d,
        &nearest,
        crate::reconstruct::Window::full(g.width, g.height),
        g.reference,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unseen_in_focus_is_the_border_a_magnified_frame_misses() {
        // Frame 0 (0.5 m) is magnified 1.2× about the centre of a 21×11 image, frame 1 (1 m)
        // is the reference: frame 0 covers x within (10 ± 10/1.2), y within (5 ± 5/1.2).
        let (w, h) = (21, 11);
        let warps = [Warp::scaling(1.2, [10.0, 5.0]), Warp::IDENTITY];
        let d = [2.0, 1.0];
        let near = vec![0.5f32; w * h];
        let m = unseen_in_focus(&near, &d, &warps, w, h);
        for y in 0..h {
            for x in 0..w {
                let inside =
                    (x as f64 - 10.0).abs() * 1.2 <= 10.0 && (y as f64 - 5.0).abs() * 1.2 <= 5.0;
                assert_eq!(m[y * w + x], !inside, "({x}, {y})");
            }
        }
        assert!(m[0] && !m[5 * w + 10]);
        // In focus in the reference, or without a true depth: seen (nothing to miss).
        let mut far = vec![1.1f32; w * h];
        far[0] = f32::NAN;
        assert!(unseen_in_focus(&far, &d, &warps, w, h).iter().all(|&u| !u));
    }

    #[test]
    fn the_common_field_is_what_the_most_magnified_frame_sees() {
        // Frames magnified 1.2× and 1.1× about the centre of a 21×11 image, and the reference.
        let (w, h) = (21, 11);
        let warps = [
            Warp::scaling(1.2, [10.0, 5.0]),
            Warp::scaling(1.1, [10.0, 5.0]),
            Warp::IDENTITY,
        ];
        let common = seen_by_every_frame(&warps, w, h);
        let unseen = unseen_in_focus(&vec![0.5f32; w * h], &[2.0, 1.5, 1.0], &warps, w, h);
        for i in 0..w * h {
            // The 1.2× frame bounds the common field; the reference alone covers everything.
            assert_eq!(common[i], !unseen[i], "pixel {i}");
        }
        assert!(common[5 * w + 10] && !common[0]);
        assert!(seen_by_every_frame(&[Warp::IDENTITY], w, h)
            .iter()
            .all(|&c| c));
    }

    #[test]
    fn halo_width_is_how_far_the_foreground_bleeds() {
        // Near half (0.5 m) | far half (1.0 m); the estimate drags the near depth 6 px into
        // the far side: those columns are at distances 0..5 from the edge pixels.
        let (w, h) = (120, 40);
        let truth: Vec<f32> = (0..w * h)
            .map(|i| if i % w < 60 { 0.5 } else { 1.0 })
            .collect();
        for bleed in [0usize, 3, 6] {
            let pred: Vec<f32> = (0..w * h)
                .map(|i| if i % w < 60 + bleed { 0.5 } else { 1.0 })
                .collect();
            let e = edge_metrics(&pred, &truth, None, w, h, 10.0, 25.0, 10.0).unwrap();
            assert_eq!(e.edge_pixels, 2 * h);
            assert_eq!(e.halo_width_px, bleed, "{e:?}");
            // D·s·(1/0.5 − 1/1)/pitch with s = 25 mm·1 m/(1 m − 25 mm).
            let s = 0.025 / 0.975;
            assert!(
                (e.blur_diameter_px - 0.01 * s / 10e-6).abs() < 1e-6,
                "{e:?}"
            );
        }
        // A plane has no edges.
        let plane: Vec<f32> = (0..w * h).map(|i| 0.5 + (i % w) as f32 * 1e-3).collect();
        assert!(edge_metrics(&plane, &plane, None, w, h, 10.0, 25.0, 10.0).is_none());
    }

    #[test]
    fn depth_metrics_on_known_errors() {
        let truth = [1.0f32, 2.0, 4.0, f32::NAN];
        let pred = [1.1f32, 2.0, 4.0, 3.0];
        let m = depth_metrics(&pred, &truth, 4, 1, None);
        assert_eq!(m.pixels, 3);
        assert!((m.mae_m - 0.1 / 3.0).abs() < 1e-6);
        assert!((m.abs_rel - 0.1 / 3.0).abs() < 1e-6);
        assert!((m.rmse_m - (0.01f64 / 3.0).sqrt()).abs() < 1e-6);
        assert_eq!(m.delta_1_25, 1.0);
        // 0.1 m at 1 m is 10 %: one pixel in three beyond 5 %, none beyond 25 %.
        assert!((m.bad_5pct - 1.0 / 3.0).abs() < 1e-9 && m.bad_25pct == 0.0);
    }

    #[test]
    fn depth_by_distance_splits_by_true_distance() {
        // Near pixels (1 m) exact, far pixels (4 m) 30 % off; only the far ones textured.
        let truth = [1.0f32, 1.0, 4.0, 4.0];
        let pred = [1.0f32, 1.0, 5.2, 2.8];
        let tex = [false, false, true, true];
        let bands = depth_by_distance(&pred, &truth, 4, 1, Some(&tex), &[0.0, 2.0, f64::INFINITY]);
        assert_eq!(bands.len(), 2);
        assert_eq!((bands[0].lo_m, bands[0].hi_m), (0.0, Some(2.0)));
        assert_eq!(bands[1].hi_m, None);
        assert_eq!(bands[0].all.pixels, 2);
        assert_eq!(bands[0].all.abs_rel_median, 0.0);
        assert_eq!(bands[0].textured.as_ref().map(|m| m.pixels), Some(0));
        let far = bands[1].textured.as_ref().unwrap();
        assert_eq!(far.pixels, 2);
        assert!((far.abs_rel_median - 0.3).abs() < 1e-6);
        assert_eq!((far.bad_5pct, far.bad_25pct), (1.0, 1.0));
    }

    #[test]
    fn disparity_metrics_exclude_the_border() {
        let (w, h) = (40, 40);
        let gt = vec![0.5f32; w * h];
        let mut pred = gt.clone();
        pred[0] = 9.0; // in the border: ignored
        pred[20 * w + 20] = 0.55; // 0.05 error: bad at 0.03, good at 0.07
        let m = disparity_metrics(&pred, &gt, w, h, 15);
        let n = 100.0;
        assert!((m.badpix_0_03 - 100.0 / n).abs() < 1e-9);
        assert_eq!(m.badpix_0_07, 0.0);
        assert!((m.mse_x100 - 100.0 * 0.0025 / n).abs() < 1e-6);
    }

    #[test]
    fn psnr_ssim_behave() {
        let (w, h) = (16, 16);
        let a: Vec<f32> = (0..w * h).map(|i| ((i * 37) % 17) as f32 / 17.0).collect();
        assert!(psnr(&a, &a).is_infinite());
        assert!((ssim(&a, &a, w, h, 1) - 1.0).abs() < 1e-9);
        let b: Vec<f32> = a.iter().map(|v| v + 0.1).collect();
        assert!((psnr(&a, &b) - 20.0).abs() < 1e-3);
        let noisy: Vec<f32> = a
            .iter()
            .enumerate()
            .map(|(i, v)| v + if i % 2 == 0 { 0.2 } else { -0.2 })
            .collect();
        assert!(ssim(&a, &noisy, w, h, 1) < 0.9);
    }

    #[test]
    fn affine_dioptre_fit_is_exact_on_exact_data() {
        let d: Vec<f32> = (0..10).map(|i| i as f32 * 0.5 - 2.0).collect();
        let z: Vec<f32> = d.iter().map(|&d| 1.0 / (0.14 + 0.0068 * d)).collect();
        let (a, b) = fit_dioptres_vs_disparity(&z, &d).unwrap();
        assert!((a - 0.14).abs() < 1e-5 && (b - 0.0068).abs() < 1e-5);
    }
}

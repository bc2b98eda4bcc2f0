//! Lens calibration (bring-up): which lens position focuses which distance, and how the image
//! scale changes with the lens position (breathing), measured by sweeping the lens over a
//! textured planar target placed at known distances.
//!
//! Pure: sweep frames come in, a fitted model goes out; `service::calibration` drives the
//! servo and the camera. The paper takes the focus distances as given (its 0.3 m steps, eq. 1
//! uses them directly); on a real rig they are only as good as this table.
//!
//! - **Sweep** ([`Sweep`]): 17 positions over the travel, then twice 9 around the sharpest one at
//!   a quarter of the spacing; the position of best focus is the vertex of a parabola through
//!   the log sharpness of the finest samples ([`fit_peak`]): a defocus blur grows linearly
//!   with the dioptre error on either side, so the peak is symmetric and its vertex sub-step.
//! - **Focus model** ([`FocusModel`]): the thin lens moved δ = (p − p∞)/k from its infinity
//!   position focuses D = δ / (f (f + δ)) dioptres, a ratio of two affine functions of the lens
//!   position p. We fit the general form D(p) = (a x + b) / (c x + 1) (x the normalised
//!   position), which also absorbs an internal-focus lens' first-order departure from the thin
//!   lens, and is monotone wherever it has no pole. It is linear in (a, b, c) once multiplied
//!   out, refined by reweighting (Sanathanan–Koerner) to the least squares in dioptres.
//! - **Breathing** ([`BreathingModel`]): frames of a sweep near its peak are registered to the
//!   sharpest one (`reconstruct::register`); log magnification is fitted as a quadratic in the
//!   lens position over all sweeps.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::acquire::{BreathingPoint, Calibration, CalibrationPoint};
use crate::reconstruct::direct::box_filter;
use crate::reconstruct::register::{self, RegisterParams, Registration, Warp};

/// Target distances a sweep accepts (m, inclusive), on the CLI and over REST.
pub const TARGET_DISTANCE_M: (f64, f64) = (0.05, 1000.0);

/// Fewest target distances a calibration accepts: three determine the model exactly, a fourth
/// gives the residual that says whether it holds.
pub const MIN_POINTS: usize = 4;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum CalibrateError {
    #[error(
        "no clear sharpness peak in the sweep{at}: {reason} (is the target textured, lit, in \
         view and within the lens' focus range?)"
    )]
    NoPeak { at: String, reason: String },
    #[error(
        "{0} target distance(s): at least {MIN_POINTS} are needed, spread over the working range"
    )]
    TooFewPoints(usize),
    #[error("not monotonic: {0}")]
    NotMonotonic(String),
    #[error("residuals too large: {0}")]
    Residuals(String),
    #[error("{0}")]
    Invalid(String),
}

/// Sharpness of a frame's luma: the mean squared band-pass (3×3 box minus 7×7 box) over the
/// central 70 % of each axis, divided by the squared mean luma (an exposure or vignetting drift
/// then changes nothing). Defocus removes the band first, so it peaks at best focus.
pub fn band_energy(luma: &[f32], w: usize, h: usize) -> f64 {
    if w < 16 || h < 16 || luma.len() != w * h {
        return 0.0;
    }
    let (x0, x1) = (w * 15 / 100, w - w * 15 / 100);
    let (y0, y1) = (h * 15 / 100, h - h * 15 / 100);
    let (fine, coarse) = (box_filter(luma, w, h, 1), box_filter(luma, w, h, 3));
    let (mut e, mut m, mut n) = (0f64, 0f64, 0f64);
    // Every second pixel each way: the band is 3 px and wider.
    for y in (y0..y1).step_by(2) {
        for x in (x0..x1).step_by(2) {
            let i = y * w + x;
            let d = fine[i] as f64 / 9.0 - coarse[i] as f64 / 49.0;
            e += d * d;
            m += luma[i] as f64;
            n += 1.0;
        }
    }
    if n == 0.0 || m <= 0.0 {
        return 0.0;
    }
    let mean = m / n;
    e / n / (mean * mean)
}

/// One measured sweep sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SweepSample {
    pub lens_position_steps: i64,
    pub sharpness: f64,
}

/// Coarse-to-fine sweep over the lens travel: [`Sweep::next_batch`] says where to measure,
/// [`Sweep::record`] takes each measurement.
#[derive(Debug, Clone)]
pub struct Sweep {
    travel: (i64, i64),
    samples: Vec<SweepSample>,
    /// Batches handed out so far (0 = none).
    level: usize,
    spacing: f64,
}

/// Positions of the first batch, and of each refinement (its half-width is one spacing of the
/// batch before, so the refined batch brackets the sharpest sample and both its neighbours).
const COARSE_POSITIONS: usize = 17;
const REFINE_POSITIONS: usize = 9;
const LEVELS: usize = 3;

impl Sweep {
    /// A sweep over `travel` = (first, last) lens position, in steps.
    pub fn new(travel: (i64, i64)) -> Result<Self, CalibrateError> {
        let (a, b) = (travel.0.min(travel.1), travel.0.max(travel.1));
        if b - a < 4 * COARSE_POSITIONS as i64 {
            return Err(CalibrateError::Invalid(format!(
                "lens travel {a} … {b} steps: too short to sweep"
            )));
        }
        Ok(Sweep {
            travel: (a, b),
            samples: Vec::new(),
            level: 0,
            spacing: (b - a) as f64 / (COARSE_POSITIONS - 1) as f64,
        })
    }

    pub fn travel(&self) -> (i64, i64) {
        self.travel
    }

    pub fn samples(&self) -> &[SweepSample] {
        &self.samples
    }

    /// The next positions to measure (not measured before), or None when the sweep is done.
    pub fn next_batch(&mut self) -> Option<Vec<i64>> {
        if self.level >= LEVELS {
            return None;
        }
        let (a, b) = self.travel;
        let wanted: Vec<i64> = if self.level == 0 {
            (0..COARSE_POSITIONS)
                .map(|i| a + (i as f64 * self.spacing).round() as i64)
                .collect()
        } else {
            let best = self.best()?.lens_position_steps as f64;
            let half = self.spacing;
            self.spacing = 2.0 * half / (REFINE_POSITIONS - 1) as f64;
            (0..REFINE_POSITIONS)
                .map(|i| (best - half + i as f64 * self.spacing).round() as i64)
                .filter(|p| (a..=b).contains(p))
                .collect()
        };
        self.level += 1;
        let mut out: Vec<i64> = wanted
            .into_iter()
            .filter(|p| self.samples.iter().all(|s| s.lens_position_steps != *p))
            .collect();
        out.dedup();
        Some(out)
    }

    pub fn record(&mut self, lens_position_steps: i64, sharpness: f64) {
        self.samples.push(SweepSample {
            lens_position_steps,
            sharpness,
        });
    }

    /// The sharpest sample so far.
    pub fn best(&self) -> Option<SweepSample> {
        self.samples
            .iter()
            .copied()
            .max_by(|a, b| a.sharpness.total_cmp(&b.sharpness))
    }

    /// Spacing (steps) of the last batch handed out.
    pub fn spacing(&self) -> f64 {
        self.spacing
    }
}

/// The position of best focus found in one sweep.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Peak {
    /// Sub-step position of best focus.
    pub lens_position_steps: f64,
    /// Peak sharpness over the sweep's median: how clearly the target stands out of its blur.
    pub contrast: f64,
    /// Samples the vertex was fitted to.
    pub fitted_samples: usize,
}

/// Least peak contrast of a sweep that found its target (an untextured or out-of-range target
/// gives ≈ 1, the sim's textured target 10–1000).
pub const MIN_PEAK_CONTRAST: f64 = 3.0;

/// The vertex of the parabola through the log sharpness of the samples within `half_width_steps`
/// of the sharpest, which must have samples on both sides.
pub fn fit_peak(samples: &[SweepSample], half_width_steps: f64) -> Result<Peak, String> {
    let mut s: Vec<SweepSample> = samples
        .iter()
        .copied()
        .filter(|s| s.sharpness.is_finite() && s.sharpness > 0.0)
        .collect();
    if s.len() < 5 {
        return Err(format!("{} usable samples", s.len()));
    }
    s.sort_by_key(|s| s.lens_position_steps);
    let best = s
        .iter()
        .copied()
        .max_by(|a, b| a.sharpness.total_cmp(&b.sharpness))
        .ok_or("no samples")?;
    let mut sorted: Vec<f64> = s.iter().map(|s| s.sharpness).collect();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let contrast = best.sharpness / median.max(1e-300);
    if contrast.is_nan() || contrast < MIN_PEAK_CONTRAST {
        return Err(format!(
            "the sharpest frame is only {contrast:.2}× the median (at least {MIN_PEAK_CONTRAST} \
             expected)"
        ));
    }
    let (first, last) = (s[0].lens_position_steps, s[s.len() - 1].lens_position_steps);
    if best.lens_position_steps == first || best.lens_position_steps == last {
        return Err(format!(
            "sharpest at the end of the travel ({} steps): the target is outside the focus range",
            best.lens_position_steps
        ));
    }
    let near: Vec<SweepSample> = s
        .iter()
        .copied()
        .filter(|x| {
            ((x.lens_position_steps - best.lens_position_steps) as f64).abs()
                <= half_width_steps + 0.5
        })
        .collect();
    let below = near
        .iter()
        .filter(|x| x.lens_position_steps < best.lens_position_steps)
        .count();
    let above = near
        .iter()
        .filter(|x| x.lens_position_steps > best.lens_position_steps)
        .count();
    if below == 0 || above == 0 || near.len() < 3 {
        return Err("too few samples on both sides of the sharpest".into());
    }
    // Weighted least squares of ln s = c0 + c1 u + c2 u², u = (p − best)/half.
    let half = half_width_steps.max(1.0);
    let mut ata = [[0f64; 3]; 3];
    let mut atb = [0f64; 3];
    for x in &near {
        let u = (x.lens_position_steps - best.lens_position_steps) as f64 / half;
        let row = [1.0, u, u * u];
        let y = x.sharpness.ln();
        for i in 0..3 {
            for j in 0..3 {
                ata[i][j] += row[i] * row[j];
            }
            atb[i] += row[i] * y;
        }
    }
    let c = solve3(ata, atb).ok_or("degenerate samples")?;
    if c[2].is_nan() || c[2] >= 0.0 {
        return Err("the sharpness does not fall off on both sides of its maximum".into());
    }
    let u = -c[1] / (2.0 * c[2]);
    if u.abs() > 1.0 {
        return Err(format!(
            "the fitted peak lies {u:.2} half-widths off the sharpest sample"
        ));
    }
    Ok(Peak {
        lens_position_steps: best.lens_position_steps as f64 + u * half,
        contrast,
        fitted_samples: near.len(),
    })
}

/// Solve a 3×3 system (Cramer's rule); None if singular.
fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(a);
    if !d.is_finite() || d.abs() <= 1e-300 {
        return None;
    }
    let mut x = [0f64; 3];
    for (k, xk) in x.iter_mut().enumerate() {
        let mut m = a;
        for i in 0..3 {
            m[i][k] = b[i];
        }
        *xk = det(m) / d;
    }
    Some(x)
}

/// D(p) = (a x + b) / (c x + 1) dioptres with x = (p − centre) / span: the thin lens' form (see
/// the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FocusModel {
    pub a: f64,
    pub b: f64,
    pub c: f64,
    pub centre_steps: f64,
    pub span_steps: f64,
}

impl FocusModel {
    fn x(&self, p: f64) -> f64 {
        (p - self.centre_steps) / self.span_steps
    }

    /// Dioptres in focus at lens position `p`.
    pub fn dioptres(&self, p: f64) -> f64 {
        let x = self.x(p);
        (self.a * x + self.b) / (self.c * x + 1.0)
    }

    /// Lens position focusing `dioptres`.
    pub fn position(&self, dioptres: f64) -> f64 {
        let x = (dioptres - self.b) / (self.a - self.c * dioptres);
        self.centre_steps + x * self.span_steps
    }

    /// ∂D/∂(a, b, c) at p.
    fn gradient(&self, p: f64) -> [f64; 3] {
        let x = self.x(p);
        let q = self.c * x + 1.0;
        [x / q, 1.0 / q, -x * (self.a * x + self.b) / (q * q)]
    }

    /// Monotone and pole-free over the positions `lo ..= hi`.
    fn monotone_on(&self, lo: f64, hi: f64) -> bool {
        let (qa, qb) = (self.c * self.x(lo) + 1.0, self.c * self.x(hi) + 1.0);
        qa * qb > 0.0 && (self.a - self.b * self.c).abs() > 0.0
    }
}

/// One target distance's result.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeasuredPoint {
    pub focus_distance_m: f64,
    /// Sub-step position of best focus.
    pub lens_position_steps: f64,
    pub peak_contrast: f64,
    /// Model minus measurement, in % of the distance (written by the fit).
    #[serde(default)]
    pub residual_percent: f64,
}

/// The fitted focus model with its residuals and its predicted error.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FocusFit {
    pub model: FocusModel,
    pub points: Vec<MeasuredPoint>,
    /// RMS residual, dioptres.
    pub rms_dioptres: f64,
    /// Parameter covariance (σ² (JᵀJ)⁻¹).
    #[serde(skip)]
    covariance: [[f64; 3]; 3],
}

/// Largest residual a calibration accepts, % of the distance: twice what the sim's sweeps give
/// at 0.35–3 m, and a fifth of what a wrong distance entry (10 cm at 1 m) gives.
pub const MAX_RESIDUAL_PERCENT: f64 = 1.0;

/// Fit [`FocusModel`] to measured points; refuses too few, non-monotonic or badly fitting ones.
pub fn fit_focus_model(
    points: &[MeasuredPoint],
    max_residual_percent: f64,
) -> Result<FocusFit, CalibrateError> {
    if points.len() < MIN_POINTS {
        return Err(CalibrateError::TooFewPoints(points.len()));
    }
    let mut pts = points.to_vec();
    pts.sort_by(|a, b| a.lens_position_steps.total_cmp(&b.lens_position_steps));
    for w in pts.windows(2) {
        if w[1].lens_position_steps.is_nan() || w[1].lens_position_steps <= w[0].lens_position_steps
        {
            return Err(CalibrateError::NotMonotonic(format!(
                "{} m and {} m focus at the same lens position ({:.1} steps)",
                w[0].focus_distance_m, w[1].focus_distance_m, w[0].lens_position_steps
            )));
        }
    }
    let increasing = pts[1].focus_distance_m > pts[0].focus_distance_m;
    for w in pts.windows(2) {
        if (w[1].focus_distance_m > w[0].focus_distance_m) != increasing
            || w[1].focus_distance_m == w[0].focus_distance_m
        {
            return Err(CalibrateError::NotMonotonic(format!(
                "{} m focuses at {:.1} steps but {} m at {:.1} steps: a distance was entered \
                 wrong, or the target moved during a sweep",
                w[0].focus_distance_m,
                w[0].lens_position_steps,
                w[1].focus_distance_m,
                w[1].lens_position_steps
            )));
        }
    }
    let (lo, hi) = (
        pts[0].lens_position_steps,
        pts[pts.len() - 1].lens_position_steps,
    );
    let mut model = FocusModel {
        a: 0.0,
        b: 0.0,
        c: 0.0,
        centre_steps: 0.5 * (lo + hi),
        span_steps: 0.5 * (hi - lo),
    };
    // Sanathanan–Koerner: D (c x + 1) = a x + b, reweighted by 1/(c x + 1) of the last pass.
    let mut weight = vec![1.0f64; pts.len()];
    for _ in 0..8 {
        let mut ata = [[0f64; 3]; 3];
        let mut atb = [0f64; 3];
        for (p, w) in pts.iter().zip(&weight) {
            let x = model.x(p.lens_position_steps);
            let d = 1.0 / p.focus_distance_m;
            let row = [x * w, *w, -x * d * w];
            for i in 0..3 {
                for j in 0..3 {
                    ata[i][j] += row[i] * row[j];
                }
                atb[i] += row[i] * d * w;
            }
        }
        let Some([a, b, c]) = solve3(ata, atb) else {
            return Err(CalibrateError::Invalid(
                "the points do not determine the focus model".into(),
            ));
        };
        model.a = a;
        model.b = b;
        model.c = c;
        for (p, w) in pts.iter().zip(weight.iter_mut()) {
            *w = 1.0 / (c * model.x(p.lens_position_steps) + 1.0);
        }
    }
    if !model.monotone_on(lo, hi) {
        return Err(CalibrateError::NotMonotonic(
            "the fitted model folds back within the measured positions".into(),
        ));
    }
    let mut r2 = 0.0;
    let mut worst: Option<(f64, MeasuredPoint)> = None;
    let mut jtj = [[0f64; 3]; 3];
    for p in &mut pts {
        let d = model.dioptres(p.lens_position_steps);
        let z = 1.0 / d;
        r2 += (d - 1.0 / p.focus_distance_m).powi(2);
        p.residual_percent = 100.0 * (z - p.focus_distance_m) / p.focus_distance_m;
        if worst.is_none_or(|(r, _)| p.residual_percent.abs() > r) {
            worst = Some((p.residual_percent.abs(), *p));
        }
        let g = model.gradient(p.lens_position_steps);
        for i in 0..3 {
            for j in 0..3 {
                jtj[i][j] += g[i] * g[j];
            }
        }
    }
    let n = pts.len() as f64;
    let sigma2 = r2 / (n - 3.0);
    let mut covariance = [[0f64; 3]; 3];
    for k in 0..3 {
        let mut e = [0f64; 3];
        e[k] = 1.0;
        let col = solve3(jtj, e).ok_or_else(|| {
            CalibrateError::Invalid("the points do not determine the focus model".into())
        })?;
        for i in 0..3 {
            covariance[i][k] = sigma2 * col[i];
        }
    }
    if let Some((r, p)) = worst {
        if r > max_residual_percent {
            return Err(CalibrateError::Residuals(format!(
                "the target at {} m is {:+.2} % off the fitted lens model (at most {} % \
                 accepted): was its distance measured from the lens, and did it stay put?",
                p.focus_distance_m, p.residual_percent, max_residual_percent
            )));
        }
    }
    Ok(FocusFit {
        model,
        points: pts,
        rms_dioptres: (r2 / n).sqrt(),
        covariance,
    })
}

impl FocusFit {
    /// Predicted 1σ error of the model's focus distance at lens position `p`, % of the
    /// distance (from the parameter covariance: the residuals' scatter propagated).
    pub fn predicted_error_percent(&self, p: f64) -> f64 {
        let g = self.model.gradient(p);
        let mut v = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                v += g[i] * self.covariance[i][j] * g[j];
            }
        }
        100.0 * v.max(0.0).sqrt() / self.model.dioptres(p).abs()
    }

    /// The lens positions the calibration covers: the measured ones, widened by a tenth of
    /// their dioptre span at each end (the model is physical and its error there is printed),
    /// within `travel`, and never beyond 100 m.
    pub fn covered_positions(&self, travel: (i64, i64)) -> (f64, f64) {
        let first = self.points[0].lens_position_steps;
        let last = self.points[self.points.len() - 1].lens_position_steps;
        let (d0, d1) = (self.model.dioptres(first), self.model.dioptres(last));
        let margin = 0.1 * (d1 - d0);
        let clamp = |d: f64| d.max(0.01);
        let (pa, pb) = (
            self.model.position(clamp(d0 - margin)),
            self.model.position(clamp(d1 + margin)),
        );
        let (lo, hi) = (pa.min(pb), pa.max(pb));
        let (t0, t1) = (travel.0 as f64, travel.1 as f64);
        let lo = if lo.is_finite() { lo.max(t0) } else { first };
        let hi = if hi.is_finite() { hi.min(t1) } else { last };
        (lo.min(first), hi.max(last))
    }

    /// `count` calibration points of the model over the covered positions, at whole steps.
    pub fn sample_points(&self, travel: (i64, i64), count: usize) -> Vec<CalibrationPoint> {
        let (lo, hi) = self.covered_positions(travel);
        let mut out: Vec<CalibrationPoint> = Vec::new();
        let n = count.max(2);
        for i in 0..n {
            let p = (lo + (hi - lo) * i as f64 / (n - 1) as f64).round() as i64;
            if out.last().is_some_and(|q| q.lens_position_steps >= p) {
                continue;
            }
            let d = self.model.dioptres(p as f64);
            if d > 0.0 && d.is_finite() {
                out.push(CalibrationPoint {
                    lens_position_steps: p,
                    focus_distance_m: 1.0 / d,
                });
            }
        }
        out
    }
}

/// One frame of a sweep kept for breathing: its lens position and luma.
#[derive(Debug, Clone)]
pub struct BreathingFrame {
    pub lens_position_steps: i64,
    pub luma: Vec<f32>,
}

/// Relative magnifications measured in one sweep: (lens position, log scale relative to the
/// sweep's reference frame at `reference_steps`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BreathingSweep {
    pub reference_steps: i64,
    pub log_scale: Vec<(i64, f64)>,
}

/// Register a sweep's frames near its peak to its sharpest (`reference_steps`): the scale of
/// each trusted one, about the image centre.
pub fn measure_breathing(
    frames: Vec<BreathingFrame>,
    width: usize,
    height: usize,
    reference_steps: i64,
) -> Option<BreathingSweep> {
    let mut frames: Vec<BreathingFrame> = frames
        .into_iter()
        .filter(|f| f.luma.len() == width * height)
        .collect();
    frames.sort_by_key(|f| f.lens_position_steps);
    let reference = frames
        .iter()
        .position(|f| f.lens_position_steps == reference_steps)?;
    if frames.len() < 3 {
        return None;
    }
    let centre = [(width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0];
    let optics = vec![Warp::scaling(1.0, centre); frames.len()];
    let params = RegisterParams {
        mode: Registration::Image,
        ..RegisterParams::default()
    };
    let positions: Vec<i64> = frames.iter().map(|f| f.lens_position_steps).collect();
    let reg = register::estimate(
        frames.into_iter().map(|f| f.luma).collect(),
        width,
        height,
        &optics,
        reference,
        &params,
    );
    let log_scale: Vec<(i64, f64)> = positions
        .iter()
        .zip(&reg.frames)
        .enumerate()
        .filter(|(k, (_, r))| *k != reference && r.source == "image" && r.scale > 0.0)
        .map(|(_, (&p, r))| (p, r.scale.ln()))
        .collect();
    (!log_scale.is_empty()).then_some(BreathingSweep {
        reference_steps,
        log_scale,
    })
}

/// ln M(p) = k1 u + k2 u², u = (p − travel start) / travel length: magnification against lens
/// position, relative to the travel's start.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BreathingModel {
    pub k1: f64,
    pub k2: f64,
    pub travel: (i64, i64),
}

impl BreathingModel {
    fn u(&self, p: f64) -> f64 {
        (p - self.travel.0 as f64) / ((self.travel.1 - self.travel.0) as f64).max(1.0)
    }

    pub fn magnification(&self, p: f64) -> f64 {
        let u = self.u(p);
        (self.k1 * u + self.k2 * u * u).exp()
    }

    /// `count` points over the travel.
    pub fn sample_points(&self, count: usize) -> Vec<BreathingPoint> {
        let n = count.max(2);
        (0..n)
            .map(|i| {
                let p = self.travel.0
                    + ((self.travel.1 - self.travel.0) as f64 * i as f64 / (n - 1) as f64).round()
                        as i64;
                BreathingPoint {
                    lens_position_steps: p,
                    magnification: self.magnification(p as f64),
                }
            })
            .collect()
    }
}

/// Fit [`BreathingModel`] to the sweeps' relative scales (quadratic with measurements spread
/// over at least half the travel, else linear); None without any.
pub fn fit_breathing(sweeps: &[BreathingSweep], travel: (i64, i64)) -> Option<BreathingModel> {
    let mut m = BreathingModel {
        k1: 0.0,
        k2: 0.0,
        travel,
    };
    let rows: Vec<(f64, f64, f64)> = sweeps
        .iter()
        .flat_map(|s| {
            let ur = m.u(s.reference_steps as f64);
            s.log_scale.iter().map(move |&(p, l)| (ur, p as f64, l))
        })
        .map(|(ur, p, l)| (ur, m.u(p), l))
        .collect();
    if rows.is_empty() {
        return None;
    }
    let refs: Vec<f64> = sweeps
        .iter()
        .map(|s| m.u(s.reference_steps as f64))
        .collect();
    let spread = refs.iter().copied().fold(f64::NEG_INFINITY, f64::max)
        - refs.iter().copied().fold(f64::INFINITY, f64::min);
    let (mut s11, mut s12, mut s22, mut b1, mut b2) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for &(ur, u, l) in &rows {
        let (x1, x2) = (u - ur, u * u - ur * ur);
        s11 += x1 * x1;
        s12 += x1 * x2;
        s22 += x2 * x2;
        b1 += x1 * l;
        b2 += x2 * l;
    }
    let det = s11 * s22 - s12 * s12;
    if spread >= 0.5 && det.abs() > 1e-12 * s11 * s22 {
        m.k1 = (b1 * s22 - b2 * s12) / det;
        m.k2 = (s11 * b2 - s12 * b1) / det;
    } else if s11 > 0.0 {
        m.k1 = b1 / s11;
    } else {
        return None;
    }
    (m.k1.is_finite() && m.k2.is_finite()).then_some(m)
}

/// One measured point as a fit reports it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PointReport {
    pub focus_distance_m: f64,
    pub lens_position_steps: f64,
    /// The fitted model's distance at that position.
    pub model_m: f64,
    pub residual_percent: f64,
    /// Predicted 1σ error of the model there, %.
    pub predicted_error_percent: f64,
}

/// What a fit found, for people: every point, the range covered and the error predicted over
/// it, the breathing.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitSummary {
    pub points: Vec<PointReport>,
    /// Focus distances (near, far) the file covers, and their lens positions.
    pub covered_m: (f64, f64),
    pub covered_steps: (i64, i64),
    /// (distance m, predicted 1σ error %) at five positions evenly over the covered range.
    pub predicted_error: Vec<(f64, f64)>,
    /// Magnification from the travel's first to its last position; None: not measured (the
    /// captures keep the thin lens).
    pub breathing_over_travel: Option<f64>,
    pub breathing_sweeps: usize,
}

/// Fit the focus model and the breathing and build the file: the whole of a calibration after
/// its sweeps (`focusd calibrate` and `POST /v1/calibrations/fit`).
pub fn build_file(
    measured: &[MeasuredPoint],
    breathing: &[BreathingSweep],
    travel: (i64, i64),
    max_residual_percent: f64,
) -> Result<(CalibrationFile, FitSummary), CalibrateError> {
    let fit = fit_focus_model(measured, max_residual_percent)?;
    let points = fit.sample_points(travel, 24);
    let (Some(first), Some(last)) = (points.first().copied(), points.last().copied()) else {
        return Err(CalibrateError::Invalid(
            "the model gives no focus distance within the travel".into(),
        ));
    };
    let predicted_error = (0..5)
        .map(|k| {
            let p = first.lens_position_steps as f64
                + (last.lens_position_steps - first.lens_position_steps) as f64 * k as f64 / 4.0;
            (1.0 / fit.model.dioptres(p), fit.predicted_error_percent(p))
        })
        .collect();
    let breathing_model = fit_breathing(breathing, travel);
    let file = CalibrationFile {
        schema: CALIBRATION_SCHEMA,
        points,
        breathing: breathing_model.map_or_else(Vec::new, |b| b.sample_points(17)),
        model: fit.model,
        measured: fit.points.clone(),
    };
    file.calibration().map_err(CalibrateError::Invalid)?;
    let summary = FitSummary {
        points: fit
            .points
            .iter()
            .map(|p| PointReport {
                focus_distance_m: p.focus_distance_m,
                lens_position_steps: p.lens_position_steps,
                model_m: 1.0 / fit.model.dioptres(p.lens_position_steps),
                residual_percent: p.residual_percent,
                predicted_error_percent: fit.predicted_error_percent(p.lens_position_steps),
            })
            .collect(),
        covered_m: (
            first.focus_distance_m.min(last.focus_distance_m),
            first.focus_distance_m.max(last.focus_distance_m),
        ),
        covered_steps: (first.lens_position_steps, last.lens_position_steps),
        predicted_error,
        breathing_over_travel: breathing_model
            .map(|b| b.magnification(travel.1 as f64) / b.magnification(travel.0 as f64)),
        breathing_sweeps: breathing.len(),
    };
    Ok((file, summary))
}

/// A calibration file (`focusd calibrate` writes it, `calibration.file` names it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    pub schema: u32,
    /// The fitted focus model, sampled at whole steps (what captures use).
    pub points: Vec<CalibrationPoint>,
    /// Magnification against lens position (relative; captures use ratios).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub breathing: Vec<BreathingPoint>,
    /// The model the points sample.
    pub model: FocusModel,
    /// What was measured, with each point's residual.
    pub measured: Vec<MeasuredPoint>,
}

pub const CALIBRATION_SCHEMA: u32 = 1;

impl CalibrationFile {
    pub fn from_toml(text: &str) -> Result<Self, String> {
        let f: CalibrationFile = toml::from_str(text).map_err(|e| e.to_string())?;
        if f.schema != CALIBRATION_SCHEMA {
            return Err(format!(
                "schema {} (this focusd reads {CALIBRATION_SCHEMA})",
                f.schema
            ));
        }
        Ok(f)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// The file's text: a comment naming what wrote it, then [`Self::to_toml`].
    pub fn document(&self, written_by: &str) -> String {
        format!(
            "# focusd lens calibration: written by {written_by} from {} target distance(s).\n\
             # Use it with calibration.file (it wins over calibration.points).\n{}",
            self.measured.len(),
            self.to_toml()
        )
    }

    /// The calibration captures use: the points and the breathing.
    pub fn calibration(&self) -> Result<Calibration, String> {
        Calibration::new(self.points.clone())
            .and_then(|c| c.with_breathing(self.breathing.clone()))
            .map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Thin lens: f = 25 mm, k steps/mm, infinity at 0 steps.
    fn thin_dioptres(p: f64, f_mm: f64, k: f64) -> f64 {
        let f = f_mm / 1000.0;
        let delta = p / k / 1000.0;
        delta / (f * (f + delta))
    }

    fn measured(distances: &[f64], f_mm: f64, k: f64) -> Vec<MeasuredPoint> {
        distances
            .iter()
            .map(|&z| {
                // Invert the thin lens: δ = f² D / (1 − f D).
                let f = f_mm / 1000.0;
                let d = 1.0 / z;
                let delta = f * f * d / (1.0 - f * d);
                MeasuredPoint {
                    focus_distance_m: z,
                    lens_position_steps: delta * 1000.0 * k,
                    peak_contrast: 10.0,
                    residual_percent: 0.0,
                }
            })
            .collect()
    }

    #[test]
    fn the_focus_model_recovers_a_thin_lens_exactly_and_extrapolates_it() {
        let pts = measured(&[0.35, 0.6, 1.0, 1.7, 3.0], 25.4, 1030.0);
        let fit = fit_focus_model(&pts, MAX_RESIDUAL_PERCENT).unwrap();
        for p in [50.0, 200.0, 700.0, 1500.0, 2000.0] {
            let truth = thin_dioptres(p, 25.4, 1030.0);
            let got = fit.model.dioptres(p);
            assert!(
                ((got - truth) / truth).abs() < 1e-9,
                "{p}: {got} vs {truth}"
            );
            assert!((fit.model.position(truth) - p).abs() < 1e-6);
        }
        assert!(fit.rms_dioptres < 1e-9);
        // Sampled points reproduce the model through the calibration's monotone cubic.
        let cal = Calibration::new(fit.sample_points((0, 4000), 24)).unwrap();
        let (lo, hi) = fit.covered_positions((0, 4000));
        assert!(lo < pts[4].lens_position_steps && hi > pts[0].lens_position_steps);
        for p in (lo.ceil() as i64..hi as i64).step_by(37) {
            let z = cal.focus_for(p).unwrap();
            let truth = 1.0 / thin_dioptres(p as f64, 25.4, 1030.0);
            assert!(((z - truth) / truth).abs() < 2e-4, "{p}: {z} vs {truth}");
        }
    }

    #[test]
    fn bad_calibrations_are_refused_with_the_reason() {
        let pts = measured(&[0.35, 0.6, 1.0, 1.7, 3.0], 25.0, 1000.0);
        assert_eq!(
            fit_focus_model(&pts[..3], 1.0),
            Err(CalibrateError::TooFewPoints(3))
        );
        // A distance typed wrong (1.7 → 0.8 m): order broken.
        let mut swapped = pts.clone();
        swapped[3].focus_distance_m = 0.8;
        assert!(matches!(
            fit_focus_model(&swapped, 1.0),
            Err(CalibrateError::NotMonotonic(_))
        ));
        // 1.0 m measured as 1.1 m: monotone still, but 5–10 % off the model.
        let mut off = pts.clone();
        off[2].focus_distance_m = 1.1;
        match fit_focus_model(&off, 1.0) {
            Err(CalibrateError::Residuals(m)) => assert!(m.contains("off the fitted"), "{m}"),
            other => panic!("{other:?}"),
        }
        // Noise of 0.05 % passes and predicts an error of that order.
        let mut noisy = pts.clone();
        for (k, p) in noisy.iter_mut().enumerate() {
            p.focus_distance_m *= 1.0 + 5e-4 * if k % 2 == 0 { 1.0 } else { -1.0 };
        }
        let fit = fit_focus_model(&noisy, 1.0).unwrap();
        let e = fit.predicted_error_percent(pts[2].lens_position_steps);
        assert!(e > 0.005 && e < 0.2, "{e}");
    }

    fn gaussian_sweep(centre: f64, width: f64) -> Sweep {
        let mut s = Sweep::new((0, 4000)).unwrap();
        while let Some(batch) = s.next_batch() {
            for p in batch {
                let v = 1e-4 + (-(((p as f64) - centre) / width).powi(2)).exp();
                s.record(p, v);
            }
        }
        s
    }

    #[test]
    fn a_sweep_finds_a_peak_to_a_fraction_of_a_step() {
        for centre in [211.3, 1234.9, 2702.05] {
            let s = gaussian_sweep(centre, 60.0);
            assert!(s.samples().len() <= 17 + 2 * 9);
            let peak = fit_peak(s.samples(), 4.0 * s.spacing()).unwrap();
            assert!(
                (peak.lens_position_steps - centre).abs() < 0.05,
                "{centre}: {peak:?}"
            );
            assert!(peak.contrast > 100.0);
        }
        // Flat (no texture): refused.
        let mut flat = Sweep::new((0, 4000)).unwrap();
        while let Some(batch) = flat.next_batch() {
            for p in batch {
                flat.record(p, 1.0 + 1e-3 * ((p * 7919) % 13) as f64);
            }
        }
        let e = fit_peak(flat.samples(), 4.0 * flat.spacing()).unwrap_err();
        assert!(e.contains("median"), "{e}");
        // Beyond the travel's end: refused.
        let s = gaussian_sweep(-300.0, 200.0);
        let e = fit_peak(s.samples(), 4.0 * s.spacing()).unwrap_err();
        assert!(e.contains("end of the travel"), "{e}");
    }

    #[test]
    fn band_energy_falls_with_blur_and_ignores_exposure() {
        let (w, h) = (96, 64);
        let mut state = 12345u64;
        let noise: Vec<f32> = (0..w * h)
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
                0.2 + 0.6 * ((state >> 40) as f32 / (1u64 << 24) as f32)
            })
            .collect();
        let blur = |src: &[f32]| -> Vec<f32> {
            let mut out = src.to_vec();
            for y in 1..h - 1 {
                for x in 1..w - 1 {
                    let mut s = 0.0;
                    for dy in 0..3 {
                        for dx in 0..3 {
                            s += src[(y + dy - 1) * w + x + dx - 1];
                        }
                    }
                    out[y * w + x] = s / 9.0;
                }
            }
            out
        };
        let sharp = band_energy(&noise, w, h);
        let once = band_energy(&blur(&noise), w, h);
        let twice = band_energy(&blur(&blur(&noise)), w, h);
        assert!(sharp > once && once > twice, "{sharp} {once} {twice}");
        let darker: Vec<f32> = noise.iter().map(|v| 0.5 * v).collect();
        assert!((band_energy(&darker, w, h) / sharp - 1.0).abs() < 1e-6);
    }

    #[test]
    fn breathing_fit_recovers_a_quadratic_log_magnification() {
        let truth = BreathingModel {
            k1: 0.05,
            k2: -0.01,
            travel: (0, 4000),
        };
        let sweeps: Vec<BreathingSweep> = [300i64, 1200, 2500, 3600]
            .iter()
            .map(|&r| BreathingSweep {
                reference_steps: r,
                log_scale: [-150i64, -60, 60, 150]
                    .iter()
                    .map(|d| {
                        let p = r + d;
                        (
                            p,
                            (truth.magnification(p as f64) / truth.magnification(r as f64)).ln(),
                        )
                    })
                    .collect(),
            })
            .collect();
        let fit = fit_breathing(&sweeps, (0, 4000)).unwrap();
        assert!((fit.k1 - truth.k1).abs() < 1e-9 && (fit.k2 - truth.k2).abs() < 1e-9);
        // One sweep only: linear.
        let one = fit_breathing(&sweeps[..1], (0, 4000)).unwrap();
        assert_eq!(one.k2, 0.0);
        assert!(fit_breathing(&[], (0, 4000)).is_none());
    }

    #[test]
    fn calibration_file_round_trips() {
        let pts = measured(&[0.35, 0.6, 1.0, 1.7, 3.0], 25.0, 1000.0);
        let fit = fit_focus_model(&pts, 1.0).unwrap();
        let file = CalibrationFile {
            schema: CALIBRATION_SCHEMA,
            points: fit.sample_points((0, 4000), 16),
            breathing: BreathingModel {
                k1: 0.1,
                k2: 0.0,
                travel: (0, 4000),
            }
            .sample_points(9),
            model: fit.model,
            measured: fit.points.clone(),
        };
        let back = CalibrationFile::from_toml(&file.to_toml()).unwrap();
        assert_eq!(back, file);
        let cal = back.calibration().unwrap();
        assert!(cal.magnification_at(2000).is_some());
        let wrong = file.to_toml().replace("schema = 1", "schema = 9");
        assert!(CalibrationFile::from_toml(&wrong)
            .unwrap_err()
            .contains("schema 9"));
    }
}

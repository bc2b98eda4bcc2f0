//! The paper's light-field path (Sec. III-B-1, eqs. 2–8): the focus stack as projections of a
//! 4D light field, its reconstruction by Fourier filtered back-projection and Landweber.
//!
//! **Geometry (eq. 2).** A ray through lens point u (mm, on the aperture of diameter D) and
//! reference-plane point x (sensor distance s₀) meets the plane s at x_s = (s/s₀)·x + (1 − s/s₀)·u.
//! Registration divides frame coordinates by s/s₀ (the breathing scale), so in the registered
//! frame i that ray lands at x + (s₀/s_i − 1)·u. With the view L_u(x) = L(x, u) on the
//! reference plane, the registered frame is the aperture average
//! E_i(x) = mean_u L_u(x − (s₀/s_i − 1)·u/pitch) (pixels). Views are taken on an A×A grid of
//! aperture positions o·D (o = view offset as a fraction of the aperture); frame i shifts view o
//! by o·κ_i pixels with the *slope* κ_i = (s₀/s_i − 1)·D/pitch = (1/scale_i − 1)·D/pitch. For a
//! shift-and-add stack (HCI) with refocus disparity d_i per view step over an n-view grid,
//! κ_i = n·d_i (and o = (c − m)/n). A scene point of slope κ is in focus in frames with κ_i = κ;
//! 1/z is affine in κ (thin lens: 1/z = 1/z₀ − κ/(s₀·D)·pitch), which gives depth (eq. 12).
//!
//! **Operators.** Shifts are exact sub-pixel FFT-phase shifts on a padded grid of odd size (no
//! Nyquist bin, so real images stay real), hence P and Pᵀ are diagonal in frequency: at ω,
//! Ê_i = Σ_v w_v e^{−iω·o_v κ_i} L̂_v and (Pᵀ E)^_v = w_v Σ_i e^{+iω·o_v κ_i} Ê_i, with w_v the
//! view's share of the aperture ([`disc_weights`]; 1/V for a shift-and-add stack). Everything
//! (FBP, Landweber) runs on the half-plane of frequencies, with no FFT per iteration.

use rayon::prelude::*;
use rustfft::num_complex::Complex32;
use serde::Serialize;

use super::fft::{odd_fft_size, omega, Fft2};
use super::{
    check_frame, disparity, finish_output, nlmeans, FrameSource, Output, Params, Progress,
    ReconstructError, StackGeometry, Timer, Window,
};

/// Parameters of the light-field reconstruction.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LightfieldParams {
    /// A: the light field has A×A views.
    pub views_per_side: usize,
    /// Landweber iterations after FBP (paper: 8).
    pub iterations: usize,
    /// View spacing as a fraction of the aperture; None = 1/A (views tile the aperture).
    pub view_spacing: Option<f64>,
    /// Relaxation α_n of eq. 8 (paper: 2; convergent for 0 < α < 2 with the weights below).
    /// 1.9 by default: as fast as the paper's on the weakly determined components that carry
    /// the parallax, without its undamped oscillation of the strongest (α = 2 reflects them).
    pub relaxation: f32,
    /// Apply the sinusoidal window cos(ωx/2)·cos(ωy/2) to each Landweber correction.
    pub sine_window: bool,
}

impl Default for LightfieldParams {
    fn default() -> Self {
        LightfieldParams {
            views_per_side: 5,
            iterations: 8,
            view_spacing: None,
            relaxation: 1.9,
            sine_window: false,
        }
    }
}

pub use super::views::LightField;

/// View offsets (aperture fractions), each view's share of the aperture, and frame slopes κ_i
/// (px per aperture) of a stack.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Geometry {
    pub offsets: Vec<f32>,
    /// Light share w_v of each view (row-major, Σ w_v = 1): the area of the aperture inside the
    /// view's cell of the grid. A lens has a round aperture (diameter D = f/N), so the corner
    /// cells of the square grid carry less light and the model's blur is the lens's disc, not
    /// a square; a shift-and-add stack (HCI) averages its square grid of views, w_v = 1/V.
    pub weights: Vec<f32>,
    pub slopes: Vec<f32>,
}

/// Fraction of a disc of diameter 1 (centred at 0) inside each cell of width `spacing` centred
/// at `offsets` (row-major over the grid), normalised to sum 1; subsampled 32×32 per cell.
/// With views spanning more than the disc (spacing > 1/A) cells may get weight 0.
pub fn disc_weights(offsets: &[f32], spacing: f32) -> Vec<f32> {
    const SUB: usize = 32;
    let a = offsets.len();
    let mut w = vec![0f32; a * a];
    for (b, &oy) in offsets.iter().enumerate() {
        for (c, &ox) in offsets.iter().enumerate() {
            let mut inside = 0usize;
            for sy in 0..SUB {
                let y = oy + spacing * ((sy as f32 + 0.5) / SUB as f32 - 0.5);
                for sx in 0..SUB {
                    let x = ox + spacing * ((sx as f32 + 0.5) / SUB as f32 - 0.5);
                    if x * x + y * y <= 0.25 {
                        inside += 1;
                    }
                }
            }
            w[b * a + c] = inside as f32;
        }
    }
    let total: f32 = w.iter().sum();
    if total > 0.0 {
        w.iter_mut().for_each(|v| *v /= total);
    } else {
        w.iter_mut().for_each(|v| *v = 1.0 / (a * a) as f32);
    }
    w
}

impl Geometry {
    pub fn from_stack(g: &StackGeometry, p: &LightfieldParams) -> Self {
        let a = p.views_per_side.max(1);
        let spacing = p.view_spacing.unwrap_or(1.0 / a as f64);
        let m = (a as f64 - 1.0) / 2.0;
        let offsets: Vec<f32> = (0..a).map(|k| ((k as f64 - m) * spacing) as f32).collect();
        let shift_and_add = g.lightfield_views_per_side.is_some()
            && g.frames.iter().all(|f| f.disparity_px.is_some());
        let slopes = g
            .frames
            .iter()
            .map(|f| match (f.disparity_px, g.lightfield_views_per_side) {
                (Some(d), Some(n)) => (d * n as f64) as f32,
                _ => ((1.0 / f.scale - 1.0) * g.aperture_mm * 1000.0 / g.pixel_pitch_um) as f32,
            })
            .collect();
        let weights = if shift_and_add {
            vec![1.0 / (a * a) as f32; a * a]
        } else {
            disc_weights(&offsets, spacing as f32)
        };
        Geometry {
            offsets,
            weights,
            slopes,
        }
    }

    pub fn views(&self) -> usize {
        self.offsets.len() * self.offsets.len()
    }

    /// Largest shift (px) any view sees in any frame.
    pub fn max_shift_px(&self) -> f32 {
        let o = self.offsets.iter().fold(0f32, |a, v| a.max(v.abs()));
        let k = self.slopes.iter().fold(0f32, |a, v| a.max(v.abs()));
        o * k
    }
}

/// P and Pᵀ on a padded `w×h` grid (odd sizes), half-plane of frequencies (rows 0..=h/2).
pub struct Operator {
    pub w: usize,
    pub h: usize,
    pub rows: usize,
    a: usize,
    n: usize,
    /// e^{−i ωx o_a κ_i}, index [(i·w + kx)·a + a_idx].
    ax: Vec<Complex32>,
    /// e^{−i ωy o_b κ_i}, index [(i·rows + ky)·a + b_idx].
    ay: Vec<Complex32>,
    /// Light share w_v of each view (Σ = 1).
    wv: Vec<f32>,
    fft: Fft2,
}

impl Operator {
    pub fn new(geo: &Geometry, w: usize, h: usize) -> Self {
        let a = geo.offsets.len();
        let n = geo.slopes.len();
        let rows = h / 2 + 1;
        let mut ax = Vec::with_capacity(n * w * a);
        let mut ay = Vec::with_capacity(n * rows * a);
        for &k in &geo.slopes {
            for kx in 0..w {
                let o = omega(kx, w);
                for &off in &geo.offsets {
                    ax.push(Complex32::from_polar(1.0, -o * off * k));
                }
            }
            for ky in 0..rows {
                let o = omega(ky, h);
                for &off in &geo.offsets {
                    ay.push(Complex32::from_polar(1.0, -o * off * k));
                }
            }
        }
        Operator {
            w,
            h,
            rows,
            a,
            n,
            ax,
            ay,
            wv: geo.weights.clone(),
            fft: Fft2::new(w, h),
        }
    }

    pub fn views(&self) -> usize {
        self.a * self.a
    }
    pub fn frames(&self) -> usize {
        self.n
    }
    pub fn freqs(&self) -> usize {
        self.rows * self.w
    }
    /// Light share of each view.
    pub fn weights(&self) -> &[f32] {
        &self.wv
    }

    /// Frames from views at frequency index f (x: V values, out: N values).
    #[inline]
    fn p_at(&self, f: usize, x: &[Complex32], out: &mut [Complex32]) {
        let (kx, ky) = (f % self.w, f / self.w);
        let a = self.a;
        for (i, o) in out.iter_mut().enumerate() {
            let axr = &self.ax[(i * self.w + kx) * a..(i * self.w + kx + 1) * a];
            let ayr = &self.ay[(i * self.rows + ky) * a..(i * self.rows + ky + 1) * a];
            let mut acc = Complex32::default();
            for (b, &py) in ayr.iter().enumerate() {
                let row = &x[b * a..(b + 1) * a];
                let wr = &self.wv[b * a..(b + 1) * a];
                let mut s = Complex32::default();
                for ((&px, &v), &wv) in axr.iter().zip(row).zip(wr) {
                    s += px * v * wv;
                }
                acc += py * s;
            }
            *o = acc;
        }
    }

    /// Views from frames at frequency index f (adjoint of [`Self::p_at`]).
    #[inline]
    fn pt_at(&self, f: usize, e: &[Complex32], out: &mut [Complex32]) {
        let (kx, ky) = (f % self.w, f / self.w);
        let a = self.a;
        out.iter_mut().for_each(|v| *v = Complex32::default());
        for (i, &ei) in e.iter().enumerate() {
            let axr = &self.ax[(i * self.w + kx) * a..(i * self.w + kx + 1) * a];
            let ayr = &self.ay[(i * self.rows + ky) * a..(i * self.rows + ky + 1) * a];
            for (b, &py) in ayr.iter().enumerate() {
                let t = py.conj() * ei;
                let row = &mut out[b * a..(b + 1) * a];
                for (o, &px) in row.iter_mut().zip(axr) {
                    *o += px.conj() * t;
                }
            }
        }
        for (o, &wv) in out.iter_mut().zip(&self.wv) {
            *o *= wv;
        }
    }

    /// Half-plane spectrum of a real padded image.
    pub fn spectrum(&self, img: &[f32]) -> Vec<Complex32> {
        let full = self.fft.forward_real(img);
        full[..self.rows * self.w].to_vec()
    }

    /// Real image from a half-plane spectrum (Hermitian completion, inverse FFT).
    pub fn image(&self, half: &[Complex32]) -> Vec<f32> {
        let (w, h) = (self.w, self.h);
        let mut full = vec![Complex32::default(); w * h];
        full[..self.rows * w].copy_from_slice(half);
        for ky in self.rows..h {
            let src = h - ky;
            for kx in 0..w {
                full[ky * w + kx] = half[src * w + (w - kx) % w].conj();
            }
        }
        self.fft.inverse(&mut full);
        full.iter().map(|c| c.re).collect()
    }

    /// Spatial P: V padded views → N padded frames.
    pub fn forward(&self, views: &[Vec<f32>]) -> Vec<Vec<f32>> {
        let x = interleave(&views.iter().map(|v| self.spectrum(v)).collect::<Vec<_>>());
        let mut e = vec![Complex32::default(); self.freqs() * self.n];
        let (v, n) = (self.views(), self.n);
        e.par_chunks_mut(n)
            .zip(x.par_chunks(v))
            .enumerate()
            .for_each(|(f, (o, xv))| self.p_at(f, xv, o));
        deinterleave(&e, n).iter().map(|s| self.image(s)).collect()
    }

    /// Spatial Pᵀ: N padded frames → V padded views.
    pub fn adjoint(&self, frames: &[Vec<f32>]) -> Vec<Vec<f32>> {
        let e = interleave(&frames.iter().map(|v| self.spectrum(v)).collect::<Vec<_>>());
        let (v, n) = (self.views(), self.n);
        let mut x = vec![Complex32::default(); self.freqs() * v];
        x.par_chunks_mut(v)
            .zip(e.par_chunks(n))
            .enumerate()
            .for_each(|(f, (o, ev))| self.pt_at(f, ev, o));
        deinterleave(&x, v).iter().map(|s| self.image(s)).collect()
    }
}

/// [k][f] → [f][k].
fn interleave(planes: &[Vec<Complex32>]) -> Vec<Complex32> {
    let k = planes.len();
    let nf = planes.first().map_or(0, |p| p.len());
    let mut out = vec![Complex32::default(); nf * k];
    out.par_chunks_mut(k).enumerate().for_each(|(f, o)| {
        for (j, p) in planes.iter().enumerate() {
            o[j] = p[f];
        }
    });
    out
}

/// [f][k] → [k][f].
fn deinterleave(x: &[Complex32], k: usize) -> Vec<Vec<Complex32>> {
    (0..k)
        .into_par_iter()
        .map(|j| x.iter().skip(j).step_by(k).copied().collect())
        .collect()
}

/// FBP filter (discretised eq. 6): the separable |ω1||ω2| ramp, each factor affine from 1 at
/// DC to √V at the band edge. The per-view normalisation 1/(N·w_v) (the inverse of Pᵀ's DC
/// gain, see [`view_scale`]) comes on top, so that a constant scene is reproduced exactly.
fn fbp_ramp(wx: f32, wy: f32, v: usize) -> f32 {
    let r = (v as f32).sqrt() - 1.0;
    let pi = std::f32::consts::PI;
    (1.0 + r * wx.abs() / pi) * (1.0 + r * wy.abs() / pi)
}

/// SIRT column normalisation V⁻¹ of eq. 8: view v's column of P sums to N·w_v at DC (rows sum
/// to Σ w_v = 1, so W = I). Views with no light (w_v = 0) are not updated.
fn view_scale(weights: &[f32], n: usize) -> Vec<f32> {
    weights
        .iter()
        .map(|&w| if w > 0.0 { 1.0 / (n as f32 * w) } else { 0.0 })
        .collect()
}

/// Result of [`solve`]: half-plane view spectra [f][v] and the per-iteration log.
pub struct Solution {
    pub x: Vec<Complex32>,
    pub log: Vec<serde_json::Value>,
}

/// FBP then `iterations` Landweber steps (eq. 8) X ← X + α·V⁻¹·Aᵀ·W·(B − AX) with the SIRT
/// weights W = diag(1/row sums) = I and V = diag(column sums) = diag(N·w_v), optionally windowed.
/// `b` holds the frames' half-plane spectra [f][i]. Logs the relative residual ‖B − AX‖/‖B‖
/// per iteration and, through `centre_gradient`, the average gradient of the centre view.
pub fn solve(
    op: &Operator,
    b: &[Complex32],
    p: &LightfieldParams,
    centre_gradient: &mut dyn FnMut(&[Complex32]) -> Option<f64>,
    progress: &mut dyn FnMut(usize),
) -> Solution {
    let (v, n, w) = (op.views(), op.frames(), op.w);
    let mut x = vec![Complex32::default(); op.freqs() * v];
    let scale = view_scale(op.weights(), n);
    // FBP.
    x.par_chunks_mut(v)
        .zip(b.par_chunks(n))
        .enumerate()
        .for_each(|(f, (xv, bv))| {
            op.pt_at(f, bv, xv);
            let g = fbp_ramp(omega(f % w, w), omega(f / w, op.h), v);
            xv.iter_mut().zip(&scale).for_each(|(c, s)| *c *= g * s);
        });
    let b_norm: f64 = b
        .par_iter()
        .map(|c| c.norm_sqr() as f64)
        .sum::<f64>()
        .max(1e-30);
    let residual = |x: &[Complex32]| -> f64 {
        let r: f64 = x
            .par_chunks(v)
            .zip(b.par_chunks(n))
            .enumerate()
            .map_init(
                || vec![Complex32::default(); n],
                |e, (f, (xv, bv))| {
                    op.p_at(f, xv, e);
                    e.iter()
                        .zip(bv)
                        .map(|(a, b)| (b - a).norm_sqr() as f64)
                        .sum::<f64>()
                },
            )
            .sum();
        (r / b_norm).sqrt()
    };
    let mut log = vec![serde_json::json!({
        "iteration": 0,
        "stage": "fbp",
        "average_gradient_centre_view": centre_gradient(&x),
    })];
    for it in 1..=p.iterations {
        progress(it);
        // One pass per iteration: the residual B − AX this step computes anyway is the
        // previous iterate's, logged there (the last one is computed once after the loop).
        let r: f64 = x
            .par_chunks_mut(v)
            .zip(b.par_chunks(n))
            .enumerate()
            .map_init(
                || (vec![Complex32::default(); n], vec![Complex32::default(); v]),
                |(e, c), (f, (xv, bv))| {
                    op.p_at(f, xv, e);
                    let mut r2 = 0f64;
                    for (e, b) in e.iter_mut().zip(bv) {
                        *e = b - *e;
                        r2 += e.norm_sqr() as f64;
                    }
                    op.pt_at(f, e, c);
                    let win = if p.sine_window {
                        (omega(f % w, w) / 2.0).cos() * (omega(f / w, op.h) / 2.0).cos()
                    } else {
                        1.0
                    };
                    let s = p.relaxation * win;
                    xv.iter_mut()
                        .zip(c.iter())
                        .zip(&scale)
                        .for_each(|((x, c), v)| *x += c * (s * v));
                    r2
                },
            )
            .sum();
        if let Some(prev) = log.last_mut() {
            prev["relative_residual"] = serde_json::json!((r / b_norm).sqrt());
        }
        log.push(serde_json::json!({
            "iteration": it,
            "stage": "landweber",
            "average_gradient_centre_view": centre_gradient(&x),
        }));
    }
    if let Some(last) = log.last_mut() {
        last["relative_residual"] = serde_json::json!(residual(&x));
    }
    Solution { x, log }
}

/// Edge-replicated copy of `win` of `src` (w_src wide) into a `pw×ph` buffer at offset `m`.
fn pad(src: &[f32], sw: usize, sh: usize, pw: usize, ph: usize, m: usize) -> Vec<f32> {
    let mut out = vec![0f32; pw * ph];
    for y in 0..ph {
        let sy = (y as isize - m as isize).clamp(0, sh as isize - 1) as usize;
        for x in 0..pw {
            let sx = (x as isize - m as isize).clamp(0, sw as isize - 1) as usize;
            out[y * pw + x] = src[sy * sw + sx];
        }
    }
    out
}

/// The light-field pipeline: frames → (FBP, Landweber) light field → disparity (block matching,
/// label, TV) → depth (eq. 12) → NL-means → all-in-focus (eq. 13).
pub fn run_pipeline(
    src: &dyn FrameSource,
    params: &Params,
    win: Window,
    progress: Progress,
) -> Result<Output, ReconstructError> {
    let g = src.geometry();
    let p = &params.lightfield;
    if p.views_per_side == 0 || p.views_per_side.is_multiple_of(2) {
        return Err(ReconstructError::Param(format!(
            "lightfield.views_per_side must be odd (3, 5, 7, 9), got {}",
            p.views_per_side
        )));
    }
    let geo = Geometry::from_stack(g, p);
    let n = g.frames.len();
    let mut timer = Timer::new();
    let margin = geo.max_shift_px().ceil() as usize + 4;
    let (pw, ph) = (
        odd_fft_size(win.width + 2 * margin),
        odd_fft_size(win.height + 2 * margin),
    );
    let op = Operator::new(&geo, pw, ph);
    // Stream the frames: registered luma of the window → padded → half-plane spectrum.
    let mut frames = Vec::with_capacity(n);
    let mut spectra = Vec::with_capacity(n);
    let mut grads = Vec::with_capacity(n);
    let mut load_s = 0.0;
    for k in 0..n {
        progress("load frames", k, n);
        let t = std::time::Instant::now();
        let img = src.load(k)?;
        check_frame(g, k, &img)?;
        load_s += t.elapsed().as_secs_f64();
        frames.push(img);
    }
    // The views' disparities stay the optics' (eq. 8 is about defocus, not magnification);
    // only the resampling to the reference grid uses the measured warps.
    let (registered, registration) = super::register_frames(g, &frames, &params.registration);
    let warps = registered.warps();
    timer.lap("register");
    for (k, (warp, img)) in warps.iter().zip(&frames).enumerate() {
        progress("project frames", k, n);
        let mut luma = vec![0f32; win.len()];
        warp.luma_into(
            img,
            win.y0..win.y0 + win.height,
            win.x0..win.x0 + win.width,
            &mut luma,
        );
        grads.push(super::allfocus::average_gradient(
            &luma, win.width, win.height,
        ));
        spectra.push(op.spectrum(&pad(&luma, win.width, win.height, pw, ph, margin)));
    }
    let b = interleave(&spectra);
    drop(spectra);
    timer.lap("frame_spectra");
    let v = op.views();
    let centre = v / 2;
    let crop = |img: &[f32]| -> Vec<f32> {
        let mut o = Vec::with_capacity(win.len());
        for y in 0..win.height {
            o.extend_from_slice(
                &img[(y + margin) * pw + margin..(y + margin) * pw + margin + win.width],
            );
        }
        o
    };
    let mut centre_gradient = |x: &[Complex32]| -> Option<f64> {
        let s: Vec<Complex32> = x.iter().skip(centre).step_by(v).copied().collect();
        let img = crop(&op.image(&s));
        Some(super::allfocus::average_gradient(
            &img, win.width, win.height,
        ))
    };
    let iters = p.iterations;
    let sol = solve(&op, &b, p, &mut centre_gradient, &mut |i| {
        progress("landweber", i, iters)
    });
    drop(b);
    timer.lap("fbp_landweber");
    progress("views", 0, 1);
    let views: Vec<Vec<f32>> = deinterleave(&sol.x, v)
        .iter()
        .map(|s| crop(&op.image(s)))
        .collect();
    drop(sol.x);
    let lf = LightField {
        views_per_side: p.views_per_side,
        width: win.width,
        height: win.height,
        offsets: geo.offsets.clone(),
        weights: geo.weights.clone(),
        views,
    };
    timer.lap("views");
    progress("disparity", 0, 1);
    let kmin = geo.slopes.iter().fold(f32::INFINITY, |a, &b| a.min(b));
    let kmax = geo.slopes.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    let disp = disparity::estimate(&lf, kmin, kmax, &params.disparity);
    timer.lap("disparity");
    // Depth from disparity (eq. 12): 1/z affine in the slope, fitted on the frames.
    let (a0, a1) = affine_fit(
        &geo.slopes.iter().map(|&k| k as f64).collect::<Vec<_>>(),
        &g.dioptres(),
    );
    let dio_raw: Vec<f32> = disp
        .slope
        .iter()
        .map(|&k| (a0 + a1 * k as f64) as f32)
        .collect();
    progress("nl-means", 0, 1);
    let dio = nlmeans::denoise(&dio_raw, win.width, win.height, &params.nlmeans);
    timer.lap("nlmeans");
    let log = serde_json::json!({
        "lightfield": {
            "geometry": geo,
            "padded_grid": [pw, ph],
            "iterations": sol.log,
        },
        "disparity": disp.log,
        "dioptres_from_slope": [a0, a1],
    });
    let mut out = finish_output(
        &registered,
        win,
        &frames,
        &dio,
        &dio,
        disp.confidence,
        grads,
        timer,
        load_s,
        log,
        Some(lf),
        progress,
    )?;
    out.registration = registration;
    Ok(out)
}

/// Least-squares y = a + b·x.
pub fn affine_fit(x: &[f64], y: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let (sx, sy) = (x.iter().sum::<f64>(), y.iter().sum::<f64>());
    let sxx: f64 = x.iter().map(|v| v * v).sum();
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| a * b).sum();
    let den = n * sxx - sx * sx;
    if den.abs() < 1e-300 {
        return (sy / n.max(1.0), 0.0);
    }
    let b = (n * sxy - sx * sy) / den;
    ((sy - b * sx) / n, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 33) as f32 / (1u64 << 31) as f32) - 0.5
            })
            .collect()
    }

    fn geo() -> Geometry {
        Geometry {
            offsets: vec![-0.2, 0.0, 0.2],
            weights: disc_weights(&[-0.2, 0.0, 0.2], 0.4),
            slopes: vec![-7.3, -2.0, 0.0, 3.1],
        }
    }

    #[test]
    fn adjoint_is_exact() {
        let (w, h) = (15, 21);
        let op = Operator::new(&geo(), w, h);
        let x: Vec<Vec<f32>> = (0..9).map(|k| rand_vec(w * h, k)).collect();
        let y: Vec<Vec<f32>> = (0..4).map(|k| rand_vec(w * h, 100 + k)).collect();
        let px = op.forward(&x);
        let pty = op.adjoint(&y);
        let dot = |a: &[Vec<f32>], b: &[Vec<f32>]| -> f64 {
            a.iter()
                .zip(b)
                .map(|(u, v)| {
                    u.iter()
                        .zip(v)
                        .map(|(p, q)| (*p as f64) * (*q as f64))
                        .sum::<f64>()
                })
                .sum()
        };
        let (l, r) = (dot(&px, &y), dot(&x, &pty));
        assert!((l - r).abs() <= 1e-5 * l.abs().max(r.abs()), "{l} vs {r}");
    }

    #[test]
    fn forward_of_a_lambertian_plane_is_refocusing() {
        // Views of a plane at slope κ = 3.1: view o shows the centre image shifted by −o·κ. The
        // frame with κ_i = κ is that image in focus; others are blurred.
        let (w, h) = (25, 15);
        let g = geo();
        let op = Operator::new(&g, w, h);
        let centre = rand_vec(w * h, 5);
        let spec = op.spectrum(&centre);
        let mut views = Vec::new();
        for &oy in &g.offsets {
            for &ox in &g.offsets {
                let mut s = spec.clone();
                for (f, c) in s.iter_mut().enumerate() {
                    let (wx, wy) = (omega(f % w, w), omega(f / w, h));
                    *c *= Complex32::from_polar(1.0, (wx * ox + wy * oy) * 3.1);
                }
                views.push(op.image(&s));
            }
        }
        let frames = op.forward(&views);
        let err = |a: &[f32]| {
            a.iter()
                .zip(&centre)
                .map(|(p, q)| (p - q).abs())
                .fold(0f32, f32::max)
        };
        assert!(err(&frames[3]) < 1e-4, "{}", err(&frames[3]));
        assert!(err(&frames[0]) > 0.05);
    }

    #[test]
    fn disc_weights_are_the_aperture_area_per_view() {
        let off: Vec<f32> = (0..5).map(|k| (k as f32 - 2.0) * 0.2).collect();
        let w = disc_weights(&off, 0.2);
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        // Inner cells lie wholly inside the disc: area 0.04 of π/4.
        let inner = 0.04 / (std::f32::consts::PI / 4.0);
        assert!((w[12] - inner).abs() < 0.01 * inner, "{}", w[12]);
        assert!((w[6] - inner).abs() < 0.01 * inner, "{}", w[6]);
        // Corner cells [0.3, 0.5]² are mostly outside; the grid is symmetric.
        assert!(w[0] < 0.2 * w[12], "{}", w[0]);
        for (i, j) in [(0, 4), (0, 20), (0, 24), (1, 5), (7, 17)] {
            assert!((w[i] - w[j]).abs() < 1e-6, "{i} {j}");
        }
        // Views beyond the disc carry no light.
        let wide = disc_weights(&[-0.6, 0.0, 0.6], 0.2);
        assert_eq!(wide[0], 0.0);
        assert!(wide[4] > 0.0);
    }

    #[test]
    fn fbp_reproduces_a_constant_scene_with_disc_weights() {
        let (w, h) = (15, 11);
        let g = geo();
        let op = Operator::new(&g, w, h);
        let frames: Vec<Vec<f32>> = (0..4).map(|_| vec![0.6; w * h]).collect();
        let b = interleave(&frames.iter().map(|f| op.spectrum(f)).collect::<Vec<_>>());
        let p = LightfieldParams {
            views_per_side: 3,
            iterations: 0,
            ..LightfieldParams::default()
        };
        let sol = solve(&op, &b, &p, &mut |_| None, &mut |_| {});
        for view in deinterleave(&sol.x, 9) {
            let img = op.image(&view);
            assert!(
                img.iter().all(|v| (v - 0.6).abs() < 1e-4),
                "{:?}",
                &img[..3]
            );
        }
    }

    #[test]
    fn landweber_reduces_the_residual() {
        let (w, h) = (21, 15);
        let op = Operator::new(&geo(), w, h);
        let frames: Vec<Vec<f32>> = (0..4).map(|k| rand_vec(w * h, 40 + k)).collect();
        let b = interleave(&frames.iter().map(|f| op.spectrum(f)).collect::<Vec<_>>());
        let p = LightfieldParams {
            views_per_side: 3,
            iterations: 6,
            ..LightfieldParams::default()
        };
        let sol = solve(&op, &b, &p, &mut |_| None, &mut |_| {});
        let r: Vec<f64> = sol
            .log
            .iter()
            .map(|l| l["relative_residual"].as_f64().unwrap())
            .collect();
        assert!(r.windows(2).all(|w| w[1] <= w[0] + 1e-9), "{r:?}");
        assert!(r[6] < 0.7 * r[0], "{r:?}");
    }
}

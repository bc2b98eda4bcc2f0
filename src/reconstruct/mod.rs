//! Downlink: depth, all-in-focus image and light field from a registered focus stack.
//!
//! Two paths share registration ([`register`]) and the all-in-focus rule ([`allfocus`], eq. 13):
//! - [`Method::Direct`] (default, fast): focus measure per registered frame, streaming argmax
//!   with sub-frame refinement in dioptres, confidence, edge-aware regularisation ([`direct`]).
//! - [`Method::Lightfield`] (the paper, Sec. III-B): 4D light field from the stack by FBP and
//!   Landweber ([`lightfield`], eqs. 2–8), block-matching disparity with label and TV terms
//!   ([`disparity`], eqs. 9–11), depth from disparity (eq. 12), NL-means ([`nlmeans`]).
//!
//! Everything here is pure: frames come from a [`FrameSource`] one at a time, results are plain
//! buffers.

pub mod allfocus;
pub mod direct;
pub mod disparity;
pub mod fft;
pub mod hci;
pub mod lightfield;
pub mod nlmeans;
pub mod register;
pub mod stream;
pub mod synth;
pub mod views;

use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;
use thiserror::Error;

use crate::imageio::{Image, ImageIoError};
use crate::stack::{Stack, StackError};

pub use direct::{FocusMeasure, PeakFit, Window};
use register::Warp;

/// Errors of the reconstruction.
#[derive(Debug, Error)]
pub enum ReconstructError {
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error(transparent)]
    Image(#[from] ImageIoError),
    #[error("frame {index}: {what}")]
    Frame { index: usize, what: String },
    #[error("region of interest {roi:?} does not overlap the {width}x{height} image")]
    Roi {
        roi: [usize; 4],
        width: usize,
        height: usize,
    },
    #[error("{0}")]
    Param(String),
    #[error("{path}: {reason}")]
    LightfieldManifest {
        path: std::path::PathBuf,
        reason: String,
    },
}

/// Geometry of one frame, as the algorithms need it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameGeometry {
    /// Distance in focus (m); in an order-only stack the reciprocal of its pseudo-dioptre
    /// (see [`StackGeometry::dioptres`]).
    pub focus_distance_m: f64,
    /// Place in the sweep of an order-only stack (0 = nearest), else `None`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub focus_index: Option<f64>,
    pub sensor_distance_mm: f64,
    /// Magnification relative to the reference frame.
    pub scale: f64,
    /// Translation (px) relative to the reference frame, after the magnification (zero unless
    /// registration by image measured one).
    pub shift_px: [f64; 2],
    /// Refocus disparity of a shift-and-add (light-field) stack, px per view step, when known.
    pub disparity_px: Option<f64>,
}

/// Camera and frame geometry of a stack, detached from the files.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StackGeometry {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub bit_depth: u8,
    pub principal_point_px: [f64; 2],
    pub pixel_pitch_um: f64,
    pub aperture_mm: f64,
    pub reference: usize,
    /// Frames near → far.
    pub frames: Vec<FrameGeometry>,
    /// Views per side of the grid a shift-and-add stack was made from (e.g. 9 for HCI).
    pub lightfield_views_per_side: Option<usize>,
    /// Only the frames' order is known: depth comes out in focus-index units.
    pub order_only: bool,
}

impl StackGeometry {
    pub fn from_stack(stack: &Stack) -> Result<Self, ReconstructError> {
        let lf = hci::LightfieldManifest::load_for(stack)?;
        let top = index_top(stack.frames.iter().filter_map(|f| f.focus_index));
        let frames = stack
            .frames
            .iter()
            .map(|f| FrameGeometry {
                focus_distance_m: match (f.focus_distance_m, f.focus_index) {
                    (Some(z), _) => z,
                    (None, Some(k)) => 1.0 / (top - k),
                    (None, None) => f64::NAN,
                },
                focus_index: f.focus_index,
                sensor_distance_mm: f.sensor_distance_mm,
                scale: f.scale,
                shift_px: [0.0, 0.0],
                disparity_px: lf
                    .as_ref()
                    .and_then(|m| m.disparity_of(&f.path, &stack.dir)),
            })
            .collect::<Vec<_>>();
        if let Some(m) = &lf {
            if frames.iter().any(|f| f.disparity_px.is_none()) {
                return Err(ReconstructError::LightfieldManifest {
                    path: stack.dir.join(hci::LIGHTFIELD_FILE),
                    reason: "every frame needs a disparity_px entry".into(),
                });
            }
            let _ = m;
        }
        Ok(StackGeometry {
            width: stack.camera.width_px,
            height: stack.camera.height_px,
            channels: stack.channels,
            bit_depth: stack.bit_depth,
            principal_point_px: stack.camera.principal_point_px,
            pixel_pitch_um: stack.camera.pixel_pitch_um,
            aperture_mm: stack.camera.aperture_mm(),
            reference: stack.reference,
            frames,
            lightfield_views_per_side: lf.map(|m| m.views_per_side),
            order_only: stack.order_only,
        })
    }

    /// Frame focus in dioptres (decreasing, frames near → far). In an order-only stack,
    /// pseudo-dioptres `top − focus_index` (top = largest index + 1): one unit per index unit,
    /// decreasing near → far and positive, so the direct path's peak fit, regularisation and
    /// all-in-focus blend run unchanged, and its "not beyond infinity focus" clamp sits one
    /// unit past the farthest frame. Physically this assumes the frames evenly spaced in
    /// dioptres (a lens stepped evenly); the depth is then affine in true dioptres.
    pub fn dioptres(&self) -> Vec<f64> {
        self.frames
            .iter()
            .map(|f| 1.0 / f.focus_distance_m)
            .collect()
    }

    pub fn warps(&self) -> Vec<Warp> {
        self.frames
            .iter()
            .map(|f| Warp {
                scale: f.scale,
                principal_point_px: self.principal_point_px,
                shift_px: f.shift_px,
            })
            .collect()
    }

    /// An order-only stack's depth map (pseudo-metres from [`reconstruct`]) in the manifest's
    /// focus-index units (with indices 0, 1, 2, …: the fractional place in the sweep, 0 = the
    /// nearest frame's focus); `None` for a metric stack.
    pub fn focus_index_map(&self, depth: &[f32]) -> Option<Vec<f32>> {
        if !self.order_only {
            return None;
        }
        let top = index_top(self.frames.iter().filter_map(|f| f.focus_index)) as f32;
        Some(depth.iter().map(|&z| top - 1.0 / z).collect())
    }

    /// Pinhole focal length of the reference frame in pixels (eq. 14): s₀ / pitch.
    pub fn focal_length_px(&self) -> f64 {
        self.frames[self.reference].sensor_distance_mm * 1000.0 / self.pixel_pitch_um
    }
}

/// One past the largest focus index (the pseudo-dioptre origin of an order-only stack).
fn index_top(indices: impl Iterator<Item = f64>) -> f64 {
    indices.fold(f64::NEG_INFINITY, f64::max) + 1.0
}

/// Where frames come from: a stack on disk, or memory (benchmarks, tests).
pub trait FrameSource: Sync {
    fn geometry(&self) -> &StackGeometry;
    /// Decode frame `i` (near → far order).
    fn load(&self, i: usize) -> Result<Image, ReconstructError>;
}

/// A stack directory as a frame source.
pub struct StackSource<'a> {
    pub stack: &'a Stack,
    pub geometry: StackGeometry,
}

impl<'a> StackSource<'a> {
    pub fn new(stack: &'a Stack) -> Result<Self, ReconstructError> {
        Ok(StackSource {
            geometry: StackGeometry::from_stack(stack)?,
            stack,
        })
    }
}

impl FrameSource for StackSource<'_> {
    fn geometry(&self) -> &StackGeometry {
        &self.geometry
    }
    fn load(&self, i: usize) -> Result<Image, ReconstructError> {
        Ok(self.stack.load_frame(i)?)
    }
}

/// Frames already in memory.
pub struct MemorySource {
    pub geometry: StackGeometry,
    pub frames: Vec<Image>,
}

impl FrameSource for MemorySource {
    fn geometry(&self) -> &StackGeometry {
        &self.geometry
    }
    fn load(&self, i: usize) -> Result<Image, ReconstructError> {
        self.frames
            .get(i)
            .cloned()
            .ok_or_else(|| ReconstructError::Frame {
                index: i,
                what: "no such frame".into(),
            })
    }
}

/// Which reconstruction to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Direct,
    Lightfield,
}

impl Method {
    /// Every value (the OpenAPI document lists them).
    pub const ALL: [Self; 2] = [Self::Direct, Self::Lightfield];
}

/// Parameters of the direct path.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DirectParams {
    pub measure: FocusMeasure,
    /// Focus-measure window radius (window = 2r+1 square).
    pub window_radius: usize,
    pub peak_fit: PeakFit,
    pub regularise: bool,
    /// Spatial scale of the edge-aware smoothing (px).
    pub sigma_spatial_px: f32,
    /// Range scale on the guide luma (0–1) of the edge-aware smoothing.
    pub sigma_range: f32,
    /// Each pixel weighs confidence^p in the depth smoothing, its robust passes and the
    /// surface fill: a pixel whose focus curve is noise gives way to a confident one (0.1
    /// against 0.6: 6:1 at p = 1, 36:1 at p = 2). p = 1 by measurement (1024×768, 17 frames;
    /// beyond 5 %, p = 2 → 1): tabletop 13.7 → 12.8 %, outdoor 21.7 → 20.6 %, slanted plane
    /// 1.4 → 1.3 %; HCI antinous MSE×100 34.7 → 32.5. At p = 2 a confident object's rim
    /// outweighs the weakly textured wall behind it across a faint luma edge, 10–20 px deep.
    /// p = 0.5, 0.75, 1.25 and 1.5 are each worse than 1 on two of the three; the
    /// tabletop's median rises a little at p = 1 (0.69 → 0.74 %).
    pub confidence_power: f32,
    /// Confidence ramp [lo, hi] of the map the all-in-focus image is read at: the depth map
    /// above `hi`; below `lo` an edge-aware fill at 8× coarser scale in which such pixels have
    /// no say, so that they take the depth of confident pixels on their surface (a flat brick
    /// takes its mortar's) and no flat patch reads a frame where a nearby edge is blurred.
    /// [0.25, 0.65] by measurement: all-in-focus PSNR outdoor 43.28 dB, slanted plane 40.95,
    /// tabletop 35.54 (per-pixel oracles 42.89, 40.76, 34.86).
    pub allfocus_confidence: [f32; 2],
    /// Passes of robust re-weighting after the first smoothing: a pixel whose own peak lies
    /// far from its smoothed surface (in frame steps, Cauchy weight 1/(1 + (Δ/step)²)) loses
    /// its say, and the map is smoothed again. A weighted mean is pulled by confident noise
    /// peaks; this makes the fill a robust (M-) estimate of the surface's depth.
    pub robust_passes: usize,
    /// A second, coarser focus measure run beside `measure`, at half resolution: where its
    /// peak is the more prominent (its confidence × `coarse_gain` above the fine one's), its
    /// depth and confidence are taken. Texture whose finest scale is lost in noise (the
    /// tabletop's wall near the end of the sweep: its smoothed SML varies by 25 % over the
    /// stack, its band energy 11×) still has contrast a few pixels up; fine texture (HCI, the
    /// outdoor facade at 5 m, whose blur changes by under a pixel per step) keeps the fine
    /// measure's precision. Band energy at half resolution, gain 0.4, by measurement (1024×768,
    /// 17 frames; beyond 5 % / median): slanted plane 3.4 → 1.9 % / 0.58 → 0.55 %, tabletop
    /// 31.1 → 24.8 % / 1.21 → 1.10 %, outdoor 23.4 → 23.4 % / 1.59 → 1.59 %, HCI antinous
    /// MSE×100 34.9 → 34.9, BadPix 27.5 → 27.5 %, for +75–130 ms (criterion, two runs); at full resolution it
    /// gave 1.7 %, 22.5 % and 24.0 % for +220 ms (+41 %). Gains 0.3 / 0.6 / 0.8 at half
    /// resolution: tabletop 25.4 / 25.4 / 25.9 %. `None`, or the fine measure itself: off.
    pub coarse_measure: Option<FocusMeasure>,
    /// Weight of the coarse measure's confidence against the fine one's (see above).
    pub coarse_gain: f32,
    /// Passes of the surface fill after the robust smoothing (0: off): a wide smoothing of
    /// the raw depth at the coarse level, each pass guided by the last one's depth (in frame
    /// steps) instead of the luma, that weakly confident pixels take
    /// ([`direct::surface_fill`]). The first smoothing stops at every luma edge, so a
    /// textured wall keeps its peak noise in blobs the size of its texture. By measurement
    /// (1024×768, 17 frames; median / beyond 5 %, off → 2 passes): tabletop 1.10 / 24.8 →
    /// 0.69 / 13.7 %, slanted plane 0.55 / 1.9 → 0.42 / 2.7 %, outdoor 1.59 / 23.4 → 1.31 /
    /// 23.2 %, lowtexture 45.8 → 44.8 %; HCI antinous MSE×100 34.9 → 34.8, BadPix 27.5 →
    /// 27.3 %; all-in-focus PSNR within 0.01 dB. One pass: tabletop 16.0 %, three: 13.1 %.
    /// At full resolution instead of the coarse level (and for every pixel, not only the
    /// weakly confident ones) it fattened the HCI bust's outline (MSE×100 42–45). Each cell
    /// fits a plane (first-order normalised convolution), so the border strip that magnified
    /// frames miss continues its surface's slope: with flat cells instead, slanted plane
    /// 1.4 → 2.7 %, outdoor 21.7 → 23.2 % beyond 5 % (tabletop 13.7 % either way).
    pub surface_passes: usize,
    /// Spatial scale of the surface fill (px; 16 / 64: tabletop 16.6 / 14.6 % beyond 5 %).
    pub surface_sigma_px: f32,
    /// Depth step (frames) the surface fill smooths across; larger steps stop it (0.25 /
    /// 0.7: tabletop 16.8 / 14.9 % beyond 5 %).
    pub surface_step: f32,
    /// Confidence at which a pixel takes half of the surface fill, 1/(1 + (c/c₀)⁴) (0.3 / 0.5:
    /// tabletop 14.5 / 13.5 %, HCI MSE×100 34.6 / 35.2).
    pub surface_confidence: f32,
}

impl Default for DirectParams {
    fn default() -> Self {
        DirectParams {
            measure: FocusMeasure::SmlNoiseCorrected,
            window_radius: 5,
            peak_fit: PeakFit::Lorentzian,
            regularise: true,
            sigma_spatial_px: 8.0,
            sigma_range: 0.08,
            confidence_power: 1.0,
            allfocus_confidence: [0.25, 0.65],
            robust_passes: 1,
            coarse_measure: Some(FocusMeasure::BandEnergy),
            coarse_gain: 0.4,
            surface_passes: 2,
            surface_sigma_px: 32.0,
            surface_step: 0.5,
            surface_confidence: 0.4,
        }
    }
}

/// All parameters.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    pub method: Method,
    pub direct: DirectParams,
    pub lightfield: lightfield::LightfieldParams,
    pub disparity: disparity::DisparityParams,
    pub nlmeans: nlmeans::NlMeansParams,
    /// Region of interest [x0, y0, x1, y1) in reference pixels; None = whole frame.
    pub roi: Option<[usize; 4]>,
    /// Margin added around the ROI (px), so that windows near its edge see real data.
    pub roi_margin_px: usize,
    /// How frames are registered to the reference (optics, image, auto).
    pub registration: register::RegisterParams,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            method: Method::Direct,
            direct: DirectParams::default(),
            lightfield: lightfield::LightfieldParams::default(),
            disparity: disparity::DisparityParams::default(),
            nlmeans: nlmeans::NlMeansParams::default(),
            roi: None,
            roi_margin_px: 16,
            registration: register::RegisterParams::default(),
        }
    }
}

/// One timed stage.
#[derive(Debug, Clone, Serialize)]
pub struct StageTime {
    pub stage: String,
    pub wall_s: f64,
}

/// Results, full reference-frame size (NaN depth / zero confidence outside the window).
#[derive(Debug, Clone)]
pub struct Output {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub bit_depth: u8,
    /// The computed window (ROI plus margin, or the whole frame).
    pub window: Window,
    /// Depth along the optical axis (m), NaN where invalid.
    pub depth_m: Vec<f32>,
    /// Per-pixel confidence in [0, 1].
    pub confidence: Vec<f32>,
    /// All-in-focus image, interleaved, normalised to [0, 1].
    pub allfocus: Vec<f32>,
    pub timings: Vec<StageTime>,
    pub average_gradient_frames: Vec<f64>,
    pub average_gradient_allfocus: f64,
    /// Stage logs (e.g. Landweber residual per iteration).
    pub log: serde_json::Value,
    /// The reconstructed light field (light-field path only).
    pub lightfield: Option<lightfield::LightField>,
    /// Each frame's registration (None when the optics' warp was used as it is).
    pub registration: Option<register::StackRegistration>,
}

/// Progress callback: (stage, done, total).
pub type Progress<'a> = &'a mut dyn FnMut(&str, usize, usize);

struct Timer {
    t: Instant,
    out: Vec<StageTime>,
}

impl Timer {
    fn new() -> Self {
        Timer {
            t: Instant::now(),
            out: Vec::new(),
        }
    }
    fn lap(&mut self, stage: &str) {
        let now = Instant::now();
        self.out.push(StageTime {
            stage: stage.into(),
            wall_s: (now - self.t).as_secs_f64(),
        });
        self.t = now;
    }
}

/// The window to compute on: ROI plus margin clipped to the image, or the whole image.
pub fn compute_window(
    roi: Option<[usize; 4]>,
    margin: usize,
    width: usize,
    height: usize,
) -> Result<Window, ReconstructError> {
    let Some(r) = roi else {
        return Ok(Window::full(width, height));
    };
    let [x0, y0, x1, y1] = r;
    if x1 <= x0 || y1 <= y0 || x0 >= width || y0 >= height {
        return Err(ReconstructError::Roi {
            roi: r,
            width,
            height,
        });
    }
    let (x0, y0) = (x0.saturating_sub(margin), y0.saturating_sub(margin));
    let (x1, y1) = ((x1 + margin).min(width), (y1 + margin).min(height));
    Ok(Window {
        x0,
        y0,
        width: x1 - x0,
        height: y1 - y0,
    })
}

/// Run the chosen method on a stack.
pub fn reconstruct(
    src: &dyn FrameSource,
    params: &Params,
    progress: Progress,
) -> Result<Output, ReconstructError> {
    let win = checked_window(src.geometry(), params)?;
    match params.method {
        Method::Direct => run_direct(src, params, win, progress),
        Method::Lightfield => lightfield::run_pipeline(src, params, win, progress),
    }
}

/// The window `params` reconstruct over this stack, once the stack suits them.
fn checked_window(g: &StackGeometry, params: &Params) -> Result<Window, ReconstructError> {
    if g.frames.len() < 2 {
        return Err(ReconstructError::Param(
            "a stack needs at least 2 frames".into(),
        ));
    }
    let win = compute_window(params.roi, params.roi_margin_px, g.width, g.height)?;
    if win.width < 4 || win.height < 4 {
        return Err(ReconstructError::Param(format!(
            "window {}x{} is too small",
            win.width, win.height
        )));
    }
    if g.order_only && params.method == Method::Lightfield {
        return Err(ReconstructError::Param(
            "the light-field path needs each frame's focus distance (its refocus geometry is \
             metric), and this stack is order-only (focus_index): use the direct method, or \
             give each frame's focus_distance_m"
                .into(),
        ));
    }
    Ok(win)
}

/// Load all frames (kept as decoded integers for the all-in-focus composition), checking
/// their format against the geometry.
fn check_frame(g: &StackGeometry, i: usize, img: &Image) -> Result<(), ReconstructError> {
    if img.width != g.width || img.height != g.height || img.channels != g.channels {
        return Err(ReconstructError::Frame {
            index: i,
            what: format!(
                "{}x{}x{} but the stack is {}x{}x{}",
                img.width, img.height, img.channels, g.width, g.height, g.channels
            ),
        });
    }
    Ok(())
}

fn run_direct(
    src: &dyn FrameSource,
    params: &Params,
    win: Window,
    progress: Progress,
) -> Result<Output, ReconstructError> {
    let g = src.geometry();
    let p = &params.direct;
    let n = g.frames.len();
    let mut timer = Timer::new();
    // Frames are decoded in parallel (PNG decoding is most of a stored stack's load) and kept
    // as integers (needed again for eq. 13); the focus measure then runs band by band
    // through all of them.
    progress("load frames", 0, n);
    let t = Instant::now();
    let frames = {
        (0..n)
            .into_par_iter()
            .map(|k| {
                let img = src.load(k)?;
                check_frame(g, k, &img)?;
                Ok(img)
            })
            .collect::<Result<Vec<Image>, ReconstructError>>()?
    };
    let load_s = t.elapsed().as_secs_f64();
    progress("load frames", n, n);
    timer.lap("load_frames");
    progress("register", 0, 1);
    let (registered, registration) = register_frames(g, &frames, &params.registration);
    let warps = registered.warps();
    timer.lap("register");
    progress("focus measure", 0, 1);
    let mut state = direct::FocusState::new(win);
    let grads = state.update_all(&frames, &warps, p.measure, p.window_radius);
    let coarse = p.coarse_measure.filter(|&m| m != p.measure).and_then(|m2| {
        // At half resolution (a quarter of the cost), its window half as wide.
        let (half, half_warps, hwin) = direct::half_resolution(&frames, &warps, win)?;
        let mut coarse = direct::FocusState::new(hwin);
        coarse.fold_all(&half, &half_warps, m2, p.window_radius.div_ceil(2));
        Some(coarse)
    });
    timer.lap("focus_measure");
    let folded = Folded {
        geometry: registered,
        frames,
        state,
        coarse,
        grads,
        registration,
    };
    finish_direct(folded, params, win, timer, load_s, progress)
}

/// The direct path after every frame is folded (by [`run_direct`], or frame by frame by
/// [`stream::DirectStream`]).
struct Folded {
    /// The stack's geometry with each frame's registered warp.
    geometry: StackGeometry,
    /// Near → far.
    frames: Vec<Image>,
    /// The focus measure, its guide set.
    state: direct::FocusState,
    /// The coarse measure at half resolution, if the parameters ask for one.
    coarse: Option<direct::FocusState>,
    grads: Vec<f64>,
    registration: Option<register::StackRegistration>,
}

/// Peak, coarse fallback, regularisation and the outputs of the direct path.
fn finish_direct(
    folded: Folded,
    params: &Params,
    win: Window,
    mut timer: Timer,
    load_s: f64,
    progress: Progress,
) -> Result<Output, ReconstructError> {
    let Folded {
        geometry,
        frames,
        state,
        coarse,
        grads,
        registration,
    } = folded;
    let g = &geometry;
    let p = &params.direct;
    let dioptres = g.dioptres();
    progress("peak", 0, 1);
    // The fine and the coarse peaks side by side (each is parallel inside, with sequential
    // parts: medians, curve widths).
    let ((mut raw, mut conf), coarse) = rayon::join(
        || state.finish(&dioptres, p.peak_fit),
        || {
            coarse.map(|coarse| {
                let hwin = coarse.window;
                let (d2, c2) = coarse.finish(&dioptres, p.peak_fit);
                drop(coarse);
                direct::upsample_half(&d2, &c2, hwin, win)
            })
        },
    );
    if let Some((d2, c2)) = coarse {
        let pairs = raw
            .par_iter_mut()
            .zip(conf.par_iter_mut())
            .zip(d2.par_iter().zip(&c2));
        pairs.for_each(|((d, c), (&d2, &c2))| {
            if d2.is_finite() && c2 * p.coarse_gain > *c {
                (*d, *c) = (d2, c2 * p.coarse_gain);
            }
        });
    }
    timer.lap("peak_refinement");
    progress("regularise", 0, 1);
    let (dio, af_dio) = if p.regularise {
        // pow(c, 1) is c: no call per pixel at the default power.
        let mut depth_w: Vec<f32> = if p.confidence_power == 1.0 {
            conf.clone()
        } else {
            conf.par_iter()
                .map(|c| c.powf(p.confidence_power))
                .collect()
        };
        let [lo, hi] = p.allfocus_confidence;
        let ramp = |c: f32| direct::smoothstep(lo, hi, c);
        // Guided by colour where the frames have it (an outline of two colours of one
        // brightness stops the smoothing too), else by luma.
        let guide = match state.guide_colour() {
            Some(rgb) => direct::SmoothingGuide::new_colour(rgb, win.width, win.height),
            None => direct::SmoothingGuide::new(state.guide(), win.width, win.height),
        };
        let sigmas = (p.sigma_spatial_px, p.sigma_range);
        let step = median_step(&dioptres);
        // The farther surface's pixels that took a nearer object's outline lose their say in
        // the depth smoothing; the all-in-focus map still reads their own peak (below).
        let rims = direct::occlusion_rims(
            &raw,
            &depth_w,
            state.guide(),
            &guide,
            sigmas,
            step,
            &direct::OcclusionRims::for_window(p.window_radius),
        );
        for &i in &rims {
            depth_w[i] *= direct::RIM_WEIGHT;
        }
        // The depth smoothing, and beside it the all-in-focus map's fill: the coarse level
        // alone, in which pixels below the ramp have no say.
        let (d, fill) = rayon::join(
            || direct::regularise_with(&raw, &depth_w, &guide, sigmas.0, sigmas.1),
            || {
                let weight = |i: usize| conf.get(i).map_or(1e-6, |&c| ramp(c).max(1e-6));
                direct::coarse_smoothing(&raw, &weight, &guide, sigmas.0, sigmas.1)
            },
        );
        let dioptres_f32: Vec<f32> = dioptres.iter().map(|&v| v as f32).collect();
        let d = direct::robust_refine(d, &raw, &depth_w, &guide, sigmas, step, p.robust_passes);
        let d = direct::surface_fill(
            d,
            &raw,
            &depth_w,
            &conf,
            &dioptres_f32,
            win.width,
            win.height,
            &direct::SurfaceFill {
                passes: p.surface_passes,
                sigma_px: p.surface_sigma_px,
                depth_step: p.surface_step,
                confidence: p.surface_confidence,
                robust_scale: step,
            },
        );
        // The border strip whose focus lies in the frames that miss it: continued from the
        // surface next to it.
        let d = match state.coverage() {
            Some(covered) => direct::extend_unseen(
                d,
                &raw,
                &conf,
                covered,
                &state.unbracketed(),
                state.frames_seen(),
                (win.width, win.height),
                &dioptres_f32,
                &direct::ExtendUnseen {
                    reach_px: p.surface_sigma_px,
                    margin_px: p.sigma_spatial_px,
                    confidence: p.surface_confidence,
                    step,
                },
            ),
            None => d,
        };
        // A weak region whose own peaks agree, against the depth it was given from across an
        // outline, where well-seen pixels of its colour confirm them.
        let (rgb, luma) = (state.guide_colour(), state.guide());
        let colour = |i: usize| match rgb {
            Some(c) => c.get(i).copied().unwrap_or_default(),
            None => [luma.get(i).copied().unwrap_or_default(); 3],
        };
        let (d, _) = direct::weak_consensus(
            d,
            &raw,
            &conf,
            &colour,
            state.coverage(),
            state.frames_seen(),
            &guide,
            sigmas,
            step,
            &direct::WeakConsensus::default(),
        );
        // The all-in-focus map: the depth where confident, the coarse fill where not. At an
        // occlusion rim, the pixel's own peak: the frame that focuses the occluder shows the
        // occluded pixel without the occluder's blur spread over it, as the frame focused on
        // the pixel's own depth does not (all-in-focus PSNR, HCI antinous: 36.5 dB reading
        // the corrected depth there, 40.0 dB reading the peak; 40.2 dB before the rims).
        let mut af: Vec<f32> = d
            .par_iter()
            .zip(&fill)
            .zip(&conf)
            .map(|((&d, &f), &c)| {
                let r = ramp(c);
                r * d + (1.0 - r) * f
            })
            .collect();
        for &i in &rims {
            let r = ramp(conf[i]);
            af[i] = r * raw[i] + (1.0 - r) * fill[i];
        }
        (d, Some(af))
    } else {
        (raw, None)
    };
    drop(state);
    timer.lap("regularise");
    let mut out = finish_output(
        g,
        win,
        &frames,
        &dio,
        af_dio.as_deref().unwrap_or(&dio),
        conf,
        grads,
        timer,
        load_s,
        serde_json::json!({}),
        None,
        progress,
    )?;
    out.registration = registration;
    Ok(out)
}

/// The median spacing of neighbouring frames (dioptres; 1 for fewer than two frames).
fn median_step(dioptres: &[f64]) -> f32 {
    let steps: Vec<f32> = dioptres
        .windows(2)
        .map(|w| (w[0] - w[1]).abs() as f32)
        .filter(|s| *s > 0.0)
        .collect();
    if steps.is_empty() {
        1.0
    } else {
        direct::median(&steps)
    }
}

/// Shared tail of both paths: all-in-focus (eq. 13) read at `af_dio`, full-size maps,
/// gradients, timings.
#[allow(clippy::too_many_arguments)]
fn finish_output(
    g: &StackGeometry,
    win: Window,
    frames: &[Image],
    dio: &[f32],
    af_dio: &[f32],
    conf: Vec<f32>,
    grads: Vec<f64>,
    mut timer: Timer,
    load_s: f64,
    log: serde_json::Value,
    lightfield: Option<lightfield::LightField>,
    progress: Progress,
) -> Result<Output, ReconstructError> {
    progress("all-in-focus", 0, 1);
    let warps = g.warps();
    let dioptres = g.dioptres();
    let af_win = allfocus::compose(frames, &warps, &dioptres, af_dio, win, g.reference);
    timer.lap("allfocus");
    let c = g.channels;
    let full = win == Window::full(g.width, g.height);
    let (depth_m, confidence, allfocus) = if full {
        let depth: Vec<f32> = dio
            .iter()
            .map(|&d| if d > 0.0 { 1.0 / d } else { f32::NAN })
            .collect();
        (depth, conf, af_win)
    } else {
        let mut depth = vec![f32::NAN; g.width * g.height];
        let mut cf = vec![0f32; g.width * g.height];
        // Outside the window: the reference frame as it is.
        let mut af = frames[g.reference].to_f32();
        for y in 0..win.height {
            for x in 0..win.width {
                let (i, o) = (y * win.width + x, (win.y0 + y) * g.width + win.x0 + x);
                depth[o] = if dio[i] > 0.0 { 1.0 / dio[i] } else { f32::NAN };
                cf[o] = conf[i];
                af[o * c..(o + 1) * c].copy_from_slice(&af_win[i * c..(i + 1) * c]);
            }
        }
        (depth, cf, af)
    };
    let luma: Vec<f32> = if c == 1 {
        allfocus.clone()
    } else {
        allfocus
            .chunks_exact(3)
            .map(|p| {
                let [wr, wg, wb] = crate::imageio::LUMA_WEIGHTS;
                wr * p[0] + wg * p[1] + wb * p[2]
            })
            .collect()
    };
    let average_gradient_allfocus = allfocus::average_gradient(&luma, g.width, g.height);
    timer.lap("outputs");
    let mut timings = timer.out;
    timings.insert(
        0,
        StageTime {
            stage: "load_frames (inside focus_measure / projection)".into(),
            wall_s: load_s,
        },
    );
    Ok(Output {
        width: g.width,
        height: g.height,
        channels: c,
        bit_depth: g.bit_depth,
        window: win,
        depth_m,
        confidence,
        allfocus,
        timings,
        average_gradient_frames: grads,
        average_gradient_allfocus,
        log,
        lightfield,
        registration: None,
    })
}

/// Register frames already in memory (module [`register`]): the geometry with each frame's
/// measured scale and shift, and the report; the geometry as it is in `Optics` mode.
pub fn register_frames(
    g: &StackGeometry,
    frames: &[Image],
    p: &register::RegisterParams,
) -> (StackGeometry, Option<register::StackRegistration>) {
    if p.mode == register::Registration::Optics || frames.len() < 2 {
        return (g.clone(), None);
    }
    let reg = register::estimate_frames(frames, &g.warps(), g.reference, p);
    let mut out = g.clone();
    for (f, r) in out.frames.iter_mut().zip(&reg.frames) {
        f.scale = r.scale;
        f.shift_px = r.shift_px;
    }
    (out, Some(reg))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(w: usize, h: usize, n: usize) -> synth::SynthSpec {
        synth::SynthSpec {
            width: w,
            height: h,
            channels: 3,
            focal_length_mm: 25.0,
            f_number: 4.0,
            pixel_pitch_um: 10.0,
            focus_distances_m: synth::focus_sweep(0.7, 1.8, n),
            seed: 7,
            uniform_blur: false,
            noise: 0.0,
        }
    }

    #[test]
    fn direct_path_recovers_a_slanted_plane_and_sharpens() {
        let (w, h) = (64, 48);
        let s = synth::render(&spec(w, h, 9), synth::slanted_plane(w, h, 0.8, 1.6));
        let out = reconstruct(&s.source, &Params::default(), &mut |_, _, _| {}).unwrap();
        let m = crate::eval::depth_metrics(&out.depth_m, &s.depth_m, w, h, None);
        assert!(m.abs_rel_median < 0.03, "{m:?}");
        let af = crate::eval::psnr(&out.allfocus, &s.allfocus);
        let reference = crate::eval::psnr(
            &s.source.frames[s.source.geometry.reference].to_f32(),
            &s.allfocus,
        );
        assert!(
            af > reference + 3.0,
            "all-in-focus {af} dB vs reference frame {reference} dB"
        );
        assert!(out.average_gradient_allfocus > out.average_gradient_frames[8]);
    }

    #[test]
    fn roi_restricts_the_computation() {
        let (w, h) = (48, 40);
        let s = synth::render(&spec(w, h, 5), synth::slanted_plane(w, h, 0.8, 1.6));
        let params = Params {
            roi: Some([20, 10, 30, 20]),
            roi_margin_px: 4,
            ..Params::default()
        };
        let out = reconstruct(&s.source, &params, &mut |_, _, _| {}).unwrap();
        assert_eq!(
            out.window,
            Window {
                x0: 16,
                y0: 6,
                width: 18,
                height: 18
            }
        );
        assert!(out.depth_m[0].is_nan() && out.depth_m[15 * w + 25].is_finite());
        let bad = Params {
            roi: Some([60, 0, 70, 10]),
            ..Params::default()
        };
        assert!(matches!(
            reconstruct(&s.source, &bad, &mut |_, _, _| {}),
            Err(ReconstructError::Roi { .. })
        ));
    }
}

//! Registration (focus breathing, mount jitter): bring a frame to the reference grid.
//!
//! A frame focused with sensor distance s_i is magnified by `scale` ≈ s_i / s_0 about the
//! principal point relative to the reference frame (sensor distance s_0), and a robot that does
//! not hold still shifts it by `shift_px`. Reference pixel p is found in the frame at
//! pp + (p − pp)·scale + shift; we sample there (clamped at the border: callers that must not
//! use clamped samples ask [`Warp::covers`]). The paper assumes the thin lens' scale (its
//! registration step before eq. 8); real lenses breathe otherwise, so [`estimate`] measures the
//! warp from the images. Scale and shift act on each axis alone, so every warp is separable.

use crate::imageio::{Image, PixelData, LUMA_WEIGHTS};

/// Where a reference-frame pixel lands in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Warp {
    /// Magnification of the frame relative to the reference (≥ 1 for nearer-focused frames).
    pub scale: f64,
    /// Principal point (px) about which the magnification acts.
    pub principal_point_px: [f64; 2],
    /// Translation (px, frame grid) after the magnification.
    pub shift_px: [f64; 2],
}

/// Bilinear tap along one axis: samples `i0`, `i1` with weight `t` of `i1`.
#[derive(Debug, Clone, Copy)]
pub struct Tap {
    pub i0: usize,
    pub i1: usize,
    pub t: f32,
}

/// One axis of a [`Warp`]: frame coordinate = centre + (p − centre)·scale + shift.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisMap {
    pub centre: f64,
    pub scale: f64,
    pub shift: f64,
}

impl AxisMap {
    #[inline]
    pub fn at(&self, p: f64) -> f64 {
        self.centre + (p - self.centre) * self.scale + self.shift
    }

    /// Whether reference coordinate `p` lands inside an axis of `len` samples.
    #[inline]
    pub fn covers(&self, p: usize, len: usize) -> bool {
        let s = self.at(p as f64);
        s >= -1e-9 && s <= len.saturating_sub(1) as f64 + 1e-9
    }
}

/// Taps of reference coordinates `range` on an axis of `len` samples, mapped by `map`.
pub fn taps(range: std::ops::Range<usize>, len: usize, map: AxisMap) -> Vec<Tap> {
    let max = len.saturating_sub(1) as f64;
    range
        .map(|p| {
            let s = map.at(p as f64).clamp(0.0, max);
            let i0 = s.floor() as usize;
            let i1 = (i0 + 1).min(len.saturating_sub(1));
            Tap {
                i0,
                i1,
                t: (s - i0 as f64) as f32,
            }
        })
        .collect()
}

/// Cubic (Catmull-Rom, Keys a = −½) tap along one axis: samples `i` with weights `w`.
#[derive(Debug, Clone, Copy)]
pub struct Tap4 {
    pub i: [usize; 4],
    pub w: [f32; 4],
}

/// Cubic taps of reference coordinates `range` on an axis of `len` samples, mapped by `map`
/// (indices clamped to the axis). Unlike bilinear interpolation, whose
/// response at half a pixel's offset halves the finest detail, Catmull-Rom keeps a frame that
/// is only shifted or magnified a little as sharp as it was.
pub fn cubic_taps(range: std::ops::Range<usize>, len: usize, map: AxisMap) -> Vec<Tap4> {
    let max = len.saturating_sub(1) as f64;
    let last = len.saturating_sub(1) as isize;
    range
        .map(|p| {
            let s = map.at(p as f64).clamp(0.0, max);
            let i0 = s.floor() as isize;
            let t = (s - i0 as f64) as f32;
            let (t2, t3) = (t * t, t * t * t);
            let w = [
                -0.5 * t3 + t2 - 0.5 * t,
                1.5 * t3 - 2.5 * t2 + 1.0,
                -1.5 * t3 + 2.0 * t2 + 0.5 * t,
                0.5 * t3 - 0.5 * t2,
            ];
            let i = [-1isize, 0, 1, 2].map(|d| (i0 + d).clamp(0, last) as usize);
            Tap4 { i, w }
        })
        .collect()
}

impl Warp {
    pub const IDENTITY: Warp = Warp {
        scale: 1.0,
        principal_point_px: [0.0, 0.0],
        shift_px: [0.0, 0.0],
    };

    /// A magnification about `principal_point_px`, no shift.
    pub fn scaling(scale: f64, principal_point_px: [f64; 2]) -> Warp {
        Warp {
            scale,
            principal_point_px,
            shift_px: [0.0, 0.0],
        }
    }

    pub fn is_identity(&self) -> bool {
        self.scale == 1.0 && self.shift_px == [0.0, 0.0]
    }

    /// The map along axis 0 (x) or 1 (y).
    #[inline]
    pub fn axis(&self, a: usize) -> AxisMap {
        AxisMap {
            centre: self.principal_point_px[a],
            scale: self.scale,
            shift: self.shift_px[a],
        }
    }

    /// Whether reference pixel (x, y) lands inside a `width`×`height` frame.
    pub fn covers(&self, x: usize, y: usize, width: usize, height: usize) -> bool {
        self.axis(0).covers(x, width) && self.axis(1).covers(y, height)
    }

    /// This warp followed by `then` (reference → this frame → `then`'s frame), both about the
    /// same principal point.
    pub fn then(&self, then: &Warp) -> Warp {
        Warp {
            scale: self.scale * then.scale,
            principal_point_px: self.principal_point_px,
            shift_px: [
                self.shift_px[0] * then.scale + then.shift_px[0],
                self.shift_px[1] * then.scale + then.shift_px[1],
            ],
        }
    }

    /// Registered luma (normalised to [0, 1]) of `img` for reference rows `rows` and columns
    /// `cols`, written row-major into `out` (`rows.len() · cols.len()` samples).
    pub fn luma_into(
        &self,
        img: &Image,
        rows: std::ops::Range<usize>,
        cols: std::ops::Range<usize>,
        out: &mut [f32],
    ) {
        let w = cols.len();
        debug_assert_eq!(out.len(), rows.len() * w);
        match &img.data {
            PixelData::U8(d) => {
                // Table reads instead of three int → float conversions and products per
                // pixel: the same products, summed in the same order (the same values).
                let t = &*LUMA_U8;
                self.luma_generic(
                    d,
                    img,
                    rows,
                    cols,
                    out,
                    (
                        |v| t[3][v as usize],
                        |p| {
                            (t[0][p[0] as usize] + t[1][p[1] as usize] + t[2][p[2] as usize])
                                * (1.0 / 255.0)
                        },
                    ),
                )
            }
            PixelData::U16(d) => {
                let norm = 1.0f32 / 65535.0;
                self.luma_generic(
                    d,
                    img,
                    rows,
                    cols,
                    out,
                    (
                        |v| v as f32 * norm,
                        |p| {
                            let (r, g, b) = (p[0] as f32, p[1] as f32, p[2] as f32);
                            (LUMA_WEIGHTS[0] * r + LUMA_WEIGHTS[1] * g + LUMA_WEIGHTS[2] * b) * norm
                        },
                    ),
                )
            }
        }
    }

    /// [`Warp::luma_into`] with the sample type's conversions `(grey, rgb)`: the luma of a
    /// one-channel sample, and of a pixel's three.
    fn luma_generic<T: Copy>(
        &self,
        d: &[T],
        img: &Image,
        rows: std::ops::Range<usize>,
        cols: std::ops::Range<usize>,
        out: &mut [f32],
        (grey, rgb): (impl Fn(T) -> f32, impl Fn(&[T]) -> f32),
    ) {
        let (iw, c) = (img.width, img.channels);
        let w = cols.len();
        let luma = |i: usize| -> f32 {
            if c == 1 {
                grey(d[i])
            } else {
                rgb(&d[3 * i..3 * i + 3])
            }
        };
        if self.is_identity() {
            // One loop per channel count (1 or 3, an `Image` invariant), over the row's
            // samples as a slice: no per-pixel branch or index check.
            for (row, y) in out.chunks_exact_mut(w).zip(rows) {
                let src = &d[(y * iw + cols.start) * c..(y * iw + cols.end) * c];
                if c == 1 {
                    for (o, &v) in row.iter_mut().zip(src) {
                        *o = grey(v);
                    }
                } else {
                    for (o, p) in row.iter_mut().zip(src.chunks_exact(3)) {
                        *o = rgb(p);
                    }
                }
            }
            return;
        }
        let tx = taps(cols, iw, self.axis(0));
        let ty = taps(rows, img.height, self.axis(1));
        for (row, t) in out.chunks_exact_mut(w).zip(ty) {
            let (b0, b1) = (t.i0 * iw, t.i1 * iw);
            for (o, s) in row.iter_mut().zip(&tx) {
                let top = luma(b0 + s.i0) + s.t * (luma(b0 + s.i1) - luma(b0 + s.i0));
                let bot = luma(b1 + s.i0) + s.t * (luma(b1 + s.i1) - luma(b1 + s.i0));
                *o = top + t.t * (bot - top);
            }
        }
    }

    /// Registered sample (all channels, normalised) of `img` at reference pixel (x, y).
    #[inline]
    pub fn sample_into(&self, img: &Image, x: usize, y: usize, out: &mut [f32]) {
        let c = img.channels;
        let (fx, fy) = if self.is_identity() {
            (x as f64, y as f64)
        } else {
            (
                self.axis(0).at(x as f64).clamp(0.0, (img.width - 1) as f64),
                self.axis(1)
                    .at(y as f64)
                    .clamp(0.0, (img.height - 1) as f64),
            )
        };
        let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(img.width - 1), (y0 + 1).min(img.height - 1));
        let (tx, ty) = ((fx - x0 as f64) as f32, (fy - y0 as f64) as f32);
        for (k, o) in out.iter_mut().enumerate().take(c) {
            let at = |xx: usize, yy: usize| img.sample((yy * img.width + xx) * c + k);
            let top = at(x0, y0) + tx * (at(x1, y0) - at(x0, y0));
            if ty == 0.0 {
                *o = top;
            } else {
                let bot = at(x0, y1) + tx * (at(x1, y1) - at(x0, y1));
                *o = top + ty * (bot - top);
            }
        }
    }
}

/// Per 8-bit value: its three weighted channel terms (unnormalised) and its grey level in
/// [0, 1].
static LUMA_U8: std::sync::LazyLock<[[f32; 256]; 4]> = std::sync::LazyLock::new(|| {
    let mut t = [[0f32; 256]; 4];
    for (k, &wk) in LUMA_WEIGHTS.iter().enumerate() {
        for (v, o) in t[k].iter_mut().enumerate() {
            *o = wk * v as f32;
        }
    }
    for (v, o) in t[3].iter_mut().enumerate() {
        *o = v as f32 * (1.0 / 255.0);
    }
    t
});

/// How frames are brought to the reference grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Registration {
    /// The optics' prediction only: the manifest's `scale`, else the thin lens; no shift.
    Optics,
    /// Each frame's scale and shift measured from the images, neighbour to neighbour.
    Image,
    /// The image estimate where it is trustworthy, the optics' prediction elsewhere.
    #[default]
    Auto,
}

impl Registration {
    /// Every value (the OpenAPI document lists them).
    pub const ALL: [Self; 3] = [Self::Optics, Self::Image, Self::Auto];
}

/// Parameters of [`estimate`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegisterParams {
    pub mode: Registration,
    /// The finest pyramid level used is the coarsest that keeps at least this many pixels
    /// (full resolution for smaller frames): 1024×768 frames end at half resolution, where
    /// the estimate is as good as at full resolution (on the sim's slanted plane) at a quarter
    /// of the cost.
    pub finest_level_px: usize,
    /// Coarsest level: the largest whose shorter side keeps at least this many pixels.
    pub coarsest_side_px: usize,
    /// Gauss-Newton iterations per level at most.
    pub iterations: usize,
    /// A pair is trusted when the standard error of its displacement at the image corner is at
    /// most this (px, full resolution), its scale within `max_scale_step` of the optics'
    /// prediction and its shift below `max_shift_fraction` of the image width.
    pub max_uncertainty_px: f64,
    pub max_scale_step: f64,
    pub max_shift_fraction: f64,
    /// `Auto` keeps the optics' warp for a frame whose image estimate agrees with it to within
    /// this many px everywhere in the frame: the optics are then the better determined of the
    /// two (the estimate's bias from defocus reaches 0.2–0.4 px at the corner of the sim's
    /// 1024×768 frames over a 17-frame chain, where the optics are exact).
    pub agree_px: f64,
    /// `Auto` also keeps the optics' step where the image step lowers the pair's residual by
    /// less than this factor: a refocused light-field stack shares one grid by construction,
    /// yet its strongly defocused slices bias the estimate to 0.6 % of scale while the residual
    /// moves by 1 %; real breathing halves it (the photographed stacks: 0.42–0.53).
    pub min_improvement: f64,
}

impl Default for RegisterParams {
    fn default() -> Self {
        RegisterParams {
            mode: Registration::Auto,
            finest_level_px: 150_000,
            coarsest_side_px: 48,
            iterations: 12,
            max_uncertainty_px: 0.25,
            max_scale_step: 0.05,
            max_shift_fraction: 0.05,
            agree_px: 0.5,
            min_improvement: 0.95,
        }
    }
}

/// One frame's registration, as reported.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FrameRegistration {
    /// Scale relative to the reference, as used.
    pub scale: f64,
    /// Shift (px), as used.
    pub shift_px: [f64; 2],
    /// The optics' prediction of the scale.
    pub optics_scale: f64,
    /// Where this frame's warp came from: `image`, `optics` (the step to its neighbour toward
    /// the reference was not trusted: see `note`), `optics_agrees` (the image estimate agrees
    /// with the optics, which are kept), `breathing` (the step's own images did not tell it,
    /// see `note`, and it is the breathing the stack's other pairs measured), or `reference`.
    pub source: &'static str,
    /// RMS intensity residual (0–1 luma, over the strongest-gradient pixels of the finest
    /// level used) of the neighbour step after alignment, and with the optics' warp (same
    /// photometric fit): alignment that helps lowers it.
    pub residual: f64,
    pub residual_optics: f64,
    /// Standard error of the neighbour step's displacement at the image corner (px).
    pub uncertainty_px: f64,
    /// Why the image estimate was not used, if it was not.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// The registration of a whole stack.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StackRegistration {
    pub mode: Registration,
    pub frames: Vec<FrameRegistration>,
}

impl FrameRegistration {
    /// A frame left at the optics' warp, with nothing measured.
    pub fn optics(warp: &Warp) -> Self {
        FrameRegistration {
            scale: warp.scale,
            shift_px: warp.shift_px,
            optics_scale: warp.scale,
            source: "optics",
            residual: f64::NAN,
            residual_optics: f64::NAN,
            uncertainty_px: f64::NAN,
            note: None,
        }
    }
}

/// One pyramid level of a frame's luma, with its central-difference gradients.
struct Level {
    w: usize,
    h: usize,
    /// Per pixel: luma, its x and y gradients, and its 5-point Laplacian (a Gaussian blur of
    /// variance v changes the image by ≈ (v/2)·Δ), interleaved so that one bilinear read
    /// fetches all of them.
    px: Vec<[f32; 4]>,
    /// The pixels (x, y, off the border) this level contributes as a template: all on small
    /// levels; on large ones the quarter with the strongest gradient (they carry the geometry;
    /// flat pixels only add noise and time).
    sel: Vec<[u32; 2]>,
    /// Cubic B-spline coefficients of the luma, for reading it where it moves (see
    /// `spline_at`).
    coef: Vec<f32>,
}

/// Buffers of pyramids no longer read, for the next ones: a level's fresh buffers cost a page
/// fault per 4 KiB on first touch (on the bench's stack, half of `registration_cost`'s faults
/// and 15–19 ms of the 92–96 ms its registration took), reused ones only their writes.
#[derive(Default)]
struct Spare(std::sync::Mutex<SpareBufs>);

#[derive(Default)]
struct SpareBufs {
    f32s: Vec<Vec<f32>>,
    px: Vec<Vec<[f32; 4]>>,
    sel: Vec<Vec<[u32; 2]>>,
}

/// At most this many buffers of each kind are kept.
const SPARE_MAX: usize = 64;

/// Keep `v` in `bufs` (if it owns memory and the pool has room).
fn keep<T>(bufs: &mut Vec<Vec<T>>, v: Vec<T>) {
    if v.capacity() > 0 && bufs.len() < SPARE_MAX {
        bufs.push(v);
    }
}

/// The smallest of `bufs` that holds `n` items (emptied), else a new one.
fn best_fit<T>(bufs: &mut Vec<Vec<T>>, n: usize) -> Vec<T> {
    let fit = (0..bufs.len())
        .filter(|&i| bufs[i].capacity() >= n)
        .min_by_key(|&i| bufs[i].capacity());
    let mut v = fit.map_or_else(|| Vec::with_capacity(n), |i| bufs.swap_remove(i));
    v.clear();
    v
}

impl Spare {
    fn bufs(&self) -> std::sync::MutexGuard<'_, SpareBufs> {
        self.0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
    /// `n` zeros.
    fn f32s(&self, n: usize) -> Vec<f32> {
        let mut v = best_fit(&mut self.bufs().f32s, n);
        v.resize(n, 0.0);
        v
    }
    /// Empty, with room for `n`.
    fn px(&self, n: usize) -> Vec<[f32; 4]> {
        best_fit(&mut self.bufs().px, n)
    }
    fn sel(&self, n: usize) -> Vec<[u32; 2]> {
        best_fit(&mut self.bufs().sel, n)
    }
    /// Keep an image buffer for the next levels.
    fn keep_f32s(&self, v: Vec<f32>) {
        keep(&mut self.bufs().f32s, v);
    }
    /// Keep a pyramid's buffers for the next ones.
    fn retire(&self, levels: Vec<Level>) {
        let mut b = self.bufs();
        for l in levels {
            keep(&mut b.f32s, l.coef);
            keep(&mut b.px, l.px);
            keep(&mut b.sel, l.sel);
        }
    }
}

/// Luma pyramid: level 0 is the frame, each next level a [1 3 3 1]/8 decimation by 2 (level-l
/// pixel i sits at level-0 coordinate (i + ½)·2^l − ½).
fn pyramid(
    luma: Vec<f32>,
    (w, h): (usize, usize),
    finest: usize,
    levels: usize,
    spare: &Spare,
) -> Vec<Level> {
    build_levels(
        Vec::with_capacity(levels + 1),
        (luma, w, h),
        finest,
        levels,
        spare,
    )
}

/// The pyramid of a frame, its luma read from the frame: as [`pyramid`] of its luma (the same
/// values), without a full-resolution luma image where level 0 is not used.
fn pyramid_of_frame(img: &Image, finest: usize, levels: usize, spare: &Spare) -> Vec<Level> {
    let (w, h) = (img.width, img.height);
    if finest == 0 || levels == 0 {
        let mut luma = spare.f32s(w * h);
        Warp::IDENTITY.luma_into(img, 0..h, 0..w, &mut luma);
        return pyramid(luma, (w, h), finest, levels, spare);
    }
    let mut out = Vec::with_capacity(levels + 1);
    out.push(Level {
        w,
        h,
        px: Vec::new(),
        sel: Vec::new(),
        coef: Vec::new(),
    });
    build_levels(out, decimate_frame(img, spare), finest, levels, spare)
}

/// Levels `out.len() ..= levels`, from `cur` (the image of level `out.len()`).
fn build_levels(
    mut out: Vec<Level>,
    mut cur: (Vec<f32>, usize, usize),
    finest: usize,
    levels: usize,
    spare: &Spare,
) -> Vec<Level> {
    for l in out.len()..=levels {
        let (img, w, h) = cur;
        if l < levels {
            cur = decimate(&img, w, h, spare);
        } else {
            cur = (Vec::new(), 0, 0);
        }
        // Levels finer than the finest one used are only a step on the way down.
        let (px, sel, coef) = if l < finest {
            spare.keep_f32s(img);
            (Vec::new(), Vec::new(), Vec::new())
        } else {
            let px = level_pixels(&img, w, h, spare.px(w * h));
            let sel = select_pixels(&px, w, h, spare.sel(w * h / 4 + 1));
            let mut coef = img;
            spline_prefilter(&mut coef, w, h);
            (px, sel, coef)
        };
        out.push(Level {
            w,
            h,
            px,
            sel,
            coef,
        });
    }
    out
}

/// Template pixels off the border: all of them on levels up to `SELECT_ABOVE_PX`, else those
/// whose squared gradient reaches the 75th percentile.
fn select_pixels(px: &[[f32; 4]], w: usize, h: usize, mut out: Vec<[u32; 2]>) -> Vec<[u32; 2]> {
    const SELECT_ABOVE_PX: usize = 40_000;
    let g2 = |p: &[f32; 4]| p[1].powi(2) + p[2].powi(2);
    // The inner pixels' rows (x = 1 .. w − 1), with their y.
    let rows =
        || (1..h.saturating_sub(1)).map(move |y| (y as u32, &px[y * w + 1..(y + 1) * w - 1]));
    out.clear();
    if w < 3 || h < 3 {
        return out;
    }
    if w * h <= SELECT_ABOVE_PX {
        out.reserve((w - 2) * (h - 2));
        for (y, row) in rows() {
            out.extend((1..=row.len() as u32).map(|x| [x, y]));
        }
        return out;
    }
    // The threshold from every seventh inner pixel (raster order).
    let mut sample = Vec::with_capacity((w - 2) * (h - 2) / 7 + 1);
    let mut skip = 0;
    for (_, row) in rows() {
        sample.extend(row.iter().skip(skip).step_by(7).map(g2));
        skip = (skip + 7 - row.len() % 7) % 7;
    }
    let q = sample.len() * 3 / 4;
    let (_, &mut t, _) = sample.select_nth_unstable_by(q, f32::total_cmp);
    out.reserve(sample.len() * 7 / 4 + 1);
    // Branch-free, a chunk at a time: every pixel is written, the count advances where it
    // passes (a branch on a texture's gradient mispredicts often).
    const CHUNK: usize = 64;
    let mut buf = [[0u32; 2]; CHUNK];
    for (y, row) in rows() {
        for (x0, chunk) in (1u32..).step_by(CHUNK).zip(row.chunks(CHUNK)) {
            let mut n = 0;
            for (x, p) in (x0..).zip(chunk) {
                buf[n] = [x, y];
                n += usize::from(g2(p) >= t);
            }
            out.extend_from_slice(&buf[..n]);
        }
    }
    out
}

fn decimate(img: &[f32], w: usize, h: usize, spare: &Spare) -> (Vec<f32>, usize, usize) {
    let nw = (w / 2).max(1);
    decimate_columns(nw, h, spare.f32s(nw * (h / 2).max(1)), |y, row| {
        decimate_row(&img[y * w..(y + 1) * w], row)
    })
}

/// [`decimate`] of a frame's luma, converted one row at a time (no full-resolution luma
/// image: for a frame whose finest level used is coarser than the frame itself).
fn decimate_frame(img: &Image, spare: &Spare) -> (Vec<f32>, usize, usize) {
    let (w, h) = (img.width, img.height);
    let mut line = vec![0f32; w];
    let nw = (w / 2).max(1);
    decimate_columns(nw, h, spare.f32s(nw * (h / 2).max(1)), |y, row| {
        Warp::IDENTITY.luma_into(img, y..y + 1, 0..w, &mut line);
        decimate_row(&line, row);
    })
}

/// [1 3 3 1]/8 along one row of `src.len()` pixels into `dst` (half as many, at least one).
fn decimate_row(src: &[f32], row: &mut [f32]) {
    let (w, nw) = (src.len(), row.len());
    let k = [1.0f32, 3.0, 3.0, 1.0];
    let at = |i: isize, n: usize| i.clamp(0, n as isize - 1) as usize;
    let edge = |x: usize| {
        let c = 2 * x as isize;
        (-1..3)
            .zip(&k)
            .map(|(d, &kk)| kk * src[at(c + d, w)])
            .sum::<f32>()
            / 8.0
    };
    // Interior columns read 2x − 1 ..= 2x + 2 without clamping: the pairs (2x − 1, 2x) and
    // (2x + 1, 2x + 2), as two strided iterators (which vectorise; a slice per column did not).
    let last = if 2 * nw + 1 < w { nw } else { nw - 1 };
    let odd = src.get(1..).unwrap_or_default();
    let pairs = odd
        .chunks_exact(2)
        .zip(odd.get(2..).unwrap_or_default().chunks_exact(2));
    for (o, (p, q)) in row.iter_mut().take(last).skip(1).zip(pairs) {
        *o = (p[0] + 3.0 * (p[1] + q[0]) + q[1]) / 8.0;
    }
    row[0] = edge(0);
    for (x, o) in row.iter_mut().enumerate().skip(last.max(1)) {
        *o = edge(x);
    }
}

/// [1 3 3 1]/8 down the columns of `h` rows of `nw` pixels, row `y` written by `row(y, dst)`
/// (already decimated along x) when first read. Four rows are kept, not the whole
/// half-width image: an output row shares two of its four with the next. `out`: nw × h/2
/// zeros.
fn decimate_columns(
    nw: usize,
    h: usize,
    mut out: Vec<f32>,
    mut row: impl FnMut(usize, &mut [f32]),
) -> (Vec<f32>, usize, usize) {
    let nh = (h / 2).max(1);
    let k = [1.0f32, 3.0, 3.0, 1.0];
    let at = |i: isize| i.clamp(0, h as isize - 1) as usize;
    out.clear();
    out.resize(nw * nh, 0.0);
    // Input row i lives in slot i % 4: one output row's rows (at most four consecutive
    // indices) never share a slot.
    let mut ring = vec![0f32; 4 * nw];
    let mut held = [usize::MAX; 4];
    for (y, o) in out.chunks_exact_mut(nw).enumerate() {
        let c = 2 * y as isize;
        for (d, &kk) in (-1..3).zip(&k) {
            let i = at(c + d);
            let slot = &mut ring[i % 4 * nw..(i % 4 + 1) * nw];
            if held[i % 4] != i {
                row(i, slot);
                held[i % 4] = i;
            }
            for (o, &v) in o.iter_mut().zip(&*slot) {
                *o += kk * v / 8.0;
            }
        }
    }
    (out, nw, nh)
}

/// Per pixel: luma, central-difference gradients and 5-point Laplacian (zero on the border),
/// interleaved (see [`Level::px`]).
fn level_pixels(img: &[f32], w: usize, h: usize, mut px: Vec<[f32; 4]>) -> Vec<[f32; 4]> {
    px.clear();
    px.extend(img.iter().map(|&v| [v, 0.0, 0.0, 0.0]));
    if w < 3 || h < 3 {
        return px;
    }
    for y in 1..h - 1 {
        let (up, mid, dn) = (
            &img[(y - 1) * w..y * w],
            &img[y * w..(y + 1) * w],
            &img[(y + 1) * w..(y + 2) * w],
        );
        let row = &mut px[y * w + 1..(y + 1) * w - 1];
        let taps = mid.windows(3).zip(&up[1..w - 1]).zip(&dn[1..w - 1]);
        for (p, ((m, &u), &d)) in row.iter_mut().zip(taps) {
            p[1] = 0.5 * (m[2] - m[0]);
            p[2] = 0.5 * (d - u);
            p[3] = m[2] + m[0] + d + u - 4.0 * m[1];
        }
    }
    px
}

/// Bilinear read of the gradients at (x, y), inside [0, w − 1) × [0, h − 1) (the luma itself is
/// read with the spline, see `spline_at`).
#[inline(always)]
fn bilinear_gradient(v: &[[f32; 4]], w: usize, x: f64, y: f64) -> [f32; 2] {
    // x, y ≥ 0: truncation is the floor (and needs no libm call without SSE4.1).
    // Through i32 (level coordinates are small): one conversion each way, where usize takes
    // a sequence of them on x86-64.
    let (xs, ys) = (x as i32, y as i32);
    let (tx, ty) = ((x - xs as f64) as f32, (y - ys as f64) as f32);
    let (x0, y0) = (xs as usize, ys as usize);
    let i = y0 * w + x0;
    let (a, b, c, d) = (v[i], v[i + 1], v[i + w], v[i + w + 1]);
    let mut o = [0f32; 2];
    for (k, o) in o.iter_mut().enumerate() {
        let k = k + 1;
        let top = a[k] + tx * (b[k] - a[k]);
        let bot = c[k] + tx * (d[k] - c[k]);
        *o = top + ty * (bot - top);
    }
    o
}

/// Turn samples into cubic B-spline coefficients in place (the recursive filter of Unser,
/// IEEE Signal Process. Mag. 1999, mirror boundaries), rows then columns.
fn spline_prefilter(img: &mut [f32], w: usize, h: usize) {
    let z = 3f64.sqrt() - 2.0;
    // Causal start: the mirrored signal's sum of z^k c[k], truncated where z^k < 1e-9.
    let horizon = (1e-9f64.ln() / z.abs().ln()).ceil() as usize;
    // Rows four at a time, interleaved: each row's recursion is one long dependency chain,
    // and four independent chains run in the time of about one. A last group of fewer rows
    // leaves its other lanes at zero, and they are not written back. Rows of one pixel stay
    // as they are.
    const R: usize = 4;
    let mut quad = vec![[0f64; R]; w];
    for group in img.chunks_mut(R * w) {
        if w < 2 {
            break;
        }
        quad.iter_mut().for_each(|q| *q = [0.0; R]);
        for (j, row) in group.chunks_exact(w).enumerate() {
            for (q, &v) in quad.iter_mut().zip(row) {
                q[j] = v as f64 * 6.0;
            }
        }
        let mut sum = [0f64; R];
        let mut zk = 1.0;
        for q in quad.iter().take(horizon) {
            for (s, &v) in sum.iter_mut().zip(q) {
                *s += zk * v;
            }
            zk *= z;
        }
        quad[0] = sum;
        for k in 1..w {
            let prev = quad[k - 1];
            for (v, p) in quad[k].iter_mut().zip(prev) {
                *v += z * p;
            }
        }
        let (last, before) = (quad[w - 1], quad[w - 2]);
        for ((v, l), b) in quad[w - 1].iter_mut().zip(last).zip(before) {
            *v = z / (z * z - 1.0) * (l + z * b);
        }
        for k in (0..w - 1).rev() {
            let next = quad[k + 1];
            for (v, n) in quad[k].iter_mut().zip(next) {
                *v = z * (n - *v);
            }
        }
        for (j, row) in group.chunks_exact_mut(w).enumerate() {
            for (v, q) in row.iter_mut().zip(&quad) {
                *v = q[j] as f32;
            }
        }
    }
    // Columns: the same recursion as the rows', run on a strip of columns at once row by row,
    // so that it reads memory in order (one column at a time strides through the whole
    // level) and the strip's f64 copy stays in cache (a copy of the whole level does not, and
    // its fresh pages cost as much as the filter). Each column sees the same operations in the
    // same order: the result is the same.
    if h < 2 {
        return;
    }
    // At most 64 KiB of strip: below the allocator's mmap threshold (128 KiB), so that it
    // costs no fresh pages either.
    const MAX_STRIP: usize = 64;
    let strip = (8192 / h).clamp(8, MAX_STRIP).min(w);
    let mut c = vec![0f64; h * strip];
    let mut sum = [0f64; MAX_STRIP];
    let last = z / (z * z - 1.0);
    for x0 in (0..w).step_by(strip) {
        let sw = strip.min(w - x0);
        let c = &mut c[..h * sw];
        for (dst, src) in c.chunks_exact_mut(sw).zip(img.chunks_exact(w)) {
            for (d, &v) in dst.iter_mut().zip(&src[x0..x0 + sw]) {
                *d = v as f64 * 6.0;
            }
        }
        let sum = &mut sum[..sw];
        sum.fill(0.0);
        let mut zk = 1.0;
        for row in c.chunks_exact(sw).take(horizon) {
            for (s, &v) in sum.iter_mut().zip(row) {
                *s += zk * v;
            }
            zk *= z;
        }
        c[..sw].copy_from_slice(sum);
        for k in 1..h {
            let (done, rest) = c.split_at_mut(k * sw);
            let prev = &done[(k - 1) * sw..];
            for (v, &p) in rest[..sw].iter_mut().zip(prev) {
                *v += z * p;
            }
        }
        {
            let (done, rest) = c.split_at_mut((h - 1) * sw);
            let prev = &done[(h - 2) * sw..];
            for (v, &p) in rest.iter_mut().zip(prev) {
                *v = last * (*v + z * p);
            }
        }
        for k in (0..h - 1).rev() {
            let (head, tail) = c.split_at_mut((k + 1) * sw);
            let next = &tail[..sw];
            for (v, &n) in head[k * sw..].iter_mut().zip(next) {
                *v = z * (n - *v);
            }
        }
        for (src, dst) in c.chunks_exact(sw).zip(img.chunks_exact_mut(w)) {
            for (o, &v) in dst[x0..x0 + sw].iter_mut().zip(src) {
                *o = v as f32;
            }
        }
    }
}

/// Cubic B-spline read of a level's luma at (x, y) from its coefficients (indices clamped at
/// the border). Unlike bilinear or Catmull-Rom reads, whose slope at a sample is the central
/// difference (a sub-pixel move of a texture at ω rad/px appears sin ω / ω as large), the
/// spline moves a texture by nearly what it is asked to (3 sin ω / (ω (2 + cos ω)): 0.994 at
/// ω = 1 against 0.84). The difference matters for neighbour steps that move the frame's
/// corner by less than a pixel: there the fractional offset grows steadily from the centre,
/// and a read that undershoots it is read back as too large a magnification (+5 % of a 0.11 %
/// step on a random texture with bilinear reads).
#[inline(always)]
fn spline_at(coef: &[f32], w: usize, h: usize, x: f64, y: f64) -> f32 {
    // Six times the B-spline weights; the product of the two axes' 1/6 is applied once at
    // the end (eight divisions per read cost more than the rest of the weights).
    let weights = |t: f32| {
        let (t2, t3) = (t * t, t * t * t);
        let u = 1.0 - t;
        [
            u * u * u,
            4.0 - 6.0 * t2 + 3.0 * t3,
            1.0 + 3.0 * t + 3.0 * t2 - 3.0 * t3,
            t3,
        ]
    };
    // x, y ≥ 0 (callers read inside the level): truncation is the floor.
    // Through i32, as in `bilinear_gradient`.
    let (xs, ys) = (x as i32, y as i32);
    let (wx, wy) = (
        weights((x - xs as f64) as f32),
        weights((y - ys as f64) as f32),
    );
    let (xi, yi) = (xs as usize, ys as usize);
    let tap_row = |row: &[f32], cols: [usize; 4]| -> f32 {
        cols.iter().zip(&wx).map(|(&c, &wk)| wk * row[c]).sum()
    };
    let mut v = 0f32;
    if xi >= 1 && xi + 2 < w && yi >= 1 && yi + 2 < h {
        // Inside: four contiguous taps per row, no clamping.
        for (ky, &wyk) in wy.iter().enumerate() {
            let start = (yi - 1 + ky) * w + xi - 1;
            v += wyk * tap_row(&coef[start..start + 4], [0, 1, 2, 3]);
        }
        return v * (1.0 / 36.0);
    }
    let clamp = |v: isize, n: usize| v.clamp(0, n as isize - 1) as usize;
    let (x0, y0) = (xi as isize, yi as isize);
    let cols = [0, 1, 2, 3].map(|k| clamp(x0 - 1 + k as isize, w));
    for (ky, &wyk) in wy.iter().enumerate() {
        let row = &coef[clamp(y0 - 1 + ky as isize, h) * w..];
        v += wyk * tap_row(row, cols);
    }
    v * (1.0 / 36.0)
}

/// Result of aligning one frame pair.
struct PairFit {
    /// Scale and shift (full-resolution px) taking template coordinates to moving coordinates.
    warp: Warp,
    residual: f64,
    residual_start: f64,
    uncertainty_px: f64,
    pixels: usize,
    /// The last Gauss-Newton step at the finest level (px at the corner).
    last_step_px: f64,
}

/// Solve the n×n system `a·x = b` (Gaussian elimination, partial pivoting); None if singular.
fn solve<const N: usize>(mut a: [[f64; N]; N], mut b: [f64; N]) -> Option<[f64; N]> {
    for c in 0..N {
        let p = (c..N).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() < 1e-300 {
            return None;
        }
        a.swap(c, p);
        b.swap(c, p);
        let (pivot_row, pivot_b) = (a[c], b[c]);
        for (row, br) in a.iter_mut().zip(b.iter_mut()).skip(c + 1) {
            let f = row[c] / pivot_row[c];
            for (v, &pv) in row.iter_mut().zip(&pivot_row).skip(c) {
                *v -= f * pv;
            }
            *br -= f * pivot_b;
        }
    }
    let mut x = [0f64; N];
    for c in (0..N).rev() {
        let mut s = b[c];
        for k in c + 1..N {
            s -= a[c][k] * x[k];
        }
        x[c] = s / a[c][c];
    }
    Some(x)
}

/// Parameters of [`align_pair`]: scale, shift x, shift y, gain, offset, blur (constant, along
/// x, along y).
const NP: usize = 8;

/// The pair model at one level: moving(c + (x − c)·s + t) ≈ a·template(x) + b + β(x)·Δtemplate(x).
#[derive(Debug, Clone, Copy)]
struct Model {
    scale: f64,
    /// Shift in this level's pixels.
    shift: [f64; 2],
    gain: f64,
    offset: f64,
    blur: [f64; 3],
}

/// Normal equations of one Gauss-Newton step, with the weighted residual statistics.
struct Normal {
    h: [[f64; NP]; NP],
    g: [f64; NP],
    r2: f64,
    /// Σ r² without the Huber weights.
    r2_plain: f64,
    wsum: f64,
    n: usize,
    abs_r: Vec<f32>,
}

/// Pixels per block of [`accumulate`]: the Jacobian rows of a block are kept column-wise so
/// that the normal equations are sums of contiguous f32 products (vectorised), added into f64
/// once per block.
const BLOCK: usize = 256;

/// Σ a·b in eight independent lanes (so that the compiler may vectorise the sum).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// One template pixel against the moving level under model `m`.
struct Sample {
    /// Residual: moving − (gain·template + offset + blur·Δtemplate).
    r: f32,
    /// Template luma and Laplacian.
    a: f32,
    la: f32,
    /// Where the pixel lands in the moving level.
    at: [f64; 2],
    /// Offset from the centre, and the same over `corner`.
    d: [f64; 2],
    u: [f32; 2],
}

/// Template pixel `[x, y]` under model `m` (`inv_corner`: 1 / the centre-to-corner distance);
/// None where it lands outside the moving level.
#[inline(always)]
fn sample(
    tl: &Level,
    ml: &Level,
    cl: [f64; 2],
    inv_corner: f64,
    m: &Model,
    [xi, yi]: [u32; 2],
) -> Option<Sample> {
    let (xmax, ymax) = (ml.w as f64 - 1.001, ml.h as f64 - 1.001);
    let (x, y) = (xi as f64, yi as f64);
    let (dx, dy) = (x - cl[0], y - cl[1]);
    let (mx, my) = (
        cl[0] + dx * m.scale + m.shift[0],
        cl[1] + dy * m.scale + m.shift[1],
    );
    if mx < 0.0 || mx >= xmax || my < 0.0 || my >= ymax {
        return None;
    }
    let [a, _, _, la] = tl.px[yi as usize * tl.w + xi as usize];
    let mv = spline_at(&ml.coef, ml.w, ml.h, mx, my);
    let (ux, uy) = ((dx * inv_corner) as f32, (dy * inv_corner) as f32);
    let blur = (m.blur[0] + m.blur[1] * ux as f64 + m.blur[2] * uy as f64) as f32;
    Some(Sample {
        r: mv - m.gain as f32 * a - m.offset as f32 - blur * la,
        a,
        la,
        at: [mx, my],
        d: [dx, dy],
        u: [ux, uy],
    })
}

/// Every how many selected pixels the optics' residual is measured.
const RESIDUAL_START_STRIDE: usize = 4;

/// RMS residual of `m` over every `stride`-th of the template's selected pixels that land
/// inside the moving level (unweighted: what [`accumulate`] gives with no Huber cut, without
/// its normal equations).
fn rms_residual(
    tl: &Level,
    ml: &Level,
    cl: [f64; 2],
    corner: f64,
    m: &Model,
    stride: usize,
) -> f64 {
    let (mut r2, mut n) = (0f64, 0f64);
    let inv_corner = 1.0 / corner;
    for &px in tl.sel.iter().step_by(stride.max(1)) {
        if let Some(s) = sample(tl, ml, cl, inv_corner, m, px) {
            r2 += (s.r * s.r) as f64;
            n += 1.0;
        }
    }
    (r2 / n.max(1.0)).sqrt()
}

/// Up to [`BLOCK`] pixels of [`accumulate`], column-wise: each Jacobian column, the Huber
/// weights, the residuals and the weighted residuals.
struct Block {
    jc: [[f32; BLOCK]; NP],
    wv: [f32; BLOCK],
    r: [f32; BLOCK],
    wr: [f32; BLOCK],
    fill: usize,
}

impl Block {
    /// Add the block's sums (vectorised f32 dot products) into `o`'s f64 ones, and empty it.
    fn flush(&mut self, o: &mut Normal) {
        let n = self.fill;
        let (wv, r, wr) = (&self.wv[..n], &self.r[..n], &self.wr[..n]);
        let mut wj = [0f32; BLOCK];
        for i in 0..NP {
            let ji = &self.jc[i][..n];
            o.g[i] += dot(ji, wr) as f64;
            for ((o, &a), &w) in wj.iter_mut().zip(ji).zip(wv) {
                *o = a * w;
            }
            for (hk, jk) in o.h[i].iter_mut().zip(&self.jc).skip(i) {
                *hk += dot(&wj[..n], &jk[..n]) as f64;
            }
        }
        o.r2 += dot(wr, r) as f64;
        o.r2_plain += dot(r, r) as f64;
        o.wsum += dot(wv, &[1.0; BLOCK][..n]) as f64;
        o.n += n;
        self.fill = 0;
    }
}

/// Accumulate the Huber-weighted normal equations of `m` over the template's selected pixels
/// whose warped position lies inside the moving level.
fn accumulate(
    tl: &Level,
    ml: &Level,
    cl: [f64; 2],
    corner: f64,
    m: &Model,
    huber: f64,
    keep_residuals: bool,
) -> Normal {
    let mut o = Normal {
        h: [[0f64; NP]; NP],
        g: [0f64; NP],
        r2: 0.0,
        r2_plain: 0.0,
        wsum: 0.0,
        n: 0,
        abs_r: Vec::with_capacity(if keep_residuals { tl.sel.len() } else { 0 }),
    };
    let mut block = Block {
        jc: [[0f32; BLOCK]; NP],
        wv: [0f32; BLOCK],
        r: [0f32; BLOCK],
        wr: [0f32; BLOCK],
        fill: 0,
    };
    let huber32 = huber as f32;
    // One division per pass, not two per pixel.
    let inv_corner = 1.0 / corner;
    for &px in &tl.sel {
        let Some(Sample {
            r,
            a,
            la,
            at: [mx, my],
            d: [dx, dy],
            u: [ux, uy],
        }) = sample(tl, ml, cl, inv_corner, m, px)
        else {
            continue;
        };
        // The gradients only steer Gauss-Newton; the value sets where it converges, so it is
        // read with the spline (in `sample`).
        let [bx, by] = bilinear_gradient(&ml.px, ml.w, mx, my);
        let j = [
            bx * dx as f32 + by * dy as f32,
            bx,
            by,
            -a,
            -1.0,
            -la,
            -la * ux,
            -la * uy,
        ];
        // Branch-free (a Huber cut through the residuals mispredicts often): 1 up to the
        // threshold, threshold / |r| beyond it.
        let wgt = (huber32 / r.abs()).min(1.0);
        let f = block.fill;
        for (col, &v) in block.jc.iter_mut().zip(&j) {
            col[f] = v;
        }
        block.wv[f] = wgt;
        block.r[f] = r;
        block.wr[f] = wgt * r;
        block.fill += 1;
        if keep_residuals {
            o.abs_r.push(r.abs());
        }
        if block.fill == BLOCK {
            block.flush(&mut o);
        }
    }
    block.flush(&mut o);
    for i in 0..NP {
        for k in 0..i {
            o.h[i][k] = o.h[k][i];
        }
    }
    o
}

/// Align `moving` to `template` (pyramids of two neighbouring frames): find scale s about `c`,
/// shift t, gain a, offset b and blur β with
/// moving(c + (x − c)·s + t) ≈ a·template(x) + b + β(x)·Δtemplate(x), by Gauss-Newton with Huber
/// weights, coarse to fine (levels `coarsest` down to `finest`), starting from `scale0`. Both
/// frames carry their own defocus. A defocus blur is symmetric and moves no edge, but a blur
/// difference left unmodelled is partly explained as a magnification (both lower the texture's
/// frequencies): 1.3e-5 of scale per px² of blur-variance difference on a random texture. The
/// linearised blur term β (heat equation: blurring by variance v adds (v/2)·Δ), linear across
/// the frame, takes most of it up; the gain absorbs contrast, exposure and vignetting drift.
fn align_pair(
    template: &[Level],
    moving: &[Level],
    c: [f64; 2],
    scale0: f64,
    p: &RegisterParams,
    finest: usize,
    coarsest: usize,
) -> PairFit {
    let finest = finest.min(coarsest);
    let mut m = Model {
        scale: scale0,
        shift: [0.0, 0.0],
        gain: 1.0,
        offset: 0.0,
        blur: [0.0; 3],
    };
    let mut fit = PairFit {
        warp: Warp::scaling(scale0, c),
        residual: f64::NAN,
        residual_start: f64::NAN,
        uncertainty_px: f64::INFINITY,
        pixels: 0,
        last_step_px: f64::INFINITY,
    };
    let mut huber = f64::INFINITY;
    for l in (finest..=coarsest).rev() {
        let (tl, ml) = (&template[l], &moving[l]);
        let f = (1u64 << l) as f64;
        // Level maps conjugate exactly (x₀ = (x_l + ½)·2^l − ½): the centre moves, the scale
        // stays, a shift divides by 2^l.
        let cl = [(c[0] + 0.5) / f - 0.5, (c[1] + 0.5) / f - 0.5];
        let corner = (cl[0].max(tl.w as f64 - 1.0 - cl[0]).powi(2)
            + cl[1].max(tl.h as f64 - 1.0 - cl[1]).powi(2))
        .sqrt()
        .max(1.0);
        // Coarse levels only need to land in the next level's basin. The finest stops when a
        // step moves the corner by under 0.01 px: 25 times below the trust bound
        // (`max_uncertainty_px`) and below every measured step's own standard error on the
        // sim and the real stacks (0.005–0.12 px). Against 0.002 px it saves a fifth of the
        // work and moves no chained warp by more than 0.005 px on the real stacks.
        let last_level = l == finest;
        let tol = if last_level { 0.01 } else { 0.02 * f };
        let mut converged = None;
        for it in 0..p.iterations {
            let ne = accumulate(tl, ml, cl, corner, &m, huber, it == 0);
            if ne.n < 64 {
                break;
            }
            let (r2_plain, n) = (ne.r2_plain, ne.n);
            // Huber threshold from the residuals' MAD (robust σ), refreshed each level.
            let mut abs_r = ne.abs_r;
            if !abs_r.is_empty() {
                let mid = abs_r.len() / 2;
                let (_, med, _) = abs_r.select_nth_unstable_by(mid, f32::total_cmp);
                huber = (1.345 * 1.4826 * *med as f64).max(1e-6);
            }
            let Some(d) = solve(ne.h, ne.g.map(|v| -v)) else {
                break;
            };
            m.scale += d[0];
            m.shift[0] += d[1];
            m.shift[1] += d[2];
            m.gain += d[3];
            m.offset += d[4];
            for (b, dd) in m.blur.iter_mut().zip(&d[5..]) {
                *b += dd;
            }
            let step = (d[0].abs() * corner + d[1].abs() + d[2].abs()) * f;
            if last_level {
                // Standard errors from the Gauss-Newton covariance σ²·H⁻¹. Neighbouring
                // residuals are correlated (blur), so this is optimistic; counting one
                // effective sample per 2×2 block makes it honest to a factor of about two.
                let sigma2 = ne.r2 / (ne.wsum - NP as f64).max(1.0) * 4.0;
                let mut var = [f64::INFINITY; 3];
                for (i, v) in var.iter_mut().enumerate() {
                    let mut e = [0f64; NP];
                    e[i] = 1.0;
                    if let Some(col) = solve(ne.h, e) {
                        *v = sigma2 * col[i];
                    }
                }
                fit.uncertainty_px = (var[0] * corner * corner + var[1] + var[2]).sqrt() * f;
                fit.pixels = ne.n;
            }
            if last_level {
                fit.last_step_px = step;
            }
            if step < tol {
                // Converged: the residual at the model before this last, sub-tolerance step
                // stands for the residual after alignment, one pass over the pixels cheaper.
                // It is the higher of the two by up to about 2 % on the sim (the step's gain
                // and blur terms), which leans `Auto`'s "better than the optics" test toward
                // the optics.
                converged = Some((r2_plain / n.max(1) as f64).sqrt());
                break;
            }
        }
        if last_level {
            // The residual after alignment, and with the optics' warp (same photometry).
            let rms = |mm: &Model, stride| rms_residual(tl, ml, cl, corner, mm, stride);
            fit.residual = converged.unwrap_or_else(|| rms(&m, 1));
            // The optics' residual on every 4th selected pixel (≈ 12 000 of the finest
            // level's 49 000 at 1024×768): within 1.3 % of all pixels' on the sim scenes, for
            // a test that asks for 5 %, every frame's source unchanged; registration 5–7 %
            // cheaper.
            fit.residual_start = rms(
                &Model {
                    scale: scale0,
                    shift: [0.0, 0.0],
                    ..m
                },
                RESIDUAL_START_STRIDE,
            );
        }
        // To the next level's pixels, or to full resolution after the finest.
        let k = if l == finest { f } else { 2.0 };
        m.shift = [m.shift[0] * k, m.shift[1] * k];
    }
    fit.warp = Warp {
        scale: m.scale,
        principal_point_px: c,
        shift_px: m.shift,
    };
    fit
}

/// Measure every frame's warp to the reference frame from the images: each frame is aligned
/// to its neighbour toward the reference (adjacent frames differ little in blur, the way
/// focus-stack chains them), and the steps are chained. `optics` holds the optics' prediction
/// (the starting point, and the fallback for a step that is not trustworthy in `Auto` mode).
pub fn estimate(
    luma: Vec<Vec<f32>>,
    width: usize,
    height: usize,
    optics: &[Warp],
    reference: usize,
    params: &RegisterParams,
) -> StackRegistration {
    let chain = Chain::new(width, height, optics, reference, params);
    let luma: Vec<std::sync::Mutex<Vec<f32>>> =
        luma.into_iter().map(std::sync::Mutex::new).collect();
    estimate_chain(chain, luma.len(), |k, chain| {
        // Each frame's luma is taken once, by the one task that builds its pyramid.
        let mut l = luma[k]
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        chain.pyramid(std::mem::take(&mut *l))
    })
}

/// [`estimate`] from the frames themselves (their luma read as the pyramids are built).
pub fn estimate_frames(
    frames: &[Image],
    optics: &[Warp],
    reference: usize,
    params: &RegisterParams,
) -> StackRegistration {
    let (width, height) = frames.first().map_or((0, 0), |f| (f.width, f.height));
    let chain = Chain::new(width, height, optics, reference, params);
    estimate_chain(chain, frames.len(), |k, chain| chain.pyramid_of(&frames[k]))
}

/// Build the `n` frames' pyramids (`pyramid(k, chain)`) and align every frame to its parent,
/// in parallel, then link the steps. A pair is aligned as soon as both its pyramids exist, by
/// the worker that built the second (its levels still in cache), so that pyramids and
/// alignments overlap instead of meeting at a barrier.
fn estimate_chain(
    mut chain: Chain,
    n: usize,
    pyramid: impl Fn(usize, &Chain) -> Pyramid + Sync,
) -> StackRegistration {
    use std::sync::atomic::{AtomicU8, Ordering};
    use std::sync::OnceLock;
    use std::sync::{Arc, Mutex, PoisonError};
    let reference = chain.reference;
    // A pyramid lives from its building until the last pair that reads it is aligned; then
    // its buffers go to the next pyramids (`Chain::recycle`).
    let pyramids: Vec<Mutex<Option<Arc<Pyramid>>>> = (0..n).map(|_| Mutex::new(None)).collect();
    let steps: Vec<OnceLock<PairFit>> = (0..n).map(|_| OnceLock::new()).collect();
    // Pyramids each pair still waits for (frame i and its parent).
    let pending: Vec<AtomicU8> = (0..n).map(|_| AtomicU8::new(2)).collect();
    {
        let chain = &chain;
        // The pairs that read frame k's pyramid: its own and its children's.
        let readers = move |k: usize| {
            let children = [k.checked_sub(1), Some(k + 1)];
            std::iter::once(k)
                .chain(children.into_iter().flatten())
                .filter(move |&j| j < n && j != reference && (j == k || chain.parent(j) == k))
        };
        // Pairs still to read each pyramid.
        let unread: Vec<AtomicU8> = (0..n)
            .map(|k| AtomicU8::new(readers(k).count() as u8))
            .collect();
        let slot = |k: usize| pyramids[k].lock().unwrap_or_else(PoisonError::into_inner);
        let read = |k: usize| {
            if unread[k].fetch_sub(1, Ordering::AcqRel) == 1 {
                // The last reader is done with it (and has dropped its handle).
                if let Some(p) = slot(k).take().and_then(|p| Arc::try_unwrap(p).ok()) {
                    chain.recycle(p);
                }
            }
        };
        let (steps, pending, pyramid, slot, read) = (&steps, &pending, &pyramid, &slot, &read);
        rayon::scope(|s| {
            for k in chain.order() {
                s.spawn(move |s| {
                    *slot(k) = Some(Arc::new(pyramid(k, chain)));
                    for j in readers(k) {
                        if pending[j].fetch_sub(1, Ordering::AcqRel) != 1 {
                            continue;
                        }
                        s.spawn(move |_| {
                            let q = chain.parent(j);
                            // One lock at a time: each handle is cloned and its lock let go.
                            let parent = slot(q).clone();
                            let frame = slot(j).clone();
                            if let (Some(parent), Some(frame)) = (parent, frame) {
                                if let Some(fit) = chain.align(j, &parent, &frame) {
                                    // Each pair is aligned once, so this fills an empty slot.
                                    steps[j].get_or_init(|| fit);
                                }
                            }
                            read(q);
                            read(j);
                        });
                    }
                });
            }
        });
    }
    // Outward from the reference, so that each parent is done before its child.
    for i in chain.order() {
        chain.link(i, steps[i].get());
    }
    chain.finish()
}

/// A frame's luma pyramid, as [`Chain`] aligns it.
pub struct Pyramid(Vec<Level>);

/// Registration built frame by frame, outward from the reference ([`estimate`] runs it on a
/// whole stack; the daemon feeds it frames as the camera delivers them, issue 13 §2): each
/// frame is aligned to its parent (its neighbour toward the reference), which must already be
/// linked.
pub struct Chain {
    width: usize,
    height: usize,
    optics: Vec<Warp>,
    reference: usize,
    params: RegisterParams,
    /// The reference's principal point, the centre of every step's magnification.
    c: [f64; 2],
    finest: usize,
    coarsest: usize,
    warps: Vec<Option<Warp>>,
    frames: Vec<Option<FrameRegistration>>,
    /// Buffers of the pyramids already read, for the next ones.
    spare: Spare,
    /// The lens's breathing as the accepted image steps measured it, against the optics'.
    breathing: Breathing,
}

/// Least-squares fit, through the origin, of the measured log magnification step of each
/// accepted pair against the optics' prediction for it: y = β·x, x = ln(optics' step), y =
/// ln(measured step). β = 1 is a lens that breathes as the optics say (the thin lens, or the
/// manifest's scales), 0 one that keeps its magnification. A real lens breathes smoothly over
/// its sweep, so the pairs measured so far predict the step of a pair whose own images do not
/// tell it (too little texture), better than the optics do where the two disagree.
#[derive(Debug, Clone, Copy, Default)]
struct Breathing {
    sxy: f64,
    sxx: f64,
    pairs: usize,
}

impl Breathing {
    /// Pairs it takes before the fit replaces the optics' step: one accepted image step
    /// already says more about this lens than the thin lens does.
    const MIN_PAIRS: usize = 1;
    /// A pair whose predicted step is below this (|ln|) says nothing of β.
    const MIN_STEP: f64 = 1e-5;

    fn add(&mut self, optics_step: f64, measured_step: f64) {
        let (x, y) = (optics_step.ln(), measured_step.ln());
        if x.abs() >= Self::MIN_STEP && y.is_finite() {
            self.sxy += x * y;
            self.sxx += x * x;
            self.pairs += 1;
        }
    }

    /// β, once enough pairs measured it.
    fn factor(&self) -> Option<f64> {
        (self.pairs >= Self::MIN_PAIRS && self.sxx > 0.0).then(|| self.sxy / self.sxx)
    }

    /// The step the measured breathing predicts where the optics predict `optics_step`.
    fn step(&self, optics_step: f64) -> f64 {
        self.factor()
            .map_or(optics_step, |b| (b * optics_step.ln()).exp())
    }
}

impl Chain {
    pub fn new(
        width: usize,
        height: usize,
        optics: &[Warp],
        reference: usize,
        params: &RegisterParams,
    ) -> Self {
        let c = optics
            .get(reference)
            .map(|w| w.principal_point_px)
            .unwrap_or([0.0, 0.0]);
        let mut coarsest = 0;
        while (width.min(height) >> (coarsest + 1)) >= params.coarsest_side_px.max(8) {
            coarsest += 1;
        }
        let mut finest = 0;
        while finest < coarsest
            && (width >> (finest + 1)) * (height >> (finest + 1)) >= params.finest_level_px
        {
            finest += 1;
        }
        Chain {
            width,
            height,
            optics: optics.to_vec(),
            reference,
            params: params.clone(),
            c,
            finest,
            coarsest,
            warps: vec![None; optics.len()],
            frames: vec![None; optics.len()],
            spare: Spare::default(),
            breathing: Breathing::default(),
        }
    }

    /// Frame `i`'s neighbour toward the reference.
    pub fn parent(&self, i: usize) -> usize {
        if i < self.reference {
            i + 1
        } else {
            i.saturating_sub(1)
        }
    }

    /// An order in which every parent comes before its children: the reference, then outward.
    pub fn order(&self) -> impl Iterator<Item = usize> + use<> {
        let (r, n) = (self.reference, self.optics.len());
        (r..n).chain((0..r.min(n)).rev())
    }

    /// [`Chain::pyramid`] of a frame's luma, read from the frame.
    pub fn pyramid_of(&self, frame: &Image) -> Pyramid {
        Pyramid(pyramid_of_frame(
            frame,
            self.finest,
            self.coarsest,
            &self.spare,
        ))
    }

    /// Give back a pyramid no longer read: its buffers serve the next ones.
    pub fn recycle(&self, pyramid: Pyramid) {
        self.spare.retire(pyramid.0);
    }

    /// The pyramid [`Chain::align`] reads (the coarse-to-fine levels this frame size uses).
    pub fn pyramid(&self, luma: Vec<f32>) -> Pyramid {
        Pyramid(pyramid(
            luma,
            (self.width, self.height),
            self.finest,
            self.coarsest,
            &self.spare,
        ))
    }

    /// The image step from frame `i`'s parent to frame `i`; None in `Optics` mode.
    fn align(&self, i: usize, parent: &Pyramid, frame: &Pyramid) -> Option<PairFit> {
        let q = self.parent(i);
        (self.params.mode != Registration::Optics).then(|| {
            align_pair(
                &parent.0,
                &frame.0,
                self.c,
                self.optics[i].scale / self.optics[q].scale,
                &self.params,
                self.finest,
                self.coarsest,
            )
        })
    }

    /// Align frame `i` to its parent (linked already) and link it: its warp to the reference.
    /// The reference's own pyramids are not read.
    pub fn add(&mut self, i: usize, parent: Option<&Pyramid>, frame: &Pyramid) -> Warp {
        let step = match parent {
            Some(p) if i != self.reference => self.align(i, p, frame),
            _ => None,
        };
        self.link(i, step.as_ref())
    }

    /// Frame `i`'s warp to the reference from the measured step (None: the optics'), chained
    /// onto its parent's; returns the warp used.
    fn link(&mut self, i: usize, step: Option<&PairFit>) -> Warp {
        let (c, params, width, height) = (self.c, &self.params, self.width, self.height);
        let optics_scale = self.optics[i].scale;
        if i == self.reference {
            let w = Warp {
                scale: optics_scale,
                principal_point_px: c,
                shift_px: self.optics[i].shift_px,
            };
            self.warps[i] = Some(w);
            self.frames[i] = Some(FrameRegistration {
                scale: optics_scale,
                shift_px: self.optics[i].shift_px,
                optics_scale,
                source: "reference",
                residual: 0.0,
                residual_optics: 0.0,
                uncertainty_px: 0.0,
                note: None,
            });
            return w;
        }
        let q = self.parent(i);
        let optics_ratio = optics_scale / self.optics[q].scale;
        // Where a pair's own images do not tell its step, the breathing the other pairs
        // measured does (the optics' until one pair has).
        let beta = self.breathing.factor();
        let fallback = Warp::scaling(self.breathing.step(optics_ratio), c);
        let measured = |what: String| match beta {
            Some(b) => format!(
                "{what}; the step is the breathing the other pairs measured ({b:.2} of the \
                 optics')"
            ),
            None => what,
        };
        let fell_back = |source: &'static str| if beta.is_some() { "breathing" } else { source };
        let (step, source, fit_info, note) = match step {
            None => (fallback, "optics", None, None),
            Some(f) => {
                let why = trust(f, &fallback, width, params);
                let better = f.residual <= params.min_improvement * f.residual_start;
                match (params.mode, why) {
                    (Registration::Image, _) => (f.warp, "image", Some(f), None),
                    (_, None) if better => (f.warp, "image", Some(f), None),
                    (_, None) => (
                        fallback,
                        fell_back("optics_agrees"),
                        Some(f),
                        Some(measured(format!(
                            "the image warp explains the frames no better than the optics' \
                             (residual {:.4} against {:.4})",
                            f.residual, f.residual_start
                        ))),
                    ),
                    (_, Some(why)) => (fallback, fell_back("optics"), Some(f), Some(measured(why))),
                }
            }
        };
        if source == "image" {
            self.breathing.add(optics_ratio, step.scale);
        }
        let parent = self.warps[q].unwrap_or(Warp::scaling(1.0, c));
        let chained = parent.then(&step);
        self.warps[i] = Some(chained);
        let mut used = chained;
        let (mut source, mut note) = (source, note);
        let gap = max_displacement(&chained, &self.optics[i], width, height);
        if params.mode == Registration::Auto && source == "image" && gap <= params.agree_px {
            used = self.optics[i];
            source = "optics_agrees";
            note = Some(format!(
                "the image estimate agrees with the optics within {gap:.2} px"
            ));
        }
        self.frames[i] = Some(FrameRegistration {
            scale: used.scale,
            shift_px: used.shift_px,
            optics_scale,
            source,
            residual: fit_info.map_or(f64::NAN, |f| f.residual),
            residual_optics: fit_info.map_or(f64::NAN, |f| f.residual_start),
            uncertainty_px: fit_info.map_or(f64::NAN, |f| f.uncertainty_px),
            note,
        });
        Warp {
            scale: used.scale,
            principal_point_px: c,
            shift_px: used.shift_px,
        }
    }

    /// The stack's registration (a frame never linked keeps the optics' warp).
    pub fn finish(self) -> StackRegistration {
        StackRegistration {
            mode: self.params.mode,
            frames: self
                .frames
                .into_iter()
                .zip(&self.optics)
                .map(|(f, o)| f.unwrap_or_else(|| FrameRegistration::optics(o)))
                .collect(),
        }
    }
}

/// Largest distance (px) between where two warps put a reference pixel, over the frame (at
/// its corners: the difference of two similarities is affine).
pub fn max_displacement(a: &Warp, b: &Warp, width: usize, height: usize) -> f64 {
    let corners = [
        (0.0, 0.0),
        (width as f64 - 1.0, 0.0),
        (0.0, height as f64 - 1.0),
        (width as f64 - 1.0, height as f64 - 1.0),
    ];
    corners
        .iter()
        .map(|&(x, y)| {
            let dx = a.axis(0).at(x) - b.axis(0).at(x);
            let dy = a.axis(1).at(y) - b.axis(1).at(y);
            dx.hypot(dy)
        })
        .fold(0.0, f64::max)
}

/// Why a pair's image estimate is not trustworthy (None: it is); `predicted` is the step
/// without it (the optics', or the breathing the other pairs measured).
fn trust(f: &PairFit, predicted: &Warp, width: usize, p: &RegisterParams) -> Option<String> {
    let w = &f.warp;
    // NaN-safe: a step or error that is not a number is not trusted.
    if f.last_step_px.is_nan() || f.last_step_px > 0.05 {
        return Some(format!(
            "did not converge (last step {:.3} px)",
            f.last_step_px
        ));
    }
    if f.pixels < 1000 {
        return Some(format!("only {} pixels overlap", f.pixels));
    }
    if f.uncertainty_px.is_nan() || f.uncertainty_px > p.max_uncertainty_px {
        return Some(format!(
            "uncertain: ±{:.3} px at the corner (too little texture)",
            f.uncertainty_px
        ));
    }
    if (w.scale / predicted.scale - 1.0).abs() > p.max_scale_step {
        return Some(format!(
            "scale step {:.5} far from the predicted {:.5}",
            w.scale, predicted.scale
        ));
    }
    let shift = w.shift_px[0].hypot(w.shift_px[1]);
    if shift > p.max_shift_fraction * width as f64 {
        return Some(format!("shift {shift:.1} px is implausible"));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_copies_luma_and_scale_samples_about_principal_point() {
        let (w, h) = (9, 7);
        let data: Vec<u8> = (0..w * h).map(|i| (i % w * 10 + i / w) as u8).collect();
        let img = Image::from_u8(w, h, 1, data).unwrap();
        let mut out = vec![0.0; w * h];
        Warp::IDENTITY.luma_into(&img, 0..h, 0..w, &mut out);
        assert_eq!(out[3 * w + 4], img.sample(3 * w + 4));
        // Scale 2 about the centre (4, 3): reference pixel (5, 3) reads frame pixel (6, 3).
        let warp = Warp::scaling(2.0, [4.0, 3.0]);
        let mut one = [0.0; 1];
        warp.sample_into(&img, 5, 3, &mut one);
        assert!((one[0] - img.sample(3 * w + 6)).abs() < 1e-6);
        let mut band = vec![0.0; 3];
        warp.luma_into(&img, 3..4, 4..7, &mut band);
        assert!((band[1] - img.sample(3 * w + 6)).abs() < 1e-6);
        // Half-pixel positions interpolate linearly along a linear ramp.
        let warp = Warp::scaling(1.5, [4.0, 3.0]);
        warp.sample_into(&img, 5, 3, &mut one); // frame x = 5.5
        let expect = 0.5 * (img.sample(3 * w + 5) + img.sample(3 * w + 6));
        assert!((one[0] - expect).abs() < 1e-6);
    }

    #[test]
    fn luma_tables_match_the_weighted_sum_in_both_sample_types() {
        let (w, h) = (5, 3);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 37 % 256) as u8).collect();
        let img = Image::from_u8(w, h, 3, rgb.clone()).unwrap();
        let wide = Image::from_u16(w, h, 3, rgb.iter().map(|&v| v as u16 * 257).collect());
        let (mut a, mut b) = (vec![0f32; w * h], vec![0f32; w * h]);
        Warp::IDENTITY.luma_into(&img, 0..h, 0..w, &mut a);
        Warp::IDENTITY.luma_into(&wide.unwrap(), 0..h, 0..w, &mut b);
        for (i, p) in rgb.chunks_exact(3).enumerate() {
            let [r, g, bl] = [p[0], p[1], p[2]].map(f32::from);
            // The tables give the bits of the weighted sum itself.
            let expect = (0.2126 * r + 0.7152 * g + 0.0722 * bl) * (1.0 / 255.0);
            assert_eq!(
                a[i].to_bits(),
                expect.to_bits(),
                "{i}: {} vs {expect}",
                a[i]
            );
            assert!((b[i] - expect).abs() < 1e-6, "{i}: {} vs {expect}", b[i]);
        }
        // A warped read goes through the same tables: a half-pixel shift averages neighbours.
        let shifted = Warp {
            shift_px: [0.5, 0.0],
            ..Warp::IDENTITY
        };
        let mut row = vec![0f32; 2];
        shifted.luma_into(&img, 1..2, 1..3, &mut row);
        assert!((row[0] - 0.5 * (a[w + 1] + a[w + 2])).abs() < 1e-6);
    }

    #[test]
    fn decimation_is_the_separable_1331_filter_with_clamped_borders() {
        // Odd sizes: the last output column and row reach past the border.
        for (w, h) in [(37, 23), (8, 6), (3, 2), (2, 5), (1, 1)] {
            let img: Vec<f32> = (0..w * h)
                .map(|i| ((i * 7919) % 101) as f32 / 101.0)
                .collect();
            let (out, nw, nh) = decimate(&img, w, h, &Spare::default());
            assert_eq!((nw, nh), ((w / 2).max(1), (h / 2).max(1)));
            let k = [1.0f32, 3.0, 3.0, 1.0];
            let at = |i: isize, n: usize| i.clamp(0, n as isize - 1) as usize;
            for y in 0..nh {
                for x in 0..nw {
                    let mut v = 0f32;
                    for (dy, ky) in (-1..3).zip(k) {
                        for (dx, kx) in (-1..3).zip(k) {
                            let (sx, sy) = (at(2 * x as isize + dx, w), at(2 * y as isize + dy, h));
                            v += ky * kx * img[sy * w + sx] / 64.0;
                        }
                    }
                    assert!((out[y * nw + x] - v).abs() < 1e-6, "{w}x{h} at ({x}, {y})");
                }
            }
        }
    }

    #[test]
    fn pyramids_from_recycled_buffers_equal_fresh_ones() {
        let spare = Spare::default();
        // Larger frames first, so that smaller levels land in bigger, used buffers.
        for (k, (w, h)) in [(300, 220), (260, 200), (300, 220)].into_iter().enumerate() {
            let img = textured_frame(w, h, &Warp::IDENTITY, 1.0, 7 + k as u64);
            for finest in [0, 1] {
                let fresh = pyramid_of_frame(&img, finest, 3, &Spare::default());
                let reused = pyramid_of_frame(&img, finest, 3, &spare);
                assert_eq!(fresh.len(), reused.len());
                for (a, b) in fresh.iter().zip(&reused) {
                    assert_eq!((a.w, a.h), (b.w, b.h));
                    assert_eq!(a.px, b.px);
                    assert_eq!(a.sel, b.sel);
                    assert_eq!(a.coef, b.coef);
                }
                spare.retire(reused);
            }
        }
        // The buffers did come back for reuse.
        assert!(!spare.bufs().px.is_empty() && !spare.bufs().f32s.is_empty());
    }

    #[test]
    fn spline_coefficients_interpolate_the_samples() {
        // Wider than one strip of the column pass, with a partial last strip.
        for (w, h) in [(150, 37), (70, 9), (5, 4)] {
            let img: Vec<f32> = (0..w * h)
                .map(|i| ((i * 7919) % 101) as f32 / 101.0)
                .collect();
            let mut coef = img.clone();
            spline_prefilter(&mut coef, w, h);
            for y in 1..h - 2 {
                for x in 1..w - 2 {
                    let v = spline_at(&coef, w, h, x as f64, y as f64);
                    assert!((v - img[y * w + x]).abs() < 1e-4, "{w}x{h} at ({x}, {y})");
                }
            }
        }
    }

    /// [`select_pixels`] by its definition: the inner pixels whose squared gradient reaches the
    /// 75th percentile of every seventh inner pixel (raster order).
    fn strongest_quarter(px: &[[f32; 4]], w: usize, h: usize) -> Vec<[u32; 2]> {
        let g2 = |[x, y]: [u32; 2]| {
            let p = px[y as usize * w + x as usize];
            p[1].powi(2) + p[2].powi(2)
        };
        let inner: Vec<[u32; 2]> = (1..h as u32 - 1)
            .flat_map(|y| (1..w as u32 - 1).map(move |x| [x, y]))
            .collect();
        let mut sample: Vec<f32> = inner.iter().step_by(7).map(|&i| g2(i)).collect();
        let q = sample.len() * 3 / 4;
        let (_, &mut t, _) = sample.select_nth_unstable_by(q, f32::total_cmp);
        inner.into_iter().filter(|&i| g2(i) >= t).collect()
    }

    #[test]
    fn large_levels_select_the_strongest_quarter_of_their_inner_pixels() {
        let (w, h) = (301, 203);
        let img: Vec<f32> = (0..w * h)
            .map(|i| (((i % w) as f32 * 0.37).sin() * ((i / w) as f32 * 0.11).cos()).powi(3))
            .collect();
        let px = level_pixels(&img, w, h, Vec::new());
        let sel = select_pixels(&px, w, h, Vec::new());
        assert_eq!(sel, strongest_quarter(&px, w, h));
        let frac = sel.len() as f64 / ((w - 2) * (h - 2)) as f64;
        assert!((0.2..0.3).contains(&frac), "{frac}");
        // Rows shorter than the sampling stride: the seventh pixels run on across rows.
        let (nw, nh) = (5, 9001);
        let narrow: Vec<f32> = (0..nw * nh).map(|i| ((i * 7919) % 101) as f32).collect();
        let px = level_pixels(&narrow, nw, nh, Vec::new());
        assert_eq!(
            select_pixels(&px, nw, nh, Vec::new()),
            strongest_quarter(&px, nw, nh)
        );
        // Small levels keep every inner pixel.
        let small = select_pixels(
            &level_pixels(&img[..50 * 40], 50, 40, Vec::new()),
            50,
            40,
            Vec::new(),
        );
        assert_eq!(small.len(), 48 * 38);
        assert_eq!((small[0], small[47], small[48]), ([1, 1], [48, 1], [1, 2]));
    }

    /// A band-limited texture (random sinusoids) seen through `warp` with a Gaussian blur of
    /// `sigma_px` (exact: each sinusoid is attenuated by exp(−σ²|ω|²/2)).
    fn textured_frame(w: usize, h: usize, warp: &Warp, sigma_px: f64, seed: u64) -> Image {
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        let mut rnd = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let waves: Vec<[f64; 4]> = (0..48)
            .map(|_| {
                let (r, a) = (0.05 + 0.9 * rnd(), std::f64::consts::TAU * rnd());
                let amp = 0.5 / (1.0 + 4.0 * r);
                [r * a.cos(), r * a.sin(), std::f64::consts::TAU * rnd(), amp]
            })
            .collect();
        let norm: f64 = waves.iter().map(|v| v[3]).sum();
        let [cx, cy] = warp.principal_point_px;
        let data: Vec<u16> = (0..w * h)
            .map(|i| {
                // Frame pixel q shows reference point p = c + (q − shift − c)/scale.
                let (qx, qy) = ((i % w) as f64, (i / w) as f64);
                let px = cx + (qx - warp.shift_px[0] - cx) / warp.scale;
                let py = cy + (qy - warp.shift_px[1] - cy) / warp.scale;
                let mut v = 0.0;
                for [wx, wy, ph, amp] in &waves {
                    // A blur of σ px in the frame is σ/scale in reference coordinates.
                    let s2 = (sigma_px / warp.scale).powi(2);
                    let att = (-0.5 * s2 * (wx * wx + wy * wy)).exp();
                    v += amp * att * (wx * px + wy * py + ph).sin();
                }
                ((0.5 + 0.45 * v / norm) * 65535.0).round() as u16
            })
            .collect();
        Image::from_u16(w, h, 1, data).unwrap()
    }

    fn luma(img: &Image) -> Vec<f32> {
        let mut l = vec![0f32; img.width * img.height];
        Warp::IDENTITY.luma_into(img, 0..img.height, 0..img.width, &mut l);
        l
    }

    #[test]
    fn warps_compose_and_know_what_they_cover() {
        let c = [50.0, 40.0];
        let a = Warp {
            scale: 1.02,
            principal_point_px: c,
            shift_px: [1.5, -0.5],
        };
        let b = Warp {
            scale: 0.99,
            principal_point_px: c,
            shift_px: [-0.25, 2.0],
        };
        let ab = a.then(&b);
        for p in [0.0, 17.0, 99.0] {
            let direct = ab.axis(0).at(p);
            let chained = b.axis(0).at(a.axis(0).at(p));
            assert!((direct - chained).abs() < 1e-12);
            let direct = ab.axis(1).at(p);
            let chained = b.axis(1).at(a.axis(1).at(p));
            assert!((direct - chained).abs() < 1e-12);
        }
        // Magnified 2 % about x = 50 and shifted 1.5 px: column 0 maps to -1 + 1.5 = 0.5.
        assert!(a.covers(0, 40, 101, 81));
        // Column 100 maps to 50 + 51 + 1.5 = 102.5 > 100.
        assert!(!a.covers(100, 40, 101, 81));
        assert!(Warp::IDENTITY.covers(100, 80, 101, 81));
    }

    #[test]
    fn image_registration_recovers_scale_and_shift_through_defocus() {
        let (w, h) = (320, 240);
        let c = [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0];
        // Near → far; the last frame is the reference. Scales stray from the thin lens'
        // prediction (breathing), shifts are jitter; blur changes from frame to frame.
        let truth = [
            (1.012, [0.8, -1.3], 2.5),
            (1.008, [-1.6, 0.4], 1.0),
            (1.005, [1.1, 1.9], 0.5),
            (1.001, [-0.3, -0.7], 1.5),
            (1.0, [0.0, 0.0], 3.0),
        ];
        let frames: Vec<Image> = truth
            .iter()
            .map(|&(s, t, sigma)| {
                let warp = Warp {
                    scale: s,
                    principal_point_px: c,
                    shift_px: t,
                };
                textured_frame(w, h, &warp, sigma, 11)
            })
            .collect();
        // The optics predict twice the breathing and no shifts.
        let optics: Vec<Warp> = truth
            .iter()
            .map(|&(s, _, _)| Warp::scaling(1.0 + 2.0 * (s - 1.0), c))
            .collect();
        let params = RegisterParams::default();
        let reg = estimate(frames.iter().map(luma).collect(), w, h, &optics, 4, &params);
        for (i, (f, &(s, t, _))) in reg.frames.iter().zip(&truth).enumerate() {
            assert!(
                (f.scale - s).abs() < 1e-4,
                "frame {i}: scale {} vs {s}",
                f.scale
            );
            for a in 0..2 {
                assert!(
                    (f.shift_px[a] - t[a]).abs() < 0.05,
                    "frame {i}: shift {:?} vs {t:?}",
                    f.shift_px
                );
            }
            if i < 4 {
                assert_eq!(f.source, "image", "frame {i}: {:?}", f.note);
                assert!(f.residual < f.residual_optics, "frame {i}: {f:?}");
                assert!(f.uncertainty_px < params.max_uncertainty_px, "{f:?}");
            }
        }
        // Optics mode leaves the prediction as it is.
        let optics_only = estimate(
            frames.iter().map(luma).collect(),
            w,
            h,
            &optics,
            4,
            &RegisterParams {
                mode: Registration::Optics,
                ..params
            },
        );
        assert!(optics_only
            .frames
            .iter()
            .zip(&optics)
            .all(|(f, o)| f.scale == o.scale && f.shift_px == [0.0, 0.0]));
    }

    /// Flat grey with faint noise, independent from seed to seed: nothing to register on.
    fn featureless_frame(w: usize, h: usize, seed: u64) -> Image {
        let data: Vec<u8> = (0..w * h)
            .map(|i| {
                // splitmix64 of (pixel, frame).
                let mut z = (i as u64) ^ (seed << 40);
                z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
                z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
                z ^= z >> 31;
                127 + (z % 3) as u8
            })
            .collect();
        Image::from_u8(w, h, 1, data).unwrap()
    }

    #[test]
    fn a_step_the_images_do_not_tell_takes_the_breathing_the_other_steps_measured() {
        let (w, h) = (320, 240);
        let c = [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0];
        // A lens that keeps its magnification (every frame at scale 1), where the optics
        // predict the thin lens's breathing; the nearest frame has no texture to register on.
        let blur = [2.5, 1.0, 0.5, 1.5, 3.0];
        let frames: Vec<Image> = blur
            .iter()
            .enumerate()
            .map(|(i, &sigma)| match i {
                0 => featureless_frame(w, h, 7),
                _ => textured_frame(w, h, &Warp::scaling(1.0, c), sigma, 11),
            })
            .collect();
        let thin_lens = [1.03, 1.02, 1.012, 1.005, 1.0];
        let optics: Vec<Warp> = thin_lens.iter().map(|&s| Warp::scaling(s, c)).collect();
        let reg = estimate(
            frames.iter().map(luma).collect(),
            w,
            h,
            &optics,
            4,
            &RegisterParams::default(),
        );
        for (i, f) in reg.frames.iter().enumerate().skip(1).take(3) {
            assert_eq!(f.source, "image", "frame {i}: {f:?}");
            assert!((f.scale - 1.0).abs() < 1e-4, "frame {i}: {f:?}");
        }
        // The optics' step would put the nearest frame at 1.03 / 1.02 of its neighbour's scale
        // (+1 %: 2 px at this frame's corner); the measured breathing keeps it.
        let f = &reg.frames[0];
        assert_eq!(f.source, "breathing", "{f:?}");
        assert!(
            f.note.as_deref().is_some_and(|n| n.contains("breathing")),
            "{f:?}"
        );
        assert!((f.scale - 1.0).abs() < 2e-4, "{f:?}");
    }

    #[test]
    fn auto_registration_falls_back_to_the_optics_without_texture() {
        let (w, h) = (160, 120);
        let c = [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0];
        let frame = |seed: u64| featureless_frame(w, h, seed);
        let frames = [frame(1), frame(2), frame(3)];
        let optics = [
            Warp::scaling(1.01, c),
            Warp::scaling(1.005, c),
            Warp::scaling(1.0, c),
        ];
        let reg = estimate(
            frames.iter().map(luma).collect(),
            w,
            h,
            &optics,
            2,
            &RegisterParams::default(),
        );
        // Noise may look precise (pixel-sized grain) but explains nothing: either way the
        // optics' warp is used, and the note says why.
        for (f, o) in reg.frames.iter().zip(&optics).take(2) {
            assert!(matches!(f.source, "optics" | "optics_agrees"), "{f:?}");
            assert!(f.note.is_some());
            assert!((f.scale - o.scale).abs() < 1e-12 && f.shift_px == [0.0, 0.0]);
        }
    }

    #[test]
    fn sub_pixel_neighbour_steps_are_not_read_as_extra_magnification() {
        // Steps of 0.15 % move the 512×384 frame's corner by 0.48 px: the fractional offset of
        // every read then grows steadily from the centre outwards, where an interpolation that
        // undershoots sub-pixel moves (bilinear: the 4-frame chain read 5 % too large) biases
        // the scale. Stack-wide breathing of this size is what a calibration sweep measures.
        let (w, h) = (512, 384);
        let c = [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0];
        let n = 5;
        let truth: Vec<(f64, f64)> = (0..n)
            .map(|i| (1.0 + 0.0015 * (n - 1 - i) as f64, 1.0 + 0.25 * i as f64))
            .collect();
        let frames: Vec<Image> = truth
            .iter()
            .map(|&(s, sigma)| textured_frame(w, h, &Warp::scaling(s, c), sigma, 5))
            .collect();
        let optics: Vec<Warp> = truth.iter().map(|&(s, _)| Warp::scaling(s, c)).collect();
        let params = RegisterParams {
            mode: Registration::Image,
            ..RegisterParams::default()
        };
        let reg = estimate(
            frames.iter().map(luma).collect(),
            w,
            h,
            &optics,
            n - 1,
            &params,
        );
        for (i, (f, &(s, _))) in reg.frames.iter().zip(&truth).enumerate() {
            assert!(
                (f.scale - s).abs() < 1.5e-5,
                "frame {i}: scale {} vs {s} ({:+.2} % of the step to the reference)",
                f.scale,
                100.0 * ((f.scale - 1.0) / (s - 1.0) - 1.0)
            );
        }
    }
}

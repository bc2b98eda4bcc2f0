//! The direct depth-from-focus path: a per-frame focus measure on the registered frames,
//! streaming argmax with sub-frame refinement in dioptres, a per-pixel confidence, and an
//! edge-aware, confidence-weighted regularisation of the dioptre map.
//!
//! Frames are consumed one at a time ([`FocusState::update`]): memory is a handful of per-pixel
//! accumulators, independent of the number of frames.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::imageio::{quantise, round_non_negative, Image, LUMA_WEIGHTS};

use super::register::{taps, AxisMap, Tap, Warp};

/// Local sharpness operators compared in the issue (choose by measurement, see the report).
/// `SmlNoiseCorrected` is the default: on the sim's outdoor scene it cut the pixels off by
/// more than 25 % from 16.4 % (`SmlSmoothed`) to 6.0 % and lifted the all-in-focus image above
/// the oracle (43.05 against 42.10 dB, bilinear composition, confidence⁴ smoothing); on HCI
/// antinous, which has no noise to correct, it cost BadPix(0.07) 32.4 → 36.0 %. Plain SML is
/// dominated by sensor noise, whose finest-scale energy does not change with focus (sim
/// slanted plane, 1024×768, 17 frames: median AbsRel 205 %, it picks the defocused frames); a
/// 3×3 binomial before the Laplacian removes most of that and keeps SML's sharp response to
/// texture (slanted plane 1.1 %, tabletop 3.3 %, HCI
/// antinous disparity MSE×100 34.6 / BadPix(0.07) 33 %), where Tenengrad, robust too, gives
/// 0.8 %, 4.1 % and 49.3 / 49.7 %.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FocusMeasure {
    /// Sum-modified-Laplacian (Nayar): Σ_window |2I − I₋ₓ − I₊ₓ| + |2I − I₋ᵧ − I₊ᵧ|.
    Sml,
    /// SML of the luma smoothed by a 3×3 binomial first: the Laplacian's response to
    /// pixel-level sensor noise (which does not change with focus) drops by about 4×, the
    /// response to texture at a few pixels' scale much less.
    SmlSmoothed,
    /// SML of the smoothed luma minus half its response to white noise, estimated from the
    /// raw luma's SML (κ = √((6/16)²/6) = 0.153 is the ratio of the two responses to white
    /// noise): frames whose noise is stronger (a renderer's or a sensor's, JPEG's) no longer
    /// win where there is no texture, while texture of a few pixels' period keeps most of its
    /// score. Clamped at zero. The default.
    SmlNoiseCorrected,
    /// Band energy: Σ_window (G₁ ∗ I − G₃ ∗ I)², the luma's energy between about 1 and 3 px
    /// of Gaussian scale (a 5-tap binomial, σ = 1, against three boxes of radius 2, 3, 3,
    /// σ ≈ 3.2). Texture at 6–20 px period keeps its contrast over several frames either side
    /// of focus and loses it steadily beyond, while pixel noise, which dominates the finest
    /// scale, hardly reaches this band.
    BandEnergy,
    /// Tenengrad: Σ_window of the squared Sobel gradient magnitude.
    Tenengrad,
    /// Local grey-level variance over the window.
    Variance,
}

impl FocusMeasure {
    /// Every value (the OpenAPI document lists them).
    pub const ALL: [Self; 6] = [
        Self::Sml,
        Self::SmlSmoothed,
        Self::SmlNoiseCorrected,
        Self::BandEnergy,
        Self::Tenengrad,
        Self::Variance,
    ];
}

/// A window (sub-rectangle of the reference frame) to compute on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Window {
    pub x0: usize,
    pub y0: usize,
    pub width: usize,
    pub height: usize,
}

impl Window {
    pub fn full(width: usize, height: usize) -> Self {
        Window {
            x0: 0,
            y0: 0,
            width,
            height,
        }
    }
    pub fn len(&self) -> usize {
        self.width * self.height
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// E|SML| of the 3×3-binomial-smoothed luma over E|SML| of the raw luma, for white noise: each
/// second difference of the smoothed field has (6/16)² of the variance factor 6 of the raw one.
const WHITE_NOISE_SML_RATIO: f32 = 0.153_093_11;

/// Share of the white-noise response that [`FocusMeasure::SmlNoiseCorrected`] removes. Half,
/// by measurement: the whole of it removes noise's score on average but leaves many pixels at
/// the clamp (zero), where the sub-frame fit has nothing to fit (outdoor median AbsRel 2.50 %
/// at 1, 1.94 % at 0.5, 2.00 % at 0.35; pixels off by > 25 %: 2.2 %, 6.0 %, 9.5 %).
const NOISE_CORRECTION: f32 = 0.5 * WHITE_NOISE_SML_RATIO;

/// Confidence ramp on the share of a pixel's peak score that survives the noise correction
/// (½ for white noise, ≈ 1 for texture): a peak made of noise gets no confidence whatever its
/// contrast. [0.5, 0.75] by measurement (with confidence² smoothing): outdoor pixels off by
/// more than 25 % 6.0 → 3.2 %, tabletop 16.9 → 15.1 %, slanted plane beyond 5 % 7.1 → 6.6 %,
/// HCI antinous MSE×100 37.8 → 36.2 (BadPix 36.0 → 36.4 %).
const NOISE_SHARE_RAMP: [f32; 2] = [0.5, 0.75];

/// Rows per parallel work item (its halo of radius + the operator's support is recomputed:
/// keep bands tall).
const BAND_ROWS: usize = 32;

/// Box radii whose chain approximates the coarse Gaussian of [`FocusMeasure::BandEnergy`]
/// (variance Σ r(r+1)/3 = 2 + 4 + 4 = 10 px²).
const BAND_BOXES: [usize; 3] = [2, 3, 3];

impl FocusMeasure {
    /// Rows (and columns) of luma a pixel's per-pixel measure reads either side of it.
    fn support(self) -> usize {
        match self {
            FocusMeasure::BandEnergy => BAND_BOXES.iter().sum(),
            _ => 2,
        }
    }
}

/// Sum over `rows` of the paper's average-gradient term sqrt((gx² + gy²)/2) (0–255 luma,
/// forward differences); `luma` starts at row `ly0` and must hold the row after each.
fn band_gradient(luma: &[f32], ly0: usize, rows: std::ops::Range<usize>, w: usize) -> f64 {
    let mut g = 0f64;
    let n = w - 1;
    for y in rows {
        let r = (y - ly0) * w;
        let (here, right, below) = (
            &luma[r..r + n],
            &luma[r + 1..r + 1 + n],
            &luma[r + w..r + w + n],
        );
        // Eight independent partial sums: the loop vectorises (sqrt included).
        let mut lanes = [0f32; 8];
        let term = |a: f32, b: f32, c: f32| {
            let (gx, gy) = ((b - a) * 255.0, (c - a) * 255.0);
            ((gx * gx + gy * gy) * 0.5).sqrt()
        };
        let chunks = here
            .chunks_exact(8)
            .zip(right.chunks_exact(8))
            .zip(below.chunks_exact(8));
        for ((a, b), c) in chunks {
            for k in 0..8 {
                lanes[k] += term(a[k], b[k], c[k]);
            }
        }
        let tail = n - n % 8;
        let rest: f32 = (tail..n).map(|x| term(here[x], right[x], below[x])).sum();
        g += (lanes.iter().sum::<f32>() + rest) as f64;
    }
    g
}

/// Confidence of a pixel that only part of the stack sees is scaled by (seen / frames)^p. By
/// measurement on the slanted plane (whose near edge is the strip the magnified near frames
/// miss): p = 2 brings the pixels beyond 5 % from 7.4 % to 5.7 %; 4 and 8 give 5.6 % and 5.8 %.
const COVERAGE_POWER: f32 = 2.0;

/// Per-pixel running accumulators of the focus measure over the frames seen so far.
pub struct FocusState {
    pub window: Window,
    frames_seen: usize,
    /// The frame folded last (frames come one neighbour after the other, in either order).
    last_k: Option<usize>,
    best_v: Vec<f32>,
    best_i: Vec<u16>,
    prev_v: Vec<f32>,
    next_v: Vec<f32>,
    last_v: Vec<f32>,
    sum_v: Vec<f32>,
    min_v: Vec<f32>,
    /// Registered luma of the sharpest frame so far: a cheap all-in-focus guide image.
    guide: Vec<f32>,
    /// Its colour (normalised RGB), set with the guide from three-channel frames; empty
    /// otherwise.
    guide_colour: Vec<[f32; 3]>,
    /// At the best frame, the uncorrected smoothed SML (noise-corrected measure only; NaN
    /// otherwise): the corrected-to-uncorrected ratio tells texture (≈ 1) from noise (≈ ½).
    best_aux: Vec<f32>,
    /// Frames that cover each pixel, where some frame does not (a magnified or shifted frame
    /// sees less than the reference); None when every frame covers every pixel.
    covered: Option<Vec<u16>>,
    /// Band work buffers, handed from band to band and from one [`FocusState::update`] to the
    /// next (at most one per band task running at once): a stream folds one frame per call, and
    /// fresh buffers for every band of every frame made its fold 2.5× slower at 17 × 2736×2192
    /// with every large buffer a fresh mapping, as the daemon then ran (4.6–5.3 s against
    /// 1.9–2.0 s). Dropped with the state, at the end of a capture.
    work: std::sync::Mutex<Vec<BandWork>>,
}

/// A band's work buffers: its measure, the uncorrected measure, the measure's own scratch.
#[derive(Default)]
struct BandWork {
    fm: Vec<f32>,
    aux: Vec<f32>,
    scratch: MeasureScratch,
}

/// Mutable view of the accumulators of a band of rows.
struct Band<'a> {
    best_v: &'a mut [f32],
    best_i: &'a mut [u16],
    prev_v: &'a mut [f32],
    next_v: &'a mut [f32],
    last_v: &'a mut [f32],
    sum_v: &'a mut [f32],
    min_v: &'a mut [f32],
}

impl Band<'_> {
    /// Argmax with both neighbours kept. Frames come in either order, one neighbour after
    /// the other (`last`: the frame folded before `k`, `k ∓ 1`): when a frame becomes the best,
    /// the value of the frame before it is known (`last_v`) and the one after it is filled in
    /// by the next frame.
    fn fold(&mut self, k: usize, last: Option<usize>, fm: &[f32]) {
        let k16 = k as u16;
        let ascending = last.is_none_or(|l| l < k);
        let last16 = last.map(|l| l as u16);
        for (i, &f) in fm.iter().enumerate() {
            if Some(self.best_i[i]) == last16 {
                if ascending {
                    self.next_v[i] = f;
                } else {
                    self.prev_v[i] = f;
                }
            }
            if f > self.best_v[i] {
                self.best_v[i] = f;
                self.best_i[i] = k16;
                if ascending {
                    self.prev_v[i] = self.last_v[i];
                    self.next_v[i] = f32::NAN;
                } else {
                    self.next_v[i] = self.last_v[i];
                    self.prev_v[i] = f32::NAN;
                }
            }
            self.last_v[i] = f;
            // NaN: the frame does not cover the pixel (no evidence either way).
            if !f.is_nan() {
                self.sum_v[i] += f;
            }
            self.min_v[i] = self.min_v[i].min(f);
        }
    }
}

/// Reusable buffers of [`measure_on_frame_grid`].
#[derive(Default)]
struct MeasureScratch {
    luma: Vec<f32>,
    fm: Vec<f32>,
    aux: Vec<f32>,
    bufs: MeasureBufs,
}

/// Work buffers of [`band_measure`], kept from one frame to the next: allocating them afresh
/// for every frame and band faulted in about 60 000 new pages (0.25 GB) per 17-frame
/// 1024×768 stack, half of the whole reconstruction's.
#[derive(Default)]
struct MeasureBufs {
    pad2: Vec<f32>,
    pad: Vec<f32>,
    hz: Vec<f32>,
    m: Vec<f32>,
    hs: Vec<f32>,
    acc: Vec<f32>,
    energy: EnergyBufs,
}

/// Work buffers of [`band_energy_into`].
#[derive(Default)]
struct EnergyBufs {
    fine: Vec<f32>,
    coarse: Vec<f32>,
    next: Vec<f32>,
    tmp: Vec<f32>,
    padded: Vec<f32>,
    acc: Vec<f32>,
}

/// `v` as `n` zeros, its allocation kept: what `vec![0.0; n]` gives, without new pages.
fn zeroed(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    v.clear();
    v.resize(n, 0.0);
    v
}

/// Focus measure of one frame at the reference-window rows `rows`: computed on the frame's own
/// pixel grid (over the part of the frame that the reference window maps to), then sampled
/// bilinearly at each reference pixel's position in the frame (`tx`: the window's column taps
/// in this frame, the same for every band). Writes `rows.len() · win.width`
/// values into `out` (NaN where the frame does not cover the reference pixel: `cover_x` per
/// window column, rows checked here); returns the frame's average-gradient sum over the frame
/// rows this band owns (bands partition the mapped window's rows) and the number of terms.
#[allow(clippy::too_many_arguments)]
fn measure_on_frame_grid(
    img: &Image,
    warp: &Warp,
    measure: FocusMeasure,
    radius: usize,
    win: Window,
    rows: std::ops::Range<usize>,
    tx: &[Tap],
    cover_x: &[bool],
    scratch: &mut MeasureScratch,
    out: &mut [f32],
    out_aux: Option<&mut [f32]>,
) -> (f64, f64) {
    let (iw, ih) = (img.width, img.height);
    let (ax, ay) = (warp.axis(0), warp.axis(1));
    // Frame coordinate of reference coordinate p (clamped to the frame).
    let map = |p: usize, a: AxisMap, len: usize| -> usize {
        a.at(p as f64).clamp(0.0, (len - 1) as f64).floor() as usize
    };
    // The frame-grid window: where the reference window lands, plus the bilinear neighbour.
    let (fx0, fx1) = (
        map(win.x0, ax, iw),
        (map(win.x0 + win.width - 1, ax, iw) + 2).min(iw),
    );
    let (fy0, fy1) = (
        map(win.y0, ay, ih),
        (map(win.y0 + win.height - 1, ay, ih) + 2).min(ih),
    );
    let (fw, fh) = (fx1 - fx0, fy1 - fy0);
    // Frame rows (relative to the frame-grid window) this band samples.
    let by0 = map(win.y0 + rows.start, ay, ih) - fy0;
    let by1 = ((map(win.y0 + rows.end - 1, ay, ih) + 2).min(fy1)) - fy0;
    let halo = radius + measure.support();
    let ly0 = by0.saturating_sub(halo);
    let ly1 = (by1 + halo).min(fh);
    scratch.luma.resize((ly1 - ly0) * fw, 0.0);
    Warp::IDENTITY.luma_into(img, fy0 + ly0..fy0 + ly1, fx0..fx1, &mut scratch.luma);
    scratch.fm.resize((by1 - by0) * fw, 0.0);
    let with_aux = out_aux.is_some();
    if with_aux {
        scratch.aux.resize((by1 - by0) * fw, 0.0);
    }
    band_measure(
        measure,
        radius,
        &scratch.luma,
        ly0,
        fh,
        fw,
        by0..by1,
        &mut scratch.fm,
        with_aux.then_some(scratch.aux.as_mut_slice()),
        &mut scratch.bufs,
    );
    // Bilinear from the frame grid to the reference rows, separably: a frame row is
    // interpolated along x once and kept while the next reference row reads it too (they
    // share one of their two frame rows), then the two rows are blended. Each value gets the
    // same operations as a direct bilinear read.
    let ty = taps(win.y0 + rows.start..win.y0 + rows.end, ih, ay);
    let resample = |src: &[f32], dst: &mut [f32]| {
        let mut held: [(usize, Vec<f32>); 2] = [
            (usize::MAX, vec![0f32; win.width]),
            (usize::MAX, vec![0f32; win.width]),
        ];
        // The slot holding frame row `i` (filled if neither does), never the one holding `keep`.
        let slot_of = |held: &mut [(usize, Vec<f32>); 2], i: usize, keep: usize| -> usize {
            if let Some(k) = held.iter().position(|h| h.0 == i) {
                return k;
            }
            let k = usize::from(held[0].0 == keep);
            let r = i * fw;
            for (o, u) in held[k].1.iter_mut().zip(tx) {
                let (c0, c1) = (u.i0 - fx0, u.i1 - fx0);
                *o = src[r + c0] + u.t * (src[r + c1] - src[r + c0]);
            }
            held[k].0 = i;
            k
        };
        for (orow, t) in dst.chunks_exact_mut(win.width).zip(&ty) {
            let (i0, i1) = (t.i0 - fy0 - by0, t.i1 - fy0 - by0);
            let k0 = slot_of(&mut held, i0, i1);
            let k1 = slot_of(&mut held, i1, i0);
            let (top, bot) = (&held[k0].1, &held[k1].1);
            for ((o, &a), &b) in orow.iter_mut().zip(top).zip(bot) {
                *o = a + t.t * (b - a);
            }
        }
    };
    resample(&scratch.fm, out);
    if let Some(a) = out_aux {
        resample(&scratch.aux, a);
    }
    let all_x = cover_x.iter().all(|&c| c);
    for (orow, y) in out.chunks_exact_mut(win.width).zip(win.y0 + rows.start..) {
        if !ay.covers(y, ih) {
            orow.fill(f32::NAN);
        } else if !all_x {
            for (o, &c) in orow.iter_mut().zip(cover_x) {
                if !c {
                    *o = f32::NAN;
                }
            }
        }
    }
    // Average gradient over the frame rows this band owns.
    let own0 = by0;
    let own1 = if rows.end == win.height {
        fh.saturating_sub(1)
    } else {
        map(win.y0 + rows.end, ay, ih) - fy0
    }
    .max(own0)
    .min(ly1.saturating_sub(1));
    let g = if fw >= 2 {
        band_gradient(&scratch.luma, ly0, own0..own1, fw)
    } else {
        0.0
    };
    (g, ((own1 - own0) * fw.saturating_sub(1)) as f64)
}

/// Focus measure of a band of `rows` (reference rows, inside `win`) of one registered frame.
/// `luma` holds registered luma for rows `ly0 .. ly0 + luma.len() / w` (window columns) and
/// must cover `rows` widened by `radius` + the measure's support (clamped to the window). With `aux`, a
/// [`FocusMeasure::SmlNoiseCorrected`] band also gets the uncorrected window sums there.
#[allow(clippy::too_many_arguments)]
fn band_measure(
    measure: FocusMeasure,
    radius: usize,
    luma: &[f32],
    ly0: usize,
    win_h: usize,
    w: usize,
    rows: std::ops::Range<usize>,
    out: &mut [f32],
    aux: Option<&mut [f32]>,
    bufs: &mut MeasureBufs,
) {
    let MeasureBufs {
        pad2,
        pad,
        hz,
        m,
        hs,
        acc,
        energy,
    } = bufs;
    let lrows = luma.len() / w;
    let ly1 = ly0 + lrows;
    let r = radius;
    // Rows of the per-pixel measure needed by the box filter.
    let my0 = rows.start.saturating_sub(r);
    let my1 = (rows.end + r).min(win_h);
    let mrows = my1 - my0;
    if measure == FocusMeasure::BandEnergy {
        band_energy_into(luma, ly0, win_h, w, my0..my1, energy, m);
        window_sums(measure, r, m, 1, my0, my1, w, rows, out, aux, hs, acc);
        return;
    }
    // Luma rows my0−2 ..= my1+1 (clamped), each with two replicated columns on either side.
    let pw2 = w + 4;
    let pad2 = zeroed(pad2, (mrows + 4) * pw2);
    for (j, prow) in pad2.chunks_exact_mut(pw2).enumerate() {
        let y = (my0 + j)
            .saturating_sub(2)
            .clamp(ly0, ly1 - 1)
            .min(win_h - 1);
        let src = &luma[(y - ly0) * w..(y - ly0 + 1) * w];
        prow[2..w + 2].copy_from_slice(src);
        prow[..2].fill(src[0]);
        prow[w + 2..].fill(src[w - 1]);
    }
    // Rows my0−1 ..= my1 with one border column, as the 3×3 operators read them: the luma
    // itself, or (SmlSmoothed) its 3×3 binomial smoothing.
    let pw = w + 2;
    let pad = zeroed(pad, (mrows + 2) * pw);
    if matches!(
        measure,
        FocusMeasure::SmlSmoothed | FocusMeasure::SmlNoiseCorrected
    ) {
        // Separable: [1 2 1] along each row, then down the columns.
        let hz = zeroed(hz, (mrows + 4) * pw);
        for (hrow, q) in hz.chunks_exact_mut(pw).zip(pad2.chunks_exact(pw2)) {
            let taps = q[..pw].iter().zip(&q[1..=pw]).zip(&q[2..pw + 2]);
            for (v, ((&a, &b), &c)) in hrow.iter_mut().zip(taps) {
                *v = a + 2.0 * b + c;
            }
        }
        for (j, prow) in pad.chunks_exact_mut(pw).enumerate() {
            let (a, b, c) = (
                &hz[j * pw..(j + 1) * pw],
                &hz[(j + 1) * pw..(j + 2) * pw],
                &hz[(j + 2) * pw..(j + 3) * pw],
            );
            for (v, ((&a, &b), &c)) in prow.iter_mut().zip(a.iter().zip(b).zip(c)) {
                *v = (a + 2.0 * b + c) * (1.0 / 16.0);
            }
        }
    } else {
        for (j, prow) in pad.chunks_exact_mut(pw).enumerate() {
            prow.copy_from_slice(&pad2[(j + 1) * pw2 + 1..(j + 1) * pw2 + 1 + pw]);
        }
    }
    let planes = if matches!(
        measure,
        FocusMeasure::Variance | FocusMeasure::SmlNoiseCorrected
    ) {
        2
    } else {
        1
    };
    let m = zeroed(m, planes * mrows * w);
    let (m1, m2) = m.split_at_mut(mrows * w);
    for j in 0..mrows {
        let up = &pad[j * pw..(j + 1) * pw];
        let mid = &pad[(j + 1) * pw..(j + 2) * pw];
        let dn = &pad[(j + 2) * pw..(j + 3) * pw];
        let row = &mut m1[j * w..(j + 1) * w];
        match measure {
            FocusMeasure::Sml | FocusMeasure::SmlSmoothed => {
                // Zipped equal-length slices: no bounds checks, the loop vectorises.
                let centre = mid[1..=w].iter().zip(&up[1..=w]).zip(&dn[1..=w]);
                let sides = mid[..w].iter().zip(&mid[2..w + 2]);
                for ((o, ((&c, &u), &d)), (&l, &rr)) in row.iter_mut().zip(centre).zip(sides) {
                    let c2 = 2.0 * c;
                    *o = (c2 - l - rr).abs() + (c2 - u - d).abs();
                }
            }
            FocusMeasure::SmlNoiseCorrected => {
                // The raw luma rows that the smoothed rows up / mid / dn are centred on.
                let raw = |k: usize| &pad2[(j + k) * pw2 + 1..(j + k) * pw2 + 1 + pw];
                let (ru, rm, rd) = (raw(1), raw(2), raw(3));
                let row2 = &mut m2[j * w..(j + 1) * w];
                for x in 0..w {
                    let c2 = 2.0 * mid[x + 1];
                    let sm = (c2 - mid[x] - mid[x + 2]).abs() + (c2 - up[x + 1] - dn[x + 1]).abs();
                    let r2 = 2.0 * rm[x + 1];
                    let rw = (r2 - rm[x] - rm[x + 2]).abs() + (r2 - ru[x + 1] - rd[x + 1]).abs();
                    row[x] = sm - NOISE_CORRECTION * rw;
                    row2[x] = sm;
                }
            }
            // Computed by `band_energy` above.
            FocusMeasure::BandEnergy => {}
            FocusMeasure::Tenengrad => {
                for x in 0..w {
                    let gx =
                        up[x + 2] + 2.0 * mid[x + 2] + dn[x + 2] - up[x] - 2.0 * mid[x] - dn[x];
                    let gy =
                        dn[x] + 2.0 * dn[x + 1] + dn[x + 2] - up[x] - 2.0 * up[x + 1] - up[x + 2];
                    row[x] = gx * gx + gy * gy;
                }
            }
            FocusMeasure::Variance => {
                let row2 = &mut m2[j * w..(j + 1) * w];
                for x in 0..w {
                    let c = mid[x + 1];
                    row[x] = c;
                    row2[x] = c * c;
                }
            }
        }
    }
    window_sums(measure, r, m, planes, my0, my1, w, rows, out, aux, hs, acc);
}

/// The window sums of the per-pixel measure planes `m` (rows `my0 .. my1`, `planes` of
/// them) over (2r+1)², written for `rows` (and, for the noise-corrected measure, the
/// uncorrected plane into `aux`).
#[allow(clippy::too_many_arguments)]
fn window_sums(
    measure: FocusMeasure,
    r: usize,
    m: &[f32],
    planes: usize,
    my0: usize,
    my1: usize,
    w: usize,
    rows: std::ops::Range<usize>,
    out: &mut [f32],
    mut aux: Option<&mut [f32]>,
    hs: &mut Vec<f32>,
    acc: &mut Vec<f32>,
) {
    let mrows = my1 - my0;
    // Separable box sum over (2r+1)² with clamped borders: running sums both ways.
    let hs = zeroed(hs, planes * mrows * w);
    for (src, dst) in m.chunks_exact(w).zip(hs.chunks_exact_mut(w)) {
        box_row(src, r, dst);
    }
    let n = ((2 * r + 1) * (2 * r + 1)) as f32;
    for p in 0..planes {
        let hp = &hs[p * mrows * w..(p + 1) * mrows * w];
        let hrow = |y: isize| -> &[f32] {
            let yy = (y.clamp(my0 as isize, my1 as isize - 1) as usize) - my0;
            &hp[yy * w..(yy + 1) * w]
        };
        let acc = zeroed(acc, w);
        let y0 = rows.start as isize;
        for dy in -(r as isize)..=r as isize {
            acc.iter_mut().zip(hrow(y0 + dy)).for_each(|(a, b)| *a += b);
        }
        for (oy, y) in rows.clone().enumerate() {
            let o = &mut out[oy * w..(oy + 1) * w];
            if measure == FocusMeasure::SmlNoiseCorrected {
                if p == 0 {
                    for (v, a) in o.iter_mut().zip(acc.iter()) {
                        *v = a.max(0.0);
                    }
                } else if let Some(aux) = aux.as_deref_mut() {
                    aux[oy * w..(oy + 1) * w].copy_from_slice(acc);
                }
            } else if p == 0 {
                o.copy_from_slice(acc);
            } else {
                // Variance = E[I²] − E[I]² (plane 0 already holds Σ I).
                for (v, s2) in o.iter_mut().zip(acc.iter()) {
                    let mean = *v / n;
                    *v = (s2 / n - mean * mean).max(0.0);
                }
            }
            let y = y as isize;
            let (add, sub) = (hrow(y + r as isize + 1), hrow(y - r as isize));
            for ((a, &ad), &sb) in acc.iter_mut().zip(add).zip(sub) {
                *a += ad - sb;
            }
        }
    }
}

/// Per-pixel band energy (G₁ ∗ I − G₃ ∗ I)² of [`FocusMeasure::BandEnergy`] for window rows
/// `my` (luma rows from `ly0`, replicated beyond the luma held and the window's `win_h` rows,
/// and beyond the row ends).
#[cfg(test)]
fn band_energy(
    luma: &[f32],
    ly0: usize,
    win_h: usize,
    w: usize,
    my: std::ops::Range<usize>,
) -> Vec<f32> {
    let mut e = Vec::new();
    band_energy_into(luma, ly0, win_h, w, my, &mut EnergyBufs::default(), &mut e);
    e
}

/// [`band_energy`] into `e`, with reused work buffers.
fn band_energy_into(
    luma: &[f32],
    ly0: usize,
    win_h: usize,
    w: usize,
    my: std::ops::Range<usize>,
    bufs: &mut EnergyBufs,
    e: &mut Vec<f32>,
) {
    let EnergyBufs {
        fine,
        coarse,
        next,
        tmp,
        padded,
        acc,
    } = bufs;
    let lrows = luma.len() / w;
    let s = FocusMeasure::BandEnergy.support();
    let n_in = my.len() + 2 * s;
    // Horizontal passes over the rows my.start − s .. my.end + s (clamped). The boxes are
    // left unnormalised (one scale at the end).
    let fine = zeroed(fine, n_in * w);
    zeroed(coarse, n_in * w);
    let tmp = zeroed(tmp, w);
    let padded = zeroed(padded, w + 4);
    for j in 0..n_in {
        let y = (my.start + j)
            .saturating_sub(s)
            .min(win_h - 1)
            .clamp(ly0, ly0 + lrows - 1);
        let src = &luma[(y - ly0) * w..(y - ly0 + 1) * w];
        padded[2..w + 2].copy_from_slice(src);
        padded[..2].fill(src[0]);
        padded[w + 2..].fill(src[w - 1]);
        let f = &mut fine[j * w..(j + 1) * w];
        let taps = padded
            .iter()
            .zip(&padded[1..])
            .zip(&padded[2..])
            .zip(&padded[3..])
            .zip(&padded[4..]);
        for (v, ((((&a, &b), &c), &d), &e)) in f.iter_mut().zip(taps) {
            *v = (a + e) + 4.0 * (b + d) + 6.0 * c;
        }
        let c = &mut coarse[j * w..(j + 1) * w];
        box_row(src, BAND_BOXES[0], tmp);
        box_row(tmp, BAND_BOXES[1], c);
        box_row(c, BAND_BOXES[2], tmp);
        c.copy_from_slice(tmp);
    }
    // Vertical passes, each keeping only the rows it has all its taps for.
    let mut rows_c = n_in;
    zeroed(next, n_in * w);
    let acc = zeroed(acc, w);
    for &br in &BAND_BOXES {
        let out_rows = rows_c - 2 * br;
        acc.fill(0.0);
        for j in 0..=2 * br {
            for (a, &v) in acc.iter_mut().zip(&coarse[j * w..(j + 1) * w]) {
                *a += v;
            }
        }
        for j in 0..out_rows {
            next[j * w..(j + 1) * w].copy_from_slice(acc);
            if j + 1 < out_rows {
                let add = &coarse[(j + 2 * br + 1) * w..(j + 2 * br + 2) * w];
                let sub = &coarse[j * w..(j + 1) * w];
                for ((a, &ad), &sb) in acc.iter_mut().zip(add).zip(sub) {
                    *a += ad - sb;
                }
            }
        }
        std::mem::swap(coarse, next);
        rows_c = out_rows;
    }
    // The boxes' and the binomial's normalisations, once.
    let k2: f32 = BAND_BOXES
        .iter()
        .map(|&r| 1.0 / (2 * r + 1) as f32)
        .product::<f32>()
        .powi(2);
    let k1 = 1.0 / 256.0;
    let e = zeroed(e, my.len() * w);
    for (j, er) in e.chunks_exact_mut(w).enumerate() {
        // Fine rows are offset by s; the binomial reads ±2 of them.
        let f = |d: usize| &fine[(j + s + d - 2) * w..(j + s + d - 1) * w];
        let (f0, f1, f2, f3, f4) = (f(0), f(1), f(2), f(3), f(4));
        let c = &coarse[j * w..(j + 1) * w];
        let rows = f0.iter().zip(f1).zip(f2).zip(f3).zip(f4).zip(c);
        for (o, (((((&a, &b), &cc), &d), &ee), &g2)) in er.iter_mut().zip(rows) {
            let g1 = (a + ee) + 4.0 * (b + d) + 6.0 * cc;
            let v = k1 * g1 - k2 * g2;
            *o = v * v;
        }
    }
}

/// Frames, warps and window at half resolution (2×2 means of the luma, 16-bit grey), for a
/// coarse focus measure at a quarter of the cost. Half-grid pixel i covers full pixels 2i and
/// 2i + 1: full coordinate x = 2·x_h + ½, so a warp's centre maps to (c − ½)/2 and its shift
/// halves. The half window holds every half pixel that bilinear sampling of the full window
/// reads. `None` for no frames.
pub fn half_resolution(
    frames: &[Image],
    warps: &[Warp],
    win: Window,
) -> Option<(Vec<Image>, Vec<Warp>, Window)> {
    let half = frames
        .par_iter()
        .map(half_frame)
        .collect::<Option<Vec<Image>>>()?;
    let warps = warps.iter().map(half_warp).collect();
    let first = half.first()?;
    let hwin = half_window(win, first.width, first.height)?;
    Some((half, warps, hwin))
}

/// One frame at half resolution (see [`half_resolution`]): a half row at a time, in parallel,
/// from the luma of its two full rows (no full-resolution luma image: a stream makes one per
/// frame, and a 24 MB image of fresh pages per frame at 6 Mpx was a fifth of its fold's page
/// faults).
pub fn half_frame(img: &Image) -> Option<Image> {
    let (w, h) = (img.width, img.height);
    if w == 0 || h == 0 {
        return None;
    }
    let (hw, hh) = half_size(w, h);
    let mut px = vec![0u16; hw * hh];
    px.par_chunks_mut(hw).enumerate().for_each_init(
        || (vec![0f32; w], vec![0f32; w]),
        |(top, bottom), (yh, out)| {
            let (y0, y1) = ((2 * yh).min(h - 1), (2 * yh + 1).min(h - 1));
            Warp::IDENTITY.luma_into(img, y0..y0 + 1, 0..w, top);
            Warp::IDENTITY.luma_into(img, y1..y1 + 1, 0..w, bottom);
            for (xh, o) in out.iter_mut().enumerate() {
                let (x0, x1) = ((2 * xh).min(w - 1), (2 * xh + 1).min(w - 1));
                let v = 0.25 * (top[x0] + top[x1] + bottom[x0] + bottom[x1]);
                *o = quantise(v, 65535.0) as u16;
            }
        },
    );
    Image::from_u16(hw, hh, 1, px)
}

/// A warp on the half-resolution grid (see [`half_resolution`]).
pub fn half_warp(wp: &Warp) -> Warp {
    Warp {
        scale: wp.scale,
        principal_point_px: wp.principal_point_px.map(|c| (c - 0.5) / 2.0),
        shift_px: wp.shift_px.map(|t| t / 2.0),
    }
}

/// The size of a frame at half resolution (see [`half_resolution`]).
pub fn half_size(width: usize, height: usize) -> (usize, usize) {
    ((width / 2).max(1), (height / 2).max(1))
}

/// The half window over a half-resolution frame of `hw × hh` (see [`half_resolution`]).
pub fn half_window(win: Window, hw: usize, hh: usize) -> Option<Window> {
    if hw == 0 || hh == 0 {
        return None;
    }
    // Full x reads half (x − ½)/2: its floor for the first column, its ceiling for the last.
    let span = |o: usize, n: usize, len: usize| {
        let lo = (o.saturating_sub(1) / 2).min(len - 1);
        let hi = ((o + n + 2) / 2).clamp(lo + 1, len);
        (lo, hi - lo)
    };
    let ((x0, width), (y0, height)) = (span(win.x0, win.width, hw), span(win.y0, win.height, hh));
    Some(Window {
        x0,
        y0,
        width,
        height,
    })
}

/// Depth and confidence over the half window `hwin` (see [`half_resolution`]) at every pixel
/// of the full window `win`: the confidence is the least of the four bilinear taps', and the
/// depth their bilinear mean weighted by confidence too, so a tap without confidence (a peak
/// not bracketed, a featureless patch) lends its depth to no pixel.
pub fn upsample_half(
    depth: &[f32],
    confidence: &[f32],
    hwin: Window,
    win: Window,
) -> (Vec<f32>, Vec<f32>) {
    let (hw, hh) = (hwin.width, hwin.height);
    let mut d_out = vec![f32::NAN; win.len()];
    let mut c_out = vec![0f32; win.len()];
    if hw == 0 || hh == 0 || depth.len() < hw * hh || confidence.len() < hw * hh {
        return (d_out, c_out);
    }
    let coord = |p: usize, o: usize, n: usize| -> (usize, usize, f32) {
        let c = ((p as f32 - 0.5) / 2.0 - o as f32).clamp(0.0, (n - 1) as f32);
        // c ≥ 0: truncation is the floor (and no libm call).
        let i0 = c as usize;
        (i0, (i0 + 1).min(n - 1), c - i0 as f32)
    };
    // The taps along x are the same on every row.
    let xs: Vec<(usize, usize, f32)> = (0..win.width)
        .map(|i| coord(win.x0 + i, hwin.x0, hw))
        .collect();
    d_out
        .par_chunks_mut(win.width)
        .zip(c_out.par_chunks_mut(win.width))
        .enumerate()
        .for_each(|(j, (drow, crow))| {
            let (y0, y1, ty) = coord(win.y0 + j, hwin.y0, hh);
            for ((d, c), &(x0, x1, tx)) in drow.iter_mut().zip(crow.iter_mut()).zip(&xs) {
                let taps = [
                    (y0 * hw + x0, (1.0 - tx) * (1.0 - ty)),
                    (y0 * hw + x1, tx * (1.0 - ty)),
                    (y1 * hw + x0, (1.0 - tx) * ty),
                    (y1 * hw + x1, tx * ty),
                ];
                let (mut sw, mut sd, mut cmin) = (0f32, 0f32, f32::INFINITY);
                for (k, wt) in taps {
                    let (dk, ck) = (depth[k], confidence[k].max(0.0));
                    if wt > 0.0 {
                        cmin = cmin.min(ck);
                    }
                    if dk.is_finite() && wt * ck > 0.0 {
                        sw += wt * ck;
                        sd += wt * ck * dk;
                    }
                }
                if sw > 0.0 {
                    (*d, *c) = (sd / sw, cmin);
                }
            }
        });
    (d_out, c_out)
}

/// Box sums of radius `r` over a `w × h` plane (edges replicated).
pub(crate) fn box_filter(src: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let mut t = vec![0f32; w * h];
    t.par_chunks_mut(w)
        .zip(src.par_chunks(w))
        .for_each(|(o, s)| {
            let at = |i: isize| s[i.clamp(0, w as isize - 1) as usize];
            let mut acc: f32 = (-(r as isize)..=r as isize).map(at).sum();
            for (x, d) in o.iter_mut().enumerate() {
                *d = acc;
                acc += at(x as isize + r as isize + 1) - at(x as isize - r as isize);
            }
        });
    let mut out = vec![0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, o)| {
        for dy in -(r as isize)..=r as isize {
            let yy = (y as isize + dy).clamp(0, h as isize - 1) as usize;
            o.iter_mut()
                .zip(&t[yy * w..(yy + 1) * w])
                .for_each(|(a, b)| *a += b);
        }
    });
    out
}

fn box_row(src: &[f32], r: usize, dst: &mut [f32]) {
    let w = src.len();
    let at = |i: isize| src[i.clamp(0, w as isize - 1) as usize];
    let mut acc: f32 = (-(r as isize)..=r as isize).map(at).sum();
    // Borders clamp; the interior [lo, hi) reads src[x + r + 1] and src[x − r] directly.
    let lo = r.min(w);
    let hi = w.saturating_sub(r + 1).max(lo);
    let step = |x: usize, d: &mut f32, acc: &mut f32| {
        *d = *acc;
        let x = x as isize;
        *acc += at(x + r as isize + 1) - at(x - r as isize);
    };
    for (x, d) in dst[..lo].iter_mut().enumerate() {
        step(x, d, &mut acc);
    }
    let (adds, subs) = (&src[(lo + r + 1).min(w)..], &src[lo - lo.min(r)..]);
    for ((d, &add), &sub) in dst[lo..hi].iter_mut().zip(adds).zip(subs) {
        *d = acc;
        acc += add - sub;
    }
    for (x, d) in dst[hi..].iter_mut().enumerate() {
        step(hi + x, d, &mut acc);
    }
}

impl FocusState {
    pub fn new(window: Window) -> Self {
        let n = window.len();
        FocusState {
            window,
            frames_seen: 0,
            last_k: None,
            best_v: vec![f32::NEG_INFINITY; n],
            best_i: vec![0; n],
            prev_v: vec![f32::NAN; n],
            next_v: vec![f32::NAN; n],
            last_v: vec![f32::NAN; n],
            sum_v: vec![0.0; n],
            min_v: vec![f32::INFINITY; n],
            guide: vec![0.0; n],
            guide_colour: Vec::new(),
            best_aux: vec![f32::NAN; n],
            covered: None,
            work: std::sync::Mutex::new(Vec::new()),
        }
    }

    /// Fold all `frames` (near → far) at once, far to near (the order the daemon acquires in:
    /// the reference first, [`FocusState::update`]), then set the guide; returns the average
    /// gradient of each frame.
    pub fn update_all(
        &mut self,
        frames: &[Image],
        warps: &[Warp],
        measure: FocusMeasure,
        radius: usize,
    ) -> Vec<f64> {
        let grads = self.fold_all(frames, warps, measure, radius);
        self.set_guide(frames, warps);
        grads
    }

    /// [`FocusState::update_all`] without the guide, for a measure whose peak alone is wanted
    /// (the coarse one: its guide would be computed and never read).
    pub fn fold_all(
        &mut self,
        frames: &[Image],
        warps: &[Warp],
        measure: FocusMeasure,
        radius: usize,
    ) -> Vec<f64> {
        let order: Vec<(usize, &Image, &Warp)> = frames
            .iter()
            .zip(warps)
            .enumerate()
            .rev()
            .map(|(k, (f, w))| (k, f, w))
            .collect();
        let mut grads = self.update(&order, measure, radius);
        grads.reverse();
        grads
    }

    /// Fold `frames` (`(k, frame, warp)`, each the neighbour of the one before it and of the
    /// last frame folded before this call) band by band: each band of rows runs through every
    /// given frame while its accumulators stay in cache. One call with the whole stack, or one
    /// per frame as frames arrive, fold the same values. Returns each given frame's average
    /// gradient.
    ///
    /// The focus measure is computed on each frame's own pixel grid and only then carried to
    /// the reference grid (bilinear on the window-summed measure, which is smooth). Resampling
    /// the image first would low-pass every frame but the reference by a sub-pixel amount that
    /// grows away from the principal point, and bias the argmax toward the reference (outdoor
    /// facade at 5 m, 0.3 m steps: 67 % of its pixels picked the reference frame, against 26 %
    /// when the measure is resampled).
    pub fn update(
        &mut self,
        frames: &[(usize, &Image, &Warp)],
        measure: FocusMeasure,
        radius: usize,
    ) -> Vec<f64> {
        let seen_before = self.frames_seen;
        let last_before = self.last_k;
        self.frames_seen += frames.len();
        if let Some(&(k, _, _)) = frames.last() {
            self.last_k = Some(k);
        }
        let win = self.window;
        let w = win.width;
        let chunk = BAND_ROWS * w;
        let nf = frames.len();
        let bands = self
            .best_v
            .par_chunks_mut(chunk)
            .zip(self.best_i.par_chunks_mut(chunk))
            .zip(self.prev_v.par_chunks_mut(chunk))
            .zip(self.next_v.par_chunks_mut(chunk))
            .zip(self.last_v.par_chunks_mut(chunk))
            .zip(self.sum_v.par_chunks_mut(chunk))
            .zip(self.min_v.par_chunks_mut(chunk))
            .zip(self.best_aux.par_chunks_mut(chunk))
            .enumerate();
        let with_aux = measure == FocusMeasure::SmlNoiseCorrected;
        let work_pool = &self.work;
        let col_taps: Vec<Vec<Tap>> = frames
            .iter()
            .map(|&(_, f, wp)| {
                let cols = win.x0..win.x0 + w;
                taps(cols, f.width, wp.axis(0))
            })
            .collect();
        let cover_x: Vec<Vec<bool>> = frames
            .iter()
            .map(|&(_, f, wp)| {
                (win.x0..win.x0 + w)
                    .map(|x| wp.axis(0).covers(x, f.width))
                    .collect()
            })
            .collect();
        let cover_y: Vec<Vec<bool>> = frames
            .iter()
            .map(|&(_, f, wp)| {
                (win.y0..win.y0 + win.height)
                    .map(|y| wp.axis(1).covers(y, f.height))
                    .collect()
            })
            .collect();
        let partial = cover_x
            .iter()
            .chain(&cover_y)
            .any(|c| c.iter().any(|&v| !v));
        if partial || self.covered.is_some() {
            // Frames folded before that covered everything count for every pixel.
            let count = self
                .covered
                .get_or_insert_with(|| vec![seen_before as u16; win.len()]);
            for (cx, cy) in cover_x.iter().zip(&cover_y) {
                for (row, &oy) in count.chunks_exact_mut(w).zip(cy) {
                    if oy {
                        for (c, &ox) in row.iter_mut().zip(cx) {
                            *c += ox as u16;
                        }
                    }
                }
            }
        }
        let totals: Vec<f64> = bands
            .map(
                |(
                    b,
                    (((((((best_v, best_i), prev_v), next_v), last_v), sum_v), min_v), best_aux),
                )| {
                    let y0 = b * BAND_ROWS;
                    let y1 = y0 + best_v.len() / w;
                    // A poisoned lock only costs the reuse.
                    let mut work = work_pool
                        .lock()
                        .ok()
                        .and_then(|mut p| p.pop())
                        .unwrap_or_default();
                    let BandWork { fm, aux, scratch } = &mut work;
                    let fm = zeroed(fm, (y1 - y0) * w);
                    let aux = zeroed(aux, if with_aux { (y1 - y0) * w } else { 0 });
                    let mut band = Band {
                        best_v,
                        best_i,
                        prev_v,
                        next_v,
                        last_v,
                        sum_v,
                        min_v,
                    };
                    let mut grads = vec![0f64; 2 * nf];
                    let mut last = last_before;
                    for (j, &(k, img, warp)) in frames.iter().enumerate() {
                        (grads[2 * j], grads[2 * j + 1]) = measure_on_frame_grid(
                            img,
                            warp,
                            measure,
                            radius,
                            win,
                            y0..y1,
                            &col_taps[j],
                            &cover_x[j],
                            scratch,
                            fm,
                            with_aux.then_some(&mut *aux),
                        );
                        band.fold(k, last, fm);
                        last = Some(k);
                        // The uncorrected score where frame k just became the best.
                        if with_aux {
                            let new_best =
                                best_aux.iter_mut().zip(band.best_i.iter()).zip(aux.iter());
                            for ((ba, &bi), &a) in new_best {
                                if bi as usize == k {
                                    *ba = a;
                                }
                            }
                        }
                    }
                    if let Ok(mut p) = work_pool.lock() {
                        p.push(work);
                    }
                    grads
                },
            )
            .reduce(
                || vec![0f64; 2 * nf],
                |a, b| a.iter().zip(&b).map(|(x, y)| x + y).collect(),
            );
        totals
            .chunks_exact(2)
            .map(|t| t[0] / t[1].max(1.0))
            .collect()
    }

    /// Guide: the registered luma of each pixel's sharpest frame, once every frame is folded
    /// (each pixel read as [`Warp::sample_into`] reads it, with each frame's bilinear
    /// [`taps`] computed once per column and per row: they depend on one coordinate each).
    pub fn set_guide(&mut self, frames: &[Image], warps: &[Warp]) {
        let win = self.window;
        let w = win.width;
        if w == 0 {
            return;
        }
        let frame_taps: Vec<Option<(Vec<Tap>, Vec<Tap>)>> = frames
            .iter()
            .zip(warps)
            .map(|(f, wp)| {
                if f.width == 0 || f.height == 0 {
                    return None;
                }
                // The identity reads pixel p itself, as `sample_into` does.
                let axis = |a: usize, range: std::ops::Range<usize>, len: usize| {
                    if !wp.is_identity() {
                        return taps(range, len, wp.axis(a));
                    }
                    let tap = |p: usize| Tap {
                        i0: p,
                        i1: (p + 1).min(len - 1),
                        t: 0.0,
                    };
                    range.map(tap).collect()
                };
                let xs = axis(0, win.x0..win.x0 + w, f.width);
                Some((xs, axis(1, win.y0..win.y0 + win.height, f.height)))
            })
            .collect();
        let best_i = &self.best_i;
        let [wr, wg, wb] = LUMA_WEIGHTS;
        let colour = frames.first().is_some_and(|f| f.channels == 3);
        self.guide_colour.clear();
        if colour {
            self.guide_colour.resize(self.guide.len(), [0.0; 3]);
        }
        // Row j of the guide (and of its colour, for colour frames).
        let row = |j: usize, guide: &mut [f32], best: &[u16], mut rgb: Option<&mut [[f32; 3]]>| {
            for ((g, &k), x) in guide.iter_mut().zip(best).zip(0..) {
                let mut px = [0f32; 3];
                let k = k as usize;
                let (Some(f), Some(Some((xs, ys)))) = (frames.get(k), frame_taps.get(k)) else {
                    continue;
                };
                let (Some(tx), Some(ty)) = (xs.get(x), ys.get(j)) else {
                    continue;
                };
                let (
                    Tap {
                        i0: x0,
                        i1: x1,
                        t: tx,
                    },
                    Tap {
                        i0: y0,
                        i1: y1,
                        t: ty,
                    },
                ) = (*tx, *ty);
                let c = f.channels;
                for (ch, o) in px.iter_mut().enumerate().take(c) {
                    let at = |xx: usize, yy: usize| f.sample((yy * f.width + xx) * c + ch);
                    let top = at(x0, y0) + tx * (at(x1, y0) - at(x0, y0));
                    *o = if ty == 0.0 {
                        top
                    } else {
                        let bot = at(x0, y1) + tx * (at(x1, y1) - at(x0, y1));
                        top + ty * (bot - top)
                    };
                }
                *g = if c == 1 {
                    px[0]
                } else {
                    wr * px[0] + wg * px[1] + wb * px[2]
                };
                if let Some(o) = rgb.as_deref_mut().and_then(|r| r.get_mut(x)) {
                    *o = px;
                }
            }
        };
        let rows = self.guide.par_chunks_mut(w).zip(best_i.par_chunks(w));
        if colour {
            rows.zip(self.guide_colour.par_chunks_mut(w))
                .enumerate()
                .for_each(|(j, ((g, b), c))| row(j, g, b, Some(c)));
        } else {
            rows.enumerate().for_each(|(j, (g, b))| row(j, g, b, None));
        }
    }

    /// Fold already computed focus-measure values of frame `k` for the whole window.
    pub fn fold_values(&mut self, k: usize, fm: &[f32], luma: &[f32]) {
        let last = self.last_k.replace(k);
        self.frames_seen += 1;
        Band {
            best_v: &mut self.best_v,
            best_i: &mut self.best_i,
            prev_v: &mut self.prev_v,
            next_v: &mut self.next_v,
            last_v: &mut self.last_v,
            sum_v: &mut self.sum_v,
            min_v: &mut self.min_v,
        }
        .fold(k, last, fm);
        // A luma guide only: the colour of an earlier `set_guide` would no longer match it.
        self.guide_colour.clear();
        for ((g, &b), &l) in self.guide.iter_mut().zip(&self.best_i).zip(luma) {
            if b as usize == k {
                *g = l;
            }
        }
    }

    pub fn frames_seen(&self) -> usize {
        self.frames_seen
    }

    /// How many of the folded frames cover each pixel, where some frame does not; `None`
    /// when every frame covers every pixel.
    pub fn coverage(&self) -> Option<&[u16]> {
        self.covered.as_deref()
    }

    /// Pixels whose focus curve is cut off at an end of what sees them: the best frame's
    /// neighbour does not see the pixel ([`FocusState::finish`] gives it no confidence), nor does
    /// any frame beyond that neighbour. 1 where the nearer side is cut (the focus may lie
    /// nearer), −1 where the farther one is, else 0 (also for a gap in the middle of the
    /// sweep, where the focus may lie in the one frame that misses the pixel).
    pub fn unbracketed(&self) -> Vec<i8> {
        let last = self.frames_seen.saturating_sub(1);
        (0..self.best_i.len())
            .into_par_iter()
            .map(|i| {
                let k = self.best_i[i] as usize;
                // Only where no frame beyond the one that misses the pixel sees it: the curve
                // is cut off at that end of the sweep, not by a gap in its middle.
                let seen = self.covered.as_ref().map_or(last + 1, |c| c[i] as usize);
                if k > 0 && self.prev_v[i].is_nan() && seen + k <= last + 1 {
                    1
                } else if k < last && self.next_v[i].is_nan() && seen <= k + 1 {
                    -1
                } else {
                    0
                }
            })
            .collect()
    }

    /// The sharpest-frame luma (guide for the edge-aware regularisation).
    pub fn guide(&self) -> &[f32] {
        &self.guide
    }

    /// The sharpest-frame colour, where the frames have three channels.
    pub fn guide_colour(&self) -> Option<&[[f32; 3]]> {
        (!self.guide_colour.is_empty()).then_some(self.guide_colour.as_slice())
    }

    /// Sub-frame peak in dioptres (eq.: vertex of the model's parabola, e.g. log focus measure
    /// for a Gaussian, over the best frame and its two neighbours at their dioptre positions;
    /// at the first or last frame, [`end_offset`] from the one neighbour and the curve width
    /// measured on the interior peaks, at most half a step beyond the end and never beyond
    /// infinity focus) and a
    /// confidence in [0, 1): (peak − mean)/(peak + floor), floor = median of the per-pixel
    /// minimum (what a featureless pixel scores), so low-texture pixels get low confidence.
    pub fn finish(&self, dioptres: &[f64], fit: PeakFit) -> (Vec<f32>, Vec<f32>) {
        let n = self.frames_seen.max(1) as f32;
        // What a featureless pixel scores; a tenth of the typical peak at least, for measures
        // whose noise scores zero (a noise-corrected measure's minimum is mostly 0).
        // The two medians (copies and selections over every pixel) side by side.
        let (min_median, best_median) =
            rayon::join(|| median(&self.min_v), || median(&self.best_v));
        let floor = min_median.max(0.1 * best_median).max(1e-12);
        let d: Vec<f32> = dioptres.iter().map(|&v| v as f32).collect();
        let last = d.len().saturating_sub(1);
        let e = 1e-3 * floor;
        // The focus curve's width near each end of the sweep, for peaks at an end frame: from
        // the peaks at the frame next to the end (the surfaces that peak at the end frame
        // mostly peak there too, and the width belongs to their texture), from the three
        // frames next to it where fewer than 64 peak there. Measured (1024×768, 17 frames,
        // beyond 5 %): tabletop 12.81 → 12.58 %, outdoor 20.57 → 20.24 % (far band's textured
        // median 5.36 → 5.26 %); slanted plane (1.30 %) and HCI antinous unchanged.
        let widths = self.curve_widths_sq(
            &d,
            fit,
            e,
            [1..4.min(last), last.saturating_sub(3).max(1)..last],
            [1, last.saturating_sub(1)],
        );
        let mut dio = vec![0f32; self.best_v.len()];
        let mut conf = vec![0f32; self.best_v.len()];
        dio.par_iter_mut()
            .zip(conf.par_iter_mut())
            .enumerate()
            .for_each(|(i, (o, c))| {
                let k = self.best_i[i] as usize;
                let (f1, f0, f2) = (self.best_v[i], self.prev_v[i], self.next_v[i]);
                let seen = self.covered.as_ref().map_or(n, |c| (c[i] as f32).max(1.0));
                *c = ((f1 - self.sum_v[i] / seen) / (f1 + floor)).clamp(0.0, 1.0);
                // Only part of the focus curve is known where only part of the stack sees the
                // pixel (the border strip that magnified frames miss): a peak there may be
                // noise on a curve that rises into the missing frames.
                if seen < n {
                    *c *= (seen / n).powf(COVERAGE_POWER);
                }
                // Noise-corrected measure: how much of the peak survived the correction. White
                // noise keeps 1 − ½ = ½ of its score, texture nearly all of it.
                let a = self.best_aux[i];
                if a.is_finite() && a > 0.0 {
                    let [lo, hi] = NOISE_SHARE_RAMP;
                    *c *= smoothstep(lo, hi, f1 / a);
                }
                *o = d[k.min(last)];
                // A peak against a neighbour that does not see the pixel is not bracketed: the
                // focus may lie in the frames that miss it. No confidence; the edge-aware fill
                // gives such pixels the depth of their surface.
                if (k > 0 && f0.is_nan()) || (k < last && f2.is_nan()) {
                    *c = 0.0;
                }
                if k == 0 || k >= last {
                    // Peak at an end of the sweep: its one neighbour and the curve's width
                    // (measured on the interior peaks nearby) place the vertex between the
                    // two frames or up to half a step beyond the end.
                    let (f_in, x_in, w2) = if k == 0 {
                        (f2, d.get(1), widths[0])
                    } else {
                        (f0, last.checked_sub(1).and_then(|j| d.get(j)), widths[1])
                    };
                    if let (Some(&x_in), Some(w2)) = (x_in, w2) {
                        if f_in.is_finite() && last > 0 {
                            let x_end = d[k.min(last)];
                            if let Some(u) = end_offset(fit, f1 + e, f_in + e, x_in - x_end, w2) {
                                // Not beyond infinity focus.
                                *o = (x_end + u).max(0.0);
                            }
                        }
                    }
                    return;
                }
                if !f0.is_finite() || !f2.is_finite() {
                    return;
                }
                let (x0, x1, x2) = (d[k - 1], d[k], d[k + 1]);
                if fit == PeakFit::Equiangular {
                    // Two lines of opposite slope through the peak (a cusp-shaped focus curve).
                    let den = 2.0 * (f1 - f0.min(f2));
                    if den > 0.0 {
                        let t = ((f2 - f0) / den).clamp(-0.5, 0.5);
                        *o = if t >= 0.0 {
                            x1 + t * (x2 - x1)
                        } else {
                            x1 - t * (x0 - x1)
                        };
                    }
                    return;
                }
                let Some((y0, y1, y2)) = fit_values(fit, [f0, f1, f2], e) else {
                    return;
                };
                if let Some(v) = parabola_vertex([x0, x1, x2], [y0, y1, y2]) {
                    // Stay between the neighbouring frames (dioptres decrease with k).
                    *o = v.clamp(x2, x0);
                }
            });
        (dio, conf)
    }
}

impl FocusState {
    /// Median squared width (dioptres²) of the focus curves peaking inside the sweep at frame
    /// `prefer[j]`, else (fewer than 64 such peaks) at any frame of `ranges[j]`, from the
    /// three-sample fit of the model: σ² of the Gaussian, γ² of the Lorentzian. Only
    /// confident, cleanly bracketed peaks count (every 4th pixel, enough for a median); `None`
    /// for models without a width or with fewer than 64 such peaks in the range. One pass over
    /// the maps for both ranges.
    fn curve_widths_sq(
        &self,
        d: &[f32],
        fit: PeakFit,
        e: f32,
        ranges: [std::ops::Range<usize>; 2],
        prefer: [usize; 2],
    ) -> [Option<f32>; 2] {
        if !matches!(fit, PeakFit::Gaussian | PeakFit::Lorentzian) || d.len() < 3 {
            return [None, None];
        }
        let floor = 1000.0 * e;
        let width_at = |i: usize, k: usize| -> Option<f32> {
            let (f0, f1, f2) = (self.prev_v[i], self.best_v[i], self.next_v[i]);
            // A clear peak: well above what a featureless pixel scores.
            if !(f0.is_finite() && f2.is_finite() && f1 > 4.0 * floor) {
                return None;
            }
            let (y0, y1, y2) = fit_values(fit, [f0, f1, f2], e)?;
            let (x0, x1, x2) = (d[k - 1], d[k], d[k + 1]);
            let alpha = ((y2 - y1) / (x2 - x1) - (y1 - y0) / (x1 - x0)) / (x2 - x0);
            if alpha.is_nan() || alpha >= 0.0 {
                return None;
            }
            let w2 = match fit {
                PeakFit::Gaussian => -0.5 / alpha,
                _ => {
                    // y = −1/f: the vertex value −1/A over the curvature −1/(Aγ²).
                    let mu = parabola_vertex([x0, x1, x2], [y0, y1, y2])?;
                    let vertex = y1 - alpha * (x1 - mu).powi(2);
                    vertex / alpha
                }
            };
            (w2.is_finite() && w2 > 0.0).then_some(w2)
        };
        // The ranges may overlap (short stacks): a peak counts for each range it is in.
        let (near, far) = (0..self.best_v.len())
            .into_par_iter()
            .step_by(4)
            .fold(
                || (Vec::new(), Vec::new()),
                |(mut near, mut far), i| {
                    let k = self.best_i[i] as usize;
                    let inside = [&ranges[0], &ranges[1]].map(|r| r.contains(&k));
                    if inside.contains(&true) && k > 0 && k + 1 < d.len() {
                        if let Some(w2) = width_at(i, k) {
                            if inside[0] {
                                near.push((w2, k == prefer[0]));
                            }
                            if inside[1] {
                                far.push((w2, k == prefer[1]));
                            }
                        }
                    }
                    (near, far)
                },
            )
            .reduce(
                || (Vec::new(), Vec::new()),
                |(mut near, mut far), (more_near, more_far)| {
                    near.extend(more_near);
                    far.extend(more_far);
                    (near, far)
                },
            );
        // The median is that of the set: the order in which the pieces came does not matter.
        [near, far].map(|set| {
            let at: Vec<f32> = set.iter().filter(|p| p.1).map(|p| p.0).collect();
            if at.len() >= 64 {
                return Some(median(&at));
            }
            let all: Vec<f32> = set.iter().map(|p| p.0).collect();
            (all.len() >= 64).then(|| median(&all))
        })
    }
}

/// Vertex abscissa of the parabola through three samples (any spacing); `None` when they are
/// collinear.
fn parabola_vertex([x0, x1, x2]: [f32; 3], [y0, y1, y2]: [f32; 3]) -> Option<f32> {
    let num = (x1 - x0).powi(2) * (y1 - y2) - (x1 - x2).powi(2) * (y1 - y0);
    let den = (x1 - x0) * (y1 - y2) - (x1 - x2) * (y1 - y0);
    (den.abs() > 0.0).then(|| x1 - 0.5 * num / den)
}

/// The samples a peak model fits a parabola to: log focus measure (Gaussian), −1/focus
/// measure (Lorentzian) or the measure itself; `e` keeps zero scores finite.
fn fit_values(fit: PeakFit, [f0, f1, f2]: [f32; 3], e: f32) -> Option<(f32, f32, f32)> {
    match fit {
        PeakFit::Gaussian => Some(((f0 + e).ln(), (f1 + e).ln(), (f2 + e).ln())),
        PeakFit::Parabola => Some((f0, f1, f2)),
        PeakFit::Lorentzian => Some((-1.0 / (f0 + e), -1.0 / (f1 + e), -1.0 / (f2 + e))),
        PeakFit::None | PeakFit::Equiangular => None,
    }
}

/// Vertex offset `u` (dioptres, from the end frame) of a peak whose best sample is an end of
/// the sweep: `f_end` there and `f_in` at its one neighbour, `h` dioptres inwards, for a curve
/// of squared width `w2`. The model's ratio f_end/f_in fixes where the vertex lies: halfway at
/// equal scores, moving out as the end dominates. Clamped to [−h/2, h/2]: between the two
/// frames, or up to half a step beyond the end, where the stack still resolves focus.
fn end_offset(fit: PeakFit, f_end: f32, f_in: f32, h: f32, w2: f32) -> Option<f32> {
    if !(f_end > 0.0 && f_in > 0.0 && h != 0.0 && w2 > 0.0) {
        return None;
    }
    let half = 0.5 * h.abs();
    let u = match fit {
        // ln f = c − (x − μ)²/(2σ²): ln f_end − ln f_in = (h² − 2hu)/(2σ²).
        PeakFit::Gaussian => 0.5 * h - w2 * (f_end.ln() - f_in.ln()) / h,
        // f = A/(1 + (x − μ)²/γ²): with q = f_end/f_in − 1, q·u² + 2h·u − h² + q·γ² = 0; the
        // root that tends to h/2 as q → 0.
        PeakFit::Lorentzian => {
            // The root (−h + sign(h)·√disc)/q in its cancellation-free form (no loss of
            // precision as q → 0, where it tends to h/2). A ratio beyond what the width allows
            // (disc < 0) continues the root past its end instead of jumping to the clamp.
            let q = f_end / f_in - 1.0;
            let disc = ((q + 1.0) * h * h - q * q * w2).max(0.0);
            (h * h - q * w2) / (h + h.signum() * disc.sqrt())
        }
        _ => return None,
    };
    u.is_finite().then(|| u.clamp(-half, half))
}

/// Sub-frame interpolation of the focus peak.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PeakFit {
    /// Parabola through log focus measure (a Gaussian peak model).
    Gaussian,
    /// Parabola through −1/focus measure (a Lorentzian peak model).
    Lorentzian,
    /// Parabola through the focus measure itself.
    Parabola,
    /// Equiangular (V-shaped) line fit: suits focus curves with a cusp at the peak.
    Equiangular,
    /// No refinement: the best frame's dioptres.
    None,
}

impl PeakFit {
    /// Every value (the OpenAPI document lists them).
    pub const ALL: [Self; 5] = [
        Self::Gaussian,
        Self::Lorentzian,
        Self::Parabola,
        Self::Equiangular,
        Self::None,
    ];
}

/// Hermite step: 0 below `lo`, 1 above `hi`, smooth in between.
pub fn smoothstep(lo: f32, hi: f32, x: f32) -> f32 {
    let t = ((x - lo) / (hi - lo).max(1e-6)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Median of the finite values (0 when there are none).
pub fn median(v: &[f32]) -> f32 {
    // (The histogram's counts are 32-bit.)
    if v.len() >= MEDIAN_BY_HISTOGRAM && u32::try_from(v.len()).is_ok() {
        return median_by_histogram(v);
    }
    let mut s: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return 0.0;
    }
    let mid = s.len() / 2;
    let (_, m, _) = s.select_nth_unstable_by(mid, f32::total_cmp);
    *m
}

/// Length from which [`median`] selects through a histogram (in parallel).
const MEDIAN_BY_HISTOGRAM: usize = 1 << 16;

/// [`median`] of a long slice, the same value, by a radix selection in parallel: a histogram
/// over the top 16 bits of each finite value's order-preserving key (f32's total order) finds
/// the bin that holds the middle rank, a second over the low 16 bits of that bin's keys finds
/// the key itself. (A selection over the whole image is a sequential walk: 50–130 ms at
/// 6 Mpx; and a bin of ties, the exact zeros of a noise-corrected minimum, would make a
/// selection within the bin as slow.)
fn median_by_histogram(v: &[f32]) -> f32 {
    const BINS: usize = 1 << 16;
    // Order-preserving: negative values flip all bits, others set the sign bit.
    let key = |x: f32| {
        let b = x.to_bits();
        if b >> 31 == 1 {
            !b
        } else {
            b | 0x8000_0000
        }
    };
    let from_key = |k: u32| f32::from_bits(if k >> 31 == 1 { k & 0x7fff_ffff } else { !k });
    // Histogram of the 16-bit digit at `shift` of the finite values' keys whose top 16 bits
    // are `top` (any, if None); a few large pieces per thread, each with its own histogram.
    let piece = v
        .len()
        .div_ceil(4 * rayon::current_num_threads().max(1))
        .max(BINS);
    let histogram = |top: Option<u32>, shift: u32| {
        v.par_chunks(piece)
            .map(|c| {
                let mut h = vec![0u32; BINS];
                for &x in c.iter().filter(|x| x.is_finite()) {
                    let k = key(x);
                    if top.is_none_or(|t| k >> 16 == t) {
                        h[(k >> shift) as usize & (BINS - 1)] += 1;
                    }
                }
                h
            })
            .reduce(
                || vec![0u32; BINS],
                |mut a, b| {
                    a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                    a
                },
            )
    };
    // The bin holding rank `r`, and the rank within it.
    let find = |h: &[u32], r: usize| {
        let mut below = 0usize;
        for (i, &c) in h.iter().enumerate() {
            if below + c as usize > r {
                return Some((i as u32, r - below));
            }
            below += c as usize;
        }
        None
    };
    let hi = histogram(None, 16);
    let n: usize = hi.iter().map(|&c| c as usize).sum();
    let Some((top, r)) = find(&hi, n / 2) else {
        return 0.0;
    };
    let lo = histogram(Some(top), 0);
    match find(&lo, r) {
        Some((low, _)) => from_key(top << 16 | low),
        None => 0.0,
    }
}

/// Edge-aware, confidence-weighted smoothing: normalised convolution Σ c·d / Σ c with the
/// recursive domain-transform filter (Gastal & Oliveira 2011) guided by `guide`, blended with
/// the same at 8× coarser scale so that wide low-texture regions are filled from confident
/// surroundings instead of keeping their noise.
pub fn regularise(
    values: &[f32],
    conf: &[f32],
    guide: &[f32],
    w: usize,
    h: usize,
    sigma_spatial_px: f32,
    sigma_range: f32,
) -> Vec<f32> {
    let guide = SmoothingGuide::new(guide, w, h);
    regularise_with(values, conf, &guide, sigma_spatial_px, sigma_range)
}

/// [`regularise`] with a prepared guide.
pub fn regularise_with(
    values: &[f32],
    conf: &[f32],
    guide: &SmoothingGuide,
    sigma_spatial_px: f32,
    sigma_range: f32,
) -> Vec<f32> {
    let pairs: Vec<[f32; 2]> = values
        .par_iter()
        .zip(conf)
        .map(|(&v, &c)| [v * c, c])
        .collect();
    let sigmas = (sigma_spatial_px, sigma_range);
    if pairs.len() < guide.w * guide.h {
        return values.to_vec();
    }
    let coarse = block_means(guide.w, guide.h, |i| pairs[i]);
    smooth_pairs(values, Some(pairs), coarse, guide, sigmas)
}

/// The coarse level of [`regularise`] alone, under the per-pixel weights `weight(i)` (an
/// edge-aware fill at 8× coarser scale, bilinearly upsampled: a sixty-fourth of the cost;
/// the weights are read where needed, not kept as a map).
pub fn coarse_smoothing(
    values: &[f32],
    weight: &(impl Fn(usize) -> f32 + Sync),
    guide: &SmoothingGuide,
    sigma_spatial_px: f32,
    sigma_range: f32,
) -> Vec<f32> {
    if values.len() < guide.w * guide.h {
        return values.to_vec();
    }
    let coarse = block_means(guide.w, guide.h, |i| {
        let c = weight(i);
        [values[i] * c, c]
    });
    smooth_pairs(values, None, coarse, guide, (sigma_spatial_px, sigma_range))
}

/// Coarse level of the depth smoothing: blocks of `COARSE × COARSE` pixels.
const COARSE: usize = 8;

/// Bilinear taps into the coarse level (`clen` cells, cell j's centre at pixel 8j + 3.5) of
/// each of `len` pixels along one axis (`floor` and `fract` are library calls on this
/// target's baseline x86-64: once per column or row, not per pixel).
fn coarse_taps(len: usize, clen: usize) -> Vec<Tap> {
    let last = clen.saturating_sub(1);
    (0..len)
        .map(|x| {
            let fx = ((x as f32 + 0.5) / COARSE as f32 - 0.5).clamp(0.0, last as f32);
            let i0 = fx.floor() as usize;
            Tap {
                i0,
                i1: (i0 + 1).min(last),
                t: fx.fract(),
            }
        })
        .collect()
}

/// A guide image prepared for the depth smoothing: its steps at full resolution, and its
/// block means and their steps at the coarse level. Built once per reconstruction and shared
/// by the first smoothing, its robust passes and the all-in-focus map's coarse fill.
pub struct SmoothingGuide {
    w: usize,
    h: usize,
    fine: EdgeSteps,
    coarse: EdgeSteps,
}

impl SmoothingGuide {
    /// The `w × h` luma `guide` prepared.
    pub fn new(guide: &[f32], w: usize, h: usize) -> Self {
        let (cw, ch) = (w.div_ceil(COARSE), h.div_ceil(COARSE));
        let cg: Vec<f32> = block_means(w, h, |i| [guide.get(i).copied().unwrap_or(0.0)])
            .into_iter()
            .map(|[g]| g)
            .collect();
        let (fine, coarse) = rayon::join(
            || EdgeSteps::new(guide, w, h),
            || EdgeSteps::new(&cg, cw, ch),
        );
        SmoothingGuide { w, h, fine, coarse }
    }

    /// The `w × h` colour `guide` (normalised RGB) prepared, its steps [`colour_step`]s: an
    /// outline between surfaces of one brightness but different colour stops the smoothing
    /// as a luma step of that size would. On grey it is the luma guide.
    pub fn new_colour(guide: &[[f32; 3]], w: usize, h: usize) -> Self {
        let (cw, ch) = (w.div_ceil(COARSE), h.div_ceil(COARSE));
        let cg = block_means(w, h, |i| guide.get(i).copied().unwrap_or([0.0; 3]));
        let (fine, coarse) = rayon::join(
            || EdgeSteps::new_colour(guide, w, h),
            || EdgeSteps::new_colour(&cg, cw, ch),
        );
        SmoothingGuide { w, h, fine, coarse }
    }
}

/// The step between two colours (normalised RGB) of the colour guide: the mean of the
/// channels' absolute differences. On grey (R = G = B) it is the luma step, the luma weights
/// summing to one; across an outline of two colours of equal luma it is what the luma does not
/// show. Measured against the luma guide (1024×768, 17 frames, default renders; HCI `antinous`,
/// 10 slices; beyond 5 %, before the fill's surface-aware read): `tabletop` 9.80 → 9.76 %,
/// `outdoor` 20.06 → 20.00 %, `slanted_plane` 0.45 → 0.47 %, HCI MSE×100 14.55 → 14.19 and
/// BadPix(0.07) 24.66 → 24.60 %. The Euclidean norm (÷√3) and the largest channel step took
/// the tabletop to 9.93 and 10.47 % (HCI 13.64 and 12.69): they mark the wallpaper's coloured
/// texture as outlines.
#[inline]
pub fn colour_step(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    ((a[0] - b[0]).abs() + (a[1] - b[1]).abs() + (a[2] - b[2]).abs()) * (1.0 / 3.0)
}

/// Means over `COARSE × COARSE` blocks of a `w × h` image whose pixel `i` holds the `K`
/// values `px(i)`: `cw × ch` = `w.div_ceil(COARSE) × h.div_ceil(COARSE)` blocks, a row of
/// blocks per task.
fn block_means<const K: usize>(
    w: usize,
    h: usize,
    px: impl Fn(usize) -> [f32; K] + Sync,
) -> Vec<[f32; K]> {
    let f = COARSE;
    let cw = w.div_ceil(f);
    let rows: Vec<Vec<[f32; K]>> = (0..h.div_ceil(f))
        .into_par_iter()
        .map(|cy| {
            // Sums, then divided by the counts.
            let mut acc = vec![[0f32; K]; cw];
            let mut cnt = vec![0f32; cw];
            for y in cy * f..((cy + 1) * f).min(h) {
                for x in 0..w {
                    let (v, j) = (px(y * w + x), x / f);
                    for (a, v) in acc[j].iter_mut().zip(v) {
                        *a += v;
                    }
                    cnt[j] += 1.0;
                }
            }
            for (a, &n) in acc.iter_mut().zip(&cnt) {
                for a in a.iter_mut() {
                    *a /= n.max(1.0);
                }
            }
            acc
        })
        .collect();
    rows.concat()
}

/// Parameters of [`occlusion_rims`].
#[derive(Debug, Clone, Copy)]
pub struct OcclusionRims {
    /// A guide step |ΔI| (luma, 0–1) to the next pixel that counts as an object's outline.
    pub edge_step: f32,
    /// How far from such a step a rim can reach (px): the focus window's radius plus the measure's
    /// own support, twice the window radius in practice (the coarse measure's window reaches that
    /// far at full resolution). Measured at one / two / three window radii (before the interior's
    /// robust pass): tabletop beyond 5 % 13.26 / 10.46 / 10.23 %, HCI antinous MSE×100 11.5 / 14.8
    /// / 16.8 and BadPix(0.07) 25.4 / 24.7 / 24.7 %, outdoor 20.31 / 20.13 / 20.21 %.
    pub reach_px: usize,
    /// By how many focus steps a rim pixel's peak must lie nearer than its side's interior.
    pub steps: f32,
    /// The least local share of interior weight (the guide-aware mean of the weights beyond
    /// the reach) at which the interior's depth counts.
    pub support: f32,
}

impl OcclusionRims {
    /// The settings measured on the sim scenes and HCI (see [`RIM_EDGE_STEP`]) for a focus
    /// window of radius `window_radius`.
    pub fn for_window(window_radius: usize) -> Self {
        OcclusionRims {
            edge_step: RIM_EDGE_STEP,
            reach_px: 2 * window_radius,
            steps: 1.0,
            support: 0.02,
        }
    }
}

/// The guide step that marks an outline ([`OcclusionRims::edge_step`]), 0.06 by measurement
/// (1024×768, 17 frames, default render; HCI antinous, 10 slices; before the interior's robust
/// pass, which takes the tabletop's 10.46 to 10.29 % and HCI to 14.55 / 24.66 %). Against 0.04 /
/// 0.08 / 0.1 / 0.15 / no rims: tabletop beyond 5 % 10.46 against 10.17 / 10.58 / 10.87 / 11.76 /
/// 11.80 %; HCI MSE×100 14.8 against 19.5 / 13.2 / 12.1 / 24.8 / 32.4 and BadPix(0.07) 24.7 against
/// 25.2 / 25.4 / 25.9 / 26.7 / 27.2 %; outdoor 20.13 against 20.47 / 19.96 / 19.96 / 19.92 / 20.22
/// %; slanted plane 0.76 against 0.83 / 0.88 / 0.88 / 0.88 / 0.88 %. A lower step marks texture as
/// outlines, a higher one misses the weaker outlines (a card against a wall of similar brightness).
pub const RIM_EDGE_STEP: f32 = 0.06;

/// The weight a rim pixel keeps in the depth smoothing (a fiftieth: it still fills a gap no
/// other pixel reaches).
pub const RIM_WEIGHT: f32 = 0.02;

/// The pixels of a farther surface that took the depth of a nearer object's outline: a focus window
/// that straddles an occluding edge sees that edge sharp in the occluder's frame, so the
/// background's pixels within the window's reach peak there, with the confidence of the edge itself
/// (the fattening of depth from focus; its evidence belongs to the occluder, the nearer surface). A
/// pixel is such a rim when it lies within `reach_px` of a step of at least `edge_step` in the
/// guide luma and its own peak (`raw`, dioptres) is more than `steps` focus steps (`step`,
/// dioptres) nearer than the depth of its own side's interior: the guide-aware smoothing of `raw`
/// under `weights` with every pixel within reach of such a step left out (the step, which the
/// smoothing does not cross, keeps the two sides apart; one robust pass), at the smoothing's coarse
/// level (a sixty-fourth of the cost; at full resolution, tabletop 10.64 against 10.46 % beyond 5
/// %, HCI MSE×100 13.2 against 14.8, BadPix equal). The occluder's own outline agrees with its
/// interior and stays; so does a farther peak (not what an occluder does) and a pixel whose
/// interior has too little weight near it to judge (under `support`). The paper does not treat
/// occlusion; this follows from how a thin lens images an occluding edge. Returns the rim pixels'
/// indices, in order.
#[allow(clippy::too_many_arguments)]
pub fn occlusion_rims(
    raw: &[f32],
    weights: &[f32],
    luma: &[f32],
    guide: &SmoothingGuide,
    sigmas: (f32, f32),
    step: f32,
    p: &OcclusionRims,
) -> Vec<usize> {
    let (w, h) = (guide.w, guide.h);
    let n = w * h;
    if w == 0
        || [raw.len(), weights.len(), luma.len()]
            .iter()
            .any(|&l| l < n)
    {
        return Vec::new();
    }
    // The outline map: a pixel is marked where the guide steps by `edge_step` or more to its
    // right or lower neighbour; a pixel is near an outline where a mark lies within
    // `reach_px` (a box count above zero: exact, the counts are small integers).
    let marks: Vec<f32> = (0..n)
        .into_par_iter()
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let right = x + 1 < w && (luma[i + 1] - luma[i]).abs() >= p.edge_step;
            let down = y + 1 < h && (luma[i + w] - luma[i]).abs() >= p.edge_step;
            f32::from(u8::from(right || down))
        })
        .collect();
    let near: Vec<bool> = box_filter(&marks, w, h, p.reach_px)
        .into_iter()
        .map(|c| c > 0.5)
        .collect();
    // Each side's interior: the smoothing of the pixels beyond every outline's reach.
    let inner: Vec<f32> = weights
        .par_iter()
        .zip(&near)
        .map(|(&c, &m)| if m { 0.0 } else { c })
        .collect();
    let (interior, support) = rayon::join(
        || coarse_smoothing(raw, &|i| inner[i], guide, sigmas.0, sigmas.1),
        || coarse_smoothing(&inner, &|_| 1.0, guide, sigmas.0, sigmas.1),
    );
    // One robust pass: a peak far from its side's first estimate (a weak pixel at the far end
    // of the sweep) weighs 1/(1 + (Δ/step)²), as in [`robust_refine`]. Measured (beyond 5 %):
    // tabletop 10.46 → 10.29 %, outdoor 20.13 → 20.07 %, HCI MSE×100 14.80 → 14.55 and BadPix
    // 24.69 → 24.66 %; a second pass changes nothing.
    let first = interior;
    let interior = coarse_smoothing(
        raw,
        &|i| cauchy(inner[i], (raw[i] - first[i]) / step),
        guide,
        sigmas.0,
        sigmas.1,
    );
    let margin = p.steps * step;
    (0..n)
        .into_par_iter()
        .filter(|&i| {
            // A NaN peak or interior compares false: not a rim.
            near[i] && support[i] > p.support && raw[i] - interior[i] > margin
        })
        .collect()
}

/// Weight `c` of a value `e` scales from its estimate, Cauchy-scaled: c / (1 + e²); `c` itself
/// where `e` is not finite (no estimate there).
#[inline]
fn cauchy(c: f32, e: f32) -> f32 {
    if e.is_finite() {
        c / (1.0 + e * e)
    } else {
        c
    }
}

/// Robust re-weighting of a [`regularise`]d map (`smooth`, from `raw` under `weights`):
/// `passes` times, each pixel's weight is scaled by the Cauchy factor 1/(1 + (Δ/`scale`)²) of
/// its raw value's distance Δ from the smoothed map, and the map is smoothed again. So a
/// confident peak that disagrees with its surface by several frame steps (noise, a halo)
/// stops pulling the surface, as in an M-estimate, where a weighted mean gives it its full say.
/// `smooth` comes back unchanged where `raw`, `weights` or itself does not hold the image.
#[allow(clippy::too_many_arguments)]
pub fn robust_refine(
    mut smooth: Vec<f32>,
    raw: &[f32],
    weights: &[f32],
    guide: &SmoothingGuide,
    (sigma_spatial_px, sigma_range): (f32, f32),
    scale: f32,
    passes: usize,
) -> Vec<f32> {
    let n = guide.w * guide.h;
    if raw.len() < n || weights.len() < n || smooth.len() < n {
        return smooth;
    }
    for _ in 0..passes {
        // Each pixel's (c·d, c) under its re-weighted c, in one walk.
        let pairs: Vec<[f32; 2]> = weights
            .par_iter()
            .zip(raw)
            .zip(&smooth)
            .map(|((&c, &r), &s)| {
                let c = cauchy(c, (r - s) / scale);
                [r * c, c]
            })
            .collect();
        let coarse = block_means(guide.w, guide.h, |i| pairs[i]);
        let sigmas = (sigma_spatial_px, sigma_range);
        smooth = smooth_pairs(raw, Some(pairs), coarse, guide, sigmas);
    }
    smooth
}

/// Fractional frame index of each dioptre value in `values`, linear between the frames'
/// `dioptres` (monotone, either way), extrapolated beyond the ends; 0 where not finite.
pub fn frame_coordinates(values: &[f32], dioptres: &[f32]) -> Vec<f32> {
    let n = dioptres.len();
    if n < 2 {
        return vec![0.0; values.len()];
    }
    let falling = dioptres[0] > dioptres[n - 1];
    values
        .par_iter()
        .map(|&v| {
            if !v.is_finite() {
                return 0.0;
            }
            // The first frame past v, then the segment [k, k + 1] that holds it (or the end
            // segment it extends).
            let j = dioptres.partition_point(|&x| if falling { x > v } else { x < v });
            let k = j.saturating_sub(1).min(n - 2);
            let den = dioptres[k + 1] - dioptres[k];
            let t = if den != 0.0 {
                (v - dioptres[k]) / den
            } else {
                0.0
            };
            k as f32 + t
        })
        .collect()
}

/// Settings of [`surface_fill`].
#[derive(Debug, Clone, Copy)]
pub struct SurfaceFill {
    /// Passes, each guided by the one before (0: off).
    pub passes: usize,
    /// Spatial scale (px at full resolution).
    pub sigma_px: f32,
    /// Depth step (frames) that counts as one range scale: smaller steps are smoothed
    /// across, larger ones stop the filter.
    pub depth_step: f32,
    /// Confidence c₀ at which a pixel takes half of the fill: weight 1/(1 + (c/c₀)⁴).
    pub confidence: f32,
    /// Scale (dioptres) of the Cauchy weight on each raw value's distance from the surface.
    pub robust_scale: f32,
}

/// Wide fill of the weakly confident pixels, guided by depth instead of luma: each pass
/// smooths `raw` (dioptres, under `weights`, each Cauchy-weighted by its distance from the
/// previous pass's map, as in [`robust_refine`]) at the smoothing's coarse level, with the
/// edge weights taken from the previous pass's depth in frame steps: a rolling-guidance
/// filter (Zhang et al., ECCV 2014). The first smoothing stops at every luma edge, so on a
/// textured surface whose texture is coarse against the blur steps (the tabletop's
/// wallpaper near the end of the sweep) its peak noise survives in blobs the size of the
/// texture; here only depth steps stop the filter. Each cell fits a local plane in dioptres
/// (first-order normalised convolution, [`FillPlanes::fit`]: a plane in the scene is one in
/// dioptres over the image), so a surface seen from one side only (the border strip that
/// magnified frames miss, a depth edge the filter stops at) is continued along its slope, not
/// held at its mean. A pixel of confidence c takes the share
/// 1/(1 + (c/c₀)⁴) of the result: confident pixels keep `smooth`, which follows their own
/// evidence and sharp depth edges (the same fill at full resolution, taken by every pixel,
/// fattened the HCI bust's outline). `smooth` must hold `w × h` values (else it is returned).
#[allow(clippy::too_many_arguments)]
pub fn surface_fill(
    smooth: Vec<f32>,
    raw: &[f32],
    weights: &[f32],
    conf: &[f32],
    dioptres: &[f32],
    w: usize,
    h: usize,
    s: &SurfaceFill,
) -> Vec<f32> {
    let n = w * h;
    if s.passes == 0
        || w == 0
        || smooth.len() != n
        || [raw.len(), weights.len(), conf.len()]
            .iter()
            .any(|&l| l < n)
    {
        return smooth;
    }
    // The guide's unit: a `depth_step` difference is `RANGE`, the range scale (far below the
    // steps table's limit of 1, so steps up to 16 range scales stay distinct).
    const RANGE: f32 = 1.0 / 16.0;
    let f = COARSE;
    let (cw, ch) = (w.div_ceil(f), h.div_ceil(f));
    // Bilinear taps of the coarse level, per column and per row.
    let (x_taps, y_taps) = (coarse_taps(w, cw), coarse_taps(h, ch));
    // Coordinates in coarse cells (cell j's centre at j), less the grid's middle so that the
    // moments stay small against f32's precision.
    let (ox, oy) = ((cw as f32 - 1.0) / 2.0, (ch as f32 - 1.0) / 2.0);
    let ux: Vec<f32> = (0..w)
        .map(|x| (x as f32 + 0.5) / f as f32 - 0.5 - ox)
        .collect();
    let uy = |y: usize| (y as f32 + 0.5) / f as f32 - 0.5 - oy;
    // Row y of the surface given the last pass's planes: each of the four nearest cells'
    // plane evaluated at the pixel, blended bilinearly with the cells' supports as weights
    // (for flat planes this is the bilinear ratio of the filtered sums, as [`regularise`]
    // reads its coarse level), and each weighed by how well it agrees with the pixel's own
    // `smooth` value ([`FILL_READ_SCALE`]): a pixel next to a depth edge takes the plane of
    // the surface it lies on, not the mean of the two (joint bilateral upsampling, Kopf et
    // al., SIGGRAPH 2007). `smooth` before the first pass.
    let read_scale = FILL_READ_SCALE * s.robust_scale;
    let surface_row = |y: usize, planes: Option<&FillPlanes>, out: &mut [f32]| {
        let own = &smooth[y * w..(y + 1) * w];
        let Some(pl) = planes else {
            out.copy_from_slice(own);
            return;
        };
        let Tap {
            i0: y0,
            i1: y1,
            t: ty,
        } = y_taps[y];
        let v = uy(y);
        let cells_y = [(y0, 1.0 - ty), (y1, ty)];
        for (x, (o, &d)) in out.iter_mut().zip(own).enumerate() {
            let Tap {
                i0: x0,
                i1: x1,
                t: tx,
            } = x_taps[x];
            let u = ux[x];
            let (mut sw, mut sl) = (0f32, 0f32);
            for &(cy, wy) in &cells_y {
                for (cx, wx) in [(x0, 1.0 - tx), (x1, tx)] {
                    let j = cy * cw + cx;
                    let k = wy * wx * pl.support[j];
                    if k > 0.0 {
                        let l = pl.level[j]
                            + pl.slope_v[j] * (v - (cy as f32 - oy))
                            + pl.slope_u[j] * (u - (cx as f32 - ox));
                        let e = (l - d) / read_scale;
                        let k = if e.is_finite() {
                            k / (1.0 + (e * e) * (e * e))
                        } else {
                            k
                        };
                        sw += k;
                        sl += k * l;
                    }
                }
            }
            *o = if sw > 1e-12 { sl / sw } else { raw[y * w + x] };
        }
    };
    // Ridge on the slopes (cells²): where the support spreads over less than about this
    // much, the fit tends to the flat one instead of extrapolating a slope it cannot see.
    let sc = s.sigma_px / f as f32;
    let ridge = FILL_RIDGE * sc * sc;
    let mut planes: Option<FillPlanes> = None;
    for _ in 0..s.passes {
        // One walk over the pixels, a row of blocks per task: each raw value's weight c,
        // Cauchy-scaled by its distance from the surface, the block means of the plane fit's
        // moments and of the surface (the guide).
        let prev = planes.as_ref();
        let blocks: Vec<(Vec<[f32; FILL_MOMENTS]>, Vec<f32>)> = (0..ch)
            .into_par_iter()
            .map(|cy| {
                // Per block: the plane fit's moments over its pixels at their own
                // positions (offsets from the block's centre, in cells), and the surface.
                let mut acc = vec![[0f32; FILL_MOMENTS]; cw];
                let mut surf = vec![0f32; cw];
                let mut cnt = vec![0f32; cw];
                let mut m = vec![0f32; w];
                let du: Vec<f32> = (0..w)
                    .map(|x| (x as f32 + 0.5) / f as f32 - 0.5 - (x / f) as f32)
                    .collect();
                for y in cy * f..((cy + 1) * f).min(h) {
                    surface_row(y, prev, &mut m);
                    let dv = (y as f32 + 0.5) / f as f32 - 0.5 - cy as f32;
                    let (r, c) = (&raw[y * w..(y + 1) * w], &weights[y * w..(y + 1) * w]);
                    for (x, (((&r, &c), &m), &du)) in r.iter().zip(c).zip(&m).zip(&du).enumerate() {
                        let c = cauchy(c, (r - m) / s.robust_scale);
                        let j = x / f;
                        let (cu, cv, cr) = (c * du, c * dv, c * r);
                        let a = &mut acc[j];
                        a[0] += c;
                        a[1] += cu;
                        a[2] += cv;
                        a[3] += cu * du;
                        a[4] += cu * dv;
                        a[5] += cv * dv;
                        a[6] += cr;
                        a[7] += cr * du;
                        a[8] += cr * dv;
                        a[9] += cr * r;
                        surf[j] += m;
                        cnt[j] += 1.0;
                    }
                }
                // To the grid's coordinates (block centre (U, V)), as block means.
                let v0 = cy as f32 - oy;
                for (j, ((a, sm), &k)) in acc.iter_mut().zip(&mut surf).zip(&cnt).enumerate() {
                    let u0 = j as f32 - ox;
                    let [s0, su, sv, suu, suv, svv, sd, sdu, sdv, sdd] = *a;
                    *a = [
                        s0,
                        u0 * s0 + su,
                        v0 * s0 + sv,
                        u0 * u0 * s0 + 2.0 * u0 * su + suu,
                        u0 * v0 * s0 + u0 * sv + v0 * su + suv,
                        v0 * v0 * s0 + 2.0 * v0 * sv + svv,
                        sd,
                        u0 * sd + sdu,
                        v0 * sd + sdv,
                        sdd,
                    ]
                    .map(|v| v / k.max(1.0));
                    *sm /= k.max(1.0);
                }
                (acc, surf)
            })
            .collect();
        // The moments of the plane fit: each pixel at its own position, so that a block half
        // of whose pixels carry evidence (the edge of a strip without) places it where it is.
        let mut moments: Vec<[f32; FILL_MOMENTS]> = Vec::with_capacity(cw * ch);
        let mut surface: Vec<f32> = Vec::with_capacity(cw * ch);
        for (a, sm) in blocks {
            moments.extend(a);
            surface.extend(sm);
        }
        // The guide in frame steps, from the block means (nearly linear over a block).
        let guide: Vec<f32> = frame_coordinates(&surface, dioptres)
            .into_iter()
            .map(|k| k * RANGE / s.depth_step.max(1e-6))
            .collect();
        // (Charging a step only for what stands out from its neighbouring steps, a minmod
        // detrending, let the fill run along slopes steep in frame steps: tabletop 12.9 %
        // beyond 5 %, its bottom rows fixed, but BadPix(0.07) on the HCI test crop went
        // 56.5 → 60.6 %, past the naive SML's 57.9 %: it smoothed across the bust's curves.)
        let steps = EdgeSteps::new(&guide, cw, ch);
        domain_transform(&mut moments, &steps, sc, RANGE, 3);
        planes = Some(FillPlanes::fit(&moments, cw, (ox, oy), ridge));
    }
    let c0 = s.confidence.max(1e-6);
    let last = planes.as_ref();
    let mut out = vec![0f32; smooth.len()];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        surface_row(y, last, row);
        let (d, c) = (&smooth[y * w..(y + 1) * w], &conf[y * w..(y + 1) * w]);
        for ((o, &d), &c) in row.iter_mut().zip(d).zip(c) {
            let share = 1.0 / (1.0 + (c / c0).powi(4));
            *o = if o.is_finite() {
                d + share * (*o - d)
            } else {
                d
            };
        }
    });
    out
}

/// Depth of the pixels whose focus lies in frames that do not see them (the border strip that
/// magnified frames miss), continued from the surface next to it. Such a pixel's focus curve is
/// cut off at the last frame that covers it: it only rises toward the frames that miss it, and
/// its confidence is nil ([`FocusState::finish`]). The edge-aware fills hold it near that last
/// frame's depth: they stop at the steps that a steep surface makes every few pixels (a floor
/// near the camera climbs most of a frame step per 8 px). Here each such pixel takes a line
/// fitted, in dioptres against distance, to the depth map along its way into the part of the
/// image that every frame covers. For a plane in the scene dioptres are linear in the image,
/// so the line continues it exactly. The way is the shortest one to that part (straight up
/// from the bottom strip, diagonal in a corner). Five parallel ways, [`EXTEND_SPREAD_PX`]
/// apart, feed one fit. Samples are weighted by their confidence², from `margin_px` inside
/// (where the smoothing no longer leans on the strip) to `reach_px` beyond that, only where
/// every frame sees them; a second pass weighs each by its Cauchy distance from the first
/// line. The line is followed for at most twice `reach_px` from its samples' centre and held
/// beyond. It is taken only where it fits its samples within [`EXTEND_MAX_RMS`] frame steps (a
/// way across a depth edge or a noisy patch extrapolates garbage), and only where it lies,
/// from the pixel's own cut-off peak, toward the frames that miss it: its own frames saw the
/// focus rising that way. A strip pixel without a peak of its own (confidence under c₀/2, its
/// argmax noise anywhere in the sweep, so not cut off) takes the line too where it lies beyond
/// the nearest frame that sees the pixel, toward the end of the sweep that the strip misses
/// (the end most cut-off peaks are cut at): its frames could not see a focus there (measured:
/// `tabletop` beyond 5 % 10.29 → 9.80 %, its strip's pixels 51.8 → 34.6 %; `slanted_plane`
/// 0.76 → 0.45 %; `outdoor` 20.07 → 20.06 %; HCI unchanged). A pixel of confidence c takes the
/// share 1/(1 + (c/c₀)⁴), as in [`surface_fill`]; the result stays within a frame step of the
/// sweep.
#[allow(clippy::too_many_arguments)]
pub fn extend_unseen(
    mut depth: Vec<f32>,
    raw: &[f32],
    conf: &[f32],
    covered: &[u16],
    unbracketed: &[i8],
    frames: usize,
    (w, h): (usize, usize),
    dioptres: &[f32],
    s: &ExtendUnseen,
) -> Vec<f32> {
    let n = w * h;
    let short = [raw.len(), conf.len(), covered.len(), unbracketed.len()]
        .iter()
        .any(|&l| l < n);
    if n == 0 || depth.len() != n || short {
        return depth;
    }
    let full = |x: usize, y: usize| covered[y * w + x] as usize >= frames;
    // The part every frame covers: the intersection of the frames' rectangles.
    let rows: Vec<usize> = (0..h).filter(|&y| (0..w).any(|x| full(x, y))).collect();
    let cols: Vec<usize> = (0..w).filter(|&x| (0..h).any(|y| full(x, y))).collect();
    let (Some(&y0), Some(&y1), Some(&x0), Some(&x1)) =
        (rows.first(), rows.last(), cols.first(), cols.last())
    else {
        return depth;
    };
    let (lo, hi) = dioptres
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &d| {
            (a.min(d), b.max(d))
        });
    if !(lo.is_finite() && hi.is_finite()) {
        return depth;
    }
    let step = s.step.max(1e-6);
    let (lo, hi) = ((lo - step).max(0.0), hi + step);
    let c0 = s.confidence.max(1e-6);
    let reach = s.reach_px.max(2.0);
    let margin = s.margin_px.max(0.0);
    let max_lever = 2.0 * reach;
    // Which end of the sweep the border strip misses: the side most cut-off peaks are cut at
    // (1: the nearer frames, which a breathing lens magnifies), and the sign of a step toward
    // the nearer frames in dioptres.
    let cut: i64 = (0..n)
        .into_par_iter()
        .filter(|&i| (covered[i] as usize) < frames)
        .map(|i| i64::from(unbracketed[i]))
        .sum();
    let nearer = if dioptres[0] >= dioptres[dioptres.len() - 1] {
        1.0
    } else {
        -1.0
    };
    // A pixel without a peak of its own takes the line only beyond the frames that see it.
    let nf = frames.min(dioptres.len());
    let beyond = |i: usize, v: f32| {
        let c = (covered[i] as usize).clamp(1, nf);
        match cut.signum() {
            1 => nearer * (v - dioptres[nf - c]) > 0.0,
            -1 => nearer * (v - dioptres[c - 1]) < 0.0,
            _ => false,
        }
    };
    // The map before any pixel is extended: the samples.
    let src = depth.clone();
    // A pixel the strip's frames cut off, or one with no peak to speak of (under half the
    // fill's confidence scale: a noise peak anywhere in the sweep, left unbracketed).
    let wants = |i: usize| {
        (covered[i] as usize) < frames
            && (unbracketed[i] != 0 || conf[i] < 0.5 * c0)
            && src[i].is_finite()
            && 1.0 / (1.0 + (conf[i] / c0).powi(4)) >= 1e-3
    };
    // The way from (x, y): its unit direction and its length to the covered part.
    let way = |x: usize, y: usize| -> Option<(f32, f32, f32)> {
        let (dx, dy) = (
            x.clamp(x0, x1) as f32 - x as f32,
            y.clamp(y0, y1) as f32 - y as f32,
        );
        let dist = dx.hypot(dy);
        (dist > 0.0).then(|| (dx / dist, dy / dist, dist))
    };
    // The line along the way from (x, y): (mean value, mean distance, slope), and the rms of
    // what it leaves unexplained.
    let fit = |x: usize, y: usize| -> Option<((f32, f32, f32), f32)> {
        let (ux, uy, dist) = way(x, y)?;
        let t0 = (dist + margin).ceil();
        let mut line: Option<(f32, f32, f32)> = None;
        let mut rms = f32::INFINITY;
        for _ in 0..2 {
            let mut m = [0f32; 6];
            for k in [-2.0f32, -1.0, 0.0, 1.0, 2.0] {
                let off = k * EXTEND_SPREAD_PX;
                let (px, py) = (x as f32 - uy * off, y as f32 + ux * off);
                let mut t = t0;
                while t <= dist + margin + reach {
                    let (fx, fy) = (px + ux * t, py + uy * t);
                    let at = t;
                    t += 1.0;
                    // Rounded to the nearest pixel (halves away from zero, as `f32::round`,
                    // without its library call): at −½ or below it lies off the image.
                    if fx <= -0.5 || fy <= -0.5 {
                        continue;
                    }
                    let (qx, qy) = (
                        round_non_negative(fx) as usize,
                        round_non_negative(fy) as usize,
                    );
                    if qx >= w || qy >= h {
                        continue;
                    }
                    let j = qy * w + qx;
                    let (v, c) = (src[j], conf[j]);
                    // Only what every frame sees (a parallel way into a corner enters the
                    // covered part later than the pixel's own way).
                    if !(v.is_finite() && c > 0.0) || (covered[j] as usize) < frames {
                        continue;
                    }
                    let mut c = c * c;
                    if let Some((mv, mt, b)) = line {
                        let e = (v - (mv + b * (at - mt))) / step;
                        c /= 1.0 + e * e;
                    }
                    // Distances from the first sample's, so that the moments stay small.
                    let u = at - t0;
                    for (a, term) in m.iter_mut().zip([1.0, u, u * u, v, u * v, v * v]) {
                        *a += c * term;
                    }
                }
            }
            let [sw, st, stt, sv, stv, svv] = m;
            if sw <= 1e-6 {
                return None;
            }
            let (mu, mv) = (st / sw, sv / sw);
            let var = stt / sw - mu * mu;
            let cov = stv / sw - mu * mv;
            let mt = t0 + mu;
            // A way along which the evidence spreads too little has no slope to give.
            let b = if var > 1.0 { cov / var } else { 0.0 };
            rms = (svv / sw - mv * mv - b * cov).max(0.0).sqrt();
            line = Some((mv, mt, b));
        }
        line.map(|l| (l, rms))
    };
    // One fit per block of EXTEND_BLOCK² pixels, from its centre's way; each pixel of the
    // block evaluates it at its own distance (ways of a strip's pixels run side by side).
    const B: usize = EXTEND_BLOCK;
    depth
        .par_chunks_mut(B * w)
        .enumerate()
        .for_each(|(by, rows)| {
            let y_lo = by * B;
            let nrows = rows.len() / w;
            for bx in 0..w.div_ceil(B) {
                let x_lo = bx * B;
                let x_hi = (x_lo + B).min(w);
                let any = (y_lo..y_lo + nrows).any(|y| (x_lo..x_hi).any(|x| wants(y * w + x)));
                if !any {
                    continue;
                }
                // The block's centre, or where that lies in the covered part (a block across
                // its edge), the wanting pixel nearest to it.
                let (xm, ym) = ((x_lo + x_hi - 1) / 2, y_lo + (nrows - 1) / 2);
                let centre = if wants(ym * w + xm) {
                    Some((xm, ym))
                } else {
                    (y_lo..y_lo + nrows)
                        .flat_map(|y| (x_lo..x_hi).map(move |x| (x, y)))
                        .filter(|&(x, y)| wants(y * w + x))
                        .min_by_key(|&(x, y)| x.abs_diff(xm) + y.abs_diff(ym))
                };
                let Some((xc, yc)) = centre else {
                    continue;
                };
                let (Some(((mv, mt, b), rms)), Some((_, _, dist_c))) = (fit(xc, yc), way(xc, yc))
                else {
                    continue;
                };
                if rms > EXTEND_MAX_RMS * step {
                    continue;
                }
                for y in y_lo..y_lo + nrows {
                    for x in x_lo..x_hi {
                        let i = y * w + x;
                        let Some((_, _, dist)) = way(x, y).filter(|_| wants(i)) else {
                            continue;
                        };
                        let lever = (mt + dist - dist_c).clamp(0.0, max_lever);
                        let v = (mv - b * lever).clamp(lo, hi);
                        // Only toward the frames that miss the pixel.
                        let toward = if unbracketed[i] != 0 {
                            f32::from(unbracketed[i]) * (v - raw[i]) > 0.0
                        } else {
                            beyond(i, v)
                        };
                        if toward {
                            let share = 1.0 / (1.0 + (conf[i] / c0).powi(4));
                            let o = &mut rows[(y - y_lo) * w + x];
                            *o += share * (v - *o);
                        }
                    }
                }
            }
        });
    depth
}

/// Where weak pixels agree among themselves against the depth they were given: a region whose
/// own peaks are weak (the border strip that only the far frames see, where their curves are
/// flat) takes the depth of a confident neighbour across an outline, because no single weak
/// pixel outweighs it, however many of them agree. Here a weak pixel whose final depth lies
/// more than `depart_steps` from the weak pixels' own consensus takes that consensus. The
/// consensus is a guide-aware mean of the weak peaks at the smoothing's coarse level, with one
/// Cauchy pass at a frame step. It must be tight: spread under `spread_steps`, with weak pixels
/// making up `share` of the neighbourhood. And it must be confirmed: pixels that every frame
/// sees, of the same colour and within `reach_px`, must agree with it within `agree_steps`. Weak
/// peaks that agree alone are not enough. On the photographed PCB stack the board along the left
/// border is seen only by the far frames too, and its peaks agree on the far end while the board
/// is near; the board's colour, seen by every frame beside it, is near. Measured (1024×768, 17
/// frames, beyond 5 %): `tabletop` 9.31 → 8.91 % (without the shared photos 8.32 → 7.97 %), the
/// wall strip between its left border and the photo card 100 → 63 %. `outdoor`,
/// `slanted_plane`, the breathing and jittered stack and HCI `antinous` are byte-identical,
/// `lowtexture`'s metrics unchanged. Among the real stacks, only the PCB's barcode card
/// changes: 167 px toward the card's far depth. The confirming colour is each 8 × 8 cell's
/// candidates' mean, one scan per cell (per pixel: 8.98 %, and 0.2 s more). The paper does not
/// treat this; it follows from what a weak peak is worth once many agree. `colour(i)` is pixel
/// i's guide colour (grey frames: luma thrice, read where needed rather than copied). Returns
/// the map and how many pixels took the consensus.
#[allow(clippy::too_many_arguments)]
pub fn weak_consensus(
    mut depth: Vec<f32>,
    raw: &[f32],
    conf: &[f32],
    colour: &(impl Fn(usize) -> [f32; 3] + Sync),
    covered: Option<&[u16]>,
    frames: usize,
    guide: &SmoothingGuide,
    sigmas: (f32, f32),
    step: f32,
    p: &WeakConsensus,
) -> (Vec<f32>, usize) {
    let (w, h) = (guide.w, guide.h);
    let n = w * h;
    let short = raw.len() < n || conf.len() < n || covered.is_some_and(|c| c.len() < n);
    if n == 0 || depth.len() != n || short || step.is_nan() || step <= 0.0 {
        return (depth, 0);
    }
    let weak: Vec<f32> = (0..n)
        .into_par_iter()
        .map(|i| f32::from(u8::from(conf[i] < p.weak && raw[i].is_finite())))
        .collect();
    let first = coarse_smoothing(raw, &|i| weak[i], guide, sigmas.0, sigmas.1);
    // Nothing to do where no weak pixel's depth has left the weak pixels' first consensus by
    // nearly the margin (most scenes): the rest is skipped.
    let departs = (0..n)
        .into_par_iter()
        .any(|i| weak[i] > 0.0 && (depth[i] - first[i]).abs() > (p.depart_steps - 1.0) * step);
    if !departs {
        return (depth, 0);
    }
    // One robust pass: a weak peak far from the first consensus (a rim that took an outline's
    // depth) weighs 1/(1 + (Δ/step)²); the share counts the weak pixels by that weight too.
    let robust: Vec<f32> = (0..n)
        .into_par_iter()
        .map(|i| cauchy(weak[i], (raw[i] - first[i]) / step))
        .collect();
    let squares: Vec<f32> = raw.par_iter().map(|v| v * v).collect();
    let ((mean, mean_sq), share) = rayon::join(
        || {
            rayon::join(
                || coarse_smoothing(raw, &|i| robust[i], guide, sigmas.0, sigmas.1),
                || coarse_smoothing(&squares, &|i| robust[i], guide, sigmas.0, sigmas.1),
            )
        },
        || coarse_smoothing(&robust, &|_| 1.0, guide, sigmas.0, sigmas.1),
    );
    let candidate = |i: usize| {
        let spread = (mean_sq[i] - mean[i] * mean[i]).max(0.0).sqrt();
        weak[i] > 0.0
            && share[i] > p.share
            && spread < p.spread_steps * step
            && (depth[i] - mean[i]).abs() > p.depart_steps * step
    };
    let candidates: Vec<usize> = (0..n).into_par_iter().filter(|&i| candidate(i)).collect();
    if candidates.is_empty() {
        return (depth, 0);
    }
    // Cells of confident pixels that every frame sees: confidence-weighted colour and depth.
    const B: usize = 8;
    let (cw, ch) = (w.div_ceil(B), h.div_ceil(B));
    let cells: Vec<([f32; 3], f32, f32)> = (0..cw * ch)
        .into_par_iter()
        .map(|k| {
            let (x0, y0) = ((k % cw) * B, (k / cw) * B);
            let mut cell = ([0f32; 3], 0f32, 0f32);
            for y in y0..(y0 + B).min(h) {
                for x in x0..(x0 + B).min(w) {
                    let i = y * w + x;
                    let full = covered.is_none_or(|c| c[i] as usize >= frames);
                    let c = conf[i];
                    if full && c >= p.confirm_confidence && depth[i].is_finite() {
                        for (a, v) in cell.0.iter_mut().zip(colour(i)) {
                            *a += c * v;
                        }
                        cell.1 += c * depth[i];
                        cell.2 += c;
                    }
                }
            }
            if cell.2 > 0.0 {
                cell.0.iter_mut().for_each(|a| *a /= cell.2);
                cell.1 /= cell.2;
            }
            cell
        })
        .collect();
    // The confirming depth per cell of candidates, read at their mean colour: one scan of the
    // cells within reach per such cell, not per pixel (the candidates gather in strips).
    let mut by_cell: Vec<(usize, [f32; 3], f32)> = Vec::new();
    for &i in &candidates {
        let k = (i / w / B) * cw + (i % w) / B;
        match by_cell.last_mut() {
            Some(last) if last.0 == k => {
                for (a, v) in last.1.iter_mut().zip(colour(i)) {
                    *a += v;
                }
                last.2 += 1.0;
            }
            _ => by_cell.push((k, colour(i), 1.0)),
        }
    }
    // Candidates come in row order: a cell's runs from its eight rows are merged here.
    by_cell.sort_by_key(|c| c.0);
    by_cell.dedup_by(|b, a| {
        if a.0 == b.0 {
            for (x, v) in a.1.iter_mut().zip(b.1) {
                *x += v;
            }
            a.2 += b.2;
            true
        } else {
            false
        }
    });
    let reach = (p.reach_px / B as f32).ceil() as isize;
    let scale = p.colour.max(1e-6).powi(2);
    let confirming: Vec<(usize, Option<f32>)> = by_cell
        .par_iter()
        .map(|&(k, sum, count)| {
            let c = sum.map(|v| v / count);
            let (cx, cy) = ((k % cw) as isize, (k / cw) as isize);
            let (mut sw, mut sv) = (0f32, 0f32);
            for y in (cy - reach).max(0)..=(cy + reach).min(ch as isize - 1) {
                for x in (cx - reach).max(0)..=(cx + reach).min(cw as isize - 1) {
                    let cell = &cells[y as usize * cw + x as usize];
                    if cell.2 <= 0.0 {
                        continue;
                    }
                    let dc: f32 = cell.0.iter().zip(c).map(|(a, b)| (a - b).powi(2)).sum();
                    let wgt = cell.2 * (-dc / scale).exp();
                    sw += wgt;
                    sv += wgt * cell.1;
                }
            }
            (k, (sw > p.confirm_weight).then(|| sv / sw))
        })
        .collect();
    let mut taken = 0;
    for &i in &candidates {
        let k = (i / w / B) * cw + (i % w) / B;
        let Ok(at) = confirming.binary_search_by_key(&k, |c| c.0) else {
            continue;
        };
        if let Some(v) = confirming[at].1 {
            if (v - mean[i]).abs() < p.agree_steps * step {
                depth[i] = mean[i];
                taken += 1;
            }
        }
    }
    (depth, taken)
}

/// Settings of [`weak_consensus`].
#[derive(Debug, Clone, Copy)]
pub struct WeakConsensus {
    /// Below this confidence a pixel is weak.
    pub weak: f32,
    /// The least guide-aware share of weak pixels around a pixel, each counted by its robust
    /// weight (how well it agrees with the consensus).
    pub share: f32,
    /// The largest spread (rms, frame steps) of the weak peaks about their consensus.
    pub spread_steps: f32,
    /// How far (frame steps) a depth must lie from the consensus to take it.
    pub depart_steps: f32,
    /// How far the confirming pixels may lie (px).
    pub reach_px: f32,
    /// Colour distance (rms over the summed squared channel differences) at which a
    /// confirming pixel weighs 1/e.
    pub colour: f32,
    /// The confidence a pixel needs to confirm.
    pub confirm_confidence: f32,
    /// The least confirming weight (sum of confidences, colour-weighted).
    pub confirm_weight: f32,
    /// The largest distance (frame steps) between the consensus and the confirming depth.
    pub agree_steps: f32,
}

impl Default for WeakConsensus {
    /// Measured on the sim scenes, HCI and the real stacks (see [`weak_consensus`]). Other
    /// settings tried (tabletop beyond 5 %; the PCB stack's changed pixels): no confirmation
    /// 8.63 % (3 175 border pixels of the board wrongly sent far); reach 160 px 9.25 %; colour
    /// 0.05 at 320 px 9.31 %; agreement 1.5 steps at 320 px 8.94 % (217 PCB pixels).
    fn default() -> Self {
        WeakConsensus {
            weak: 0.05,
            share: 0.3,
            spread_steps: 1.5,
            depart_steps: 3.0,
            reach_px: 480.0,
            colour: 0.03,
            confirm_confidence: 0.1,
            confirm_weight: 0.2,
            agree_steps: 1.0,
        }
    }
}

/// Settings of [`extend_unseen`].
#[derive(Debug, Clone, Copy)]
pub struct ExtendUnseen {
    /// How far the fit reads along each way (px).
    pub reach_px: f32,
    /// How far inside the covered part the samples begin (px).
    pub margin_px: f32,
    /// Confidence c₀ at which a pixel takes half of the extension.
    pub confidence: f32,
    /// A frame step (dioptres): the robust scale, the fit's tolerance, the margin beyond the
    /// sweep.
    pub step: f32,
}

/// Distance between [`extend_unseen`]'s parallel ways (px). By measurement (1024×768,
/// 17 frames, beyond 5 %): three ways 4 px apart, tabletop 11.75 %, outdoor 19.95 %; five 8 px
/// apart, 11.76 % and 19.94 %, with fewer stray extensions on the photographed switch.
const EXTEND_SPREAD_PX: f32 = 8.0;

/// Side of [`extend_unseen`]'s blocks (px): one fit per block, about 16× cheaper than one per
/// pixel (tabletop: +130 ms per reconstruction with a fit per pixel).
const EXTEND_BLOCK: usize = 4;

/// Largest rms residual (frame steps) of a line [`extend_unseen`] takes. Without the test, a
/// way through the switch's silkscreen rims extended the board's top border by streaks at
/// the near end of the sweep (0.5: a few left; 0.25: none); on the sims 0.25 and 0.5 differ by
/// ≤ 0.05 points beyond 5 %.
const EXTEND_MAX_RMS: f32 = 0.25;

/// Scale (frame steps) of the surface fill's read: a cell's plane that lies Δ steps from the
/// pixel's own smoothed depth weighs 1/(1 + (Δ/scale)²) in it. Measured (1024×768, 17 frames,
/// default renders; HCI `antinous`, 10 slices; beyond 5 %, luma guide) against the plain
/// bilinear read: `tabletop` 9.80 → 9.43 %, `outdoor` 20.06 → 19.91 %, `slanted_plane` 0.45 →
/// 0.49 %, HCI MSE×100 14.55 → 14.66, BadPix(0.07) 24.66 → 24.45 %; at scales 0.5 / 2 / 4:
/// tabletop 9.47 / 9.50 / 9.59 %, outdoor 20.01 / 19.94 / 20.00 %.
const FILL_READ_SCALE: f32 = 1.5;

/// Moments of the surface fill's plane fit per coarse cell.
const FILL_MOMENTS: usize = 10;

/// Ridge on the fill's slopes, in units of its spatial scale squared (σ² / 100). Lower ridges
/// help the sims a little (σ² / 2000, 1024×768, 17 frames, beyond 5 %: outdoor 20.22 → 19.94 %,
/// tabletop 11.80 → 11.75 %; HCI antinous MSE×100 32.39 → 32.01) but below σ² / 200 the HCI test
/// crop's BadPix(0.07) rises past the naive SML's (57.92 against 57.85 %).
const FILL_RIDGE: f32 = 0.01;

/// Share of the values' spread (R²) below which a cell's fitted slope is dropped, and above
/// which it is kept whole (smoothstep between). With no gate (every slope kept) the
/// tabletop's wall corners take the slopes of its noise blobs (13.7 → 14.1 % beyond 5 %);
/// 0.2 / 0.5 gives 13.4 % there but BadPix(0.07) 58.0 % on the HCI test crop (the naive
/// SML: 57.9 %), 0.5 / 0.8 gives 56.7 % there but outdoor 22.1 % beyond 5 % (21.7 % here).
const FILL_R2: [f32; 2] = [0.35, 0.65];

/// The surface fill's local planes, one per coarse cell: the fit's level at the cell's
/// centre, its slopes per cell, and its support (the filtered Σ c).
struct FillPlanes {
    level: Vec<f32>,
    slope_u: Vec<f32>,
    slope_v: Vec<f32>,
    support: Vec<f32>,
}

impl FillPlanes {
    /// Weighted least-squares planes from the filtered moments (c, c·u, c·v, c·u², c·u·v, c·v²,
    /// c·d, c·d·u, c·d·v; in cells, cell (j, i)'s centre at (j − ox, i − oy)), the slopes ridged by
    /// `ridge`: first-order normalised convolution (Knutsson & Westin 1993), so that a surface seen
    /// from one side only (the image border, a depth edge the filter stops at) is continued along
    /// its slope rather than held at its mean.
    fn fit(m: &[[f32; FILL_MOMENTS]], cw: usize, (ox, oy): (f32, f32), ridge: f32) -> Self {
        let n = m.len();
        let mut p = FillPlanes {
            level: vec![f32::NAN; n],
            slope_u: vec![0.0; n],
            slope_v: vec![0.0; n],
            support: vec![0.0; n],
        };
        for (j, mj) in m.iter().enumerate() {
            let s = f64::from(mj[0]);
            if s.is_nan() || s <= 1e-12 {
                continue;
            }
            let g = |k: usize| f64::from(mj[k]) / s;
            let (mu, mv, md) = (g(1), g(2), g(6));
            let (cuu, cuv, cvv) = (g(3) - mu * mu, g(4) - mu * mv, g(5) - mv * mv);
            let (cud, cvd) = (g(7) - mu * md, g(8) - mv * md);
            let r = f64::from(ridge);
            let (a, b, d) = (cuu.max(0.0) + r, cuv, cvv.max(0.0) + r);
            let det = a * d - b * b;
            let (mut su, mut sv) = if det > 1e-12 {
                ((d * cud - b * cvd) / det, (a * cvd - b * cud) / det)
            } else {
                (0.0, 0.0)
            };
            // The share of the values' spread that the slope explains: a slope fitted to
            // noise (a flat surface's blobs) explains little of it and is dropped, so it is
            // not extrapolated into a corner.
            let var = g(9) - md * md;
            let r2 = if var > 1e-12 {
                ((su * cud + sv * cvd) / var).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let keep = f64::from(smoothstep(FILL_R2[0], FILL_R2[1], r2 as f32));
            su *= keep;
            sv *= keep;
            let (cu, cv) = (
                (j % cw) as f64 - f64::from(ox),
                (j / cw) as f64 - f64::from(oy),
            );
            p.level[j] = (md + su * (cu - mu) + sv * (cv - mv)) as f32;
            p.slope_u[j] = su as f32;
            p.slope_v[j] = sv as f32;
            p.support[j] = s as f32;
        }
        p
    }
}

/// The smoothing of `values` as [`regularise`], from the coarse level's block means of each
/// pixel's (c·d, c) (`coarse`) and, unless the coarse level runs alone, the pairs themselves
/// (`fine`), both filtered in place. `values` itself where `values` or `fine` does not hold
/// the image.
fn smooth_pairs(
    values: &[f32],
    mut fine: Option<Vec<[f32; 2]>>,
    mut coarse: Vec<[f32; 2]>,
    guide: &SmoothingGuide,
    (sigma_spatial_px, sigma_range): (f32, f32),
) -> Vec<f32> {
    let (w, h) = (guide.w, guide.h);
    let n = w * h;
    let (cw, ch) = (guide.coarse.w, guide.coarse.h);
    if values.len() < n || fine.as_ref().is_some_and(|px| px.len() < n) {
        return values.to_vec();
    }
    let filter = |px: &mut [[f32; 2]], steps| {
        domain_transform(px, steps, sigma_spatial_px, sigma_range, 3);
    };
    match fine.as_deref_mut() {
        Some(px) => rayon::join(
            || filter(px, &guide.fine),
            || filter(&mut coarse, &guide.coarse),
        ),
        None => (filter(&mut coarse, &guide.coarse), ()),
    };
    let lambda = 0.05f32;
    // The coarse level's bilinear taps, the same along x on every row.
    let (x_taps, y_taps) = (coarse_taps(w, cw), coarse_taps(h, ch));
    let fine = fine.unwrap_or_default();
    let mut out = vec![0f32; n];
    out.par_chunks_mut(w)
        .zip(&y_taps)
        .enumerate()
        .for_each(|(y, (row, yt))| {
            let Tap {
                i0: y0,
                i1: y1,
                t: ty,
            } = *yt;
            let (Some(c0), Some(c1)) = (
                coarse.get(y0 * cw..(y0 + 1) * cw),
                coarse.get(y1 * cw..(y1 + 1) * cw),
            ) else {
                return;
            };
            let vals = &values[y * w..(y + 1) * w];
            // The coarse level's bilinear read of Σ c·d and Σ c at pixel x.
            let bil = |x0: usize, x1: usize, tx: f32| {
                let (a, b, c, d) = (c0[x0], c0[x1], c1[x0], c1[x1]);
                [0, 1].map(|k| {
                    let t = a[k] + tx * (b[k] - a[k]);
                    let b = c[k] + tx * (d[k] - c[k]);
                    t + ty * (b - t)
                })
            };
            let ratio = |o: &mut f32, [n, d]: [f32; 2], v: f32| {
                *o = if d > 1e-12 { n / d } else { v };
            };
            match fine.get(y * w..(y + 1) * w) {
                Some(fine) => {
                    for (((o, xt), &[n, d]), &v) in row.iter_mut().zip(&x_taps).zip(fine).zip(vals)
                    {
                        let [cn, cd] = bil(xt.i0, xt.i1, xt.t);
                        ratio(o, [n + lambda * cn, d + lambda * cd], v);
                    }
                }
                None => {
                    for ((o, xt), &v) in row.iter_mut().zip(&x_taps).zip(vals) {
                        ratio(o, bil(xt.i0, xt.i1, xt.t), v);
                    }
                }
            }
        });
    out
}

/// Rows the domain transform's horizontal pass runs side by side.
const ROWS: usize = 8;

/// The horizontal recursion (left to right, then right to left) of `N` rows of width `w` at
/// once, each pixel `K` interleaved values under one weight; `lut[q[x]]` weighs the step from
/// x − 1 to x (read from the table inside the recursion, which waits on its dependent steps
/// anyway, instead of from a weight plane).
fn horizontal_rows<const N: usize, const K: usize>(
    ra: &mut [[f32; K]],
    q: &[u16],
    lut: &[f32; EdgeSteps::LUT],
    w: usize,
) {
    let mut rows: [&mut [[f32; K]]; N] = {
        let mut it = ra.chunks_exact_mut(w);
        std::array::from_fn(|_| it.next().unwrap_or_default())
    };
    let qs: [&[u16]; N] = {
        let mut it = q.chunks_exact(w);
        std::array::from_fn(|_| it.next().unwrap_or_default())
    };
    if rows.iter().any(|r| r.len() < w) || qs.iter().any(|t| t.len() < w) {
        return;
    }
    let weight = |q: u16| lut[q as usize & (EdgeSteps::LUT - 1)];
    for x in 1..w {
        for (r, t) in rows.iter_mut().zip(&qs) {
            let wt = weight(t[x]);
            let prev = r[x - 1];
            for (c, p) in r[x].iter_mut().zip(prev) {
                *c += wt * (p - *c);
            }
        }
    }
    for x in (0..w - 1).rev() {
        for (r, t) in rows.iter_mut().zip(&qs) {
            let wt = weight(t[x + 1]);
            let next = r[x + 1];
            for (c, p) in r[x].iter_mut().zip(next) {
                *c += wt * (p - *c);
            }
        }
    }
}

/// Guide steps quantised for the domain transform's weight table: |ΔI| to the left and above
/// each pixel, in [`EdgeSteps::Q`]ths of the luma range. Built once per guide and shared by
/// every filtering it guides (the depth smoothing and its robust passes), so the filter's
/// passes read 2-byte indices instead of recomputing the steps each time.
pub struct EdgeSteps {
    w: usize,
    h: usize,
    /// Horizontal steps (at x, to x − 1; 0 in the first column).
    qh: Vec<u16>,
    /// Vertical steps (at y, to y − 1; 0 in the first row).
    qv: Vec<u16>,
}

impl EdgeSteps {
    /// Table resolution over |ΔI| ∈ [0, 1] (guides are normalised luma).
    const Q: usize = 4096;
    /// Table length: a power of two above `Q`, so a masked index needs no bounds check.
    const LUT: usize = 8192;

    /// The steps of the `w × h` luma `guide`, a row per task.
    pub fn new(guide: &[f32], w: usize, h: usize) -> Self {
        Self::of(guide, w, h, |a, b| (a - b).abs())
    }

    /// The [`colour_step`]s of the `w × h` colour `guide`, as [`EdgeSteps::new`] takes a luma
    /// guide's.
    pub fn new_colour(guide: &[[f32; 3]], w: usize, h: usize) -> Self {
        Self::of(guide, w, h, colour_step)
    }

    /// The steps `step(pixel, neighbour)` (guide units, 0–1) of the `w × h` `guide`, a row per
    /// task.
    fn of<T: Sync>(guide: &[T], w: usize, h: usize, step: impl Fn(&T, &T) -> f32 + Sync) -> Self {
        let quant = |a: &T, b: &T| ((step(a, b) * Self::Q as f32) as usize).min(Self::Q) as u16;
        let mut qh = vec![0u16; w * h];
        let mut qv = vec![0u16; w * h];
        if w > 0 && guide.len() >= w * h {
            qh.par_chunks_mut(w)
                .zip(qv.par_chunks_mut(w))
                .enumerate()
                .for_each(|(y, (rh, rv))| {
                    let row = &guide[y * w..(y + 1) * w];
                    for ((o, g), g0) in rh[1..].iter_mut().zip(&row[1..]).zip(row) {
                        *o = quant(g, g0);
                    }
                    if y > 0 {
                        let above = &guide[(y - 1) * w..y * w];
                        for ((o, g), g0) in rv.iter_mut().zip(row).zip(above) {
                            *o = quant(g, g0);
                        }
                    }
                });
        }
        EdgeSteps { w, h, qh, qv }
    }
}

/// The vertical pass's strips of columns (one task per thread, fewer where the image is
/// narrower than this many columns per thread) are a multiple of this wide.
const STRIP: usize = 16;

/// In-place recursive domain-transform filtering (Gastal & Oliveira 2011) of the
/// `steps.w × steps.h` image `px`, each pixel `K` interleaved values filtered with the same
/// edge weights: one weight read serves all `K` (the depth smoothing's Σ c·d and Σ c, the
/// surface fill's moments).
pub fn domain_transform<const K: usize>(
    px: &mut [[f32; K]],
    steps: &EdgeSteps,
    sigma_s: f32,
    sigma_r: f32,
    iterations: usize,
) {
    let (w, h) = (steps.w, steps.h);
    if K == 0
        || w == 0
        || h == 0
        || steps.qh.len() < w * h
        || steps.qv.len() < w * h
        || px.len() < w * h
    {
        return;
    }
    let px = &mut px[..w * h];
    let k = sigma_s / sigma_r.max(1e-6);
    let n = iterations.max(1) as i32;
    for it in 0..n {
        let sigma_i = sigma_s * 3f32.sqrt() * 2f32.powi(n - it - 1) / (4f32.powi(n) - 1.0).sqrt();
        let ln_a = -(2f32.sqrt()) / sigma_i;
        // a^(1 + k·|ΔI|) from a table over the quantised steps (entries past Q repeat the
        // last; no step is quantised past it).
        let q_max = EdgeSteps::Q;
        let lut: Box<[f32; EdgeSteps::LUT]> = Box::new(std::array::from_fn(|q| {
            (ln_a * (1.0 + k * q.min(q_max) as f32 / q_max as f32)).exp()
        }));
        let weight = |q: u16| lut[q as usize & (EdgeSteps::LUT - 1)];
        // Horizontal pass, rows in parallel, eight rows side by side: each row's recursion
        // is a chain of dependent steps, and eight independent chains keep the core busy
        // (1.5× faster than one row at a time).
        px.par_chunks_mut(ROWS * w)
            .zip(steps.qh.par_chunks(ROWS * w))
            .for_each(|(ra, qt)| {
                if ra.len() == ROWS * w {
                    horizontal_rows::<ROWS, K>(ra, qt, &lut, w);
                } else {
                    for (r, t) in ra.chunks_mut(w).zip(qt.chunks(w)) {
                        horizontal_rows::<1, K>(r, t, &lut, w);
                    }
                }
            });
        // Vertical pass: strips of columns in parallel, each down its rows and back up,
        // vectorised across its columns; the weights of a row are read from the table into
        // a strip-wide buffer (no weight plane to write and read back).
        let mut strips: Vec<Vec<&mut [[f32; K]]>> = Vec::new();
        let strip_w = w
            .div_ceil(rayon::current_num_threads().max(1))
            .next_multiple_of(STRIP);
        for row in px.chunks_mut(w) {
            for (s, part) in row.chunks_mut(strip_w).enumerate() {
                if s == strips.len() {
                    strips.push(Vec::with_capacity(h));
                }
                if let Some(rows) = strips.get_mut(s) {
                    rows.push(part);
                }
            }
        }
        strips
            .into_par_iter()
            .enumerate()
            .for_each(|(s, mut rows)| {
                let x0 = s * strip_w;
                let mut wt = vec![0f32; strip_w];
                let weights_of = |y: usize, wt: &mut [f32]| {
                    let q = &steps.qv[y * w + x0..(y * w + x0 + strip_w).min((y + 1) * w)];
                    for (o, &q) in wt.iter_mut().zip(q) {
                        *o = weight(q);
                    }
                };
                for y in 1..rows.len() {
                    weights_of(y, &mut wt);
                    let (top, cur) = rows.split_at_mut(y);
                    let (Some(prev), Some(cur)) = (top.last(), cur.first_mut()) else {
                        continue;
                    };
                    for ((c, p), &wt) in cur.iter_mut().zip(prev.iter()).zip(&wt) {
                        for (c, &p) in c.iter_mut().zip(p) {
                            *c += wt * (p - *c);
                        }
                    }
                }
                for y in (0..rows.len().saturating_sub(1)).rev() {
                    weights_of(y + 1, &mut wt);
                    let (cur, bot) = rows.split_at_mut(y + 1);
                    let (Some(cur), Some(next)) = (cur.last_mut(), bot.first()) else {
                        continue;
                    };
                    for ((c, p), &wt) in cur.iter_mut().zip(next.iter()).zip(&wt) {
                        for (c, &p) in c.iter_mut().zip(p) {
                            *c += wt * (p - *c);
                        }
                    }
                }
            });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`band_measure`] of a whole `w × h` luma image (no auxiliary plane).
    fn whole_measure(m: FocusMeasure, radius: usize, luma: &[f32], w: usize, h: usize) -> Vec<f32> {
        let mut out = vec![0.0; w * h];
        let bufs = &mut MeasureBufs::default();
        band_measure(m, radius, luma, 0, h, w, 0..h, &mut out, None, bufs);
        out
    }

    #[test]
    fn median_by_histogram_selects_the_same_value() {
        // The selection over the finite values, as `median` takes it for short slices.
        let by_selection = |v: &[f32]| {
            let mut s: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
            if s.is_empty() {
                return 0.0;
            }
            let mid = s.len() / 2;
            *s.select_nth_unstable_by(mid, f32::total_cmp).1
        };
        use rand::{Rng, SeedableRng};
        let n = MEDIAN_BY_HISTOGRAM + 12_345;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut next = || rng.gen::<f32>();
        let cases: Vec<Vec<f32>> = vec![
            // Spread over many octaves, both signs.
            (0..n)
                .map(|_| (next() - 0.3) * 10f32.powi((next() * 8.0) as i32 - 4))
                .collect(),
            // Mostly exact zeros of both signs (a noise-corrected minimum), some NaN and ∞.
            (0..n)
                .map(|i| match i % 7 {
                    0 => f32::NAN,
                    1 => -0.0,
                    2 => f32::INFINITY,
                    3 => next(),
                    _ => 0.0,
                })
                .collect(),
            // Ties within one bin: values differing in the low mantissa bits only.
            (0..n).map(|_| 1.0 + next() * 1e-5).collect(),
            // Odd and even counts of finite values.
            (0..n + 1).map(|_| next()).collect(),
        ];
        for (j, v) in cases.iter().enumerate() {
            let (a, b) = (median(v), by_selection(v));
            assert_eq!(a.to_bits(), b.to_bits(), "case {j}: {a} vs {b}");
        }
        assert_eq!(median(&vec![f32::NAN; n]), 0.0);
    }

    #[test]
    fn box_row_sums_with_replicated_border() {
        let src = [1.0, 2.0, 3.0, 4.0];
        let mut dst = [0.0; 4];
        box_row(&src, 1, &mut dst);
        assert_eq!(dst, [4.0, 6.0, 9.0, 11.0]);
        // Against the definition, for rows shorter and longer than the box.
        for w in [1usize, 3, 7, 20] {
            let src: Vec<f32> = (0..w).map(|i| ((i * 7919) % 13) as f32).collect();
            for r in 0..6 {
                let mut dst = vec![0.0; w];
                box_row(&src, r, &mut dst);
                for (x, d) in dst.iter().enumerate() {
                    let want: f32 = (x as isize - r as isize..=x as isize + r as isize)
                        .map(|i| src[i.clamp(0, w as isize - 1) as usize])
                        .sum();
                    assert!((d - want).abs() < 1e-4, "w {w} r {r} x {x}: {d} vs {want}");
                }
            }
        }
    }

    #[test]
    fn measures_prefer_the_sharper_image_and_vanish_on_flat() {
        let (w, h) = (24, 20);
        let sharp: Vec<f32> = (0..w * h)
            .map(|i| {
                if (i % w / 2 + i / w / 2) % 2 == 0 {
                    0.8
                } else {
                    0.2
                }
            })
            .collect();
        // Box-blurred copy.
        let mut blur = sharp.clone();
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let mut s = 0.0;
                for dy in 0..3 {
                    for dx in 0..3 {
                        s += sharp[(y + dy - 1) * w + x + dx - 1];
                    }
                }
                blur[y * w + x] = s / 9.0;
            }
        }
        for m in [
            FocusMeasure::Sml,
            FocusMeasure::SmlSmoothed,
            FocusMeasure::SmlNoiseCorrected,
            FocusMeasure::BandEnergy,
            FocusMeasure::Tenengrad,
            FocusMeasure::Variance,
        ] {
            let run = |img: &[f32]| whole_measure(m, 2, img, w, h)[10 * w + 12];
            assert!(run(&sharp) > 1.5 * run(&blur), "{m:?}");
            assert!(run(&vec![0.5; w * h]).abs() < 1e-6, "{m:?}");
        }
    }

    /// Made a half row at a time, the half frame is what the 2×2 means of the whole frame's luma
    /// give, clamped at odd and one-pixel edges.
    #[test]
    fn half_frame_is_the_2x2_mean_of_the_full_luma_at_any_size() {
        for (w, h, c) in [(7usize, 5usize, 3usize), (6, 1, 1), (1, 4, 3), (64, 33, 1)] {
            let data: Vec<u16> = (0..w * h * c)
                .map(|i| ((i * 7919) % 65000) as u16)
                .collect();
            let img = Image::from_u16(w, h, c, data).unwrap();
            let mut luma = vec![0f32; w * h];
            Warp::IDENTITY.luma_into(&img, 0..h, 0..w, &mut luma);
            let at = |x: usize, y: usize| luma[y.min(h - 1) * w + x.min(w - 1)];
            let (hw, hh) = half_size(w, h);
            let want: Vec<u16> = (0..hw * hh)
                .map(|i| {
                    let (x, y) = (2 * (i % hw), 2 * (i / hw));
                    let v = 0.25 * (at(x, y) + at(x + 1, y) + at(x, y + 1) + at(x + 1, y + 1));
                    (v.clamp(0.0, 1.0) * 65535.0).round() as u16
                })
                .collect();
            let half = half_frame(&img).unwrap();
            assert_eq!((half.width, half.height, half.channels), (hw, hh, 1));
            let mut got = vec![0f32; hw * hh];
            Warp::IDENTITY.luma_into(&half, 0..hh, 0..hw, &mut got);
            let want_img = Image::from_u16(hw, hh, 1, want).unwrap();
            let mut want = vec![0f32; hw * hh];
            Warp::IDENTITY.luma_into(&want_img, 0..hh, 0..hw, &mut want);
            assert_eq!(got, want, "{w}x{h}x{c}");
        }
    }

    /// The half-resolution frames are 2×2 means of the luma, their warps send a reference point
    /// where the full warp sends it (in half-grid coordinates), and a map upsampled from the
    /// half grid reproduces a smooth full-resolution map.
    #[test]
    fn half_resolution_keeps_geometry_and_upsampling_inverts_it() {
        let (w, h) = (40usize, 30usize);
        let data: Vec<u16> = (0..w * h).map(|i| ((i * 7919) % 65000) as u16).collect();
        let img = Image::from_u16(w, h, 1, data.clone()).unwrap();
        let warp = Warp {
            scale: 1.03,
            principal_point_px: [19.5, 14.5],
            shift_px: [0.8, -0.4],
        };
        let win = Window {
            x0: 3,
            y0: 2,
            width: 33,
            height: 25,
        };
        let (half, hw, hwin) = half_resolution(&[img], &[warp], win).unwrap();
        assert_eq!((half[0].width, half[0].height), (20, 15));
        let v = |x: usize, y: usize| data[y * w + x] as f32 / 65535.0;
        let mut got = vec![0f32; 20 * 15];
        Warp::IDENTITY.luma_into(&half[0], 0..15, 0..20, &mut got);
        let want = 0.25 * (v(6, 4) + v(7, 4) + v(6, 5) + v(7, 5));
        assert!(
            (got[2 * 20 + 3] - want).abs() < 2e-5,
            "{} vs {want}",
            got[2 * 20 + 3]
        );
        for x in [0.0, 7.3, 21.0, 39.5] {
            for a in 0..2 {
                let full = warp.axis(a).at(x);
                let halfway = hw[0].axis(a).at((x - 0.5) / 2.0);
                assert!((halfway - (full - 0.5) / 2.0).abs() < 1e-12);
            }
        }
        assert_eq!((hwin.x0, hwin.y0, hwin.width, hwin.height), (1, 0, 18, 14));
        // A linear ramp on the half grid comes back as the same ramp on the full grid, up to
        // its edges; a tap without confidence lends nothing.
        let ramp_h: Vec<f32> = (0..hwin.len())
            .map(|i| {
                let (x, y) = (
                    (hwin.x0 + i % hwin.width) as f32,
                    (hwin.y0 + i / hwin.width) as f32,
                );
                0.3 * (2.0 * x + 0.5) + 0.1 * (2.0 * y + 0.5)
            })
            .collect();
        let conf = vec![0.5f32; hwin.len()];
        let (up, c) = upsample_half(&ramp_h, &conf, hwin, win);
        for j in 0..win.height {
            for i in 0..win.width {
                let (x, y) = ((win.x0 + i) as f32, (win.y0 + j) as f32);
                let got = up[j * win.width + i];
                assert!(
                    (got - (0.3 * x + 0.1 * y)).abs() < 1e-4,
                    "({x}, {y}): {got}"
                );
                assert_eq!(c[j * win.width + i], 0.5);
            }
        }
        let (mut conf, mut depth) = (conf, ramp_h.clone());
        let k = 5 * hwin.width + 6;
        (conf[k], depth[k]) = (0.0, 1e6);
        let (up, c) = upsample_half(&depth, &conf, hwin, win);
        assert!(
            up.iter().all(|&d| d < 100.0),
            "the unconfident tap's depth leaked"
        );
        let zero = c.iter().filter(|&&v| v == 0.0).count();
        assert!((1..=16).contains(&zero), "{zero}");
    }

    /// The band energy is the 2-D convolution it stands for (interior pixels, against explicit
    /// kernels), and a band of rows computed on its own (with its halo) gives what the whole
    /// window gives for those rows.
    #[test]
    fn band_energy_is_its_convolution_and_bands_agree() {
        let (w, h) = (48usize, 44usize);
        let img: Vec<f32> = (0..w * h)
            .map(|i| (((i * 7919) % 251) as f32 / 251.0).powi(2))
            .collect();
        let all = band_energy(&img, 0, h, w, 0..h);
        // Kernels: binomial 5 (σ = 1) and the chain of boxes 5, 7, 7.
        let b5 = [1.0f64, 4.0, 6.0, 4.0, 1.0].map(|v| v / 16.0);
        let mut k = vec![1.0f64];
        for r in BAND_BOXES {
            let n = 2 * r + 1;
            let mut next = vec![0.0; k.len() + n - 1];
            for (i, &a) in k.iter().enumerate() {
                for j in 0..n {
                    next[i + j] += a / n as f64;
                }
            }
            k = next;
        }
        let (s1, s2) = (2isize, (k.len() / 2) as isize);
        let px = |x: isize, y: isize| img[y as usize * w + x as usize] as f64;
        for y in s2 as usize..h - s2 as usize {
            for x in s2 as usize..w - s2 as usize {
                let (x, y) = (x as isize, y as isize);
                let mut g1 = 0.0;
                for dy in -s1..=s1 {
                    for dx in -s1..=s1 {
                        g1 += b5[(dy + s1) as usize] * b5[(dx + s1) as usize] * px(x + dx, y + dy);
                    }
                }
                let mut g2 = 0.0;
                for dy in -s2..=s2 {
                    for dx in -s2..=s2 {
                        g2 += k[(dy + s2) as usize] * k[(dx + s2) as usize] * px(x + dx, y + dy);
                    }
                }
                let want = ((g1 - g2) * (g1 - g2)) as f32;
                let got = all[y as usize * w + x as usize];
                assert!(
                    (got - want).abs() < 1e-5 * (1.0 + want),
                    "({x}, {y}): {got} vs {want}"
                );
            }
        }
        // Rows 10..20 from a luma band 10 − 8 .. 20 + 8 only.
        let s = FocusMeasure::BandEnergy.support();
        let (ly0, ly1) = (10 - s, 20 + s);
        let band = band_energy(&img[ly0 * w..ly1 * w], ly0, h, w, 10..20);
        // Equal up to the running sums' rounding (they start at other rows).
        for (b, a) in band.iter().zip(&all[10 * w..20 * w]) {
            assert!((b - a).abs() <= 1e-4 * a.max(1e-3), "{b} vs {a}");
        }
        assert!(band_energy(&[0.4; 48 * 44], 0, h, w, 0..h)
            .iter()
            .all(|&v| v.abs() < 1e-12));
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        /// Any frame size, magnification (also below 1, as a manifest may give), principal
        /// point and window: the frame-grid measure stays in bounds and finite.
        #[test]
        fn frame_grid_measure_never_leaves_the_frame(
            w in 4usize..40,
            h in 4usize..40,
            scale in 0.3f64..3.0,
            cx in -20.0f64..60.0,
            cy in -20.0f64..60.0,
            x0 in 0usize..8,
            y0 in 0usize..8,
            measure in proptest::sample::select(vec![
                FocusMeasure::Sml,
                FocusMeasure::SmlSmoothed,
                FocusMeasure::SmlNoiseCorrected,
                FocusMeasure::BandEnergy,
                FocusMeasure::Tenengrad,
                FocusMeasure::Variance,
            ]),
        ) {
            let data: Vec<u8> = (0..w * h).map(|i| ((i * 7919) % 251) as u8).collect();
            let img = Image::from_u8(w, h, 1, data).unwrap();
            let warp = Warp::scaling(scale, [cx, cy]);
            let (x0, y0) = (x0.min(w - 2), y0.min(h - 2));
            let win = Window { x0, y0, width: w - x0, height: h - y0 };
            let mut state = FocusState::new(win);
            let grads = state.update_all(&[img.clone(), img], &[warp, Warp::IDENTITY], measure, 2);
            proptest::prop_assert!(grads.iter().all(|g| g.is_finite()));
            proptest::prop_assert!(state.best_v.iter().all(|v| v.is_finite()));
            proptest::prop_assert!(state.guide().iter().all(|v| v.is_finite()));
        }
    }

    /// White noise keeps half of its smoothed-SML score (the correction removes the other
    /// half); texture of a 6-pixel period keeps nearly all of it.
    #[test]
    fn noise_corrected_sml_discounts_white_noise_not_texture() {
        use rand::{Rng, SeedableRng};
        let (w, h) = (64, 64);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let noise: Vec<f32> = (0..w * h)
            .map(|_| 0.5 + 0.05 * (rng.gen::<f32>() - 0.5))
            .collect();
        let texture: Vec<f32> = (0..w * h)
            .map(|i| 0.5 + 0.2 * ((i % w) as f32 * 1.05).sin() * ((i / w) as f32 * 0.9).cos())
            .collect();
        let score = |m: FocusMeasure, img: &[f32]| -> f64 {
            whole_measure(m, 4, img, w, h)
                .iter()
                .map(|&v| v as f64)
                .sum()
        };
        let on_noise = score(FocusMeasure::SmlNoiseCorrected, &noise)
            / score(FocusMeasure::SmlSmoothed, &noise);
        let on_texture = score(FocusMeasure::SmlNoiseCorrected, &texture)
            / score(FocusMeasure::SmlSmoothed, &texture);
        assert!((on_noise - 0.5).abs() < 0.06, "noise keeps {on_noise}");
        assert!(on_texture > 0.85, "texture keeps {on_texture}");
        // The auxiliary plane (what the confidence compares with) is the uncorrected score.
        let mut out = vec![0.0; w * h];
        let mut aux = vec![0.0; w * h];
        let mut plain = vec![0.0; w * h];
        band_measure(
            FocusMeasure::SmlNoiseCorrected,
            4,
            &noise,
            0,
            h,
            w,
            0..h,
            &mut out,
            Some(&mut aux),
            &mut MeasureBufs::default(),
        );
        band_measure(
            FocusMeasure::SmlSmoothed,
            4,
            &noise,
            0,
            h,
            w,
            0..h,
            &mut plain,
            None,
            &mut MeasureBufs::default(),
        );
        assert!(aux
            .iter()
            .zip(&plain)
            .all(|(a, p)| (a - p).abs() <= 1e-4 * p.abs().max(1.0)));
    }

    /// A frame magnified by 3 % (a nearer-focused frame's breathing) showing the same, equally
    /// sharp scene as the reference: measured on its own grid and carried over, its focus
    /// measure matches the reference's; measured on bilinearly resampled pixels it would lose
    /// much of it (the bias toward the reference frame that this order avoids).
    #[test]
    fn measure_is_taken_on_the_frame_grid_not_on_resampled_pixels() {
        let (w, h) = (96, 72);
        let c = [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0];
        let scene = |x: f64, y: f64| {
            0.5 + 0.12 * (1.2 * x).sin() * (1.0 * y).cos() + 0.1 * (1.4 * x + 0.6 * y).sin()
        };
        let frame = |s: f64| {
            let data: Vec<u8> = (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as f64, (i / w) as f64);
                    let v = scene(c[0] + (x - c[0]) / s, c[1] + (y - c[1]) / s);
                    (v * 255.0).round() as u8
                })
                .collect();
            Image::from_u8(w, h, 1, data).unwrap()
        };
        let (s, reference) = (1.03, Warp::scaling(1.0, c));
        let magnified = Warp::scaling(s, c);
        let win = Window::full(w, h);
        let mut scratch = MeasureScratch::default();
        let mut run = |img: &Image, warp: &Warp| {
            let mut out = vec![0f32; w * h];
            measure_on_frame_grid(
                img,
                warp,
                FocusMeasure::SmlSmoothed,
                3,
                win,
                0..h,
                &taps(0..w, w, warp.axis(0)),
                &(0..w)
                    .map(|x| warp.axis(0).covers(x, w))
                    .collect::<Vec<_>>(),
                &mut scratch,
                &mut out,
                None,
            );
            out
        };
        let m_ref = run(&frame(1.0), &reference);
        let m_mag = run(&frame(s), &magnified);
        // Resampled first (the old order): bilinear luma, then the measure.
        let mut luma = vec![0f32; w * h];
        magnified.luma_into(&frame(s), 0..h, 0..w, &mut luma);
        let m_resampled = whole_measure(FocusMeasure::SmlSmoothed, 3, &luma, w, h);
        let interior = |m: &[f32]| -> f64 {
            let mut s = 0.0;
            for y in 12..h - 12 {
                for x in 12..w - 12 {
                    s += m[y * w + x] as f64;
                }
            }
            s
        };
        let ratio = interior(&m_mag) / interior(&m_ref);
        let ratio_resampled = interior(&m_resampled) / interior(&m_ref);
        assert!((ratio - 1.0).abs() < 0.04, "frame-grid ratio {ratio}");
        assert!(ratio_resampled < 0.9, "resampled ratio {ratio_resampled}");
    }

    #[test]
    fn streaming_argmax_finds_peak_and_refines_between_frames() {
        // One pixel, focus measure a Gaussian in dioptres peaking at D = 1.3 (frames at 2.0,
        // 1.6, 1.2, 0.8, 0.4 dioptres).
        let d = [2.0, 1.6, 1.2, 0.8, 0.4];
        let mut st = FocusState::new(Window::full(1, 1));
        for (k, &dk) in d.iter().enumerate() {
            let f = (-((dk - 1.3f64).powi(2)) / 0.18).exp() as f32;
            st.fold_values(k, &[f], &[0.5]);
        }
        let (g, conf) = st.finish(&d, PeakFit::Gaussian);
        assert!((g[0] - 1.3).abs() < 1e-3, "{}", g[0]);
        let (p, _) = st.finish(&d, PeakFit::Parabola);
        assert!(
            (p[0] - 1.3).abs() < 0.1 && (p[0] - 1.3).abs() > 1e-3,
            "{}",
            p[0]
        );
        assert!(conf[0] > 0.0);
    }

    #[test]
    fn a_peak_at_an_end_of_the_sweep_is_placed_by_the_curve_width() {
        // Frames at 3.0 … 0.6 dioptres (0.3 D steps); 2048 pixels peak inside the sweep, which
        // gives the curve's width, and two peak between the last two frames or beyond.
        let d: Vec<f64> = (0..9).map(|k| 3.0 - 0.3 * k as f64).collect();
        let ends = [0.70f64, 0.55, 2.9];
        for (fit, curve) in [
            (
                PeakFit::Gaussian,
                (|x: f64| (-x * x / (2.0 * 0.09)).exp()) as fn(f64) -> f64,
            ),
            (PeakFit::Lorentzian, |x: f64| 1.0 / (1.0 + x * x / 0.09)),
        ] {
            let m = 2048;
            let n = m + ends.len();
            let peaks: Vec<f64> = (0..m)
                .map(|i| 0.85 + 1.9 * i as f64 / (m - 1) as f64)
                .chain(ends)
                .collect();
            let mut st = FocusState::new(Window::full(n, 1));
            for (k, &dk) in d.iter().enumerate() {
                let fm: Vec<f32> = peaks.iter().map(|&p| curve(dk - p) as f32).collect();
                st.fold_values(k, &fm, &vec![0.5; n]);
            }
            let (got, _) = st.finish(&d, fit);
            // Between the last two frames: the model's vertex, not the end frame's 0.6 D.
            assert!((got[m] - 0.70).abs() < 0.01, "{fit:?}: {}", got[m]);
            // Beyond the end: no further than half a step (0.45 D).
            assert!((got[m + 1] - 0.55).abs() < 0.01, "{fit:?}: {}", got[m + 1]);
            // At the near end likewise (2.9 D, between 3.0 and 2.7).
            assert!((got[m + 2] - 2.9).abs() < 0.01, "{fit:?}: {}", got[m + 2]);
            // Interior peaks as before.
            assert!((got[1000] as f64 - peaks[1000]).abs() < 0.01);
        }
        // No width (too few interior peaks): the end frame itself, as before.
        let mut st = FocusState::new(Window::full(1, 1));
        for (k, &dk) in d.iter().enumerate() {
            st.fold_values(k, &[(-(dk - 0.7).powi(2) / 0.18).exp() as f32], &[0.5]);
        }
        assert_eq!(st.finish(&d, PeakFit::Gaussian).0[0], 0.6);
    }

    #[test]
    fn robust_refinement_stops_confident_outliers_pulling_a_surface() {
        // A flat surface at 1.0 D, weakly confident (weight 0.04), with every fifth pixel a
        // noise peak at 2.5 D that weighs more (0.1): the weighted fill is pulled half-way to
        // them; each robust pass moves it back towards the surface.
        let (w, h) = (64, 48);
        let guide = vec![0.5f32; w * h];
        let outlier = |i: usize| i.is_multiple_of(5);
        let raw: Vec<f32> = (0..w * h)
            .map(|i| if outlier(i) { 2.5 } else { 1.0 })
            .collect();
        let weights: Vec<f32> = (0..w * h)
            .map(|i| if outlier(i) { 0.1 } else { 0.04 })
            .collect();
        let plain = regularise(&raw, &weights, &guide, w, h, 8.0, 0.08);
        let mean_err = |m: &[f32]| m.iter().map(|v| (v - 1.0).abs()).sum::<f32>() / m.len() as f32;
        assert!(mean_err(&plain) > 0.4, "plain fill {}", mean_err(&plain));
        let refine = |passes| {
            robust_refine(
                plain.clone(),
                &raw,
                &weights,
                &SmoothingGuide::new(&guide, w, h),
                (8.0, 0.08),
                0.15,
                passes,
            )
        };
        let robust = refine(4);
        assert!(
            mean_err(&robust) < 0.05,
            "robust fill {}",
            mean_err(&robust)
        );
        // No passes: the map as it came.
        assert_eq!(refine(0), plain);
    }

    #[test]
    fn frame_coordinates_interpolate_between_frames_either_way() {
        let falling = [3.0f32, 2.0, 1.5, 1.0];
        let got = frame_coordinates(&[2.0, 1.75, 3.5, 0.5, f32::NAN], &falling);
        let want = [1.0, 1.5, -0.5, 4.0, 0.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{got:?}");
        }
        let rising = [1.0f32, 1.5, 2.0, 3.0];
        let got = frame_coordinates(&[1.75, 2.5], &rising);
        assert!(
            (got[0] - 1.5).abs() < 1e-6 && (got[1] - 2.5).abs() < 1e-6,
            "{got:?}"
        );
        // One frame: no coordinate to speak of.
        assert_eq!(frame_coordinates(&[1.0], &[1.0]), vec![0.0]);
    }

    /// The surface fill's settings in these tests: two passes, σ = 32 px, a robust scale of
    /// 2.5/16 D.
    fn fill_settings() -> SurfaceFill {
        SurfaceFill {
            passes: 2,
            sigma_px: 32.0,
            depth_step: 0.5,
            confidence: 0.4,
            robust_scale: 2.5 / 16.0,
        }
    }

    #[test]
    fn surface_fill_smooths_weak_blobs_without_crossing_a_depth_step() {
        // Left quarter: a confident near surface (2.0 D). The rest: a far surface (0.7 D)
        // with weak evidence whose noise comes in 16-px blobs (±0.1 D, a frame step of this
        // sweep: what a texture-guided smoothing leaves on a textured wall).
        let (w, h) = (128, 96);
        let d: Vec<f32> = (0..17).map(|k| 3.0 - 2.5 * k as f32 / 16.0).collect();
        let near = |i: usize| i % w < 32;
        let blob = |i: usize| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            0.1 * (x / 8.0 * std::f32::consts::PI).sin().signum()
                * (y / 8.0 * std::f32::consts::PI).sin().signum()
        };
        let raw: Vec<f32> = (0..w * h)
            .map(|i| if near(i) { 2.0 } else { 0.7 + blob(i) })
            .collect();
        let conf: Vec<f32> = (0..w * h)
            .map(|i| if near(i) { 0.8 } else { 0.15 })
            .collect();
        let weights: Vec<f32> = conf.iter().map(|c| c * c).collect();
        let settings = fill_settings();
        let fill = |s: &SurfaceFill| surface_fill(raw.clone(), &raw, &weights, &conf, &d, w, h, s);
        let out = fill(&settings);
        let far_err = |m: &[f32]| {
            let far: Vec<f32> = (0..w * h)
                .filter(|&i| i % w >= 48)
                .map(|i| (m[i] - 0.7).abs())
                .collect();
            far.iter().sum::<f32>() / far.len() as f32
        };
        assert!((far_err(&raw) - 0.1).abs() < 1e-5);
        assert!(far_err(&out) < 0.03, "far surface {}", far_err(&out));
        // Nothing of the near surface leaks past the step, and it keeps its depth.
        for (i, &v) in out.iter().enumerate() {
            if near(i) {
                assert!((v - 2.0).abs() < 1e-3, "near pixel {i}: {v}");
            } else if i % w >= 40 {
                assert!((v - 0.7).abs() < 0.1, "far pixel {i}: {v}");
            }
        }
        // No passes: the map as it came.
        let off = SurfaceFill {
            passes: 0,
            ..settings
        };
        assert_eq!(fill(&off), raw);
        // A map of the wrong size: returned as it came, nothing indexed past it.
        let short = raw[..w * h - 1].to_vec();
        let got = surface_fill(short.clone(), &raw, &weights, &conf, &d, w, h, &settings);
        assert_eq!(got, short);
    }

    #[test]
    fn surface_fill_continues_a_slope_into_a_strip_without_evidence() {
        // A plane (0.004 D per px, a sixtieth of a frame step) seen in the left three
        // quarters; the right quarter has no evidence (the border strip a magnified frame
        // misses) and no confidence.
        let (w, h) = (128, 64);
        let d: Vec<f32> = (0..13).map(|k| 0.5 + 0.25 * k as f32).collect();
        let truth = |i: usize| 1.0 + 0.004 * (i % w) as f32;
        let seen = |i: usize| i % w < 96;
        let raw: Vec<f32> = (0..w * h)
            .map(|i| if seen(i) { truth(i) } else { 1.4 })
            .collect();
        let weights: Vec<f32> = (0..w * h)
            .map(|i| if seen(i) { 0.5 } else { 0.0 })
            .collect();
        let conf = vec![0.0f32; w * h];
        let settings = fill_settings();
        let out = surface_fill(raw.clone(), &raw, &weights, &conf, &d, w, h, &settings);
        // The strip continues the slope (held at its mean it would be ~0.15 D short at the far
        // border); the seen part keeps it.
        for y in [0, h / 2, h - 1] {
            for x in [8, 48, 90, 100, 112, 127] {
                let i = y * w + x;
                assert!(
                    (out[i] - truth(i)).abs() < 0.02,
                    "({x}, {y}): {} against {}",
                    out[i],
                    truth(i)
                );
            }
        }
    }

    /// A floor seen by every frame above row `edge` and, below it, only by the farther frames
    /// (`covered` 12 of 17), whose curves are cut off at the nearer side there (`unbracketed`
    /// 1); `depth` holds the strip near the last value seen, as the edge-aware fills do.
    fn floor_strip(base: f32, slope: f32, edge: usize) -> FloorStrip {
        let (w, h) = (96usize, 112usize);
        let truth: Vec<f32> = (0..w * h).map(|i| base + slope * (i / w) as f32).collect();
        let seen = |i: usize| i / w < edge;
        let depth: Vec<f32> = (0..w * h)
            .map(|i| {
                if seen(i) {
                    truth[i]
                } else {
                    truth[(edge - 1) * w]
                }
            })
            .collect();
        let conf: Vec<f32> = (0..w * h)
            .map(|i| if seen(i) { 0.7 } else { 0.0 })
            .collect();
        let covered: Vec<u16> = (0..w * h).map(|i| if seen(i) { 17 } else { 12 }).collect();
        let unbracketed: Vec<i8> = (0..w * h).map(|i| i8::from(!seen(i))).collect();
        FloorStrip {
            w,
            h,
            truth,
            depth,
            conf,
            covered,
            unbracketed,
        }
    }

    struct FloorStrip {
        w: usize,
        h: usize,
        truth: Vec<f32>,
        depth: Vec<f32>,
        conf: Vec<f32>,
        covered: Vec<u16>,
        unbracketed: Vec<i8>,
    }

    impl FloorStrip {
        /// [`extend_unseen`] of `map` over this strip (17 frames 0.156 D apart; the raw peaks
        /// are the strip's held depth: the last frame that sees it, nearer side missing).
        fn extend(&self, map: Vec<f32>) -> Vec<f32> {
            let d: Vec<f32> = (0..17).map(|k| 3.2 - 0.156 * k as f32).collect();
            let settings = ExtendUnseen {
                reach_px: 32.0,
                margin_px: 8.0,
                confidence: 0.4,
                step: 0.156,
            };
            let (conf, covered, unbracketed) = (&self.conf, &self.covered, &self.unbracketed);
            extend_unseen(
                map,
                &self.depth,
                conf,
                covered,
                unbracketed,
                17,
                (self.w, self.h),
                &d,
                &settings,
            )
        }
    }

    #[test]
    fn extend_unseen_continues_a_steep_floor_into_the_strip_the_near_frames_miss() {
        // 0.016 D per row: a frame step every 10 rows, as the tabletop's floor at the bottom.
        // The strip's edge on the fit's 4-px block grid and off it (a block across the edge).
        for edge in [80, 81, 83] {
            let strip = floor_strip(1.5, 0.016, edge);
            let out = strip.extend(strip.depth.clone());
            let (w, truth, depth) = (strip.w, &strip.truth, &strip.depth);
            for y in [edge, edge + 1, 90, 100, 111] {
                for x in [0, 48, 95] {
                    let i = y * w + x;
                    assert!(
                        (out[i] - truth[i]).abs() < 0.01,
                        "edge {edge}, ({x}, {y}): {} against {} (held: {})",
                        out[i],
                        truth[i],
                        depth[i]
                    );
                }
            }
            // What every frame sees is left as it is.
            assert_eq!(out[..edge * w], depth[..edge * w]);
        }
    }

    #[test]
    fn extend_unseen_keeps_pixels_the_line_would_move_toward_the_frames_that_saw_them() {
        // The floor falls away below row 80 in the truth, but these pixels' curves rose
        // toward the frames that miss them (nearer): a farther line contradicts their
        // evidence and is not taken. Nor is a line through noise (±2 frame steps).
        let strip = floor_strip(2.8, -0.016, 80);
        let (w, depth) = (strip.w, &strip.depth);
        assert_eq!(strip.extend(depth.clone()), *depth);
        let noisy: Vec<f32> = depth
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let below = i / w >= 80;
                if below {
                    v
                } else {
                    2.0 + if (i / 3) % 2 == 0 { 0.3 } else { -0.3 }
                }
            })
            .collect();
        let out = strip.extend(noisy.clone());
        assert_eq!(out, noisy);
    }

    #[test]
    fn extend_unseen_gives_a_strip_pixel_without_a_peak_the_line_only_beyond_its_frames() {
        // The strip's right half has no peak of its own (confidence 0, its argmax noise, so not
        // cut off); its left half is cut off at the nearer side, as the strip's frames miss it.
        // Rising toward the camera, the line lies beyond the nearest frame that sees the strip
        // (frame 5 of 17, 2.42 D) and is taken; falling away, it lies among the frames that saw
        // those pixels and is not.
        for (base, slope, taken) in [(1.5, 0.016, true), (2.8, -0.016, false)] {
            let mut strip = floor_strip(base, slope, 80);
            let w = strip.w;
            for (i, u) in strip.unbracketed.iter_mut().enumerate() {
                if i % w >= 48 {
                    *u = 0;
                }
            }
            let out = strip.extend(strip.depth.clone());
            for y in [80, 90, 100, 111] {
                for x in [48, 70, 95] {
                    let i = y * w + x;
                    let want = if taken {
                        strip.truth[i]
                    } else {
                        strip.depth[i]
                    };
                    assert!(
                        (out[i] - want).abs() < 0.01,
                        "slope {slope}, ({x}, {y}): {} against {want}",
                        out[i]
                    );
                }
            }
        }
    }

    #[test]
    fn fill_planes_fit_recovers_a_plane_and_drops_a_slope_fitted_to_noise() {
        // Moments of a 9 × 9 patch of cells around the centre cell (4, 4) of a 9-wide grid.
        let (cw, ox, oy) = (9usize, 4.0f32, 4.0f32);
        let moments = |value: &dyn Fn(f32, f32) -> f32| -> Vec<[f32; FILL_MOMENTS]> {
            let mut m = [0f32; FILL_MOMENTS];
            for j in 0..cw * cw {
                let (u, v) = ((j % cw) as f32 - ox, (j / cw) as f32 - oy);
                let dv = value(u, v);
                let vals = [1.0, u, v, u * u, u * v, v * v, dv, dv * u, dv * v, dv * dv];
                for (a, b) in m.iter_mut().zip(vals) {
                    *a += b;
                }
            }
            // Every cell holds the same (patch-wide) moments.
            vec![m; cw * cw]
        };
        let plane = moments(&|u, v| 2.0 + 0.3 * u - 0.1 * v);
        let p = FillPlanes::fit(&plane, cw, (ox, oy), 1e-3);
        // Cell (4, 4) is the patch's centre: level 2.0; cell (0, 0) evaluates the same plane
        // at (−4, −4).
        let c = 4 * cw + 4;
        assert!((p.level[c] - 2.0).abs() < 1e-3, "{}", p.level[c]);
        assert!((p.slope_u[c] - 0.3).abs() < 1e-3 && (p.slope_v[c] + 0.1).abs() < 1e-3);
        assert!(
            (p.level[0] - (2.0 - 1.2 + 0.4)).abs() < 1e-2,
            "{}",
            p.level[0]
        );
        // A checkerboard of ±0.1 about 1.0: the least-squares slope it leaves explains next
        // to nothing of the spread, so the fit is flat.
        let noise = moments(&|u, v| 1.0 + 0.1 * if (u + v) as i32 % 2 == 0 { 1.0 } else { -1.0 });
        let q = FillPlanes::fit(&noise, cw, (ox, oy), 1e-3);
        assert_eq!((q.slope_u[c], q.slope_v[c]), (0.0, 0.0));
        assert!((q.level[c] - 1.0).abs() < 0.02, "{}", q.level[c]);
        // No support: no plane.
        let empty = vec![[0f32; FILL_MOMENTS]; cw * cw];
        let e = FillPlanes::fit(&empty, cw, (ox, oy), 1e-3);
        assert!(e.level[c].is_nan() && e.support[c] == 0.0);
    }

    #[test]
    fn edge_steps_quantise_the_guide_and_the_filter_stops_at_an_edge() {
        let (w, h) = (16, 4);
        let step = |i: usize, lo: f32, hi: f32| if i % w < 8 { lo } else { hi };
        let guide: Vec<f32> = (0..w * h).map(|i| step(i, 0.1, 0.6)).collect();
        let st = EdgeSteps::new(&guide, w, h);
        // One horizontal step of 0.5 (half the table) per row, at x = 8; none vertically.
        for (i, &q) in st.qh.iter().enumerate() {
            assert_eq!(q, if i % w == 8 { 2048 } else { 0 }, "pixel {i}");
        }
        assert!(st.qv.iter().all(|&q| q == 0));
        // A plane with the same step keeps it (range scale far below the step) and its two
        // sides stay flat; a constant plane stays constant.
        let mut px: Vec<[f32; 2]> = (0..w * h).map(|i| [step(i, 0.0, 1.0), 0.25]).collect();
        domain_transform(&mut px, &st, 4.0, 0.01, 3);
        for (i, &[v, flat]) in px.iter().enumerate() {
            assert!((v - step(i, 0.0, 1.0)).abs() < 1e-4, "pixel {i}: {v}");
            assert!((flat - 0.25).abs() < 1e-6, "pixel {i}: {flat}");
        }
        // Without the edge in the guide, the same plane is smoothed across it.
        let mut smooth: Vec<[f32; 1]> = (0..w * h).map(|i| [step(i, 0.0, 1.0)]).collect();
        let even = EdgeSteps::new(&vec![0.3; w * h], w, h);
        domain_transform(&mut smooth, &even, 4.0, 0.01, 3);
        let (a, b) = (smooth[7][0], smooth[8][0]);
        assert!(a > 0.2 && b < 0.8, "{a} {b}");
    }

    #[test]
    fn surface_fill_reads_the_plane_of_the_side_a_pixel_lies_on() {
        // A depth step of 1.3 D (8 frame steps) in the middle of a coarse cell (x = 36, cells of
        // 8 px), every pixel weak (the fill's share ≈ 1): a pixel next to the step takes its
        // own side's plane, within 0.11 D measured; a plain bilinear read of the cells blends
        // the two surfaces, 0.42 D off on either side of the step and over 0.15 D for 6 px.
        let (w, h) = (96, 48);
        let d: Vec<f32> = (0..17).map(|k| 3.0 - 2.5 * k as f32 / 16.0).collect();
        let near = |i: usize| i % w < 36;
        let raw: Vec<f32> = (0..w * h)
            .map(|i| if near(i) { 2.0 } else { 0.7 })
            .collect();
        let conf = vec![0.15f32; w * h];
        let weights = conf.clone();
        let out = surface_fill(
            raw.clone(),
            &raw,
            &weights,
            &conf,
            &d,
            w,
            h,
            &fill_settings(),
        );
        for y in [0, h / 2, h - 1] {
            for x in 28..44 {
                let i = y * w + x;
                assert!(
                    (out[i] - raw[i]).abs() < 0.15,
                    "({x}, {y}): {} against {}",
                    out[i],
                    raw[i]
                );
            }
        }
    }

    #[test]
    fn colour_steps_are_luma_steps_on_grey() {
        for (a, b) in [(0.2f32, 0.5f32), (0.9, 0.1), (0.4, 0.4)] {
            let (ga, gb) = ([a; 3], [b; 3]);
            assert!((colour_step(&ga, &gb) - (a - b).abs()).abs() < 1e-6);
        }
        let guide: Vec<f32> = (0..12).map(|i| (i * 7 % 5) as f32 / 5.0).collect();
        let grey: Vec<[f32; 3]> = guide.iter().map(|&g| [g; 3]).collect();
        let (l, c) = (
            EdgeSteps::new(&guide, 4, 3),
            EdgeSteps::new_colour(&grey, 4, 3),
        );
        for (x, y) in l.qh.iter().zip(&c.qh).chain(l.qv.iter().zip(&c.qv)) {
            assert!(x.abs_diff(*y) <= 1, "{x} against {y}");
        }
    }

    #[test]
    fn a_colour_guide_stops_the_smoothing_at_an_outline_of_equal_luma() {
        // Left: a confident near surface (2.0 D); right: a weakly confident far one (0.7 D), of
        // another colour but the same luma, so the luma guide shows no outline between them.
        let (w, h) = (64, 16);
        let [wr, wg, wb] = LUMA_WEIGHTS;
        let a = [0.7f32, 0.3, 0.2];
        let y = wr * a[0] + wg * a[1] + wb * a[2];
        let b = [0.2f32, (y - wr * 0.2 - wb * 0.6) / wg, 0.6];
        let left = |i: usize| i % w < 32;
        let rgb: Vec<[f32; 3]> = (0..w * h).map(|i| if left(i) { a } else { b }).collect();
        let luma: Vec<f32> = rgb
            .iter()
            .map(|p| wr * p[0] + wg * p[1] + wb * p[2])
            .collect();
        assert!(luma.iter().all(|&l| (l - y).abs() < 1e-6));
        let raw: Vec<f32> = (0..w * h)
            .map(|i| if left(i) { 2.0 } else { 0.7 })
            .collect();
        let conf: Vec<f32> = (0..w * h)
            .map(|i| if left(i) { 0.8 } else { 0.1 })
            .collect();
        let by_luma = regularise_with(&raw, &conf, &SmoothingGuide::new(&luma, w, h), 8.0, 0.08);
        let by_colour = regularise_with(
            &raw,
            &conf,
            &SmoothingGuide::new_colour(&rgb, w, h),
            8.0,
            0.08,
        );
        let row = h / 2 * w;
        // The luma-guided smoothing carries the near surface across the far one (measured:
        // 1.84 D next to the outline, 0.94 D at the far border) ...
        for x in 32..w {
            assert!(by_luma[row + x] > 0.9, "x {x}: {}", by_luma[row + x]);
        }
        // ... the colour-guided one keeps each side's depth, but for the half cell of the
        // coarse level's bilinear read next to the outline (measured 0.89 → 0.73 D at x 32–35).
        for x in 0..w {
            let i = row + x;
            let tol = if (32..36).contains(&x) { 0.2 } else { 0.01 };
            assert!(
                (by_colour[i] - raw[i]).abs() < tol,
                "x {x}: {}",
                by_colour[i]
            );
        }
    }

    #[test]
    fn the_guide_keeps_the_sharpest_frames_colour_for_colour_frames_only() {
        let (w, h) = (24, 16);
        // Frame 0 textured (sharp), frame 1 flat: every pixel's sharpest frame is frame 0.
        let sharp: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7919) % 251) as u8).collect();
        let flat = vec![128u8; w * h * 3];
        let frames = [
            Image::from_u8(w, h, 3, sharp.clone()).unwrap(),
            Image::from_u8(w, h, 3, flat).unwrap(),
        ];
        let win = Window {
            x0: 0,
            y0: 0,
            width: w,
            height: h,
        };
        let mut state = FocusState::new(win);
        state.update_all(&frames, &[Warp::IDENTITY; 2], FocusMeasure::Sml, 2);
        let rgb = state
            .guide_colour()
            .expect("colour frames give a colour guide");
        let [wr, wg, wb] = LUMA_WEIGHTS;
        for (i, (p, &g)) in rgb.iter().zip(state.guide()).enumerate() {
            if state.best_i[i] == 0 {
                let want = [0, 1, 2].map(|c| sharp[3 * i + c] as f32 / 255.0);
                assert!(
                    p.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-6),
                    "{i}"
                );
            }
            assert!((wr * p[0] + wg * p[1] + wb * p[2] - g).abs() < 1e-5, "{i}");
        }
        let mono = [
            Image::from_u8(w, h, 1, sharp[..w * h].to_vec()).unwrap(),
            Image::from_u8(w, h, 1, vec![128u8; w * h]).unwrap(),
        ];
        let mut state = FocusState::new(win);
        state.update_all(&mono, &[Warp::IDENTITY; 2], FocusMeasure::Sml, 2);
        assert!(state.guide_colour().is_none());
    }

    #[test]
    fn regularise_fills_low_confidence_and_keeps_edges() {
        let (w, h) = (40, 30);
        let guide: Vec<f32> = (0..w * h)
            .map(|i| if i % w < 20 { 0.1 } else { 0.9 })
            .collect();
        let truth: Vec<f32> = (0..w * h)
            .map(|i| if i % w < 20 { 1.0 } else { 3.0 })
            .collect();
        // Noisy values, confident only on every 7th pixel.
        let vals: Vec<f32> = (0..w * h)
            .map(|i| {
                truth[i]
                    + if i % 7 == 0 {
                        0.0
                    } else {
                        ((i * 37) % 11) as f32 - 5.0
                    }
            })
            .collect();
        let conf: Vec<f32> = (0..w * h)
            .map(|i| if i % 7 == 0 { 1.0 } else { 1e-4 })
            .collect();
        let out = regularise(&vals, &conf, &guide, w, h, 6.0, 0.05);
        let err: f32 = out
            .iter()
            .zip(&truth)
            .map(|(a, b)| (a - b).abs())
            .sum::<f32>()
            / (w * h) as f32;
        assert!(err < 0.1, "mean error {err}");
        // Right next to the edge the values stay on their side.
        assert!((out[15 * w + 19] - 1.0).abs() < 0.2 && (out[15 * w + 20] - 3.0).abs() < 0.2);
    }

    /// A card (left, dark, 2 D) in front of a weakly textured wall (right, bright, 1 D) whose
    /// pixels next to the card's outline peaked at the card's depth, as confident as the card.
    fn occluded_wall(
        w: usize,
        h: usize,
        edge: usize,
        rim: usize,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut raw = vec![0f32; w * h];
        let mut conf = vec![0f32; w * h];
        let mut luma = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let card = x < edge;
                luma[i] = if card { 0.2 } else { 0.6 } + 0.01 * ((x * 7 + y * 3) % 5) as f32;
                (raw[i], conf[i]) = if card || x < edge + rim {
                    (2.0, 0.6)
                } else {
                    (1.0 + 0.02 * ((x + 2 * y) % 3) as f32, 0.2)
                };
            }
        }
        (raw, conf, luma)
    }

    fn rims_of(raw: &[f32], conf: &[f32], luma: &[f32], w: usize, h: usize) -> Vec<usize> {
        let guide = SmoothingGuide::new(luma, w, h);
        let p = OcclusionRims::for_window(5);
        occlusion_rims(raw, conf, luma, &guide, (8.0, 0.08), 0.16, &p)
    }

    /// A weak strip (x < `strip`) of a far wall (0.7 D) beside a confident near card (1.7 D)
    /// of another colour, which the smoothing carried over the strip; the wall's colour, well
    /// seen, lies above the card (y < `top`) at `wall_d`.
    struct Strip {
        w: usize,
        h: usize,
        depth: Vec<f32>,
        raw: Vec<f32>,
        conf: Vec<f32>,
        colour: Vec<[f32; 3]>,
    }

    fn weak_strip(wall_d: f32) -> Strip {
        let (w, h, strip, top) = (96, 96, 12, 24);
        let n = w * h;
        let (mut depth, mut raw, mut conf) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
        let mut colour = vec![[0f32; 3]; n];
        for i in 0..n {
            let (x, y) = (i % w, i / w);
            let wobble = 0.02 * ((x * 7 + y * 13) % 5) as f32;
            if y < top {
                (depth[i], raw[i], conf[i], colour[i]) =
                    (wall_d, wall_d + wobble, 0.3, [0.5, 0.45, 0.4]);
            } else if x < strip {
                (depth[i], raw[i], conf[i], colour[i]) =
                    (1.7, 0.7 + wobble, 0.01, [0.5, 0.45, 0.4]);
            } else {
                (depth[i], raw[i], conf[i], colour[i]) = (1.7, 1.7 + wobble, 0.6, [0.2, 0.6, 0.2]);
            }
        }
        Strip {
            w,
            h,
            depth,
            raw,
            conf,
            colour,
        }
    }

    impl Strip {
        /// [`weak_consensus`] of the strip under confidences `conf`, every frame seeing it all.
        fn consensus(&self, conf: &[f32]) -> (Vec<f32>, usize) {
            let guide = SmoothingGuide::new_colour(&self.colour, self.w, self.h);
            weak_consensus(
                self.depth.clone(),
                &self.raw,
                conf,
                &|i| self.colour[i],
                None,
                17,
                &guide,
                (8.0, 0.08),
                0.16,
                &WeakConsensus::default(),
            )
        }
    }

    #[test]
    fn weak_consensus_gives_a_strip_its_own_depth_where_its_colour_confirms_it() {
        let strip = weak_strip(0.7);
        let (out, taken) = strip.consensus(&strip.conf);
        let (w, h) = (strip.w, strip.h);
        assert!(taken > 0);
        // The strip's inner columns (clear of the card's coarse cells) take the wall's depth.
        for y in 32..h - 8 {
            for x in 0..6 {
                let d = out[y * w + x];
                assert!((d - 0.74).abs() < 0.1, "({x}, {y}): {d}");
            }
        }
        // The card and the wall above keep theirs.
        assert!(out[48 * w + 60] == 1.7 && out[8 * w + 40] == 0.7);
    }

    #[test]
    fn weak_consensus_keeps_the_depth_where_the_strips_colour_is_seen_elsewhere() {
        // The strip's colour, well seen above the card, lies at the card's depth: the strip's
        // agreeing weak peaks are not confirmed (the board along the PCB stack's border).
        let strip = weak_strip(1.7);
        let (out, taken) = strip.consensus(&strip.conf);
        assert_eq!(taken, 0);
        assert_eq!(out, strip.depth);
        // Nor without any weak pixel.
        let strong = vec![0.6f32; strip.w * strip.h];
        let (_, taken) = strip.consensus(&strong);
        assert_eq!(taken, 0);
    }

    #[test]
    fn occlusion_rims_are_the_far_side_of_the_outline_that_took_its_depth() {
        let (w, h, edge, rim) = (96, 48, 40, 6);
        let (raw, conf, luma) = occluded_wall(w, h, edge, rim);
        let rims = rims_of(&raw, &conf, &luma, w, h);
        let flagged = |x: usize| (0..h).all(|y| rims.binary_search(&(y * w + x)).is_ok());
        // Every rim pixel of the wall, on every row; none of the card's.
        for x in edge..edge + rim {
            assert!(flagged(x), "wall column {x} is a rim");
        }
        assert!(
            rims.iter().all(|&i| (edge..edge + rim).contains(&(i % w))),
            "{rims:?}"
        );
    }

    #[test]
    fn occlusion_rims_leave_an_outline_that_agrees_with_its_side_and_farther_peaks() {
        let (w, h, edge, rim) = (96, 48, 40, 6);
        // The wall at the card's depth (a print on one surface): its outline agrees.
        let (mut raw, conf, luma) = occluded_wall(w, h, edge, rim);
        raw.iter_mut().for_each(|v| *v = 2.0);
        assert!(rims_of(&raw, &conf, &luma, w, h).is_empty());
        // The pixels next to the outline peak farther than their side: no occluder did that.
        let (mut raw, conf, luma) = occluded_wall(w, h, edge, rim);
        for y in 0..h {
            for x in edge..edge + rim {
                raw[y * w + x] = 0.5;
            }
        }
        assert!(rims_of(&raw, &conf, &luma, w, h).is_empty());
        // No outline in the guide (one flat surface): nothing to own a rim.
        let (raw, conf, _) = occluded_wall(w, h, edge, rim);
        let flat = vec![0.4f32; w * h];
        assert!(rims_of(&raw, &conf, &flat, w, h).is_empty());
    }
}

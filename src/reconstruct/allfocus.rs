//! All-in-focus image (eq. 13): I(x, y) = E(dep(x, y), x, y), read from the registered focus
//! stack at each pixel's depth, interpolating linearly in dioptres between the two frames that
//! bracket it so that neighbouring depths never produce seams or blocks.

use rayon::prelude::*;

use crate::imageio::{Image, PixelData};

use super::direct::Window;
use super::register::{cubic_taps, Tap4, Warp};

/// Bracketing frame `k` and weight `t` of frame `k + 1` for a depth of `d` dioptres, with frame
/// dioptres `dioptres` decreasing (frames near → far). Outside the stack's range: the end frame.
pub fn bracket(dioptres: &[f64], d: f32) -> (usize, f32) {
    let n = dioptres.len();
    if n < 2 || !d.is_finite() {
        return (n.saturating_sub(1), 0.0);
    }
    let d = d as f64;
    if d >= dioptres[0] {
        return (0, 0.0);
    }
    if d <= dioptres[n - 1] {
        return (n - 2, 1.0);
    }
    // First k with dioptres[k + 1] < d ≤ dioptres[k].
    let k = dioptres
        .partition_point(|&x| x >= d)
        .saturating_sub(1)
        .min(n - 2);
    let span = dioptres[k] - dioptres[k + 1];
    let t = if span > 0.0 {
        ((dioptres[k] - d) / span).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (k, t as f32)
}

/// [`bracket`] for a run of neighbouring pixels: a depth map is mostly smooth, so the last
/// bracket usually holds the next pixel too, and checking it takes two comparisons instead of
/// a binary search whose branches the next pixel cannot predict. Same results as `bracket`.
struct Brackets<'a> {
    dioptres: &'a [f64],
    last: usize,
}

impl<'a> Brackets<'a> {
    fn new(dioptres: &'a [f64]) -> Self {
        Brackets { dioptres, last: 0 }
    }

    #[inline]
    fn get(&mut self, d: f32) -> (usize, f32) {
        let (k, di) = (self.last, self.dioptres);
        if k + 1 < di.len() {
            let (hi, lo, dd) = (di[k], di[k + 1], d as f64);
            // Strictly inside frame 0's side too: there `bracket` returns (0, 0) itself.
            if dd <= hi && dd > lo && dd < di[0] {
                return (k, ((hi - dd) / (hi - lo)).clamp(0.0, 1.0) as f32);
            }
        }
        let (k, t) = bracket(di, d);
        self.last = k;
        (k, t)
    }
}

/// Compose the all-in-focus image of `win` (interleaved, normalised to [0, 1]) from the frames
/// held in memory, given a dioptre value per window pixel. Pixels with a non-finite dioptre
/// value take the reference frame (`reference`).
pub fn compose(
    frames: &[Image],
    warps: &[Warp],
    dioptres: &[f64],
    dioptre_map: &[f32],
    win: Window,
    reference: usize,
) -> Vec<f32> {
    let u8s: Option<Vec<&[u8]>> = frames
        .iter()
        .map(|f| match &f.data {
            PixelData::U8(d) => Some(d.as_slice()),
            PixelData::U16(_) => None,
        })
        .collect();
    if let Some(d) = u8s {
        return compose_typed(
            &d,
            1.0 / 255.0,
            frames,
            warps,
            dioptres,
            dioptre_map,
            win,
            reference,
        );
    }
    let u16s: Option<Vec<&[u16]>> = frames
        .iter()
        .map(|f| match &f.data {
            PixelData::U16(d) => Some(d.as_slice()),
            PixelData::U8(_) => None,
        })
        .collect();
    match u16s {
        Some(d) => compose_typed(
            &d,
            1.0 / 65535.0,
            frames,
            warps,
            dioptres,
            dioptre_map,
            win,
            reference,
        ),
        None => compose_any(frames, warps, dioptres, dioptre_map, win, reference),
    }
}

/// Fast path: all frames share a sample type; per-frame tap tables, typed reads.
#[allow(clippy::too_many_arguments)]
fn compose_typed<T: Copy + Into<f32> + Sync>(
    data: &[&[T]],
    norm: f32,
    frames: &[Image],
    warps: &[Warp],
    dioptres: &[f64],
    dioptre_map: &[f32],
    win: Window,
    reference: usize,
) -> Vec<f32> {
    let Some(first) = frames.first() else {
        return Vec::new();
    };
    let (iw, ih, c) = (first.width, first.height, first.channels);
    // Coverage is separable: a frame covers (x, y) when it covers column x and row y.
    let cover = |a: usize, len: usize, range: std::ops::Range<usize>| -> Vec<Vec<bool>> {
        warps
            .iter()
            .map(|w| range.clone().map(|p| w.axis(a).covers(p, len)).collect())
            .collect()
    };
    let ctx = Compose {
        data,
        norm,
        iw,
        tx: warps
            .iter()
            .map(|w| cubic_taps(win.x0..win.x0 + win.width, iw, w.axis(0)))
            .collect(),
        ty: warps
            .iter()
            .map(|w| cubic_taps(win.y0..win.y0 + win.height, ih, w.axis(1)))
            .collect(),
        identity: warps.iter().map(Warp::is_identity).collect(),
        cover_x: cover(0, iw, win.x0..win.x0 + win.width),
        cover_y: cover(1, ih, win.y0..win.y0 + win.height),
        dioptres,
        dioptre_map,
        win,
        reference,
    };
    let mut out = vec![0f32; win.len() * c];
    // One instance per channel count (1 or 3, an `Image` invariant): the channel loops of
    // the taps unroll, and a one-channel frame has none.
    let rows = out.par_chunks_mut(win.width * c).enumerate();
    match c {
        1 => rows.for_each(|(y, row)| ctx.row::<1>(y, row)),
        3 => rows.for_each(|(y, row)| ctx.row::<3>(y, row)),
        _ => return compose_any(frames, warps, dioptres, dioptre_map, win, reference),
    }
    out
}

/// What [`compose_typed`] reads for every row.
struct Compose<'a, T> {
    data: &'a [&'a [T]],
    norm: f32,
    /// Frame width.
    iw: usize,
    /// Per frame, the cubic taps of each window column.
    tx: Vec<Vec<Tap4>>,
    /// Per frame, the cubic taps of each window row.
    ty: Vec<Vec<Tap4>>,
    /// Per frame, whether its warp is the identity (read without taps).
    identity: Vec<bool>,
    /// Per frame, whether it sees each window column.
    cover_x: Vec<Vec<bool>>,
    /// Per frame, whether it sees each window row.
    cover_y: Vec<Vec<bool>>,
    dioptres: &'a [f64],
    dioptre_map: &'a [f32],
    win: Window,
    reference: usize,
}

impl<T: Copy + Into<f32>> Compose<'_, T> {
    /// Every channel of frame k at window pixel (x, y), normalised: its cubic taps' sums in
    /// the same order for every channel.
    #[inline]
    fn sample<const C: usize>(&self, k: usize, x: usize, y: usize) -> [f32; C] {
        let (d, iw, win) = (self.data[k], self.iw, self.win);
        let mut px = [0f32; C];
        if self.identity[k] {
            let i = ((win.y0 + y) * iw + win.x0 + x) * C;
            for (p, v) in px.iter_mut().zip(&d[i..i + C]) {
                *p = (*v).into() * self.norm;
            }
            return px;
        }
        let (sx, sy) = (&self.tx[k][x], &self.ty[k][y]);
        for (&yy, &wy) in sy.i.iter().zip(&sy.w) {
            let row = &d[yy * iw * C..(yy + 1) * iw * C];
            let mut r = [0f32; C];
            for (&xx, &wx) in sx.i.iter().zip(&sx.w) {
                for (rc, v) in r.iter_mut().zip(&row[xx * C..xx * C + C]) {
                    *rc += wx * (*v).into();
                }
            }
            for (a, rc) in px.iter_mut().zip(&r) {
                *a += wy * rc;
            }
        }
        // Catmull-Rom overshoots a little at steps: keep the normalised range.
        px.map(|a| (a * self.norm).clamp(0.0, 1.0))
    }

    /// Window row `y` of the all-in-focus image (`C` channels interleaved).
    fn row<const C: usize>(&self, y: usize, row: &mut [f32]) {
        let (win, n) = (self.win, self.identity.len());
        let mut brackets = Brackets::new(self.dioptres);
        for (x, o) in row.chunks_exact_mut(C).enumerate() {
            let d = self.dioptre_map[y * win.width + x];
            let (mut k, mut t) = if d.is_finite() {
                brackets.get(d)
            } else {
                (self.reference, 0.0)
            };
            let covers = |k: usize| self.cover_x[k][x] && self.cover_y[k][y];
            if !(covers(k) && (t == 0.0 || covers(k + 1))) {
                // A frame that does not see this pixel has no say: the nearest frame in
                // focus order that does (the reference always does).
                k = nearest_covering(k, t, n, self.reference, covers);
                t = 0.0;
            }
            let lo = self.sample::<C>(k, x, y);
            if t > 0.0 {
                let hi = self.sample::<C>(k + 1, x, y);
                for ((v, &a), &b) in o.iter_mut().zip(&lo).zip(&hi) {
                    *v = a + t * (b - a);
                }
            } else {
                o.copy_from_slice(&lo);
            }
        }
    }
}

/// The frame nearest to bracket (k, t) in focus order that covers the pixel; `reference`
/// when none does.
fn nearest_covering(
    k: usize,
    t: f32,
    n: usize,
    reference: usize,
    covers: impl Fn(usize) -> bool,
) -> usize {
    let start = if t > 0.5 { k + 1 } else { k };
    (0..n)
        .flat_map(|d| [start.checked_add(d), start.checked_sub(d)])
        .flatten()
        .filter(|&j| j < n)
        .find(|&j| covers(j))
        .unwrap_or(reference)
}

/// General path (mixed sample types).
fn compose_any(
    frames: &[Image],
    warps: &[Warp],
    dioptres: &[f64],
    dioptre_map: &[f32],
    win: Window,
    reference: usize,
) -> Vec<f32> {
    let c = frames.first().map(|f| f.channels).unwrap_or(1);
    let mut out = vec![0f32; win.len() * c];
    out.par_chunks_mut(win.width * c)
        .enumerate()
        .for_each(|(y, row)| {
            // Any channel count (`Image`'s fields are public; its constructors allow 1 or 3).
            let mut a = vec![0f32; c];
            let mut b = vec![0f32; c];
            for x in 0..win.width {
                let d = dioptre_map[y * win.width + x];
                let (gx, gy) = (win.x0 + x, win.y0 + y);
                let o = &mut row[x * c..(x + 1) * c];
                if !d.is_finite() {
                    warps[reference].sample_into(&frames[reference], gx, gy, o);
                    continue;
                }
                let (mut k, mut t) = bracket(dioptres, d);
                let covers = |k: usize| {
                    let f = &frames[k];
                    warps[k].covers(gx, gy, f.width, f.height)
                };
                if !(covers(k) && (t == 0.0 || covers(k + 1))) {
                    k = nearest_covering(k, t, warps.len(), reference, covers);
                    t = 0.0;
                }
                warps[k].sample_into(&frames[k], gx, gy, &mut a);
                if t > 0.0 {
                    warps[k + 1].sample_into(&frames[k + 1], gx, gy, &mut b);
                    for j in 0..c {
                        o[j] = a[j] + t * (b[j] - a[j]);
                    }
                } else {
                    o.copy_from_slice(&a);
                }
            }
        });
    out
}

/// Average gradient of an image (the paper's sharpness metric, Table 1 and Fig. 18):
/// mean over pixels of sqrt((Gx² + Gy²)/2) with forward differences, on 0–255 luma.
pub fn average_gradient(luma: &[f32], w: usize, h: usize) -> f64 {
    if w < 2 || h < 2 {
        return 0.0;
    }
    let total: f64 = (0..h - 1)
        .into_par_iter()
        .map(|y| {
            let mut s = 0f64;
            for x in 0..w - 1 {
                let i = y * w + x;
                let gx = (luma[i + 1] - luma[i]) * 255.0;
                let gy = (luma[i + w] - luma[i]) * 255.0;
                s += (((gx * gx + gy * gy) / 2.0) as f64).sqrt();
            }
            s
        })
        .sum();
    total / ((w - 1) * (h - 1)) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bracket_interpolates_in_dioptres_and_clamps_outside() {
        let d = [2.0, 1.0, 0.5];
        assert_eq!(bracket(&d, 2.5), (0, 0.0));
        assert_eq!(bracket(&d, 0.1), (1, 1.0));
        let (k, t) = bracket(&d, 1.5);
        assert_eq!(k, 0);
        assert!((t - 0.5).abs() < 1e-6);
        let (k, t) = bracket(&d, 0.75);
        assert_eq!(k, 1);
        assert!((t - 0.5).abs() < 1e-6);
        assert_eq!(bracket(&d, 1.0), (1, 0.0));
    }

    #[test]
    fn cached_brackets_give_what_bracket_gives() {
        let d = [3.0, 2.5, 2.0, 1.0, 0.9, 0.5];
        let mut cached = Brackets::new(&d);
        // Runs inside one bracket, jumps across several, the ends, outside, frame values.
        let walk = [
            2.4f32, 2.3, 2.1, 2.0, 1.9, 3.0, 3.2, 0.5, 0.4, 0.95, 0.9, 0.91, 2.75, 2.5, 0.2, 1.0,
            1.5, 1.5, 2.99, 3.0,
        ];
        for v in walk {
            assert_eq!(cached.get(v), bracket(&d, v), "at {v}");
        }
        let mut one = Brackets::new(&d[..1]);
        assert_eq!(one.get(2.0), bracket(&d[..1], 2.0));
    }

    #[test]
    fn colour_frames_compose_as_their_channels_do_alone() {
        // Warped frames (cubic taps, coverage) and the reference, blended and switched: each
        // channel of the three-channel composition is the one-channel composition of that
        // channel, bit for bit.
        let (w, h) = (23, 17);
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut rnd = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        let rgb: Vec<Vec<u8>> = (0..3)
            .map(|_| (0..w * h * 3).map(|_| (rnd() * 255.0) as u8).collect())
            .collect();
        let pp = [11.0, 8.0];
        let warps = [
            Warp {
                shift_px: [0.3, -0.4],
                ..Warp::scaling(1.03, pp)
            },
            Warp::IDENTITY,
            Warp::scaling(0.96, pp),
        ];
        let dioptres = [2.0, 1.0, 0.5];
        let map: Vec<f32> = (0..w * h)
            .map(|i| {
                if i % 31 == 0 {
                    f32::NAN
                } else {
                    0.3 + 2.0 * rnd()
                }
            })
            .collect();
        let win = Window::full(w, h);
        let frames: Vec<Image> = rgb
            .iter()
            .map(|d| Image::from_u8(w, h, 3, d.clone()).unwrap())
            .collect();
        let colour = compose(&frames, &warps, &dioptres, &map, win, 1);
        for ch in 0..3 {
            let mono: Vec<Image> = rgb
                .iter()
                .map(|d| Image::from_u8(w, h, 1, d.iter().skip(ch).step_by(3).copied().collect()))
                .map(Option::unwrap)
                .collect();
            let alone = compose(&mono, &warps, &dioptres, &map, win, 1);
            for (i, v) in alone.iter().enumerate() {
                assert_eq!(
                    v.to_bits(),
                    colour[3 * i + ch].to_bits(),
                    "pixel {i} channel {ch}"
                );
            }
        }
    }

    #[test]
    fn compose_blends_the_bracketing_frames() {
        let a = Image::from_u8(2, 1, 1, vec![0, 0]).unwrap();
        let b = Image::from_u8(2, 1, 1, vec![200, 200]).unwrap();
        let c = Image::from_u8(2, 1, 1, vec![100, 100]).unwrap();
        let frames = vec![a, b, c];
        let warps = vec![Warp::IDENTITY; 3];
        let out = compose(
            &frames,
            &warps,
            &[3.0, 2.0, 1.0],
            &[2.5, f32::NAN],
            Window::full(2, 1),
            2,
        );
        assert!((out[0] - 100.0 / 255.0).abs() < 1e-6);
        assert!((out[1] - 100.0 / 255.0).abs() < 1e-6);
    }

    #[test]
    fn average_gradient_of_a_ramp() {
        let (w, h) = (5, 4);
        let img: Vec<f32> = (0..w * h).map(|i| (i % w) as f32 / 255.0).collect();
        let g = average_gradient(&img, w, h);
        assert!((g - (0.5f64).sqrt()).abs() < 1e-5, "{g}");
    }
}

//! Registration (focus breathing): bring a frame to the reference magnification.
//!
//! A frame focused with sensor distance s_i is magnified by `scale` = s_i / s_0 about the
//! principal point relative to the reference frame (sensor distance s_0). Reference pixel p is
//! found in the frame at pp + (p − pp)·scale; we sample there bilinearly (clamped at the border).

use crate::imageio::{Image, PixelData};

/// Where a reference-frame pixel lands in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Warp {
    /// Magnification of the frame relative to the reference (≥ 1 for nearer-focused frames).
    pub scale: f64,
    /// Principal point (px) about which the magnification acts.
    pub principal_point_px: [f64; 2],
}

/// Bilinear tap along one axis: samples `i0`, `i1` with weight `t` of `i1`.
#[derive(Debug, Clone, Copy)]
pub struct Tap {
    pub i0: usize,
    pub i1: usize,
    pub t: f32,
}

/// Taps of reference coordinates `range` on an axis of `len` samples, magnified by `scale`
/// about `centre`.
pub fn taps(range: std::ops::Range<usize>, len: usize, centre: f64, scale: f64) -> Vec<Tap> {
    let max = len.saturating_sub(1) as f64;
    range
        .map(|p| {
            let s = (centre + (p as f64 - centre) * scale).clamp(0.0, max);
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

/// Cubic taps of reference coordinates `range` on an axis of `len` samples, magnified by
/// `scale` about `centre` (indices clamped to the axis). Unlike bilinear interpolation, whose
/// response at half a pixel's offset halves the finest detail, Catmull-Rom keeps a frame that
/// is only shifted or magnified a little as sharp as it was.
pub fn cubic_taps(range: std::ops::Range<usize>, len: usize, centre: f64, scale: f64) -> Vec<Tap4> {
    let max = len.saturating_sub(1) as f64;
    let last = len.saturating_sub(1) as isize;
    range
        .map(|p| {
            let s = (centre + (p as f64 - centre) * scale).clamp(0.0, max);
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
    };

    fn is_identity(&self) -> bool {
        self.scale == 1.0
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
            PixelData::U8(d) => self.luma_generic(d, 1.0 / 255.0, img, rows, cols, out),
            PixelData::U16(d) => self.luma_generic(d, 1.0 / 65535.0, img, rows, cols, out),
        }
    }

    fn luma_generic<T: Copy + Into<f32>>(
        &self,
        d: &[T],
        norm: f32,
        img: &Image,
        rows: std::ops::Range<usize>,
        cols: std::ops::Range<usize>,
        out: &mut [f32],
    ) {
        let (iw, c) = (img.width, img.channels);
        let w = cols.len();
        let luma = |i: usize| -> f32 {
            if c == 1 {
                d[i].into() * norm
            } else {
                let (r, g, b): (f32, f32, f32) =
                    (d[3 * i].into(), d[3 * i + 1].into(), d[3 * i + 2].into());
                (0.2126 * r + 0.7152 * g + 0.0722 * b) * norm
            }
        };
        if self.is_identity() {
            for (row, y) in out.chunks_exact_mut(w).zip(rows) {
                let base = y * iw;
                for (o, x) in row.iter_mut().zip(cols.clone()) {
                    *o = luma(base + x);
                }
            }
            return;
        }
        let [cx, cy] = self.principal_point_px;
        let tx = taps(cols, iw, cx, self.scale);
        let ty = taps(rows, img.height, cy, self.scale);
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
            let [cx, cy] = self.principal_point_px;
            (
                (cx + (x as f64 - cx) * self.scale).clamp(0.0, (img.width - 1) as f64),
                (cy + (y as f64 - cy) * self.scale).clamp(0.0, (img.height - 1) as f64),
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
        let warp = Warp {
            scale: 2.0,
            principal_point_px: [4.0, 3.0],
        };
        let mut one = [0.0; 1];
        warp.sample_into(&img, 5, 3, &mut one);
        assert!((one[0] - img.sample(3 * w + 6)).abs() < 1e-6);
        let mut band = vec![0.0; 3];
        warp.luma_into(&img, 3..4, 4..7, &mut band);
        assert!((band[1] - img.sample(3 * w + 6)).abs() < 1e-6);
        // Half-pixel positions interpolate linearly along a linear ramp.
        let warp = Warp {
            scale: 1.5,
            principal_point_px: [4.0, 3.0],
        };
        warp.sample_into(&img, 5, 3, &mut one); // frame x = 5.5
        let expect = 0.5 * (img.sample(3 * w + 5) + img.sample(3 * w + 6));
        assert!((one[0] - expect).abs() < 1e-6);
    }
}

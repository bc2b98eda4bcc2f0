//! Frame → model input: resize (letterbox or stretch, bilinear with pixel-centre alignment),
//! pad, channel order, normalisation, NCHW f32. Grey frames become three equal channels; 16-bit
//! frames are put on the same 0..255 scale as 8-bit ones (v · 255/65535).

use crate::imageio::{Image, PixelData};

use super::config::{ChannelOrder, LetterboxAnchor, ModelConfig, ResizeMode};
use super::{BoxXyxy, DetectError};

/// Everything needed to turn a frame into the model's input tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct PreprocessSpec {
    pub width: usize,
    pub height: usize,
    pub resize: ResizeMode,
    pub anchor: LetterboxAnchor,
    /// On the 0..255 scale, before normalisation.
    pub pad_value: f32,
    pub channel_order: ChannelOrder,
    /// Input = (v·scale − mean[c]) / std[c], v on the 0..255 scale, c in model channel order.
    pub scale: f32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl PreprocessSpec {
    /// The spec a config describes for an input of `width`×`height`.
    pub fn from_config(cfg: &ModelConfig, width: usize, height: usize) -> Self {
        let d = cfg.family.default_preprocess();
        Self {
            width,
            height,
            resize: cfg.resize.unwrap_or(d.resize),
            anchor: cfg.letterbox_anchor.unwrap_or(d.anchor),
            pad_value: cfg.pad_value.unwrap_or(d.pad_value),
            channel_order: cfg.channel_order.unwrap_or(d.channel_order),
            scale: cfg.scale.unwrap_or(d.scale),
            mean: cfg.mean.unwrap_or([0.0; 3]),
            std: cfg.std.unwrap_or([1.0; 3]),
        }
    }
}

/// The affine map image pixels → model-input pixels: `m = i·scale + offset` per axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputTransform {
    pub scale_x: f32,
    pub scale_y: f32,
    pub offset_x: f32,
    pub offset_y: f32,
}

impl InputTransform {
    /// Map a box from model-input pixels back to image pixels, clipped to the image.
    pub fn box_to_image(&self, b: BoxXyxy, image_width: usize, image_height: usize) -> BoxXyxy {
        let (w, h) = (image_width as f32, image_height as f32);
        let x = |v: f32| ((v - self.offset_x) / self.scale_x).clamp(0.0, w);
        let y = |v: f32| ((v - self.offset_y) / self.scale_y).clamp(0.0, h);
        [x(b[0]), y(b[1]), x(b[2]), y(b[3])]
    }
}

/// Source coordinate table for one axis: (index0, index1, weight of index1), cv2-style
/// half-pixel alignment, clamped at the borders.
fn axis_table(src_len: usize, dst_len: usize) -> Vec<(usize, usize, f32)> {
    let ratio = src_len as f64 / dst_len as f64;
    (0..dst_len)
        .map(|d| {
            let f = ((d as f64 + 0.5) * ratio - 0.5).max(0.0);
            let i0 = (f.floor() as usize).min(src_len - 1);
            let i1 = (i0 + 1).min(src_len - 1);
            let w = if i1 == i0 {
                0.0
            } else {
                (f - i0 as f64) as f32
            };
            (i0, i1, w)
        })
        .collect()
}

/// Prepare `img` for the model: returns the NCHW `[1, 3, height, width]` buffer and the map from
/// image to input pixels (for mapping boxes back).
pub fn preprocess(
    img: &Image,
    spec: &PreprocessSpec,
) -> Result<(Vec<f32>, InputTransform), DetectError> {
    let (src_w, src_h) = (img.width, img.height);
    let (dst_w, dst_h) = (spec.width, spec.height);
    if src_w == 0 || src_h == 0 {
        return Err(DetectError::Preprocess(format!(
            "empty image {src_w}x{src_h}"
        )));
    }
    if dst_w == 0 || dst_h == 0 {
        return Err(DetectError::Preprocess(format!(
            "empty model input {dst_w}x{dst_h}"
        )));
    }
    if !matches!(img.channels, 1 | 3) {
        return Err(DetectError::Preprocess(format!(
            "{} channels (expected grey or RGB)",
            img.channels
        )));
    }
    let samples = match &img.data {
        PixelData::U8(d) => d.len(),
        PixelData::U16(d) => d.len(),
    };
    if samples != src_w * src_h * img.channels {
        return Err(DetectError::Preprocess(format!(
            "{samples} samples for a {src_w}x{src_h}x{} image",
            img.channels
        )));
    }

    // Resized content size and placement.
    let (new_w, new_h, off_x, off_y) = match spec.resize {
        ResizeMode::Stretch => (dst_w, dst_h, 0, 0),
        ResizeMode::Letterbox => {
            let r = (dst_w as f64 / src_w as f64).min(dst_h as f64 / src_h as f64);
            let nw = ((src_w as f64 * r).round() as usize).clamp(1, dst_w);
            let nh = ((src_h as f64 * r).round() as usize).clamp(1, dst_h);
            match spec.anchor {
                LetterboxAnchor::TopLeft => (nw, nh, 0, 0),
                LetterboxAnchor::Centre => (nw, nh, (dst_w - nw) / 2, (dst_h - nh) / 2),
            }
        }
    };
    let transform = InputTransform {
        scale_x: new_w as f32 / src_w as f32,
        scale_y: new_h as f32 / src_h as f32,
        offset_x: off_x as f32,
        offset_y: off_y as f32,
    };

    // Per model channel: which source channel, and the normalisation a·v + b.
    let mut src_channel = [0usize; 3];
    let mut gain = [0f32; 3];
    let mut bias = [0f32; 3];
    for c in 0..3 {
        src_channel[c] = if img.channels == 1 {
            0
        } else {
            match spec.channel_order {
                ChannelOrder::Rgb => c,
                ChannelOrder::Bgr => 2 - c,
            }
        };
        gain[c] = spec.scale / spec.std[c];
        bias[c] = -spec.mean[c] / spec.std[c];
    }
    let to_255 = match &img.data {
        PixelData::U8(_) => 1.0f32,
        PixelData::U16(_) => 255.0 / 65535.0,
    };

    let plane = dst_w * dst_h;
    let mut out = vec![0f32; 3 * plane];
    for c in 0..3 {
        let pad = gain[c] * spec.pad_value + bias[c];
        out[c * plane..(c + 1) * plane].fill(pad);
    }

    let layout = Resample {
        src_w,
        channels: img.channels,
        xs: axis_table(src_w, new_w),
        ys: axis_table(src_h, new_h),
        src_channel,
        gain: gain.map(|g| g * to_255),
        bias,
        plane,
        dst_w,
        off_x,
        off_y,
    };
    match &img.data {
        PixelData::U8(d) => layout.run(d, &mut out),
        PixelData::U16(d) => layout.run(d, &mut out),
    }
    Ok((out, transform))
}

/// The resampling plan of one frame: separable bilinear (horizontal pass per source row, then
/// a vertical blend), writing normalised NCHW values.
struct Resample {
    src_w: usize,
    channels: usize,
    xs: Vec<(usize, usize, f32)>,
    ys: Vec<(usize, usize, f32)>,
    src_channel: [usize; 3],
    /// Per model channel, including the 16-bit → 0..255 factor.
    gain: [f32; 3],
    bias: [f32; 3],
    plane: usize,
    dst_w: usize,
    off_x: usize,
    off_y: usize,
}

impl Resample {
    /// Horizontally interpolate source row `y` into `row` (3 model channels per output pixel).
    fn h_row<T: Copy + Into<f32>>(&self, src: &[T], y: usize, row: &mut [f32]) {
        let base = y * self.src_w * self.channels;
        let ch = self.channels;
        for (dx, &(x0, x1, wx)) in self.xs.iter().enumerate() {
            let (a, b) = (base + x0 * ch, base + x1 * ch);
            for c in 0..3 {
                let sc = self.src_channel[c];
                let p0: f32 = src[a + sc].into();
                let p1: f32 = src[b + sc].into();
                row[dx * 3 + c] = p0 + (p1 - p0) * wx;
            }
        }
    }

    fn run<T: Copy + Into<f32>>(&self, src: &[T], out: &mut [f32]) {
        let n = self.xs.len() * 3;
        let (mut top, mut bottom) = (vec![0f32; n], vec![0f32; n]);
        let mut cached: Option<(usize, usize)> = None;
        for (dy, &(y0, y1, wy)) in self.ys.iter().enumerate() {
            if cached != Some((y0, y1)) {
                if cached.map(|c| c.1) == Some(y0) {
                    std::mem::swap(&mut top, &mut bottom);
                } else {
                    self.h_row(src, y0, &mut top);
                }
                self.h_row(src, y1, &mut bottom);
                cached = Some((y0, y1));
            }
            let out_row = (dy + self.off_y) * self.dst_w + self.off_x;
            for c in 0..3 {
                let dst = &mut out[c * self.plane + out_row..][..self.xs.len()];
                let (g, b) = (self.gain[c], self.bias[c]);
                for (dx, o) in dst.iter_mut().enumerate() {
                    let t = top[dx * 3 + c];
                    let v = t + (bottom[dx * 3 + c] - t) * wy;
                    *o = g * v + b;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(w: usize, h: usize, resize: ResizeMode, anchor: LetterboxAnchor) -> PreprocessSpec {
        PreprocessSpec {
            width: w,
            height: h,
            resize,
            anchor,
            pad_value: 114.0,
            channel_order: ChannelOrder::Rgb,
            scale: 1.0,
            mean: [0.0; 3],
            std: [1.0; 3],
        }
    }

    fn at(buf: &[f32], w: usize, h: usize, c: usize, x: usize, y: usize) -> f32 {
        buf[c * w * h + y * w + x]
    }

    #[test]
    fn identity_size_copies_pixels_in_channel_order() {
        let data: Vec<u8> = (0..4 * 3 * 3).map(|i| i as u8).collect();
        let img = Image::from_u8(4, 3, 3, data.clone()).unwrap();
        let mut s = spec(4, 3, ResizeMode::Stretch, LetterboxAnchor::TopLeft);
        let (rgb, t) = preprocess(&img, &s).unwrap();
        assert_eq!(t.scale_x, 1.0);
        for y in 0..3 {
            for x in 0..4 {
                for c in 0..3 {
                    assert_eq!(at(&rgb, 4, 3, c, x, y), data[(y * 4 + x) * 3 + c] as f32);
                }
            }
        }
        s.channel_order = ChannelOrder::Bgr;
        let (bgr, _) = preprocess(&img, &s).unwrap();
        assert_eq!(at(&bgr, 4, 3, 0, 1, 2), data[(2 * 4 + 1) * 3 + 2] as f32);
        assert_eq!(at(&bgr, 4, 3, 2, 1, 2), data[(2 * 4 + 1) * 3] as f32);
    }

    #[test]
    fn normalisation_applies_scale_mean_std_per_model_channel() {
        let img = Image::from_u8(1, 1, 3, vec![51, 102, 204]).unwrap();
        let mut s = spec(1, 1, ResizeMode::Stretch, LetterboxAnchor::TopLeft);
        s.scale = 1.0 / 255.0;
        s.mean = [0.1, 0.2, 0.3];
        s.std = [0.5, 0.25, 2.0];
        let (out, _) = preprocess(&img, &s).unwrap();
        let expect = [(0.2 - 0.1) / 0.5, (0.4 - 0.2) / 0.25, (0.8 - 0.3) / 2.0];
        for c in 0..3 {
            assert!((out[c] - expect[c]).abs() < 1e-6, "{c}: {}", out[c]);
        }
    }

    #[test]
    fn grey_is_three_equal_channels_and_16_bit_is_scaled() {
        let grey8 = Image::from_u8(2, 2, 1, vec![0, 85, 170, 255]).unwrap();
        let grey16 = Image::from_u16(2, 2, 1, vec![0, 85 * 257, 170 * 257, 65535]).unwrap();
        let s = spec(2, 2, ResizeMode::Stretch, LetterboxAnchor::TopLeft);
        let (a, _) = preprocess(&grey8, &s).unwrap();
        let (b, _) = preprocess(&grey16, &s).unwrap();
        for i in 0..4 {
            assert_eq!(a[i], a[4 + i]);
            assert_eq!(a[i], a[8 + i]);
            assert!((a[i] - b[i]).abs() < 1e-3, "{} vs {}", a[i], b[i]);
        }
        assert_eq!(a[3], 255.0);
    }

    #[test]
    fn letterbox_top_left_pads_and_maps_boxes_back() {
        // 8x4 image into 4x4: r = 0.5, content 4x2 at the top, rows 2..4 padded.
        let img = Image::from_u8(8, 4, 3, vec![10; 8 * 4 * 3]).unwrap();
        let s = spec(4, 4, ResizeMode::Letterbox, LetterboxAnchor::TopLeft);
        let (out, t) = preprocess(&img, &s).unwrap();
        for x in 0..4 {
            assert_eq!(at(&out, 4, 4, 1, x, 1), 10.0);
            assert_eq!(at(&out, 4, 4, 1, x, 2), 114.0);
        }
        assert_eq!(t.scale_x, 0.5);
        assert_eq!(t.offset_y, 0.0);
        assert_eq!(
            t.box_to_image([1.0, 0.5, 2.0, 1.5], 8, 4),
            [2.0, 1.0, 4.0, 3.0]
        );
        // Boxes reaching into the padding are clipped to the image.
        assert_eq!(
            t.box_to_image([-1.0, 0.0, 9.0, 4.0], 8, 4),
            [0.0, 0.0, 8.0, 4.0]
        );
    }

    #[test]
    fn letterbox_centre_offsets_content() {
        let img = Image::from_u8(2, 8, 1, vec![7; 16]).unwrap();
        let s = spec(4, 4, ResizeMode::Letterbox, LetterboxAnchor::Centre);
        let (out, t) = preprocess(&img, &s).unwrap();
        assert_eq!((t.offset_x, t.offset_y), (1.0, 0.0));
        assert_eq!(at(&out, 4, 4, 0, 0, 0), 114.0);
        assert_eq!(at(&out, 4, 4, 0, 1, 0), 7.0);
        assert_eq!(at(&out, 4, 4, 0, 3, 3), 114.0);
        // Round trip of a point through the transform.
        let b = t.box_to_image([1.0 + 0.5 * 1.0, 0.5, 2.0, 4.0], 2, 8);
        assert_eq!(b, [1.0, 1.0, 2.0, 8.0]);
    }

    #[test]
    fn bilinear_downscale_of_a_ramp_is_linear() {
        // A horizontal ramp v = 10·x resized 8 → 4 samples the pixel-centre positions 2x+0.5.
        let data: Vec<u8> = (0..2).flat_map(|_| (0..8).map(|x| 10 * x as u8)).collect();
        let img = Image::from_u8(8, 2, 1, data).unwrap();
        let s = spec(4, 1, ResizeMode::Stretch, LetterboxAnchor::TopLeft);
        let (out, _) = preprocess(&img, &s).unwrap();
        for (x, v) in out.iter().take(4).enumerate() {
            assert!((v - 10.0 * (2.0 * x as f32 + 0.5)).abs() < 1e-4, "{x}: {v}");
        }
    }
}

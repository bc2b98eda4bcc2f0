//! Image codecs: frames (PNG, TIFF, JPEG; 8/16-bit; grey/RGB), PFM float maps, atomic writes.
//!
//! Frames keep their bit depth end to end: a 16-bit PNG stays 16-bit in memory and on output.

use std::io::Write;
use std::path::{Path, PathBuf};

use thiserror::Error;

/// Errors of this module; each names the file it concerns.
#[derive(Debug, Error)]
pub enum ImageIoError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: cannot decode image: {source}")]
    Decode {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("{path}: cannot encode image: {source}")]
    Encode {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("{path}: unsupported image: {what}")]
    Unsupported { path: PathBuf, what: String },
    #[error("{path}: bad PFM: {reason}")]
    Pfm { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
}

/// `(v.clamp(0, 1) · max).round()` for a sample `v` (NaN gives 0), computed without
/// `f32::round`, which is a library call on this target's baseline x86-64 (no SSE4.1): a
/// non-negative f32 plus ½ is exact in f64, and the cast truncates. Bit-identical results; one
/// call per sample of every encoded product.
#[inline]
pub fn quantise(v: f32, max: f32) -> u32 {
    round_non_negative(v.clamp(0.0, 1.0) * max)
}

/// `v.round()` for finite `v ≥ 0` (and 0 for NaN or negatives), without the library call: see
/// [`quantise`].
#[inline]
pub fn round_non_negative(v: f32) -> u32 {
    (f64::from(v) + 0.5) as u32
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ImageIoError + '_ {
    move |source| ImageIoError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Pixel storage at the frame's own bit depth.
#[derive(Debug, Clone, PartialEq)]
pub enum PixelData {
    U8(Vec<u8>),
    U16(Vec<u16>),
}

/// An interleaved grey (1 channel) or RGB (3 channels) image, rows top to bottom.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: PixelData,
}

impl Image {
    /// A new 8-bit image; `data.len()` must be `width·height·channels`.
    pub fn from_u8(width: usize, height: usize, channels: usize, data: Vec<u8>) -> Option<Self> {
        (data.len() == width * height * channels && matches!(channels, 1 | 3)).then_some(Self {
            width,
            height,
            channels,
            data: PixelData::U8(data),
        })
    }

    /// A new 16-bit image; `data.len()` must be `width·height·channels`.
    pub fn from_u16(width: usize, height: usize, channels: usize, data: Vec<u16>) -> Option<Self> {
        (data.len() == width * height * channels && matches!(channels, 1 | 3)).then_some(Self {
            width,
            height,
            channels,
            data: PixelData::U16(data),
        })
    }

    /// Quantise normalised [0, 1] samples (interleaved) to `bit_depth` (8 or 16) bits.
    pub fn from_f32(
        width: usize,
        height: usize,
        channels: usize,
        samples: &[f32],
        bit_depth: u8,
    ) -> Option<Self> {
        if samples.len() != width * height * channels {
            return None;
        }
        if bit_depth == 16 {
            let data = samples
                .iter()
                .map(|&v| quantise(v, 65535.0) as u16)
                .collect();
            Self::from_u16(width, height, channels, data)
        } else {
            let data = samples.iter().map(|&v| quantise(v, 255.0) as u8).collect();
            Self::from_u8(width, height, channels, data)
        }
    }

    pub fn bit_depth(&self) -> u8 {
        match self.data {
            PixelData::U8(_) => 8,
            PixelData::U16(_) => 16,
        }
    }

    /// Number of pixels (not samples).
    pub fn pixel_count(&self) -> usize {
        self.width * self.height
    }

    /// Sample `i` of the interleaved buffer, normalised to [0, 1].
    #[inline]
    pub fn sample(&self, i: usize) -> f32 {
        match &self.data {
            PixelData::U8(d) => d[i] as f32 * (1.0 / 255.0),
            PixelData::U16(d) => d[i] as f32 * (1.0 / 65535.0),
        }
    }

    /// All samples normalised to [0, 1], interleaved.
    pub fn to_f32(&self) -> Vec<f32> {
        match &self.data {
            PixelData::U8(d) => d.iter().map(|&v| v as f32 * (1.0 / 255.0)).collect(),
            PixelData::U16(d) => d.iter().map(|&v| v as f32 * (1.0 / 65535.0)).collect(),
        }
    }

    /// Luma in [0, 1] ([`LUMA_WEIGHTS`] for RGB; grey passes through).
    pub fn to_luma_f32(&self) -> Vec<f32> {
        if self.channels == 1 {
            return self.to_f32();
        }
        (0..self.pixel_count())
            .map(|p| {
                LUMA_WEIGHTS[0] * self.sample(3 * p)
                    + LUMA_WEIGHTS[1] * self.sample(3 * p + 1)
                    + LUMA_WEIGHTS[2] * self.sample(3 * p + 2)
            })
            .collect()
    }
}

/// Rec. 709 luma weights of R, G and B.
pub const LUMA_WEIGHTS: [f32; 3] = [0.2126, 0.7152, 0.0722];

/// Decode a frame from PNG, TIFF or JPEG into grey or RGB at 8 or 16 bits (alpha is dropped).
pub fn read_image(path: &Path) -> Result<Image, ImageIoError> {
    let reader = image::ImageReader::open(path)
        .map_err(io_err(path))?
        .with_guessed_format()
        .map_err(io_err(path))?;
    let decoded = reader.decode().map_err(|source| ImageIoError::Decode {
        path: path.to_path_buf(),
        source,
    })?;
    from_dynamic(decoded).map_err(|what| ImageIoError::Unsupported {
        path: path.to_path_buf(),
        what,
    })
}

/// Decode a frame held in memory (format guessed from its magic bytes).
pub fn decode_image(bytes: &[u8], name: &Path) -> Result<Image, ImageIoError> {
    let decoded = image::load_from_memory(bytes).map_err(|source| ImageIoError::Decode {
        path: name.to_path_buf(),
        source,
    })?;
    from_dynamic(decoded).map_err(|what| ImageIoError::Unsupported {
        path: name.to_path_buf(),
        what,
    })
}

fn from_dynamic(img: image::DynamicImage) -> Result<Image, String> {
    use image::DynamicImage as D;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let out = match img {
        D::ImageLuma8(b) => Image::from_u8(w, h, 1, b.into_raw()),
        D::ImageLumaA8(_) => Image::from_u8(w, h, 1, img.into_luma8().into_raw()),
        D::ImageRgb8(b) => Image::from_u8(w, h, 3, b.into_raw()),
        D::ImageRgba8(_) => Image::from_u8(w, h, 3, img.into_rgb8().into_raw()),
        D::ImageLuma16(b) => Image::from_u16(w, h, 1, b.into_raw()),
        D::ImageLumaA16(_) => Image::from_u16(w, h, 1, img.into_luma16().into_raw()),
        D::ImageRgb16(b) => Image::from_u16(w, h, 3, b.into_raw()),
        D::ImageRgba16(_) => Image::from_u16(w, h, 3, img.into_rgb16().into_raw()),
        other => return Err(format!("pixel type {:?}", other.color())),
    };
    out.ok_or_else(|| "inconsistent buffer size".to_string())
}

/// Encode as PNG (8- or 16-bit, grey or RGB) into memory.
pub fn encode_png(img: &Image) -> Result<Vec<u8>, image::ImageError> {
    use image::codecs::png::PngEncoder;
    use image::{ExtendedColorType, ImageEncoder};
    let mut out = Vec::new();
    let (w, h) = (img.width as u32, img.height as u32);
    let enc = PngEncoder::new(&mut out);
    match (&img.data, img.channels) {
        (PixelData::U8(d), 1) => enc.write_image(d, w, h, ExtendedColorType::L8)?,
        (PixelData::U8(d), _) => enc.write_image(d, w, h, ExtendedColorType::Rgb8)?,
        (PixelData::U16(d), c) => {
            // PNG stores 16-bit samples big-endian; the encoder expects native-endian bytes.
            let bytes: Vec<u8> = d.iter().flat_map(|v| v.to_ne_bytes()).collect();
            let ty = if c == 1 {
                ExtendedColorType::L16
            } else {
                ExtendedColorType::Rgb16
            };
            enc.write_image(&bytes, w, h, ty)?
        }
    }
    Ok(out)
}

/// A smaller 8-bit copy for a screen: each output pixel averages a `k × k` block, with `k`
/// the smallest whole factor that brings the width to at most `max_width` (an integer box
/// filter: no aliasing of fine texture into moiré, no resampling weights to get wrong).
pub fn thumbnail(img: &Image, max_width: usize) -> Image {
    let k = img.width.div_ceil(max_width.max(1)).max(1);
    let (w, h, c) = (
        (img.width / k).max(1),
        (img.height / k).max(1),
        img.channels,
    );
    let mut out = vec![0u8; w * h * c];
    for y in 0..h {
        for x in 0..w {
            for ch in 0..c {
                let mut sum = 0.0f32;
                let mut n = 0u32;
                for yy in (y * k)..((y + 1) * k).min(img.height) {
                    for xx in (x * k)..((x + 1) * k).min(img.width) {
                        sum += img.sample((yy * img.width + xx) * c + ch);
                        n += 1;
                    }
                }
                out[(y * w + x) * c + ch] = (sum / n.max(1) as f32 * 255.0).round() as u8;
            }
        }
    }
    Image {
        width: w,
        height: h,
        channels: c,
        data: PixelData::U8(out),
    }
}

/// Encode an 8-bit image as JPEG (`quality` 1–100) into memory; 16-bit samples are scaled
/// to 8 bits first.
pub fn encode_jpeg(img: &Image, quality: u8) -> Result<Vec<u8>, image::ImageError> {
    use image::codecs::jpeg::JpegEncoder;
    use image::{ExtendedColorType, ImageEncoder};
    let bytes: Vec<u8> = match &img.data {
        PixelData::U8(d) => d.clone(),
        PixelData::U16(d) => d.iter().map(|&v| (v >> 8) as u8).collect(),
    };
    let ty = if img.channels == 1 {
        ExtendedColorType::L8
    } else {
        ExtendedColorType::Rgb8
    };
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut out, quality.clamp(1, 100)).write_image(
        &bytes,
        img.width as u32,
        img.height as u32,
        ty,
    )?;
    Ok(out)
}

/// Write a PNG atomically.
pub fn write_png(path: &Path, img: &Image) -> Result<(), ImageIoError> {
    let bytes = encode_png(img).map_err(|source| ImageIoError::Encode {
        path: path.to_path_buf(),
        source,
    })?;
    write_file_atomic(path, &bytes)
}

/// Write several files atomically, each as [`write_file_atomic`] does, but together: every
/// file written and fsync'd under its temporary name at once (a thread each: the fsyncs wait
/// on the disk, not on the CPU), then renamed, then each directory fsync'd once. A crash
/// leaves each file either old or new, never half. On an error the temporary files are
/// removed; the files renamed before it stay.
pub fn write_files_atomic(files: &[(PathBuf, &[u8])]) -> Result<(), ImageIoError> {
    let written: Result<(), ImageIoError> = match files {
        // One file: no thread to wait for.
        [(path, bytes)] => write_temporary(path, bytes),
        _ => write_temporaries(files),
    };
    let renamed = written.and_then(|()| {
        files
            .iter()
            .try_for_each(|(path, _)| std::fs::rename(temporary(path), path).map_err(io_err(path)))
    });
    if let Err(e) = renamed {
        files.iter().for_each(|(path, _)| remove_temporary(path));
        return Err(e);
    }
    let mut dirs: Vec<&Path> = files.iter().map(|(path, _)| parent_dir(path)).collect();
    dirs.sort();
    dirs.dedup();
    dirs.into_iter().for_each(sync_dir);
    Ok(())
}

/// Write `bytes` to `path` atomically: temporary file in the same directory, fsync, rename,
/// fsync of the directory. A crash leaves either the old file or the new one, never half.
pub fn write_file_atomic(path: &Path, bytes: &[u8]) -> Result<(), ImageIoError> {
    write_files_atomic(&[(path.to_path_buf(), bytes)])
}

/// Every file written and fsync'd under its temporary name, a thread each; every thread
/// joined before an error is returned, so none is left writing.
fn write_temporaries(files: &[(PathBuf, &[u8])]) -> Result<(), ImageIoError> {
    std::thread::scope(|scope| {
        let tasks: Vec<_> = files
            .iter()
            .map(|(path, bytes)| scope.spawn(move || write_temporary(path, bytes)))
            .collect();
        let results: Vec<Result<(), ImageIoError>> = tasks
            .into_iter()
            .zip(files)
            .map(|(task, (path, _))| {
                task.join().unwrap_or_else(|_| {
                    Err(ImageIoError::Invalid {
                        path: path.clone(),
                        reason: "its writer panicked".into(),
                    })
                })
            })
            .collect();
        results.into_iter().collect()
    })
}

/// The directory a path's file is in (`.` for a bare name).
fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// Where `path` is written before it is renamed into place: beside it, hidden, this process's.
fn temporary(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy())
        .unwrap_or_default();
    parent_dir(path).join(format!(".{name}.tmp-{}", std::process::id()))
}

/// `bytes` written and fsync'd under `path`'s temporary name.
fn write_temporary(path: &Path, bytes: &[u8]) -> Result<(), ImageIoError> {
    let written = (|| {
        let mut f = std::fs::File::create(temporary(path))?;
        f.write_all(bytes)?;
        f.sync_all()
    })();
    written.map_err(io_err(path))
}

/// Remove `path`'s temporary file after a failed write (absent is fine; else said once).
fn remove_temporary(path: &Path) {
    let tmp = temporary(path);
    match std::fs::remove_file(&tmp) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            tracing::warn!(error = %e, file = %tmp.display(), "a temporary file is left behind");
        }
        _ => {}
    }
}

/// Fsync a directory, so that the renames in it survive a power cut. Best effort: not every
/// filesystem supports it.
fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        if let Err(e) = d.sync_all() {
            tracing::debug!(error = %e, dir = %dir.display(), "directory fsync not supported");
        }
    }
}

/// A float map: `channels` (1 or 3) interleaved samples per pixel, rows top to bottom.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatMap {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<f32>,
}

/// Byte order of PFM samples (the sign of the scale line says which).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endian {
    Little,
    Big,
}

/// Decode PFM (`Pf` grey or `PF` RGB, either endianness); rows are flipped to top-to-bottom.
pub fn decode_pfm(bytes: &[u8]) -> Result<FloatMap, String> {
    let mut pos = 0usize;
    let mut token = || -> Result<&str, String> {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos {
            return Err("truncated header".into());
        }
        std::str::from_utf8(&bytes[start..pos]).map_err(|_| "header is not ASCII".to_string())
    };
    let channels = match token()? {
        "Pf" => 1,
        "PF" => 3,
        other => return Err(format!("magic is {other:?}, expected \"Pf\" or \"PF\"")),
    };
    let width: usize = token()?.parse().map_err(|_| "bad width".to_string())?;
    let height: usize = token()?.parse().map_err(|_| "bad height".to_string())?;
    let scale: f64 = token()?.parse().map_err(|_| "bad scale".to_string())?;
    if width == 0 || height == 0 {
        return Err(format!("empty image {width}x{height}"));
    }
    if scale == 0.0 || !scale.is_finite() {
        return Err(format!("scale {scale} must be non-zero"));
    }
    // Exactly one whitespace byte separates the header from the samples.
    pos += 1;
    let endian = if scale < 0.0 {
        Endian::Little
    } else {
        Endian::Big
    };
    let n = width
        .checked_mul(height)
        .and_then(|p| p.checked_mul(channels))
        .ok_or("image too large")?;
    let need = n.checked_mul(4).ok_or("image too large")?;
    let body = bytes.get(pos..).unwrap_or_default();
    if body.len() < need {
        return Err(format!(
            "{} bytes of samples, expected {need} for {width}x{height}x{channels}",
            body.len()
        ));
    }
    let mut data = vec![0f32; n];
    let row = width * channels;
    for (r, chunk) in body[..need].chunks_exact(row * 4).enumerate() {
        let dst_row = height - 1 - r;
        for (i, b) in chunk.chunks_exact(4).enumerate() {
            let b = [b[0], b[1], b[2], b[3]];
            data[dst_row * row + i] = match endian {
                Endian::Little => f32::from_le_bytes(b),
                Endian::Big => f32::from_be_bytes(b),
            };
        }
    }
    Ok(FloatMap {
        width,
        height,
        channels,
        data,
    })
}

/// Encode PFM with rows bottom-to-top, in the given byte order.
pub fn encode_pfm(map: &FloatMap, endian: Endian) -> Vec<u8> {
    let magic = if map.channels == 3 { "PF" } else { "Pf" };
    let scale = match endian {
        Endian::Little => "-1.0",
        Endian::Big => "1.0",
    };
    let mut out = format!("{magic}\n{} {}\n{scale}\n", map.width, map.height).into_bytes();
    let row = map.width * map.channels;
    out.reserve(map.data.len() * 4);
    for r in (0..map.height).rev() {
        for &v in &map.data[r * row..(r + 1) * row] {
            out.extend_from_slice(&match endian {
                Endian::Little => v.to_le_bytes(),
                Endian::Big => v.to_be_bytes(),
            });
        }
    }
    out
}

pub fn read_pfm(path: &Path) -> Result<FloatMap, ImageIoError> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    decode_pfm(&bytes).map_err(|reason| ImageIoError::Pfm {
        path: path.to_path_buf(),
        reason,
    })
}

/// Write a little-endian PFM atomically.
pub fn write_pfm(path: &Path, map: &FloatMap) -> Result<(), ImageIoError> {
    write_file_atomic(path, &encode_pfm(map, Endian::Little))
}

/// Read a depth map in metres: float32 PFM (NaN/inf = invalid), or a 16-bit PNG in millimetres
/// (0 = invalid → NaN). Returns a single-channel map.
pub fn read_depth_m(path: &Path) -> Result<FloatMap, ImageIoError> {
    let is_pfm = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("pfm"));
    if is_pfm {
        let map = read_pfm(path)?;
        if map.channels != 1 {
            return Err(ImageIoError::Invalid {
                path: path.to_path_buf(),
                reason: "depth PFM must have one channel (Pf)".into(),
            });
        }
        return Ok(map);
    }
    let img = read_image(path)?;
    match (&img.data, img.channels) {
        (PixelData::U16(d), 1) => Ok(FloatMap {
            width: img.width,
            height: img.height,
            channels: 1,
            data: d
                .iter()
                .map(|&mm| {
                    if mm == 0 {
                        f32::NAN
                    } else {
                        mm as f32 / 1000.0
                    }
                })
                .collect(),
        }),
        _ => Err(ImageIoError::Invalid {
            path: path.to_path_buf(),
            reason: "depth PNG must be 16-bit grey in millimetres".into(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantising_rounds_as_f32_round_does() {
        // Halves, the f32 just below ½ (where adding ½ in f32 would round up), the ends.
        let below_half = f32::from_bits(0.5f32.to_bits() - 1);
        let edge = [
            0.0,
            below_half,
            0.5,
            1.5,
            2.5,
            254.5,
            65534.5,
            1e-9,
            0.999_999_9,
        ];
        let mut v: Vec<f32> = edge.to_vec();
        v.extend((0..100_000).map(|i| i as f32 * 0.000_123_7));
        for &x in &v {
            assert_eq!(round_non_negative(x), x.round() as u32, "{x}");
            for max in [255.0, 65535.0] {
                let u = x / 300.0;
                assert_eq!(
                    quantise(u, max),
                    (u.clamp(0.0, 1.0) * max).round() as u32,
                    "{u}"
                );
            }
        }
        // Negatives and NaN give 0, as the saturating cast of their rounding does.
        for x in [-0.4f32, -0.5, -3.0, f32::NAN] {
            assert_eq!(round_non_negative(x), x.round() as u32, "{x}");
            assert_eq!(quantise(x, 255.0), 0);
        }
        assert_eq!(quantise(7.0, 255.0), 255);
    }

    #[test]
    fn a_thumbnail_averages_whole_blocks_and_fits_the_width() {
        // 6×4 grey, varying along x: factor 2 (6 > 4), so 3×2 out, each the mean of a 2×2
        // block.
        let row = [0u8, 20, 100, 120, 200, 220];
        let data: Vec<u8> = (0..24).map(|i| row[i % 6]).collect();
        let img = Image::from_u8(6, 4, 1, data).unwrap();
        let t = thumbnail(&img, 4);
        assert_eq!((t.width, t.height, t.channels), (3, 2, 1));
        let PixelData::U8(d) = &t.data else {
            panic!("thumbnail is 8-bit")
        };
        assert_eq!(d, &vec![10, 110, 210, 10, 110, 210]);
        // Already small enough: same size, 8-bit.
        let same = thumbnail(&img, 100);
        assert_eq!((same.width, same.height), (6, 4));
        // A JPEG of it decodes to the same size.
        let jpeg = encode_jpeg(&t, 90).unwrap();
        let back = decode_image(&jpeg, Path::new("t.jpg")).unwrap();
        assert_eq!((back.width, back.height), (3, 2));
    }

    fn sample_map(channels: usize) -> FloatMap {
        let (width, height) = (5, 3);
        let data = (0..width * height * channels)
            .map(|i| i as f32 * 0.5 - 3.0)
            .collect();
        FloatMap {
            width,
            height,
            channels,
            data,
        }
    }

    #[test]
    fn pfm_round_trip_both_endians_and_channels() {
        for channels in [1, 3] {
            for endian in [Endian::Little, Endian::Big] {
                let map = sample_map(channels);
                let bytes = encode_pfm(&map, endian);
                assert_eq!(decode_pfm(&bytes).unwrap(), map);
            }
        }
    }

    #[test]
    fn pfm_rows_are_stored_bottom_to_top() {
        let map = FloatMap {
            width: 1,
            height: 2,
            channels: 1,
            data: vec![1.0, 2.0],
        };
        let bytes = encode_pfm(&map, Endian::Little);
        let body = &bytes[bytes.len() - 8..];
        assert_eq!(f32::from_le_bytes(body[0..4].try_into().unwrap()), 2.0);
        assert_eq!(f32::from_le_bytes(body[4..8].try_into().unwrap()), 1.0);
        // Hand-written big-endian file: first stored row is the bottom one.
        let mut be = b"Pf\n1 2\n1.0\n".to_vec();
        be.extend_from_slice(&7f32.to_be_bytes());
        be.extend_from_slice(&9f32.to_be_bytes());
        assert_eq!(decode_pfm(&be).unwrap().data, vec![9.0, 7.0]);
    }

    #[test]
    fn pfm_rejects_garbage_without_panicking() {
        for bad in [
            &b""[..],
            b"P6\n1 1\n255\n",
            b"Pf\n",
            b"Pf\n2 2\n-1.0\n\x00\x00",
            b"Pf\n-1 2\n-1\n",
            b"Pf\n99999999999 99999999999\n-1\n",
            b"Pf\n1 1\n0\n\x00\x00\x00\x00",
        ] {
            assert!(decode_pfm(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn png_round_trip_keeps_16_bits() {
        let dir = tempfile::tempdir().unwrap();
        for (channels, depth) in [(1, 8), (3, 8), (1, 16), (3, 16)] {
            let n = 4 * 3 * channels;
            let img = if depth == 16 {
                Image::from_u16(4, 3, channels, (0..n).map(|i| (i * 4099) as u16).collect())
            } else {
                Image::from_u8(4, 3, channels, (0..n).map(|i| (i * 7) as u8).collect())
            }
            .unwrap();
            let path = dir.path().join(format!("im_{channels}_{depth}.png"));
            write_png(&path, &img).unwrap();
            assert_eq!(read_image(&path).unwrap(), img);
        }
    }

    #[test]
    fn tiff_16_bit_and_jpeg_frames_decode() {
        let dir = tempfile::tempdir().unwrap();
        let data: Vec<u16> = (0..6 * 4).map(|i| (i * 2731) as u16).collect();
        let tiff = dir.path().join("f.tiff");
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(6, 4, data.clone())
            .unwrap()
            .save(&tiff)
            .unwrap();
        assert_eq!(
            read_image(&tiff).unwrap(),
            Image::from_u16(6, 4, 1, data).unwrap()
        );
        let jpeg = dir.path().join("f.jpg");
        image::RgbImage::from_pixel(16, 8, image::Rgb([200, 100, 50]))
            .save(&jpeg)
            .unwrap();
        let img = read_image(&jpeg).unwrap();
        assert_eq!(
            (img.width, img.height, img.channels, img.bit_depth()),
            (16, 8, 3, 8)
        );
        assert!((img.sample(0) - 200.0 / 255.0).abs() < 0.02);
    }

    #[test]
    fn depth_png_in_millimetres() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.png");
        write_png(&path, &Image::from_u16(2, 1, 1, vec![0, 1500]).unwrap()).unwrap();
        let d = read_depth_m(&path).unwrap();
        assert!(d.data[0].is_nan());
        assert!((d.data[1] - 1.5).abs() < 1e-6);
    }

    #[test]
    fn files_written_together_replace_old_ones_and_leave_no_temporaries() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("targets").join("0");
        std::fs::create_dir_all(&sub).unwrap();
        let (a, b) = (dir.path().join("a.bin"), sub.join("cloud.ply"));
        std::fs::write(&a, b"old").unwrap();
        let big: Vec<u8> = (0..200_000u32).map(|i| (i % 251) as u8).collect();
        write_files_atomic(&[(a.clone(), b"new".as_slice()), (b.clone(), &big)]).unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), b"new");
        assert_eq!(std::fs::read(&b).unwrap(), big);
        let hidden = |d: &Path| {
            std::fs::read_dir(d)
                .unwrap()
                .filter(|e| {
                    e.as_ref()
                        .unwrap()
                        .file_name()
                        .to_string_lossy()
                        .starts_with('.')
                })
                .count()
        };
        assert_eq!(hidden(dir.path()) + hidden(&sub), 0);
        // A file whose directory is missing: an error naming it, the other file untouched
        // (nothing is renamed before every file is written), no temporary left.
        let missing = dir.path().join("nowhere").join("x.bin");
        let err = write_files_atomic(&[(a.clone(), b"newer".as_slice()), (missing, b"x")])
            .unwrap_err()
            .to_string();
        assert!(err.contains("nowhere"), "{err}");
        assert_eq!(std::fs::read(&a).unwrap(), b"new");
        assert_eq!(hidden(dir.path()), 0);
    }

    #[test]
    fn corrupt_image_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("broken.png");
        std::fs::write(&path, b"\x89PNG\r\n\x1a\nthis is not a png").unwrap();
        let err = read_image(&path).unwrap_err().to_string();
        assert!(err.contains("broken.png"), "{err}");
    }
}

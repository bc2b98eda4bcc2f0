//! Camera pixel formats and their conversion to [`Image`] (pure: bytes in, image out).
//!
//! GenICam layouts: Mono16 is little-endian, RGB8 interleaved, Bayer 8-bit is one sample per
//! pixel in a 2×2 colour-filter pattern, demosaiced here by bilinear interpolation.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::imageio::Image;

/// The pixel formats focusd acquires.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum PixelFormat {
    Mono8,
    Mono16,
    #[serde(rename = "RGB8")]
    Rgb8,
    #[serde(rename = "BayerRG8")]
    BayerRg8,
    #[serde(rename = "BayerGR8")]
    BayerGr8,
    #[serde(rename = "BayerGB8")]
    BayerGb8,
    #[serde(rename = "BayerBG8")]
    BayerBg8,
}

impl PixelFormat {
    pub const ALL: [PixelFormat; 7] = [
        Self::Mono8,
        Self::Mono16,
        Self::Rgb8,
        Self::BayerRg8,
        Self::BayerGr8,
        Self::BayerGb8,
        Self::BayerBg8,
    ];

    /// The GenICam (SFNC) name, e.g. `BayerRG8`.
    pub fn genicam_name(self) -> &'static str {
        match self {
            Self::Mono8 => "Mono8",
            Self::Mono16 => "Mono16",
            Self::Rgb8 => "RGB8",
            Self::BayerRg8 => "BayerRG8",
            Self::BayerGr8 => "BayerGR8",
            Self::BayerGb8 => "BayerGB8",
            Self::BayerBg8 => "BayerBG8",
        }
    }

    /// The PFNC code (as on the wire and in Aravis).
    pub fn pfnc(self) -> u32 {
        match self {
            Self::Mono8 => 0x0108_0001,
            Self::Mono16 => 0x0110_0007,
            Self::Rgb8 => 0x0218_0014,
            Self::BayerGr8 => 0x0108_0008,
            Self::BayerRg8 => 0x0108_0009,
            Self::BayerGb8 => 0x0108_000a,
            Self::BayerBg8 => 0x0108_000b,
        }
    }

    pub fn from_pfnc(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.pfnc() == code)
    }

    /// Bytes per pixel on the wire.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            Self::Mono16 => 2,
            Self::Rgb8 => 3,
            _ => 1,
        }
    }

    /// Channels of the decoded image (Bayer is demosaiced to RGB).
    pub fn channels(self) -> usize {
        match self {
            Self::Mono8 | Self::Mono16 => 1,
            _ => 3,
        }
    }

    /// The colour (0 R, 1 G, 2 B) at (even row, even col), (even, odd), (odd, even), (odd, odd).
    fn cfa(self) -> Option<[usize; 4]> {
        match self {
            Self::BayerRg8 => Some([0, 1, 1, 2]),
            Self::BayerGr8 => Some([1, 0, 2, 1]),
            Self::BayerGb8 => Some([1, 2, 0, 1]),
            Self::BayerBg8 => Some([2, 1, 1, 0]),
            _ => None,
        }
    }
}

impl fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.genicam_name())
    }
}

impl FromStr for PixelFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|f| f.genicam_name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                let names: Vec<_> = Self::ALL.iter().map(|f| f.genicam_name()).collect();
                format!(
                    "unknown pixel format {s:?}: use one of {}",
                    names.join(", ")
                )
            })
    }
}

#[derive(Debug, Error, PartialEq, Eq)]
pub enum DecodeError {
    #[error("{format} {width}x{height}: {got} bytes, expected {expected}")]
    Short {
        format: PixelFormat,
        width: usize,
        height: usize,
        got: usize,
        expected: usize,
    },
    #[error("empty image {width}x{height}")]
    Empty { width: usize, height: usize },
}

/// Decode one frame's bytes (`width·height·bytes_per_pixel`, extra bytes ignored).
pub fn decode(
    bytes: &[u8],
    width: usize,
    height: usize,
    format: PixelFormat,
) -> Result<Image, DecodeError> {
    if width == 0 || height == 0 {
        return Err(DecodeError::Empty { width, height });
    }
    let expected = width * height * format.bytes_per_pixel();
    let Some(bytes) = bytes.get(..expected) else {
        return Err(DecodeError::Short {
            format,
            width,
            height,
            got: bytes.len(),
            expected,
        });
    };
    let short = || DecodeError::Short {
        format,
        width,
        height,
        got: bytes.len(),
        expected,
    };
    let image = match format {
        PixelFormat::Mono8 => Image::from_u8(width, height, 1, bytes.to_vec()),
        PixelFormat::Rgb8 => Image::from_u8(width, height, 3, bytes.to_vec()),
        PixelFormat::Mono16 => {
            let data = bytes
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]))
                .collect();
            Image::from_u16(width, height, 1, data)
        }
        bayer => {
            let cfa = bayer.cfa().ok_or_else(short)?;
            Image::from_u8(
                width,
                height,
                3,
                demosaic_bilinear(bytes, width, height, cfa),
            )
        }
    };
    image.ok_or_else(short)
}

/// `decode` taking the buffer by value: Mono8 and RGB8 frames are wrapped without a copy.
pub fn decode_vec(
    mut bytes: Vec<u8>,
    width: usize,
    height: usize,
    format: PixelFormat,
) -> Result<Image, DecodeError> {
    if matches!(format, PixelFormat::Mono8 | PixelFormat::Rgb8) {
        let expected = width * height * format.bytes_per_pixel();
        if width > 0 && height > 0 && bytes.len() >= expected {
            bytes.truncate(expected);
            let got = bytes.len();
            return Image::from_u8(width, height, format.channels(), bytes).ok_or(
                DecodeError::Short {
                    format,
                    width,
                    height,
                    got,
                    expected,
                },
            );
        }
    }
    decode(&bytes, width, height, format)
}

/// Bilinear demosaic: each pixel keeps its own colour; a missing colour is the mean of the
/// same-colour pixels in its 3×3 neighbourhood (2 or 4 of them; fewer at the border).
pub fn demosaic_bilinear(raw: &[u8], width: usize, height: usize, cfa: [usize; 4]) -> Vec<u8> {
    let colour = |x: usize, y: usize| cfa[(y & 1) * 2 + (x & 1)];
    let mut out = vec![0u8; width * height * 3];
    for y in 0..height {
        for x in 0..width {
            let own = colour(x, y);
            let mut sum = [0u32; 3];
            let mut count = [0u32; 3];
            for ny in y.saturating_sub(1)..=(y + 1).min(height - 1) {
                for nx in x.saturating_sub(1)..=(x + 1).min(width - 1) {
                    let c = colour(nx, ny);
                    sum[c] += raw[ny * width + nx] as u32;
                    count[c] += 1;
                }
            }
            let o = (y * width + x) * 3;
            for c in 0..3 {
                out[o + c] = if c == own {
                    raw[y * width + x]
                } else {
                    // A 1-pixel-wide image may lack this colour entirely: keep the sample.
                    (sum[c] + count[c] / 2)
                        .checked_div(count[c])
                        .map_or(raw[y * width + x], |v| v as u8)
                };
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imageio::PixelData;

    fn mosaic(
        rgb: impl Fn(usize, usize) -> [u8; 3],
        w: usize,
        h: usize,
        cfa: [usize; 4],
    ) -> Vec<u8> {
        let mut raw = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                raw.push(rgb(x, y)[cfa[(y & 1) * 2 + (x & 1)]]);
            }
        }
        raw
    }

    #[test]
    fn names_and_codes_round_trip() {
        for f in PixelFormat::ALL {
            assert_eq!(PixelFormat::from_pfnc(f.pfnc()), Some(f));
            assert_eq!(f.genicam_name().parse::<PixelFormat>(), Ok(f));
        }
        assert!("Mono12".parse::<PixelFormat>().is_err());
        assert_eq!("bayerrg8".parse::<PixelFormat>(), Ok(PixelFormat::BayerRg8));
    }

    #[test]
    fn codes_match_aravis() {
        assert_eq!(PixelFormat::Mono8.pfnc(), aravis::PixelFormat::MONO_8.raw());
        assert_eq!(
            PixelFormat::Mono16.pfnc(),
            aravis::PixelFormat::MONO_16.raw()
        );
        assert_eq!(
            PixelFormat::Rgb8.pfnc(),
            aravis::PixelFormat::RGB_8_PACKED.raw()
        );
        assert_eq!(
            PixelFormat::BayerRg8.pfnc(),
            aravis::PixelFormat::BAYER_RG_8.raw()
        );
        assert_eq!(
            PixelFormat::BayerGr8.pfnc(),
            aravis::PixelFormat::BAYER_GR_8.raw()
        );
        assert_eq!(
            PixelFormat::BayerGb8.pfnc(),
            aravis::PixelFormat::BAYER_GB_8.raw()
        );
        assert_eq!(
            PixelFormat::BayerBg8.pfnc(),
            aravis::PixelFormat::BAYER_BG_8.raw()
        );
    }

    #[test]
    fn decoding_by_value_matches_decoding_by_reference() {
        let bytes: Vec<u8> = (0..=255u8).cycle().take(6 * 4 * 3 + 5).collect();
        for f in PixelFormat::ALL {
            assert_eq!(
                decode_vec(bytes.clone(), 6, 4, f),
                decode(&bytes, 6, 4, f),
                "{f}"
            );
            assert_eq!(decode_vec(vec![1, 2], 6, 4, f), decode(&[1, 2], 6, 4, f));
        }
    }

    #[test]
    fn mono16_is_little_endian() {
        let img = decode(&[0x34, 0x12, 0xff, 0x00, 9], 2, 1, PixelFormat::Mono16).unwrap();
        assert_eq!(img.data, PixelData::U16(vec![0x1234, 0x00ff]));
        assert_eq!(img.channels, 1);
    }

    #[test]
    fn short_and_empty_buffers_are_errors() {
        // Trailing bytes (padding) are ignored; missing ones are an error.
        assert!(decode(&[0; 5], 2, 2, PixelFormat::Mono8).is_ok());
        assert!(matches!(
            decode(&[0; 11], 2, 2, PixelFormat::Rgb8),
            Err(DecodeError::Short {
                expected: 12,
                got: 11,
                ..
            })
        ));
        assert!(matches!(
            decode(&[], 0, 2, PixelFormat::Mono8),
            Err(DecodeError::Empty { .. })
        ));
    }

    #[test]
    fn demosaic_restores_uniform_colour_for_every_pattern() {
        for f in [
            PixelFormat::BayerRg8,
            PixelFormat::BayerGr8,
            PixelFormat::BayerGb8,
            PixelFormat::BayerBg8,
        ] {
            let cfa = f.cfa().unwrap();
            let raw = mosaic(|_, _| [200, 100, 30], 6, 5, cfa);
            let img = decode(&raw, 6, 5, f).unwrap();
            let PixelData::U8(d) = img.data else {
                panic!("8-bit")
            };
            for p in d.chunks(3) {
                assert_eq!(p, [200, 100, 30], "{f}");
            }
        }
    }

    #[test]
    fn demosaic_is_exact_on_linear_ramps_inside() {
        // Bilinear interpolation reproduces planes: check interior pixels.
        let ramp = |x: usize, y: usize| {
            [
                (10 + 4 * x + 2 * y) as u8,
                (50 + 3 * x + 5 * y) as u8,
                (90 + 2 * x + 6 * y) as u8,
            ]
        };
        let (w, h) = (8, 7);
        let cfa = PixelFormat::BayerGr8.cfa().unwrap();
        let out = demosaic_bilinear(&mosaic(ramp, w, h, cfa), w, h, cfa);
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let o = (y * w + x) * 3;
                assert_eq!(out[o..o + 3], ramp(x, y), "at ({x}, {y})");
            }
        }
    }
}

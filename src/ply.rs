//! Binary little-endian PLY point clouds: `x y z` float32 (metres, camera frame, +z forward),
//! `red green blue` uchar. Opens in Open3D, MeshLab and CloudCompare.

use std::path::Path;

use rayon::prelude::*;
use thiserror::Error;

use crate::imageio::{self, ImageIoError};

/// One coloured point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    pub xyz_m: [f32; 3],
    pub rgb: [u8; 3],
}

#[derive(Debug, Error)]
pub enum PlyError {
    #[error(transparent)]
    Io(#[from] ImageIoError),
    #[error("bad PLY: {0}")]
    Format(String),
}

/// Encode points as binary little-endian PLY.
pub fn encode(points: &[Point]) -> Vec<u8> {
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment focusd point cloud, metres, camera frame\n\
         element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    );
    let mut out = vec![0u8; header.len() + points.len() * RECORD];
    let (head, body) = out.split_at_mut(header.len());
    head.copy_from_slice(header.as_bytes());
    // Fixed-size records: blocks of them are written in parallel (a 6 Mpx cloud is 90 MB).
    const BLOCK: usize = 1 << 14;
    body.par_chunks_mut(BLOCK * RECORD)
        .zip(points.par_chunks(BLOCK))
        .for_each(|(bytes, block)| {
            for (r, p) in bytes.chunks_exact_mut(RECORD).zip(block) {
                for (o, v) in r.chunks_exact_mut(4).zip(p.xyz_m) {
                    o.copy_from_slice(&v.to_le_bytes());
                }
                r[12..].copy_from_slice(&p.rgb);
            }
        });
    out
}

/// Bytes per vertex: three little-endian f32 and three u8.
const RECORD: usize = 15;

/// Decode what [`encode`] writes (this exact vertex layout).
pub fn decode(bytes: &[u8]) -> Result<Vec<Point>, PlyError> {
    let bad = |s: &str| PlyError::Format(s.into());
    let end = b"end_header\n";
    let pos = bytes
        .windows(end.len())
        .position(|w| w == end)
        .ok_or_else(|| bad("no end_header"))?;
    let header = std::str::from_utf8(&bytes[..pos]).map_err(|_| bad("header not UTF-8"))?;
    if !header.starts_with("ply\nformat binary_little_endian 1.0\n") {
        return Err(bad("not binary little-endian PLY"));
    }
    let props: Vec<&str> = header
        .lines()
        .filter(|l| l.starts_with("property"))
        .collect();
    let want = [
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
    ];
    if props != want {
        return Err(bad("unexpected vertex properties"));
    }
    let n: usize = header
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .and_then(|v| v.trim().parse().ok())
        .ok_or_else(|| bad("no vertex count"))?;
    let body = &bytes[pos + end.len()..];
    if body.len() != n.checked_mul(15).ok_or_else(|| bad("count overflow"))? {
        return Err(bad("body length does not match the vertex count"));
    }
    Ok(body
        .chunks_exact(15)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            Point {
                xyz_m: [f(0), f(4), f(8)],
                rgb: [c[12], c[13], c[14]],
            }
        })
        .collect())
}

/// Write a PLY file atomically.
pub fn write(path: &Path, points: &[Point]) -> Result<(), PlyError> {
    Ok(imageio::write_file_atomic(path, &encode(points))?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let pts: Vec<Point> = (0..5)
            .map(|i| Point {
                xyz_m: [i as f32 * 0.5, -(i as f32), 1.0 + i as f32],
                rgb: [i as u8, 255 - i as u8, 7],
            })
            .collect();
        let bytes = encode(&pts);
        assert_eq!(decode(&bytes).unwrap(), pts);
        assert!(decode(&bytes[..bytes.len() - 1]).is_err());
        assert!(decode(b"ply\nformat ascii 1.0\nend_header\n").is_err());
        assert!(decode(&encode(&[])).unwrap().is_empty());
    }

    #[test]
    fn records_follow_the_header_in_order_across_blocks() {
        // More than two parallel blocks, the last one partial.
        let n = 2 * (1 << 14) + 77;
        let pts: Vec<Point> = (0..n)
            .map(|i| Point {
                xyz_m: [i as f32, -0.25 * i as f32, 1e-3 * i as f32],
                rgb: [(i % 251) as u8, (i % 13) as u8, (i / 256 % 256) as u8],
            })
            .collect();
        let bytes = encode(&pts);
        let body = &bytes[bytes.len() - n * RECORD..];
        assert!(bytes[..bytes.len() - body.len()].ends_with(b"end_header\n"));
        for (i, (r, p)) in body.chunks_exact(RECORD).zip(&pts).enumerate() {
            let mut want = Vec::with_capacity(RECORD);
            for v in p.xyz_m {
                want.extend_from_slice(&v.to_le_bytes());
            }
            want.extend_from_slice(&p.rgb);
            assert_eq!(r, &want[..], "record {i}");
        }
        assert_eq!(decode(&bytes).unwrap(), pts);
    }
}

//! Depth × all-in-focus → coloured point cloud by pinhole back-projection (eqs. 14–15).
//!
//! The reference frame is a pinhole image with focal length f = s₀ / pitch (px) and principal
//! point (cx, cy): pixel (x, y) at depth Z (m, along the optical axis) is the camera-frame point
//! X = (x − cx)·Z/f, Y = (y − cy)·Z/f, Z (x right, y down, +z forward; eq. 14 writes the same
//! with the sign flip of an inverted image plane). Its colour is the all-in-focus pixel (eq. 15).

use rayon::prelude::*;

use crate::ply::Point;

/// Camera intrinsics of the reference frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pinhole {
    pub focal_length_px: f64,
    pub principal_point_px: [f64; 2],
}

/// A box [x0, y0, x1, y1) in pixels (e.g. a detected target).
pub type PixelBox = [usize; 4];

/// Back-project every valid pixel with `confidence ≥ min_confidence`, optionally only inside
/// `region`. `allfocus` is interleaved, normalised to [0, 1], with `channels` 1 or 3.
#[allow(clippy::too_many_arguments)]
pub fn point_cloud(
    depth_m: &[f32],
    confidence: &[f32],
    allfocus: &[f32],
    channels: usize,
    width: usize,
    height: usize,
    cam: &Pinhole,
    min_confidence: f32,
    region: Option<PixelBox>,
) -> Vec<Point> {
    let [x0, y0, x1, y1] = region.unwrap_or([0, 0, width, height]);
    let (x1, y1) = (x1.min(width), y1.min(height));
    let f = cam.focal_length_px as f32;
    let [cx, cy] = cam.principal_point_px;
    let (cx, cy) = (cx as f32, cy as f32);
    (y0..y1)
        .into_par_iter()
        .flat_map_iter(|y| {
            (x0..x1).filter_map(move |x| {
                let i = y * width + x;
                let z = depth_m[i];
                if !(z.is_finite() && z > 0.0 && confidence[i] >= min_confidence) {
                    return None;
                }
                let q = |v: f32| crate::imageio::quantise(v, 255.0) as u8;
                let rgb = if channels == 3 {
                    [
                        q(allfocus[3 * i]),
                        q(allfocus[3 * i + 1]),
                        q(allfocus[3 * i + 2]),
                    ]
                } else {
                    let g = q(allfocus[i]);
                    [g, g, g]
                };
                Some(Point {
                    xyz_m: [(x as f32 - cx) * z / f, (y as f32 - cy) * z / f, z],
                    rgb,
                })
            })
        })
        .collect()
}

/// The pixels a box `[x0, y0, x1, y1]` (float pixel edges) covers, clipped to the image;
/// `None` when nothing is left.
pub fn pixel_region(b: [f32; 4], width: usize, height: usize) -> Option<PixelBox> {
    if !b.iter().all(|v| v.is_finite()) {
        return None;
    }
    let clip = |v: f32, hi: usize| (v.max(0.0) as usize).min(hi);
    let (x0, y0) = (clip(b[0].floor(), width), clip(b[1].floor(), height));
    let (x1, y1) = (clip(b[2].ceil(), width), clip(b[3].ceil(), height));
    (x1 > x0 && y1 > y0).then_some([x0, y0, x1, y1])
}

/// Depth statistics of a target's region (valid depths only).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthStats {
    pub median: f32,
    pub min: f32,
    pub max: f32,
    pub valid_px: usize,
}

/// Median, minimum and maximum of the valid depths inside `region`; `None` if there are none.
pub fn depth_stats(depth_m: &[f32], width: usize, region: PixelBox) -> Option<DepthStats> {
    let [x0, y0, x1, y1] = region;
    let mut v: Vec<f32> = (y0..y1)
        .flat_map(|y| depth_m[y * width + x0..y * width + x1].iter().copied())
        .filter(|d| d.is_finite() && *d > 0.0)
        .collect();
    if v.is_empty() {
        return None;
    }
    let (min, max) = v
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &d| {
            (lo.min(d), hi.max(d))
        });
    // The element a sort would put at len / 2, without the sort (a large box holds 10⁵–10⁶
    // depths).
    let mid = v.len() / 2;
    let (_, &mut median, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    Some(DepthStats {
        median,
        min,
        max,
        valid_px: v.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn back_projection_drops_invalid_and_respects_region() {
        let (w, h) = (4, 3);
        let mut depth = vec![2.0f32; w * h];
        depth[0] = f32::NAN;
        let mut conf = vec![1.0f32; w * h];
        conf[1] = 0.1;
        let af = vec![0.5f32; w * h];
        let cam = Pinhole {
            focal_length_px: 100.0,
            principal_point_px: [1.5, 1.0],
        };
        let pts = point_cloud(&depth, &conf, &af, 1, w, h, &cam, 0.5, None);
        assert_eq!(pts.len(), w * h - 2);
        // Pixel (3, 2): X = 1.5·2/100, Y = 1·2/100.
        let p = pts.last().unwrap();
        assert!((p.xyz_m[0] - 0.03).abs() < 1e-6 && (p.xyz_m[1] - 0.02).abs() < 1e-6);
        assert_eq!(p.rgb, [128, 128, 128]);
        // Reprojection gives the pixel back.
        let u = p.xyz_m[0] / p.xyz_m[2] * 100.0 + 1.5;
        assert!((u - 3.0).abs() < 1e-5);
        let boxed = point_cloud(&depth, &conf, &af, 1, w, h, &cam, 0.5, Some([2, 1, 4, 3]));
        assert_eq!(boxed.len(), 4);
    }

    #[test]
    fn pixel_region_covers_the_box_and_clips() {
        assert_eq!(pixel_region([1.2, 0.5, 2.1, 2.0], 4, 3), Some([1, 0, 3, 2]));
        assert_eq!(
            pixel_region([-5.0, -1.0, 10.0, 9.0], 4, 3),
            Some([0, 0, 4, 3])
        );
        assert_eq!(pixel_region([5.0, 0.0, 9.0, 2.0], 4, 3), None);
        assert_eq!(pixel_region([f32::NAN, 0.0, 1.0, 1.0], 4, 3), None);
    }

    #[test]
    fn depth_stats_ignore_invalid_depths() {
        let d = [1.0, f32::NAN, 3.0, 0.0, 2.0, 5.0];
        let s = depth_stats(&d, 3, [0, 0, 3, 2]).unwrap();
        assert_eq!((s.median, s.min, s.max, s.valid_px), (3.0, 1.0, 5.0, 4));
        assert_eq!(depth_stats(&d, 3, [1, 0, 2, 1]), None);
        // Against a sort, on a region of scattered depths with holes and repeats.
        let (w, h) = (37, 23);
        let d: Vec<f32> = (0..w * h)
            .map(|i| match i % 11 {
                0 => f32::NAN,
                5 => -1.0,
                _ => ((i * 7919) % 101) as f32 * 0.01 + 0.5,
            })
            .collect();
        let region = [3, 2, 30, 21];
        let mut v: Vec<f32> = (2..21)
            .flat_map(|y| d[y * w + 3..y * w + 30].iter().copied())
            .filter(|d| d.is_finite() && *d > 0.0)
            .collect();
        v.sort_by(f32::total_cmp);
        let s = depth_stats(&d, w, region).unwrap();
        assert_eq!(
            (s.median, s.min, s.max, s.valid_px),
            (v[v.len() / 2], v[0], v[v.len() - 1], v.len())
        );
    }
}

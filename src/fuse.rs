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
                if !(z.is_finite() && z > 0.0) || !(confidence[i] >= min_confidence) {
                    return None;
                }
                let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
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
}

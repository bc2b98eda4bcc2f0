//! Shift-and-add (light-field) focus stacks: the `lightfield.toml` side file and a builder for
//! HCI 4D light-field scenes.
//!
//! A shift-and-add stack has no focus breathing: frame i is the mean over an A×A grid of views
//! (r, c), centre (m, m), of view_rc(x − (c − m)·d_i, y − (r − m)·d_i), where d_i is the frame's
//! refocus disparity (px per view step). `stack.toml` (schema 1, unchanged) holds the frames
//! with `scale = 1` and a focus distance consistent with d_i; `lightfield.toml` next to it adds
//! what schema 1 has no key for:
//!
//! ```toml
//! views_per_side = 9
//! truth_views = ["views/view_2_2.png", ...]   # optional, row-major, inner grid
//! truth_views_per_side = 5
//! [[frames]]
//! file = "frame_00.png"
//! disparity_px = 2.8
//! ```

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use rustfft::num_complex::Complex32;
use serde::{Deserialize, Serialize};

use crate::imageio::{self, FloatMap, Image};
use crate::stack::{CameraManifest, FrameManifest, Manifest, Stack, TruthManifest, SCHEMA_VERSION};

use super::fft::{omega, Fft2};
use super::ReconstructError;

/// Name of the side file.
pub const LIGHTFIELD_FILE: &str = "lightfield.toml";

/// `lightfield.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightfieldManifest {
    pub views_per_side: usize,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub truth_views: Vec<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth_views_per_side: Option<usize>,
    pub frames: Vec<LightfieldFrame>,
}

/// One frame's refocus disparity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightfieldFrame {
    pub file: PathBuf,
    pub disparity_px: f64,
}

impl LightfieldManifest {
    /// Read `DIR/lightfield.toml` if the stack has one.
    pub fn load_for(stack: &Stack) -> Result<Option<Self>, ReconstructError> {
        Self::load(&stack.dir)
    }

    pub fn load(dir: &Path) -> Result<Option<Self>, ReconstructError> {
        let path = dir.join(LIGHTFIELD_FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => {
                return Err(ReconstructError::LightfieldManifest {
                    path,
                    reason: e.to_string(),
                })
            }
        };
        let m: Self = toml::from_str(&text).map_err(|e| ReconstructError::LightfieldManifest {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        if m.views_per_side == 0 || m.frames.iter().any(|f| !f.disparity_px.is_finite()) {
            return Err(ReconstructError::LightfieldManifest {
                path,
                reason: "views_per_side must be ≥ 1 and every disparity_px finite".into(),
            });
        }
        Ok(Some(m))
    }

    /// The disparity of the frame at `path` (resolved against `dir`).
    pub fn disparity_of(&self, path: &Path, dir: &Path) -> Option<f64> {
        self.frames
            .iter()
            .find(|f| dir.join(&f.file) == path)
            .map(|f| f.disparity_px)
    }
}

/// HCI camera parameters needed to turn disparity into depth (parameters.cfg).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HciCamera {
    pub focal_length_mm: f64,
    pub sensor_size_mm: f64,
    pub baseline_mm: f64,
    pub focus_distance_m: f64,
    pub width_px: usize,
}

impl HciCamera {
    /// Parse the few keys we need from `parameters.cfg`.
    pub fn from_cfg(text: &str) -> Option<Self> {
        let get = |key: &str| -> Option<f64> {
            text.lines()
                .filter_map(|l| l.split_once('='))
                .find(|(k, _)| k.trim() == key)
                .and_then(|(_, v)| v.trim().parse().ok())
        };
        Some(HciCamera {
            focal_length_mm: get("focal_length_mm")?,
            sensor_size_mm: get("sensor_size_mm")?,
            baseline_mm: get("baseline_mm")?,
            focus_distance_m: get("focus_distance_m")?,
            width_px: get("image_resolution_x_px")? as usize,
        })
    }

    /// Depth (m) of disparity `d` (px): Z = 1 / (1000·sensor·d / (baseline·f·W) + 1/focus).
    pub fn depth_m(&self, d: f64) -> f64 {
        1.0 / (1000.0 * self.sensor_size_mm * d
            / (self.baseline_mm * self.focal_length_mm * self.width_px as f64)
            + 1.0 / self.focus_distance_m)
    }
}

/// Shift-and-add refocusing (the HCI focal-stack protocol): for each disparity d, the mean over
/// the `n×n` views (row-major planes, `w×h`) of view_rc(x − (c − m)·d, y − (r − m)·d), with
/// exact sub-pixel shifts by FFT phase (periodic at the border). One plane per view.
pub fn refocus_stack(
    views: &[Vec<f32>],
    n: usize,
    w: usize,
    h: usize,
    disparities: &[f64],
) -> Vec<Vec<f32>> {
    let fft = Fft2::new(w, h);
    let m = (n as f64 - 1.0) / 2.0;
    let mut acc = vec![vec![Complex32::default(); w * h]; disparities.len()];
    let wx: Vec<f32> = (0..w).map(|k| omega(k, w)).collect();
    let wy: Vec<f32> = (0..h).map(|k| omega(k, h)).collect();
    for (vi, view) in views.iter().enumerate() {
        let (r, c) = (vi / n, vi % n);
        let spec = fft.forward_real(view);
        acc.par_iter_mut().zip(disparities).for_each(|(a, &d)| {
            // Shift by s = ((c − m)·d, (r − m)·d): multiply by exp(−i ω·s).
            let (sx, sy) = (((c as f64 - m) * d) as f32, ((r as f64 - m) * d) as f32);
            let px: Vec<Complex32> = wx
                .iter()
                .map(|&o| Complex32::from_polar(1.0, -o * sx))
                .collect();
            for (y, row) in a.chunks_exact_mut(w).enumerate() {
                let py = Complex32::from_polar(1.0, -wy[y] * sy);
                let srow = &spec[y * w..(y + 1) * w];
                for ((o, s), p) in row.iter_mut().zip(srow).zip(&px) {
                    *o += s * (p * py);
                }
            }
        });
    }
    let inv = 1.0 / views.len() as f32;
    acc.into_iter()
        .map(|mut a| {
            fft.inverse(&mut a);
            a.iter().map(|v| v.re * inv).collect()
        })
        .collect()
}

/// What to build from an HCI scene.
#[derive(Debug, Clone, PartialEq)]
pub struct HciStackOptions {
    /// Refocus disparities d0 of the slices (px).
    pub disparities: Vec<f64>,
    /// Crop [x0, y0, width, height] of the 512×512 views; None = whole view.
    pub crop: Option<[usize; 4]>,
    /// Inner views per side written as truth views (for light-field PSNR), 0 = none.
    pub truth_views_per_side: usize,
}

/// `linspace(a, b, n)`.
pub fn linspace(a: f64, b: f64, n: usize) -> Vec<f64> {
    if n < 2 {
        return vec![a; n];
    }
    (0..n)
        .map(|i| a + (b - a) * i as f64 / (n - 1) as f64)
        .collect()
}

/// Build a focusd stack directory from an HCI scene directory (input_CamNNN.png,
/// gt_disp_lowres.pfm, parameters.cfg): shift-and-add slices as 16-bit PNG frames, truth
/// depth (m) and disparity (px) as PFM, the centre view as the all-in-focus truth.
pub fn build_stack(src: &Path, out: &Path, opts: &HciStackOptions) -> Result<(), ReconstructError> {
    let bad = |reason: String| ReconstructError::LightfieldManifest {
        path: src.to_path_buf(),
        reason,
    };
    let cfg = std::fs::read_to_string(src.join("parameters.cfg"))
        .map_err(|e| bad(format!("parameters.cfg: {e}")))?;
    let cam =
        HciCamera::from_cfg(&cfg).ok_or_else(|| bad("parameters.cfg: missing keys".into()))?;
    let n = 9usize;
    let mut views: Vec<Image> = Vec::with_capacity(n * n);
    for i in 0..n * n {
        views.push(imageio::read_image(
            &src.join(format!("input_Cam{i:03}.png")),
        )?);
    }
    let (fw, fh, ch) = (views[0].width, views[0].height, views[0].channels);
    let [cx0, cy0, cw, chh] = opts.crop.unwrap_or([0, 0, fw, fh]);
    if cx0 + cw > fw || cy0 + chh > fh || cw < 8 || chh < 8 {
        return Err(bad(format!(
            "crop {:?} outside the {fw}x{fh} views",
            opts.crop
        )));
    }
    // Work on the crop plus a margin wide enough for the largest shift, so the FFT's wrap-around
    // stays outside the crop.
    let max_d = opts.disparities.iter().fold(0f64, |a, d| a.max(d.abs()));
    let margin = (max_d * (n as f64 - 1.0) / 2.0).ceil() as usize + 4;
    let (ax0, ay0) = (cx0.saturating_sub(margin), cy0.saturating_sub(margin));
    let (ax1, ay1) = ((cx0 + cw + margin).min(fw), (cy0 + chh + margin).min(fh));
    let (aw, ah) = (ax1 - ax0, ay1 - ay0);
    let plane = |img: &Image, c: usize| -> Vec<f32> {
        let mut p = Vec::with_capacity(aw * ah);
        for y in ay0..ay1 {
            for x in ax0..ax1 {
                p.push(img.sample((y * fw + x) * ch + c));
            }
        }
        p
    };
    let mut slices = vec![vec![0f32; cw * chh * ch]; opts.disparities.len()];
    for c in 0..ch {
        let planes: Vec<Vec<f32>> = views.iter().map(|v| plane(v, c)).collect();
        let st = refocus_stack(&planes, n, aw, ah, &opts.disparities);
        for (slice, s) in slices.iter_mut().zip(&st) {
            for y in 0..chh {
                for x in 0..cw {
                    let sv = s[(y + cy0 - ay0) * aw + x + cx0 - ax0];
                    slice[(y * cw + x) * ch + c] = sv;
                }
            }
        }
    }
    std::fs::create_dir_all(out).map_err(|e| bad(format!("{}: {e}", out.display())))?;
    let crop_img = |img: &Image| -> Image {
        let mut d = Vec::with_capacity(cw * chh * ch);
        for y in cy0..cy0 + chh {
            for x in cx0..cx0 + cw {
                for c in 0..ch {
                    d.push(img.sample((y * fw + x) * ch + c));
                }
            }
        }
        Image::from_f32(cw, chh, ch, &d, img.bit_depth()).unwrap_or_else(|| img.clone())
    };
    let mut frames = Vec::new();
    let mut lf_frames = Vec::new();
    for (i, (s, &d)) in slices.iter().zip(&opts.disparities).enumerate() {
        let file = PathBuf::from(format!("frame_{i:02}.png"));
        let img =
            Image::from_f32(cw, chh, ch, s, 16).ok_or_else(|| bad("slice buffer size".into()))?;
        imageio::write_png(&out.join(&file), &img)?;
        frames.push(FrameManifest {
            file: file.clone(),
            focus_distance_m: Some(cam.depth_m(d)),
            focus_index: None,
            scale: Some(1.0),
            lens_position_steps: None,
            exposure_us: None,
            gain_db: None,
        });
        lf_frames.push(LightfieldFrame {
            file,
            disparity_px: d,
        });
    }
    // Truth.
    let centre = (n * n) / 2;
    imageio::write_png(&out.join("truth_allfocus.png"), &crop_img(&views[centre]))?;
    let gt = imageio::read_pfm(&src.join("gt_disp_lowres.pfm"))?;
    if (gt.width, gt.height) != (fw, fh) {
        return Err(bad("gt_disp_lowres.pfm size differs from the views".into()));
    }
    let mut disp = Vec::with_capacity(cw * chh);
    for y in cy0..cy0 + chh {
        for x in cx0..cx0 + cw {
            disp.push(gt.data[y * fw + x]);
        }
    }
    let depth: Vec<f32> = disp.iter().map(|&d| cam.depth_m(d as f64) as f32).collect();
    let map = |data: Vec<f32>| FloatMap {
        width: cw,
        height: chh,
        channels: 1,
        data,
    };
    imageio::write_pfm(&out.join("truth_disparity_px.pfm"), &map(disp))?;
    imageio::write_pfm(&out.join("truth_depth_m.pfm"), &map(depth))?;
    let a = opts.truth_views_per_side.min(n);
    let mut truth_views = Vec::new();
    if a > 0 {
        std::fs::create_dir_all(out.join("views")).map_err(|e| bad(e.to_string()))?;
        let off = (n - a) / 2;
        for r in off..off + a {
            for c in off..off + a {
                let file = PathBuf::from(format!("views/view_{r}_{c}.png"));
                imageio::write_png(&out.join(&file), &crop_img(&views[r * n + c]))?;
                truth_views.push(file);
            }
        }
    }
    let manifest = Manifest {
        schema: SCHEMA_VERSION,
        camera: CameraManifest {
            width_px: cw as u32,
            height_px: chh as u32,
            pixel_pitch_um: cam.sensor_size_mm / cam.width_px as f64 * 1000.0,
            focal_length_mm: cam.focal_length_mm,
            // The 9×9 array spans 8 baselines: an equivalent aperture of 9 view cells.
            f_number: cam.focal_length_mm / (cam.baseline_mm * n as f64),
            principal_point_px: Some([
                (fw as f64 - 1.0) / 2.0 - cx0 as f64,
                (fh as f64 - 1.0) / 2.0 - cy0 as f64,
            ]),
        },
        truth: Some(TruthManifest {
            depth_m: Some("truth_depth_m.pfm".into()),
            allfocus: Some("truth_allfocus.png".into()),
            disparity_px: Some("truth_disparity_px.pfm".into()),
        }),
        frames,
    };
    manifest.write(out)?;
    let lf = LightfieldManifest {
        views_per_side: n,
        truth_views,
        truth_views_per_side: (a > 0).then_some(a),
        frames: lf_frames,
    };
    let text = toml::to_string_pretty(&lf).map_err(|e| bad(e.to_string()))?;
    imageio::write_file_atomic(&out.join(LIGHTFIELD_FILE), text.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refocus_of_a_constant_disparity_scene_focuses_at_its_disparity() {
        // 3×3 views of a random texture with disparity 1.0: view (r, c) = T(x + (c−1), y + (r−1)).
        let (w, h, n) = (21, 15, 3);
        let tex = |x: i64, y: i64| -> f32 {
            let (x, y) = (
                x.rem_euclid(w as i64) as usize,
                y.rem_euclid(h as i64) as usize,
            );
            (((x * 7 + y * 13) * 2654435761usize) % 1000) as f32 / 1000.0
        };
        let views: Vec<Vec<f32>> = (0..n * n)
            .map(|v| {
                let (r, c) = ((v / n) as i64 - 1, (v % n) as i64 - 1);
                (0..w * h)
                    .map(|i| tex((i % w) as i64 + c, (i / w) as i64 + r))
                    .collect()
            })
            .collect();
        let st = refocus_stack(&views, n, w, h, &[1.0, 0.0]);
        for (i, v) in st[0].iter().enumerate() {
            let want = tex((i % w) as i64, (i / w) as i64);
            assert!((v - want).abs() < 1e-4, "{i}");
        }
        // At d0 = 0 the slice is the plain mean of the views, not the texture.
        let err: f32 = (0..w * h)
            .map(|i| (st[1][i] - tex((i % w) as i64, (i / w) as i64)).abs())
            .sum();
        assert!(err > 1.0);
    }

    #[test]
    fn cfg_parses_and_depth_matches_readme() {
        let cfg = "[intrinsics]\nfocal_length_mm = 100.0\nimage_resolution_x_px = 512\n\
                   sensor_size_mm = 35.0\n[extrinsics]\nbaseline_mm = 100.0\nfocus_distance_m = 7.0\n";
        let cam = HciCamera::from_cfg(cfg).unwrap();
        assert!((cam.depth_m(0.0) - 7.0).abs() < 1e-12);
        // README: Z spans about 6.2–8.2 m over the GT range −3.13 … 2.69 px.
        assert!((cam.depth_m(2.69) - 6.2).abs() < 0.1 && (cam.depth_m(-3.13) - 8.2).abs() < 0.1);
    }

    #[test]
    fn side_file_round_trips() {
        let m = LightfieldManifest {
            views_per_side: 9,
            truth_views: vec!["views/view_2_2.png".into()],
            truth_views_per_side: Some(1),
            frames: vec![LightfieldFrame {
                file: "frame_00.png".into(),
                disparity_px: -3.3,
            }],
        };
        let text = toml::to_string_pretty(&m).unwrap();
        assert_eq!(toml::from_str::<LightfieldManifest>(&text).unwrap(), m);
        assert!(
            toml::from_str::<LightfieldManifest>("views_per_side = 3\nbogus = 1\nframes = []")
                .is_err()
        );
    }
}

//! Scene files (`sim/scenes/*.toml`): camera, focus schedule, sensor, light and textured
//! primitives. [`SceneFile`] is the file as written; [`Scene::compile`] validates it.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::{Shape, Vec3};
use crate::texture::{ImageTexture, Rgb, Texture};

#[derive(Debug, Error)]
pub enum SceneError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("scene: {0}")]
    Invalid(String),
    #[error("texture image {path}: {reason}")]
    Texture { path: PathBuf, reason: String },
}

/// A scene file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneFile {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub camera: CameraSpec,
    pub stack: StackSpec,
    #[serde(default)]
    pub render: RenderSpec,
    #[serde(default)]
    pub sensor: SensorSpec,
    #[serde(default)]
    pub light: LightSpec,
    #[serde(default)]
    pub background: BackgroundSpec,
    #[serde(default)]
    pub objects: Vec<ObjectSpec>,
}

/// Thin-lens camera. The pixel pitch follows from the sensor width and the image width, so a
/// smaller `--width` renders the same field of view at a lower resolution.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    pub focal_length_mm: f64,
    pub f_number: f64,
    pub sensor_width_mm: f64,
    pub width_px: u32,
    pub height_px: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Spacing {
    /// Evenly in metres (the paper's 0.3 m steps).
    Metres,
    /// Evenly in dioptres (even steps in blur).
    Dioptres,
}

/// The focus schedule: `frames` focus distances from `focus_near_m` to `focus_far_m`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StackSpec {
    pub frames: usize,
    pub focus_near_m: f64,
    pub focus_far_m: f64,
    pub spacing: Spacing,
}

impl StackSpec {
    /// The focus distances, near → far.
    pub fn focus_distances_m(&self) -> Vec<f64> {
        let n = self.frames.max(1);
        (0..n)
            .map(|i| {
                let w = if n == 1 {
                    0.0
                } else {
                    i as f64 / (n - 1) as f64
                };
                match self.spacing {
                    Spacing::Metres => {
                        self.focus_near_m + w * (self.focus_far_m - self.focus_near_m)
                    }
                    Spacing::Dioptres => {
                        let (a, b) = (1.0 / self.focus_near_m, 1.0 / self.focus_far_m);
                        1.0 / (a + w * (b - a))
                    }
                }
            })
            .collect()
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderSpec {
    /// Rays per pixel (rounded up to a square number: stratified over the aperture).
    pub samples: u32,
    pub seed: u64,
}

impl Default for RenderSpec {
    fn default() -> Self {
        Self {
            samples: 64,
            seed: 1,
        }
    }
}

/// Sensor model: photo-electrons, shot and read noise, optional cos⁴ vignetting, quantisation.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSpec {
    /// 8, 12 (stored in 16-bit PNG, MSB-aligned) or 16.
    pub bit_depth: u8,
    pub full_well_e: f64,
    /// Electrons collected from a white (albedo 1, fully lit) surface at `exposure_us`, 0 dB.
    pub white_e: f64,
    pub read_noise_e: f64,
    pub exposure_us: f64,
    pub gain_db: f64,
    pub vignetting: bool,
    /// Disable shot and read noise (for tests of the optics alone).
    pub noise: bool,
    /// Record colour (RGB) or grey (Mono).
    pub color: bool,
}

impl Default for SensorSpec {
    fn default() -> Self {
        Self {
            bit_depth: 8,
            full_well_e: 10_000.0,
            white_e: 8_000.0,
            read_noise_e: 2.5,
            exposure_us: 15_000.0,
            gain_db: 0.0,
            vignetting: false,
            noise: true,
            color: true,
        }
    }
}

/// Directional light plus ambient: radiance = albedo · (ambient + diffuse · max(0, n·l)).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightSpec {
    /// Direction towards the light (camera frame: +z forward, +y down).
    pub towards: [f64; 3],
    pub ambient: f64,
    pub diffuse: f64,
}

impl Default for LightSpec {
    fn default() -> Self {
        Self {
            towards: [0.3, -0.6, -1.0],
            ambient: 0.45,
            diffuse: 0.55,
        }
    }
}

/// What rays that miss every object see: a vertical gradient (no depth: NaN in the truth).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackgroundSpec {
    pub top: Rgb,
    pub bottom: Rgb,
}

impl Default for BackgroundSpec {
    fn default() -> Self {
        Self {
            top: [0.55, 0.7, 0.9],
            bottom: [0.85, 0.88, 0.92],
        }
    }
}

/// One primitive (all coordinates in metres, camera frame).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObjectSpec {
    /// Parallelogram `center ± u ± v` (half-edge vectors): planes, slanted planes, cards.
    Quad {
        center: [f64; 3],
        u: [f64; 3],
        v: [f64; 3],
        texture: TextureSpec,
    },
    /// Infinite plane (ground, far walls).
    Plane {
        point: [f64; 3],
        normal: [f64; 3],
        texture: TextureSpec,
    },
    Box {
        center: [f64; 3],
        size: [f64; 3],
        #[serde(default)]
        yaw_deg: f64,
        texture: TextureSpec,
    },
    Sphere {
        center: [f64; 3],
        radius: f64,
        texture: TextureSpec,
    },
    /// Vertical capped cylinder (trunks, cans).
    Cylinder {
        center: [f64; 3],
        radius: f64,
        height: f64,
        texture: TextureSpec,
    },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TextureSpec {
    Solid {
        color: Rgb,
    },
    Checker {
        size_m: f64,
        a: Rgb,
        b: Rgb,
    },
    Stripes {
        period_m: f64,
        a: Rgb,
        b: Rgb,
    },
    Split {
        at_m: f64,
        a: Rgb,
        b: Rgb,
    },
    Noise {
        scale_m: f64,
        a: Rgb,
        b: Rgb,
        #[serde(default = "default_octaves")]
        octaves: u32,
        #[serde(default = "one")]
        contrast: f32,
        #[serde(default)]
        seed: u32,
    },
    Bricks {
        size_m: [f64; 2],
        mortar_m: f64,
        brick: Rgb,
        mortar: Rgb,
        #[serde(default)]
        seed: u32,
    },
    /// An image file; `${VAR}` in the path is expanded from the environment (with
    /// `FOCUSD_SHARED_DATA` defaulting to `../shared/data` beside the repository) and relative
    /// paths are resolved against the scene file. Without the file, `fallback` is used.
    Image {
        path: String,
        size_m: [f64; 2],
        #[serde(default)]
        origin_m: [f64; 2],
        #[serde(default)]
        fallback: Option<Box<TextureSpec>>,
    },
}

fn default_octaves() -> u32 {
    4
}
fn one() -> f32 {
    1.0
}

/// A compiled object: shape plus texture.
#[derive(Debug, Clone)]
pub struct Object {
    pub shape: Shape,
    pub texture: Texture,
    /// Centre and squared radius of a sphere enclosing the shape (`None`: unbounded).
    pub bound: Option<(Vec3, f64)>,
}

/// A validated, compiled scene.
#[derive(Debug, Clone)]
pub struct Scene {
    pub file: SceneFile,
    pub objects: Vec<Object>,
    /// Image textures that were missing and replaced by their fallback.
    pub fallbacks_used: Vec<String>,
}

impl SceneFile {
    pub fn load(path: &Path) -> Result<Self, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        toml::from_str(&text).map_err(|e| SceneError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }
}

impl Scene {
    /// Load and compile a scene file.
    pub fn load(path: &Path) -> Result<Self, SceneError> {
        let file = SceneFile::load(path)?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::compile(file, base)
    }

    /// A calibration target: this scene's camera, sensor and light looking at one
    /// fronto-parallel plane at `distance_m` that fills the view, textured with noise whose
    /// grain is about three pixels of the scene's sensor at any distance (a user puts up a
    /// larger print farther away).
    pub fn target_plane(&self, distance_m: f64) -> Result<Scene, SceneError> {
        let c = &self.file.camera;
        let f_m = c.focal_length_mm / 1000.0;
        if !(distance_m.is_finite() && distance_m > 2.0 * f_m) {
            return Err(SceneError::Invalid(format!(
                "target distance {distance_m} m: must be finite and beyond twice the focal length"
            )));
        }
        let half_w = distance_m * c.sensor_width_mm / 2.0 / c.focal_length_mm;
        let half_h = half_w * c.height_px as f64 / c.width_px as f64;
        let pixel_m = 2.0 * half_w / c.width_px as f64;
        let mut file = self.file.clone();
        file.name = format!("{}_target_{distance_m}m", self.file.name);
        file.description = format!("calibration target at {distance_m} m");
        file.objects = vec![ObjectSpec::Quad {
            center: [0.0, 0.0, distance_m],
            u: [1.5 * half_w, 0.0, 0.0],
            v: [0.0, 1.5 * half_h, 0.0],
            texture: TextureSpec::Noise {
                scale_m: 3.0 * pixel_m,
                a: [0.05, 0.05, 0.05],
                b: [0.95, 0.93, 0.9],
                octaves: 3,
                contrast: 1.8,
                seed: 7,
            },
        }];
        // The stack range only has to be valid: a target is swept by its user, not rendered as
        // a stack.
        file.stack.focus_near_m = file.stack.focus_near_m.max(2.0 * f_m);
        file.stack.focus_far_m = file.stack.focus_far_m.max(file.stack.focus_near_m);
        Scene::compile(file, Path::new("."))
    }

    /// This scene seen through a lens of another focal length (a lens that is not what its
    /// label says): same sensor, so the field of view follows.
    pub fn with_focal_length_mm(
        &self,
        focal_length_mm: f64,
        base_dir: &Path,
    ) -> Result<Scene, SceneError> {
        let mut file = self.file.clone();
        file.camera.focal_length_mm = focal_length_mm;
        Scene::compile(file, base_dir)
    }

    /// Validate and compile; relative texture paths resolve against `base_dir`.
    pub fn compile(file: SceneFile, base_dir: &Path) -> Result<Self, SceneError> {
        let c = &file.camera;
        let pos = |name: &str, v: f64| {
            if v > 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(SceneError::Invalid(format!(
                    "{name} = {v} must be positive"
                )))
            }
        };
        pos("camera.focal_length_mm", c.focal_length_mm)?;
        pos("camera.f_number", c.f_number)?;
        pos("camera.sensor_width_mm", c.sensor_width_mm)?;
        pos("camera.width_px", c.width_px as f64)?;
        pos("camera.height_px", c.height_px as f64)?;
        let s = &file.stack;
        if s.frames < 1 {
            return Err(SceneError::Invalid(
                "stack.frames must be at least 1".into(),
            ));
        }
        pos("stack.focus_near_m", s.focus_near_m)?;
        pos("stack.focus_far_m", s.focus_far_m)?;
        let f_m = c.focal_length_mm / 1000.0;
        if s.focus_near_m <= f_m || s.focus_far_m < s.focus_near_m {
            return Err(SceneError::Invalid(format!(
                "stack: need focal length < focus_near_m ({}) ≤ focus_far_m ({})",
                s.focus_near_m, s.focus_far_m
            )));
        }
        if !matches!(file.sensor.bit_depth, 8 | 12 | 16) {
            return Err(SceneError::Invalid(format!(
                "sensor.bit_depth = {} (8, 12 or 16)",
                file.sensor.bit_depth
            )));
        }
        pos("sensor.full_well_e", file.sensor.full_well_e)?;
        pos("sensor.white_e", file.sensor.white_e)?;
        pos("sensor.exposure_us", file.sensor.exposure_us)?;
        if file.render.samples == 0 {
            return Err(SceneError::Invalid(
                "render.samples must be at least 1".into(),
            ));
        }
        let mut fallbacks_used = Vec::new();
        let mut objects = Vec::with_capacity(file.objects.len());
        for (i, o) in file.objects.iter().enumerate() {
            let (shape, tex) = match o {
                ObjectSpec::Quad {
                    center,
                    u,
                    v,
                    texture,
                } => (
                    Shape::quad(
                        Vec3::from_array(*center),
                        Vec3::from_array(*u),
                        Vec3::from_array(*v),
                    ),
                    texture,
                ),
                ObjectSpec::Plane {
                    point,
                    normal,
                    texture,
                } => (
                    Shape::plane(Vec3::from_array(*point), Vec3::from_array(*normal)),
                    texture,
                ),
                ObjectSpec::Box {
                    center,
                    size,
                    yaw_deg,
                    texture,
                } => {
                    let yaw = yaw_deg.to_radians();
                    (
                        Shape::Box {
                            center: Vec3::from_array(*center),
                            half: Vec3::from_array(*size) * 0.5,
                            cos_yaw: yaw.cos(),
                            sin_yaw: yaw.sin(),
                        },
                        texture,
                    )
                }
                ObjectSpec::Sphere {
                    center,
                    radius,
                    texture,
                } => {
                    pos(&format!("objects[{i}].radius"), *radius)?;
                    (
                        Shape::Sphere {
                            center: Vec3::from_array(*center),
                            radius: *radius,
                        },
                        texture,
                    )
                }
                ObjectSpec::Cylinder {
                    center,
                    radius,
                    height,
                    texture,
                } => {
                    pos(&format!("objects[{i}].radius"), *radius)?;
                    pos(&format!("objects[{i}].height"), *height)?;
                    (
                        Shape::Cylinder {
                            center: Vec3::from_array(*center),
                            radius: *radius,
                            half_height: height / 2.0,
                        },
                        texture,
                    )
                }
            };
            let texture = compile_texture(tex, base_dir, &mut fallbacks_used)?;
            let bound = shape.bounding_sphere().map(|(c, r)| (c, r * r));
            objects.push(Object {
                shape,
                texture,
                bound,
            });
        }
        Ok(Scene {
            file,
            objects,
            fallbacks_used,
        })
    }
}

fn compile_texture(
    spec: &TextureSpec,
    base: &Path,
    fallbacks: &mut Vec<String>,
) -> Result<Texture, SceneError> {
    let positive = |name: &str, v: f64| {
        if v > 0.0 && v.is_finite() {
            Ok(v)
        } else {
            Err(SceneError::Invalid(format!(
                "texture {name} = {v} must be positive"
            )))
        }
    };
    Ok(match spec {
        TextureSpec::Solid { color } => Texture::Solid(*color),
        TextureSpec::Checker { size_m, a, b } => Texture::Checker {
            size_m: positive("size_m", *size_m)?,
            a: *a,
            b: *b,
        },
        TextureSpec::Stripes { period_m, a, b } => Texture::Stripes {
            period_m: positive("period_m", *period_m)?,
            a: *a,
            b: *b,
        },
        TextureSpec::Split { at_m, a, b } => Texture::Split {
            at_m: *at_m,
            a: *a,
            b: *b,
        },
        TextureSpec::Noise {
            scale_m,
            a,
            b,
            octaves,
            contrast,
            seed,
        } => Texture::Noise {
            scale_m: positive("scale_m", *scale_m)?,
            octaves: (*octaves).clamp(1, 12),
            a: *a,
            b: *b,
            contrast: *contrast,
            seed: *seed,
        },
        TextureSpec::Bricks {
            size_m,
            mortar_m,
            brick,
            mortar,
            seed,
        } => Texture::Bricks {
            size_m: [
                positive("size_m", size_m[0])?,
                positive("size_m", size_m[1])?,
            ],
            mortar_m: *mortar_m,
            brick: *brick,
            mortar: *mortar,
            seed: *seed,
        },
        TextureSpec::Image {
            path,
            size_m,
            origin_m,
            fallback,
        } => {
            let resolved = resolve_path(path, base);
            match load_texture_image(&resolved) {
                Ok(img) => Texture::Image {
                    pixels: Arc::new(img),
                    size_m: [
                        positive("size_m", size_m[0])?,
                        positive("size_m", size_m[1])?,
                    ],
                    origin_m: *origin_m,
                },
                Err(reason) => match fallback {
                    Some(fb) => {
                        fallbacks.push(format!("{}: {reason}", resolved.display()));
                        compile_texture(fb, base, fallbacks)?
                    }
                    None => {
                        return Err(SceneError::Texture {
                            path: resolved,
                            reason,
                        })
                    }
                },
            }
        }
    })
}

/// Expand `${VAR}` (FOCUSD_SHARED_DATA defaults to `../shared/data` beside the repository).
fn resolve_path(raw: &str, base: &Path) -> PathBuf {
    let mut out = String::new();
    let mut rest = raw;
    while let Some(start) = rest.find("${") {
        out.push_str(&rest[..start]);
        let after = &rest[start + 2..];
        match after.find('}') {
            Some(end) => {
                let var = &after[..end];
                let value = std::env::var(var).ok().unwrap_or_else(|| {
                    if var == "FOCUSD_SHARED_DATA" {
                        Path::new(env!("CARGO_MANIFEST_DIR"))
                            .join("../../shared/data")
                            .to_string_lossy()
                            .into_owned()
                    } else {
                        String::new()
                    }
                });
                out.push_str(&value);
                rest = &after[end + 1..];
            }
            None => {
                out.push_str(&rest[start..]);
                rest = "";
            }
        }
    }
    out.push_str(rest);
    let p = PathBuf::from(out);
    if p.is_absolute() {
        p
    } else {
        base.join(p)
    }
}

fn load_texture_image(path: &Path) -> Result<ImageTexture, String> {
    let img = image::open(path).map_err(|e| e.to_string())?.into_rgb32f();
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return Err("empty image".into());
    }
    Ok(ImageTexture {
        width: w,
        height: h,
        rgb: img.into_raw(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_scenes_compile() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let scene = Scene::load(&path).unwrap_or_else(|e| panic!("{e}"));
                assert!(!scene.objects.is_empty(), "{}", path.display());
                n += 1;
            }
        }
        assert!(n >= 4, "expected at least 4 scenes, found {n}");
    }

    #[test]
    fn dioptre_spacing_is_even_in_dioptres() {
        let s = StackSpec {
            frames: 5,
            focus_near_m: 0.5,
            focus_far_m: 2.0,
            spacing: Spacing::Dioptres,
        };
        let d: Vec<f64> = s.focus_distances_m().iter().map(|z| 1.0 / z).collect();
        assert!((d[0] - 2.0).abs() < 1e-12 && (d[4] - 0.5).abs() < 1e-12);
        for w in d.windows(2) {
            assert!((w[0] - w[1] - 0.375).abs() < 1e-12);
        }
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors() {
        let text = r#"
name = "x"
[camera]
focal_length_mm = 25.0
f_number = 1.6
sensor_width_mm = 12.4
width_px = 64
height_px = 48
[stack]
frames = 3
focus_near_m = 0.5
focus_far_m = 2.0
spacing = "dioptres"
[[objects]]
kind = "sphere"
center = [0, 0, 1]
radius = -1
texture = { kind = "solid", color = [1, 1, 1] }
"#;
        let file: SceneFile = toml::from_str(text).unwrap();
        let err = Scene::compile(file, Path::new("."))
            .unwrap_err()
            .to_string();
        assert!(err.contains("radius"), "{err}");
        let bad = text.replace("radius = -1", "radius = 1\nwobble = 2");
        assert!(toml::from_str::<SceneFile>(&bad)
            .unwrap_err()
            .to_string()
            .contains("wobble"));
    }
}

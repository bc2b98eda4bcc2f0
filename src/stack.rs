//! The focus stack on disk: a directory of frames plus `stack.toml` (schema 1).
//!
//! [`Manifest`] is the file as written; [`Stack::open`] validates it against the frames and the
//! thin-lens model and yields frames sorted near → far with their registration scale resolved.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::imageio::{self, Image, ImageIoError};
use crate::optics;

pub mod init;

/// The schema version this build reads and writes.
pub const SCHEMA_VERSION: u32 = 1;
/// Name of the manifest inside a stack directory.
pub const MANIFEST_FILE: &str = "stack.toml";
/// A stack needs at least this many frames to bracket a depth.
pub const MIN_FRAMES: usize = 3;

/// `stack.toml` as written on disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub schema: u32,
    pub camera: CameraManifest,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<TruthManifest>,
    #[serde(default)]
    pub frames: Vec<FrameManifest>,
}

/// `[camera]`: sensor and lens.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraManifest {
    pub width_px: u32,
    pub height_px: u32,
    pub pixel_pitch_um: f64,
    pub focal_length_mm: f64,
    pub f_number: f64,
    /// Optional; default is the image centre ((w−1)/2, (h−1)/2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub principal_point_px: Option<[f64; 2]>,
}

/// `[truth]`: optional ground truth, paths relative to the stack directory.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TruthManifest {
    /// Depth along the optical axis in metres for the reference frame (PFM, or 16-bit PNG in mm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_m: Option<PathBuf>,
    /// The all-in-focus (pinhole) image of the reference frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub allfocus: Option<PathBuf>,
    /// Disparity in pixels (HCI-style light-field data), PFM.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub disparity_px: Option<PathBuf>,
}

/// One `[[frames]]` entry.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameManifest {
    pub file: PathBuf,
    /// Distance in focus (m, from the lens plane). Each frame gives this or `focus_index`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub focus_distance_m: Option<f64>,
    /// Order-only stacks, where no focus distance is known: the frame's place in the sweep,
    /// 0 = focused nearest, increasing with the distance in focus (need not be whole numbers
    /// or evenly spaced). Depth then comes out in these units, not in metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub focus_index: Option<f64>,
    /// Magnification relative to the reference frame (1.0 = already aligned); absent: from the
    /// thin lens.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lens_position_steps: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exposure_us: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain_db: Option<f64>,
}

impl Manifest {
    /// Parse `stack.toml` text; unknown keys are an error that names the key.
    pub fn from_toml(text: &str) -> Result<Self, String> {
        let manifest: Manifest = toml::from_str(text).map_err(|e| e.to_string())?;
        Ok(manifest)
    }

    pub fn to_toml(&self) -> String {
        // Serialising plain structs of numbers, strings and paths cannot fail.
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// Write `DIR/stack.toml` atomically.
    pub fn write(&self, dir: &Path) -> Result<(), StackError> {
        imageio::write_file_atomic(&dir.join(MANIFEST_FILE), self.to_toml().as_bytes())
            .map_err(StackError::Image)
    }
}

/// Validated camera model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Camera {
    pub width_px: usize,
    pub height_px: usize,
    pub pixel_pitch_um: f64,
    pub focal_length_mm: f64,
    pub f_number: f64,
    pub principal_point_px: [f64; 2],
}

impl Camera {
    pub fn aperture_mm(&self) -> f64 {
        optics::aperture_mm(self.focal_length_mm, self.f_number)
    }
}

/// A validated frame: where it is and how it was focused.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Frame {
    /// Position of this frame in the manifest's `[[frames]]` list.
    pub manifest_index: usize,
    pub path: PathBuf,
    /// Distance in focus; `None` in an order-only stack.
    pub focus_distance_m: Option<f64>,
    /// Place in the sweep of an order-only stack (see [`FrameManifest::focus_index`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub focus_index: Option<f64>,
    /// Lens-to-sensor distance that focuses `focus_distance_m` (thin lens); the focal length
    /// (focus at infinity) in an order-only stack, where only the cloud's pinhole uses it.
    pub sensor_distance_mm: f64,
    /// Magnification relative to the reference frame (≥ 1 when derived: see [`Stack`]).
    pub scale: f64,
    /// True when `scale` came from the manifest, false when derived from the thin lens.
    pub scale_from_manifest: bool,
    pub lens_position_steps: Option<i64>,
    pub exposure_us: Option<f64>,
    pub gain_db: Option<f64>,
}

/// Ground truth, resolved to absolute paths.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Truth {
    pub depth_m: Option<PathBuf>,
    pub allfocus: Option<PathBuf>,
    pub disparity_px: Option<PathBuf>,
}

/// A validated stack. Frames are sorted by focus distance, near → far. The reference frame is
/// the farthest-focused one (smallest sensor distance, smallest magnification): every other
/// frame, scaled down to it, still covers its whole field of view.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Stack {
    pub dir: PathBuf,
    pub camera: Camera,
    pub frames: Vec<Frame>,
    pub truth: Option<Truth>,
    /// Index into `frames` of the reference frame.
    pub reference: usize,
    /// Bit depth and channel count shared by all frames (from the first frame's header).
    pub bit_depth: u8,
    pub channels: usize,
    /// No frame gives a focus distance, only its order (`focus_index`): depth is relative.
    pub order_only: bool,
}

/// One thing wrong with a stack.
#[derive(Debug, Clone, PartialEq)]
pub enum Problem {
    /// `schema` is not one this build reads.
    UnknownSchema(u32),
    /// A number that must be positive and finite is not.
    NotPositive {
        key: String,
        value: f64,
    },
    TooFewFrames {
        count: usize,
    },
    SameFocusDistance {
        a: PathBuf,
        b: PathBuf,
        focus_distance_m: f64,
    },
    NotBeyondFocalLength {
        file: PathBuf,
        focus_distance_m: f64,
        focal_length_mm: f64,
    },
    /// Some frames give `scale` and others don't: they could refer to different references.
    MixedScale,
    /// A number that must be finite (any sign) is not.
    NotFinite {
        key: String,
        value: f64,
    },
    /// A frame gives neither `focus_distance_m` nor `focus_index`, or both.
    FocusMissing {
        file: PathBuf,
        both: bool,
    },
    /// Some frames give `focus_distance_m` and others `focus_index`.
    MixedFocus,
    SameFocusIndex {
        a: PathBuf,
        b: PathBuf,
        focus_index: f64,
    },
    Unreadable {
        file: PathBuf,
        reason: String,
    },
    WrongSize {
        file: PathBuf,
        width: usize,
        height: usize,
        expected: (usize, usize),
    },
    WrongFormat {
        file: PathBuf,
        bit_depth: u8,
        channels: usize,
        expected: (u8, usize),
    },
    PathEscapes {
        file: PathBuf,
    },
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Problem::UnknownSchema(v) => write!(
                f,
                "schema = {v} is not supported (this build reads schema {SCHEMA_VERSION})"
            ),
            Problem::NotPositive { key, value } => {
                write!(f, "{key} = {value} must be a positive, finite number")
            }
            Problem::TooFewFrames { count } => {
                write!(f, "{count} frame(s): a stack needs at least {MIN_FRAMES}")
            }
            Problem::SameFocusDistance {
                a,
                b,
                focus_distance_m,
            } => write!(
                f,
                "{} and {} have the same focus_distance_m = {focus_distance_m}",
                a.display(),
                b.display()
            ),
            Problem::NotBeyondFocalLength {
                file,
                focus_distance_m,
                focal_length_mm,
            } => write!(
                f,
                "{}: focus_distance_m = {focus_distance_m} is not beyond the focal length \
                 ({focal_length_mm} mm): no real image forms",
                file.display()
            ),
            Problem::NotFinite { key, value } => {
                write!(f, "{key} = {value} must be a finite number")
            }
            Problem::FocusMissing { file, both: false } => write!(
                f,
                "{}: gives neither focus_distance_m nor focus_index (one of them is needed)",
                file.display()
            ),
            Problem::FocusMissing { file, both: true } => write!(
                f,
                "{}: gives both focus_distance_m and focus_index (give one)",
                file.display()
            ),
            Problem::MixedFocus => write!(
                f,
                "some frames give focus_distance_m and others focus_index: a stack is either \
                 metric or order-only"
            ),
            Problem::SameFocusIndex { a, b, focus_index } => write!(
                f,
                "{} and {} have the same focus_index = {focus_index}",
                a.display(),
                b.display()
            ),
            Problem::MixedScale => write!(
                f,
                "some frames give `scale` and others do not: give it for all frames or none"
            ),
            Problem::Unreadable { file, reason } => {
                write!(f, "{}: unreadable frame: {reason}", file.display())
            }
            Problem::WrongSize {
                file,
                width,
                height,
                expected,
            } => write!(
                f,
                "{}: frame is {width}x{height}, expected {}x{} (camera.width_px x height_px)",
                file.display(),
                expected.0,
                expected.1
            ),
            Problem::WrongFormat {
                file,
                bit_depth,
                channels,
                expected,
            } => write!(
                f,
                "{}: frame is {bit_depth}-bit with {channels} channel(s), other frames are \
                 {}-bit with {} channel(s)",
                file.display(),
                expected.0,
                expected.1
            ),
            Problem::PathEscapes { file } => write!(
                f,
                "{}: frame and truth paths must stay inside the stack directory",
                file.display()
            ),
        }
    }
}

/// Errors of this module.
#[derive(Debug, Error)]
pub enum StackError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: invalid stack:\n{}", .problems.iter().map(|p| format!("  - {p}")).collect::<Vec<_>>().join("\n"))]
    Invalid {
        path: PathBuf,
        problems: Vec<Problem>,
    },
    #[error(transparent)]
    Image(#[from] ImageIoError),
}

/// How thoroughly [`Stack::open_with`] looks at the frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameCheck {
    /// Read each frame's header (size, format): cheap.
    Headers,
    /// Decode every frame fully (catches truncated or corrupt data).
    Decode,
    /// Read nothing: the frames are not stored yet (the daemon reconstructs while it
    /// acquires) and will have the manifest's size and this format.
    Announced { bit_depth: u8, channels: usize },
}

impl Stack {
    /// Open and validate `DIR/stack.toml`, checking frame headers.
    pub fn open(dir: &Path) -> Result<Self, StackError> {
        Self::open_with(dir, FrameCheck::Headers)
    }

    pub fn open_with(dir: &Path, check: FrameCheck) -> Result<Self, StackError> {
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(|source| StackError::Io {
            path: path.clone(),
            source,
        })?;
        let manifest = Manifest::from_toml(&text).map_err(|message| StackError::Parse {
            path: path.clone(),
            message,
        })?;
        Self::from_manifest(dir, &manifest, check)
            .map_err(|problems| StackError::Invalid { path, problems })
    }

    /// Validate a manifest against the frames in `dir`, collecting every problem found.
    pub fn from_manifest(
        dir: &Path,
        m: &Manifest,
        check: FrameCheck,
    ) -> Result<Self, Vec<Problem>> {
        let mut problems = Vec::new();
        if m.schema != SCHEMA_VERSION {
            // Keys of another schema may mean other things: stop here.
            return Err(vec![Problem::UnknownSchema(m.schema)]);
        }
        let c = &m.camera;
        let mut positive = |key: String, value: f64| {
            if !(value > 0.0 && value.is_finite()) {
                problems.push(Problem::NotPositive { key, value });
            }
        };
        positive("camera.width_px".into(), c.width_px as f64);
        positive("camera.height_px".into(), c.height_px as f64);
        positive("camera.pixel_pitch_um".into(), c.pixel_pitch_um);
        positive("camera.focal_length_mm".into(), c.focal_length_mm);
        positive("camera.f_number".into(), c.f_number);
        if let Some([px, py]) = c.principal_point_px {
            if !px.is_finite() || !py.is_finite() {
                problems.push(Problem::NotPositive {
                    key: "camera.principal_point_px".into(),
                    value: if px.is_finite() { py } else { px },
                });
            }
        }
        for (i, f) in m.frames.iter().enumerate() {
            let mut positive = |key: &str, value: f64| {
                if !(value > 0.0 && value.is_finite()) {
                    problems.push(Problem::NotPositive {
                        key: format!("frames[{i}].{key} ({})", f.file.display()),
                        value,
                    });
                }
            };
            if let Some(z) = f.focus_distance_m {
                positive("focus_distance_m", z);
            }
            if let Some(s) = f.scale {
                positive("scale", s);
            }
            if let Some(e) = f.exposure_us {
                positive("exposure_us", e);
            }
        }
        for (i, f) in m.frames.iter().enumerate() {
            if let Some(k) = f.focus_index.filter(|k| !k.is_finite()) {
                problems.push(Problem::NotFinite {
                    key: format!("frames[{i}].focus_index ({})", f.file.display()),
                    value: k,
                });
            }
            if f.focus_distance_m.is_some() == f.focus_index.is_some() {
                problems.push(Problem::FocusMissing {
                    file: f.file.clone(),
                    both: f.focus_distance_m.is_some(),
                });
            }
        }
        if m.frames.len() < MIN_FRAMES {
            problems.push(Problem::TooFewFrames {
                count: m.frames.len(),
            });
        }
        let with_scale = m.frames.iter().filter(|f| f.scale.is_some()).count();
        if with_scale != 0 && with_scale != m.frames.len() {
            problems.push(Problem::MixedScale);
        }
        let with_index = m.frames.iter().filter(|f| f.focus_index.is_some()).count();
        let with_distance = m
            .frames
            .iter()
            .filter(|f| f.focus_distance_m.is_some())
            .count();
        if with_index != 0 && with_distance != 0 {
            problems.push(Problem::MixedFocus);
        }
        let order_only = with_index > 0 && with_distance == 0;

        let resolve = |p: &Path, problems: &mut Vec<Problem>| -> PathBuf {
            if p.is_absolute()
                || p.components()
                    .any(|c| matches!(c, std::path::Component::ParentDir))
            {
                problems.push(Problem::PathEscapes {
                    file: p.to_path_buf(),
                });
            }
            dir.join(p)
        };

        let mut frames = Vec::with_capacity(m.frames.len());
        for (i, f) in m.frames.iter().enumerate() {
            let path = resolve(&f.file, &mut problems);
            let sensor = match f.focus_distance_m {
                Some(z) => {
                    let sensor = optics::sensor_distance_mm(c.focal_length_mm, z);
                    if sensor.is_none() && z > 0.0 && c.focal_length_mm > 0.0 {
                        problems.push(Problem::NotBeyondFocalLength {
                            file: f.file.clone(),
                            focus_distance_m: z,
                            focal_length_mm: c.focal_length_mm,
                        });
                    }
                    sensor
                }
                None => Some(c.focal_length_mm),
            };
            frames.push(Frame {
                manifest_index: i,
                path,
                focus_distance_m: f.focus_distance_m,
                focus_index: f.focus_index,
                sensor_distance_mm: sensor.unwrap_or(f64::NAN),
                // Order-only: no optics to predict breathing from; registration measures it.
                scale: f.scale.unwrap_or(if order_only { 1.0 } else { f64::NAN }),
                scale_from_manifest: f.scale.is_some(),
                lens_position_steps: f.lens_position_steps,
                exposure_us: f.exposure_us,
                gain_db: f.gain_db,
            });
        }
        // Near → far: by distance, or by place in the sweep.
        let key = |f: &Frame| f.focus_distance_m.or(f.focus_index).unwrap_or(f64::NAN);
        frames.sort_by(|a, b| key(a).total_cmp(&key(b)));
        for w in frames.windows(2) {
            let (a, b) = (
                m.frames[w[0].manifest_index].file.clone(),
                m.frames[w[1].manifest_index].file.clone(),
            );
            if let (Some(z0), Some(z1)) = (w[0].focus_distance_m, w[1].focus_distance_m) {
                if z0 == z1 {
                    problems.push(Problem::SameFocusDistance {
                        a,
                        b,
                        focus_distance_m: z0,
                    });
                }
            } else if let (Some(k0), Some(k1)) = (w[0].focus_index, w[1].focus_index) {
                if k0 == k1 {
                    problems.push(Problem::SameFocusIndex {
                        a,
                        b,
                        focus_index: k0,
                    });
                }
            }
        }

        let truth = m.truth.as_ref().map(|t| Truth {
            depth_m: t.depth_m.as_deref().map(|p| resolve(p, &mut problems)),
            allfocus: t.allfocus.as_deref().map(|p| resolve(p, &mut problems)),
            disparity_px: t.disparity_px.as_deref().map(|p| resolve(p, &mut problems)),
        });

        // Frames: existence, size, shared format.
        let expected = (c.width_px as usize, c.height_px as usize);
        let mut format: Option<(u8, usize)> = None;
        for f in &frames {
            let file = m.frames[f.manifest_index].file.clone();
            let header = match check {
                FrameCheck::Headers => read_header(&f.path),
                FrameCheck::Decode => imageio::read_image(&f.path)
                    .map(|img| (img.width, img.height, img.bit_depth(), img.channels))
                    .map_err(|e| e.to_string()),
                FrameCheck::Announced {
                    bit_depth,
                    channels,
                } => Ok((expected.0, expected.1, bit_depth, channels)),
            };
            match header {
                Err(reason) => problems.push(Problem::Unreadable { file, reason }),
                Ok((w, h, bits, channels)) => {
                    if (w, h) != expected {
                        problems.push(Problem::WrongSize {
                            file: file.clone(),
                            width: w,
                            height: h,
                            expected,
                        });
                    }
                    match format {
                        None => format = Some((bits, channels)),
                        Some(fmt) if fmt != (bits, channels) => {
                            problems.push(Problem::WrongFormat {
                                file,
                                bit_depth: bits,
                                channels,
                                expected: fmt,
                            })
                        }
                        Some(_) => {}
                    }
                }
            }
        }

        if !problems.is_empty() {
            return Err(problems);
        }
        // Reference: the farthest-focused frame (last after sorting).
        let reference = frames.len() - 1;
        let s_ref = frames[reference].sensor_distance_mm;
        for f in &mut frames {
            if !f.scale_from_manifest && !order_only {
                f.scale = f.sensor_distance_mm / s_ref;
            }
        }
        let (bit_depth, channels) = format.unwrap_or((8, 1));
        Ok(Stack {
            dir: dir.to_path_buf(),
            camera: Camera {
                width_px: expected.0,
                height_px: expected.1,
                pixel_pitch_um: c.pixel_pitch_um,
                focal_length_mm: c.focal_length_mm,
                f_number: c.f_number,
                principal_point_px: c.principal_point_px.unwrap_or([
                    (expected.0 as f64 - 1.0) / 2.0,
                    (expected.1 as f64 - 1.0) / 2.0,
                ]),
            },
            frames,
            truth,
            reference,
            bit_depth,
            channels,
            order_only,
        })
    }

    /// Decode frame `i` (index into the near → far sorted `frames`).
    pub fn load_frame(&self, i: usize) -> Result<Image, StackError> {
        let frame = &self.frames[i];
        let img = imageio::read_image(&frame.path)?;
        if (img.width, img.height) != (self.camera.width_px, self.camera.height_px) {
            return Err(StackError::Invalid {
                path: self.dir.join(MANIFEST_FILE),
                problems: vec![Problem::WrongSize {
                    file: frame.path.clone(),
                    width: img.width,
                    height: img.height,
                    expected: (self.camera.width_px, self.camera.height_px),
                }],
            });
        }
        Ok(img)
    }

    /// Sensor distance of the reference frame: the pinhole focal length of the all-in-focus
    /// image and the point cloud (fx = fy = this / pixel pitch, eq. 14).
    pub fn reference_sensor_distance_mm(&self) -> f64 {
        self.frames[self.reference].sensor_distance_mm
    }

    /// A short human-readable summary (what `focusd stack check` prints).
    pub fn summary(&self) -> String {
        let c = &self.camera;
        let focus = |f: Option<&Frame>| f.and_then(|f| f.focus_distance_m.or(f.focus_index));
        let (near, far) = (
            focus(self.frames.first()).unwrap_or(0.0),
            focus(self.frames.last()).unwrap_or(0.0),
        );
        let (unit, digits) = if self.order_only {
            ("(frame index, order only)", 2)
        } else {
            ("m", 3)
        };
        let scales: Vec<f64> = self.frames.iter().map(|f| f.scale).collect();
        let (smin, smax) = scales
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &s| {
                (a.min(s), b.max(s))
            });
        let mut s = format!(
            "stack {}\n  camera: {}x{} px, {} µm pitch, f = {} mm, f/{}, principal point ({:.1}, {:.1})\n  \
             frames: {} ({}-bit, {} channel(s)), focus {:.digits$} … {:.digits$} {unit}, scale {:.5} … {:.5} ({})\n",
            self.dir.display(),
            c.width_px,
            c.height_px,
            c.pixel_pitch_um,
            c.focal_length_mm,
            c.f_number,
            c.principal_point_px[0],
            c.principal_point_px[1],
            self.frames.len(),
            self.bit_depth,
            self.channels,
            near,
            far,
            smin,
            smax,
            if self.frames[0].scale_from_manifest {
                "from manifest"
            } else if self.order_only {
                "none predicted: no optics in an order-only stack"
            } else {
                "from thin lens"
            },
        );
        if let Some(t) = &self.truth {
            let mut parts = Vec::new();
            if t.depth_m.is_some() {
                parts.push("depth");
            }
            if t.allfocus.is_some() {
                parts.push("all-in-focus");
            }
            if t.disparity_px.is_some() {
                parts.push("disparity");
            }
            s.push_str(&format!("  truth: {}\n", parts.join(", ")));
        }
        s
    }
}

fn read_header(path: &Path) -> Result<(usize, usize, u8, usize), String> {
    let reader = image::ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(|e| e.to_string())?;
    let decoder = reader.into_decoder().map_err(|e| e.to_string())?;
    use image::ImageDecoder;
    let (w, h) = decoder.dimensions();
    let color = decoder.color_type();
    let bits = if color.bytes_per_pixel() / color.channel_count() >= 2 {
        16
    } else {
        8
    };
    let channels = if color.has_color() { 3 } else { 1 };
    Ok((w as usize, h as usize, bits, channels))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_frames(dir: &Path, n: usize, w: usize, h: usize) -> Manifest {
        let mut frames = Vec::new();
        for i in 0..n {
            let file = PathBuf::from(format!("frame_{i:02}.png"));
            let img = Image::from_u8(w, h, 1, vec![(i * 10) as u8; w * h]).unwrap();
            imageio::write_png(&dir.join(&file), &img).unwrap();
            frames.push(FrameManifest {
                file,
                focus_distance_m: Some(0.5 + 0.3 * i as f64),
                focus_index: None,
                scale: None,
                lens_position_steps: Some(100 * i as i64),
                exposure_us: Some(15000.0),
                gain_db: None,
            });
        }
        Manifest {
            schema: 1,
            camera: CameraManifest {
                width_px: w as u32,
                height_px: h as u32,
                pixel_pitch_um: 4.54,
                focal_length_mm: 25.0,
                f_number: 1.6,
                principal_point_px: None,
            },
            truth: None,
            frames,
        }
    }

    fn problems(dir: &Path, m: &Manifest) -> Vec<String> {
        Stack::from_manifest(dir, m, FrameCheck::Decode)
            .unwrap_err()
            .iter()
            .map(|p| p.to_string())
            .collect()
    }

    #[test]
    fn manifest_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mut m = write_frames(dir.path(), 3, 4, 3);
        m.camera.principal_point_px = Some([1.5, 1.0]);
        m.truth = Some(TruthManifest {
            depth_m: Some("truth_depth_m.pfm".into()),
            allfocus: Some("truth_allfocus.png".into()),
            disparity_px: None,
        });
        m.frames[1].scale = Some(1.01);
        m.write(dir.path()).unwrap();
        let text = std::fs::read_to_string(dir.path().join(MANIFEST_FILE)).unwrap();
        assert_eq!(Manifest::from_toml(&text).unwrap(), m);
    }

    #[test]
    fn issue_example_parses() {
        let text = r#"
schema = 1
[camera]
width_px = 1024
height_px = 768
pixel_pitch_um = 4.54
focal_length_mm = 25.0
f_number = 1.6
principal_point_px = [511.5, 383.5]
[truth]
depth_m = "truth_depth_m.pfm"
allfocus = "truth_allfocus.png"
[[frames]]
file = "frame_00.png"
focus_distance_m = 0.5
scale = 1.0
lens_position_steps = 1200
exposure_us = 15000
"#;
        let m = Manifest::from_toml(text).unwrap();
        assert_eq!(m.frames[0].lens_position_steps, Some(1200));
        assert_eq!(m.camera.principal_point_px, Some([511.5, 383.5]));
    }

    #[test]
    fn valid_stack_sorts_and_derives_scale() {
        let dir = tempfile::tempdir().unwrap();
        let mut m = write_frames(dir.path(), 4, 6, 4);
        m.frames.reverse();
        let s = Stack::from_manifest(dir.path(), &m, FrameCheck::Decode).unwrap();
        assert!(s
            .frames
            .windows(2)
            .all(|w| w[0].focus_distance_m < w[1].focus_distance_m));
        assert_eq!(s.reference, 3);
        assert_eq!(s.frames[3].scale, 1.0);
        let expect = optics::breathing_scale(25.0, 0.5, 1.4).unwrap();
        assert!((s.frames[0].scale - expect).abs() < 1e-12);
        assert_eq!(s.camera.principal_point_px, [2.5, 1.5]);
        assert_eq!(s.load_frame(0).unwrap().width, 6);
    }

    #[test]
    fn unknown_key_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let m = write_frames(dir.path(), 3, 4, 3);
        let text = m.to_toml().replace("f_number", "f_nuber");
        let err = Manifest::from_toml(&text).unwrap_err();
        assert!(err.contains("f_nuber"), "{err}");
        let text = format!("{}\nbogus_top = 3\n", m.to_toml());
        // A top-level key after tables belongs to the last table; either way it is named.
        assert!(Manifest::from_toml(&text)
            .unwrap_err()
            .contains("bogus_top"));
    }

    #[test]
    fn each_bad_manifest_case_gives_its_error() {
        let dir = tempfile::tempdir().unwrap();
        let base = write_frames(dir.path(), 4, 4, 3);

        let mut m = base.clone();
        m.schema = 2;
        assert!(problems(dir.path(), &m)[0].contains("schema = 2"));

        let mut m = base.clone();
        m.frames.truncate(2);
        assert!(problems(dir.path(), &m)
            .iter()
            .any(|p| p.contains("at least 3")));

        let mut m = base.clone();
        m.frames[2].focus_distance_m = m.frames[1].focus_distance_m;
        let p = problems(dir.path(), &m);
        assert!(
            p.iter().any(|p| p.contains("same focus_distance_m")),
            "{p:?}"
        );

        let mut m = base.clone();
        m.frames[0].focus_distance_m = Some(-1.0);
        m.camera.pixel_pitch_um = f64::NAN;
        let p = problems(dir.path(), &m);
        assert!(
            p.iter().any(|p| p.contains("frames[0].focus_distance_m")),
            "{p:?}"
        );
        assert!(
            p.iter().any(|p| p.contains("camera.pixel_pitch_um")),
            "{p:?}"
        );

        let mut m = base.clone();
        m.frames[0].focus_distance_m = Some(0.02);
        let p = problems(dir.path(), &m);
        assert!(
            p.iter().any(|p| p.contains("not beyond the focal length")),
            "{p:?}"
        );

        let mut m = base.clone();
        m.frames[1].file = "missing.png".into();
        let p = problems(dir.path(), &m);
        assert!(p
            .iter()
            .any(|p| p.contains("missing.png") && p.contains("unreadable")));

        let img = Image::from_u8(5, 3, 1, vec![0; 15]).unwrap();
        imageio::write_png(&dir.path().join("wide.png"), &img).unwrap();
        let mut m = base.clone();
        m.frames[1].file = "wide.png".into();
        let p = problems(dir.path(), &m);
        assert!(
            p.iter()
                .any(|p| p.contains("wide.png") && p.contains("5x3")),
            "{p:?}"
        );

        std::fs::write(dir.path().join("trunc.png"), b"\x89PNG\r\n\x1a\n").unwrap();
        let mut m = base.clone();
        m.frames[1].file = "trunc.png".into();
        let p = problems(dir.path(), &m);
        assert!(p.iter().any(|p| p.contains("trunc.png")), "{p:?}");

        let mut m = base.clone();
        m.frames[1].file = "../escape.png".into();
        let p = problems(dir.path(), &m);
        assert!(
            p.iter().any(|p| p.contains("inside the stack directory")),
            "{p:?}"
        );

        let mut m = base.clone();
        m.frames[1].scale = Some(1.0);
        assert!(problems(dir.path(), &m)
            .iter()
            .any(|p| p.contains("all frames or none")));
    }

    /// The same frames as an order-only stack: `focus_index` instead of distances.
    fn order_only(m: &Manifest) -> Manifest {
        let mut m = m.clone();
        let n = m.frames.len();
        for (i, f) in m.frames.iter_mut().enumerate() {
            f.focus_distance_m = None;
            f.focus_index = Some((n - 1 - i) as f64 * 0.5);
        }
        m
    }

    #[test]
    fn order_only_stack_sorts_by_index_and_predicts_no_breathing() {
        let dir = tempfile::tempdir().unwrap();
        let m = order_only(&write_frames(dir.path(), 4, 6, 4));
        let text = m.to_toml();
        assert!(text.contains("focus_index = 1.5"), "{text}");
        assert!(!text.contains("focus_distance_m"), "{text}");
        assert_eq!(Manifest::from_toml(&text).unwrap(), m);
        let s = Stack::from_manifest(dir.path(), &m, FrameCheck::Decode).unwrap();
        assert!(s.order_only);
        let idx: Vec<f64> = s.frames.iter().map(|f| f.focus_index.unwrap()).collect();
        assert_eq!(idx, [0.0, 0.5, 1.0, 1.5]);
        // Near → far is the manifest's last frame first.
        assert_eq!(s.frames[0].manifest_index, 3);
        assert!(s
            .frames
            .iter()
            .all(|f| f.scale == 1.0 && !f.scale_from_manifest));
        assert!(s.frames.iter().all(|f| f.sensor_distance_mm == 25.0));
        assert!(s.summary().contains("order only"), "{}", s.summary());
    }

    #[test]
    fn order_only_mistakes_are_each_named() {
        let dir = tempfile::tempdir().unwrap();
        let base = write_frames(dir.path(), 4, 4, 3);
        let oo = order_only(&base);

        let mut m = oo.clone();
        m.frames[1].focus_distance_m = Some(1.0);
        m.frames[2].focus_index = None;
        let p = problems(dir.path(), &m);
        assert!(p.iter().any(|p| p.contains("gives both")), "{p:?}");
        assert!(
            p.iter().any(|p| p.contains("metric or order-only")),
            "{p:?}"
        );

        let mut m = oo.clone();
        m.frames[2].focus_index = None;
        let p = problems(dir.path(), &m);
        assert!(
            p.iter()
                .any(|p| p.contains("frame_02.png") && p.contains("neither")),
            "{p:?}"
        );

        let mut m = oo.clone();
        m.frames[2].focus_index = m.frames[1].focus_index;
        m.frames[3].focus_index = Some(f64::INFINITY);
        let p = problems(dir.path(), &m);
        assert!(p.iter().any(|p| p.contains("same focus_index")), "{p:?}");
        assert!(
            p.iter().any(|p| p.contains("frames[3].focus_index")),
            "{p:?}"
        );
    }

    #[test]
    fn open_reports_parse_errors_with_the_path() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(MANIFEST_FILE), "schema = \"one\"").unwrap();
        let err = Stack::open(dir.path()).unwrap_err().to_string();
        assert!(err.contains("stack.toml"), "{err}");
        let err = Stack::open(&dir.path().join("nope"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("nope"), "{err}");
    }
}

//! Model descriptions (TOML): which ONNX file, which decoder, how to prepare its input, how to
//! filter its output, and how to run it (ONNX Runtime library, threads, execution providers).
//!
//! Preprocessing keys left out take the decoder family's conventional values
//! ([`Family::default_preprocess`]), so a bare `path` + `family` describes a stock export.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::DetectError;

/// Which exact decoder reads the model's output. Never guessed from the output shape: YOLOX and
/// YOLOv5 outputs have the same shape but different meanings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Family {
    /// Megvii YOLOX, raw head `[1, N, 5+C]` (N = anchors of strides 8, 16, 32): grid decode.
    Yolox,
    /// Ultralytics YOLOv5 (and YOLOX exported with its decode): `[1, N, 5+C]`, boxes in pixels.
    Yolov5,
    /// Ultralytics YOLOv8 / YOLO11: `[1, 4+C, N]`, no objectness.
    Yolov8,
    /// FastestDet: `[1, 5+C, H, W]`, one stride-16 grid, boxes as fractions of the image.
    Fastestdet,
}

impl Family {
    pub fn name(self) -> &'static str {
        match self {
            Family::Yolox => "yolox",
            Family::Yolov5 => "yolov5",
            Family::Yolov8 => "yolov8",
            Family::Fastestdet => "fastestdet",
        }
    }

    /// The input conventions of the family's reference exports.
    pub fn default_preprocess(self) -> PreprocessDefaults {
        match self {
            // YOLOX `preproc`: BGR, 0..255, letterbox into the top-left corner, pad 114.
            Family::Yolox => PreprocessDefaults {
                resize: ResizeMode::Letterbox,
                anchor: LetterboxAnchor::TopLeft,
                pad_value: 114.0,
                channel_order: ChannelOrder::Bgr,
                scale: 1.0,
            },
            // Ultralytics `LetterBox`: RGB, /255, centred letterbox, pad 114.
            Family::Yolov5 | Family::Yolov8 => PreprocessDefaults {
                resize: ResizeMode::Letterbox,
                anchor: LetterboxAnchor::Centre,
                pad_value: 114.0,
                channel_order: ChannelOrder::Rgb,
                scale: 1.0 / 255.0,
            },
            // FastestDet demo: BGR, /255, plain resize.
            Family::Fastestdet => PreprocessDefaults {
                resize: ResizeMode::Stretch,
                anchor: LetterboxAnchor::TopLeft,
                pad_value: 0.0,
                channel_order: ChannelOrder::Bgr,
                scale: 1.0 / 255.0,
            },
        }
    }

    /// Default per-frame confidence threshold.
    pub fn default_confidence_threshold(self) -> f32 {
        match self {
            Family::Yolox => 0.3,
            Family::Yolov5 | Family::Yolov8 => 0.25,
            Family::Fastestdet => 0.5,
        }
    }
}

impl std::fmt::Display for Family {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How a frame is fitted into the model input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ResizeMode {
    /// Keep the aspect ratio (scale r = min(W/w, H/h)) and pad the rest with `pad_value`.
    Letterbox,
    /// Resize each axis independently to the input size.
    Stretch,
}

/// Where the letterboxed image sits inside the input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LetterboxAnchor {
    TopLeft,
    #[serde(alias = "center")]
    Centre,
}

/// Channel order the model expects.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChannelOrder {
    Rgb,
    Bgr,
}

/// Execution providers that may be requested; any missing from the library falls back (warned).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExecutionProviderKind {
    Cpu,
    Cuda,
    Tensorrt,
}

/// Family conventions for the preprocessing keys a config leaves out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PreprocessDefaults {
    pub resize: ResizeMode,
    pub anchor: LetterboxAnchor,
    pub pad_value: f32,
    pub channel_order: ChannelOrder,
    pub scale: f32,
}

/// Model input size: one number (square) or `[width, height]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum InputSize {
    Square(u32),
    WidthHeight([u32; 2]),
}

impl InputSize {
    pub fn width_height(self) -> (usize, usize) {
        match self {
            InputSize::Square(n) => (n as usize, n as usize),
            InputSize::WidthHeight([w, h]) => (w as usize, h as usize),
        }
    }
}

/// How the model is run (`[runtime]` table).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeConfig {
    /// The ONNX Runtime shared library; absent: `ORT_DYLIB_PATH`, then the Python `onnxruntime`
    /// package (see [`super::session::locate_ort_library`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ort_library: Option<PathBuf>,
    /// Threads inside one operator (0 = ONNX Runtime's default, one per core).
    #[serde(default = "default_intra_op_threads")]
    pub intra_op_threads: usize,
    /// Tried in order; CPU is always the last resort.
    #[serde(default = "default_execution_providers")]
    pub execution_providers: Vec<ExecutionProviderKind>,
}

fn default_intra_op_threads() -> usize {
    2
}

fn default_execution_providers() -> Vec<ExecutionProviderKind> {
    vec![ExecutionProviderKind::Cpu]
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            ort_library: None,
            intra_op_threads: default_intra_op_threads(),
            execution_providers: default_execution_providers(),
        }
    }
}

/// A model description as written in TOML (`config/detectors/*.toml`).
///
/// Paths may use `${VAR}` or `${VAR:-default}`; a relative result is taken relative to the
/// config file's directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// The `.onnx` file.
    pub path: PathBuf,
    pub family: Family,
    /// Absent: taken from the model's (static) input shape.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_size: Option<InputSize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resize: Option<ResizeMode>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub letterbox_anchor: Option<LetterboxAnchor>,
    /// Padding value on the 0..255 scale (before normalisation).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pad_value: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub channel_order: Option<ChannelOrder>,
    /// Input = (v·scale − mean[c]) / std[c], v on the 0..255 scale, c in model channel order.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean: Option<[f32; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub std: Option<[f32; 3]>,
    /// Class names, one per line, in class-id order.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub classes: Option<PathBuf>,
    /// Detections scoring below this are dropped (per frame).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confidence_threshold: Option<f32>,
    #[serde(default = "default_nms_iou")]
    pub nms_iou: f32,
    /// Suppress overlapping boxes across classes too (default: per class).
    #[serde(default)]
    pub class_agnostic_nms: bool,
    /// Keep only these class names (empty: all).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub class_filter: Vec<String>,
    #[serde(default = "default_max_detections")]
    pub max_detections: usize,
    #[serde(default)]
    pub runtime: RuntimeConfig,
}

fn default_nms_iou() -> f32 {
    0.45
}

fn default_max_detections() -> usize {
    300
}

impl ModelConfig {
    /// A config with the family's defaults for everything but the model path.
    pub fn new(path: PathBuf, family: Family) -> Self {
        Self {
            path,
            family,
            input_size: None,
            resize: None,
            letterbox_anchor: None,
            pad_value: None,
            channel_order: None,
            scale: None,
            mean: None,
            std: None,
            classes: None,
            confidence_threshold: None,
            nms_iou: default_nms_iou(),
            class_agnostic_nms: false,
            class_filter: Vec::new(),
            max_detections: default_max_detections(),
            runtime: RuntimeConfig::default(),
        }
    }

    /// Parse TOML text; `base_dir` resolves relative paths (after `${VAR}` expansion).
    pub fn from_toml(text: &str, base_dir: &Path) -> Result<Self, String> {
        let mut cfg: ModelConfig = toml::from_str(text).map_err(|e| e.to_string())?;
        cfg.path = resolve_path(&cfg.path, base_dir)?;
        if let Some(c) = &cfg.classes {
            cfg.classes = Some(resolve_path(c, base_dir)?);
        }
        if let Some(l) = &cfg.runtime.ort_library {
            cfg.runtime.ort_library = Some(resolve_path(l, base_dir)?);
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Read and validate a config file.
    pub fn load(path: &Path) -> Result<Self, DetectError> {
        let text = std::fs::read_to_string(path).map_err(|e| DetectError::Config {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let base = path.parent().unwrap_or_else(|| Path::new("."));
        Self::from_toml(&text, base).map_err(|message| DetectError::Config {
            path: path.to_path_buf(),
            message,
        })
    }

    /// Check ranges that serde cannot.
    pub fn validate(&self) -> Result<(), String> {
        let unit = |name: &str, v: f32| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(format!("{name} = {v} must lie in [0, 1]"))
            }
        };
        unit("nms_iou", self.nms_iou)?;
        if let Some(t) = self.confidence_threshold {
            unit("confidence_threshold", t)?;
        }
        if let Some(size) = self.input_size {
            let (w, h) = size.width_height();
            if w == 0 || h == 0 || w > 8192 || h > 8192 {
                return Err(format!("input_size {w}x{h} must be 1 … 8192 on each side"));
            }
        }
        if let Some(s) = self.scale {
            if !(s.is_finite() && s != 0.0) {
                return Err(format!("scale = {s} must be finite and non-zero"));
            }
        }
        if let Some(std) = self.std {
            if std.iter().any(|s| !(s.is_finite() && *s != 0.0)) {
                return Err(format!("std = {std:?} must be finite and non-zero"));
            }
        }
        if self.max_detections == 0 {
            return Err("max_detections must be at least 1".into());
        }
        Ok(())
    }

    /// The confidence threshold in force (explicit, else the family default).
    pub fn confidence_threshold(&self) -> f32 {
        self.confidence_threshold
            .unwrap_or_else(|| self.family.default_confidence_threshold())
    }
}

/// Expand `${VAR}` / `${VAR:-default}` in a path and make it absolute against `base_dir`.
pub fn resolve_path(path: &Path, base_dir: &Path) -> Result<PathBuf, String> {
    let text = path
        .to_str()
        .ok_or_else(|| format!("path {} is not valid UTF-8", path.display()))?;
    let expanded = PathBuf::from(expand_env(text, |k| std::env::var(k).ok())?);
    Ok(if expanded.is_absolute() {
        expanded
    } else {
        base_dir.join(expanded)
    })
}

/// `${VAR}` and `${VAR:-default}` expansion with a lookup function (pure, testable).
pub fn expand_env(text: &str, lookup: impl Fn(&str) -> Option<String>) -> Result<String, String> {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(start) = rest.find("${") {
        out.push_str(&rest[..start]);
        let after = &rest[start + 2..];
        let end = after
            .find('}')
            .ok_or_else(|| format!("unclosed `${{` in {text:?}"))?;
        let inner = &after[..end];
        let (name, default) = match inner.split_once(":-") {
            Some((n, d)) => (n, Some(d)),
            None => (inner, None),
        };
        match lookup(name).filter(|v| !v.is_empty()) {
            Some(v) => out.push_str(&v),
            None => match default {
                Some(d) => out.push_str(d),
                None => {
                    return Err(format!(
                        "environment variable {name} (used in {text:?}) is not set"
                    ))
                }
            },
        }
        rest = &after[end + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Read a class-names file: one name per line, trailing blank lines ignored.
pub fn read_class_names(path: &Path) -> Result<Vec<String>, DetectError> {
    let text = std::fs::read_to_string(path).map_err(|e| DetectError::Config {
        path: path.to_path_buf(),
        message: format!("cannot read class names: {e}"),
    })?;
    let mut names: Vec<String> = text.lines().map(|l| l.trim().to_string()).collect();
    while names.last().is_some_and(|n| n.is_empty()) {
        names.pop();
    }
    if names.is_empty() {
        return Err(DetectError::Config {
            path: path.to_path_buf(),
            message: "class-names file is empty".into(),
        });
    }
    Ok(names)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minimal_config_takes_family_defaults() {
        let cfg =
            ModelConfig::from_toml("path = \"m.onnx\"\nfamily = \"yolox\"\n", Path::new("/cfg"))
                .unwrap();
        assert_eq!(cfg.path, PathBuf::from("/cfg/m.onnx"));
        assert_eq!(cfg.family, Family::Yolox);
        assert_eq!(cfg.confidence_threshold(), 0.3);
        assert_eq!(cfg.runtime.intra_op_threads, 2);
        assert_eq!(
            cfg.runtime.execution_providers,
            vec![ExecutionProviderKind::Cpu]
        );
    }

    #[test]
    fn full_config_parses() {
        let text = r#"
            path = "/abs/model.onnx"
            family = "yolov8"
            input_size = [640, 480]
            resize = "stretch"
            letterbox_anchor = "center"
            pad_value = 0
            channel_order = "bgr"
            scale = 0.00392156862
            mean = [0.485, 0.456, 0.406]
            std = [0.229, 0.224, 0.225]
            classes = "names.txt"
            confidence_threshold = 0.4
            nms_iou = 0.6
            class_filter = ["dog"]
            [runtime]
            intra_op_threads = 4
            execution_providers = ["cuda", "cpu"]
        "#;
        let cfg = ModelConfig::from_toml(text, Path::new("/base")).unwrap();
        assert_eq!(cfg.path, PathBuf::from("/abs/model.onnx"));
        assert_eq!(cfg.input_size.unwrap().width_height(), (640, 480));
        assert_eq!(cfg.letterbox_anchor, Some(LetterboxAnchor::Centre));
        assert_eq!(cfg.classes, Some(PathBuf::from("/base/names.txt")));
        assert_eq!(cfg.class_filter, vec!["dog".to_string()]);
        assert_eq!(cfg.runtime.intra_op_threads, 4);
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors() {
        let base = Path::new("/");
        let e = ModelConfig::from_toml("path = \"m\"\nfamily = \"yolox\"\nthreshold = 1\n", base)
            .unwrap_err();
        assert!(e.contains("threshold"), "{e}");
        let e = ModelConfig::from_toml("path = \"m\"\nfamily = \"yolo9000\"\n", base).unwrap_err();
        assert!(e.contains("yolo9000"), "{e}");
        let e = ModelConfig::from_toml("path = \"m\"\nfamily = \"yolox\"\nnms_iou = 2\n", base)
            .unwrap_err();
        assert!(e.contains("nms_iou"), "{e}");
        let e = ModelConfig::from_toml("path = \"m\"\nfamily = \"yolox\"\ninput_size = 0\n", base)
            .unwrap_err();
        assert!(e.contains("input_size"), "{e}");
    }

    #[test]
    fn env_expansion() {
        let lookup = |k: &str| (k == "A").then(|| "/data".to_string());
        assert_eq!(expand_env("${A}/x", lookup).unwrap(), "/data/x");
        assert_eq!(expand_env("${B:-../d}/x", lookup).unwrap(), "../d/x");
        assert_eq!(expand_env("${A:-../d}/x", lookup).unwrap(), "/data/x");
        assert_eq!(expand_env("plain", lookup).unwrap(), "plain");
        assert!(expand_env("${B}/x", lookup).unwrap_err().contains('B'));
        assert!(expand_env("${A", lookup).is_err());
    }
}

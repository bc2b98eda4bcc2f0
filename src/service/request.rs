//! The capture trigger (`POST /v1/captures`): parsing with field-naming errors, validation.

use serde::{Deserialize, Serialize};

use crate::acquire::{FocusRequest, Spacing, MAX_FRAMES};
use crate::config::Config;

/// A request error that names the offending field.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    pub field: String,
    pub message: String,
}

/// The body of `POST /v1/captures`; every field is optional (config supplies defaults).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaptureRequest {
    /// Number of frames over the focus range.
    pub frames: Option<usize>,
    pub focus_near_m: Option<f64>,
    pub focus_far_m: Option<f64>,
    pub spacing: Option<Spacing>,
    /// Explicit lens positions instead of a range.
    pub lens_positions_steps: Option<Vec<i64>>,
    pub exposure_us: Option<f64>,
    pub gain_db: Option<f64>,
    /// `direct` or `lightfield`.
    pub method: Option<String>,
    /// Class filter for the targets (class names); empty or absent: all classes.
    pub targets: Option<Vec<String>>,
    /// Which results to produce; absent: all.
    pub outputs: Option<Vec<Output>>,
}

/// Result files a capture may produce.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Output {
    Depth,
    Allfocus,
    Cloud,
    Targets,
}

/// A request with the config's defaults filled in and every value checked.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CapturePlan {
    pub focus: FocusRequest,
    pub exposure_us: f64,
    pub gain_db: f64,
    pub method: String,
    pub targets: Vec<String>,
    pub outputs: Vec<Output>,
}

fn err(field: &str, message: impl Into<String>) -> FieldError {
    FieldError {
        field: field.into(),
        message: message.into(),
    }
}

/// Parse JSON, naming the field at fault (`serde_path_to_error`).
pub fn parse(body: &[u8]) -> Result<CaptureRequest, FieldError> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(CaptureRequest::default());
    }
    let de = &mut serde_json::Deserializer::from_slice(body);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let field = if path == "." {
            // Unknown fields are reported at the parent; pull the name out of the message.
            let msg = inner.to_string();
            msg.split('`').nth(1).unwrap_or("").to_string()
        } else {
            path
        };
        err(&field, inner.to_string())
    })
}

impl CaptureRequest {
    /// Fill defaults from the config and check ranges; the first problem is reported.
    pub fn plan(&self, cfg: &Config) -> Result<CapturePlan, FieldError> {
        let focus = match &self.lens_positions_steps {
            Some(positions) => {
                for f in ["frames", "focus_near_m", "focus_far_m", "spacing"] {
                    let set = match f {
                        "frames" => self.frames.is_some(),
                        "focus_near_m" => self.focus_near_m.is_some(),
                        "focus_far_m" => self.focus_far_m.is_some(),
                        _ => self.spacing.is_some(),
                    };
                    if set {
                        return Err(err(
                            f,
                            "give either lens_positions_steps or a focus range, not both",
                        ));
                    }
                }
                if !(3..=MAX_FRAMES).contains(&positions.len()) {
                    return Err(err(
                        "lens_positions_steps",
                        format!("{} positions: use 3 … {MAX_FRAMES}", positions.len()),
                    ));
                }
                FocusRequest::Positions {
                    lens_positions_steps: positions.clone(),
                }
            }
            None => {
                let frames = self.frames.unwrap_or(cfg.capture.frames);
                if !(3..=MAX_FRAMES).contains(&frames) {
                    return Err(err("frames", format!("{frames}: use 3 … {MAX_FRAMES}")));
                }
                let near = self.focus_near_m.unwrap_or(cfg.capture.focus_near_m);
                let far = self.focus_far_m.unwrap_or(cfg.capture.focus_far_m);
                for (f, v) in [("focus_near_m", near), ("focus_far_m", far)] {
                    if !(v.is_finite() && v > 0.0) {
                        return Err(err(f, format!("{v} must be positive")));
                    }
                }
                if far <= near {
                    return Err(err(
                        "focus_far_m",
                        format!("{far} must exceed focus_near_m ({near})"),
                    ));
                }
                FocusRequest::Range {
                    focus_near_m: near,
                    focus_far_m: far,
                    frames,
                    spacing: self.spacing.unwrap_or(cfg.capture.spacing),
                }
            }
        };
        let exposure_us = self.exposure_us.unwrap_or(cfg.camera.exposure_us);
        if !(exposure_us.is_finite() && (1.0..=10_000_000.0).contains(&exposure_us)) {
            return Err(err(
                "exposure_us",
                format!("{exposure_us}: use 1 … 10000000"),
            ));
        }
        let gain_db = self.gain_db.unwrap_or(cfg.camera.gain_db);
        if !(gain_db.is_finite() && (0.0..=48.0).contains(&gain_db)) {
            return Err(err("gain_db", format!("{gain_db}: use 0 … 48")));
        }
        let method = self
            .method
            .clone()
            .unwrap_or_else(|| cfg.reconstruct.method.clone());
        if !matches!(method.as_str(), "direct" | "lightfield") {
            return Err(err(
                "method",
                format!("{method:?}: use \"direct\" or \"lightfield\""),
            ));
        }
        let targets = self.targets.clone().unwrap_or_default();
        if let Some(t) = targets.iter().find(|t| t.is_empty() || t.len() > 64) {
            return Err(err(
                "targets",
                format!("class name {t:?} must be 1 … 64 characters"),
            ));
        }
        let outputs = self.outputs.clone().unwrap_or_else(|| {
            vec![
                Output::Depth,
                Output::Allfocus,
                Output::Cloud,
                Output::Targets,
            ]
        });
        // Check the focus plan against the calibration now, so the client hears of it at once.
        let cal = cfg
            .calibration()
            .map_err(|e| err("calibration", e.to_string()))?;
        crate::acquire::plan(&focus, &cal).map_err(|e| {
            let field = if self.lens_positions_steps.is_some() {
                "lens_positions_steps"
            } else {
                "focus_near_m"
            };
            err(field, e.to_string())
        })?;
        Ok(CapturePlan {
            focus,
            exposure_us,
            gain_db,
            method,
            targets,
            outputs,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        Config::load_with_env(Some(std::path::Path::new("config/focusd.toml")), Vec::new()).unwrap()
    }

    #[test]
    fn parse_errors_name_the_field() {
        let e = parse(br#"{"frames": "many"}"#).unwrap_err();
        assert_eq!(e.field, "frames");
        let e = parse(br#"{"frame": 3}"#).unwrap_err();
        assert_eq!(e.field, "frame", "{e:?}");
        let e = parse(br#"{"outputs": ["depth", "hologram"]}"#).unwrap_err();
        assert!(e.field.starts_with("outputs"), "{e:?}");
        assert!(parse(b"{not json").is_err());
        assert_eq!(parse(b"").unwrap(), CaptureRequest::default());
    }

    #[test]
    fn defaults_and_ranges() {
        let cfg = cfg();
        let plan = CaptureRequest::default().plan(&cfg).unwrap();
        assert_eq!(plan.method, cfg.reconstruct.method);
        let bad = |json: &[u8]| parse(json).unwrap().plan(&cfg).unwrap_err().field;
        assert_eq!(bad(br#"{"frames": 2}"#), "frames");
        assert_eq!(bad(br#"{"exposure_us": 0}"#), "exposure_us");
        assert_eq!(bad(br#"{"gain_db": 100}"#), "gain_db");
        assert_eq!(bad(br#"{"method": "magic"}"#), "method");
        assert_eq!(
            bad(br#"{"focus_near_m": 2, "focus_far_m": 1}"#),
            "focus_far_m"
        );
        assert_eq!(bad(br#"{"focus_near_m": 0.01}"#), "focus_near_m");
        assert_eq!(
            bad(br#"{"lens_positions_steps": [100, 200]}"#),
            "lens_positions_steps"
        );
        assert_eq!(
            bad(br#"{"lens_positions_steps": [100, 200, 300], "frames": 3}"#),
            "frames"
        );
        assert!(parse(br#"{"lens_positions_steps": [100, 200, 400]}"#)
            .unwrap()
            .plan(&cfg)
            .is_ok());
    }
}

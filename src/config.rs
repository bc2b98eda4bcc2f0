//! Daemon configuration, layered: built-in defaults (`config/focusd.toml`, compiled in), then
//! `/etc/focusd/focusd.toml` or `--config FILE`, then `FOCUSD__SECTION__KEY` environment
//! variables. Every key is documented in `config/focusd.toml`; unknown keys are errors.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::acquire::{Calibration, CalibrationPoint, Spacing};

/// The shipped defaults, compiled in so a missing file still yields a complete config.
pub const DEFAULTS_TOML: &str = include_str!("../config/focusd.toml");
/// Where the daemon looks when no `--config` is given.
pub const SYSTEM_CONFIG: &str = "/etc/focusd/focusd.toml";
/// Environment prefix: `FOCUSD__SERVER__LISTEN=0.0.0.0:8740` sets `server.listen`.
pub const ENV_PREFIX: &str = "FOCUSD";

#[derive(Debug, Error)]
pub enum ConfigError {
    /// Parse or type errors; the message names the key.
    #[error("config: {0}")]
    Load(String),
    /// A value that parses but is not allowed.
    #[error("config: {key}: {reason}")]
    Invalid { key: String, reason: String },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub server: ServerConfig,
    pub storage: StorageConfig,
    pub servo: ServoConfig,
    pub camera: CameraConfig,
    pub capture: CaptureConfig,
    pub calibration: CalibrationConfig,
    pub reconstruct: ReconstructConfig,
    pub detect: DetectConfig,
    pub log: LogConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerConfig {
    pub listen: SocketAddr,
    /// Required (non-empty) when `listen` is not a loopback address.
    pub bearer_token: String,
    pub max_body_bytes: usize,
    /// Captures waiting beyond the one being acquired; more triggers get 429.
    pub queue_capacity: usize,
    /// Reconstructions running at once (the bounded worker pool).
    pub workers: usize,
    /// Host names (besides IP literals and `localhost`) the `Host` header may carry: a
    /// browser page on another name (DNS rebinding) is refused.
    pub allowed_hosts: Vec<String>,
    /// A request's headers must arrive within this (slow-header clients are cut off).
    pub header_timeout_ms: u64,
    /// A request's body must arrive within this.
    pub body_timeout_ms: u64,
    /// Connections open at once; more wait until one closes.
    pub max_connections: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StorageConfig {
    pub data_dir: PathBuf,
    /// Keep at most this many captures (oldest deleted first); 0 = no limit.
    pub retention_max_captures: usize,
    /// Keep at most this many bytes of captures; 0 = no limit.
    pub retention_max_bytes: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoConfig {
    pub port: PathBuf,
    pub baud: u32,
    pub move_timeout_ms: u64,
    pub settle_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// IP address (GigE Vision), serial number or user id; empty = the first camera found.
    pub device: String,
    pub exposure_us: f64,
    pub gain_db: f64,
    /// Mono8, Mono16, RGB8, BayerRG8, …
    pub pixel_format: String,
    /// GigE packet size in bytes; 0 = negotiate.
    pub packet_size: u32,
    pub frame_timeout_ms: u64,
    /// Bounded re-acquisitions of a failed or incomplete frame.
    pub max_reacquire: u32,
    /// Sensor geometry recorded in each stack (the camera does not report the lens).
    pub pixel_pitch_um: f64,
    pub focal_length_mm: f64,
    pub f_number: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaptureConfig {
    pub frames: usize,
    pub focus_near_m: f64,
    pub focus_far_m: f64,
    pub spacing: Spacing,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationConfig {
    pub points: Vec<CalibrationPoint>,
    /// A file written by `focusd calibrate`; when set it wins over `points`, and its measured
    /// breathing gives each captured frame its `scale`.
    #[serde(default)]
    pub file: PathBuf,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReconstructConfig {
    /// `direct` (fast depth from focus) or `lightfield` (the paper's path).
    pub method: String,
    /// `auto`, `image` or `optics` (`focusd reconstruct --registration`).
    pub registration: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectConfig {
    /// Model description TOML; empty = no detector (class-agnostic targets from depth).
    pub model_config: String,
    /// libonnxruntime.so; empty = `ORT_DYLIB_PATH`, then the Python `onnxruntime` package.
    pub ort_dylib_path: String,
    pub intra_threads: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogConfig {
    /// tracing `EnvFilter` syntax.
    pub level: String,
    /// `plain` or `json`.
    pub format: String,
}

impl Config {
    /// Load with the standard layering. `file`: `--config FILE` (must exist); `None` reads
    /// `/etc/focusd/focusd.toml` when present.
    pub fn load(file: Option<&Path>) -> Result<Self, ConfigError> {
        Self::load_with_env(file, std::env::vars())
    }

    /// As [`Config::load`], with the environment given explicitly (for tests).
    pub fn load_with_env(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, ConfigError> {
        use config::{File, FileFormat};
        let mut builder =
            config::Config::builder().add_source(File::from_str(DEFAULTS_TOML, FileFormat::Toml));
        builder = match file {
            Some(path) => {
                builder.add_source(File::from(path).format(FileFormat::Toml).required(true))
            }
            None => builder.add_source(
                File::from(Path::new(SYSTEM_CONFIG))
                    .format(FileFormat::Toml)
                    .required(false),
            ),
        };
        let env: config::Map<String, String> = env
            .into_iter()
            .filter(|(k, _)| k.starts_with(&format!("{ENV_PREFIX}__")))
            .collect();
        builder = builder.add_source(
            config::Environment::with_prefix(ENV_PREFIX)
                .prefix_separator("__")
                .separator("__")
                .try_parsing(true)
                .source(Some(env)),
        );
        let cfg: Config = builder
            .build()
            .and_then(|c| c.try_deserialize())
            .map_err(|e| ConfigError::Load(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks beyond types: ranges, the calibration, the token rule.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |key: &str, reason: String| {
            Err(ConfigError::Invalid {
                key: key.into(),
                reason,
            })
        };
        if !self.server.listen.ip().is_loopback() && self.server.bearer_token.trim().is_empty() {
            return bad(
                "server.bearer_token",
                format!(
                    "listening on {} (not loopback) requires a bearer token",
                    self.server.listen
                ),
            );
        }
        if self.server.workers == 0 {
            return bad("server.workers", "must be at least 1".into());
        }
        if self.server.max_body_bytes < 256 {
            return bad("server.max_body_bytes", "must be at least 256".into());
        }
        for (key, v) in [
            ("camera.exposure_us", self.camera.exposure_us),
            ("camera.pixel_pitch_um", self.camera.pixel_pitch_um),
            ("camera.focal_length_mm", self.camera.focal_length_mm),
            ("camera.f_number", self.camera.f_number),
            ("capture.focus_near_m", self.capture.focus_near_m),
            ("capture.focus_far_m", self.capture.focus_far_m),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(key, format!("{v} must be positive"));
            }
        }
        if self.servo.baud == 0 {
            return bad("servo.baud", "must be positive".into());
        }
        if !matches!(self.reconstruct.method.as_str(), "direct" | "lightfield") {
            return bad(
                "reconstruct.method",
                format!(
                    "{:?}: use \"direct\" or \"lightfield\"",
                    self.reconstruct.method
                ),
            );
        }
        if !matches!(
            self.reconstruct.registration.as_str(),
            "auto" | "image" | "optics"
        ) {
            return bad(
                "reconstruct.registration",
                format!(
                    "{:?}: use \"auto\", \"image\" or \"optics\"",
                    self.reconstruct.registration
                ),
            );
        }
        if !matches!(self.log.format.as_str(), "plain" | "json") {
            return bad(
                "log.format",
                format!("{:?}: use \"plain\" or \"json\"", self.log.format),
            );
        }
        self.calibration()?;
        Ok(())
    }

    /// The validated lens calibration: `calibration.file` where set, else the inline points.
    pub fn calibration(&self) -> Result<Calibration, ConfigError> {
        let file = &self.calibration.file;
        if !file.as_os_str().is_empty() {
            let invalid = |reason: String| ConfigError::Invalid {
                key: "calibration.file".into(),
                reason: format!("{}: {reason}", file.display()),
            };
            let text = std::fs::read_to_string(file).map_err(|e| invalid(e.to_string()))?;
            return crate::calibrate::CalibrationFile::from_toml(&text)
                .and_then(|f| f.calibration())
                .map_err(invalid);
        }
        Calibration::new(self.calibration.points.clone()).map_err(|e| ConfigError::Invalid {
            key: "calibration.points".into(),
            reason: e.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn no_env() -> Vec<(String, String)> {
        Vec::new()
    }

    #[test]
    fn shipped_defaults_load_and_validate() {
        let cfg = Config::load_with_env(Some(Path::new("config/focusd.toml")), no_env()).unwrap();
        assert!(cfg.server.listen.ip().is_loopback());
        assert!(cfg.calibration().is_ok());
    }

    #[test]
    fn file_then_environment_override_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.toml");
        std::fs::write(&path, "[servo]\nbaud = 57600\n[capture]\nframes = 9\n").unwrap();
        let env = vec![
            ("FOCUSD__CAPTURE__FRAMES".to_string(), "11".to_string()),
            ("UNRELATED".to_string(), "x".to_string()),
        ];
        let cfg = Config::load_with_env(Some(&path), env).unwrap();
        assert_eq!(cfg.servo.baud, 57600);
        assert_eq!(cfg.capture.frames, 11);
    }

    #[test]
    fn errors_name_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.toml");
        std::fs::write(&path, "[servo]\nbuad = 57600\n").unwrap();
        let err = Config::load_with_env(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.contains("buad"), "{err}");

        std::fs::write(&path, "[server]\nlisten = \"0.0.0.0:8740\"\n").unwrap();
        let err = Config::load_with_env(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.contains("server.bearer_token"), "{err}");

        std::fs::write(&path, "[camera]\nexposure_us = -5\n").unwrap();
        let err = Config::load_with_env(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.contains("camera.exposure_us"), "{err}");

        let env = vec![("FOCUSD__SERVO__BAUD".to_string(), "fast".to_string())];
        let err = Config::load_with_env(Some(&path), env)
            .unwrap_err()
            .to_string();
        assert!(err.contains("baud"), "{err}");

        let missing = dir.path().join("absent.toml");
        assert!(Config::load_with_env(Some(&missing), no_env()).is_err());
    }
}

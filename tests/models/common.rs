//! Helpers shared by the `tests/detect_*.rs` integration tests (included with `#[path]`).
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The shared third-party data folder, or None (with a message) when absent.
pub fn shared_data() -> Option<PathBuf> {
    let dir = std::env::var_os("FOCUSD_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    if dir.join("detectors").is_dir() {
        Some(dir)
    } else {
        eprintln!(
            "SKIP: shared test data not found at {} (set FOCUSD_SHARED_DATA)",
            dir.display()
        );
        None
    }
}

/// True when the ONNX Runtime library can be found the way the binary finds it.
pub fn ort_available() -> bool {
    match focusd::detect::session::locate_ort_library(None) {
        Ok(_) => true,
        Err(e) => {
            eprintln!("SKIP: {e}");
            false
        }
    }
}

/// The Python interpreter with `onnx` and `numpy`, or None (with a message).
pub fn python_with_onnx() -> Option<String> {
    let python = std::env::var("FOCUSD_PYTHON").unwrap_or_else(|_| "python3".to_string());
    let ok = Command::new(&python)
        .args(["-c", "import onnx, numpy"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if ok {
        Some(python)
    } else {
        eprintln!("SKIP: {python} with the `onnx` and `numpy` packages is needed (pip install onnx numpy)");
        None
    }
}

/// Build the tiny test models into `dir` (tests/models/make_models.py); false when skipped.
pub fn build_tiny_models(dir: &Path) -> bool {
    let Some(python) = python_with_onnx() else {
        return false;
    };
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/models/make_models.py");
    let out = Command::new(python)
        .arg(&script)
        .arg(dir)
        .output()
        .expect("run make_models.py");
    assert!(
        out.status.success(),
        "make_models.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    true
}

/// Run the focusd binary.
pub fn focusd<I, S>(args: I) -> Output
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    Command::new(env!("CARGO_BIN_EXE_focusd"))
        .args(args)
        .output()
        .expect("run focusd")
}

/// Run the focusd binary with extra environment variables.
pub fn focusd_env<I, S>(args: I, env: &[(&str, &str)]) -> Output
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_focusd"));
    cmd.args(args);
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().expect("run focusd")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).to_string()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// Parse `focusd detect --json` output.
pub fn detections(o: &Output) -> Vec<serde_json::Value> {
    assert!(
        o.status.success(),
        "focusd failed ({:?}):\n{}",
        o.status.code(),
        stderr(o)
    );
    serde_json::from_slice(&o.stdout).expect("detections JSON")
}

pub fn repo_path(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

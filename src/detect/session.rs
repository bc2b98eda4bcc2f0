//! ONNX Runtime: finding and loading the shared library (once per process), and one inference
//! session per model, created once and reused for every frame.
//!
//! The library is loaded with `ort::init_from` (never `ort::init`, which panics when the library
//! is missing). It is looked for, in order: the configured path (a model config's
//! `runtime.ort_library`, or the daemon's `detect.ort_dylib_path`), the `ORT_DYLIB_PATH`
//! environment variable, then the `capi/` folder of the Python `onnxruntime` package (asked of
//! `$FOCUSD_PYTHON`, the project's `.venv` above the binary, as `scripts/setup.sh` makes it,
//! then `python3` and `python`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;

use ort::environment::Environment;
use ort::session::Session;
use ort::value::TensorRef;

use super::config::{ExecutionProviderKind, RuntimeConfig};
use super::DetectError;

/// The environment variable naming the ONNX Runtime library.
pub const ORT_DYLIB_ENV: &str = "ORT_DYLIB_PATH";
/// The environment variable naming the Python interpreter asked for the `onnxruntime` package.
pub const PYTHON_ENV: &str = "FOCUSD_PYTHON";

/// Where the library path came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LibrarySource {
    Config,
    EnvVar,
    PythonPackage,
}

/// A located ONNX Runtime shared library.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OrtLibrary {
    pub path: PathBuf,
    pub source: LibrarySource,
}

/// Find the ONNX Runtime shared library (see the module docs for the order).
pub fn locate_ort_library(configured: Option<&Path>) -> Result<OrtLibrary, DetectError> {
    let explicit = |path: PathBuf, source, what: &str| {
        if path.is_file() {
            Ok(OrtLibrary { path, source })
        } else {
            Err(DetectError::OrtLibrary {
                path: path.clone(),
                message: format!("{what} names a file that does not exist"),
            })
        }
    };
    if let Some(p) = configured {
        return explicit(
            p.to_path_buf(),
            LibrarySource::Config,
            "the configured ONNX Runtime library",
        );
    }
    if let Some(p) = std::env::var_os(ORT_DYLIB_ENV).filter(|v| !v.is_empty()) {
        return explicit(PathBuf::from(p), LibrarySource::EnvVar, ORT_DYLIB_ENV);
    }
    let mut tried = vec![
        "configured path (detect.ort_dylib_path, or a model config's runtime.ort_library): not set"
            .to_string(),
        format!("{ORT_DYLIB_ENV} (not set)"),
    ];
    let mut pythons: Vec<String> = Vec::new();
    if let Ok(p) = std::env::var(PYTHON_ENV) {
        if !p.is_empty() {
            pythons.push(p);
        }
    }
    pythons.extend(project_venv_pythons());
    pythons.extend(["python3".to_string(), "python".to_string()]);
    for python in &pythons {
        match python_package_dir(python) {
            Ok(dir) => {
                let capi = dir.join("capi");
                match newest_library_in(&capi) {
                    Some(path) => {
                        return Ok(OrtLibrary {
                            path,
                            source: LibrarySource::PythonPackage,
                        })
                    }
                    None => tried.push(format!(
                        "{python}: onnxruntime package at {} has no shared library in capi/",
                        dir.display()
                    )),
                }
            }
            Err(why) => tried.push(format!("{python}: {why}")),
        }
    }
    Err(DetectError::OrtLibraryNotFound { tried })
}

/// The project's virtual environment (`.venv/bin/python`, made by `scripts/setup.sh`) in a
/// directory above the binary (`target/release/focusd` → the checkout), so a binary run
/// without `scripts/env.sh` still finds the library. Not the working directory: a daemon must
/// not run an interpreter that whoever owns its working directory put there.
fn project_venv_pythons() -> Vec<String> {
    let mut dirs: Vec<PathBuf> = Vec::new();
    if let Ok(exe) = std::env::current_exe() {
        dirs.extend(exe.ancestors().skip(1).take(4).map(Path::to_path_buf));
    }
    let mut out: Vec<String> = Vec::new();
    for d in dirs {
        let py = d.join(".venv/bin/python");
        let s = py.to_string_lossy().into_owned();
        if py.is_file() && !out.contains(&s) {
            out.push(s);
        }
    }
    out
}

/// Ask a Python interpreter where the `onnxruntime` package is (without importing it).
fn python_package_dir(python: &str) -> Result<PathBuf, String> {
    let out = Command::new(python)
        .args([
            "-c",
            "import importlib.util as u; s = u.find_spec('onnxruntime'); \
             print(s.submodule_search_locations[0] if s else '')",
        ])
        .output()
        .map_err(|e| format!("cannot run: {e}"))?;
    let text = String::from_utf8_lossy(&out.stdout).trim().to_string();
    if !out.status.success() || text.is_empty() {
        return Err("no `onnxruntime` package (pip install onnxruntime)".into());
    }
    Ok(PathBuf::from(text))
}

/// The ONNX Runtime library in a directory (the highest version when there are several).
pub fn newest_library_in(dir: &Path) -> Option<PathBuf> {
    let entries = std::fs::read_dir(dir).ok()?;
    let mut found: Vec<(Vec<u64>, PathBuf)> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let version = library_version(&name)?;
            Some((version, e.path()))
        })
        .collect();
    found.sort();
    found.pop().map(|(_, p)| p)
}

/// Version numbers in an ONNX Runtime library file name (`libonnxruntime.so.1.32.0` →
/// [1, 32, 0]); None for other files (provider libraries included).
fn library_version(name: &str) -> Option<Vec<u64>> {
    let rest = if let Some(r) = name.strip_prefix("libonnxruntime.so") {
        r.strip_prefix('.').unwrap_or(r)
    } else if let Some(r) = name.strip_prefix("libonnxruntime.") {
        r.strip_suffix(".dylib")?
    } else if name.eq_ignore_ascii_case("onnxruntime.dll") {
        ""
    } else {
        return None;
    };
    if rest.is_empty() {
        return Some(Vec::new());
    }
    rest.split('.').map(|p| p.parse().ok()).collect()
}

/// The process-wide ONNX Runtime environment and the library it was loaded from.
static ENVIRONMENT: Mutex<Option<(PathBuf, Environment)>> = Mutex::new(None);

/// Load ONNX Runtime (first call) and return the shared environment. A library can be loaded only
/// once per process; a later call naming another file gets the first one (logged).
pub fn environment(configured: Option<&Path>) -> Result<(PathBuf, Environment), DetectError> {
    let mut guard = ENVIRONMENT.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((path, env)) = guard.as_ref() {
        if let Some(c) = configured {
            if c != path {
                tracing::warn!(
                    loaded = %path.display(),
                    requested = %c.display(),
                    "ONNX Runtime is already loaded in this process; keeping the first library"
                );
            }
        }
        return Ok((path.clone(), env.clone()));
    }
    let lib = locate_ort_library(configured)?;
    let builder = ort::init_from(&lib.path).map_err(|e| DetectError::OrtLibrary {
        path: lib.path.clone(),
        message: e.to_string(),
    })?;
    let env = builder
        .with_name("focusd")
        .build()
        .map_err(|e| DetectError::OrtLibrary {
            path: lib.path.clone(),
            message: format!("cannot create the ONNX Runtime environment: {e}"),
        })?;
    tracing::debug!(library = %lib.path.display(), source = ?lib.source, "ONNX Runtime loaded");
    *guard = Some((lib.path.clone(), env.clone()));
    Ok((lib.path, env))
}

/// A model's input or output as the model declares it (`None` = symbolic dimension).
#[derive(Debug, Clone, PartialEq)]
pub struct TensorInfo {
    pub name: String,
    pub shape: Vec<Option<usize>>,
    /// Element type (`f32`, `u8`, …); None for non-tensors.
    pub element_type: Option<String>,
    pub is_float32: bool,
}

/// One loaded model; `run` reuses it for every frame.
pub struct InferenceSession {
    session: Session,
    pub input: TensorInfo,
    pub output: TensorInfo,
    /// The execution provider actually requested successfully (CPU when all others fell back).
    pub execution_provider: ExecutionProviderKind,
    pub library: PathBuf,
}

impl std::fmt::Debug for InferenceSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InferenceSession")
            .field("input", &self.input)
            .field("output", &self.output)
            .field("execution_provider", &self.execution_provider)
            .finish()
    }
}

fn ort_err(context: &str) -> impl Fn(ort::Error) -> DetectError + '_ {
    move |e| DetectError::Ort {
        context: context.to_string(),
        message: e.to_string(),
    }
}

fn tensor_info(outlet: &ort::value::Outlet) -> TensorInfo {
    let shape = outlet
        .dtype()
        .tensor_shape()
        .map(|s| {
            s.iter()
                .map(|&d| usize::try_from(d).ok().filter(|_| d >= 0))
                .collect()
        })
        .unwrap_or_default();
    TensorInfo {
        name: outlet.name().to_string(),
        shape,
        element_type: outlet.dtype().tensor_type().map(|t| t.to_string()),
        is_float32: outlet.dtype().tensor_type() == Some(ort::value::TensorElementType::Float32),
    }
}

impl InferenceSession {
    /// Load `model_path` with the runtime settings: threads and execution providers (tried in
    /// order; one the library lacks, or that fails to register, falls back with a warning).
    pub fn new(model_path: &Path, runtime: &RuntimeConfig) -> Result<Self, DetectError> {
        if !model_path.is_file() {
            return Err(DetectError::Model {
                path: model_path.to_path_buf(),
                message: "no such file".into(),
            });
        }
        let (library, env) = environment(runtime.ort_library.as_deref())?;
        let mut builder = Session::builder(&env).map_err(ort_err("session options"))?;
        if runtime.intra_op_threads > 0 {
            builder = builder
                .with_intra_threads(runtime.intra_op_threads)
                .map_err(|e| DetectError::Ort {
                    context: "intra-op threads".into(),
                    message: e.to_string(),
                })?;
        }
        let mut chosen = ExecutionProviderKind::Cpu;
        for &kind in &runtime.execution_providers {
            match register_provider(builder, kind) {
                Ok((b, true)) => {
                    builder = b;
                    chosen = kind;
                    break;
                }
                Ok((b, false)) => builder = b,
                Err(e) => return Err(e),
            }
        }
        let session = builder
            .commit_from_file(model_path)
            .map_err(|e| DetectError::Model {
                path: model_path.to_path_buf(),
                message: e.to_string(),
            })?;
        let input = match session.inputs() {
            [one] => tensor_info(one),
            other => {
                return Err(DetectError::Model {
                    path: model_path.to_path_buf(),
                    message: format!("expected one image input, the model has {}", other.len()),
                })
            }
        };
        let output =
            session
                .outputs()
                .first()
                .map(tensor_info)
                .ok_or_else(|| DetectError::Model {
                    path: model_path.to_path_buf(),
                    message: "the model has no output".into(),
                })?;
        for (what, t) in [("input", &input), ("output", &output)] {
            if !t.is_float32 {
                return Err(DetectError::Model {
                    path: model_path.to_path_buf(),
                    message: format!(
                        "{what} {:?} is {}, only float32 models are supported",
                        t.name,
                        t.element_type.as_deref().unwrap_or("not a tensor")
                    ),
                });
            }
        }
        Ok(Self {
            session,
            input,
            output,
            execution_provider: chosen,
            library,
        })
    }

    /// Run the model on one NCHW f32 input; returns the first output's shape and values.
    pub fn run(
        &mut self,
        input: &[f32],
        shape: [usize; 4],
    ) -> Result<(Vec<usize>, Vec<f32>), DetectError> {
        let tensor = TensorRef::from_array_view((shape, input)).map_err(ort_err("input tensor"))?;
        let outputs = self
            .session
            .run(ort::inputs![tensor])
            .map_err(ort_err("inference"))?;
        let value = &outputs[0];
        let (out_shape, data) = value
            .try_extract_tensor::<f32>()
            .map_err(ort_err("output (expected a float32 tensor)"))?;
        let dims = out_shape
            .iter()
            .map(|&d| usize::try_from(d).unwrap_or(0))
            .collect();
        Ok((dims, data.to_vec()))
    }
}

/// Try to add one execution provider; `Ok((builder, false))` when it fell back (warned).
fn register_provider(
    builder: ort::session::builder::SessionBuilder,
    kind: ExecutionProviderKind,
) -> Result<(ort::session::builder::SessionBuilder, bool), DetectError> {
    use ort::ep::{self, ExecutionProvider};
    let (available, dispatch, name) = match kind {
        ExecutionProviderKind::Cpu => return Ok((builder, true)),
        ExecutionProviderKind::Cuda => (
            ep::CUDA::is_available(),
            ep::CUDA::default().build().error_on_failure(),
            "CUDA",
        ),
        ExecutionProviderKind::Tensorrt => (
            ep::TensorRT::is_available(),
            ep::TensorRT::default().build().error_on_failure(),
            "TensorRT",
        ),
    };
    match available {
        Ok(true) => {}
        Ok(false) => {
            tracing::warn!("{name} execution provider requested, but this ONNX Runtime library does not have it; falling back");
            return Ok((builder, false));
        }
        Err(e) => {
            tracing::warn!("cannot list ONNX Runtime execution providers ({e}); {name} skipped");
            return Ok((builder, false));
        }
    }
    match builder.with_execution_providers([dispatch]) {
        Ok(b) => Ok((b, true)),
        Err(e) => {
            tracing::warn!("{name} execution provider failed to register ({e}); falling back");
            Ok((e.recover(), false))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn library_names_and_versions() {
        assert_eq!(
            library_version("libonnxruntime.so.1.32.0"),
            Some(vec![1, 32, 0])
        );
        assert_eq!(library_version("libonnxruntime.so"), Some(vec![]));
        assert_eq!(
            library_version("libonnxruntime.1.20.1.dylib"),
            Some(vec![1, 20, 1])
        );
        assert_eq!(library_version("libonnxruntime_providers_shared.so"), None);
        assert_eq!(library_version("libonnxruntime.so.1.x"), None);
        assert_eq!(library_version("README"), None);
    }

    #[test]
    fn newest_library_wins() {
        let dir = tempfile::tempdir().unwrap();
        for name in [
            "libonnxruntime.so.1.9.0",
            "libonnxruntime.so.1.31.1",
            "libonnxruntime_providers_shared.so",
        ] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        assert_eq!(
            newest_library_in(dir.path()).unwrap(),
            dir.path().join("libonnxruntime.so.1.31.1")
        );
        assert_eq!(newest_library_in(&dir.path().join("missing")), None);
    }

    #[test]
    fn configured_library_that_does_not_exist_is_an_error() {
        let e = locate_ort_library(Some(Path::new("/nonexistent/libonnxruntime.so"))).unwrap_err();
        assert!(
            e.to_string().contains("/nonexistent/libonnxruntime.so"),
            "{e}"
        );
    }
}

//! Bad input to `focusd detect`: clear messages and exit status 2 (1 for a missing ONNX Runtime
//! library, which is the installation's fault), never a panic.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

#[path = "models/common.rs"]
mod common;

use common::*;
use focusd::imageio::{write_png, Image};

fn no_panic(o: &std::process::Output) {
    let err = stderr(o);
    assert!(!err.contains("panicked"), "{err}");
}

fn good_image(dir: &std::path::Path) -> std::path::PathBuf {
    let p = dir.join("ok.png");
    write_png(
        &p,
        &Image::from_u8(16, 16, 3, vec![90; 16 * 16 * 3]).unwrap(),
    )
    .unwrap();
    p
}

#[test]
fn corrupt_onnx_file_is_a_clear_error() {
    if !ort_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("broken.onnx");
    std::fs::write(&model, b"\x08\x07this is not a protobuf model at all").unwrap();
    let image = good_image(dir.path());
    let o = focusd([
        "detect",
        "--model",
        model.to_str().unwrap(),
        "--family",
        "yolox",
        "--image",
        image.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("broken.onnx"), "{err}");
    no_panic(&o);
}

#[test]
fn undecodable_image_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let image = dir.path().join("garbage.jpg");
    std::fs::write(&image, b"\xff\xd8\xff\xe0 truncated jpeg").unwrap();
    let o = focusd([
        "detect",
        "--model",
        "/nonexistent/model.onnx",
        "--family",
        "yolox",
        "--image",
        image.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.contains("garbage.jpg") && err.contains("decode"),
        "{err}"
    );
    no_panic(&o);
}

#[test]
fn missing_model_file_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let image = good_image(dir.path());
    let o = focusd([
        "detect",
        "--model",
        "/nonexistent/model.onnx",
        "--family",
        "yolov8",
        "--image",
        image.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.contains("/nonexistent/model.onnx") && err.contains("no such file"),
        "{err}"
    );
}

#[test]
fn missing_or_bogus_ort_library_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let image = good_image(dir.path());
    let model = dir.path().join("m.onnx");
    std::fs::write(&model, b"not used").unwrap();
    let args = [
        "detect",
        "--model",
        model.to_str().unwrap(),
        "--family",
        "yolox",
        "--image",
        image.to_str().unwrap(),
    ];
    let o = focusd_env(
        args,
        &[("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so.1.32.0")],
    );
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.contains("/nonexistent/libonnxruntime.so.1.32.0") && err.contains("ORT_DYLIB_PATH"),
        "{err}"
    );
    no_panic(&o);
    // A file that is not a shared library.
    let fake = dir.path().join("libonnxruntime.so");
    std::fs::write(&fake, b"not an ELF file").unwrap();
    let o = focusd_env(args, &[("ORT_DYLIB_PATH", fake.to_str().unwrap())]);
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.contains("ONNX Runtime library") && err.contains("libonnxruntime.so"),
        "{err}"
    );
    no_panic(&o);
}

#[test]
fn no_model_configured_is_said_so() {
    let dir = tempfile::tempdir().unwrap();
    let image = good_image(dir.path());
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_focusd"))
        .args(["detect", "--image", image.to_str().unwrap()])
        .env_remove("FOCUSD_MODEL_CONFIG")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("no detector model configured"),
        "{}",
        stderr(&o)
    );
    // --model without --family: a usage error (clap's status 2).
    let o = focusd([
        "detect",
        "--model",
        "m.onnx",
        "--image",
        image.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--family"), "{}", stderr(&o));
}

#[test]
fn bad_model_config_names_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let image = good_image(dir.path());
    let cfg = dir.path().join("m.toml");
    for (text, needle) in [
        (
            "path = \"m.onnx\"\nfamily = \"yolox\"\nthreshhold = 0.3\n",
            "threshhold",
        ),
        ("path = \"m.onnx\"\nfamily = \"yolo9\"\n", "yolo9"),
        (
            "path = \"m.onnx\"\nfamily = \"yolox\"\nconfidence_threshold = 3\n",
            "confidence_threshold",
        ),
        (
            "path = \"${FOCUSD_NO_SUCH_VAR}/m.onnx\"\nfamily = \"yolox\"\n",
            "FOCUSD_NO_SUCH_VAR",
        ),
    ] {
        std::fs::write(&cfg, text).unwrap();
        let o = focusd([
            "detect",
            "--model-config",
            cfg.to_str().unwrap(),
            "--image",
            image.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2), "{text}");
        let err = stderr(&o);
        assert!(
            err.contains("m.toml") && err.contains(needle),
            "{text}: {err}"
        );
    }
}

//! Each decoder end to end (image file → focusd detect → JSON) on tiny ONNX models with fixed
//! weights built by tests/models/make_models.py, against detections that script computes
//! independently (numpy, float64) from the same weights: boxes and scores to 1e-4.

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
use serde_json::Value;

fn f(v: &Value) -> f64 {
    v.as_f64().expect("number")
}

/// Write the uniform test image a case describes.
fn write_case_image(case: &Value, path: &std::path::Path) {
    let img = &case["image"];
    let (w, h) = (
        img["width"].as_u64().unwrap() as usize,
        img["height"].as_u64().unwrap() as usize,
    );
    let channels = img["channels"].as_u64().unwrap() as usize;
    let values: Vec<u64> = if channels == 1 {
        vec![img["value"].as_u64().unwrap()]
    } else {
        img["rgb"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect()
    };
    let n = w * h;
    let image = if img["bit_depth"].as_u64() == Some(16) {
        let data = (0..n)
            .flat_map(|_| values.iter().map(|&v| v as u16))
            .collect();
        Image::from_u16(w, h, channels, data)
    } else {
        let data = (0..n)
            .flat_map(|_| values.iter().map(|&v| v as u8))
            .collect();
        Image::from_u8(w, h, channels, data)
    }
    .unwrap();
    write_png(path, &image).unwrap();
}

fn setup() -> Option<(tempfile::TempDir, Value)> {
    if !ort_available() {
        return None;
    }
    let dir = tempfile::tempdir().unwrap();
    if !build_tiny_models(dir.path()) {
        return None;
    }
    let cases: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("cases.json")).unwrap())
            .unwrap();
    Some((dir, cases))
}

#[test]
fn every_decoder_matches_the_independent_reference() {
    let Some((dir, all)) = setup() else { return };
    let cases = all["cases"].as_array().unwrap();
    assert!(cases.len() >= 8);
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let image = dir.path().join(format!("{name}.png"));
        write_case_image(case, &image);
        let size = case["input_size"].as_array().unwrap();
        let mut args = vec![
            "detect".to_string(),
            "--model".into(),
            case["model"].as_str().unwrap().into(),
            "--family".into(),
            case["family"].as_str().unwrap().into(),
            "--input-size".into(),
            format!("{}x{}", size[0], size[1]),
            "--threshold".into(),
            f(&case["threshold"]).to_string(),
            "--image".into(),
            image.to_string_lossy().into(),
            "--json".into(),
        ];
        let classes = case["classes"].as_str();
        if let Some(c) = classes {
            args.extend(["--classes".to_string(), c.to_string()]);
        }
        let got = detections(&focusd(&args));
        let want = case["expected"].as_array().unwrap();
        assert_eq!(
            got.len(),
            want.len(),
            "{name}: got {got:#?}\nwant {want:#?}"
        );
        let stem = std::path::Path::new(case["model"].as_str().unwrap())
            .file_stem()
            .unwrap()
            .to_string_lossy()
            .trim_start_matches("tiny_")
            .to_string();
        let mut max_err = 0f64;
        for (g, w) in got.iter().zip(want) {
            let id = w["class_id"].as_u64().unwrap();
            assert_eq!(g["class_id"].as_u64(), Some(id), "{name}: {g} vs {w}");
            let class = match classes {
                Some(_) => format!("{stem}_class{id}"),
                None => format!("class_{id}"),
            };
            assert_eq!(g["class"].as_str(), Some(class.as_str()), "{name}");
            assert!(
                (f(&g["score"]) - f(&w["score"])).abs() < 1e-4,
                "{name}: score {g} vs {w}"
            );
            for k in 0..4 {
                let (a, b) = (f(&g["box"][k]), f(&w["box"][k]));
                assert!(
                    (a - b).abs() < 1e-4,
                    "{name}: box[{k}] {a} vs {b}\n{g}\n{w}"
                );
                max_err = max_err.max((a - b).abs());
            }
        }
        eprintln!(
            "{name}: {} detection(s), largest box error {max_err:.2e} px",
            got.len()
        );
    }
}

#[test]
fn output_shape_that_fits_no_decoder_is_a_clear_error() {
    let Some((dir, all)) = setup() else { return };
    let image = dir.path().join("img.png");
    write_png(
        &image,
        &Image::from_u8(64, 64, 3, vec![100; 64 * 64 * 3]).unwrap(),
    )
    .unwrap();
    let bad = all["bad_shape_model"].as_str().unwrap();
    for family in ["yolox", "yolov5", "yolov8", "fastestdet"] {
        let o = focusd(
            ["detect", "--model", bad, "--family", family, "--image"]
                .iter()
                .copied()
                .chain([image.to_str().unwrap()]),
        );
        assert_eq!(o.status.code(), Some(2), "{family}: {}", stderr(&o));
        let err = stderr(&o);
        assert!(
            err.contains("[1, 3, 4]") && err.contains(&format!("fits no {family} decoder")),
            "{family}: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
    }
    // A valid YOLOv8 head named as YOLOX is refused, not silently misread.
    let v8 = dir.path().join("tiny_yolov8.onnx");
    let o = focusd([
        "detect",
        "--model",
        v8.to_str().unwrap(),
        "--family",
        "yolox",
        "--image",
        image.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("fits no yolox decoder"),
        "{}",
        stderr(&o)
    );
    // A class list disagreeing with the output is refused too.
    let names = dir.path().join("two.names");
    std::fs::write(&names, "a\nb\n").unwrap();
    let o = focusd([
        "detect",
        "--model",
        v8.to_str().unwrap(),
        "--family",
        "yolov8",
        "--classes",
        names.to_str().unwrap(),
        "--image",
        image.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("[1, 4+2, N]"), "{}", stderr(&o));
}

#[test]
fn input_size_disagreeing_with_the_model_is_an_error() {
    let Some((dir, _)) = setup() else { return };
    let image = dir.path().join("img.png");
    write_png(&image, &Image::from_u8(8, 8, 1, vec![0; 64]).unwrap()).unwrap();
    let o = focusd([
        "detect",
        "--model",
        dir.path().join("tiny_yolox.onnx").to_str().unwrap(),
        "--family",
        "yolox",
        "--input-size",
        "416",
        "--image",
        image.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("416x416 disagrees"), "{}", stderr(&o));
    // A model taking uint8 input is refused up front.
    let o = focusd([
        "detect",
        "--model",
        dir.path().join("uint8_input.onnx").to_str().unwrap(),
        "--family",
        "yolov8",
        "--image",
        image.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("only float32 models"), "{}", stderr(&o));
}

/// A model config file (relative paths from the file's folder) with a GPU provider the CPU-only
/// library lacks: it falls back to CPU with a warning and gives the same detections.
#[test]
fn model_config_file_and_execution_provider_fallback() {
    let Some((dir, all)) = setup() else { return };
    let case = all["cases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "yolox_same_size")
        .unwrap()
        .clone();
    let image = dir.path().join("cfg_case.png");
    write_case_image(&case, &image);
    let cfg = dir.path().join("tiny_yolox.toml");
    std::fs::write(
        &cfg,
        "path = \"tiny_yolox.onnx\"\nfamily = \"yolox\"\nclasses = \"yolox.names\"\n\
         confidence_threshold = 0.3\n[runtime]\nintra_op_threads = 1\n\
         execution_providers = [\"tensorrt\", \"cuda\", \"cpu\"]\n",
    )
    .unwrap();
    let o = focusd([
        "detect",
        "--model-config",
        cfg.to_str().unwrap(),
        "--image",
        image.to_str().unwrap(),
        "--json",
    ]);
    let got = detections(&o);
    let want = case["expected"].as_array().unwrap();
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(want) {
        assert_eq!(g["class_id"], w["class_id"]);
        assert!((f(&g["score"]) - f(&w["score"])).abs() < 1e-4);
    }
    let providers = std::process::Command::new(python_with_onnx().unwrap())
        .args([
            "-c",
            "import onnxruntime as o; print(o.get_available_providers())",
        ])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).to_string())
        .unwrap_or_default();
    if providers.contains("CPUExecutionProvider") && !providers.contains("CUDAExecutionProvider") {
        let err = stderr(&o);
        assert!(
            err.contains("TensorRT execution provider requested"),
            "{err}"
        );
        assert!(err.contains("CUDA execution provider requested"), "{err}");
    }
}

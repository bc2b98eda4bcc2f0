//! The shared COCO detectors (yolox_nano, FastestDet) on the shared photos, through the example
//! configs in config/detectors/. Skips with a message when the data or ONNX Runtime is absent.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

#[path = "models/common.rs"]
mod common;

use std::collections::HashMap;
use std::path::Path;

use common::*;
use serde_json::Value;

/// (photo, model) → [(class, box)].
type Reference = HashMap<(String, String), Vec<(String, [f64; 4])>>;

/// Reference detections per (photo, model) from REFERENCE_DETECTIONS_scout_run.txt.
fn reference(data: &Path) -> Reference {
    let text = std::fs::read_to_string(data.join("detectors/REFERENCE_DETECTIONS_scout_run.txt"))
        .unwrap_or_default();
    let mut out = Reference::new();
    let (mut photo, mut model) = (String::new(), String::new());
    for line in text.lines().map(str::trim) {
        if let Some(p) = line.strip_prefix("===") {
            photo = p.trim().to_string();
        } else if line.starts_with('[') && line.ends_with(']') {
            model = line.trim_matches(['[', ']']).to_string();
        } else if let Some((head, b)) = line.split_once('[') {
            let class = head
                .split_whitespace()
                .next()
                .unwrap_or_default()
                .to_string();
            let v: Vec<f64> = b
                .trim_end_matches(']')
                .split(',')
                .filter_map(|s| s.trim().parse().ok())
                .collect();
            if v.len() == 4 {
                out.entry((photo.clone(), model.clone()))
                    .or_default()
                    .push((class, [v[0], v[1], v[2], v[3]]));
            }
        }
    }
    out
}

fn iou(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)
}

fn boxed(d: &Value) -> [f64; 4] {
    std::array::from_fn(|k| d["box"][k].as_f64().unwrap())
}

fn same_class(a: &str, b: &str) -> bool {
    let vehicle = |c: &str| c == "car" || c == "truck";
    a == b || (vehicle(a) && vehicle(b))
}

fn run(data: &Path, config: &str, photo: &str) -> Vec<Value> {
    let o = focusd_env(
        [
            "detect",
            "--model-config",
            repo_path(config).to_str().unwrap(),
            "--image",
            data.join("photos").join(photo).to_str().unwrap(),
            "--json",
        ],
        &[("FOCUSD_SHARED_DATA", data.to_str().unwrap())],
    );
    detections(&o)
}

fn count(dets: &[Value], class: &str) -> usize {
    dets.iter().filter(|d| d["class"] == class).count()
}

fn check_model(model: &str, config: &str) {
    let Some(data) = shared_data() else { return };
    if !ort_available() {
        return;
    }
    let dog = run(&data, config, "yolox_assets_dog.jpg");
    assert!(count(&dog, "dog") >= 1, "{model}: no dog in {dog:#?}");
    assert!(
        count(&dog, "bicycle") >= 1,
        "{model}: no bicycle in {dog:#?}"
    );
    assert!(
        count(&dog, "truck") + count(&dog, "car") >= 1,
        "{model}: no truck/car in {dog:#?}"
    );
    let bus = run(&data, config, "ultralytics_bus.jpg");
    assert!(count(&bus, "bus") >= 1, "{model}: no bus in {bus:#?}");
    assert!(
        count(&bus, "person") >= 3,
        "{model}: fewer than 3 people in {bus:#?}"
    );

    // Every detection of the reference decode is found again, same class, IoU ≥ 0.5.
    let reference = reference(&data);
    let mut checked = 0;
    for ((photo, m), refs) in &reference {
        if m != model || !data.join("photos").join(photo).is_file() {
            continue;
        }
        let dets = run(&data, config, photo);
        for (class, b) in refs {
            let best = dets
                .iter()
                .filter(|d| same_class(d["class"].as_str().unwrap(), class))
                .map(|d| iou(&boxed(d), b))
                .fold(0.0, f64::max);
            assert!(
                best >= 0.5,
                "{model} {photo}: {class} {b:?} found at IoU {best:.2} only in {dets:#?}"
            );
            checked += 1;
        }
    }
    eprintln!("{model}: {checked} reference detections matched");
    assert!(
        checked >= 6 || reference.is_empty(),
        "{model}: reference file not parsed"
    );
}

#[test]
fn yolox_nano_finds_the_photo_objects() {
    check_model("yolox_nano", "config/detectors/yolox_nano.toml");
}

#[test]
fn fastestdet_finds_the_photo_objects() {
    check_model("fastestdet", "config/detectors/fastestdet.toml");
}

#[test]
fn bench_prints_latency_figures() {
    let Some(data) = shared_data() else { return };
    if !ort_available() {
        return;
    }
    let o = focusd_env(
        [
            "detect",
            "--model-config",
            repo_path("config/detectors/fastestdet.toml")
                .to_str()
                .unwrap(),
            "--image",
            data.join("photos/yolox_assets_dog.jpg").to_str().unwrap(),
            "--bench",
            "3",
        ],
        &[("FOCUSD_SHARED_DATA", data.to_str().unwrap())],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["runs"], 3);
    assert_eq!(v["input_size"], serde_json::json!([352, 352]));
    assert_eq!(v["intra_op_threads"], 2);
    let (min, median, max) = (
        v["min_ms"].as_f64().unwrap(),
        v["median_ms"].as_f64().unwrap(),
        v["max_ms"].as_f64().unwrap(),
    );
    assert!(0.0 < min && min <= median && median <= max, "{v}");
    assert!(v["median_inference_ms"].as_f64().unwrap() <= max);
    assert!(v["detections"].as_u64().unwrap() >= 3);
}

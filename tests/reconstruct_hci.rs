//! HCI "antinous" round trip through the public CLI: build a shift-and-add focal stack from
//! the 81 views (library builder), reconstruct, evaluate. Skips when the data is absent.
//!
//! Full-size measurement (the closing note's numbers):
//! `FOCUSD_HCI_OUT=/tmp/hci cargo test --release --test reconstruct_hci -- --ignored --nocapture`

use std::path::{Path, PathBuf};
use std::process::Command;

use focusd::reconstruct::hci::{self, HciStackOptions};

fn shared_data() -> PathBuf {
    std::env::var_os("FOCUSD_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
}

fn hci_dir() -> Option<PathBuf> {
    let d = shared_data().join("hci4d_antinous");
    if d.join("input_Cam040.png").exists() {
        Some(d)
    } else {
        eprintln!(
            "skipping: {} not found (set FOCUSD_SHARED_DATA)",
            d.display()
        );
        None
    }
}

fn focusd(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_focusd"))
        .args(args)
        .output()
        .expect("run focusd");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn reconstruct_and_eval(stack: &Path, out: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "reconstruct",
        stack.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let (code, _, err) = focusd(&args);
    assert_eq!(code, 0, "{err}");
    let (code, json, err) = focusd(&[
        "eval",
        out.to_str().unwrap(),
        "--truth",
        stack.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&json).expect("eval prints JSON")
}

#[test]
fn hci_crop_round_trip_direct_beats_naive_sml() {
    let Some(src) = hci_dir() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let stack = tmp.path().join("stack");
    let opts = HciStackOptions {
        disparities: hci::linspace(-3.3, 2.8, 10),
        crop: Some([200, 180, 96, 96]),
        truth_views_per_side: 0,
    };
    hci::build_stack(&src, &stack, &opts).unwrap();
    let (code, out, err) = focusd(&["stack", "check", stack.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    let ours = reconstruct_and_eval(&stack, &tmp.path().join("direct"), &[]);
    let naive = reconstruct_and_eval(
        &stack,
        &tmp.path().join("naive"),
        &[
            "--no-regularise",
            "--focus-measure",
            "sml",
            "--peak-fit",
            "parabola",
            "--window-radius",
            "1",
        ],
    );
    let mse = |v: &serde_json::Value| v["disparity"]["mse_x100"].as_f64().unwrap();
    let bad = |v: &serde_json::Value| v["disparity"]["badpix_0_07"].as_f64().unwrap();
    eprintln!(
        "direct: {}\nnaive: {}",
        ours["disparity"], naive["disparity"]
    );
    assert!(
        mse(&ours) < mse(&naive),
        "{} vs {}",
        mse(&ours),
        mse(&naive)
    );
    assert!(bad(&ours) < bad(&naive));
    for f in [
        "depth_m.pfm",
        "depth_mm.png",
        "confidence.png",
        "depth_preview.png",
        "allfocus.png",
        "cloud.ply",
        "report.json",
    ] {
        assert!(tmp.path().join("direct").join(f).exists(), "{f}");
    }
    // All-in-focus close to the centre view and not below the oracle by more than 0.5 dB.
    let af = &ours["allfocus"];
    assert!(
        af["psnr_db"].as_f64().unwrap() > af["oracle_psnr_db"].as_f64().unwrap() - 0.5,
        "{af}"
    );
}

#[test]
#[ignore = "full-size measurement; run in release"]
fn hci_full_measurement() {
    let Some(src) = hci_dir() else { return };
    let base = std::env::var_os("FOCUSD_HCI_OUT")
        .map(PathBuf::from)
        .unwrap_or_else(|| std::env::temp_dir().join("focusd_hci"));
    let stack = base.join("stack");
    if !stack.join("stack.toml").exists() {
        let opts = HciStackOptions {
            disparities: hci::linspace(-3.3, 2.8, 10),
            crop: None,
            truth_views_per_side: 5,
        };
        hci::build_stack(&src, &stack, &opts).unwrap();
    }
    let runs: Vec<(&str, Vec<&str>)> = vec![
        (
            "naive_sml",
            vec![
                "--no-regularise",
                "--focus-measure",
                "sml",
                "--peak-fit",
                "parabola",
                "--window-radius",
                "1",
            ],
        ),
        ("direct", vec![]),
        (
            "lightfield",
            vec![
                "--method",
                "lightfield",
                "--views",
                "5",
                "--view-spacing",
                "0.111111111",
                "--write-views",
            ],
        ),
    ];
    for (name, extra) in runs {
        let v = reconstruct_and_eval(&stack, &base.join(name), &extra);
        println!("{name}: {}", serde_json::to_string(&v).unwrap());
    }
}

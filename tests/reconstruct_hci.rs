//! HCI "antinous" round trip through the public CLI: build a shift-and-add focal stack from
//! the 81 views (library builder), reconstruct, evaluate. Skips when the data is absent.
//!
//! Full-size measurement (the closing note's numbers):
//! `FOCUSD_HCI_OUT=/tmp/hci cargo test --release --test reconstruct_hci -- --ignored --nocapture`

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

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

/// The issue's 10-slice stack (d0 evenly over [−3.3, 2.8]) of a crop, in `tmp/stack`.
fn crop_stack(src: &Path, tmp: &Path, crop: [usize; 4], truth_views_per_side: usize) -> PathBuf {
    let stack = tmp.join("stack");
    let opts = HciStackOptions {
        disparities: hci::linspace(-3.3, 2.8, 10),
        crop: Some(crop),
        truth_views_per_side,
    };
    hci::build_stack(src, &stack, &opts).unwrap();
    stack
}

#[test]
fn hci_crop_round_trip_direct_beats_naive_sml() {
    let Some(src) = hci_dir() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let stack = crop_stack(&src, tmp.path(), [200, 180, 96, 96], 0);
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

/// Light-field path over the whole 9×9 aperture (the views the stack averages), views written.
fn lightfield_9x9(iterations: &str) -> Vec<&str> {
    vec![
        "--method",
        "lightfield",
        "--views",
        "9",
        "--write-views",
        "--iterations",
        iterations,
    ]
}

/// The light-field round trip (issue: mean view PSNR ≥ FBP + 2 dB and ≥ the centre view
/// everywhere + 2 dB), on a crop. The stack averages all 9×9 views, so the model reconstructs
/// all 81 (the views tile the aperture) and is scored on the truth's inner 5×5.
#[test]
fn hci_crop_lightfield_beats_fbp_and_centre_view() {
    let Some(src) = hci_dir() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let stack = crop_stack(&src, tmp.path(), [160, 160, 160, 160], 5);
    let run = |name: &str, iterations: &str| {
        let v = reconstruct_and_eval(&stack, &tmp.path().join(name), &lightfield_9x9(iterations));
        v["lightfield"].clone()
    };
    let fbp = run("fbp", "0");
    let lw = run("landweber", "8");
    eprintln!("fbp: {fbp}\nlandweber: {lw}");
    let mean = |v: &serde_json::Value| v["mean_view_psnr_db_off_centre"].as_f64().unwrap();
    let trivial = lw["centre_view_everywhere_mean_psnr_db"].as_f64().unwrap();
    assert_eq!(lw["views"].as_array().unwrap().len(), 25, "{lw}");
    assert!(
        mean(&lw) >= mean(&fbp) + 2.0,
        "{} vs FBP {}",
        mean(&lw),
        mean(&fbp)
    );
    assert!(
        mean(&lw) >= trivial + 2.0,
        "{} vs centre view {trivial}",
        mean(&lw)
    );
}

/// Issue 11's bounds on `antinous` (the issue's 10 slices, the whole 512×512 view): the direct
/// path's disparity MSE×100 ≤ 20 and BadPix(0.07) ≤ 25 % (14.6 and 24.7 % measured; 32.4 and
/// 27.2 % before the occlusion rims), all-in-focus above the per-pixel oracle.
#[test]
fn hci_full_direct_meets_the_issue_bounds() {
    let Some(src) = hci_dir() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let stack = tmp.path().join("stack");
    let opts = HciStackOptions {
        disparities: hci::linspace(-3.3, 2.8, 10),
        crop: None,
        truth_views_per_side: 0,
    };
    hci::build_stack(&src, &stack, &opts).unwrap();
    let v = reconstruct_and_eval(&stack, &tmp.path().join("direct"), &[]);
    let d = &v["disparity"];
    eprintln!("direct: {d}");
    assert!(d["mse_x100"].as_f64().unwrap() <= 20.0, "{d}");
    assert!(d["badpix_0_07"].as_f64().unwrap() <= 25.0, "{d}");
    let af = &v["allfocus"];
    assert!(
        af["psnr_db"].as_f64().unwrap() >= af["oracle_psnr_db"].as_f64().unwrap(),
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
            "lightfield_5x5_inner",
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
    let mut runs = runs;
    // The whole 9×9 aperture (what the stack averages), scored on the inner 5×5: PSNR per
    // iteration from FBP (0) to the paper's 8.
    const ITERATIONS: [&str; 9] = ["0", "1", "2", "3", "4", "5", "6", "7", "8"];
    for it in ITERATIONS {
        runs.push((it, lightfield_9x9(it)));
    }
    for (name, extra) in runs {
        let dir = if name.len() == 1 {
            format!("lightfield_9x9_it{name}")
        } else {
            name.to_string()
        };
        let v = reconstruct_and_eval(&stack, &base.join(&dir), &extra);
        println!("{dir}: {}", serde_json::to_string(&v).unwrap());
    }
}

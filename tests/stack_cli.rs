//! `focusd stack check` and `focusd reconstruct` through the real binary.

use std::path::Path;
use std::process::Command;

use focusd::imageio::{self, Image};
use focusd::stack::{CameraManifest, FrameManifest, Manifest};

fn focusd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_focusd"))
}

fn write_stack(dir: &Path, n: usize) -> Manifest {
    let (w, h) = (8usize, 6usize);
    let mut frames = Vec::new();
    for i in 0..n {
        let file = format!("f{i}.png");
        let img = Image::from_u16(w, h, 3, vec![(i * 1000) as u16; w * h * 3]).unwrap();
        imageio::write_png(&dir.join(&file), &img).unwrap();
        frames.push(FrameManifest {
            file: file.into(),
            focus_distance_m: 2.0 - 0.5 * i as f64,
            scale: None,
            lens_position_steps: Some(i as i64 * 10),
            exposure_us: None,
            gain_db: None,
        });
    }
    let m = Manifest {
        schema: 1,
        camera: CameraManifest {
            width_px: w as u32,
            height_px: h as u32,
            pixel_pitch_um: 4.54,
            focal_length_mm: 25.0,
            f_number: 1.6,
            principal_point_px: None,
        },
        truth: None,
        frames,
    };
    m.write(dir).unwrap();
    m
}

#[test]
fn check_prints_a_summary_for_a_good_stack() {
    let dir = tempfile::tempdir().unwrap();
    write_stack(dir.path(), 3);
    let out = focusd()
        .args(["stack", "check"])
        .arg(dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("frames: 3 (16-bit, 3 channel(s))"),
        "{stdout}"
    );
    assert!(stdout.contains("focus 1.000 … 2.000 m"), "{stdout}");

    let out = focusd()
        .args(["stack", "check", "--json"])
        .arg(dir.path())
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frames"].as_array().unwrap().len(), 3);
    assert_eq!(v["reference"], 2);
    assert_eq!(v["ok"], true);
}

#[test]
fn check_exits_2_and_names_every_problem() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = write_stack(dir.path(), 3);
    m.frames[1].focus_distance_m = m.frames[0].focus_distance_m;
    m.frames[2].file = "gone.png".into();
    m.write(dir.path()).unwrap();
    let out = focusd()
        .args(["stack", "check"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("same focus_distance_m"), "{stderr}");
    assert!(stderr.contains("gone.png"), "{stderr}");

    // Unknown key, named.
    let text = std::fs::read_to_string(dir.path().join("stack.toml")).unwrap();
    std::fs::write(
        dir.path().join("stack.toml"),
        text.replace("f_number", "fnumber"),
    )
    .unwrap();
    let out = focusd()
        .args(["stack", "check"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("fnumber"));

    // Not a stack at all.
    let out = focusd()
        .args(["stack", "check", "/nonexistent/stack"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/stack"));
    // With --json the answer is JSON on stdout, also when there is no stack.
    let out = focusd()
        .args(["stack", "check", "--json", "/nonexistent/stack"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ok"], false);
    assert!(
        v["error"].as_str().unwrap().contains("/nonexistent/stack"),
        "{v}"
    );
}

#[test]
fn corrupt_frame_is_reported_not_panicked() {
    let dir = tempfile::tempdir().unwrap();
    write_stack(dir.path(), 4);
    let bytes = std::fs::read(dir.path().join("f2.png")).unwrap();
    std::fs::write(dir.path().join("f2.png"), &bytes[..bytes.len() / 2]).unwrap();
    let out = focusd()
        .args(["stack", "check"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("f2.png") && !stderr.contains("panicked"),
        "{stderr}"
    );
}

#[test]
fn eval_with_a_truth_of_the_wrong_size_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = write_stack(dir.path(), 3);
    // Truth depth of the right size, all-in-focus truth of another size.
    imageio::write_pfm(
        &dir.path().join("truth_depth_m.pfm"),
        &imageio::FloatMap {
            width: 8,
            height: 6,
            channels: 1,
            data: vec![1.5; 48],
        },
    )
    .unwrap();
    let small = Image::from_u16(4, 3, 3, vec![30000; 36]).unwrap();
    imageio::write_png(&dir.path().join("truth_allfocus.png"), &small).unwrap();
    m.truth = Some(focusd::stack::TruthManifest {
        depth_m: Some("truth_depth_m.pfm".into()),
        allfocus: Some("truth_allfocus.png".into()),
        disparity_px: None,
    });
    m.write(dir.path()).unwrap();
    let out_dir = dir.path().join("out");
    let out = focusd()
        .arg("reconstruct")
        .arg(dir.path())
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = focusd()
        .arg("eval")
        .arg(&out_dir)
        .arg("--truth")
        .arg(dir.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("all-in-focus image is 4x3"), "{err}");
}

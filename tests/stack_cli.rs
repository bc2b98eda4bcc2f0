//! `focusd stack check` and `focusd reconstruct` through the real binary.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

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
            focus_distance_m: Some(2.0 - 0.5 * i as f64),
            focus_index: None,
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

/// A 3-frame stack in `dir` with a truth (depth 1.5 m everywhere, the all-in-focus image
/// `allfocus`), reconstructed into `dir/out`, which it returns.
fn reconstructed_with_truth(dir: &Path, allfocus: &Image) -> std::path::PathBuf {
    let mut m = write_stack(dir, 3);
    imageio::write_pfm(
        &dir.join("truth_depth_m.pfm"),
        &imageio::FloatMap {
            width: 8,
            height: 6,
            channels: 1,
            data: vec![1.5; 48],
        },
    )
    .unwrap();
    imageio::write_png(&dir.join("truth_allfocus.png"), allfocus).unwrap();
    m.truth = Some(focusd::stack::TruthManifest {
        depth_m: Some("truth_depth_m.pfm".into()),
        allfocus: Some("truth_allfocus.png".into()),
        disparity_px: None,
    });
    m.write(dir).unwrap();
    let out_dir = dir.join("out");
    let out = focusd()
        .arg("reconstruct")
        .arg(dir)
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out_dir
}

#[test]
fn eval_with_a_truth_of_the_wrong_size_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    // Truth depth of the right size, all-in-focus truth of another size.
    let small = Image::from_u16(4, 3, 3, vec![30000; 36]).unwrap();
    let out_dir = reconstructed_with_truth(dir.path(), &small);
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

#[test]
fn eval_scores_another_tools_allfocus_image_against_the_same_truth() {
    let dir = tempfile::tempdir().unwrap();
    let truth = Image::from_u16(8, 6, 3, (0..144).map(|v| v * 400).collect()).unwrap();
    let out_dir = reconstructed_with_truth(dir.path(), &truth);
    let eval = |extra: &[&Path]| {
        let mut cmd = focusd();
        cmd.arg("eval").arg(&out_dir).arg("--truth").arg(dir.path());
        for p in extra {
            cmd.arg("--compare-allfocus").arg(p);
        }
        cmd.output().unwrap()
    };
    // A frame scores what the report says the reference frame alone scores; the truth itself
    // is exact (infinite PSNR, null in JSON).
    let (f0, t) = (
        dir.path().join("f0.png"),
        dir.path().join("truth_allfocus.png"),
    );
    let out = eval(&[&f0, &t]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let af = &v["allfocus"];
    let compared = af["compared"].as_array().unwrap();
    assert_eq!(compared.len(), 2, "{af}");
    assert_eq!(compared[0]["file"], f0.display().to_string());
    let frame_db = compared[0]["psnr_db"].as_f64().unwrap();
    let reference_db = af["reference_frame_psnr_db"].as_f64().unwrap();
    assert!((frame_db - reference_db).abs() < 1e-9, "{af}");
    assert!(compared[1]["psnr_db"].is_null(), "{af}");
    assert!(
        (compared[1]["ssim"].as_f64().unwrap() - 1.0).abs() < 1e-9,
        "{af}"
    );
    // An image of another size, or no image at all: exit 2, naming the file.
    let small = dir.path().join("small.png");
    imageio::write_png(&small, &Image::from_u16(4, 3, 3, vec![0; 36]).unwrap()).unwrap();
    for bad in [small, dir.path().join("absent.tif")] {
        let out = eval(&[&bad]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains(&*bad.display().to_string()), "{err}");
    }
}

/// Bare frames with no manifest, named the way a camera names them (`shot_0` … `shot_10`,
/// farthest focus first, so name order sweeps far → near): a floor receding from the bottom of
/// the view (0.6 m) to the top (2.2 m), lens breathing as the thin lens predicts.
fn bare_frames(dir: &Path) -> (focusd::reconstruct::synth::Synth, Vec<f64>) {
    use focusd::reconstruct::synth::{focus_sweep, render, SynthSpec};
    let (w, h) = (160usize, 120usize);
    let focus = focus_sweep(0.5, 2.5, 11);
    let depth: Vec<f32> = (0..w * h)
        .map(|i| {
            let up = 1.0 - (i / w) as f64 / (h - 1) as f64;
            (1.0 / (1.0 / 0.6 + up * (1.0 / 2.2 - 1.0 / 0.6))) as f32
        })
        .collect();
    let spec = SynthSpec {
        width: w,
        height: h,
        channels: 3,
        focal_length_mm: 25.0,
        f_number: 1.6,
        pixel_pitch_um: 12.0,
        focus_distances_m: focus.clone(),
        seed: 7,
        uniform_blur: false,
        noise: 0.002,
    };
    let s = render(&spec, depth);
    // Frames are near → far; shot_0 is the farthest.
    let n = s.source.frames.len();
    for (i, img) in s.source.frames.iter().enumerate() {
        imageio::write_png(&dir.join(format!("shot_{}.png", n - 1 - i)), img).unwrap();
    }
    (s, focus)
}

fn median(mut v: Vec<f32>) -> f32 {
    v.retain(|x| x.is_finite());
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

#[test]
fn stack_init_makes_an_order_only_or_a_metric_stack_from_bare_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("photos");
    std::fs::create_dir(&dir).unwrap();
    let (synth, focus) = bare_frames(&dir);
    let run = |args: &[&str]| {
        let o = focusd().args(args).output().unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        (o.status.code(), text)
    };
    let d = dir.to_str().unwrap();

    // PNGs carry no EXIF: every missing camera field is named with its flag, nothing written.
    let (code, text) = run(&["stack", "init", d]);
    assert_eq!(code, Some(2), "{text}");
    for flag in ["--pixel-pitch-um", "--focal-length-mm", "--f-number"] {
        assert!(text.contains(flag), "{text}");
    }
    assert!(!dir.join("stack.toml").exists());
    // Nor with --out: nothing is linked or made before everything checked out.
    let elsewhere = tmp.path().join("elsewhere");
    let (code, _) = run(&["stack", "init", d, "--out", elsewhere.to_str().unwrap()]);
    assert_eq!(code, Some(2));
    assert!(!elsewhere.exists());

    // Order-only: the images tell the sweep runs far → near (the floor and the breathing).
    let camera = [
        "--pixel-pitch-um",
        "12",
        "--focal-length-mm",
        "25",
        "--f-number",
        "1.6",
    ];
    let (code, text) = run(&[&["stack", "init", d][..], &camera].concat());
    assert_eq!(code, Some(0), "{text}");
    assert!(
        text.contains("sweep direction from the images: far → near"),
        "{text}"
    );
    let m = Manifest::from_toml(&std::fs::read_to_string(dir.join("stack.toml")).unwrap()).unwrap();
    let names: Vec<String> = m
        .frames
        .iter()
        .map(|f| f.file.display().to_string())
        .collect();
    assert_eq!(names[..3], ["shot_0.png", "shot_1.png", "shot_2.png"]);
    assert_eq!(names[10], "shot_10.png", "natural order");
    assert_eq!(
        m.frames[0].focus_index,
        Some(10.0),
        "shot_0 is the farthest"
    );
    assert!(m.frames.iter().all(|f| f.focus_distance_m.is_none()));

    // Relative depth: each pixel's place in the sweep, against the truth's.
    let out = tmp.path().join("relative");
    let o = out.to_str().unwrap();
    let (code, text) = run(&["reconstruct", d, "--out", o]);
    assert_eq!(code, Some(0), "{text}");
    assert!(out.join("depth_index.pfm").exists() && out.join("allfocus.png").exists());
    for absent in ["depth_m.pfm", "depth_mm.png", "cloud.ply"] {
        assert!(!out.join(absent).exists(), "{absent}");
    }
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["depth_units"], "focus_index");
    let index = imageio::read_pfm(&out.join("depth_index.pfm"))
        .unwrap()
        .data;
    let dioptres: Vec<f64> = focus.iter().map(|z| 1.0 / z).collect();
    let step = dioptres[0] - dioptres[1];
    let err: Vec<f32> = index
        .iter()
        .zip(&synth.depth_m)
        .map(|(&k, &z)| (k - ((dioptres[0] - 1.0 / z as f64) / step) as f32).abs())
        .collect();
    let med = median(err);
    eprintln!("order-only: median |focus index error| {med:.3} frames");
    assert!(med < 0.3, "{med}");

    // What needs metres says so; a relative cloud on request.
    let (code, text) = run(&["eval", o, "--truth", d]);
    assert_eq!(code, Some(2), "{text}");
    assert!(text.contains("relative depth"), "{text}");
    let (code, text) = run(&["reconstruct", d, "--out", o, "--method", "lightfield"]);
    assert_eq!(code, Some(2), "{text}");
    assert!(text.contains("order-only"), "{text}");
    let (code, text) = run(&["reconstruct", d, "--out", o, "--relative-cloud"]);
    assert_eq!(code, Some(0), "{text}");
    assert!(out.join("cloud.ply").exists());

    // A manifest is not replaced without --force; with a focus range the stack is metric.
    let (code, text) = run(&[&["stack", "init", d][..], &camera].concat());
    assert_eq!(code, Some(2), "{text}");
    assert!(text.contains("--force"), "{text}");
    let range = ["--focus-near-m", "0.5", "--focus-far-m", "2.5", "--force"];
    let (code, text) = run(&[&["stack", "init", d][..], &camera, &range].concat());
    assert_eq!(code, Some(0), "{text}");
    let m = Manifest::from_toml(&std::fs::read_to_string(dir.join("stack.toml")).unwrap()).unwrap();
    for f in &m.frames {
        let k: usize = f.file.to_str().unwrap()[5..]
            .trim_end_matches(".png")
            .parse()
            .unwrap();
        let expect = focus[10 - k];
        let z = f.focus_distance_m.unwrap();
        assert!(
            (z - expect).abs() < 1e-9,
            "{}: {z} against {expect}",
            f.file.display()
        );
    }
    // Into the same OUT as the relative run: its files of the other kind go.
    let (code, text) = run(&["reconstruct", d, "--out", o]);
    assert_eq!(code, Some(0), "{text}");
    assert!(!out.join("depth_index.pfm").exists() && out.join("depth_mm.png").exists());
    let depth = imageio::read_pfm(&out.join("depth_m.pfm")).unwrap().data;
    let rel: Vec<f32> = depth
        .iter()
        .zip(&synth.depth_m)
        .map(|(&e, &t)| (e - t).abs() / t)
        .collect();
    let med = median(rel);
    eprintln!("metric: median AbsRel {:.2} %", 100.0 * med);
    assert!(med < 0.03, "{med}");
}

/// 16-bit frames stay 16-bit through `stack init` and `reconstruct`; a folder with an odd frame
/// and no camera fields gets every problem in one answer.
#[test]
fn stack_init_keeps_16_bit_frames_and_names_every_problem_at_once() {
    use focusd::reconstruct::synth::{focus_sweep, render, slanted_plane, SynthSpec};
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("photos16");
    std::fs::create_dir(&dir).unwrap();
    let (w, h) = (96usize, 64usize);
    let spec = SynthSpec {
        width: w,
        height: h,
        channels: 1,
        focal_length_mm: 25.0,
        f_number: 1.6,
        pixel_pitch_um: 12.0,
        focus_distances_m: focus_sweep(0.5, 2.5, 6),
        seed: 3,
        uniform_blur: false,
        noise: 0.002,
    };
    let s = render(&spec, slanted_plane(w, h, 0.6, 2.0));
    for (i, img) in s.source.frames.iter().enumerate() {
        let deep = Image::from_f32(w, h, 1, &img.to_f32(), 16).unwrap();
        imageio::write_png(&dir.join(format!("f{i}.png")), &deep).unwrap();
    }
    let odd = Image::from_u8(w + 2, h, 3, vec![9; (w + 2) * h * 3]).unwrap();
    imageio::write_png(&dir.join("odd.png"), &odd).unwrap();
    let d = dir.to_str().unwrap();
    let o = focusd().args(["stack", "init", d]).output().unwrap();
    let text = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{text}");
    for needle in [
        "--pixel-pitch-um",
        "--f-number",
        "odd.png",
        "98x64",
        "--exclude",
    ] {
        assert!(text.contains(needle), "{needle}: {text}");
    }
    let camera = [
        "--pixel-pitch-um",
        "12",
        "--focal-length-mm",
        "25",
        "--f-number",
        "1.6",
        "--exclude",
        "odd.png",
        "--sweep",
        "near-to-far",
    ];
    let o = focusd()
        .args(["stack", "init", d])
        .args(camera)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = tmp.path().join("out16");
    let o = focusd()
        .args(["reconstruct", d, "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let af = image::open(out.join("allfocus.png")).unwrap();
    assert_eq!(af.color(), image::ColorType::L16);
}

#[test]
fn reconstruct_runs_a_job_file_and_streams_json_progress() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("photos");
    std::fs::create_dir(&dir).unwrap();
    bare_frames(&dir);
    let d = dir.to_str().unwrap();
    let init = focusd()
        .args([
            "stack",
            "init",
            d,
            "--pixel-pitch-um",
            "12",
            "--focal-length-mm",
            "25",
        ])
        .args([
            "--f-number",
            "1.6",
            "--focus-near-m",
            "0.5",
            "--focus-far-m",
            "2.5",
        ])
        .output()
        .unwrap();
    assert!(init.status.success(), "{init:?}");
    let job = tmp.path().join("job.json");
    std::fs::write(
        &job,
        r#"{"params": {"direct": {"window_radius": 3}}, "min_confidence": 0.4,
            "targets": "depth", "outputs": ["depth", "targets"]}"#,
    )
    .unwrap();
    let out = tmp.path().join("out");
    let run = |job: &Path| {
        focusd()
            .args(["reconstruct", d, "--out", out.to_str().unwrap(), "--job"])
            .arg(job)
            .args(["--progress", "json"])
            .output()
            .unwrap()
    };
    let o = run(&job);
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // Every stdout line is an event: progress through the stages, then done.
    let events: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l:?}: {e}")))
        .collect();
    let stages: std::collections::BTreeSet<&str> = events
        .iter()
        .filter(|e| e["event"] == "progress")
        .filter_map(|e| e["stage"].as_str())
        .collect();
    assert!(
        stages.contains("load frames") && stages.contains("focus measure"),
        "{stages:?}"
    );
    let last = events.last().unwrap();
    assert_eq!(last["event"], "done", "{last}");
    // The job's settings were used, and only its outputs written.
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["parameters"]["direct"]["window_radius"], 3);
    assert_eq!(report["cloud"]["min_confidence"], 0.4);
    assert!(out.join("depth_m.pfm").is_file() && out.join("targets.json").is_file());
    assert!(!out.join("allfocus.png").exists() && !out.join("cloud.ply").exists());
    let targets = focusd::products::TargetsDoc::load(&out.join("targets.json")).unwrap();
    assert_eq!(targets.source, focusd::products::TargetOrigin::Depth);

    // A value out of range: exit 2, the error event names the field.
    std::fs::write(&job, r#"{"params": {"direct": {"window_radius": 0}}}"#).unwrap();
    let o = run(&job);
    assert_eq!(o.status.code(), Some(2));
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    let last: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(last["event"], "error");
    assert_eq!(last["input"], true);
    assert!(
        last["message"]
            .as_str()
            .unwrap()
            .contains("params.direct.window_radius"),
        "{last}"
    );
    // An unknown field: the same.
    std::fs::write(&job, r#"{"params": {"direct": {"radius": 3}}}"#).unwrap();
    let o = run(&job);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stdout).contains("radius"));
    // The flags say it in their own words; --job and a flag it replaces do not mix.
    let o = focusd()
        .args(["reconstruct", d, "--out", out.to_str().unwrap()])
        .args(["--window-radius", "0"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--window-radius"));
    let o = focusd()
        .args(["reconstruct", d, "--out", out.to_str().unwrap(), "--job"])
        .arg(&job)
        .args(["--method", "lightfield"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--method"));
}

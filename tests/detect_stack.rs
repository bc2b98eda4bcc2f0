//! `focusd detect --stack`: the merge across a stack with known magnification, on frames made
//! from a real photo (each frame = the photo magnified about the principal point by its
//! `scale`, all but one slightly blurred), and the class-agnostic depth fallback.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

#[path = "models/common.rs"]
mod common;

use std::path::Path;
use std::process::Command;

use common::*;
use focusd::imageio::{read_image, write_pfm, write_png, FloatMap, Image};
use serde_json::Value;

/// Bilinear sample of an 8-bit RGB image at (x, y), clamped at the borders.
fn sample(img: &[u8], w: usize, h: usize, x: f64, y: f64, c: usize) -> f64 {
    let x = x.clamp(0.0, (w - 1) as f64);
    let y = y.clamp(0.0, (h - 1) as f64);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let p = |xx: usize, yy: usize| img[(yy * w + xx) * 3 + c] as f64;
    (p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx) * (1.0 - fy)
        + (p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx) * fy
}

/// The photo as seen by a frame of magnification `s`: frame pixel q shows reference pixel
/// p = pp + (q − pp)/s; `blur` > 0 averages a (2·blur+1)² neighbourhood (defocus).
fn make_frame(photo: &[u8], w: usize, h: usize, s: f64, blur: i64) -> Vec<u8> {
    let pp = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let mut out = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut acc = 0.0;
                let mut n = 0.0;
                for dy in -blur..=blur {
                    for dx in -blur..=blur {
                        let qx = x as f64 + dx as f64;
                        let qy = y as f64 + dy as f64;
                        acc += sample(
                            photo,
                            w,
                            h,
                            pp.0 + (qx - pp.0) / s,
                            pp.1 + (qy - pp.1) / s,
                            c,
                        );
                        n += 1.0;
                    }
                }
                out[(y * w + x) * 3 + c] = (acc / n).round() as u8;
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

fn boxed(v: &Value) -> [f64; 4] {
    std::array::from_fn(|k| v[k].as_f64().unwrap())
}

/// (class, box in its frame's pixels, box mapped to the reference frame).
type FrameBox = (String, [f64; 4], [f64; 4]);

fn write_manifest(dir: &Path, w: usize, h: usize, frames: &[(String, f64, Option<f64>)]) {
    let mut text = format!(
        "schema = 1\n\n[camera]\nwidth_px = {w}\nheight_px = {h}\npixel_pitch_um = 3.45\n\
         focal_length_mm = 16.0\nf_number = 2.8\n"
    );
    for (file, focus, scale) in frames {
        text.push_str(&format!(
            "\n[[frames]]\nfile = \"{file}\"\nfocus_distance_m = {focus}\n"
        ));
        if let Some(s) = scale {
            text.push_str(&format!("scale = {s}\n"));
        }
    }
    std::fs::write(dir.join("stack.toml"), text).unwrap();
}

#[test]
fn stack_merges_into_one_target_per_object_despite_magnification() {
    let Some(data) = shared_data() else { return };
    if !ort_available() {
        return;
    }
    let photo_path = data.join("photos/yolox_assets_dog.jpg");
    let photo = read_image(&photo_path).unwrap();
    let (w, h) = (photo.width, photo.height);
    let focusd::imageio::PixelData::U8(pixels) = &photo.data else {
        panic!("8-bit photo expected")
    };
    let dir = tempfile::tempdir().unwrap();
    // Near → far: the nearest-focused frame is the most magnified; frame 2 is the sharp one.
    let scales = [1.12, 1.09, 1.06, 1.03, 1.0];
    let focus_m = [0.5, 0.6, 0.8, 1.2, 2.0];
    let mut frames = Vec::new();
    for (i, (&s, &f)) in scales.iter().zip(&focus_m).enumerate() {
        let blur = if i == 2 {
            0
        } else {
            1 + (i as i64 - 2).abs() / 2
        };
        let img = Image::from_u8(w, h, 3, make_frame(pixels, w, h, s, blur)).unwrap();
        let file = format!("frame_{i}.png");
        write_png(&dir.path().join(&file), &img).unwrap();
        frames.push((file, f, Some(s)));
    }
    write_manifest(dir.path(), w, h, &frames);

    let config = repo_path("config/detectors/yolox_nano.toml");
    let env = [("FOCUSD_SHARED_DATA", data.to_str().unwrap())];
    // The objects in reference-frame pixels: the detector on the photo itself.
    let truth = detections(&focusd_env(
        [
            "detect",
            "--model-config",
            config.to_str().unwrap(),
            "--image",
            photo_path.to_str().unwrap(),
            "--json",
        ],
        &env,
    ));
    let o = focusd_env(
        [
            "detect",
            "--model-config",
            config.to_str().unwrap(),
            "--stack",
            dir.path().to_str().unwrap(),
            "--json",
        ],
        &env,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let out: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(out["source"], "detector");
    assert_eq!(out["reference_frame"], 4);
    let targets = out["targets"].as_array().unwrap();
    for class in ["dog", "bicycle"] {
        assert_eq!(
            targets.iter().filter(|t| t["class"] == class).count(),
            1,
            "{class}: {targets:#?}"
        );
    }
    let vehicles = targets
        .iter()
        .filter(|t| t["class"] == "car" || t["class"] == "truck")
        .count();
    assert_eq!(vehicles, 1, "{targets:#?}");
    assert_eq!(targets.len(), 3, "{targets:#?}");

    for t in targets {
        let class = t["class"].as_str().unwrap();
        let union = boxed(&t["box"]);
        let frames_seen = t["frames"].as_array().unwrap().len();
        assert!(frames_seen >= 4, "{class} seen in {frames_seen} frames");
        assert_eq!(t["sharpest_frame"], 2, "{class}: {t}");
        assert!(t["sharpest_file"]
            .as_str()
            .unwrap()
            .ends_with("frame_2.png"));
        let object = truth
            .iter()
            .filter(|d| d["class"] == t["class"])
            .map(|d| boxed(&d["box"]))
            .max_by(|a, b| iou(a, &union).total_cmp(&iou(b, &union)))
            .unwrap_or_else(|| panic!("{class} not in the photo detections"));
        // The union covers the object (to a few pixels of detector jitter) without growing
        // much beyond it: every frame's box lands on the object once mapped to the reference.
        for k in 0..2 {
            assert!(
                union[k] <= object[k] + 6.0,
                "{class}: union {union:?} vs object {object:?}"
            );
            assert!(
                union[k + 2] >= object[k + 2] - 6.0,
                "{class}: union {union:?} vs object {object:?}"
            );
        }
        assert!(
            iou(&union, &object) > 0.8,
            "{class}: union {union:?} vs object {object:?}"
        );
        for m in t["members"].as_array().unwrap() {
            let b = boxed(&m["box"]);
            assert!(
                iou(&b, &object) > 0.8,
                "{class} frame {}: {b:?} vs {object:?}",
                m["frame"]
            );
        }
    }
}

fn without_model_config(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_focusd"))
        .args(args)
        .env_remove("FOCUSD_MODEL_CONFIG")
        .output()
        .unwrap()
}

#[test]
fn without_a_model_targets_come_from_the_depth_map() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (80, 60);
    let mut frames = Vec::new();
    for (i, f) in [0.5, 0.7, 1.0].iter().enumerate() {
        let file = format!("f{i}.png");
        write_png(
            &dir.path().join(&file),
            &Image::from_u8(w, h, 1, vec![100; w * h]).unwrap(),
        )
        .unwrap();
        frames.push((file, *f, None));
    }
    write_manifest(dir.path(), w, h, &frames);
    let stack = dir.path().to_str().unwrap();

    let o = without_model_config(&["detect", "--stack", stack]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.contains("no detector model configured") && err.contains("--depth"),
        "{err}"
    );

    // A tilted table at 0.9–1.1 m with a box 12 cm proud of it.
    let mut depth: Vec<f32> = (0..w * h)
        .map(|i| 0.9 + 0.2 * (1.0 - (i / w) as f32 / h as f32))
        .collect();
    for y in 20..40 {
        for x in 30..50 {
            depth[y * w + x] -= 0.12;
        }
    }
    let depth_path = dir.path().join("depth.pfm");
    write_pfm(
        &depth_path,
        &FloatMap {
            width: w,
            height: h,
            channels: 1,
            data: depth,
        },
    )
    .unwrap();
    let o = without_model_config(&[
        "detect",
        "--stack",
        stack,
        "--depth",
        depth_path.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("no detector model configured"));
    let out: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(out["source"], "depth");
    let targets = out["targets"].as_array().unwrap();
    assert_eq!(targets.len(), 1, "{targets:#?}");
    assert_eq!(targets[0]["class_agnostic"], true);
    assert_eq!(targets[0]["class"], "object");
    assert_eq!(boxed(&targets[0]["box"]), [30.0, 20.0, 50.0, 40.0]);

    // A depth map of the wrong size is refused.
    let small = dir.path().join("small.pfm");
    write_pfm(
        &small,
        &FloatMap {
            width: 4,
            height: 4,
            channels: 1,
            data: vec![1.0; 16],
        },
    )
    .unwrap();
    let o = without_model_config(&[
        "detect",
        "--stack",
        stack,
        "--depth",
        small.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("4x4"), "{}", stderr(&o));
}

/// The rendered tabletop scene (photo cards with a dog, a bicycle, a bus and people): every
/// clearly visible object becomes exactly one target, and its union box covers the object as
/// the all-in-focus (pinhole) reference image shows it, although the frames' magnification
/// differs by several per cent.
#[test]
fn rendered_tabletop_stack_gives_one_target_per_object() {
    let Some(data) = shared_data() else { return };
    if !ort_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let stack = dir.path().join("tabletop");
    // The simulator's renderer (a dev-dependency): photo textures resolve through
    // FOCUSD_SHARED_DATA or its default, like `shared_data()`.
    let scene = focusd_sim::scene::Scene::load(&repo_path("sim/scenes/tabletop.toml")).unwrap();
    assert!(
        scene.fallbacks_used.is_empty(),
        "photo textures missing: {:?}",
        scene.fallbacks_used
    );
    let opts = focusd_sim::render::StackOptions {
        width_px: Some(640),
        frames: Some(7),
        samples: Some(16),
        ..Default::default()
    };
    focusd_sim::render::render_stack(&scene, &opts, &stack, |_, _| {}).unwrap();

    let config = repo_path("config/detectors/yolox_nano.toml");
    let env = [("FOCUSD_SHARED_DATA", data.to_str().unwrap())];
    let allfocus = stack.join("truth_allfocus.png");
    let objects: Vec<(String, [f64; 4])> = detections(&focusd_env(
        [
            "detect",
            "--model-config",
            config.to_str().unwrap(),
            "--image",
            allfocus.to_str().unwrap(),
            "--json",
        ],
        &env,
    ))
    .iter()
    .filter(|d| d["score"].as_f64().unwrap() >= 0.45)
    .map(|d| (d["class"].as_str().unwrap().to_string(), boxed(&d["box"])))
    .collect();
    let classes: Vec<&str> = objects.iter().map(|(c, _)| c.as_str()).collect();
    assert!(
        classes.contains(&"dog")
            && classes.contains(&"bicycle")
            && classes.iter().filter(|c| **c == "person").count() >= 3,
        "the reference image should show a dog, a bicycle and 3 people: {objects:?}"
    );

    let o = focusd_env(
        [
            "detect",
            "--model-config",
            config.to_str().unwrap(),
            "--stack",
            stack.to_str().unwrap(),
            "--json",
        ],
        &env,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let out: Value = serde_json::from_slice(&o.stdout).unwrap();
    let targets = out["targets"].as_array().unwrap();
    let opened = focusd::stack::Stack::open(&stack).unwrap();
    let pp = opened.camera.principal_point_px;
    assert!(opened.frames[0].scale > 1.05, "the stack should breathe");

    // Each frame on its own (the single-image path), its boxes mapped to the reference frame
    // here, independently of the merge: p = pp + (q − pp)/scale.
    let per_frame: Vec<Vec<FrameBox>> = opened
        .frames
        .iter()
        .map(|f| {
            let s = f.scale;
            detections(&focusd_env(
                [
                    "detect",
                    "--model-config",
                    config.to_str().unwrap(),
                    "--image",
                    f.path.to_str().unwrap(),
                    "--json",
                ],
                &env,
            ))
            .iter()
            .map(|d| {
                let raw = boxed(&d["box"]);
                let mapped = [
                    pp[0] + (raw[0] - pp[0]) / s,
                    pp[1] + (raw[1] - pp[1]) / s,
                    pp[0] + (raw[2] - pp[0]) / s,
                    pp[1] + (raw[3] - pp[1]) / s,
                ];
                (d["class"].as_str().unwrap().to_string(), raw, mapped)
            })
            .collect()
        })
        .collect();

    let mut largest_breathing_px = 0f64;
    for (class, object) in &objects {
        let matching: Vec<&Value> = targets
            .iter()
            .filter(|t| t["class"] == class.as_str() && iou(&boxed(&t["box"]), object) >= 0.5)
            .collect();
        assert_eq!(matching.len(), 1, "{class} {object:?}: {matching:#?}");
        let t = matching[0];
        let union = boxed(&t["box"]);
        // The union lies on the object as the sharp reference image shows it…
        assert!(
            iou(&union, object) > 0.6,
            "{class}: union {union:?} vs object {object:?}"
        );
        // …and covers it as every frame saw it.
        let mut seen = 0;
        for (i, dets) in per_frame.iter().enumerate() {
            for (c, raw, mapped) in dets {
                if c != class || iou(mapped, &union) < 0.5 {
                    continue;
                }
                seen += 1;
                for k in 0..2 {
                    assert!(
                        union[k] <= mapped[k] + 0.5,
                        "{class} frame {i}: {mapped:?} not in {union:?}"
                    );
                    assert!(
                        union[k + 2] >= mapped[k + 2] - 0.5,
                        "{class} frame {i}: {mapped:?} not in {union:?}"
                    );
                }
                for k in 0..4 {
                    largest_breathing_px = largest_breathing_px.max((raw[k] - mapped[k]).abs());
                }
            }
        }
        let frames_seen = t["frames"].as_array().unwrap().len();
        assert!(
            seen >= frames_seen && frames_seen >= 2,
            "{class}: {seen} frame boxes, target has {frames_seen}"
        );
    }
    // The magnification change is large enough to matter at the objects' positions.
    assert!(largest_breathing_px > 5.0, "{largest_breathing_px}");
    // Without a model: the class-agnostic targets from the scene's depth map include the two
    // photo cards (each in front of the wall), holding the objects printed on them.
    let o = Command::new(env!("CARGO_BIN_EXE_focusd"))
        .args([
            "detect",
            "--stack",
            stack.to_str().unwrap(),
            "--json",
            "--depth",
        ])
        .arg(stack.join("truth_depth_m.pfm"))
        .env_remove("FOCUSD_MODEL_CONFIG")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let depth_out: Value = serde_json::from_slice(&o.stdout).unwrap();
    let regions: Vec<[f64; 4]> = depth_out["targets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| boxed(&t["box"]))
        .collect();
    for (class, object) in &objects {
        let inside = |r: &[f64; 4]| {
            r[0] <= object[0] + 2.0
                && r[1] <= object[1] + 2.0
                && r[2] >= object[2] - 2.0
                && r[3] >= object[3] - 2.0
        };
        assert!(
            regions.iter().any(inside),
            "{class} {object:?} in no depth region {regions:?}"
        );
    }

    // No object split into two targets of the same class (distinct people may overlap a bit).
    for (i, a) in targets.iter().enumerate() {
        for b in &targets[i + 1..] {
            if a["class"] == b["class"] {
                let o = iou(&boxed(&a["box"]), &boxed(&b["box"]));
                assert!(o < 0.5, "duplicate targets {a} {b}");
            }
        }
    }
}

//! The downlink on photographed stacks that focusd did not make (`../shared/data/real_stacks`,
//! see its README): real lenses breathe, hand-held and rail-mounted cameras move, JPEG blocks.
//! There is no ground truth, so the tests check what must hold without one: registration by
//! image finds each frame (the residual drops, the scale stays plausible), and the keyboard's
//! depth grows from the bottom rows (the near keys) to the top. Skipped, with a message, where
//! the shared data is absent.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use std::path::{Path, PathBuf};
use std::process::Command;

fn shared_stacks() -> Option<PathBuf> {
    let root = std::env::var("FOCUSD_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|_| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
        .join("real_stacks");
    if root.is_dir() {
        Some(root)
    } else {
        eprintln!("skipped: {} is absent", root.display());
        None
    }
}

/// `focusd stack init SRC --out DIR ARGS…`: the stack a user gets from a folder of photos, with
/// no hand-written manifest (order-only: no focus distance is known for these stacks). Returns
/// the stack directory and what `stack init` printed.
fn stack_init(src: &Path, dir: &Path, args: &[&str]) -> (PathBuf, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_focusd"))
        .args([
            "stack",
            "init",
            src.to_str().unwrap(),
            "--out",
            dir.to_str().unwrap(),
        ])
        .args(args)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "stack init: {stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let text = std::fs::read_to_string(dir.join("stack.toml")).unwrap();
    assert!(
        text.contains("focus_index") && !text.contains("focus_distance_m"),
        "{text}"
    );
    (dir.to_path_buf(), stdout)
}

/// `focusd reconstruct STACK --out OUT` (defaults: registration auto); returns report.json.
fn reconstruct(stack: &Path, out: &Path) -> serde_json::Value {
    let o = Command::new(env!("CARGO_BIN_EXE_focusd"))
        .args(["reconstruct", stack.to_str().unwrap(), "--out"])
        .arg(out)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "reconstruct: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap()
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// Every frame but the reference registered by image, its scale in `scale_range`, its
/// residual below the optics' and below `max_residual`; returns the mean residual ratio.
fn check_registration(
    report: &serde_json::Value,
    scale_range: (f64, f64),
    max_residual: f64,
) -> f64 {
    let frames = report["registration"]["frames"]
        .as_array()
        .expect("report.json has the registration");
    let mut ratios = Vec::new();
    for (i, fr) in frames.iter().enumerate() {
        let scale = f(&fr["scale"]);
        assert!(
            (scale_range.0..=scale_range.1).contains(&scale),
            "frame {i}: scale {fr}"
        );
        if fr["source"] == "reference" {
            continue;
        }
        assert_eq!(fr["source"], "image", "frame {i}: {fr}");
        let (r, r0) = (f(&fr["residual"]), f(&fr["residual_optics"]));
        assert!(r < r0 && r < max_residual, "frame {i}: {fr}");
        assert!(f(&fr["uncertainty_px"]) < 0.25, "frame {i}: {fr}");
        ratios.push(r / r0);
    }
    ratios.iter().sum::<f64>() / ratios.len() as f64
}

fn read_pfm(path: &Path) -> (usize, usize, Vec<f32>) {
    let m = focusd::imageio::read_pfm(path).unwrap();
    (m.width, m.height, m.data)
}

/// Mobile Depth's keyboard: 32 hand-held phone frames, 640×360, 00 focused farthest. The
/// phone lens breathes by 6 % over the sweep (measured 1.0625) and the hand moves by ~0.5 px.
#[test]
fn keyboard_registers_and_its_depth_grows_from_the_bottom_rows_up() {
    let Some(root) = shared_stacks() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let src = root.join("mobiledepth_keyboard");
    // No EXIF in these frames: the camera comes from flags; the sweep (00 farthest) from the
    // images.
    let (stack, said) = stack_init(
        &src,
        &tmp.path().join("stack"),
        &[
            "--pixel-pitch-um",
            "1.5",
            "--focal-length-mm",
            "4",
            "--f-number",
            "2",
        ],
    );
    assert!(said.contains("from the images: far → near"), "{said}");
    // `stack check --registration` measures the same warps without reconstructing.
    let o = Command::new(env!("CARGO_BIN_EXE_focusd"))
        .args([
            "stack",
            "check",
            stack.to_str().unwrap(),
            "--registration",
            "auto",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let checked: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let frames = checked["registration"]["frames"]
        .as_array()
        .expect("registration");
    assert_eq!(frames.len(), 32);
    assert!(
        f(&frames[0]["scale"]) > 1.03,
        "the nearest frame is magnified: {}",
        frames[0]
    );
    let out = tmp.path().join("out");
    let report = reconstruct(&stack, &out);
    let ratio = check_registration(&report, (0.9, 1.1), 0.08);
    eprintln!("keyboard: residual after / before registration {ratio:.3}");
    assert!(ratio < 0.7, "{ratio}");
    // Median depth (focus index) of eight horizontal bands, bottom to top: the keyboard recedes.
    let (w, h, depth) = read_pfm(&out.join("depth_index.pfm"));
    let bands: Vec<f32> = (0..8)
        .map(|j| {
            // Rows top to bottom (read_pfm flips the file's bottom-up order).
            let rows = h - (j + 1) * h / 8..h - j * h / 8;
            let mut v: Vec<f32> = rows
                .flat_map(|y| depth[y * w..(y + 1) * w].iter().copied())
                .filter(|d| d.is_finite())
                .collect();
            v.sort_by(f32::total_cmp);
            v[v.len() / 2]
        })
        .collect();
    eprintln!("keyboard band medians (focus index, bottom to top): {bands:?}");
    assert!(bands.windows(2).all(|p| p[1] > p[0]), "{bands:?}");
}

/// focus-stack's PCB (7 frames, 2048×1536, nearest first; its folder also holds focus-stack's
/// own result, `expected.jpg`, left out) and its tactile switch (10 frames, farthest first, seen
/// from above: the magnification changes by 14 % over the sweep, macro focusing by extension,
/// so its scale bound is wider than the 0.9–1.1 elsewhere). `stack init` takes the camera's
/// focal length and f-number from their EXIF and must find each sweep's direction: the PCB's
/// from its floor and its breathing, the switch's from its breathing alone (a view from above
/// has no floor), which then puts the switch's button nearer than the board. Registration must
/// find every frame; the residual roughly halves (measured 0.46 and 0.33 of the optics'; the
/// keyboard's 0.44).
#[test]
fn focus_stack_examples_register_by_image() {
    let Some(root) = shared_stacks() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (pcb, said) = stack_init(
        &root.join("focusstack_pcb"),
        &tmp.path().join("pcb"),
        &["--pixel-pitch-um", "3", "--exclude", "expected.jpg"],
    );
    assert!(
        said.contains("focal_length_mm = 2.5: from the EXIF"),
        "{said}"
    );
    assert!(said.contains("from the images: near → far"), "{said}");
    let r = reconstruct(&pcb, &tmp.path().join("pcb_out"));
    assert_eq!(r["stack"]["frames"].as_array().map(Vec::len), Some(7));
    let ratio = check_registration(&r, (0.9, 1.1), 0.08);
    eprintln!("pcb: residual after / before registration {ratio:.3}");
    assert!(ratio < 0.75, "{ratio}");
    let (switch, said) = stack_init(
        &root.join("focusstack_depthmap"),
        &tmp.path().join("switch"),
        &["--pixel-pitch-um", "3"],
    );
    assert!(said.contains("from the images: far → near"), "{said}");
    let out = tmp.path().join("switch_out");
    let r = reconstruct(&switch, &out);
    let ratio = check_registration(&r, (0.8, 1.2), 0.08);
    eprintln!("switch: residual after / before registration {ratio:.3}");
    assert!(ratio < 0.75, "{ratio}");
    // The button (image centre) is nearer than the board (the left and right edges).
    let (w, h, index) = read_pfm(&out.join("depth_index.pfm"));
    let region = |x0: usize, x1: usize, y0: usize, y1: usize| {
        let mut v: Vec<f32> = (y0..y1)
            .flat_map(|y| index[y * w + x0..y * w + x1].iter().copied())
            .filter(|k| k.is_finite())
            .collect();
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    let button = region(
        w / 2 - w / 20,
        w / 2 + w / 20,
        h / 2 - h / 20,
        h / 2 + h / 20,
    );
    let board = region(0, w / 20, h / 4, 3 * h / 4).min(region(w - w / 20, w, h / 4, 3 * h / 4));
    eprintln!("switch: button at focus index {button:.2}, board {board:.2}");
    assert!(button + 2.0 < board, "{button} {board}");
}

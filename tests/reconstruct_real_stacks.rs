//! The downlink on photographed stacks that focusd did not make (`../shared/data/real_stacks`,
//! see its README): real lenses breathe, hand-held and rail-mounted cameras move, JPEG blocks.
//! There is no ground truth, so the tests check what must hold without one: registration by
//! image finds each frame (the residual drops, the scale stays plausible), and the keyboard's
//! depth grows from the bottom rows (the near keys) to the top. Skipped, with a message, where
//! the shared data is absent.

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

/// A stack directory for photographed frames (near → far): links to the JPEGs and a manifest
/// with made-up focus distances (only the order of the sweep is known) and `scale = 1`, so the
/// optics predict no breathing at all and every magnification is registration's to find.
fn make_stack(dir: &Path, frames: &[PathBuf], near_m: f64, far_m: f64, camera: &str) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let mut toml = format!("schema = 1\n\n[camera]\n{camera}\n");
    let n = frames.len();
    for (i, f) in frames.iter().enumerate() {
        let name = f.file_name().unwrap();
        std::os::unix::fs::symlink(f, dir.join(name)).unwrap();
        let d = 1.0 / near_m + (1.0 / far_m - 1.0 / near_m) * i as f64 / (n - 1) as f64;
        toml += &format!(
            "\n[[frames]]\nfile = {:?}\nfocus_distance_m = {}\nscale = 1.0\n",
            name.to_str().unwrap(),
            1.0 / d
        );
    }
    std::fs::write(dir.join("stack.toml"), toml).unwrap();
    dir.to_path_buf()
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

fn frames(dir: &Path, names: impl Iterator<Item = String>) -> Vec<PathBuf> {
    names.map(|n| dir.join(n)).collect()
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
    let stack = make_stack(
        &tmp.path().join("stack"),
        &frames(&src, (0..32).rev().map(|i| format!("{i:02}.jpg"))),
        0.08,
        0.5,
        "width_px = 640\nheight_px = 360\npixel_pitch_um = 1.5\nfocal_length_mm = 4.0\nf_number = 2.0",
    );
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
    // Median depth of eight horizontal bands, bottom to top: the keyboard recedes.
    let (w, h, depth) = read_pfm(&out.join("depth_m.pfm"));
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
    eprintln!("keyboard band medians (m, bottom to top): {bands:?}");
    assert!(bands.windows(2).all(|p| p[1] > p[0]), "{bands:?}");
}

/// focus-stack's PCB (7 frames, 2048×1536, nearest first) and its tactile switch (10 frames on
/// a focus rail: the magnification changes by 14 % over the sweep, so its scale bound is
/// wider than the 0.9–1.1 a lens alone gives). Registration must find every frame; the
/// residual roughly halves (measured 0.46 and 0.33 of the optics'; the keyboard's 0.44).
#[test]
fn focus_stack_examples_register_by_image() {
    let Some(root) = shared_stacks() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let camera = "width_px = 2048\nheight_px = 1536\npixel_pitch_um = 3.0\nfocal_length_mm = 25.0\nf_number = 2.8";
    let pcb = make_stack(
        &tmp.path().join("pcb"),
        &frames(
            &root.join("focusstack_pcb"),
            (1..=7).map(|i| format!("pcb_{i:03}.jpg")),
        ),
        0.20,
        0.30,
        camera,
    );
    let r = reconstruct(&pcb, &tmp.path().join("pcb_out"));
    let ratio = check_registration(&r, (0.9, 1.1), 0.08);
    eprintln!("pcb: residual after / before registration {ratio:.3}");
    assert!(ratio < 0.75, "{ratio}");
    let switch = make_stack(
        &tmp.path().join("switch"),
        &frames(
            &root.join("focusstack_depthmap"),
            (0..10).map(|i| format!("pcb_{i:03}.JPG")),
        ),
        0.20,
        0.22,
        camera,
    );
    let r = reconstruct(&switch, &tmp.path().join("switch_out"));
    let ratio = check_registration(&r, (0.8, 1.2), 0.08);
    eprintln!("switch: residual after / before registration {ratio:.3}");
    assert!(ratio < 0.75, "{ratio}");
}

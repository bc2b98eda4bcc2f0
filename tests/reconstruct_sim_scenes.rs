//! The downlink on the simulated scenes, through the public CLI: `focusd-sim render` (default
//! render: 1024×768, 17 frames, 64 rays/px), `focusd reconstruct` (defaults), `focusd eval`.
//! The bounds are this session's measurements with a small margin (see the README's table), so
//! a change that brings back the reference-frame bias, the noise-driven picks or the
//! interpolation blur fails here.

use std::path::{Path, PathBuf};
use std::process::Command;

fn bin(name: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_BIN_EXE_focusd")).with_file_name(name);
    assert!(
        p.exists(),
        "{} is missing: build it first (`cargo test --workspace` builds it)",
        p.display()
    );
    p
}

fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn run(cmd: &Path, args: &[&str]) -> String {
    let out = Command::new(cmd)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("run {}: {e}", cmd.display()));
    assert!(
        out.status.success(),
        "{} {args:?}: {}",
        cmd.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Render `scene`, reconstruct with the defaults, and return `focusd eval`'s JSON.
fn render_reconstruct_eval(scene: &str, tmp: &Path) -> serde_json::Value {
    let stack = tmp.join("stack");
    let out = tmp.join("out");
    let scene = repo(&format!("sim/scenes/{scene}.toml"));
    run(
        &bin("focusd-sim"),
        &[
            "render",
            "--scene",
            scene.to_str().unwrap(),
            "--out",
            stack.to_str().unwrap(),
            "-q",
        ],
    );
    let focusd = bin("focusd");
    run(
        &focusd,
        &[
            "reconstruct",
            stack.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
    );
    let json = run(
        &focusd,
        &[
            "eval",
            out.to_str().unwrap(),
            "--truth",
            stack.to_str().unwrap(),
        ],
    );
    serde_json::from_str(&json).expect("eval prints JSON")
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// The band of `depth_by_distance` that starts at `lo_m`.
fn band(report: &serde_json::Value, lo_m: f64) -> &serde_json::Value {
    report["depth_by_distance"]
        .as_array()
        .expect("depth_by_distance")
        .iter()
        .find(|b| (f(&b["lo_m"]) - lo_m).abs() < 1e-9)
        .unwrap_or_else(|| panic!("no band from {lo_m} m"))
}

/// The paper's outdoor setup (facade, tree, crate, pillar, ground at 1.2–5 m; 0.3 m steps).
/// Measured: median AbsRel 1.92 %, 27.8 % of pixels beyond 5 %, 3.2 % beyond 25 %; textured
/// 1.2–2 m 0.92 %, 2–3.5 m 1.04 %; all-in-focus 43.27 dB against the oracle's 42.89 dB. Before
/// the frame-grid measure, the noise correction and the cubic composition: 4.20 %, 44.7 %,
/// 19.3 %, 1.30 %, 1.81 %, 40.99 dB.
#[test]
fn outdoor_depth_by_band_and_allfocus_above_the_oracle() {
    let tmp = tempfile::tempdir().unwrap();
    let r = render_reconstruct_eval("outdoor", tmp.path());
    let all = &r["depth"];
    eprintln!(
        "outdoor: median {:.4}, >5 % {:.3}, >25 % {:.3}",
        f(&all["abs_rel_median"]),
        f(&all["bad_5pct"]),
        f(&all["bad_25pct"])
    );
    assert!(f(&all["abs_rel_median"]) <= 0.021, "{all}");
    assert!(f(&all["bad_25pct"]) <= 0.05, "{all}");
    assert!(f(&all["bad_5pct"]) <= 0.31, "{all}");
    let near = &band(&r, 1.2)["textured"];
    let mid = &band(&r, 2.0)["textured"];
    eprintln!(
        "textured 1.2-2 m {:.4}, 2-3.5 m {:.4}",
        f(&near["abs_rel_median"]),
        f(&mid["abs_rel_median"])
    );
    // The paper's-setup issue's bounds for these two bands.
    assert!(f(&near["abs_rel_median"]) <= 0.010, "{near}");
    assert!(f(&mid["abs_rel_median"]) <= 0.012, "{mid}");
    let af = &r["allfocus"];
    eprintln!("all-in-focus {af}");
    assert!(f(&af["psnr_db"]) >= f(&af["oracle_psnr_db"]), "{af}");
}

/// One textured plane slanted over 0.6–3 m. Measured: median 0.60 %, 6.6 % beyond 5 %,
/// all-in-focus 40.98 dB against the oracle's 40.76 dB (before: 1.10 %, 20.6 %).
#[test]
fn slanted_plane_few_outliers_and_allfocus_above_the_oracle() {
    let tmp = tempfile::tempdir().unwrap();
    let r = render_reconstruct_eval("slanted_plane", tmp.path());
    let all = &r["depth"];
    eprintln!("slanted plane: {all}");
    assert!(f(&all["abs_rel_median"]) <= 0.008, "{all}");
    assert!(f(&all["bad_5pct"]) <= 0.08, "{all}");
    let af = &r["allfocus"];
    assert!(f(&af["psnr_db"]) >= f(&af["oracle_psnr_db"]), "{af}");
}

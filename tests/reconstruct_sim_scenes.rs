//! The downlink on the simulated scenes, through the public CLI: `focusd-sim render` (default
//! render: 1024×768, 17 frames, 64 rays/px), `focusd reconstruct` (defaults), `focusd eval`.
//! The bounds are this session's measurements with a small margin (see the README's table), so
//! a change that brings back the reference-frame bias, the noise-driven picks or the
//! interpolation blur fails here.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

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

/// Render `scene` (with extra `focusd-sim render` flags), reconstruct with the defaults, and
/// return `focusd eval`'s JSON.
fn render_reconstruct_eval(scene: &str, tmp: &Path) -> serde_json::Value {
    render_reconstruct_eval_with(scene, tmp, &[])
}

fn render_reconstruct_eval_with(scene: &str, tmp: &Path, flags: &[&str]) -> serde_json::Value {
    let stack = tmp.join("stack");
    let out = tmp.join("out");
    let scene = repo(&format!("sim/scenes/{scene}.toml"));
    let mut args = vec![
        "render",
        "--scene",
        scene.to_str().unwrap(),
        "--out",
        stack.to_str().unwrap(),
        "-q",
    ];
    args.extend_from_slice(flags);
    run(&bin("focusd-sim"), &args);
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

/// Whether `tool` is on PATH.
fn installed(tool: &str) -> bool {
    std::env::var_os("PATH")
        .is_some_and(|p| std::env::split_paths(&p).any(|d| d.join(tool).is_file()))
}

/// enfuse's all-in-focus images of the stack `render_reconstruct_eval` left in `tmp` (the raw
/// frames, then after `align_image_stack -m`), scored against its truth beside focusd's by
/// `scripts/allfocus-versus-enfuse.sh` (`focusd eval --compare-allfocus`): the report's
/// `allfocus`. None, saying so, where enfuse or hugin-tools is not installed.
fn versus_enfuse(tmp: &Path) -> Option<serde_json::Value> {
    if !(installed("enfuse") && installed("align_image_stack")) {
        eprintln!("skipped: enfuse and align_image_stack (apt-get install enfuse hugin-tools)");
        return None;
    }
    let (stack, out) = (tmp.join("stack"), tmp.join("out"));
    let status = Command::new(repo("scripts/allfocus-versus-enfuse.sh"))
        .args([&stack, &out])
        .env("FOCUSD", env!("CARGO_BIN_EXE_focusd"))
        .status()
        .expect("run scripts/allfocus-versus-enfuse.sh");
    assert!(status.success(), "allfocus-versus-enfuse.sh: {status}");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("eval_allfocus.json")).unwrap()).unwrap();
    eprintln!("versus enfuse: {}", report["allfocus"]);
    Some(report["allfocus"].clone())
}

/// focusd's all-in-focus PSNR above every enfuse result in `af` (from [`versus_enfuse`]) by
/// `margin_db`.
fn above_enfuse(af: &serde_json::Value, margin_db: f64) {
    let ours = f(&af["psnr_db"]);
    let compared = af["compared"].as_array().expect("compared");
    assert!(!compared.is_empty(), "{af}");
    for c in compared {
        assert!(
            ours >= f(&c["psnr_db"]) + margin_db,
            "{ours} dB against {c}"
        );
    }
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
/// Measured: median AbsRel 1.89 %, 26.9 % of pixels beyond 5 %, 2.5 % beyond 25 %; textured
/// 1.2–2 m 0.95 %, 2–3.5 m 1.01 %; all-in-focus 43.72 dB against the oracle's 43.55 dB. Before
/// the frame-grid measure, the noise correction and the cubic composition: 4.20 %, 44.7 %,
/// 19.3 %, 1.30 %, 1.81 %, 40.99 dB (the all-in-focus figures then clamped the border strip
/// that magnified frames do not see).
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
    // Measured 1.26 %, 1.4 %, 20.2 % (20.6 % with the end-of-sweep curve width from the three
    // frames next to each end, not the one; 21.7 % beyond 5 % with confidence² weights in the
    // smoothing; 23.2 % with a flat fill, which held the
    // ground's bottom rows, unseen by the magnified near frames, at the mean of the rows
    // above; 1.59 %, 1.4 %, 23.4 % before the surface fill; 1.89 %, 2.5 %, 26.9 % before the
    // robust smoothing and the end-of-sweep peak fit).
    assert!(f(&all["abs_rel_median"]) <= 0.015, "{all}");
    assert!(f(&all["bad_25pct"]) <= 0.025, "{all}");
    assert!(f(&all["bad_5pct"]) <= 0.22, "{all}");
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

/// The same outdoor scene through a lens that does not breathe (`--breathing-factor 0`: every
/// frame at the reference's scale). The lens's breathing moves each frame's texture to another
/// sub-pixel phase, and at 5 m that changes a sampled edge's focus measure by more than the
/// blur difference between frames does (README, "What the physics allows"); without it the
/// same reconstruction meets every bound of the paper's-setup issue. Measured: median 1.00 %,
/// 10.1 % beyond 5 %, textured 1.2–2 m 0.64 %, 2–3.5 m 0.71 %, 3.5–5.5 m 2.39 %; all-in-focus
/// at the oracle's 44.117 dB to within 0.01 dB (with confidence² weights in the smoothing:
/// 0.97 %, 9.4 %, 0.63 %, 0.71 %, 2.37 %).
#[test]
fn outdoor_without_breathing_meets_the_papers_setup_bounds() {
    let tmp = tempfile::tempdir().unwrap();
    let r = render_reconstruct_eval_with("outdoor", tmp.path(), &["--breathing-factor", "0"]);
    let all = &r["depth"];
    eprintln!("outdoor, no breathing: {all}");
    assert!(f(&all["abs_rel_median"]) <= 0.02, "{all}");
    assert!(f(&all["bad_5pct"]) <= 0.15, "{all}");
    for (lo_m, bound) in [(1.2, 0.010), (2.0, 0.012), (3.5, 0.025)] {
        let b = &band(&r, lo_m)["textured"];
        eprintln!("textured from {lo_m} m: {:.4}", f(&b["abs_rel_median"]));
        assert!(f(&b["abs_rel_median"]) <= bound, "from {lo_m} m: {b}");
    }
    // At the oracle to within 0.01 dB (it sits 0.002 dB below it here).
    let af = &r["allfocus"];
    assert!(f(&af["psnr_db"]) >= f(&af["oracle_psnr_db"]) - 0.01, "{af}");
    // Every frame at one scale: enfuse needs no alignment here, the best case for it
    // (measured: 38.61 dB on the raw frames, 35.93 dB after align_image_stack, focusd 44.12).
    if let Some(af) = versus_enfuse(tmp.path()) {
        above_enfuse(&af, 3.0);
    }
}

/// The low-texture scene through a lens that does not breathe, while the manifest keeps the
/// thin lens's scales: registration by image must find every frame at scale 1. Three of its
/// neighbour steps have too little texture to be told from the images (a wall of 2 % contrast
/// fills 82 % of the view); they take the breathing the other steps measured, where the thin
/// lens's step would have put those frames 0.17 % (1.1 px at the corner) off each time and
/// ghosted the all-in-focus image. Measured: every scale within 2.4e-4 of 1 (0.15 px at the
/// corner; the image steps' own error, chained), all-in-focus 43.11 dB
/// against the oracle's 39.33 dB and enfuse's 39.38 dB (raw frames, which need no alignment
/// here) and 37.19 dB (after align_image_stack); with the thin lens's steps there: scales up to
/// 1.0052, 32.74 dB. Its depth is the fill from the two objects (README: the wall carries no
/// focus signal), so only the image is held here.
#[test]
fn lowtexture_without_breathing_registers_every_frame_and_allfocus_above_enfuse() {
    let tmp = tempfile::tempdir().unwrap();
    let r = render_reconstruct_eval_with("lowtexture", tmp.path(), &["--breathing-factor", "0"]);
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tmp.path().join("out/report.json")).unwrap())
            .unwrap();
    let frames = report["registration"]["frames"].as_array().unwrap();
    for (i, fr) in frames.iter().enumerate() {
        assert!((f(&fr["scale"]) - 1.0).abs() < 5e-4, "frame {i}: {fr}");
    }
    let af = &r["allfocus"];
    eprintln!("lowtexture, no breathing: {af}");
    assert!(f(&af["psnr_db"]) >= f(&af["oracle_psnr_db"]), "{af}");
    if let Some(af) = versus_enfuse(tmp.path()) {
        above_enfuse(&af, 1.0);
    }
}

/// The tabletop (0.35–1.5 m): a wallpapered wall at 1.5 m, a quarter step from the end of
/// the sweep, behind photo cards, a box, a can and a ball. Measured: median 0.71 %, 10.3 %
/// beyond 5 %, 3.1 % beyond 25 %, all-in-focus 37.55 dB against the oracle's 36.48 dB (without
/// the shared photos, as in CI: 0.63 %, 9.3 %, 2.8 %, 38.85 / 37.66 dB). Before the occlusion
/// rims (`direct::occlusion_rims`): 0.70 %, 11.8 %, 5.4 % (CI 0.62 %, 11.0 %, 5.5 %); before
/// the border strip was continued: 0.71 %, 12.6 %, 5.4 % (0.74 %
/// and 12.8 % with the end-of-sweep curve width from three frames next to the end, not one;
/// without the shared photos, as in CI, then: 0.68 %, 11.8 %, 5.5 %). With confidence² weights in
/// the smoothing: 0.69 %, 13.7 %, 6.5 % (CI 0.62 %, 12.9 %, 7.0 %). Before
/// the surface fill: 1.10 %, 24.8 %, 6.8 % (the wall's peak noise kept in blobs the size of
/// its texture, and the cards' depth spread into it); the downlink issue asks ≤ 1.5 % and
/// ≤ 8 %. What is left beyond 5 % is mostly the wall next to the cards' outlines, thinner than
/// before the occlusion rims where the outline is a faint luma step, and the table's front
/// edge, which the frames focused on it do not see (`depth_unseen_in_focus`).
#[test]
fn tabletop_median_and_outliers_and_allfocus_above_the_oracle() {
    let tmp = tempfile::tempdir().unwrap();
    let r = render_reconstruct_eval("tabletop", tmp.path());
    let all = &r["depth"];
    eprintln!("tabletop: {all}");
    assert!(f(&all["abs_rel_median"]) <= 0.008, "{all}");
    assert!(f(&all["bad_5pct"]) <= 0.12, "{all}");
    assert!(f(&all["bad_25pct"]) <= 0.045, "{all}");
    // The table's front edge lies in the border strip that its in-focus (magnified) frames
    // miss: 2.85 % of the pixels, measured; the rest are 8.2 % beyond 5 % (shared photos).
    let unseen = f(&r["unseen_in_focus_fraction"]);
    assert!((0.02..0.04).contains(&unseen), "{unseen}");
    let (u, s) = (&r["depth_unseen_in_focus"], &r["depth_seen_in_focus"]);
    let bad = |m: &serde_json::Value| f(&m["bad_5pct"]) * f(&m["pixels"]);
    assert!((bad(u) + bad(s) - bad(all)).abs() < 1.0, "{u} {s}");
    assert!(f(&s["bad_5pct"]) <= 0.105, "{s}");
    // The field every frame sees (87.5 %, inside the 1.068× nearest frame's): 7.53 % beyond 5 %
    // (6.63 % without the shared photos), against 18.6 % (17.4 %) in the border strip around it.
    let common = f(&r["common_field_fraction"]);
    assert!((0.85..0.9).contains(&common), "{common}");
    let (c, o) = (&r["depth_common_field"], &r["depth_outside_common_field"]);
    assert!((bad(c) + bad(o) - bad(all)).abs() < 1.0, "{c} {o}");
    assert!(f(&c["bad_5pct"]) <= 0.08, "{c}");
    assert!(f(&o["bad_5pct"]) > f(&c["bad_5pct"]), "{c} {o}");
    let af = &r["allfocus"];
    assert!(f(&af["psnr_db"]) >= f(&af["oracle_psnr_db"]), "{af}");
    // Measured: enfuse 20.62 dB on the raw frames (6.8 % of magnification between the ends of
    // the sweep), 24.05 dB after align_image_stack (the reference frame alone: 24.95 dB).
    if let Some(af) = versus_enfuse(tmp.path()) {
        above_enfuse(&af, 3.0);
    }
}

/// One textured plane slanted over 0.6–3 m. Measured: median 0.40 %, 1.3 % beyond 5 % (the
/// downlink issue's bound: 5 %), all-in-focus 43.88 dB against the oracle's 43.55 dB (before:
/// 1.4 % beyond 5 % with confidence² weights in the smoothing;
/// 0.42 % and 2.7 % with a flat surface fill, whose wide support reaches the image's far
/// border one-sided on this slope and held it at its mean there; 0.55 % and 1.9 % without
/// the fill; 0.58 % and 3.4 % with the fine focus measure alone, no
/// coarse band energy beside it; 5.7 %
/// beyond 5 % without the robust smoothing; 1.10 %, 20.6 % earlier still; 7.4 % beyond 5 %
/// when the border strip that only far frames see kept its full confidence).
///
/// The same stack through a lens that breathes half as much as the thin lens predicts (the
/// manifest keeps the thin lens' scale) with 1.5 px of mount jitter: registration by image
/// recovers each frame's warp (scale within 1.1e-4, shift within 0.07 px measured) and the
/// reconstruction matches the clean stack's (median 0.37 %, 0.1 % beyond 5 %, all-in-focus
/// 44.42 dB); with the optics' warp alone it falls to 0.71 % and 29.9 dB.
#[test]
fn slanted_plane_few_outliers_and_breathing_and_jitter_registered_away() {
    let tmp = tempfile::tempdir().unwrap();
    let clean = render_reconstruct_eval("slanted_plane", &tmp.path().join("clean"));
    let all = &clean["depth"];
    eprintln!("slanted plane: {all}");
    assert!(f(&all["abs_rel_median"]) <= 0.0045, "{all}");
    assert!(f(&all["bad_5pct"]) <= 0.02, "{all}");
    let af = &clean["allfocus"];
    assert!(f(&af["psnr_db"]) >= f(&af["oracle_psnr_db"]), "{af}");
    // The optics are exact here: auto registration keeps them.
    let report = |dir: &str| -> serde_json::Value {
        let p = tmp.path().join(dir).join("out/report.json");
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let sources = |r: &serde_json::Value| -> Vec<String> {
        r["registration"]["frames"]
            .as_array()
            .expect("registration frames")
            .iter()
            .map(|f| f["source"].as_str().unwrap().to_string())
            .collect()
    };
    let clean_sources = sources(&report("clean"));
    assert!(
        clean_sources[..16].iter().all(|s| s == "optics_agrees"),
        "{clean_sources:?}"
    );

    let moved = render_reconstruct_eval_with(
        "slanted_plane",
        &tmp.path().join("moved"),
        &["--breathing-factor", "0.5", "--jitter-px", "1.5"],
    );
    let r = report("moved");
    assert!(sources(&r)[..16].iter().all(|s| s == "image"), "{r}");
    let render: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tmp.path().join("moved/stack/render.json")).unwrap())
            .unwrap();
    let truth = render["true_warps"].as_array().unwrap();
    let got = r["registration"]["frames"].as_array().unwrap();
    let mut max_jitter = 0f64;
    for (i, (g, t)) in got.iter().zip(truth).enumerate() {
        let ds = f(&g["scale"]) - f(&t["scale"]);
        assert!(ds.abs() < 5e-4, "frame {i}: scale {g} vs {t}");
        for a in 0..2 {
            let (sg, st) = (f(&g["shift_px"][a]), f(&t["shift_px"][a]));
            max_jitter = max_jitter.max(st.abs());
            assert!((sg - st).abs() < 0.1, "frame {i}: shift {g} vs {t}");
        }
    }
    assert!(max_jitter > 1.0, "the render jittered: {truth:?}");
    let (d0, d1) = (&clean["depth"], &moved["depth"]);
    eprintln!("breathing 0.5, jitter 1.5 px: {d1} {}", moved["allfocus"]);
    assert!(
        f(&d1["abs_rel_median"]) <= f(&d0["abs_rel_median"]) + 0.002,
        "{d1} vs {d0}"
    );
    assert!(
        f(&moved["allfocus"]["psnr_db"]) >= f(&clean["allfocus"]["psnr_db"]) - 0.5,
        "{} vs {}",
        moved["allfocus"],
        clean["allfocus"]
    );
}

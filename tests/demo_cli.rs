//! `focusd demo` through the binary, on a small simulated rig: its output directory is a stack
//! with the results beside it under `focusd reconstruct`'s names, it re-runs, it says what the
//! cloud kept; and a daemon that cannot start is reported at once, with its reason.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use std::net::{Ipv4Addr, TcpListener};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn bin(name: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_BIN_EXE_focusd")).with_file_name(name);
    assert!(
        p.exists(),
        "{} is missing: run `cargo test --workspace`",
        p.display()
    );
    p
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn demo(ip: Ipv4Addr, port: u16, out: &Path) -> Command {
    let mut c = Command::new(bin("focusd"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"))
        .args([
            "demo",
            "--sensor",
            "256x192",
            "--samples",
            "8",
            "--frames",
            "5",
            "--detector",
            "none",
            "--timeout-s",
            "600",
        ])
        .arg("--camera-ip")
        .arg(ip.to_string())
        .arg("--port")
        .arg(port.to_string())
        .arg("--out")
        .arg(out);
    c
}

#[test]
fn demo_output_is_a_stack_with_results_preview_and_what_the_cloud_kept() {
    let ip = Ipv4Addr::new(127, 0, 0, 86);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo-out");
    // What an older demo left behind goes.
    std::fs::create_dir_all(out.join("frames")).unwrap();
    std::fs::write(out.join("depth.pfm"), b"stale").unwrap();
    let o = demo(ip, free_port(), &out).output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(o.status.success(), "{stdout}\n{stderr}");
    assert!(!out.join("depth.pfm").exists() && !out.join("frames").exists());

    // A stack, with the results under reconstruct's names.
    let stack = focusd::stack::Stack::open(&out).unwrap();
    assert_eq!(stack.frames.len(), 5);
    for f in [
        "depth_m.pfm",
        "depth_mm.png",
        "depth_preview.png",
        "confidence.png",
        "allfocus.png",
        "cloud.ply",
        "report.json",
        "targets.json",
    ] {
        assert!(out.join(f).is_file(), "{f} missing:\n{stdout}");
    }
    // The preview carries its colour bar under the image.
    let preview = focusd::imageio::read_image(&out.join("depth_preview.png")).unwrap();
    assert_eq!(preview.width, 256);
    assert!(preview.height > 192, "{}", preview.height);
    let confidence = focusd::imageio::read_image(&out.join("confidence.png")).unwrap();
    assert_eq!((confidence.width, confidence.height), (256, 192));

    // What the summary says: the file to open first, what the cloud left out and why, re-running.
    assert!(stdout.contains("Open first:"), "{stdout}");
    assert!(stdout.contains("depth_preview.png"), "{stdout}");
    assert!(
        stdout.contains("left out") && stdout.contains("below 0.3"),
        "{stdout}"
    );
    assert!(stdout.contains("focusd reconstruct"), "{stdout}");
    assert!(stdout.contains("a real camera would take"), "{stdout}");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let left = report["cloud"]["left_out_low_confidence"].as_u64().unwrap();
    assert!(stdout.contains(&format!("{left} pixels")), "{stdout}");

    // Progress: one stage word, the right counts.
    // (Polled: a stage may pass between polls, so only the form is checked.)
    assert!(
        stderr.contains("acquiring frame ") && stderr.contains("/5\n"),
        "{stderr}"
    );
    assert!(!stderr.contains("acquiring acquiring"), "{stderr}");
    assert!(stderr.contains("] done"), "{stderr}");
    // The daemon's log is plain text (not a terminal: no colour codes).
    let log = std::fs::read_to_string(out.join("focusd-serve.log")).unwrap();
    assert!(log.contains("focusd serving"), "{log}");
    assert!(!log.contains('\u{1b}'), "ANSI escapes in the log file");

    // The directory re-runs as a stack.
    let again = Command::new(bin("focusd"))
        .arg("reconstruct")
        .arg(&out)
        .arg("--out")
        .arg(out.join("again"))
        .output()
        .unwrap();
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    assert!(out.join("again/depth_m.pfm").is_file());
    // Not a terminal: plain progress lines, no carriage returns.
    assert!(!String::from_utf8_lossy(&again.stderr).contains('\r'));
}

#[test]
fn demo_reports_at_once_why_the_daemon_did_not_start() {
    let ip = Ipv4Addr::new(127, 0, 0, 87);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    // A config the daemon refuses: it exits at once, and the demo must say why, not wait 120 s.
    let shipped =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/focusd.toml"))
            .unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(
        &bad,
        shipped.replace("format = \"plain\"", "format = \"xml\""),
    )
    .unwrap();
    let t0 = Instant::now();
    let o = demo(ip, free_port(), &dir.path().join("out"))
        .arg("--config")
        .arg(&bad)
        .output()
        .unwrap();
    let took = t0.elapsed();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{stderr}");
    assert!(stderr.contains("focusd serve exited"), "{stderr}");
    assert!(
        stderr.contains("log.format"),
        "the daemon's reason: {stderr}"
    );
    // Well before the readiness wait would have given up (120 s).
    assert!(took < Duration::from_secs(60), "{took:?}");

    // A port already taken (an installed focusd?) is named before any daemon starts.
    let taken = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let o = demo(ip, port, &dir.path().join("out2")).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{stderr}");
    assert!(
        stderr.contains(&format!("port {port} is taken")),
        "{stderr}"
    );
    drop(taken);
}

//! `focusd servo` through the public CLI, against the simulated controller on a real pty.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use std::path::Path;
use std::process::Command;

use focusd_sim::servo::{AxisConfig, FirmwareInfo, SimServo, SimServoConfig};

fn start_sim(dir: &Path, firmware: FirmwareInfo) -> SimServo {
    let mut cfg = SimServoConfig::new(dir.join("ttyLENS"));
    cfg.axis = AxisConfig {
        max_speed_steps_per_s: 40_000,
        acceleration_steps_per_s2: 400_000,
        homing_speed_steps_per_s: 40_000,
        ..AxisConfig::default()
    };
    cfg.firmware = firmware;
    SimServo::start(cfg).unwrap()
}

/// Runs `focusd servo --port PORT ARGS...`; returns (exit code, parsed stdout JSON).
fn servo(port: &Path, args: &[&str]) -> (i32, serde_json::Value) {
    let out = Command::new(env!("CARGO_BIN_EXE_focusd"))
        .arg("servo")
        .arg("--port")
        .arg(port)
        .args(args)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let json = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| {
        panic!(
            "stdout is not one JSON object ({e}): {stdout:?}\nstderr: {}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    (out.status.code().unwrap_or(-1), json)
}

#[test]
fn bench_session_identify_home_move_status_stop() {
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), FirmwareInfo::default());
    let port = sim.link_path().to_path_buf();

    let (code, j) = servo(&port, &["identify"]);
    assert_eq!(code, 0, "{j}");
    assert_eq!(j["ok"], true);
    assert_eq!(j["result"]["schema_hash"], firmware_protocol::SCHEMA_HASH);
    assert_eq!(j["result"]["max_position_steps"], 12_000);

    let (code, j) = servo(&port, &["status"]);
    assert_eq!(
        (code, &j["result"]["homed"]),
        (0, &serde_json::json!(false))
    );

    // The bench tool never homes on its own: a move on an unhomed axis is refused.
    let (code, j) = servo(&port, &["move", "100"]);
    assert_eq!(code, 2, "{j}");
    assert_eq!(j["ok"], false);
    assert!(j["error"].as_str().unwrap().contains("not homed"));

    let (code, j) = servo(&port, &["home"]);
    assert_eq!(code, 0, "{j}");
    assert_eq!(j["result"]["lens_position_steps"], 0);

    let (code, j) = servo(&port, &["move", "1234"]);
    assert_eq!(code, 0, "{j}");
    assert_eq!(j["result"]["lens_position_steps"], 1234);
    assert!(j["result"]["elapsed"].as_f64().unwrap() > 0.0);
    assert!(j["counters"]["moves_ok"] == 1);
    assert!((sim.lens_position_steps() - 1234.0).abs() < 1e-6);

    let (code, j) = servo(&port, &["status"]);
    assert_eq!(code, 0);
    assert_eq!(j["result"]["lens_position_steps"], 1234);
    assert_eq!(j["result"]["homed"], true);

    let (code, j) = servo(&port, &["move", "--", "-5"]);
    assert_eq!(code, 2, "{j}");
    assert!(j["error"].as_str().unwrap().contains("soft limits"));

    let (code, j) = servo(&port, &["stop"]);
    assert_eq!(
        (code, &j["result"]["moving"]),
        (0, &serde_json::json!(false))
    );
}

#[test]
fn foreign_firmware_and_missing_port_fail_with_clear_messages() {
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(
        dir.path(),
        FirmwareInfo {
            schema_hash: 0xDEAD_BEEF,
            ..FirmwareInfo::default()
        },
    );
    let (code, j) = servo(sim.link_path(), &["identify"]);
    assert_eq!(code, 1);
    let msg = j["error"].as_str().unwrap();
    assert!(
        msg.contains("another message table") && msg.contains("0xdeadbeef"),
        "{msg}"
    );

    let (code, j) = servo(&dir.path().join("absent"), &["status"]);
    assert_eq!(code, 1);
    assert!(j["error"]
        .as_str()
        .unwrap()
        .contains("cannot open serial port"));
}

//! Host driver ↔ simulated controller over a real pseudo-terminal: noise, drops, unplug, reset,
//! stall, garbage and a foreign firmware. Run with `--nocapture` to see the counters.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use std::path::PathBuf;
use std::time::{Duration, Instant};

use focusd::servo::{HomePolicy, ServoConfig, ServoError, ServoHandle};
use focusd_sim::servo::{AxisConfig, Faults, FirmwareInfo, SimServo, SimServoConfig};
use rand::{Rng, SeedableRng};

struct Rig {
    _dir: tempfile::TempDir,
    link: PathBuf,
    sim: SimServo,
}

/// An axis fast enough that motion time does not dominate the fault tests.
fn brisk_axis() -> AxisConfig {
    AxisConfig {
        max_speed_steps_per_s: 40_000,
        acceleration_steps_per_s2: 400_000,
        homing_speed_steps_per_s: 40_000,
        settle_time_ms: 5,
        ..AxisConfig::default()
    }
}

fn rig(axis: AxisConfig, faults: Faults, firmware: FirmwareInfo, seed: u64) -> Rig {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("ttyLENS");
    let mut cfg = SimServoConfig::new(&link);
    cfg.axis = axis;
    cfg.faults = faults;
    cfg.firmware = firmware;
    cfg.seed = seed;
    let sim = SimServo::start(cfg).unwrap();
    Rig {
        _dir: dir,
        link,
        sim,
    }
}

fn driver_config(link: &std::path::Path) -> ServoConfig {
    let mut c = ServoConfig::new(link.to_string_lossy());
    c.reply_timeout = Duration::from_millis(25);
    c.status_poll_interval = Duration::from_millis(50);
    c.heartbeat_interval = Duration::from_millis(100);
    c.backoff_initial = Duration::from_millis(20);
    c.backoff_max = Duration::from_millis(200);
    c.ready_timeout = Duration::from_secs(10);
    c
}

#[tokio::test]
async fn thousand_moves_through_line_noise_all_arrive() {
    let axis = AxisConfig {
        max_speed_steps_per_s: 2_000_000,
        acceleration_steps_per_s2: 1_000_000_000,
        homing_speed_steps_per_s: 1_000_000,
        settle_time_ms: 0,
        ..AxisConfig::default()
    };
    let faults = Faults {
        bit_error_rate: 1e-3,
        drop_rate: 0.01,
        ..Faults::default()
    };
    let r = rig(axis, faults, FirmwareInfo::default(), 7);
    let mut cfg = driver_config(&r.link);
    cfg.reply_timeout = Duration::from_millis(15);
    cfg.max_attempts = 12;
    cfg.status_poll_interval = Duration::from_millis(15);
    let servo = ServoHandle::connect(cfg).await.unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
    let started = Instant::now();
    for i in 0..1000 {
        let target = rng.gen_range(0..=12_000);
        let report = servo
            .move_to(target)
            .await
            .unwrap_or_else(|e| panic!("move {i} to {target} failed: {e}"));
        assert_eq!(report.lens_position_steps, target);
        let lens = r.sim.lens_position_steps();
        assert!(
            (lens - f64::from(target)).abs() < 1e-6,
            "move {i}: the lens is physically at {lens}, not {target}"
        );
    }
    let host = servo.counters();
    let sim = r.sim.counters();
    println!(
        "1000 noisy moves in {:.2} s\n  host: {host:?}\n  sim:  {sim:?}",
        started.elapsed().as_secs_f64()
    );
    assert_eq!(host.moves_ok, 1000);
    assert_eq!(host.link_losses, 0, "no command may exhaust its retries");
    assert!(host.retransmissions > 0 && host.crc_errors > 0 && host.bad_crc_naks > 0);
    assert!(sim.rx_frames_corrupted > 0 && sim.tx_frames_corrupted > 0);
    assert!(sim.rx_frames_dropped > 0 && sim.tx_frames_dropped > 0);
    assert!(
        sim.duplicates > 0,
        "retransmitted moves must be answered from the cache"
    );
    assert_eq!(sim.resets, 0);
}

#[tokio::test]
async fn disconnect_mid_move_is_reported_then_reconnected_and_rehomed() {
    let r = rig(brisk_axis(), Faults::default(), FirmwareInfo::default(), 11);
    let servo = ServoHandle::connect(driver_config(&r.link)).await.unwrap();
    assert_eq!(
        servo.counters().homes,
        1,
        "Auto policy homes an unhomed controller at connect"
    );
    servo.move_to(1000).await.unwrap();
    let s2 = servo.clone();
    let mv = tokio::spawn(async move { s2.move_to(12_000).await });
    tokio::time::sleep(Duration::from_millis(60)).await;
    r.sim.disconnect(Duration::from_millis(300)).unwrap();
    let err = mv
        .await
        .unwrap()
        .expect_err("the move cannot complete across an unplug");
    println!("move during disconnect: {err}");
    assert!(err.is_link_loss(), "unexpected error {err:?}");
    assert!(servo.state().last_error.is_some());
    servo.wait_ready(Duration::from_secs(10)).await.unwrap();
    let c = servo.counters();
    assert_eq!((c.link_losses, c.reconnects), (1, 1));
    assert_eq!(c.homes, 2, "re-homed after the reconnect");
    let report = servo.move_to(2345).await.unwrap();
    assert_eq!(report.lens_position_steps, 2345);
    assert!((r.sim.lens_position_steps() - 2345.0).abs() < 1e-6);
    println!("disconnect run: host {:?}", servo.counters());
    println!("                sim  {:?}", r.sim.counters());
}

#[tokio::test]
async fn controller_reset_while_idle_is_detected_and_rehomed() {
    let r = rig(brisk_axis(), Faults::default(), FirmwareInfo::default(), 12);
    let servo = ServoHandle::connect(driver_config(&r.link)).await.unwrap();
    servo.move_to(5000).await.unwrap();
    let boot_before = r.sim.snapshot().boot_id;
    r.sim.reset().unwrap();
    // The Booted event or the heartbeat's boot id reveals the reset.
    let deadline = Instant::now() + Duration::from_secs(5);
    while servo.counters().resets_detected == 0 {
        assert!(Instant::now() < deadline, "reset not detected");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    servo.wait_ready(Duration::from_secs(5)).await.unwrap();
    assert_ne!(r.sim.snapshot().boot_id, boot_before);
    assert!(r.sim.snapshot().homed, "the driver re-homed the controller");
    assert_eq!(servo.counters().homes, 2);
    servo.move_to(3000).await.unwrap();
    assert!((r.sim.lens_position_steps() - 3000.0).abs() < 1e-6);
}

#[tokio::test]
async fn controller_reset_mid_move_fails_that_move_and_the_next_succeeds() {
    let r = rig(brisk_axis(), Faults::default(), FirmwareInfo::default(), 13);
    let servo = ServoHandle::connect(driver_config(&r.link)).await.unwrap();
    let s2 = servo.clone();
    let mv = tokio::spawn(async move { s2.move_to(12_000).await });
    tokio::time::sleep(Duration::from_millis(80)).await;
    r.sim.reset().unwrap();
    let err = mv.await.unwrap().expect_err("a reset aborts the move");
    println!("move during reset: {err}");
    assert!(matches!(err, ServoError::ControllerReset { .. }), "{err:?}");
    let report = servo.move_to(4321).await.unwrap();
    assert_eq!(report.lens_position_steps, 4321);
    assert!((r.sim.lens_position_steps() - 4321.0).abs() < 1e-6);
    let c = servo.counters();
    assert_eq!((c.resets_detected, c.homes), (1, 2));
}

#[tokio::test]
async fn stall_is_a_clear_error_within_the_move_timeout() {
    let faults = Faults {
        stall_at_steps: Some(6000),
        ..Faults::default()
    };
    let r = rig(AxisConfig::default(), faults, FirmwareInfo::default(), 14);
    let mut cfg = driver_config(&r.link);
    cfg.home_policy = HomePolicy::Manual;
    let servo = ServoHandle::connect(cfg).await.unwrap();
    servo.home().await.unwrap();
    servo.move_to(5000).await.unwrap();
    let t0 = Instant::now();
    let err = servo
        .move_to(9000)
        .await
        .expect_err("the lens jams at 6000");
    let took = t0.elapsed();
    println!("stall: {err} after {took:?}");
    // The move timeout for 4000 steps is 0.72 s × 1.5 + 0.5 s = 1.58 s; the stall must be
    // reported before it (in practice ~0.25 s: reaching 6000 plus 20 ms stall detection).
    assert!(took < Duration::from_millis(1580), "took {took:?}");
    assert!(matches!(err, ServoError::Stalled { .. }), "{err:?}");
    assert!(err.to_string().contains("stalled"));
    assert_eq!(r.sim.lens_position_steps(), 6000.0);
    // Homing is lost: a manual-policy driver refuses until homed.
    assert_eq!(servo.move_to(100).await, Err(ServoError::NotHomed));
    r.sim.update_faults(|f| f.stall_at_steps = None).unwrap();
    servo.home().await.unwrap();
    servo.move_to(7000).await.unwrap();
    assert!((r.sim.lens_position_steps() - 7000.0).abs() < 1e-6);
}

#[tokio::test]
async fn garbage_and_heavy_noise_never_panic_and_the_link_recovers() {
    let r = rig(brisk_axis(), Faults::default(), FirmwareInfo::default(), 15);
    let mut cfg = driver_config(&r.link);
    cfg.ready_timeout = Duration::from_secs(1);
    let servo = ServoHandle::connect(cfg).await.unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    for _ in 0..20 {
        let n = rng.gen_range(1..2000);
        let bytes: Vec<u8> = (0..n).map(|_| rng.gen()).collect();
        r.sim.inject_bytes(bytes).unwrap();
        servo
            .status()
            .await
            .expect("garbage bursts cost retransmissions, not the link");
    }
    assert_eq!(servo.counters().link_losses, 0);
    assert!(servo.counters().crc_errors > 0);
    // A nearly unusable line: commands may fail, but they fail with errors, never hang.
    r.sim.update_faults(|f| f.bit_error_rate = 0.05).unwrap();
    let mut failures = 0;
    for _ in 0..3 {
        // Bounded: retries (6 × 25 ms), then reconnect attempts until ready_timeout (1 s).
        let result = tokio::time::timeout(Duration::from_secs(5), servo.status())
            .await
            .expect("a command on a noisy line must return, not hang");
        if let Err(e) = result {
            println!("on a 5% BER line: {e}");
            failures += 1;
        }
    }
    assert!(
        failures > 0,
        "a 5% bit-error rate should defeat some commands"
    );
    r.sim.update_faults(|f| f.bit_error_rate = 0.0).unwrap();
    servo.wait_ready(Duration::from_secs(10)).await.unwrap();
    let report = servo.move_to(777).await.unwrap();
    assert_eq!(report.lens_position_steps, 777);
    println!("garbage run: host {:?}", servo.counters());
}

#[tokio::test]
async fn firmware_with_another_schema_hash_is_refused() {
    let other = FirmwareInfo {
        schema_hash: firmware_protocol::SCHEMA_HASH ^ 0x0000_0100,
        ..FirmwareInfo::default()
    };
    let r = rig(brisk_axis(), Faults::default(), other, 16);
    let err = ServoHandle::connect(driver_config(&r.link))
        .await
        .err()
        .expect("a foreign message table must be refused");
    println!("schema mismatch: {err}");
    assert_eq!(
        err,
        ServoError::SchemaMismatch {
            host: firmware_protocol::SCHEMA_HASH,
            firmware: firmware_protocol::SCHEMA_HASH ^ 0x100,
        }
    );
    assert!(err.is_incompatible());
    assert!(!r.sim.snapshot().moving, "nothing was commanded");
}

#[tokio::test]
async fn missing_port_is_a_typed_open_error() {
    let dir = tempfile::tempdir().unwrap();
    let err = ServoHandle::connect(driver_config(&dir.path().join("nope")))
        .await
        .err()
        .expect("no such port");
    assert!(matches!(err, ServoError::Open { .. }), "{err:?}");
}

#[tokio::test]
async fn stop_interrupts_a_running_move() {
    let r = rig(
        AxisConfig::default(),
        Faults::default(),
        FirmwareInfo::default(),
        17,
    );
    let servo = ServoHandle::connect(driver_config(&r.link)).await.unwrap();
    let s2 = servo.clone();
    let mv = tokio::spawn(async move { s2.move_to(12_000).await });
    tokio::time::sleep(Duration::from_millis(300)).await;
    let status = servo.stop().await.unwrap();
    let err = mv.await.unwrap().expect_err("stopped early");
    assert!(matches!(err, ServoError::Stopped { .. }), "{err:?}");
    assert!(status.lens_position_steps < 12_000);
    // Still homed and usable.
    servo.move_to(100).await.unwrap();
}

#[tokio::test]
async fn move_latency_follows_the_motion_model() {
    // Realistic axis: 8000 steps/s, 40,000 steps/s², 20 ms settle.
    let r = rig(
        AxisConfig::default(),
        Faults::default(),
        FirmwareInfo::default(),
        18,
    );
    let servo = ServoHandle::connect(driver_config(&r.link)).await.unwrap();
    let mut latencies = Vec::new();
    // Trapezoid over 2000 steps plus the 12 steps of backlash take-up, plus 20 ms settle.
    let model_s = focusd_sim::servo::motion::move_time_s(2012.0, 8000.0, 40_000.0) + 0.020;
    for target in [2000, 4000, 2000] {
        let report = servo.move_to(target).await.unwrap();
        let t = report.elapsed.as_secs_f64();
        // The sim integrates at 1 kHz and snaps within half a step: allow 10 ms of that.
        assert!(
            t >= model_s - 0.010,
            "MoveDone after {t} s, before the physics allows"
        );
        latencies.push(t);
    }
    println!("2000-step move latencies (model {model_s:.3} s): {latencies:?}");
}

#[tokio::test]
async fn delayed_replies_cost_retransmissions_not_moves() {
    // Every reply arrives 40 ms late, after the 25 ms reply timeout: each command is sent twice,
    // the controller answers the duplicate from its cache, and the late first reply is accepted.
    let faults = Faults {
        reply_delay: Duration::from_millis(40),
        ..Faults::default()
    };
    let r = rig(brisk_axis(), faults, FirmwareInfo::default(), 19);
    let servo = ServoHandle::connect(driver_config(&r.link)).await.unwrap();
    for target in [100, 9000, 4500, 4501, 0, 12_000] {
        let report = servo.move_to(target).await.unwrap();
        assert_eq!(report.lens_position_steps, target);
        assert!((r.sim.lens_position_steps() - f64::from(target)).abs() < 1e-6);
    }
    let (host, sim) = (servo.counters(), r.sim.counters());
    println!("delayed replies: host {host:?}\n                 sim  {sim:?}");
    assert!(host.retransmissions > 0 && host.reply_timeouts > 0);
    assert!(
        sim.duplicates > 0,
        "duplicates must be answered from the cache"
    );
    assert_eq!(
        sim.moves_completed,
        1 + 6,
        "retransmitted commands never re-executed"
    );
    assert_eq!(host.link_losses, 0);
}

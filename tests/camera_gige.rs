//! Real GigE Vision over loopback: the driver against `focusd-sim rig` (an Aravis fake camera
//! rendering the scene at the simulated lens position). Each test runs its own rig on its own
//! 127.0.0.X address, added to `lo` first (needs root, as in CI).

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use std::net::Ipv4Addr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use focusd::camera::{
    Camera, CameraConfig, CameraError, CameraEvent, DeviceSelector, Frame, PixelFormat, Roi,
    TriggerMode,
};
use focusd::imageio::PixelData;
use focusd::sim_rig::{RigOptions, SimRig};
use serde_json::Value;

fn sim_binary() -> PathBuf {
    let bin = Path::new(env!("CARGO_BIN_EXE_focusd")).with_file_name("focusd-sim");
    assert!(
        bin.exists(),
        "{} is missing: build it first (`cargo build -p focusd-sim`, or run `cargo test --workspace`)",
        bin.display()
    );
    bin
}

fn scene(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("sim/scenes")
        .join(name)
}

/// A running `focusd-sim rig` on the test plane (the library's harness).
struct Rig(SimRig);

impl Rig {
    fn start(ip: Ipv4Addr, extra: &[&str]) -> Rig {
        let opts =
            RigOptions::new(sim_binary(), scene("test_plane.toml"), ip).args(extra.iter().copied());
        Rig(SimRig::start(&opts).unwrap_or_else(|e| panic!("rig did not start: {e}")))
    }

    fn command(&mut self, line: &str) -> Value {
        self.0.command(line).unwrap_or_else(|e| panic!("rig: {e}"))
    }

    fn kill(mut self) {
        self.0.kill();
    }
}

fn config(ip: Ipv4Addr) -> CameraConfig {
    let mut c = CameraConfig::new(DeviceSelector::Ip(ip));
    c.trigger = TriggerMode::Software;
    c.buffer_count = 8;
    c
}

fn mean(frame: &Frame) -> f64 {
    let v = frame.image.to_luma_f32();
    v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64
}

/// Focus measure: variance of the 4-neighbour Laplacian of the luma (central 80 %).
fn sharpness(frame: &Frame) -> f64 {
    let (w, h) = (frame.image.width, frame.image.height);
    let l = frame.image.to_luma_f32();
    let (x0, y0) = (w / 10 + 1, h / 10 + 1);
    let mut vals = Vec::new();
    for y in y0..h - y0 {
        for x in x0..w - x0 {
            let c = l[y * w + x] as f64;
            let lap = l[y * w + x - 1] as f64
                + l[y * w + x + 1] as f64
                + l[(y - 1) * w + x] as f64
                + l[(y + 1) * w + x] as f64
                - 4.0 * c;
            vals.push(lap);
        }
    }
    let m = vals.iter().sum::<f64>() / vals.len() as f64;
    vals.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / vals.len() as f64
}

#[test]
fn frames_arrive_with_the_configured_size_format_exposure_and_gain() {
    let ip = Ipv4Addr::new(127, 0, 0, 61);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let _rig = Rig::start(ip, &["--lens-position", "641"]);
    // Arv tools see the device and read its features.
    let tool = Command::new("arv-tool-0.8")
        .args(["-a", &ip.to_string(), "control", "Width", "PixelFormat"])
        .output();
    if let Ok(out) = tool {
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains("Width = 128"), "arv-tool said: {text}");
    }

    let roi = Roi {
        x: 8,
        y: 4,
        width: 96,
        height: 72,
    };
    let mut c = config(ip);
    c.pixel_format = Some(PixelFormat::Mono8);
    c.roi = Some(roi);
    c.exposure_us = Some(12_000.0);
    c.gain_db = Some(2.0);
    let mut cam = Camera::open_blocking(c.clone()).expect("open camera");
    let s = cam.opened_settings().clone();
    assert_eq!(s.roi, roi);
    assert_eq!(s.pixel_format, PixelFormat::Mono8);
    assert_eq!(s.exposure_us, 12_000.0);
    assert_eq!(s.gain_db, 2.0);
    assert_eq!(s.serial, "FOCUSD-SIM");
    assert_eq!(s.sensor_px, (128, 96));
    let mut last_id = None;
    for i in 1..=3u64 {
        let f = cam.capture_blocking().expect("capture");
        assert_eq!(
            (f.image.width, f.image.height, f.image.channels),
            (96, 72, 1)
        );
        assert!(matches!(f.image.data, PixelData::U8(_)));
        assert_eq!(f.meta.exposure_us, 12_000.0);
        assert_eq!(f.meta.gain_db, 2.0);
        assert_eq!(f.meta.roi, roi);
        assert_eq!(f.meta.sequence, i);
        assert_eq!(f.meta.attempts, 1);
        assert!(f.meta.system_timestamp_ns > 0);
        if let Some(prev) = last_id {
            assert_ne!(f.meta.frame_id, prev, "a frame delivered twice");
        }
        last_id = Some(f.meta.frame_id);
    }

    // Exposure and gain reach the sensor model: twice the exposure, twice the signal; +6 dB
    // likewise (the frame is far from clipping at these settings).
    let mut level = |exposure_us: f64, gain_db: f64| {
        let mut c2 = c.clone();
        c2.exposure_us = Some(exposure_us);
        c2.gain_db = Some(gain_db);
        let s = cam.configure_blocking(c2).expect("reconfigure");
        assert_eq!((s.exposure_us, s.gain_db), (exposure_us, gain_db));
        let f = cam.capture_blocking().expect("capture");
        assert_eq!((f.meta.exposure_us, f.meta.gain_db), (exposure_us, gain_db));
        mean(&f)
    };
    let base = level(3_000.0, 0.0);
    let double_exposure = level(6_000.0, 0.0);
    let plus_6db = level(3_000.0, 6.0);
    assert!(base > 0.02, "frame too dark to compare: {base}");
    let r_exp = double_exposure / base;
    let r_gain = plus_6db / base;
    assert!((r_exp - 2.0).abs() < 0.15, "2× exposure gave ×{r_exp}");
    assert!((r_gain - 1.995).abs() < 0.15, "+6 dB gave ×{r_gain}");

    // Other formats: 16-bit mono, RGB, and Bayer (demosaiced to RGB).
    for (format, channels, bits) in [
        (PixelFormat::Mono16, 1, 16),
        (PixelFormat::Rgb8, 3, 8),
        (PixelFormat::BayerRg8, 3, 8),
    ] {
        let mut c3 = config(ip);
        c3.pixel_format = Some(format);
        c3.roi = Some(Roi {
            x: 0,
            y: 0,
            width: 128,
            height: 96,
        });
        let s = cam.configure_blocking(c3).expect("reconfigure format");
        assert_eq!(s.pixel_format, format);
        let f = cam.capture_blocking().expect("capture");
        assert_eq!(f.meta.pixel_format, format);
        assert_eq!(
            (f.image.width, f.image.height, f.image.channels),
            (128, 96, channels)
        );
        assert_eq!(f.image.bit_depth(), bits, "{format}");
        assert!(mean(&f) > 0.02, "{format}: black frame");
    }
    let stats = cam.stats();
    assert_eq!(stats.incomplete_buffers, 0);
    assert_eq!(stats.frames, 3 + 3 + 3);
    cam.close_blocking();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sharpness_peaks_at_the_lens_position_focusing_the_plane() {
    let ip = Ipv4Addr::new(127, 0, 0, 62);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let mut rig = Rig::start(ip, &["--lens-position", "0"]);
    let mut c = config(ip);
    c.pixel_format = Some(PixelFormat::Mono8);
    c.exposure_us = Some(8_000.0);
    let cam = Camera::open(c).await.expect("open camera");

    let mut curve = Vec::new();
    for steps in (350i64..=950).step_by(50) {
        let reply = rig.command(&format!("lens {steps}"));
        let focus_m = reply["focus_distance_m"].as_f64().expect("focus distance");
        let f = cam.capture().await.expect("capture");
        curve.push((steps, focus_m, sharpness(&f)));
    }
    eprintln!("lens steps, focus m, sharpness: {curve:?}");
    // The sweep position whose plane in focus is nearest the scene's plane (z = 1.0 m).
    let expected = curve
        .iter()
        .min_by(|a, b| (a.1 - 1.0).abs().total_cmp(&(b.1 - 1.0).abs()))
        .map(|p| p.0)
        .expect("non-empty sweep");
    let (peak_steps, _, peak) = *curve
        .iter()
        .max_by(|a, b| a.2.total_cmp(&b.2))
        .expect("non-empty sweep");
    assert!(
        (peak_steps - expected).abs() <= 50,
        "sharpness peaks at {peak_steps} steps, the plane is in focus at {expected}"
    );
    let (first, last) = (curve[0].2, curve[curve.len() - 1].2);
    assert!(
        first < 0.3 * peak && last < 0.3 * peak,
        "no clear peak: ends {first}, {last} vs peak {peak}"
    );
    // Rising then falling around the peak (far out, the noise floor is flat).
    let i = curve.iter().position(|p| p.0 == peak_steps).unwrap_or(0);
    assert!(i >= 2 && i + 2 < curve.len(), "peak at the sweep's edge");
    let v: Vec<f64> = curve[i - 2..=i + 2].iter().map(|p| p.2).collect();
    assert!(
        v[0] < v[1] && v[1] < v[2] && v[2] > v[3] && v[3] > v[4],
        "not a peak: {v:?}"
    );
    cam.close(Duration::from_secs(5)).await;
}

#[test]
fn with_packet_loss_no_corrupt_frame_is_accepted_and_frames_are_reacquired() {
    let ip = Ipv4Addr::new(127, 0, 0, 63);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    // Noise off: every frame at one lens position is identical, so any corruption shows.
    let mut rig = Rig::start(ip, &["--lens-position", "641", "--no-noise"]);
    let mut c = config(ip);
    c.pixel_format = Some(PixelFormat::Mono8);
    c.packet_size_bytes = Some(576);
    c.packet_resend = false;
    c.max_reacquire = 20;
    c.frame_timeout_ms = 1_000;
    let mut cam = Camera::open_blocking(c.clone()).expect("open camera");
    assert_eq!(cam.opened_settings().packet_size_bytes, Some(576));

    let positions = [641, 420];
    let mut reference = Vec::new();
    for p in positions {
        rig.command(&format!("lens {p}"));
        reference.push(cam.capture_blocking().expect("reference frame").image);
    }
    assert_ne!(
        reference[0], reference[1],
        "positions must render differently"
    );
    let clean = cam.stats();
    assert_eq!(clean.incomplete_buffers, 0);

    rig.command("loss 0.01");
    let n = 60;
    let mut extra_attempts = 0;
    for i in 0..n {
        let k = i % 2;
        rig.command(&format!("lens {}", positions[k]));
        let f = cam.capture_blocking().expect("capture under packet loss");
        assert!(
            f.image == reference[k],
            "frame {i} (id {}) differs from the clean frame: corrupt frame accepted",
            f.meta.frame_id
        );
        extra_attempts += f.meta.attempts as u64 - 1;
    }
    let stats = cam.stats();
    eprintln!(
        "1% packet loss, {n} frames of {} packets: {stats:?}",
        12288 / (576 - 36) + 3
    );
    assert_eq!(stats.frames, clean.frames + n as u64);
    assert!(
        stats.incomplete_buffers > 0,
        "no buffer was rejected: was loss injected?"
    );
    assert!(stats.reacquisitions > 0);
    assert_eq!(
        stats.reacquisitions - clean.reacquisitions,
        extra_attempts,
        "re-acquisitions must match the extra attempts recorded per frame"
    );
    let rig_stats = rig.command("stats");
    let served = rig_stats["stats"]["frames"].as_u64().unwrap_or(0);
    assert!(
        served >= stats.frames + stats.incomplete_buffers - stats.timeouts,
        "rig served {served} frames for {stats:?}"
    );

    // Past the re-acquisition bound the capture fails with a clear error, never a bad frame.
    rig.command("loss 0.5");
    let mut c2 = c.clone();
    c2.max_reacquire = 2;
    cam.configure_blocking(c2).expect("reconfigure");
    match cam.capture_blocking() {
        Err(CameraError::Incomplete { attempts, last }) => {
            assert_eq!(attempts, 3);
            eprintln!("50% loss: gave up after {attempts} attempts, last: {last}");
        }
        Ok(f) => panic!("accepted frame {} at 50% packet loss", f.meta.frame_id),
        Err(e) => panic!("unexpected error {e}"),
    }
    cam.close_blocking();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killing_and_restarting_the_rig_mid_stream_is_reported_and_recovered() {
    let ip = Ipv4Addr::new(127, 0, 0, 64);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let rig = Rig::start(ip, &["--lens-position", "641"]);
    let mut c = config(ip);
    c.frame_timeout_ms = 1_000;
    c.reconnect.give_up_after_ms = 40_000;
    let cam = Camera::open(c).await.expect("open camera");
    let mut events = cam.subscribe();
    for _ in 0..3 {
        cam.capture().await.expect("capture before the kill");
    }
    rig.kill();
    // Bring the rig back a little later, as a restarted device would.
    let restarter = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(1500));
        Rig::start(ip, &["--lens-position", "641"])
    });
    let f = cam.capture().await.expect("capture across the restart");
    assert_eq!((f.image.width, f.image.height), (128, 96));
    let stats = cam.stats();
    assert!(stats.disconnects >= 1, "{stats:?}");
    assert!(stats.reconnects >= 1, "{stats:?}");
    let mut seen = Vec::new();
    while let Ok(e) = events.try_recv() {
        seen.push(e);
    }
    assert!(
        seen.iter()
            .any(|e| matches!(e, CameraEvent::Disconnected { .. })),
        "no disconnect reported: {seen:?}"
    );
    assert!(
        seen.iter()
            .any(|e| matches!(e, CameraEvent::Reconnected { .. })),
        "no reconnect reported: {seen:?}"
    );
    // And it keeps streaming from the new rig.
    for _ in 0..3 {
        cam.capture().await.expect("capture after the restart");
    }
    eprintln!("restart: {stats:?}, events {seen:?}");
    cam.close(Duration::from_secs(5)).await;
    let _rig = restarter.join().expect("restarted rig");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_camera_lost_while_idle_is_reported_and_reconnected_in_the_background() {
    let ip = Ipv4Addr::new(127, 0, 0, 66);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let rig = Rig::start(ip, &["--lens-position", "641"]);
    let mut c = config(ip);
    c.reconnect.max_backoff_ms = 500;
    let cam = Camera::open(c).await.expect("open camera");
    let mut events = cam.subscribe();
    cam.capture().await.expect("capture");
    rig.kill();
    let wait = |events: &mut tokio::sync::broadcast::Receiver<CameraEvent>| {
        let mut events = events.resubscribe();
        async move {
            loop {
                match events.recv().await {
                    Ok(e) => return e,
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(e) => panic!("event channel closed: {e}"),
                }
            }
        }
    };
    // Nobody is capturing: the heartbeat's control-lost signal alone must surface the loss.
    let lost = tokio::time::timeout(Duration::from_secs(20), wait(&mut events))
        .await
        .expect("no disconnect reported while idle");
    assert!(matches!(lost, CameraEvent::Disconnected { .. }), "{lost:?}");
    assert_eq!(cam.stats().disconnects, 1);
    let pending = wait(&mut events);
    let _rig = Rig::start(ip, &["--lens-position", "641"]);
    let back = tokio::time::timeout(Duration::from_secs(30), pending)
        .await
        .expect("no background reconnect");
    assert!(matches!(back, CameraEvent::Reconnected { .. }), "{back:?}");
    assert_eq!(cam.stats().reconnects, 1);
    let f = cam.capture().await.expect("capture after reconnect");
    assert_eq!(f.meta.attempts, 1);
    cam.close(Duration::from_secs(5)).await;
}

#[test]
fn rig_refuses_an_address_no_interface_carries() {
    // 127.0.0.249 is never added to lo by these tests.
    let out = Command::new(sim_binary())
        .args(["rig", "--scene"])
        .arg(scene("test_plane.toml"))
        .args(["--camera-ip", "127.0.0.249", "--exit-on-eof"])
        .stdin(Stdio::null())
        .output()
        .expect("run focusd-sim rig");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("is the address on an interface"), "{err}");
}

#[test]
fn cli_reports_settings_and_grabs_a_frame_to_png() {
    let ip = Ipv4Addr::new(127, 0, 0, 65);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let _rig = Rig::start(ip, &["--lens-position", "641"]);
    let focusd = env!("CARGO_BIN_EXE_focusd");
    let out = Command::new(focusd)
        .args(["camera", "--ip", &ip.to_string(), "--exposure-us", "7000"])
        .args(["--pixel-format", "Mono16", "--roi", "0,0,64,32", "info"])
        .output()
        .expect("run focusd camera info");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let info: Value = serde_json::from_slice(&out.stdout).expect("info JSON");
    assert_eq!(info["serial"], "FOCUSD-SIM");
    assert_eq!(info["pixel_format"], "Mono16");
    assert_eq!(info["exposure_us"], 7000.0);
    assert_eq!(info["roi"]["width"], 64);

    let dir = tempfile::tempdir().expect("tempdir");
    let png = dir.path().join("frame.png");
    let out = Command::new(focusd)
        .args(["camera", "--ip", &ip.to_string(), "grab", "--out"])
        .arg(&png)
        .output()
        .expect("run focusd camera grab");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: Value = serde_json::from_slice(&out.stdout).expect("grab JSON");
    assert_eq!(meta["meta"]["attempts"], 1);
    // Settings live on the device: the ROI and format of the previous call still hold.
    let img = focusd::imageio::read_image(&png).expect("read grabbed PNG");
    assert_eq!((img.width, img.height, img.bit_depth()), (64, 32, 16));
    assert_eq!(meta["meta"]["pixel_format"], "Mono16");

    // Nobody there: a clear error, not a hang or a panic.
    let out = Command::new(focusd)
        .args(["camera", "--ip", "127.0.0.248", "info"])
        .output()
        .expect("run focusd camera info");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("cannot open camera"), "{err}");
}

#[test]
fn a_camera_opens_by_serial_number_through_discovery() {
    let ip = Ipv4Addr::new(127, 0, 0, 67);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let _rig = Rig::start(ip, &["--serial", "SIM67"]);
    let cam = Camera::open_blocking(CameraConfig::new(DeviceSelector::Serial("SIM67".into())))
        .expect("open by serial");
    // Found by discovery, then opened by address (GigE).
    assert_eq!(cam.opened_settings().serial, "SIM67");
    assert_eq!(cam.opened_settings().address, Some(ip));
    cam.capture_blocking().expect("capture");
    cam.close_blocking();
    assert!(matches!(
        Camera::open_blocking(CameraConfig::new(DeviceSelector::Serial("NO-SUCH".into()))),
        Err(CameraError::Open { .. })
    ));
}

#[test]
fn free_run_capture_never_returns_a_frame_from_before_the_lens_move() {
    let ip = Ipv4Addr::new(127, 0, 0, 68);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let mut rig = Rig::start(ip, &["--lens-position", "641", "--no-noise"]);
    let c = config(ip);
    let mut cam = Camera::open_blocking(c.clone()).expect("open camera");
    let positions = [641, 420];
    let mut reference = Vec::new();
    for p in positions {
        rig.command(&format!("lens {p}"));
        reference.push(cam.capture_blocking().expect("reference frame").image);
    }
    let mut free = c;
    free.trigger = TriggerMode::FreeRun;
    free.frame_rate_hz = Some(100.0);
    let s = cam.configure_blocking(free).expect("free run");
    assert_eq!(s.trigger, TriggerMode::FreeRun);
    assert_eq!(s.frame_rate_hz, Some(100.0));
    for i in 0..12 {
        let k = i % 2;
        rig.command(&format!("lens {}", positions[k]));
        let f = cam.capture_blocking().expect("free-run capture");
        assert!(
            f.image == reference[k],
            "frame {i} predates the move to {}",
            positions[k]
        );
    }
    // Streaming in order: consecutive deliveries, each frame once.
    let mut ids = std::collections::HashSet::new();
    let mut last_seq = None;
    for _ in 0..20 {
        let f = cam.next_frame_blocking().expect("next frame");
        assert!(
            ids.insert(f.meta.frame_id),
            "frame {} twice",
            f.meta.frame_id
        );
        if let Some(prev) = last_seq {
            assert_eq!(f.meta.sequence, prev + 1);
        }
        last_seq = Some(f.meta.sequence);
    }
    cam.close_blocking();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stepping_the_simulated_servo_moves_the_focus_the_camera_sees() {
    let ip = Ipv4Addr::new(127, 0, 0, 69);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let link = dir.path().join("servo");
    let link_arg = link.to_string_lossy().into_owned();
    let _rig = Rig::start(ip, &["--servo-link", &link_arg, "--lens-position", "3000"]);
    let servo = focusd::servo::ServoHandle::connect(focusd::servo::ServoConfig::new(link_arg))
        .await
        .expect("connect to the simulated servo");
    servo
        .wait_ready(Duration::from_secs(20))
        .await
        .expect("servo ready (homed)");
    let cam = Camera::open(config(ip)).await.expect("open camera");
    let mut curve = Vec::new();
    for steps in (450..=850).step_by(50) {
        let report = servo.move_to(steps).await.expect("move");
        assert_eq!(report.lens_position_steps, steps);
        let f = cam.capture().await.expect("capture");
        curve.push((steps, sharpness(&f)));
    }
    eprintln!("servo sweep (steps, sharpness): {curve:?}");
    let (peak, _) = *curve
        .iter()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .expect("non-empty sweep");
    // The plane at 1.0 m is in focus at 641 steps (f = 25 mm, 1000 steps/mm).
    assert!((peak - 641).abs() <= 50, "sharpness peaks at {peak} steps");
    cam.close(Duration::from_secs(5)).await;
    servo.shutdown();
}

#[test]
fn rig_removes_its_servo_link_on_sigterm_and_at_the_end_of_stdin() {
    let ip = Ipv4Addr::new(127, 0, 0, 71);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    for how in ["SIGTERM", "end of stdin"] {
        let dir = tempfile::tempdir().expect("tempdir");
        let link = dir.path().join("servo.pty");
        let mut child = Command::new(sim_binary())
            .args(["rig", "--scene"])
            .arg(scene("test_plane.toml"))
            .args(["--camera-ip", &ip.to_string(), "--servo-link"])
            .arg(&link)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("spawn focusd-sim rig");
        let mut first = String::new();
        std::io::BufRead::read_line(
            &mut std::io::BufReader::new(child.stdout.take().unwrap()),
            &mut first,
        )
        .unwrap();
        assert!(first.contains("\"ready\""), "{first}");
        assert!(link.symlink_metadata().is_ok(), "no link while running");
        if how == "SIGTERM" {
            let ok = Command::new("kill")
                .args(["-TERM", &child.id().to_string()])
                .status()
                .unwrap();
            assert!(ok.success());
        } else {
            drop(child.stdin.take());
        }
        let until = std::time::Instant::now() + Duration::from_secs(20);
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break s;
            }
            if std::time::Instant::now() > until {
                let _ = child.kill();
                panic!("{how}: the rig kept running");
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        assert!(status.success(), "{how}: {status}");
        assert!(
            link.symlink_metadata().is_err(),
            "{how}: the servo link was left behind"
        );
    }
}

#[test]
fn a_camera_that_answers_but_sends_nothing_is_reopened_and_delivers_again() {
    let ip = Ipv4Addr::new(127, 0, 0, 72);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let mut rig = Rig::start(ip, &["--lens-position", "641", "--no-noise"]);
    let mut c = config(ip);
    c.packet_resend = false;
    c.frame_timeout_ms = 500;
    c.max_reacquire = 20;
    let cam = Camera::open_blocking(c).expect("open camera");
    cam.capture_blocking().expect("a first frame");
    // Every packet dropped: the camera answers its registers but no frame arrives, as with a
    // stream that discards everything. After 1.5 s it sends again.
    rig.command("loss 1");
    let back = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(1500));
        rig.command("loss 0");
        rig
    });
    let f = cam
        .capture_blocking()
        .expect("a frame once the camera sends again");
    let stats = cam.stats();
    assert!(f.meta.attempts >= 2, "{:?}", f.meta);
    assert!(stats.timeouts >= 1, "{stats:?}");
    assert_eq!(
        stats.disconnects, 0,
        "an answering camera is not lost: {stats:?}"
    );
    let _rig = back.join().expect("rig");
    cam.capture_blocking().expect("frames after the reopen");
}

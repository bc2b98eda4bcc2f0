//! The daemon end to end: the real `focusd serve` binary against `focusd-sim rig` (simulated
//! servo on a pty, Aravis fake GigE Vision camera on loopback), driven over HTTP. Each test has
//! its own rig on its own 127.0.0.X address (added to `lo`; needs root, as in CI) and its own
//! data directory and port.

// Test code: a panic (unwrap, expect) is the failure report, and killing a child that may
// have exited already needs no answer.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::let_underscore_must_use
)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{Ipv4Addr, SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use focusd::sim_rig::{RigOptions, SimRig};
use serde_json::{json, Value};

fn bin(name: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_BIN_EXE_focusd")).with_file_name(name);
    assert!(
        p.exists(),
        "{} is missing: run `cargo test --workspace`",
        p.display()
    );
    p
}

/// One e2e test at a time: each runs a rig (ray-tracing on every core) and a daemon, and the
/// timing budgets below (renders, moves, heartbeats) are for one rig on the machine's cores,
/// not for eight sharing two.
fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// A running rig (the library's harness), with where its servo link is.
struct Rig {
    inner: SimRig,
    link: PathBuf,
}

impl Rig {
    fn start(ip: Ipv4Addr, dir: &Path, scene: &str, extra: &[&str]) -> Rig {
        let link = dir.join("servo.pty");
        let opts = RigOptions::new(bin("focusd-sim"), repo(&format!("sim/scenes/{scene}")), ip)
            .servo_link(&link)
            .args(extra.iter().copied());
        let inner = SimRig::start(&opts).unwrap_or_else(|e| panic!("rig: {e}"));
        Rig { inner, link }
    }

    fn command(&mut self, line: &str) -> Value {
        self.inner
            .command(line)
            .unwrap_or_else(|e| panic!("rig: {e}"))
    }
}

/// A running `focusd serve`.
struct Daemon {
    child: Option<Child>,
    addr: SocketAddr,
    env: Vec<(String, String)>,
    log: PathBuf,
}

impl Daemon {
    fn start(
        rig: &Rig,
        ip: Ipv4Addr,
        data: &Path,
        port: u16,
        extra_env: &[(&str, &str)],
    ) -> Daemon {
        let addr = SocketAddr::from(([127, 0, 0, 1], port));
        let mut env: Vec<(String, String)> = vec![
            ("FOCUSD__SERVER__LISTEN".into(), addr.to_string()),
            (
                "FOCUSD__STORAGE__DATA_DIR".into(),
                data.display().to_string(),
            ),
        ];
        // The servo link, the camera, and the lens the rig simulates.
        assert_eq!(rig.inner.camera_ip(), ip);
        env.extend(rig.inner.daemon_env());
        for (k, v) in extra_env {
            env.push((k.to_string(), v.to_string()));
        }
        let mut d = Daemon {
            child: None,
            addr,
            env,
            log: data.join("serve.log"),
        };
        d.spawn();
        d
    }

    fn spawn(&mut self) {
        std::fs::create_dir_all(self.log.parent().unwrap()).unwrap();
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.log)
            .unwrap();
        let child = Command::new(bin("focusd"))
            .args(["serve", "--config"])
            .arg(repo("config/focusd.toml"))
            .envs(self.env.iter().cloned())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .expect("spawn focusd serve");
        self.child = Some(child);
        let until = Instant::now() + Duration::from_secs(90);
        loop {
            if let Ok((200, _, _)) = http(self.addr, "GET", "/readyz", None) {
                return;
            }
            assert!(
                Instant::now() < until,
                "not ready in 90 s; log:\n{}",
                self.log_text()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// SIGTERM (graceful) or SIGKILL (crash); waits for the exit.
    fn stop(&mut self, signal: &str) -> Option<i32> {
        let mut c = self.child.take()?;
        Command::new("kill")
            .args([signal, &c.id().to_string()])
            .status()
            .unwrap();
        let until = Instant::now() + Duration::from_secs(20);
        while Instant::now() < until {
            if let Ok(Some(s)) = c.try_wait() {
                return s.code();
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = c.kill();
        let _ = c.wait();
        panic!(
            "focusd serve ignored {signal} for 20 s; log:\n{}",
            self.log_text()
        );
    }

    fn trigger(&self, body: &Value) -> (u16, Value) {
        let (status, _, b) = http(self.addr, "POST", "/v1/captures", Some(body)).unwrap();
        (status, serde_json::from_slice(&b).unwrap_or(Value::Null))
    }

    fn capture(&self, id: &str) -> Value {
        let (s, _, b) = http(self.addr, "GET", &format!("/v1/captures/{id}"), None).unwrap();
        assert_eq!(s, 200, "{}", String::from_utf8_lossy(&b));
        serde_json::from_slice(&b).unwrap()
    }

    /// Poll until the capture reaches a final state (or `pred` holds); never longer than `limit`.
    fn wait(&self, id: &str, limit: Duration, pred: impl Fn(&Value) -> bool) -> Value {
        let until = Instant::now() + limit;
        loop {
            let v = self.capture(id);
            if pred(&v) {
                return v;
            }
            assert!(
                Instant::now() < until,
                "capture {id} stuck: {v}\nlog:\n{}",
                self.log_text()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn is_final(v: &Value) -> bool {
    matches!(v["state"].as_str(), Some("done" | "failed" | "cancelled"))
}

/// One HTTP/1.1 request (Connection: close): status, headers, body.
fn http(
    addr: SocketAddr,
    method: &str,
    path: &str,
    body: Option<&Value>,
) -> std::io::Result<(u16, String, Vec<u8>)> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(2))?;
    s.set_read_timeout(Some(Duration::from_secs(30)))?;
    let body = body.map(|b| b.to_string()).unwrap_or_default();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )?;
    let mut raw = Vec::new();
    s.read_to_end(&mut raw)?;
    let end = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .ok_or_else(|| std::io::Error::other("truncated response"))?;
    let head = String::from_utf8_lossy(&raw[..end]).into_owned();
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    Ok((status, head, raw[end + 4..].to_vec()))
}

fn get_bytes(d: &Daemon, path: &str) -> Vec<u8> {
    let (s, _, b) = http(d.addr, "GET", path, None).unwrap();
    assert_eq!(s, 200, "GET {path}: {}", String::from_utf8_lossy(&b));
    b
}

/// Small, fast captures for the robustness tests.
/// The `data:` lines of `GET /v1/events`, as they arrive (subscribed before this returns).
fn event_lines(addr: SocketAddr) -> mpsc::Receiver<String> {
    let mut sse = TcpStream::connect(addr).unwrap();
    write!(
        sse,
        "GET /v1/events HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept: text/event-stream\r\n\r\n"
    )
    .unwrap();
    let (tx, rx) = mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in BufReader::new(sse).lines().map_while(Result::ok) {
            if line.starts_with("data:") && tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

fn small_rig(ip: Ipv4Addr, dir: &Path, extra: &[&str]) -> Rig {
    let mut args = vec!["--sensor", "256x192", "--samples", "16"];
    args.extend_from_slice(extra);
    Rig::start(ip, dir, "tabletop.toml", &args)
}

const SMALL: &str = r#"{"frames": 5, "focus_near_m": 0.35, "focus_far_m": 1.5}"#;

#[test]
fn tabletop_capture_end_to_end_matches_the_scene_depth() {
    let _serial = one_at_a_time();
    let ip = Ipv4Addr::new(127, 0, 0, 81);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    // The scene's own sensor (1024×768): the size the reconstruction issue's bounds are for.
    let (w, h) = (1024usize, 768usize);
    let rig = Rig::start(ip, dir.path(), "tabletop.toml", &["--sensor", "1024x768"]);
    // With the shared test data, the real detector runs on every frame (its photo cards show
    // a bicycle and people); without it, targets are class-agnostic, from the depth map.
    let detector = repo("config/detectors/yolox_nano.toml");
    let model_there = std::env::var("FOCUSD_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|_| repo("../shared/data"))
        .join("detectors/yolox_nano/yolox_nano.onnx")
        .is_file();
    let detector_env = detector.display().to_string();
    // The simulated camera renders each new lens position on demand (seconds at this size on
    // a loaded CI machine; a real camera answers in milliseconds).
    // The rig's servo holds each move until its render is done: moves take that long too.
    let mut env = vec![
        ("FOCUSD__CAMERA__FRAME_TIMEOUT_MS", "30000"),
        ("FOCUSD__SERVO__MOVE_TIMEOUT_MS", "120000"),
    ];
    if model_there {
        env.push(("FOCUSD__DETECT__MODEL_CONFIG", detector_env.as_str()));
    } else {
        eprintln!("no shared data: class-agnostic targets only");
    }
    let d = Daemon::start(&rig, ip, &dir.path().join("data"), 18781, &env);
    let t0 = Instant::now();
    let (status, v) = d.trigger(&json!({"frames": 17, "focus_near_m": 0.32, "focus_far_m": 1.6}));
    assert_eq!(status, 202, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let done = d.wait(&id, Duration::from_secs(600), is_final);
    assert_eq!(
        done["state"],
        "done",
        "{done}\ndaemon log:\n{}",
        d.log_text()
    );
    eprintln!(
        "trigger → done {:.1} s; timings {}",
        t0.elapsed().as_secs_f64(),
        done["timings"]
    );
    for k in [
        "move_s",
        "exposure_s",
        "transfer_s",
        "reconstruct_s",
        "total_s",
    ] {
        assert!(
            done["timings"][k].as_f64().is_some(),
            "timings lack {k}: {done}"
        );
    }

    // A direct-path capture reconstructs while the lens moves (issue 13 §2), and what it
    // made equals `focusd reconstruct` of the stored stack with the stored job, bit for bit.
    assert_eq!(done["timings"]["streamed"], true, "{done}");
    let after = done["timings"]["after_last_frame_s"].as_f64().unwrap();
    assert!(after > 0.0, "{done}");
    let cdir = dir.path().join("data/captures").join(&id);
    let again = dir.path().join("again");
    let out = Command::new(bin("focusd"))
        .arg("reconstruct")
        .arg(&cdir)
        .arg("--out")
        .arg(&again)
        .arg("--job")
        .arg(cdir.join("job.json"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in [
        "depth_m.pfm",
        "confidence.png",
        "allfocus.png",
        "cloud.ply",
        "targets.json",
    ] {
        let (a, b) = (
            std::fs::read(cdir.join(f)).unwrap(),
            std::fs::read(again.join(f)).unwrap(),
        );
        assert!(a == b, "{f}: streamed and stored-stack products differ");
    }

    // Every advertised result downloads; the cloud is a binary PLY.
    let base = format!("/v1/captures/{id}");
    let ply = get_bytes(&d, &format!("{base}/cloud.ply"));
    assert!(ply.starts_with(b"ply\nformat binary_little_endian 1.0"));
    get_bytes(&d, &format!("{base}/allfocus.png"));
    get_bytes(&d, &format!("{base}/depth.png"));
    get_bytes(&d, &format!("{base}/frames/0.png"));
    let manifest = String::from_utf8(get_bytes(&d, &format!("{base}/stack.toml"))).unwrap();
    let targets: Value =
        serde_json::from_slice(&get_bytes(&d, &format!("{base}/targets.json"))).unwrap();
    let list = targets["targets"].as_array().unwrap();
    assert!(!list.is_empty(), "no targets: {targets}");
    let classes: Vec<&str> = list.iter().filter_map(|t| t["class"].as_str()).collect();
    if model_there {
        assert_eq!(targets["source"], "detector");
        assert!(
            classes.contains(&"bicycle") && classes.contains(&"person"),
            "{classes:?}"
        );
        assert!(done["timings"]["detect_busy_s"].as_f64().unwrap() > 0.0);
    } else {
        assert_eq!(targets["source"], "depth");
    }
    // Each target's cloud holds its points at its depth.
    for t in list {
        assert!(t["points"].as_u64().unwrap() > 0, "{t}");
    }
    let t0_cloud = get_bytes(&d, &format!("{base}/targets/0/cloud.ply"));
    assert!(t0_cloud.starts_with(b"ply\n"));

    // Depth against the scene's exact depth at the reference (farthest-focused) frame.
    let depth_pfm = get_bytes(&d, &format!("{base}/depth.pfm"));
    let p = dir.path().join("depth.pfm");
    std::fs::write(&p, &depth_pfm).unwrap();
    let depth = focusd::imageio::read_depth_m(&p).unwrap();
    assert_eq!((depth.width, depth.height), (w, h));
    let stack: toml::Value = toml::from_str(&manifest).unwrap();
    let far_steps = stack["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["lens_position_steps"].as_integer().unwrap())
        .min()
        .unwrap();
    let scene = focusd_sim::scene::Scene::load(&repo("sim/scenes/tabletop.toml")).unwrap();
    let cam = focusd_sim::render::LensCamera::new(&scene, Some(w as u32), Some(h as u32));
    let optics = (
        2000.0 * cam.aperture_radius_m,
        1000.0 * cam.focal_length_m,
        1e6 * cam.pixel_pitch_m,
    );
    let s_ref = cam.focal_length_m + far_steps as f64 / 1000.0 / 1000.0;
    let (radiance, truth) =
        focusd_sim::render::Renderer::new(&scene, cam, 1).render_pinhole(s_ref, 1);
    // Textured pixels (as the reconstruction issue measures): the true all-in-focus image
    // varies in the 5×5 window around them (std of luma > 0.02); depth from focus has nothing
    // to measure elsewhere.
    let luma: Vec<f32> = radiance
        .rgb
        .chunks_exact(3)
        .map(|c| 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2])
        .collect();
    let textured = |i: usize| {
        let (x, y) = ((i % w) as i64, (i / w) as i64);
        let (mut s, mut s2, mut n) = (0f64, 0f64, 0f64);
        for dy in -2..=2 {
            for dx in -2..=2 {
                let (xx, yy) = (x + dx, y + dy);
                if xx >= 0 && yy >= 0 && xx < w as i64 && yy < h as i64 {
                    let v = luma[yy as usize * w + xx as usize] as f64;
                    s += v;
                    s2 += v * v;
                    n += 1.0;
                }
            }
        }
        (s2 / n - (s / n).powi(2)).max(0.0).sqrt() > 0.02
    };
    let abs_rel = |only_textured: bool| {
        let mut rel: Vec<f64> = (0..w * h)
            .filter(|&i| !only_textured || textured(i))
            .filter(|&i| depth.data[i].is_finite() && truth[i].is_finite() && truth[i] > 0.0)
            .map(|i| ((depth.data[i] - truth[i]) / truth[i]).abs() as f64)
            .collect();
        rel.sort_by(f64::total_cmp);
        let n = rel.len();
        (rel.get(n / 2).copied().unwrap_or(f64::NAN), n)
    };
    let (median_all, n_all) = abs_rel(false);
    let (median_tex, n_tex) = abs_rel(true);
    eprintln!(
        "tabletop via the daemon: median AbsRel {median_all:.4} over {n_all} px, \
         {median_tex:.4} over {n_tex} textured px"
    );
    assert!(n_all > w * h / 2, "only {n_all} valid depths");
    // Measured through the daemon with the photo cards: median AbsRel 0.0126 (all) / 0.0053
    // (textured); 0.0155 / 0.0053 with the fine focus measure alone (no coarse band energy
    // beside it), 0.030 / 0.0082 before the end-of-sweep peak fit and the robust smoothing
    // (the wall sits between the last two frames). The textured bound is the reconstruction
    // issue's (≤ 1 %). A broken acquisition (wrong lens positions, frames out of
    // order, a constant or random map) scores > 0.25; straight-line calibration 0.0097.
    assert!(
        median_tex <= 0.01,
        "median AbsRel on textured px {median_tex:.4}"
    );
    assert!(median_all < 0.045, "median AbsRel {median_all:.4}");
    // Depth edges stay sharp: the foreground does not bleed into the background further than
    // the blur those edges get in the stack (the reconstruction issue's halo criterion).
    let mask: Vec<bool> = (0..w * h).map(textured).collect();
    let edges = focusd::eval::edge_metrics(
        &depth.data,
        &truth,
        Some(&mask),
        w,
        h,
        optics.0,
        optics.1,
        optics.2,
    )
    .expect("the tabletop has depth edges");
    eprintln!(
        "depth edges: halo {} px, blur diameter {:.1} px, far-field bad rate {:.3}",
        edges.halo_width_px, edges.blur_diameter_px, edges.far_field_bad_rate
    );
    assert!(
        (edges.halo_width_px as f64) <= edges.blur_diameter_px,
        "halo {} px wider than the blur {:.1} px",
        edges.halo_width_px,
        edges.blur_diameter_px
    );
}

#[test]
fn queue_full_gets_429_and_concurrent_triggers_all_finish() {
    let _serial = one_at_a_time();
    let ip = Ipv4Addr::new(127, 0, 0, 82);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let rig = small_rig(ip, dir.path(), &[]);
    let d = Daemon::start(
        &rig,
        ip,
        &dir.path().join("data"),
        18782,
        &[("FOCUSD__SERVER__QUEUE_CAPACITY", "1")],
    );
    let body: Value = serde_json::from_str(SMALL).unwrap();
    let (s1, a) = d.trigger(&body);
    assert_eq!(s1, 202, "{a}");
    let a = a["id"].as_str().unwrap().to_string();
    // The first is taken by the orchestrator; then one more fits the queue.
    d.wait(&a, Duration::from_secs(30), |v| v["state"] != "queued");
    let mut only_depth = body.clone();
    only_depth["outputs"] = json!(["depth", "cloud"]);
    let (s2, b) = d.trigger(&only_depth);
    assert_eq!(s2, 202, "{b}");
    let b = b["id"].as_str().unwrap().to_string();
    let (s3, e) = d.trigger(&body);
    assert_eq!(s3, 429, "{e}");
    assert!(
        e["error"]["message"]
            .as_str()
            .unwrap_or("")
            .contains("queue"),
        "{e}"
    );
    for id in [&a, &b] {
        let v = d.wait(id, Duration::from_secs(180), is_final);
        assert_eq!(v["state"], "done", "{v}");
    }
    // The second asked for depth and cloud only: nothing else is kept.
    let status = |f: &str| {
        http(d.addr, "GET", &format!("/v1/captures/{b}/{f}"), None)
            .unwrap()
            .0
    };
    assert_eq!(status("depth.pfm"), 200);
    assert_eq!(status("cloud.ply"), 200);
    assert_eq!(status("allfocus.png"), 404);
    assert_eq!(status("targets.json"), 404);
    let (_, _, list) = http(d.addr, "GET", "/v1/captures", None).unwrap();
    let list: Value = serde_json::from_slice(&list).unwrap();
    let ids: Vec<&str> = list["captures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, vec![b.as_str(), a.as_str()], "newest first");
    let (_, _, metrics) = http(d.addr, "GET", "/metrics", None).unwrap();
    let metrics = String::from_utf8_lossy(&metrics);
    assert!(
        metrics.contains("focusd_servo_retransmissions_total"),
        "{metrics}"
    );
}

#[test]
fn restart_mid_capture_marks_the_capture_failed_with_the_reason() {
    let _serial = one_at_a_time();
    let ip = Ipv4Addr::new(127, 0, 0, 83);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let rig = small_rig(ip, dir.path(), &[]);
    let mut d = Daemon::start(&rig, ip, &dir.path().join("data"), 18783, &[]);
    let body = json!({"frames": 12, "focus_near_m": 0.35, "focus_far_m": 1.5});
    // A crash (SIGKILL) mid-acquisition: at the next start the capture is failed.
    let (_, v) = d.trigger(&body);
    let crashed = v["id"].as_str().unwrap().to_string();
    d.wait(&crashed, Duration::from_secs(60), |v| {
        v["progress"]["frame"].as_u64().unwrap_or(0) >= 2 || is_final(v)
    });
    d.stop("-KILL");
    d.spawn();
    let v = d.capture(&crashed);
    assert_eq!(v["state"], "failed", "{v}");
    assert!(v["error"].as_str().unwrap().contains("acquiring"), "{v}");
    // A graceful stop (SIGTERM) mid-acquisition marks it at once and exits 0.
    let (_, v) = d.trigger(&body);
    let stopped = v["id"].as_str().unwrap().to_string();
    d.wait(&stopped, Duration::from_secs(60), |v| {
        v["progress"]["frame"].as_u64().unwrap_or(0) >= 2 || is_final(v)
    });
    assert_eq!(d.stop("-TERM"), Some(0), "log:\n{}", d.log_text());
    d.spawn();
    let v = d.capture(&stopped);
    assert_eq!(v["state"], "failed", "{v}");
    assert!(
        v["error"].as_str().unwrap_or("").contains("stopped"),
        "{v}\nlog:\n{}",
        d.log_text()
    );
    // And the daemon works after the restarts.
    let (_, v) = d.trigger(&serde_json::from_str(SMALL).unwrap());
    let ok = v["id"].as_str().unwrap().to_string();
    assert_eq!(
        d.wait(&ok, Duration::from_secs(120), is_final)["state"],
        "done"
    );
}

/// A capture's `reconstruct` settings travel typed to the products (job.json, report.json),
/// the reconstruction's steps reach the event stream as it goes, and bad settings are refused
/// naming the field before anything is captured.
#[test]
fn capture_settings_reach_the_products_and_steps_stream_as_events() {
    let _serial = one_at_a_time();
    let ip = Ipv4Addr::new(127, 0, 0, 95);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let rig = small_rig(ip, dir.path(), &[]);
    let d = Daemon::start(&rig, ip, &dir.path().join("data"), 18799, &[]);
    // Refusals name the field: 400 for a name or type, 422 for a range.
    let bad = json!({"frames": 5, "reconstruct": {"params": {"direct": {"radius": 3}}}});
    let (status, v) = d.trigger(&bad);
    assert_eq!(status, 400, "{v}");
    assert_eq!(
        v["error"]["field"], "reconstruct.params.direct.radius",
        "{v}"
    );
    let bad = json!({"frames": 5, "reconstruct": {"params": {"lightfield": {"iterations": 5000}}}});
    let (status, v) = d.trigger(&bad);
    assert_eq!(status, 422, "{v}");
    assert_eq!(
        v["error"]["field"], "reconstruct.params.lightfield.iterations",
        "{v}"
    );
    let (_, _, b) = http(d.addr, "GET", "/v1/captures", None).unwrap();
    let list: Value = serde_json::from_slice(&b).unwrap();
    assert_eq!(
        list["captures"],
        json!([]),
        "refusals created nothing: {list}"
    );

    let events = event_lines(d.addr);
    let body = json!({"frames": 5, "focus_near_m": 0.35, "focus_far_m": 1.5,
                      "outputs": ["depth", "cloud"],
                      "reconstruct": {"params": {"direct": {"window_radius": 3},
                                                 "registration": {"mode": "optics"}},
                                      "min_confidence": 0.45}});
    let (status, v) = d.trigger(&body);
    assert_eq!(status, 202, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let done = d.wait(&id, Duration::from_secs(120), is_final);
    assert_eq!(done["state"], "done", "{done}\nlog:\n{}", d.log_text());
    let job: Value =
        serde_json::from_slice(&get_bytes(&d, &format!("/v1/captures/{id}/job.json"))).unwrap();
    assert_eq!(job["params"]["direct"]["window_radius"], 3, "{job}");
    assert_eq!(job["params"]["registration"]["mode"], "optics", "{job}");
    assert_eq!(job["outputs"], json!(["depth", "cloud"]), "{job}");
    let report: Value =
        serde_json::from_slice(&get_bytes(&d, &format!("/v1/captures/{id}/report.json"))).unwrap();
    assert_eq!(report["parameters"]["direct"]["window_radius"], 3);
    assert_eq!(report["cloud"]["min_confidence"], 0.45);
    // Not asked for: no all-in-focus image, no targets.
    for f in ["allfocus.png", "targets.json"] {
        let (s, _, _) = http(d.addr, "GET", &format!("/v1/captures/{id}/{f}"), None).unwrap();
        assert_eq!(s, 404, "{f}");
    }
    get_bytes(&d, &format!("/v1/captures/{id}/cloud.ply"));
    // The reconstruction's own steps, in order, on the event stream.
    let mut steps: Vec<String> = Vec::new();
    let until = Instant::now() + Duration::from_secs(10);
    while Instant::now() < until {
        let Ok(line) = events.recv_timeout(Duration::from_millis(200)) else {
            if steps.iter().any(|s| s == "regularise") {
                break;
            }
            continue;
        };
        let e: Value = serde_json::from_str(line.trim_start_matches("data:").trim()).unwrap();
        if e["capture"] == id.as_str() {
            if let Some(name) = e["step"]["name"].as_str() {
                assert_eq!(e["stage"], "reconstructing", "{e}");
                assert!(
                    e["step"]["done"].as_u64() <= e["step"]["total"].as_u64(),
                    "{e}"
                );
                if steps.last().map(String::as_str) != Some(name) {
                    steps.push(name.to_string());
                }
            }
        }
    }
    // Streamed while acquiring (direct path): the frames are folded as they come, never
    // loaded back; otherwise the stored stack is.
    let streamed = done["timings"]["streamed"] == true;
    let expected: &[&str] = if streamed {
        &["focus measure", "regularise", "write"]
    } else {
        &["load frames", "focus measure", "regularise"]
    };
    for s in expected {
        assert!(steps.iter().any(|x| x == s), "no {s:?} step in {steps:?}");
    }
    assert!(
        streamed,
        "a direct-path capture with the pool free streams: {done}"
    );
}

#[test]
fn servo_unplugged_mid_capture_retries_or_fails_cleanly() {
    let _serial = one_at_a_time();
    let ip = Ipv4Addr::new(127, 0, 0, 84);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let mut rig = small_rig(ip, dir.path(), &[]);
    let d = Daemon::start(&rig, ip, &dir.path().join("data"), 18784, &[]);
    let (_, v) = d.trigger(&json!({"frames": 9, "focus_near_m": 0.35, "focus_far_m": 1.5}));
    let id = v["id"].as_str().unwrap().to_string();
    d.wait(&id, Duration::from_secs(60), |v| {
        v["progress"]["frame"].as_u64().unwrap_or(0) >= 2 || is_final(v)
    });
    rig.command("servo-disconnect 1500");
    let v = d.wait(&id, Duration::from_secs(120), is_final);
    match v["state"].as_str() {
        Some("done") => {}
        Some("failed") => {
            let e = v["error"].as_str().unwrap();
            assert!(e.contains("lens") || e.contains("servo"), "{v}");
        }
        _ => panic!("{v}"),
    }
    eprintln!(
        "servo unplugged for 1.5 s mid-capture: {} {}",
        v["state"], v["error"]
    );
    // The driver reconnects (and re-homes): the next capture succeeds.
    let (_, _, dev) = http(d.addr, "GET", "/v1/device", None).unwrap();
    eprintln!("device: {}", String::from_utf8_lossy(&dev));
    let (_, v) = d.trigger(&serde_json::from_str(SMALL).unwrap());
    let next = v["id"].as_str().unwrap().to_string();
    assert_eq!(
        d.wait(&next, Duration::from_secs(120), is_final)["state"],
        "done"
    );
}

#[test]
fn camera_packet_loss_during_a_capture_is_recovered() {
    let _serial = one_at_a_time();
    let ip = Ipv4Addr::new(127, 0, 0, 85);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    // 1.5 % of ≈ 36 packets per frame: a frame is hit with probability ≈ 0.4 per attempt.
    let rig = small_rig(ip, dir.path(), &["--packet-loss", "0.015"]);
    // A lossy link is configured for more re-acquisitions than the default 3.
    let d = Daemon::start(
        &rig,
        ip,
        &dir.path().join("data"),
        18785,
        &[("FOCUSD__CAMERA__MAX_REACQUIRE", "8")],
    );
    let stats = |frames_at_least: u64| {
        // The device state is refreshed twice a second.
        let until = Instant::now() + Duration::from_secs(5);
        loop {
            let (_, _, dev) = http(d.addr, "GET", "/v1/device", None).unwrap();
            let dev: Value = serde_json::from_slice(&dev).unwrap();
            let s = dev["camera"]["stats"].clone();
            if s["frames"].as_u64().unwrap_or(0) >= frames_at_least || Instant::now() > until {
                return s;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    // Capture until the loss has hit at least one frame (losses are random).
    let mut delivered = 0;
    for _ in 0..5 {
        let (_, v) = d.trigger(&json!({"frames": 9, "focus_near_m": 0.35, "focus_far_m": 1.5}));
        let id = v["id"].as_str().unwrap().to_string();
        // Mid-capture the counters are live (the capture holds the camera for its whole length).
        let mid = d.wait(&id, Duration::from_secs(120), |v| {
            is_final(v) || v["progress"]["frame"].as_u64().unwrap_or(0) >= 4
        });
        if !is_final(&mid) {
            let s = stats(delivered + 3);
            assert!(
                s["frames"].as_u64().unwrap_or(0) >= delivered + 3,
                "frozen mid-capture: {s} at {mid}"
            );
        }
        let v = d.wait(&id, Duration::from_secs(120), is_final);
        // Re-acquired frames, or (rarely: one frame hit 9 times) a clean failure naming the
        // camera; never a hang, never a corrupt frame.
        match v["state"].as_str() {
            Some("done") => delivered += 9,
            Some("failed") => assert!(v["error"].as_str().unwrap().contains("camera"), "{v}"),
            _ => panic!("{v}"),
        }
        let s = stats(delivered);
        eprintln!("camera under 1.5% packet loss: {} {s}", v["state"]);
        assert!(s["frames"].as_u64().unwrap_or(0) >= delivered, "{s}");
        if s["incomplete_buffers"].as_u64().unwrap_or(0) > 0 {
            assert!(s["reacquisitions"].as_u64().unwrap_or(0) > 0, "{s}");
            // The capture that was hit says so, and the metrics count it.
            if v["state"] == "done" && v["camera"]["incomplete_buffers"].as_u64().unwrap_or(0) > 0 {
                assert!(
                    v["camera"]["reacquisitions"].as_u64().unwrap_or(0) > 0,
                    "{v}"
                );
            }
            let (_, _, m) = http(d.addr, "GET", "/metrics", None).unwrap();
            let m = String::from_utf8_lossy(&m);
            assert!(m.contains("focusd_camera_disconnects_total"), "{m}");
            let dropped: u64 = m
                .lines()
                .find_map(|l| l.strip_prefix("focusd_camera_dropped_frames_total "))
                .and_then(|v| v.trim().parse().ok())
                .unwrap_or(0);
            assert!(dropped > 0, "{m}");
            return;
        }
    }
    panic!("no frame lost a packet in 5 captures at 1.5 % loss");
}

#[test]
fn slow_renders_do_not_cost_the_camera_its_heartbeat() {
    let _serial = one_at_a_time();
    let ip = Ipv4Addr::new(127, 0, 0, 88);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    // Every render takes over 4 s: longer than the fake camera's 3 s heartbeat timeout. Were
    // it done on the camera's thread (which also answers control packets), each frame would
    // cost the daemon its control of the camera; the rig renders while its servo holds the
    // move open instead.
    let rig = small_rig(
        ip,
        dir.path(),
        &["--render-delay-ms", "4000", "--prerender"],
    );
    let d = Daemon::start(&rig, ip, &dir.path().join("data"), 18788, &[]);
    let (_, v) = d.trigger(&json!({"frames": 3, "focus_near_m": 0.5, "focus_far_m": 1.0}));
    let id = v["id"].as_str().unwrap().to_string();
    let v = d.wait(&id, Duration::from_secs(180), is_final);
    assert_eq!(v["state"], "done", "{v}\ndaemon log:\n{}", d.log_text());
    assert_eq!(v["camera"]["disconnects"], 0, "{v}");
    assert_eq!(v["camera"]["timeouts"], 0, "{v}");
    // The moves waited for the renders (the servo held them), the frames did not.
    assert!(v["timings"]["move_s"].as_f64().unwrap() > 3.0 * 4.0, "{v}");
    let (_, _, dev) = http(d.addr, "GET", "/v1/device", None).unwrap();
    let dev: Value = serde_json::from_slice(&dev).unwrap();
    assert_eq!(dev["camera"]["stats"]["disconnects"], 0, "{dev}");
    assert_eq!(dev["camera"]["connected"], true, "{dev}");
}

#[test]
fn invalid_config_exits_2_naming_the_key() {
    let _serial = one_at_a_time();
    let out = Command::new(bin("focusd"))
        .args(["serve", "--config"])
        .arg(repo("config/focusd.toml"))
        .env("FOCUSD__SERVER__WORKERS", "0")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("server.workers"), "{err}");
    let out = Command::new(bin("focusd"))
        .args(["serve", "--check-config", "--config"])
        .arg(repo("config/focusd.toml"))
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["server"]["listen"], "127.0.0.1:8740");
}

#[test]
fn the_binary_answers_bad_requests_with_4xx_json_even_without_devices() {
    let _serial = one_at_a_time();
    // No rig: the servo port and camera are absent, so the daemon is alive but not ready.
    let dir = tempfile::tempdir().unwrap();
    let addr = SocketAddr::from(([127, 0, 0, 1], 18786));
    let mut child = Command::new(bin("focusd"))
        .args(["serve", "--config"])
        .arg(repo("config/focusd.toml"))
        .env("FOCUSD__SERVER__LISTEN", addr.to_string())
        .env("FOCUSD__STORAGE__DATA_DIR", dir.path().join("data"))
        .env("FOCUSD__SERVO__PORT", dir.path().join("no-such-tty"))
        .env("FOCUSD__CAMERA__DEVICE", "127.0.0.254")
        .env("FOCUSD__SERVER__MAX_BODY_BYTES", "4096")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.path().join("serve.log")).unwrap())
        .spawn()
        .unwrap();
    let log = || std::fs::read_to_string(dir.path().join("serve.log")).unwrap_or_default();
    let until = Instant::now() + Duration::from_secs(60);
    while http(addr, "GET", "/healthz", None).map(|r| r.0).ok() != Some(200) {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("focusd serve exited ({status}):\n{}", log());
        }
        assert!(
            Instant::now() < until,
            "focusd serve did not answer:\n{}",
            log()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(http(addr, "GET", "/readyz", None).unwrap().0, 503);
    let raw = |body: &str| {
        let mut s = TcpStream::connect(addr).unwrap();
        write!(
            s,
            "POST /v1/captures HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
            body.len()
        )
        .unwrap();
        let mut out = Vec::new();
        s.read_to_end(&mut out).unwrap();
        let text = String::from_utf8_lossy(&out).into_owned();
        let status: u16 = text.split_whitespace().nth(1).unwrap().parse().unwrap();
        let json: Value = text
            .split_once("\r\n\r\n")
            .and_then(|(_, b)| serde_json::from_str(b).ok())
            .unwrap_or(Value::Null);
        (status, json)
    };
    let cases: &[(&str, u16, &str)] = &[
        ("{not json", 400, ""),
        (r#"{"frames": "many"}"#, 400, "frames"),
        (r#"{"framez": 3}"#, 400, "framez"),
        (r#"{"frames": 1}"#, 422, "frames"),
        (r#"{"exposure_us": -1}"#, 422, "exposure_us"),
        (r#"{"method": "guess"}"#, 422, "method"),
        (
            r#"{"focus_near_m": 3, "focus_far_m": 1}"#,
            422,
            "focus_far_m",
        ),
    ];
    for (body, status, field) in cases {
        let (s, v) = raw(body);
        assert_eq!(s, *status, "{body}: {v}");
        assert!(v["error"]["message"].is_string(), "{body}: {v}");
        if !field.is_empty() {
            assert_eq!(v["error"]["field"], *field, "{body}: {v}");
        }
    }
    let (s, v) = raw(&format!("{{\"targets\": [\"{}\"]}}", "x".repeat(8000)));
    assert_eq!(s, 413, "{v}");
    let (s, _, b) = http(addr, "GET", "/v1/captures/..%2F..%2Fetc%2Fpasswd", None).unwrap();
    assert_eq!(s, 400, "{}", String::from_utf8_lossy(&b));
    let (s, _, _) = http(
        addr,
        "GET",
        "/v1/captures/0190d1b2-0000-7000-8000-000000000000/depth.pfm",
        None,
    )
    .unwrap();
    assert_eq!(s, 404);
    // A valid trigger is accepted and queued while the devices are away.
    let (s, _, b) = http(addr, "POST", "/v1/captures", Some(&json!({"frames": 3}))).unwrap();
    assert_eq!(s, 202, "{}", String::from_utf8_lossy(&b));
    let _ = child.kill();
    let _ = child.wait();
}

/// Processes running `focusd reconstruct` on `dir` (from /proc).
fn reconstructions_of(dir: &Path) -> Vec<u32> {
    let needle = dir.display().to_string();
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Some(pid) = entry.file_name().to_str().and_then(|n| n.parse().ok()) else {
            continue;
        };
        let Ok(raw) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = raw
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if args.iter().any(|a| a == "reconstruct") && args.iter().any(|a| a.contains(&needle)) {
            pids.push(pid);
        }
    }
    pids
}

/// Poll a capture every 20 ms until `pred` (reconstruction stages can be short).
fn wait_closely(d: &Daemon, id: &str, limit: Duration, pred: impl Fn(&Value) -> bool) -> Value {
    let until = Instant::now() + limit;
    loop {
        let v = d.capture(id);
        if pred(&v) || is_final(&v) || Instant::now() > until {
            return v;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn reconstructing(v: &Value) -> bool {
    v["state"] == "processing" && v["progress"]["stage"] == "reconstructing"
}

#[test]
fn cancel_and_crash_while_reconstructing_leave_no_worker_and_one_daemon_per_data_dir() {
    let _serial = one_at_a_time();
    let ip = Ipv4Addr::new(127, 0, 0, 89);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let rig = small_rig(ip, dir.path(), &[]);
    let mut d = Daemon::start(&rig, ip, &data, 18789, &[]);
    // The light-field path: a reconstruction long enough to be caught in the act.
    let body =
        json!({"frames": 5, "focus_near_m": 0.35, "focus_far_m": 1.5, "method": "lightfield"});

    // A cancel while the reconstruction runs stops it, and the capture stays cancelled.
    let (_, v) = d.trigger(&body);
    let id = v["id"].as_str().unwrap().to_string();
    let v = wait_closely(&d, &id, Duration::from_secs(120), reconstructing);
    assert!(reconstructing(&v), "never seen reconstructing: {v}");
    let cdir = data.join("captures").join(&id);
    let (status, _, b) = http(d.addr, "DELETE", &format!("/v1/captures/{id}"), None).unwrap();
    assert_eq!(status, 202, "{}", String::from_utf8_lossy(&b));
    std::thread::sleep(Duration::from_secs(3));
    let v = d.capture(&id);
    assert_eq!(v["state"], "cancelled", "{v}\nlog:\n{}", d.log_text());
    assert!(
        reconstructions_of(&cdir).is_empty(),
        "the worker still runs"
    );
    assert!(
        d.log_text().contains("reconstruction stopped"),
        "{}",
        d.log_text()
    );

    // A second daemon on the same data directory refuses to start, naming the first, and
    // touches nothing (its recovery would have failed the first one's live capture).
    let (_, v) = d.trigger(&body);
    let live = v["id"].as_str().unwrap().to_string();
    wait_closely(&d, &live, Duration::from_secs(60), |v| {
        v["state"] == "acquiring"
    });
    let pid = d.child.as_ref().unwrap().id();
    let mut second = Command::new(bin("focusd"))
        .args(["serve", "--config"])
        .arg(repo("config/focusd.toml"))
        .envs(d.env.iter().cloned())
        .env("FOCUSD__SERVER__LISTEN", "127.0.0.1:18790")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let until = Instant::now() + Duration::from_secs(30);
    let code = loop {
        if let Some(s) = second.try_wait().unwrap() {
            break s.code();
        }
        if Instant::now() > until {
            let _ = second.kill();
            panic!("a second focusd on the same data dir kept running");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut second.stderr.take().unwrap(), &mut err).unwrap();
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains(&format!("pid {pid}")), "{err}");
    assert_ne!(
        d.capture(&live)["state"],
        "failed",
        "the second instance repaired it"
    );

    // A crash (SIGKILL) of the daemon while reconstructing takes its worker with it.
    let v = wait_closely(&d, &live, Duration::from_secs(120), reconstructing);
    if reconstructing(&v) {
        let ldir = data.join("captures").join(&live);
        // The stage is published just before the worker is spawned: wait for the worker.
        let until = Instant::now() + Duration::from_secs(10);
        while reconstructions_of(&ldir).is_empty() && !is_final(&d.capture(&live)) {
            assert!(
                Instant::now() < until,
                "reconstructing for 10 s without a worker\nlog:\n{}",
                d.log_text()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        d.stop("-KILL");
        let until = Instant::now() + Duration::from_secs(5);
        while !reconstructions_of(&ldir).is_empty() {
            assert!(Instant::now() < until, "the worker outlived the daemon");
            std::thread::sleep(Duration::from_millis(50));
        }
    } else {
        eprintln!("reconstruction finished before it could be crashed: {v}");
    }
}

/// Resident set (kB) and open descriptors of a process.
fn rss_kb_and_fds(pid: u32) -> (u64, usize) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .map(|d| d.count())
        .unwrap_or(0);
    (rss, fds)
}

/// RSS and descriptors once the daemon has been idle a moment (the fewest of three looks).
fn settled(pid: u32) -> (u64, usize) {
    (0..3)
        .map(|_| {
            std::thread::sleep(Duration::from_millis(300));
            rss_kb_and_fds(pid)
        })
        .min_by_key(|r| r.1)
        .unwrap_or((0, 0))
}

/// Back-to-back captures on one daemon (renders cached after the first): every one done,
/// no descriptor leak, memory flat after warm-up, retention holding its bound. `FOCUSD_SOAK`
/// sets the count (the soak run: `FOCUSD_SOAK=1000 cargo test --test daemon_e2e soak --
/// --ignored --nocapture`); the default short run is in CI.
fn soak(captures: usize, port: u16, ip: Ipv4Addr) {
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let rig = small_rig(ip, dir.path(), &[]);
    let keep = 8usize;
    let keep_s = keep.to_string();
    let d = Daemon::start(
        &rig,
        ip,
        &data,
        port,
        &[("FOCUSD__STORAGE__RETENTION_MAX_CAPTURES", keep_s.as_str())],
    );
    let pid = d.child.as_ref().unwrap().id();
    let body: Value = serde_json::from_str(SMALL).unwrap();
    let warm = (captures / 5).clamp(3, 50);
    let mut after_warmup = (0, 0);
    let t0 = Instant::now();
    for k in 0..captures {
        let (s, v) = d.trigger(&body);
        assert_eq!(s, 202, "capture {k}: {v}");
        let id = v["id"].as_str().unwrap().to_string();
        let v = d.wait(&id, Duration::from_secs(120), is_final);
        assert_eq!(
            v["state"],
            "done",
            "capture {k}: {v}\nlog:\n{}",
            d.log_text()
        );
        if k + 1 == warm {
            after_warmup = settled(pid);
        }
    }
    let end = settled(pid);
    let growth = end.0 as f64 / after_warmup.0.max(1) as f64 - 1.0;
    eprintln!(
        "soak: {captures} captures in {:.0} s ({:.2} s each); daemon RSS {} kB after {warm}, \
         {} kB at the end ({:+.1} %); fds {} → {}",
        t0.elapsed().as_secs_f64(),
        t0.elapsed().as_secs_f64() / captures as f64,
        after_warmup.0,
        end.0,
        100.0 * growth,
        after_warmup.1,
        end.1
    );
    // A descriptor or two may be in flight (an HTTP connection closing, a child's pipes).
    assert!(
        end.1 <= after_warmup.1 + 2,
        "descriptors leaked: {after_warmup:?} → {end:?}"
    );
    assert!(
        growth < 0.05,
        "RSS grew {:.1} % after warm-up",
        100.0 * growth
    );
    // Retention: the index and the directory hold the bound.
    let (_, _, b) = http(d.addr, "GET", "/v1/captures?limit=1000", None).unwrap();
    let list: Value = serde_json::from_slice(&b).unwrap();
    let n = list["captures"].as_array().unwrap().len();
    let dirs = std::fs::read_dir(data.join("captures")).unwrap().count();
    assert!(
        n <= keep && dirs <= keep,
        "retention: {n} rows, {dirs} directories"
    );
    // No temporary files left behind.
    for f in files_under(&data.join("captures")) {
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        assert!(!name.contains(".tmp"), "temporary file left: {name}");
    }
}

#[test]
fn a_short_soak_keeps_memory_descriptors_and_retention_flat() {
    let _serial = one_at_a_time();
    soak(30, 18791, Ipv4Addr::new(127, 0, 0, 90));
}

#[test]
#[ignore = "long: FOCUSD_SOAK=1000 … -- --ignored"]
fn soak_many_captures() {
    let _serial = one_at_a_time();
    let n = std::env::var("FOCUSD_SOAK")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1000);
    soak(n, 18792, Ipv4Addr::new(127, 0, 0, 91));
}

/// Files under `dir`, recursively.
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(d) = pending.pop() {
        for entry in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = entry.path();
            if p.is_dir() {
                pending.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// `kill -9` at seeded random points of the capture life cycle (queued, acquiring, processing,
/// reconstructing, or a random moment), a restart after each, and then: every capture final,
/// every failure with its reason, no temporary file, every stored PNG decodes, every done
/// stack passes `focusd stack check`, and a new capture completes. `FOCUSD_CRASH_SEED` and
/// `FOCUSD_CRASH_ROUNDS` replay or lengthen it.
#[test]
fn kill_9_at_random_points_loses_nothing_and_leaves_nothing_half_done() {
    let _serial = one_at_a_time();
    let ip = Ipv4Addr::new(127, 0, 0, 92);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let env_or = |k: &str, d: u64| {
        std::env::var(k)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(d)
    };
    let seed = env_or("FOCUSD_CRASH_SEED", 0x5eed_f0c5);
    let rounds = env_or("FOCUSD_CRASH_ROUNDS", 6);
    eprintln!("crash loop: seed {seed:#x}, {rounds} rounds");
    // xorshift64*: reproducible without a dependency.
    let mut state = seed | 1;
    let mut next = move |n: u64| {
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        state.wrapping_mul(0x2545_f491_4f6c_dd1d) % n
    };
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let rig = small_rig(ip, dir.path(), &[]);
    let mut d = Daemon::start(&rig, ip, &data, 18793, &[]);
    let mut ids = Vec::new();
    let mut hit = Vec::new();
    for round in 0..rounds {
        // Two captures: the first is the one the kill aims at, the second waits in the queue
        // behind it (or runs, when the kill comes late).
        let method = if next(2) == 0 { "direct" } else { "lightfield" };
        let frames = 4 + next(5);
        let body =
            json!({"frames": frames, "focus_near_m": 0.35, "focus_far_m": 1.5, "method": method});
        let (s, v) = d.trigger(&body);
        assert_eq!(s, 202, "{v}");
        let aim = v["id"].as_str().unwrap().to_string();
        let (s, v) = d.trigger(&json!({"frames": 4, "focus_near_m": 0.35, "focus_far_m": 1.5}));
        assert_eq!(s, 202, "{v}");
        ids.push(aim.clone());
        ids.push(v["id"].as_str().unwrap().to_string());
        let phase = next(5);
        let at = next(frames);
        let limit = Duration::from_secs(120);
        let seen = match phase {
            0 => wait_closely(&d, &aim, limit, |v| {
                v["state"] == "acquiring" && v["progress"]["frame"].as_u64().unwrap_or(0) >= at
            }),
            1 => wait_closely(&d, &aim, limit, |v| v["state"] == "processing"),
            2 => wait_closely(&d, &aim, limit, reconstructing),
            3 => {
                std::thread::sleep(Duration::from_millis(next(4000)));
                d.capture(&aim)
            }
            _ => d.capture(&aim),
        };
        std::thread::sleep(Duration::from_millis(next(150)));
        let what = format!(
            "{}/{}",
            seen["state"].as_str().unwrap_or("?"),
            seen["progress"]["stage"].as_str().unwrap_or("-")
        );
        eprintln!("round {round}: {method}, {frames} frames, kill -9 at {what}");
        hit.push(what);
        let pid = d.child.as_ref().unwrap().id();
        d.stop("-KILL");
        // The window no timing hits reliably: a kill between an atomic write's temporary file
        // and its rename (what `write_file_atomic` leaves is `.NAME.tmp-PID`).
        let cdir = data.join("captures").join(&aim);
        if round == 0 && cdir.is_dir() {
            std::fs::write(
                cdir.join(format!(".frame_00.png.tmp-{pid}")),
                b"\x89PNG half",
            )
            .unwrap();
        }
        d.spawn();
    }
    assert!(
        d.log_text().contains("removed temporary files"),
        "{}",
        d.log_text()
    );
    // What a restart re-queued (complete stacks) finishes; everything else is already final.
    for id in &ids {
        d.wait(id, Duration::from_secs(180), is_final);
    }
    let (_, _, b) = http(d.addr, "GET", "/v1/captures?limit=1000", None).unwrap();
    let list: Value = serde_json::from_slice(&b).unwrap();
    let list = list["captures"].as_array().unwrap();
    assert_eq!(list.len(), ids.len(), "captures lost or added: {list:?}");
    let mut done = 0;
    for c in list {
        let id = c["id"].as_str().unwrap();
        let c = d.capture(id);
        assert!(is_final(&c), "{c}");
        if c["state"] == "failed" {
            assert!(
                c["error"].as_str().is_some_and(|e| !e.is_empty()),
                "failed without a reason: {c}"
            );
        }
        if c["state"] == "done" {
            done += 1;
            let out = Command::new(bin("focusd"))
                .args(["stack", "check"])
                .arg(data.join("captures").join(id))
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "stack check {id}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }
    let files = files_under(&data.join("captures"));
    let mut pngs = 0;
    for f in &files {
        let name = f.file_name().unwrap().to_string_lossy();
        assert!(
            !name.contains(".tmp"),
            "temporary file left: {}",
            f.display()
        );
        if name.ends_with(".png") {
            image::open(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            pngs += 1;
        }
    }
    eprintln!(
        "crash loop: kills at {hit:?}; {} captures, {done} done, {pngs} PNGs decode",
        list.len()
    );
    // And the daemon still works.
    let (_, v) = d.trigger(&serde_json::from_str(SMALL).unwrap());
    let id = v["id"].as_str().unwrap().to_string();
    let v = d.wait(&id, Duration::from_secs(120), is_final);
    assert_eq!(v["state"], "done", "{v}\nlog:\n{}", d.log_text());
}

/// Schemathesis (`scripts/setup.sh` pins it into `.venv`) against the daemon on the simulated
/// rig, every check, a fixed seed and a bounded example count: 0 failures. Two runs: the file
/// operations aimed at one capture that ended `done` (`tests/schemathesis/results.toml`), then
/// every operation with generated ids (`tests/schemathesis/schemathesis.toml`, which names the
/// checks it relaxes and why). `FOCUSD_ST_SEED` and `FOCUSD_ST_EXAMPLES` replay or widen it.
#[test]
fn schemathesis_finds_no_contract_violation() {
    let _serial = one_at_a_time();
    let st = repo(".venv/bin/st");
    if !st.is_file() {
        assert!(
            std::env::var_os("CI").is_none(),
            "{} is missing: scripts/setup.sh installs it",
            st.display()
        );
        eprintln!(
            "skipped: no schemathesis at {} (run scripts/setup.sh)",
            st.display()
        );
        return;
    }
    let ip = Ipv4Addr::new(127, 0, 0, 93);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let rig = small_rig(ip, dir.path(), &[]);
    let d = Daemon::start(&rig, ip, &dir.path().join("data"), 18795, &[]);
    let (s, v) = d.trigger(&serde_json::from_str(SMALL).unwrap());
    assert_eq!(s, 202, "{v}");
    let done = v["id"].as_str().unwrap().to_string();
    let v = d.wait(&done, Duration::from_secs(120), is_final);
    assert_eq!(v["state"], "done", "{v}");
    let seed = std::env::var("FOCUSD_ST_SEED").unwrap_or_else(|_| "1".into());
    let examples = std::env::var("FOCUSD_ST_EXAMPLES").unwrap_or_else(|_| "100".into());
    let schema = format!("http://{}/v1/openapi.json", d.addr);
    let run = |config: &str, extra: &[&str]| {
        let t0 = Instant::now();
        let out = Command::new(&st)
            .arg("--config-file")
            .arg(repo(&format!("tests/schemathesis/{config}")))
            .args(["run", &schema, "--seed", &seed, "--max-examples", &examples])
            .args(["--workers", "1", "--request-timeout", "10", "--no-color"])
            // Nothing kept between runs: the same seed tests the same cases.
            .args(["--generation-database", "none"])
            .args(extra)
            .env("FOCUSD_DONE_ID", &done)
            .current_dir(dir.path())
            .output()
            .expect("run schemathesis");
        let text = String::from_utf8_lossy(&out.stdout).into_owned()
            + &String::from_utf8_lossy(&out.stderr);
        let summary = text
            .lines()
            .rev()
            .find(|l| l.contains(" in ") && l.starts_with('='))
            .unwrap_or("")
            .to_string();
        eprintln!(
            "schemathesis {config}: {summary} ({:.0} s)",
            t0.elapsed().as_secs_f64()
        );
        assert!(
            out.status.success(),
            "schemathesis {config} (seed {seed}) failed:\n{text}\ndaemon log:\n{}",
            d.log_text()
        );
    };
    run(
        "results.toml",
        &["--include-path-regex", r"^/v1/captures/\{id\}/."],
    );
    run("schemathesis.toml", &[]);
    // The daemon is still whole after it all.
    let (s, _, b) = http(d.addr, "GET", "/healthz", None).unwrap();
    assert_eq!(s, 200, "{}", String::from_utf8_lossy(&b));
}

/// Run `focusd calibrate` (or `calibrate check`) against a rig, placing the target through the
/// rig's control channel whenever the command asks for it; returns (exit code, stdout).
fn run_calibrate(
    rig: &mut Rig,
    ip: Ipv4Addr,
    args: &[&str],
    env: &[(&str, &str)],
) -> (i32, String) {
    let mut child = Command::new(bin("focusd"))
        .arg("calibrate")
        .args(args)
        .env("FOCUSD__SERVO__PORT", &rig.link)
        .env("FOCUSD__CAMERA__DEVICE", ip.to_string())
        // The rig renders each new position on demand (a real camera answers in ms).
        .env("FOCUSD__CAMERA__FRAME_TIMEOUT_MS", "30000")
        .env("FOCUSD__SERVO__MOVE_TIMEOUT_MS", "120000")
        .envs(env.iter().copied())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn focusd calibrate");
    let mut stdin = child.stdin.take().unwrap();
    let stdout = child.stdout.take().unwrap();
    let (tx, lines) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut out = String::new();
    let until = Instant::now() + Duration::from_secs(900);
    loop {
        match lines.recv_timeout(Duration::from_secs(1)) {
            Ok(line) => {
                eprintln!("calibrate: {line}");
                if let Some(rest) = line.strip_prefix("place the target at ") {
                    let z = rest.split_whitespace().next().unwrap();
                    rig.command(&format!("target {z}"));
                    writeln!(stdin).unwrap();
                    stdin.flush().unwrap();
                }
                out.push_str(&line);
                out.push('\n');
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
            Err(mpsc::RecvTimeoutError::Timeout) => {
                assert!(Instant::now() < until, "calibrate hung; said:\n{out}");
            }
        }
    }
    let status = child.wait().unwrap();
    (status.code().unwrap_or(-1), out)
}

/// Capture the slanted plane through a daemon and return its median AbsRel against the scene's
/// exact depth at the reference frame, for a lens of focal length `f_mm`, `steps_per_mm` and
/// `breathing` (what the rig truly has), and the manifest's frames.
fn slanted_plane_abs_rel(
    d: &Daemon,
    f_mm: f64,
    steps_per_mm: f64,
    breathing: f64,
) -> (f64, Vec<toml::Value>) {
    let (w, h) = (512usize, 384usize);
    let (status, v) = d.trigger(&json!({"frames": 17, "focus_near_m": 0.55, "focus_far_m": 3.3}));
    assert_eq!(status, 202, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let done = d.wait(&id, Duration::from_secs(600), is_final);
    assert_eq!(done["state"], "done", "{done}\nlog:\n{}", d.log_text());
    let base = format!("/v1/captures/{id}");
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("depth.pfm");
    std::fs::write(&p, get_bytes(d, &format!("{base}/depth.pfm"))).unwrap();
    let depth = focusd::imageio::read_depth_m(&p).unwrap();
    assert_eq!((depth.width, depth.height), (w, h));
    let manifest = String::from_utf8(get_bytes(d, &format!("{base}/stack.toml"))).unwrap();
    let stack: toml::Value = toml::from_str(&manifest).unwrap();
    let frames = stack["frames"].as_array().unwrap().clone();
    // The reference is the farthest-focused frame: the fewest steps.
    let far_steps = frames
        .iter()
        .map(|f| f["lens_position_steps"].as_integer().unwrap())
        .min()
        .unwrap();
    let path = repo("sim/scenes/slanted_plane.toml");
    let scene = focusd_sim::scene::Scene::load(&path)
        .unwrap()
        .with_focal_length_mm(f_mm, path.parent().unwrap())
        .unwrap();
    let cam = focusd_sim::render::LensCamera::new(&scene, Some(w as u32), Some(h as u32));
    let f = cam.focal_length_m;
    let s_ref = f + far_steps as f64 / steps_per_mm / 1000.0;
    // The rig's lens breathes `breathing` of the thin lens about infinity: its image scale at
    // s_ref is a pinhole's at f + breathing·(s_ref − f).
    let (_, truth) = focusd_sim::render::Renderer::new(&scene, cam, 1)
        .render_pinhole(f + breathing * (s_ref - f), 1);
    let mut rel: Vec<f64> = (0..w * h)
        .filter(|&i| depth.data[i].is_finite() && truth[i].is_finite() && truth[i] > 0.0)
        .map(|i| ((depth.data[i] - truth[i]) / truth[i]).abs() as f64)
        .collect();
    assert!(rel.len() > w * h / 2, "only {} valid depths", rel.len());
    rel.sort_by(f64::total_cmp);
    (rel[rel.len() / 2], frames)
}

#[test]
fn calibrate_makes_an_off_nominal_rig_as_accurate_as_a_true_one() {
    let _serial = one_at_a_time();
    let ip = Ipv4Addr::new(127, 0, 0, 94);
    let Some(_lo) = focusd_sim::loopback::LoopbackAddress::acquire_or_skip(ip) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let small = ["--sensor", "512x384", "--samples", "16"];
    // The lens is 25.4 mm where its label (the config) says 25 mm, the servo moves 1030 steps/mm
    // where the shipped table assumes 1000, and the lens breathes 60 % of the thin lens.
    let (f_true, k_true, b_true) = (25.4, 1030.0, 0.6);
    let mut off_args = small.to_vec();
    off_args.extend([
        "--focal-length-mm",
        "25.4",
        "--steps-per-mm",
        "1030",
        "--breathing-factor",
        "0.6",
    ]);
    let mut rig = Rig::start(ip, dir.path(), "slanted_plane.toml", &off_args);
    let nominal = [
        ("FOCUSD__CAMERA__FRAME_TIMEOUT_MS", "30000"),
        ("FOCUSD__SERVO__MOVE_TIMEOUT_MS", "120000"),
        ("FOCUSD__CAMERA__FOCAL_LENGTH_MM", "25"),
    ];

    // 1. The shipped (nominal) table on this rig.
    let d = Daemon::start(&rig, ip, &dir.path().join("nominal"), 18796, &nominal);
    let (abs_rel_nominal, frames) = slanted_plane_abs_rel(&d, f_true, k_true, b_true);
    assert!(frames.iter().all(|f| f.get("scale").is_none()));

    // 2a. Calibrate through REST on the running daemon at 4 distances (0.4–2.5 m), watching
    // the event stream.
    let events = event_lines(d.addr);
    for z in ["0.4", "0.8", "1.5", "2.5"] {
        rig.command(&format!("target {z}"));
        let body = json!({ "distance_m": z.parse::<f64>().unwrap() });
        let (status, _, b) = http(d.addr, "POST", "/v1/calibrations", Some(&body)).unwrap();
        assert_eq!(status, 202, "{}", String::from_utf8_lossy(&b));
        let until = Instant::now() + Duration::from_secs(300);
        loop {
            let (_, _, b) = http(d.addr, "GET", "/v1/calibrations", None).unwrap();
            let v: Value = serde_json::from_slice(&b).unwrap();
            if v["sweeping"].is_null() {
                assert_eq!(v["failures"], json!([]), "{v}");
                break;
            }
            assert!(Instant::now() < until, "sweep at {z} m stuck: {v}");
            std::thread::sleep(Duration::from_millis(300));
        }
    }
    // Every sweep reported its frames and its result on the event stream.
    let seen: Vec<Value> = events
        .try_iter()
        .filter_map(|l| serde_json::from_str(l.trim_start_matches("data:").trim()).ok())
        .filter(|v: &Value| v.get("capture").is_none())
        .collect();
    let stage = |name: &str| seen.iter().filter(|v| v["stage"] == name).count();
    assert_eq!(stage("measured"), 4, "{seen:?}");
    assert!(stage("sweeping") >= 4 * 20, "{seen:?}");
    assert!(seen
        .iter()
        .any(|v| v["stage"] == "sweeping" && v["sharpness"].as_f64().is_some()));
    let (status, _, b) = http(d.addr, "POST", "/v1/calibrations/fit", Some(&json!({}))).unwrap();
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&b));
    let fit: Value = serde_json::from_slice(&b).unwrap();
    eprintln!("REST fit: {fit}");
    assert_eq!(fit["active"], false, "{fit}");
    assert_eq!(fit["fit"]["points"].as_array().unwrap().len(), 4, "{fit}");
    let rest_file = PathBuf::from(fit["file"].as_str().unwrap());
    assert!(rest_file.starts_with(dir.path().join("nominal")), "{fit}");
    // Gracefully: the camera is released at once for the calibration.
    let mut d = d;
    assert_eq!(d.stop("-TERM"), Some(0));

    // 2. Calibrate at 5 distances over 0.35–3 m.
    let cal_path = dir.path().join("calibration.toml");
    let cal_arg = cal_path.display().to_string();
    let config = repo("config/focusd.toml").display().to_string();
    let (code, out) = run_calibrate(
        &mut rig,
        ip,
        &[
            "--config",
            &config,
            "--distances",
            "0.35,0.6,1.0,1.7,3.0",
            "--out",
            &cal_arg,
        ],
        &[],
    );
    assert_eq!(code, 0, "{out}");
    assert!(
        out.contains("residual") && out.contains("breathing: magnification"),
        "{out}"
    );
    let file =
        focusd::calibrate::CalibrationFile::from_toml(&std::fs::read_to_string(&cal_path).unwrap())
            .unwrap();
    assert_eq!(file.measured.len(), 5);
    let cal = file.calibration().unwrap();
    // The calibrated focus distance against the true lens at every lens position of the
    // working range (0.35–3.3 m: the capture below goes to 3.3 m).
    let true_focus = |p: f64| {
        let f = f_true / 1000.0;
        let s = f + p / k_true / 1000.0;
        f * s / (s - f)
    };
    let position_of = |z: f64| {
        let f = f_true / 1000.0;
        (f * z / (z - f) - f) * 1000.0 * k_true
    };
    // Worst relative error of a calibration against the true lens, every position from 3.3 m
    // to `near_m`.
    let worst_error = |cal: &focusd::acquire::Calibration, near_m: f64| {
        (position_of(3.3).ceil() as i64..=position_of(near_m) as i64)
            .map(|p| {
                let truth = true_focus(p as f64);
                ((cal.focus_for(p).unwrap() - truth) / truth).abs()
            })
            .fold(0f64, f64::max)
    };
    let worst = worst_error(&cal, 0.35);
    eprintln!(
        "calibrated focus distance: worst error {:.4} % over 0.35–3.3 m",
        100.0 * worst
    );
    assert!(
        worst <= 0.003,
        "calibrated focus off by {:.3} %",
        100.0 * worst
    );
    // The REST calibration (4 points, 0.4–2.5 m) over 0.4–3.3 m.
    let rest = focusd::calibrate::CalibrationFile::from_toml(
        &std::fs::read_to_string(&rest_file).unwrap(),
    )
    .unwrap()
    .calibration()
    .unwrap();
    let worst_rest = worst_error(&rest, 0.4);
    eprintln!(
        "REST-calibrated focus distance: worst error {:.4} % over 0.4–3.3 m",
        100.0 * worst_rest
    );
    assert!(
        worst_rest <= 0.003,
        "REST calibration off by {:.3} %",
        100.0 * worst_rest
    );
    // Breathing: the magnification over the travel, against the truth (60 % of the thin lens).
    let m = |p: i64| cal.magnification_at(p).unwrap();
    let thin = |p: f64| 1.0 + b_true * (p / k_true / f_true);
    let measured = m(2000) / m(200);
    let truth = thin(2000.0) / thin(200.0);
    eprintln!("breathing 200 → 2000 steps: measured ×{measured:.5}, true ×{truth:.5}");
    assert!(
        ((measured - 1.0) / (truth - 1.0) - 1.0).abs() < 0.05,
        "breathing ×{measured} against ×{truth}"
    );

    // `calibrate check` with the new file at a distance not calibrated at.
    let cal_env = [("FOCUSD__CALIBRATION__FILE", cal_arg.as_str())];
    let (code, out) = run_calibrate(
        &mut rig,
        ip,
        &[
            "check",
            "--config",
            &config,
            "--distance-m",
            "1.3",
            "--tolerance-percent",
            "0.3",
        ],
        &cal_env,
    );
    assert_eq!(code, 0, "{out}");
    assert!(out.contains("within"), "{out}");
    // And with the nominal table it fails: the lens is not what its label says.
    let (code, out) = run_calibrate(
        &mut rig,
        ip,
        &["check", "--config", &config, "--distance-m", "1.3", "--yes"],
        &[],
    );
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("OUTSIDE"), "{out}");

    // 3. The calibrated file on the same rig, looking at the scene again: frames carry the
    // measured scale.
    rig.command("target off");
    let mut env = nominal.to_vec();
    env.extend(cal_env);
    let d = Daemon::start(&rig, ip, &dir.path().join("calibrated"), 18797, &env);
    let (abs_rel_calibrated, frames) = slanted_plane_abs_rel(&d, f_true, k_true, b_true);
    assert!(frames.iter().all(|f| f["scale"].as_float().is_some()));
    let mut d = d;
    assert_eq!(d.stop("-TERM"), Some(0));
    drop(rig);

    // 4. The same capture on a rig whose true parameters are the config's.
    let rig = Rig::start(ip, dir.path(), "slanted_plane.toml", &small);
    let d = Daemon::start(&rig, ip, &dir.path().join("true"), 18798, &nominal);
    let (abs_rel_true, _) = slanted_plane_abs_rel(&d, 25.0, 1000.0, 1.0);
    eprintln!(
        "slanted plane median AbsRel: nominal table on the off rig {:.3} %, calibrated {:.3} %, \
         true rig {:.3} %",
        100.0 * abs_rel_nominal,
        100.0 * abs_rel_calibrated,
        100.0 * abs_rel_true
    );
    assert!(
        (abs_rel_calibrated - abs_rel_true).abs() <= 0.002,
        "calibrated {abs_rel_calibrated:.4} against true {abs_rel_true:.4}"
    );
    assert!(
        abs_rel_nominal > 0.03,
        "the nominal table was not off: {abs_rel_nominal}"
    );
}

//! `focusd demo`: the main job on the simulated rig. Starts `focusd-sim rig` (the simulated
//! servo on a pty, a GigE Vision camera on loopback rendering the scene through the lens) and
//! `focusd serve` against it with the shipped config, triggers one capture over REST, waits,
//! downloads the results into `--out` and prints a summary.

use std::io::{BufRead, BufReader, Write};
use std::net::{Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, ExitCode, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use serde_json::{json, Value};

use super::http;

/// Arguments of `focusd demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Scene of the simulated rig.
    #[arg(long, default_value = "sim/scenes/tabletop.toml")]
    pub scene: PathBuf,
    /// Where the results go (the daemon's own data directory is `OUT/daemon-data`).
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// Loopback address of the simulated camera (other than 127.0.0.1 it is added to `lo`,
    /// which needs root).
    #[arg(long, default_value = "127.0.0.1")]
    pub camera_ip: Ipv4Addr,
    /// Port of the daemon's REST API.
    #[arg(long, default_value_t = 8741)]
    pub port: u16,
    /// Frames of the capture (default: the scene's).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Reconstruction method: direct or lightfield.
    #[arg(long, default_value = "direct")]
    pub method: String,
    /// Rays per pixel of the rig's renderer (default: the scene's).
    #[arg(long)]
    pub samples: Option<u32>,
    /// The shipped daemon config the demo starts from.
    #[arg(long, default_value = "config/focusd.toml")]
    pub config: PathBuf,
    /// Detector model description; used when its model file is there (the shared test data),
    /// else the targets are class-agnostic, from the depth map. `none`: never.
    #[arg(long, default_value = "config/detectors/yolox_nano.toml")]
    pub detector: String,
    /// Give up after this long (seconds).
    #[arg(long, default_value_t = 1800)]
    pub timeout_s: u64,
}

/// A child process killed (and reaped) when dropped.
struct Guard(Option<Child>);

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The `focusd-sim` binary: beside this one (cargo's target dir), else on `PATH`.
fn sim_binary() -> PathBuf {
    std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(|d| d.join("focusd-sim")))
        .filter(|p| p.is_file())
        .unwrap_or_else(|| PathBuf::from("focusd-sim"))
}

pub fn run(args: DemoArgs) -> anyhow::Result<ExitCode> {
    let t0 = Instant::now();
    let deadline = t0 + Duration::from_secs(args.timeout_s);
    if !args.scene.is_file() {
        bail!(
            "scene {} not found (run from the repository root, or pass --scene)",
            args.scene.display()
        );
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let data_dir = args.out.join("daemon-data");
    if data_dir.exists() {
        std::fs::remove_dir_all(&data_dir)
            .with_context(|| format!("clearing {}", data_dir.display()))?;
    }
    std::fs::create_dir_all(&data_dir)?;
    let link = data_dir.join("servo.pty");

    // 1. The simulated rig.
    eprintln!(
        "demo: starting the simulated rig ({})",
        args.scene.display()
    );
    let mut rig_cmd = Command::new(sim_binary());
    rig_cmd
        .arg("rig")
        .arg("--scene")
        .arg(&args.scene)
        .arg("--camera-ip")
        .arg(args.camera_ip.to_string())
        .arg("--servo-link")
        .arg(&link)
        .arg("--exit-on-eof")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped());
    if args.camera_ip != Ipv4Addr::LOCALHOST {
        rig_cmd.arg("--add-address");
    }
    if let Some(s) = args.samples {
        rig_cmd.arg("--samples").arg(s.to_string());
    }
    let mut rig_child = rig_cmd
        .spawn()
        .context("starting focusd-sim (build the workspace: cargo build --release --workspace)")?;
    let rig_stdin: Option<ChildStdin> = rig_child.stdin.take();
    let rig_stdout = rig_child.stdout.take().context("rig stdout")?;
    let rig = Guard(Some(rig_child));
    let (tx, rx) = mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in BufReader::new(rig_stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let ready: Value = loop {
        let line = rx
            .recv_timeout(Duration::from_secs(120))
            .context("the simulated rig did not start within 120 s")?;
        if let Ok(v) = serde_json::from_str::<Value>(&line) {
            if v["event"] == "ready" {
                break v;
            }
        }
    };

    // 2. The daemon, configured for the rig.
    let addr = SocketAddr::from(([127, 0, 0, 1], args.port));
    let log_path = args.out.join("focusd-serve.log");
    let log = std::fs::File::create(&log_path)
        .with_context(|| format!("creating {}", log_path.display()))?;
    let exe = std::env::current_exe().context("locating the focusd binary")?;
    let mut serve_cmd = Command::new(exe);
    serve_cmd.arg("serve");
    if args.config.is_file() {
        serve_cmd.arg("--config").arg(&args.config);
    }
    let f = |k: &str| ready[k].as_f64().map(|v| v.to_string());
    serve_cmd
        .env("FOCUSD__SERVER__LISTEN", addr.to_string())
        .env("FOCUSD__STORAGE__DATA_DIR", &data_dir)
        .env("FOCUSD__SERVO__PORT", &link)
        .env("FOCUSD__CAMERA__DEVICE", args.camera_ip.to_string())
        // The simulated camera renders each new lens position on demand (seconds per frame).
        .env("FOCUSD__CAMERA__FRAME_TIMEOUT_MS", "60000")
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    for (key, field) in [
        ("FOCUSD__CAMERA__PIXEL_PITCH_UM", "pixel_pitch_um"),
        ("FOCUSD__CAMERA__FOCAL_LENGTH_MM", "focal_length_mm"),
        ("FOCUSD__CAMERA__F_NUMBER", "f_number"),
    ] {
        if let Some(v) = f(field) {
            serve_cmd.env(key, v);
        }
    }
    if args.detector != "none" {
        match focusd::detect::config::ModelConfig::load(Path::new(&args.detector)) {
            Ok(m) if m.path.is_file() => {
                eprintln!("demo: detector {} ({})", args.detector, m.path.display());
                serve_cmd.env("FOCUSD__DETECT__MODEL_CONFIG", &args.detector);
            }
            Ok(m) => eprintln!(
                "demo: no detector ({} is absent): class-agnostic targets from depth",
                m.path.display()
            ),
            Err(e) => eprintln!("demo: no detector ({e}): class-agnostic targets from depth"),
        }
    }
    eprintln!(
        "demo: starting focusd serve on http://{addr} (log: {})",
        log_path.display()
    );
    let serve = Guard(Some(serve_cmd.spawn().context("starting focusd serve")?));
    wait_ready(
        addr,
        deadline.min(Instant::now() + Duration::from_secs(120)),
    )?;

    // 3. One capture over REST.
    let near_far = ready["scene_focus_range_m"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let frames = args
        .frames
        .or_else(|| ready["scene_frames"].as_u64().map(|n| n as usize))
        .unwrap_or(17);
    let mut req = json!({"frames": frames, "method": args.method});
    if let [near, far] = near_far.as_slice() {
        req["focus_near_m"] = near.clone();
        req["focus_far_m"] = far.clone();
    }
    let body = serde_json::to_vec(&req)?;
    let t_trigger = Instant::now();
    let r = http::request(
        addr,
        "POST",
        "/v1/captures",
        Some(&body),
        Duration::from_secs(10),
    )?;
    if r.status != 202 {
        bail!(
            "trigger refused: HTTP {}: {}",
            r.status,
            String::from_utf8_lossy(&r.body)
        );
    }
    let location = r
        .header("location")
        .context("202 without Location")?
        .to_string();
    eprintln!("demo: triggered {req} → {location}");
    let mut last_stage = String::new();
    let capture = loop {
        if Instant::now() > deadline {
            bail!("the capture did not finish within {} s", args.timeout_s);
        }
        let v = http::request(addr, "GET", &location, None, Duration::from_secs(10))?.json()?;
        let stage = format!(
            "{} {} ({}/{})",
            v["state"].as_str().unwrap_or("?"),
            v["progress"]["stage"].as_str().unwrap_or(""),
            v["progress"]["frame"],
            v["progress"]["of"]
        );
        if stage != last_stage {
            eprintln!("[{:>6.1}s] {stage}", t_trigger.elapsed().as_secs_f64());
            last_stage = stage;
        }
        match v["state"].as_str() {
            Some("done") => break v,
            Some("failed") | Some("cancelled") => {
                bail!("capture {}: {}", v["state"], v["error"]);
            }
            _ => std::thread::sleep(Duration::from_millis(250)),
        }
    };
    let trigger_to_done_s = t_trigger.elapsed().as_secs_f64();

    // 4. Download the results.
    let mut files = Vec::new();
    for name in [
        "depth.pfm",
        "depth.png",
        "allfocus.png",
        "cloud.ply",
        "targets.json",
        "stack.toml",
    ] {
        files.push(download(addr, &location, name, &args.out.join(name))?);
    }
    let targets: Value = serde_json::from_slice(&std::fs::read(args.out.join("targets.json"))?)?;
    let list = targets["targets"].as_array().cloned().unwrap_or_default();
    for n in 0..list.len() {
        let rel = format!("targets/{n}/cloud.ply");
        files.push(download(addr, &location, &rel, &args.out.join(&rel))?);
    }
    for k in 0..frames {
        let rel = format!("frames/{k}.png");
        download(
            addr,
            &location,
            &rel,
            &args.out.join(format!("frames/{k:02}.png")),
        )?;
    }

    // 5. Stop the daemon (SIGTERM: graceful) and the rig.
    stop(serve, Duration::from_secs(10));
    drop(rig_stdin);
    stop(rig, Duration::from_secs(5));

    // 6. Summary.
    let depth = focusd::imageio::read_depth_m(&args.out.join("depth.pfm"))?;
    let mut d: Vec<f32> = depth
        .data
        .iter()
        .copied()
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    d.sort_by(f32::total_cmp);
    println!(
        "\nfocusd demo: capture {} done in {trigger_to_done_s:.1} s (trigger → done)",
        capture["id"].as_str().unwrap_or("?")
    );
    if !d.is_empty() {
        let q = |p: f64| d[((d.len() - 1) as f64 * p) as usize];
        println!(
            "depth: {:.3} … {:.3} m (2nd–98th percentile), median {:.3} m, {:.1} % of pixels valid",
            q(0.02),
            q(0.98),
            q(0.5),
            100.0 * d.len() as f64 / depth.data.len().max(1) as f64
        );
    }
    println!(
        "targets ({}): {}",
        targets["source"].as_str().unwrap_or("?"),
        list.len()
    );
    for t in &list {
        let b: Vec<String> = t["box"]
            .as_array()
            .map(|a| {
                a.iter()
                    .map(|v| format!("{:.0}", v.as_f64().unwrap_or(0.0)))
                    .collect()
            })
            .unwrap_or_default();
        println!(
            "  #{} {:<10} box [{}]  depth {:.3} m (median), {} points",
            t["n"],
            t["class"].as_str().unwrap_or("?"),
            b.join(", "),
            t["depth_m"]["median"].as_f64().unwrap_or(f64::NAN),
            t["points"]
        );
    }
    if let Some(tm) = capture["timings"].as_object() {
        let parts: Vec<String> = tm
            .iter()
            .filter_map(|(k, v)| {
                v.as_f64()
                    .map(|s| format!("{} {s:.2} s", k.trim_end_matches("_s")))
            })
            .collect();
        println!("timings: {}", parts.join(", "));
    }
    println!("files in {}:", args.out.display());
    for f in &files {
        println!("  {}", f.display());
    }
    println!("  frames/NN.png ({frames} raw frames), focusd-serve.log");
    Ok(ExitCode::SUCCESS)
}

fn wait_ready(addr: SocketAddr, until: Instant) -> anyhow::Result<()> {
    let mut last = String::from("no answer");
    while Instant::now() < until {
        match http::request(addr, "GET", "/readyz", None, Duration::from_secs(2)) {
            Ok(r) if r.status == 200 => return Ok(()),
            Ok(r) => last = String::from_utf8_lossy(&r.body).into_owned(),
            Err(e) => last = e.to_string(),
        }
        std::thread::sleep(Duration::from_millis(250));
    }
    bail!("focusd serve did not become ready: {last}")
}

fn download(addr: SocketAddr, location: &str, name: &str, to: &Path) -> anyhow::Result<PathBuf> {
    let r = http::request(
        addr,
        "GET",
        &format!("{location}/{name}"),
        None,
        Duration::from_secs(30),
    )?;
    if r.status != 200 {
        bail!(
            "GET {location}/{name}: HTTP {}: {}",
            r.status,
            String::from_utf8_lossy(&r.body)
        );
    }
    if let Some(dir) = to.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let mut f = std::fs::File::create(to).with_context(|| format!("writing {}", to.display()))?;
    f.write_all(&r.body)?;
    Ok(to.to_path_buf())
}

/// SIGTERM, then SIGKILL after `grace`.
fn stop(mut guard: Guard, grace: Duration) {
    let Some(mut child) = guard.0.take() else {
        return;
    };
    let _ = Command::new("kill")
        .arg("-TERM")
        .arg(child.id().to_string())
        .status();
    let until = Instant::now() + grace;
    while Instant::now() < until {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
}

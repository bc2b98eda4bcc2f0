//! `focusd demo`: the main job on the simulated rig. Starts `focusd-sim rig` (the simulated
//! servo on a pty, a GigE Vision camera on loopback rendering the scene through the lens) and
//! `focusd serve` against it with the shipped config, triggers one capture over REST, waits,
//! downloads the results into `--out` and prints a summary.

use std::io::Write;
use std::net::{Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use serde_json::{json, Value};

use focusd::sim_rig::{sim_binary_beside, RigOptions, SimRig};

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
    /// Port of the daemon's REST API (the shipped config's, so the README's examples work with
    /// `--keep-running`).
    #[arg(long, default_value_t = 8740)]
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
    /// Where the simulated camera keeps its renders between runs (default: `OUT/render-cache`);
    /// `none`: render every time.
    #[arg(long)]
    pub render_cache: Option<String>,
    /// Sensor size `WxH` of the simulated camera (default: the scene's; the field of view
    /// stays the scene's).
    #[arg(long)]
    pub sensor: Option<String>,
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
    /// Leave the daemon and the rig running after the capture (until Ctrl-C or SIGTERM), and
    /// print the web console's URL and a request that triggers another capture.
    #[arg(long)]
    pub keep_running: bool,
}

/// What the demo writes into `--out` (besides the stack's frames): the names `focusd
/// reconstruct` writes, so the directory is a stack with its results beside it.
const RESULTS: [&str; 9] = [
    "stack.toml",
    "depth_preview.png",
    "depth_m.pfm",
    "depth_mm.png",
    "confidence.png",
    "allfocus.png",
    "cloud.ply",
    "targets.json",
    "report.json",
];

/// Left in `--out` by earlier versions of the demo, or by an earlier run: removed first, so
/// nothing stale sits beside the new results.
const STALE: [&str; 4] = ["depth.pfm", "depth.png", "frames", "targets"];

/// A child process killed (and reaped) when dropped.
struct Guard(Option<Child>);

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            // It may have exited already: then there is nothing to kill.
            c.kill().ok();
            c.wait().ok();
        }
    }
}

impl Guard {
    /// The child's exit status, if it has exited.
    fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.0.as_mut().and_then(|c| c.try_wait().ok().flatten())
    }
}

/// The daemon exited: its status and the last lines of its log (where it says why).
fn daemon_exited(status: std::process::ExitStatus, log: &Path) -> anyhow::Error {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let tail = lines[lines.len().saturating_sub(8)..].join("\n  ");
    anyhow::anyhow!(
        "focusd serve exited ({status}); the end of {}:\n  {tail}",
        log.display()
    )
}

/// The `focusd-sim` binary: beside this one (cargo's target dir), else on `PATH`.
fn sim_binary() -> PathBuf {
    std::env::current_exe()
        .map(|e| sim_binary_beside(&e))
        .unwrap_or_else(|_| PathBuf::from("focusd-sim"))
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
    clear_results(&args.out)?;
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
    let mut opts = RigOptions::new(sim_binary(), &args.scene, args.camera_ip).servo_link(&link);
    // Its own process group: a Ctrl-C at the terminal reaches the demo and the daemon, and the
    // rig ends by EOF on its control channel (removing an address it added), not by SIGINT.
    opts.own_process_group = true;
    if args.camera_ip != Ipv4Addr::LOCALHOST {
        opts.args.push("--add-address".into());
    }
    if let Some(s) = args.samples {
        opts = opts.args(["--samples".to_string(), s.to_string()]);
    }
    if let Some(s) = &args.sensor {
        opts = opts.args(["--sensor", s]);
    }
    // Renders are kept: the first run ray-traces every lens position, later runs of the same
    // scene and settings read them back.
    match args.render_cache.as_deref() {
        Some("none") => {}
        Some(dir) => opts = opts.args(["--render-cache", dir]),
        None => {
            opts = opts.args([
                std::ffi::OsString::from("--render-cache"),
                args.out.join("render-cache").into_os_string(),
            ])
        }
    }
    let rig = SimRig::start(&opts).context("the simulated rig did not start")?;
    let ready = rig.ready().clone();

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
    serve_cmd
        .env("FOCUSD__SERVER__LISTEN", addr.to_string())
        .env("FOCUSD__STORAGE__DATA_DIR", &data_dir)
        // The servo link, the camera and the lens the rig simulates.
        .envs(rig.daemon_env())
        // The simulated rig renders each new lens position while its servo holds the move open
        // (seconds per frame at full size): give moves and frames the time.
        .env("FOCUSD__CAMERA__FRAME_TIMEOUT_MS", "60000")
        .env("FOCUSD__SERVO__MOVE_TIMEOUT_MS", "120000")
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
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
    // Something already on the port (an installed focusd?) would answer for our daemon.
    if let Err(e) = std::net::TcpListener::bind(addr) {
        bail!(
            "port {} is taken ({e}): is a focusd already running there? Pass --port",
            args.port
        );
    }
    let mut serve = Guard(Some(serve_cmd.spawn().context("starting focusd serve")?));
    wait_ready(
        addr,
        deadline.min(Instant::now() + Duration::from_secs(120)),
        &mut serve,
        &log_path,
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
        if let Some(status) = serve.exited() {
            return Err(daemon_exited(status, &log_path));
        }
        let v = match http::request(addr, "GET", &location, None, Duration::from_secs(10)) {
            Ok(r) => r.json()?,
            // The daemon may have died between the check above and the request.
            Err(e) => {
                std::thread::sleep(Duration::from_millis(200));
                if let Some(status) = serve.exited() {
                    return Err(daemon_exited(status, &log_path));
                }
                return Err(e);
            }
        };
        let stage = progress_line(&v);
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

    // 4. Download the results: `--out` becomes the stack (its manifest and frames, under the
    // names the manifest gives) with the results beside it, as `focusd reconstruct` writes them.
    let mut files = Vec::new();
    for name in RESULTS {
        files.push(download(addr, &location, name, &args.out.join(name))?);
    }
    let targets = focusd::products::TargetsDoc::load(&args.out.join("targets.json"))?;
    for rel in targets.targets.iter().filter_map(|t| t.cloud.as_ref()) {
        files.push(download(addr, &location, rel, &args.out.join(rel))?);
    }
    let manifest = focusd::stack::Manifest::from_toml(&std::fs::read_to_string(
        args.out.join(focusd::stack::MANIFEST_FILE),
    )?)
    .map_err(|e| anyhow::anyhow!("the capture's stack.toml: {e}"))?;
    for (k, f) in manifest.frames.iter().enumerate() {
        download(
            addr,
            &location,
            &format!("frames/{k}.png"),
            &args.out.join(&f.file),
        )?;
    }
    let stack = focusd::stack::Stack::open(&args.out)
        .with_context(|| format!("{} is not a valid stack", args.out.display()))?;

    // 5. Summary (while the daemon is still up: with --keep-running it stays).
    let out = args.out.display();
    println!(
        "\nfocusd demo: capture {} done in {trigger_to_done_s:.1} s (trigger → done)",
        capture["id"].as_str().unwrap_or("?")
    );
    if let Some(line) = render_note(&capture, frames) {
        println!("{line}");
    }
    let depth = focusd::imageio::read_depth_m(&args.out.join("depth_m.pfm"))?;
    let report: Value = serde_json::from_slice(&std::fs::read(args.out.join("report.json"))?)?;
    for line in depth_summary(&depth.data, &report) {
        println!("{line}");
    }
    let source = match targets.source {
        focusd::products::TargetOrigin::Detector => "detector",
        focusd::products::TargetOrigin::Depth => "depth",
    };
    println!("targets ({source}): {}", targets.targets.len());
    for t in &targets.targets {
        let b: Vec<String> = t.bbox.iter().map(|v| format!("{v:.0}")).collect();
        println!(
            "  #{} {:<10} box [{}]  depth {:.3} m (median), {} points",
            t.n.unwrap_or_default(),
            t.class,
            b.join(", "),
            t.depth_m.map_or(f32::NAN, |d| d.median),
            t.points.unwrap_or_default()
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
    if let Some(line) = camera_note(&capture["camera"]) {
        println!("{line}");
    }
    println!("\nOpen first: {out}/depth_preview.png (depth, colour bar in metres under it).");
    println!("files in {out}:");
    for f in &files {
        println!("  {}", f.display());
    }
    println!(
        "  {} frames (frame_NN.png) and stack.toml: {out} is a stack, so",
        stack.frames.len()
    );
    println!("    focusd reconstruct {out} --out {out}/again   re-runs the reconstruction");
    println!("  focusd-serve.log (the daemon's log), daemon-data/ (its data directory)");
    if args.render_cache.is_none() {
        let dir = args.out.join("render-cache");
        let bytes: u64 = std::fs::read_dir(&dir)
            .map(|d| {
                d.flatten()
                    .filter_map(|e| e.metadata().ok())
                    .map(|m| m.len())
                    .sum()
            })
            .unwrap_or(0);
        println!(
            "  render-cache/ ({:.0} MB): the simulated camera's renders, read back by the next \
             run of the same scene and settings (delete it freely)",
            bytes as f64 / 1e6
        );
    }

    // 6. Stop the daemon (SIGTERM: graceful) and the rig, unless asked to keep them.
    if args.keep_running {
        keep_running(addr, &req, &mut serve, &log_path)?;
    }
    stop(serve, Duration::from_secs(10));
    // EOF on its control channel ends the rig (which then removes an address it added to lo).
    drop(rig);
    Ok(ExitCode::SUCCESS)
}

/// Remove what an earlier run (or an earlier version of the demo) left in `out`.
fn clear_results(out: &Path) -> anyhow::Result<()> {
    let mut names: Vec<String> = RESULTS
        .iter()
        .chain(&STALE)
        .map(|s| s.to_string())
        .collect();
    if let Ok(dir) = std::fs::read_dir(out) {
        for e in dir.flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            if n.starts_with("frame_") && n.ends_with(".png") {
                names.push(n);
            }
        }
    }
    for n in names {
        let p = out.join(&n);
        let r = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        match r {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(e).with_context(|| format!("clearing {}", p.display()))
            }
            _ => {}
        }
    }
    Ok(())
}

/// One line per stage change: `acquiring frame 3/17`, `processing: reconstructing`, `done`.
fn progress_line(v: &Value) -> String {
    let state = v["state"].as_str().unwrap_or("?");
    let stage = v["progress"]["stage"].as_str().unwrap_or("");
    let (k, n) = (
        v["progress"]["frame"].as_u64().unwrap_or(0),
        v["progress"]["of"].as_u64().unwrap_or(0),
    );
    match state {
        "acquiring" if stage == "acquiring" || stage.is_empty() => {
            format!("acquiring frame {k}/{n}")
        }
        "done" | "failed" | "cancelled" | "queued" => state.to_string(),
        _ if stage.is_empty() || stage == state => state.to_string(),
        _ => format!("{state}: {stage}"),
    }
}

/// What the depth map holds and what the cloud kept, and why (from `report.json`).
fn depth_summary(depth_m: &[f32], report: &Value) -> Vec<String> {
    let mut d: Vec<f32> = depth_m
        .iter()
        .copied()
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    d.sort_by(f32::total_cmp);
    let mut out = Vec::new();
    if d.is_empty() {
        out.push("depth: no pixel has a depth".to_string());
        return out;
    }
    let q = |p: f64| d[((d.len() - 1) as f64 * p) as usize];
    out.push(format!(
        "depth: {:.3} … {:.3} m (2nd–98th percentile), median {:.3} m; {} of {} pixels have a \
         depth (depth_m.pfm is dense; confidence.png says how far to trust each)",
        q(0.02),
        q(0.98),
        q(0.5),
        d.len(),
        depth_m.len()
    ));
    let cloud = &report["cloud"];
    if let (Some(points), Some(left), Some(frac), Some(minc)) = (
        cloud["points"].as_u64(),
        cloud["left_out_low_confidence"].as_u64(),
        cloud["left_out_fraction"].as_f64(),
        cloud["min_confidence"].as_f64(),
    ) {
        out.push(format!(
            "cloud.ply: {points} points; {left} pixels ({:.1} %) left out, their confidence \
             below {minc} (--min-confidence: weakly textured or unbracketed pixels, whose depth \
             is filled from their surface in depth_m.pfm but would float in a cloud)",
            100.0 * frac
        ));
    }
    out
}

/// The camera trouble the capture survived (`camera` of the capture view), if any.
fn camera_note(camera: &Value) -> Option<String> {
    let n = |k: &str| camera[k].as_u64().unwrap_or(0);
    let (disc, reco, tmo, rej) = (
        n("disconnects"),
        n("reconnects"),
        n("timeouts"),
        n("incomplete_buffers"),
    );
    (disc + tmo + rej > 0).then(|| {
        format!(
            "camera: the capture survived {disc} disconnect(s) ({reco} reconnect(s)), {tmo} \
             frame timeout(s) and {rej} rejected buffer(s); see focusd-serve.log"
        )
    })
}

/// How long the simulated camera spent rendering, and what a real camera would have taken.
fn render_note(capture: &Value, frames: usize) -> Option<String> {
    let t = &capture["timings"];
    let acquire_s: f64 = ["move_s", "exposure_s", "transfer_s", "store_s"]
        .iter()
        .filter_map(|k| t[k].as_f64())
        .sum();
    if acquire_s <= 0.0 {
        return None;
    }
    let exposure_s = capture["request"]["exposure_us"]
        .as_f64()
        .unwrap_or(15_000.0)
        * 1e-6;
    Some(format!(
        "acquisition took {acquire_s:.1} s, mostly the simulated rig ray-tracing each lens \
         position (its servo holds each move until the frame is rendered); a real camera would \
         take about {:.1} s for {frames} frames (exposure + readout + a lens step of ~30 ms each)",
        frames as f64 * (exposure_s + 0.03 + 0.02)
    ))
}

/// `--keep-running`: the URL and a working request, then wait for Ctrl-C / SIGTERM (or the
/// daemon's exit).
fn keep_running(
    addr: SocketAddr,
    req: &Value,
    serve: &mut Guard,
    log_path: &Path,
) -> anyhow::Result<()> {
    println!("\nfocusd serve is running at http://{addr} (Ctrl-C stops it and the rig).");
    println!("  console: http://{addr}/  (open it in a browser: devices, captures, depth, cloud)");
    println!("Or trigger from a shell:");
    println!(
        "  curl -s -X POST http://{addr}/v1/captures -H 'Content-Type: application/json' \\\n       -d '{req}'"
    );
    println!("  curl -s http://{addr}/v1/captures | head -c 600");
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting a runtime for the signal handler")?;
    let exited = rt.block_on(async {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate())?;
        let mut int = signal(SignalKind::interrupt())?;
        let mut tick = tokio::time::interval(Duration::from_millis(500));
        loop {
            tokio::select! {
                _ = int.recv() => return Ok::<_, std::io::Error>(None),
                _ = term.recv() => return Ok(None),
                _ = tick.tick() => {
                    if let Some(status) = serve.exited() {
                        return Ok(Some(status));
                    }
                }
            }
        }
    })?;
    match exited {
        Some(status) => Err(daemon_exited(status, log_path)),
        None => {
            eprintln!("demo: stopping");
            Ok(())
        }
    }
}

fn wait_ready(
    addr: SocketAddr,
    until: Instant,
    serve: &mut Guard,
    log_path: &Path,
) -> anyhow::Result<()> {
    let mut last = String::from("no answer");
    while Instant::now() < until {
        // The daemon may have exited (a bad config, a port in use): say why at once.
        if let Some(status) = serve.exited() {
            return Err(daemon_exited(status, log_path));
        }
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
    if let Err(e) = Command::new("kill")
        .arg("-TERM")
        .arg(child.id().to_string())
        .status()
    {
        tracing::warn!(error = %e, "kill -TERM could not run; killing instead");
    }
    let until = Instant::now() + grace;
    while Instant::now() < until {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().ok();
    child.wait().ok();
}

//! `focusd-sim rig --scene FILE --camera-ip 127.0.0.X [--lens-position STEPS] [--servo-link PATH]`:
//! a simulated GigE Vision camera whose frames show the scene through the simulated lens.
//!
//! Control channel (one command a line on stdin, one JSON reply a line on stdout):
//! `lens STEPS` sets the lens position (without `--servo-link`), `target METRES` puts a
//! calibration target (a textured fronto-parallel plane filling the view) at that distance in
//! place of the scene and `target off` brings the scene back, `loss RATIO` the GVSP
//! packet-loss ratio, `servo-disconnect MS` unplugs the simulated servo for a while, `stats`
//! prints the counters, `quit` exits. The first stdout line is `{"event":"ready",...}`.
//! Like `focusd-sim servo`, it stops at the end of stdin (unless `--ignore-stdin`) and on
//! SIGINT/SIGTERM, removing its `--servo-link` and the address it added.

use std::io::Write;
use std::net::Ipv4Addr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::Arc;

use anyhow::Context;
use focusd_sim::camera::{
    atomic_lens_source, focus_distance_m, LensPositionSource, SimCamera, SimCameraConfig,
};
use focusd_sim::scene::Scene;
use focusd_sim::servo::{SimServo, SimServoConfig};
use serde_json::json;

/// Arguments of `focusd-sim rig`.
#[derive(Debug, clap::Args)]
pub struct RigArgs {
    /// Scene file (see `sim/scenes/`).
    #[arg(long)]
    scene: PathBuf,
    /// IPv4 address the camera listens on; it must be on an interface (see `--add-address`).
    #[arg(long)]
    camera_ip: Ipv4Addr,
    /// Also run the simulated servo controller on a pty published at this path; the camera then
    /// renders at the servo's true lens position (and `lens` commands are refused).
    #[arg(long)]
    servo_link: Option<PathBuf>,
    /// Servo soft limit (steps); 0 … this is the focus travel.
    #[arg(long, default_value_t = 4000)]
    servo_max_steps: i32,
    /// Fixed lens position (motor steps from the infinity stop) until a `lens` command.
    #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
    lens_position: i64,
    /// Lens travel: steps per millimetre of lens-to-sensor distance (the true value: a config
    /// may say otherwise, as a servo's datasheet may).
    #[arg(long, default_value_t = 1000.0)]
    steps_per_mm: f64,
    /// True focal length of the simulated lens (default: the scene's); a lens is seldom
    /// exactly what its label says, and `focusd calibrate` has to find out.
    #[arg(long)]
    focal_length_mm: Option<f64>,
    /// Sensor size `WxH` in pixels (default: the scene's camera); the field of view stays.
    #[arg(long, value_parser = parse_size)]
    sensor: Option<(u32, u32)>,
    /// Rays per pixel (default: the scene's).
    #[arg(long)]
    samples: Option<u32>,
    #[arg(long)]
    seed: Option<u64>,
    /// Frames without shot and read noise (then whole frames are cached).
    #[arg(long)]
    no_noise: bool,
    /// Fraction of stream packets dropped on purpose (GVSP loss injection).
    #[arg(long, default_value_t = 0.0)]
    packet_loss: f64,
    /// Renders kept in the cache (one per lens position and ROI).
    #[arg(long, default_value_t = 64)]
    cache: usize,
    /// Lens breathing relative to the thin lens (1 = thin lens, 0.5 = half its magnification
    /// change with focus).
    #[arg(long, default_value_t = 1.0)]
    breathing_factor: f64,
    /// Mount jitter σ (px per axis), one seeded shift per lens position.
    #[arg(long, default_value_t = 0.0)]
    jitter_px: f64,
    /// Keep renders on disk in this directory as well, keyed by everything they depend on:
    /// a later rig of the same scene and settings renders nothing (`focusd demo` uses one).
    #[arg(long)]
    render_cache: Option<PathBuf>,
    /// Extra time (ms) each render takes: a stand-in, in tests, for a slow renderer.
    #[arg(long, default_value_t = 0)]
    render_delay_ms: u64,
    /// Device serial number.
    #[arg(long, default_value = "FOCUSD-SIM")]
    serial: String,
    /// Render the full sensor at the start position before serving.
    #[arg(long)]
    prerender: bool,
    /// Add the address to `lo` first (`ip addr add IP/32 dev lo`; needs root; idempotent).
    #[arg(long)]
    add_address: bool,
    /// Keep running when stdin closes (stop with SIGINT/SIGTERM only), as `servo` does.
    #[arg(long)]
    ignore_stdin: bool,
    /// Exit when stdin closes: the default now (kept so older scripts still run).
    #[arg(long = "exit-on-eof", hide = true)]
    _exit_on_eof: bool,
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{s:?}: expected WxH, e.g. 2736x2192"))?;
    let w: u32 = w.trim().parse().map_err(|e| format!("{s:?}: width: {e}"))?;
    let h: u32 = h
        .trim()
        .parse()
        .map_err(|e| format!("{s:?}: height: {e}"))?;
    if w == 0 || h == 0 {
        return Err(format!("{s:?}: width and height must be positive"));
    }
    Ok((w, h))
}

fn reply(value: serde_json::Value) {
    let mut out = std::io::stdout().lock();
    // A closed stdout only loses replies; the camera keeps serving.
    writeln!(out, "{value}").and_then(|()| out.flush()).ok();
}

pub fn run(args: RigArgs) -> anyhow::Result<ExitCode> {
    let base_dir = args
        .scene
        .parent()
        .map(std::path::Path::to_path_buf)
        .unwrap_or_default();
    let scene = match Scene::load(&args.scene).and_then(|s| match args.focal_length_mm {
        Some(f) => s.with_focal_length_mm(f, &base_dir),
        None => Ok(s),
    }) {
        Ok(s) => Arc::new(s),
        Err(err) => {
            eprintln!("error: {err}");
            return Ok(ExitCode::from(2));
        }
    };
    // Held until the rig exits (quit, end of stdin, SIGINT/SIGTERM): the address goes with it.
    let _address = if args.add_address {
        Some(
            focusd_sim::loopback::LoopbackAddress::acquire(args.camera_ip)
                .map_err(anyhow::Error::msg)?,
        )
    } else {
        None
    };
    let cam = &scene.file.camera;
    let (sensor_w, sensor_h) = args.sensor.unwrap_or((cam.width_px, cam.height_px));
    let focal_length_m = cam.focal_length_mm / 1000.0;
    let config = SimCameraConfig {
        address: args.camera_ip,
        serial: args.serial.clone(),
        sensor_width_px: sensor_w,
        sensor_height_px: sensor_h,
        steps_per_mm: args.steps_per_mm,
        samples: args.samples.unwrap_or(scene.file.render.samples),
        seed: args.seed.unwrap_or(scene.file.render.seed),
        noise: !args.no_noise && scene.file.sensor.noise,
        gvsp_lost_ratio: args.packet_loss,
        cache_capacity: args.cache.max(1),
        breathing_factor: args.breathing_factor,
        jitter_px: args.jitter_px.max(0.0),
        render_cache_dir: args.render_cache.clone(),
        render_delay_ms: args.render_delay_ms,
    };
    let position = Arc::new(AtomicI64::new(args.lens_position));
    // With a simulated servo, the lens is where the servo's motion model has it.
    let servo = match &args.servo_link {
        Some(link) => {
            let mut cfg = SimServoConfig::new(link.clone());
            cfg.axis.steps_per_mm = args.steps_per_mm as f32;
            cfg.axis.min_position_steps = 0;
            cfg.axis.max_position_steps = args.servo_max_steps.max(1);
            cfg.axis.initial_lens_position_steps = args.lens_position.max(0) as f64;
            cfg.seed = args.seed.unwrap_or(1);
            Some(SimServo::start(cfg).context("starting the simulated servo")?)
        }
        None => None,
    };
    let source: LensPositionSource = match &servo {
        Some(sim) => {
            let h = sim.handle();
            Arc::new(move || h.lens_position_steps().round() as i64)
        }
        None => atomic_lens_source(position.clone()),
    };
    let camera =
        SimCamera::start(scene.clone(), source, config).context("starting the simulated camera")?;
    if args.prerender {
        camera.prerender(args.lens_position);
    }
    // Render each new lens position in the background while the servo holds the move open:
    // the fake camera's one thread also answers control packets and heartbeats, and a render
    // of seconds there would lose the client its control (a real sensor exposes in ms).
    if let Some(sim) = &servo {
        let prefetch = camera.prefetcher();
        sim.set_settle_gate(Box::new(move |lens_steps| {
            prefetch.ready_or_render(lens_steps.round() as i64)
        }))
        .context("connecting the servo to the camera")?;
    }
    let focus = |steps: i64| {
        let z = focus_distance_m(steps, focal_length_m, args.steps_per_mm);
        if z.is_finite() {
            json!(z)
        } else {
            json!(null)
        }
    };
    reply(json!({
        "event": "ready",
        "camera_ip": args.camera_ip.to_string(),
        "serial": args.serial,
        "sensor_px": [sensor_w, sensor_h],
        "steps_per_mm": args.steps_per_mm,
        "lens_position_steps": args.lens_position,
        "servo_link": args.servo_link.as_ref().map(|p| p.display().to_string()),
        "focus_distance_m": focus(args.lens_position),
        // The optics the stack manifest must record (the field of view stays with --sensor).
        "focal_length_mm": cam.focal_length_mm,
        "f_number": cam.f_number,
        "pixel_pitch_um": cam.sensor_width_mm * 1000.0 / sensor_w as f64,
        "scene_focus_range_m": [scene.file.stack.focus_near_m, scene.file.stack.focus_far_m],
        "scene_frames": scene.file.stack.frames,
    }));

    super::install_signal_handlers()?;
    for line in super::control_lines(args.ignore_stdin) {
        let mut words = line.split_whitespace();
        match (words.next(), words.next()) {
            (None, _) => {}
            (Some("lens"), Some(_)) if servo.is_some() => reply(json!({"ok": false,
                        "error": "the simulated servo moves the lens: use the servo"})),
            (Some("servo-disconnect"), Some(v)) => match (&servo, v.parse::<u64>()) {
                (Some(sim), Ok(ms)) => match sim.disconnect(std::time::Duration::from_millis(ms)) {
                    Ok(()) => reply(json!({"ok": true, "servo": "disconnected", "ms": ms})),
                    Err(e) => reply(json!({"ok": false, "error": e.to_string()})),
                },
                _ => reply(json!({"ok": false, "error": "servo-disconnect MS needs --servo-link"})),
            },
            (Some("lens"), Some(v)) => match v.parse::<i64>() {
                Ok(steps) => {
                    position.store(steps, Ordering::Relaxed);
                    reply(json!({"ok": true, "lens_position_steps": steps,
                                         "focus_distance_m": focus(steps)}));
                }
                Err(e) => reply(json!({"ok": false, "error": format!("lens {v:?}: {e}")})),
            },
            (Some("target"), Some("off")) => {
                camera.set_scene(scene.clone());
                reply(json!({"ok": true, "target": null, "scene": scene.file.name}));
            }
            (Some("target"), Some(v)) => match v
                .parse::<f64>()
                .map_err(|e| format!("target {v:?}: {e}"))
                .and_then(|z| scene.target_plane(z).map_err(|e| e.to_string()))
            {
                Ok(target) => {
                    let z = target.file.objects.len();
                    camera.set_scene(Arc::new(target));
                    reply(
                        json!({"ok": true, "target_distance_m": v.parse::<f64>().ok(), "objects": z}),
                    );
                }
                Err(e) => reply(json!({"ok": false, "error": e})),
            },
            (Some("loss"), Some(v)) => {
                match v
                    .parse::<f64>()
                    .map_err(|e| e.to_string())
                    .and_then(|r| camera.set_gvsp_lost_ratio(r).map_err(|e| e.to_string()))
                {
                    Ok(()) => reply(json!({"ok": true, "packet_loss": v})),
                    Err(e) => reply(json!({"ok": false, "error": e})),
                }
            }
            (Some("stats"), _) => reply(json!({"ok": true, "stats": camera.stats()})),
            (Some("quit"), _) => {
                reply(json!({"ok": true, "event": "quit"}));
                return Ok(ExitCode::SUCCESS);
            }
            (Some(cmd), _) => reply(json!({"ok": false, "error": format!(
                        "unknown command {cmd:?}: use `lens STEPS`, `loss RATIO`, `servo-disconnect MS`, `stats` or `quit`")})),
        }
    }
    // Quit, end of stdin or a signal: the servo's link and the camera go as they drop.
    Ok(ExitCode::SUCCESS)
}

//! `focusd calibrate`: the guided lens calibration on the rig the config names (run it with
//! the service stopped: it takes the servo and the camera), and `focusd calibrate check`.

use std::io::{BufRead, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use focusd::calibrate::{build_file, MeasuredPoint, MAX_RESIDUAL_PERCENT, TARGET_DISTANCE_M};
use focusd::camera::Camera;
use focusd::config::Config;
use focusd::service::calibration::{self, SweepReport};
use focusd::servo::{ServoConfig, ServoHandle};

use super::EXIT_INVALID_INPUT;

/// Where the rig is and how far the lens travels.
#[derive(Debug, clap::Args)]
struct RigArgs {
    /// Config file naming the servo and camera (default: /etc/focusd/focusd.toml where it
    /// exists, else built-in defaults; FOCUSD__… variables apply).
    #[arg(long, env = "FOCUSD_CONFIG")]
    config: Option<PathBuf>,
    /// Lens travel to sweep, `FIRST:LAST` steps (default: the controller's soft limits).
    #[arg(long, value_parser = parse_travel)]
    travel: Option<(i64, i64)>,
}

/// Arguments of `focusd calibrate`.
#[derive(Debug, clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct CalibrateArgs {
    #[command(subcommand)]
    command: Option<CalibrateCommand>,
    #[command(flatten)]
    rig: RigArgs,
    /// Target distances (m, from the lens), in the order you will place the target; you are
    /// asked to place it at each and press Enter. Without: you are asked for each distance
    /// (an empty line ends). 4–8 spread over the working range.
    #[arg(long, value_delimiter = ',')]
    distances: Vec<f64>,
    /// Calibration file to write (then set `calibration.file` to it).
    #[arg(long, default_value = "focusd-calibration.toml")]
    out: PathBuf,
    /// Refuse the calibration when a point is further than this off the fitted model (%).
    #[arg(long, default_value_t = MAX_RESIDUAL_PERCENT)]
    max_residual_percent: f64,
}

#[derive(Debug, clap::Subcommand)]
enum CalibrateCommand {
    /// One target at a known distance: sweep, and compare the distance the calibration in use
    /// gives for its best focus (exit status 1 beyond the tolerance).
    Check(CheckArgs),
}

#[derive(Debug, clap::Args)]
struct CheckArgs {
    #[command(flatten)]
    rig: RigArgs,
    /// The target's distance from the lens (m).
    #[arg(long)]
    distance_m: f64,
    /// Largest acceptable error (% of the distance).
    #[arg(long, default_value_t = 0.5)]
    tolerance_percent: f64,
    /// Do not ask before the sweep (the target is in place).
    #[arg(long)]
    yes: bool,
}

fn parse_travel(s: &str) -> Result<(i64, i64), String> {
    let (a, b) = s
        .split_once(':')
        .ok_or_else(|| format!("{s:?}: expected FIRST:LAST, e.g. 0:4000"))?;
    let a: i64 = a.trim().parse().map_err(|e| format!("{s:?}: {e}"))?;
    let b: i64 = b.trim().parse().map_err(|e| format!("{s:?}: {e}"))?;
    if a == b {
        return Err(format!("{s:?}: empty travel"));
    }
    Ok((a.min(b), a.max(b)))
}

/// Print a line now (prompts must reach a pipe before we wait for the answer).
fn say(line: impl std::fmt::Display) {
    let mut out = std::io::stdout().lock();
    // A closed stdout only loses the display.
    writeln!(out, "{line}").and_then(|()| out.flush()).ok();
}

/// One line from stdin; None at its end.
async fn ask() -> anyhow::Result<Option<String>> {
    tokio::task::spawn_blocking(|| {
        let mut line = String::new();
        match std::io::stdin().lock().read_line(&mut line) {
            Ok(0) => Ok(None),
            Ok(_) => Ok(Some(line.trim().to_string())),
            Err(e) => Err(anyhow::anyhow!("reading stdin: {e}")),
        }
    })
    .await?
}

fn valid_distance(z: f64) -> Result<f64, String> {
    let (lo, hi) = TARGET_DISTANCE_M;
    if z.is_finite() && (lo..=hi).contains(&z) {
        Ok(z)
    } else {
        Err(format!("{z} m: a target distance is {lo} … {hi} m"))
    }
}

/// The servo (homed, as the service does) and the camera of the config.
struct Rig {
    servo: ServoHandle,
    camera: Camera,
    travel: (i64, i64),
    settle: Duration,
}

async fn open_rig(config: &Config, travel: Option<(i64, i64)>) -> anyhow::Result<Rig> {
    let mut servo_cfg = ServoConfig::new(config.servo.port.to_string_lossy().into_owned());
    servo_cfg.baud = config.servo.baud;
    servo_cfg.move_timeout_margin = Duration::from_millis(config.servo.move_timeout_ms);
    let servo = ServoHandle::start(servo_cfg).context("starting the servo driver")?;
    servo
        .wait_ready(Duration::from_secs(60))
        .await
        .with_context(|| format!("servo on {}", config.servo.port.display()))?;
    let travel = match travel {
        Some(t) => t,
        None => {
            let info = servo
                .identify()
                .await
                .context("asking the servo its limits")?;
            (
                i64::from(info.min_position_steps),
                i64::from(info.max_position_steps),
            )
        }
    };
    let camera_config = super::serve::camera_config(config).map_err(anyhow::Error::msg)?;
    // A camera whose last user just exited may still be held until its heartbeat expires
    // (GigE Vision: a few seconds): retry for a while before giving up.
    let until = tokio::time::Instant::now() + Duration::from_secs(20);
    let camera = loop {
        match Camera::open(camera_config.clone()).await {
            Ok(c) => break c,
            Err(e) if tokio::time::Instant::now() < until => {
                tracing::info!(error = %e, "camera not available yet; retrying");
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
            Err(e) => return Err(e).context("opening the camera"),
        }
    };
    Ok(Rig {
        servo,
        camera,
        travel,
        settle: Duration::from_millis(config.servo.settle_ms),
    })
}

async fn sweep_target(rig: &Rig, distance_m: f64) -> anyhow::Result<SweepReport> {
    let at = format!("at {distance_m} m");
    let report =
        calibration::sweep(&rig.servo, &rig.camera, rig.travel, rig.settle, &at, |_| {}).await?;
    tracing::debug!(
        samples = ?report.samples,
        breathing = ?report.breathing,
        "sweep at {distance_m} m"
    );
    say(format_args!(
        "  {distance_m:.3} m: best focus at {:.1} steps (peak {:.0}× the sweep's median, {} \
         frames; breathing from {} frame(s))",
        report.peak.lens_position_steps,
        report.peak.contrast,
        report.samples.len(),
        report.breathing.as_ref().map_or(0, |b| b.log_scale.len()),
    ));
    Ok(report)
}

pub fn run(args: CalibrateArgs) -> anyhow::Result<ExitCode> {
    let rig_args = match &args.command {
        Some(CalibrateCommand::Check(c)) => &c.rig,
        None => &args.rig,
    };
    let config = match Config::load(rig_args.config.as_deref()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: invalid configuration: {e}");
            return Ok(ExitCode::from(EXIT_INVALID_INPUT));
        }
    };
    for &z in &args.distances {
        if let Err(e) = valid_distance(z) {
            eprintln!("error: --distances: {e}");
            return Ok(ExitCode::from(EXIT_INVALID_INPUT));
        }
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    match args.command {
        Some(CalibrateCommand::Check(c)) => runtime.block_on(check(config, c)),
        None => runtime.block_on(calibrate(config, args)),
    }
}

async fn calibrate(config: Config, args: CalibrateArgs) -> anyhow::Result<ExitCode> {
    let rig = open_rig(&config, args.rig.travel).await?;
    say(format_args!(
        "lens travel {} … {} steps; place a flat, finely textured target square to the camera \
         filling the view, and give its distance from the lens",
        rig.travel.0, rig.travel.1
    ));
    let mut measured: Vec<MeasuredPoint> = Vec::new();
    let mut breathing = Vec::new();
    let mut planned = args.distances.iter().copied();
    loop {
        let distance_m = if args.distances.is_empty() {
            say("distance to the target (m), or an empty line to finish:");
            match ask().await? {
                None => break,
                Some(l) if l.is_empty() => break,
                Some(l) => match l
                    .parse::<f64>()
                    .map_err(|e| e.to_string())
                    .and_then(valid_distance)
                {
                    Ok(z) => z,
                    Err(e) => {
                        say(format_args!("  {l:?}: {e}"));
                        continue;
                    }
                },
            }
        } else {
            let Some(z) = planned.next() else { break };
            say(format_args!(
                "place the target at {z:.3} m from the lens, then press Enter"
            ));
            if ask().await?.is_none() {
                anyhow::bail!("stdin closed before the target at {z} m was placed");
            }
            z
        };
        match sweep_target(&rig, distance_m).await {
            Ok(report) => {
                measured.push(MeasuredPoint {
                    focus_distance_m: distance_m,
                    lens_position_steps: report.peak.lens_position_steps,
                    peak_contrast: report.peak.contrast,
                    residual_percent: 0.0,
                });
                if let Some(b) = report.breathing {
                    breathing.push(b);
                }
            }
            // A sweep that found no peak loses nothing measured before: say why, go on.
            Err(e) => say(format_args!("  {distance_m:.3} m: not recorded: {e:#}")),
        }
    }
    rig.servo.shutdown();
    let (file, summary) =
        match build_file(&measured, &breathing, rig.travel, args.max_residual_percent) {
            Ok(f) => f,
            Err(e) => {
                eprintln!("error: calibration refused: {e}");
                return Ok(ExitCode::from(EXIT_INVALID_INPUT));
            }
        };
    say("  distance    best focus      model     residual   predicted error (1σ)");
    for p in &summary.points {
        say(format_args!(
            "  {:7.3} m  {:9.1} steps  {:7.4} m  {:+7.3} %   {:.3} %",
            p.focus_distance_m,
            p.lens_position_steps,
            p.model_m,
            p.residual_percent,
            p.predicted_error_percent
        ));
    }
    let over_range: Vec<String> = summary
        .predicted_error
        .iter()
        .map(|(z, e)| format!("{z:.3} m ±{e:.3} %"))
        .collect();
    say(format_args!(
        "covered {:.3} … {:.3} m ({} … {} steps); predicted focus-distance error over it: {}",
        summary.covered_m.0,
        summary.covered_m.1,
        summary.covered_steps.0,
        summary.covered_steps.1,
        over_range.join(", ")
    ));
    match summary.breathing_over_travel {
        Some(m) => say(format_args!(
            "breathing: magnification ×{m:.5} from {} to {} steps, from {} sweep(s)",
            rig.travel.0, rig.travel.1, summary.breathing_sweeps
        )),
        None => say(
            "breathing: not measured (registration trusted no frame); captures keep the thin lens",
        ),
    }
    let text = file.document("`focusd calibrate`");
    let tmp = args.out.with_extension("toml.tmp");
    std::fs::write(&tmp, text)
        .and_then(|()| std::fs::rename(&tmp, &args.out))
        .with_context(|| format!("writing {}", args.out.display()))?;
    say(format_args!(
        "wrote {}; set calibration.file to it (or FOCUSD__CALIBRATION__FILE) and restart focusd",
        args.out.display()
    ));
    Ok(ExitCode::SUCCESS)
}

async fn check(config: Config, args: CheckArgs) -> anyhow::Result<ExitCode> {
    if let Err(e) = valid_distance(args.distance_m) {
        eprintln!("error: --distance-m: {e}");
        return Ok(ExitCode::from(EXIT_INVALID_INPUT));
    }
    let cal = match config.calibration() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: invalid configuration: {e}");
            return Ok(ExitCode::from(EXIT_INVALID_INPUT));
        }
    };
    let rig = open_rig(&config, args.rig.travel).await?;
    if !args.yes {
        say(format_args!(
            "place the target at {:.3} m from the lens, then press Enter",
            args.distance_m
        ));
        if ask().await?.is_none() {
            anyhow::bail!("stdin closed before the target was placed");
        }
    }
    let report = sweep_target(&rig, args.distance_m).await?;
    rig.servo.shutdown();
    let z = cal
        .focus_at(report.peak.lens_position_steps)
        .context("the target's best focus")?;
    let error = 100.0 * (z - args.distance_m) / args.distance_m;
    let ok = error.abs() <= args.tolerance_percent;
    say(format_args!(
        "check: the calibration puts best focus at {z:.4} m for the target at {:.4} m: {error:+.3} % \
         ({} the ±{} % tolerance)",
        args.distance_m,
        if ok { "within" } else { "OUTSIDE" },
        args.tolerance_percent
    ));
    Ok(if ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

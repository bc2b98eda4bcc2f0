//! Command-line parsing and dispatch; each subcommand's arguments live in their own file.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod calibrate;
mod camera;
mod choice;
mod demo;
mod detect;
mod http;
mod reconstruct;
mod serve;
mod servo;
mod stack;

/// focusd: focus stack → depth, all-in-focus image, targets and 3D point clouds.
#[derive(Debug, Parser)]
#[command(name = "focusd", version, about)]
struct Cli {
    /// Log filter (tracing `EnvFilter` syntax), e.g. `info` or `focusd=debug` (default: `info`;
    /// for `serve`, the config's `log.level`).
    #[arg(long, global = true, env = "FOCUSD_LOG")]
    log: Option<String>,
    /// Log as JSON lines instead of plain text.
    #[arg(long, global = true)]
    log_json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Inspect and validate focus stacks on disk.
    Stack(stack::StackArgs),
    /// Reconstruct depth, all-in-focus image and point cloud from a stack directory.
    Reconstruct(reconstruct::ReconstructArgs),
    /// Evaluate a reconstruction against ground truth.
    Eval(reconstruct::EvalArgs),
    /// Talk to the lens-servo controller (bench tool; prints JSON).
    Servo(servo::ServoArgs),
    /// Run the object detector on an image or a whole stack.
    Detect(detect::DetectArgs),
    /// Talk to a GenICam camera (bench tool; prints JSON).
    Camera(camera::CameraArgs),
    /// Calibrate the lens on the rig (focus distance and breathing against lens position)
    /// from sweeps over a target at known distances; `check` tests one distance.
    Calibrate(calibrate::CalibrateArgs),
    /// Run the daemon: REST API, capture orchestration, storage (systemd service).
    Serve(serve::ServeArgs),
    /// The main job on the simulated rig: rig + daemon, one capture over REST, results in
    /// ./demo-out/.
    Demo(demo::DemoArgs),
}

/// Exit status for input the user must fix (bad stack, bad config, bad arguments).
pub const EXIT_INVALID_INPUT: u8 = 2;

pub fn run() -> ExitCode {
    let cli = Cli::parse();
    let command = match cli.command {
        Command::Serve(args) => {
            let config = match serve::load_config(&args) {
                Ok(c) => c,
                Err(code) => return code,
            };
            let level = cli.log.clone().unwrap_or_else(|| config.log.level.clone());
            init_logging(&level, cli.log_json || config.log.format == "json");
            return finish(serve::run(args, config));
        }
        other => other,
    };
    init_logging(cli.log.as_deref().unwrap_or("info"), cli.log_json);
    let result = match command {
        Command::Stack(args) => stack::run(args),
        Command::Reconstruct(args) => reconstruct::run(args),
        Command::Eval(args) => reconstruct::run_eval(args),
        Command::Servo(args) => servo::run(args),
        Command::Detect(args) => detect::run(args),
        Command::Camera(args) => camera::run(args),
        Command::Calibrate(args) => calibrate::run(args),
        Command::Demo(args) => demo::run(args),
        Command::Serve(_) => unreachable_serve(),
    };
    finish(result)
}

/// `serve` is dispatched before logging is set up (its config picks the log format).
fn unreachable_serve() -> anyhow::Result<ExitCode> {
    anyhow::bail!("internal: serve dispatched twice")
}

fn finish(result: anyhow::Result<ExitCode>) -> ExitCode {
    match result {
        Ok(code) => code,
        Err(err) => {
            eprintln!("error: {}", chain_message(&err));
            ExitCode::FAILURE
        }
    }
}

/// An error and its causes on one line, outermost first, each cause left out where the
/// message before it already says it (the library's errors put their source into their own
/// message, so `{:#}` would repeat it: "writing …: …/depth_m.pfm: No space left on device:
/// …/depth_m.pfm: No space left on device: No space left on device").
fn chain_message(err: &anyhow::Error) -> String {
    let mut said: Vec<String> = Vec::new();
    for cause in err.chain() {
        let m = cause.to_string();
        if said.last().is_some_and(|prev| prev.contains(&m)) {
            continue;
        }
        said.push(m);
    }
    said.join(": ")
}

fn init_logging(filter: &str, json: bool) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_new(filter).unwrap_or_else(|_| EnvFilter::new("info"));
    // Colour only on a terminal: a file or the journal gets plain text (and `NO_COLOR` wins).
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr())
        && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi)
        .with_writer(std::io::stderr);
    // A second initialisation (never expected in the binary) is harmless: keep the first.
    if json {
        builder.json().try_init().ok();
    } else {
        builder.try_init().ok();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_error_chain_says_each_cause_once() {
        #[derive(Debug, thiserror::Error)]
        #[error("{what}: {source}")]
        struct Wrapped {
            what: String,
            #[source]
            source: std::io::Error,
        }
        let io = std::io::Error::other("No space left on device");
        let err = anyhow::Error::new(Wrapped {
            what: "depth_m.pfm".into(),
            source: io,
        })
        .context("writing /out");
        assert_eq!(
            chain_message(&err),
            "writing /out: depth_m.pfm: No space left on device"
        );
        // A cause that its wrapper does not repeat is kept.
        let err = anyhow::Error::new(std::io::Error::other("disk gone")).context("storing frame 3");
        assert_eq!(chain_message(&err), "storing frame 3: disk gone");
    }
}

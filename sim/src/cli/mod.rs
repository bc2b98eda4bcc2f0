//! Command-line parsing and dispatch of `focusd-sim`.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod render;
mod servo;

/// The simulated focusd rig.
#[derive(Debug, Parser)]
#[command(name = "focusd-sim", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Render a focus stack with ground truth from a scene file.
    Render(render::RenderArgs),
    /// Run the simulated lens-servo controller on a pseudo-terminal.
    Servo(servo::ServoArgs),
}

pub fn run() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Render(args) => render::run(args),
        Command::Servo(args) => servo::run(args),
    };
    match result {
        Ok(code) => code,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

//! `focusd stack check DIR`.

use std::path::PathBuf;
use std::process::ExitCode;

use focusd::stack::{FrameCheck, Stack, StackError};

use super::EXIT_INVALID_INPUT;

/// Arguments of `focusd stack`.
#[derive(Debug, clap::Args)]
pub struct StackArgs {
    #[command(subcommand)]
    command: StackCommand,
}

#[derive(Debug, clap::Subcommand)]
enum StackCommand {
    /// Validate a stack directory (decoding every frame); print a summary or the errors (exit 2).
    Check {
        /// The stack directory (holding `stack.toml`).
        dir: PathBuf,
        /// Print the validated stack as JSON instead of the summary.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(args: StackArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        StackCommand::Check { dir, json } => match Stack::open_with(&dir, FrameCheck::Decode) {
            Ok(stack) => {
                if json {
                    println!("{}", serde_json::to_string_pretty(&stack)?);
                } else {
                    print!("{}", stack.summary());
                    println!("ok");
                }
                Ok(ExitCode::SUCCESS)
            }
            Err(err) => {
                report_invalid(&err);
                Ok(ExitCode::from(EXIT_INVALID_INPUT))
            }
        },
    }
}

/// Print a stack error for the user (the caller exits with status 2).
pub fn report_invalid(err: &StackError) {
    eprintln!("error: {err}");
}

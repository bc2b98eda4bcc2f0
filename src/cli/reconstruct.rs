//! `focusd reconstruct DIR --out OUT` and `focusd eval OUT --truth DIR`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use focusd::stack::Stack;

use super::EXIT_INVALID_INPUT;

/// Arguments of `focusd reconstruct`.
#[derive(Debug, clap::Args)]
pub struct ReconstructArgs {
    /// The stack directory (holding `stack.toml`).
    pub dir: PathBuf,
    /// Output directory (created if absent).
    #[arg(long)]
    pub out: PathBuf,
}

/// Arguments of `focusd eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// A `focusd reconstruct` output directory.
    pub out: PathBuf,
    /// The stack directory whose `[truth]` to compare against.
    #[arg(long)]
    pub truth: PathBuf,
}

pub fn run(args: ReconstructArgs) -> anyhow::Result<ExitCode> {
    let stack = match Stack::open(&args.dir) {
        Ok(s) => s,
        Err(err) => {
            super::stack::report_invalid(&err);
            return Ok(ExitCode::from(EXIT_INVALID_INPUT));
        }
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let report = serde_json::json!({ "stack": stack });
    let path = args.out.join("report.json");
    focusd::imageio::write_file_atomic(&path, serde_json::to_string_pretty(&report)?.as_bytes())?;
    eprintln!("wrote {}", path.display());
    Ok(ExitCode::SUCCESS)
}

pub fn run_eval(_args: EvalArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`focusd eval` arrives with the reconstruction (issue 3)")
}

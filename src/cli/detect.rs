//! `focusd detect`.

use std::process::ExitCode;

/// Arguments of `focusd detect`.
#[derive(Debug, clap::Args)]
pub struct DetectArgs {}

pub fn run(_args: DetectArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`focusd detect` is not implemented yet")
}

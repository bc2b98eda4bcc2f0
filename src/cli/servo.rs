//! `focusd servo`.

use std::process::ExitCode;

/// Arguments of `focusd servo`.
#[derive(Debug, clap::Args)]
pub struct ServoArgs {}

pub fn run(_args: ServoArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`focusd servo` is not implemented yet")
}

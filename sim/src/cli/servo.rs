//! `focusd-sim servo --link PATH`.

use std::process::ExitCode;

/// Arguments of `focusd-sim servo`.
#[derive(Debug, clap::Args)]
pub struct ServoArgs {}

pub fn run(_args: ServoArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`focusd-sim servo` is not implemented yet")
}

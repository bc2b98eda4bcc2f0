#!/usr/bin/env bash
# README command 1: set up a fresh machine, build, and run the main job on the simulated rig:
# `focusd demo` starts the rig (simulated servo on a pty + GigE Vision camera on loopback) and
# `focusd serve` against it, triggers one capture over REST and downloads the results into
# ./demo-out/. Extra arguments go to `focusd demo` (see `focusd demo --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release --workspace --locked
exec target/release/focusd demo "$@"

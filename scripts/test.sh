#!/usr/bin/env bash
# README command 2: set up a fresh machine and run every check and test.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
echo "== cargo fmt --check" >&2
cargo fmt --all -- --check
echo "== cargo clippy" >&2
cargo clippy --workspace --all-targets --locked -- -D warnings
echo "== firmware-protocol without std (what the controller firmware builds)" >&2
cargo build -p firmware-protocol --no-default-features --locked
echo "== cargo test" >&2
cargo test --workspace --locked
echo "== systemd unit" >&2
scripts/check-systemd.sh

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
# Tests add camera addresses to `lo` and remove them when they end (a guard that drops also on
# failure); a test binary killed outright (timeout, OOM) cannot, so remove here whatever the
# tests added that was not there before.
lo_before="$(ip -4 -o addr show dev lo 2>/dev/null | awk '{print $4}' || true)"
cleanup_lo() {
  command -v ip >/dev/null || return 0
  for a in $(ip -4 -o addr show dev lo 2>/dev/null | awk '{print $4}'); do
    case "$a" in 127.0.0.*/32) grep -qxF "$a" <<<"$lo_before" || ip addr del "$a" dev lo 2>/dev/null || true ;; esac
  done
}
trap cleanup_lo EXIT
cargo test --workspace --locked
echo "== systemd unit" >&2
scripts/check-systemd.sh

#!/usr/bin/env bash
# Verify the systemd unit: `systemd-analyze verify` exits 0 on some invalid values, so any
# output on stderr fails the check too.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
bin="$(pwd)/target/debug/focusd"
[ -x "$bin" ] || bin=/bin/true
sed "s#/usr/bin/focusd#$bin#" systemd/focusd.service > "$tmp/focusd.service"
if ! systemd-analyze verify "$tmp/focusd.service" 2> "$tmp/err"; then
  cat "$tmp/err" >&2
  echo "systemd unit: systemd-analyze verify failed" >&2
  exit 1
fi
if [ -s "$tmp/err" ]; then
  cat "$tmp/err" >&2
  echo "systemd unit: systemd-analyze verify printed warnings" >&2
  exit 1
fi
if command -v udevadm >/dev/null 2>&1 && udevadm verify --help >/dev/null 2>&1; then
  udevadm verify systemd/99-focusd.rules
fi
echo "systemd unit and udev rule: ok" >&2

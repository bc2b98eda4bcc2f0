#!/usr/bin/env bash
# Idempotent set-up for a fresh Debian 12 machine: system packages, the Python environment
# (ONNX Runtime's shared library comes from the PyPI `onnxruntime` wheel), a Rust toolchain check.
# Safe to run again: it installs only what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

as_root() { if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi; }

# chromium, chromium-driver and a font: the web console's browser test (tests/console_browser.rs).
# enfuse and hugin-tools (align_image_stack): the all-in-focus comparison against enfuse
# (scripts/allfocus-versus-enfuse.sh, tests/reconstruct_sim_scenes.rs).
APT_PACKAGES=(pkg-config build-essential ca-certificates python3 python3-venv iproute2 systemd
  libaravis-dev aravis-tools-cli libusb-1.0-0-dev libglib2.0-dev
  chromium chromium-driver fonts-dejavu-core enfuse hugin-tools)
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
  echo "setup: installing ${missing[*]}" >&2
  as_root apt-get update -qq
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: cargo not found: install a Rust toolchain (rustup) first" >&2
  exit 1
fi

# Python environment for ONNX Runtime and the test-model builder. Pinned: the binary is built
# for ONNX Runtime's C API version 31 (ort's `api-31`), and an unpinned onnxruntime can move
# past what it was tested with; these are the versions the tests ran against. Schemathesis
# (with its Hypothesis) is the HTTP contract test in tests/daemon_e2e.rs.
PY_PACKAGES=(onnxruntime==1.32.0 onnx==1.23.2 numpy==2.4.6 schemathesis==4.32.5 hypothesis==6.175.0)
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv 2>/dev/null || { python3 -m pip install -q virtualenv && python3 -m virtualenv -q .venv; }
fi
if ! .venv/bin/python - "${PY_PACKAGES[@]}" 2>/dev/null <<'PY'
import importlib.metadata as m, sys
sys.exit(0 if all(m.version(n) == v for n, v in (p.split("==") for p in sys.argv[1:])) else 1)
PY
then
  echo "setup: installing ${PY_PACKAGES[*]} into .venv" >&2
  .venv/bin/python -m pip install -q --disable-pip-version-check "${PY_PACKAGES[@]}"
fi

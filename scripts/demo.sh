#!/usr/bin/env bash
# README command 1: set up a fresh machine and run the main job on the simulated rig.
# For now: render the tabletop scene with the physically based renderer, validate the stack and
# run `focusd reconstruct` on it; results land in ./demo-out/.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release --workspace --locked
BIN=target/release
SCENE="${1:-sim/scenes/tabletop.toml}"
OUT=demo-out
rm -rf "$OUT/stack" "$OUT/result"
mkdir -p "$OUT"
"$BIN/focusd-sim" render --scene "$SCENE" --out "$OUT/stack"
"$BIN/focusd" stack check "$OUT/stack"
"$BIN/focusd" reconstruct "$OUT/stack" --out "$OUT/result"
echo
echo "demo: stack in $OUT/stack, results in $OUT/result"
ls -l "$OUT/result"

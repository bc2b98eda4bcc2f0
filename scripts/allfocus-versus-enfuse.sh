#!/usr/bin/env bash
# All-in-focus quality side by side: focusd's all-in-focus image, the per-pixel oracle pick, and
# enfuse's on the same frames (as issue 11 runs it: contrast weight only, hard mask, 9 px
# window), on the raw frames and after `align_image_stack -m` (hugin-tools), all scored against
# the stack's truth by `focusd eval --compare-allfocus`.
#
#   scripts/allfocus-versus-enfuse.sh STACKDIR [OUT]
#
# STACKDIR is a stack with a [truth] all-in-focus image (e.g. one `focusd-sim render` wrote).
# OUT (default: a temporary directory) is reconstructed into unless it already holds a
# reconstruction (report.json); enfuse's results go to OUT/enfuse/, the whole `focusd eval`
# report to OUT/eval_allfocus.json. Needs Debian's enfuse and hugin-tools. Prints one line.
# The focusd binary is $FOCUSD, else target/release/focusd (built here if absent).
set -euo pipefail
stack=${1:?usage: scripts/allfocus-versus-enfuse.sh STACKDIR [OUT]}
root=$(cd "$(dirname "$0")/.." && pwd)
for tool in enfuse align_image_stack; do
  command -v "$tool" > /dev/null || {
    echo "error: $tool is not installed (apt-get install enfuse hugin-tools)" >&2
    exit 2
  }
done
bin=${FOCUSD:-$root/target/release/focusd}
if [ ! -x "$bin" ]; then
  (cd "$root" && cargo build --release --offline -p focusd) >&2
fi
if [ $# -ge 2 ]; then
  out=$2
else
  out=$(mktemp -d)/out
fi
[ -f "$out/report.json" ] || "$bin" reconstruct "$stack" --out "$out" > /dev/null
# The frames in the manifest's order, and the reference frame (focusd's: the farthest-focused,
# least magnified one), which align_image_stack aligns the others to when it comes first.
mapfile -t frames < <(sed -n 's/^file = "\(.*\)"/\1/p' "$stack/stack.toml" | sed "s|^|$stack/|")
[ "${#frames[@]}" -ge 2 ] || { echo "error: no frames listed in $stack/stack.toml" >&2; exit 2; }
ref=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["geometry"]["reference"])' "$out/report.json")
# Then outward from it, so each next frame is a neighbour of one already placed (defocus
# differs least between neighbours).
ordered=()
for i in $(python3 -c 'import sys; n, r = map(int, sys.argv[1:]); print(*sorted(range(n), key=lambda i: (abs(i - r), i)))' "${#frames[@]}" "$ref"); do
  ordered+=("${frames[$i]}")
done
work="$out/enfuse"
mkdir -p "$work"
fuse() {
  enfuse --exposure-weight=0 --saturation-weight=0 --contrast-weight=1 --hard-mask \
    --contrast-window-size=9 -o "$1" "${@:2}" > "$work/enfuse.log" 2>&1
}
fuse "$work/enfuse.tif" "${frames[@]}"
compare=(--compare-allfocus "$work/enfuse.tif")
aligned=no
if align_image_stack -m -a "$work/aligned_" --use-given-order "${ordered[@]}" > "$work/align.log" 2>&1; then
  fuse "$work/enfuse_aligned.tif" "$work"/aligned_*.tif
  rm -f "$work"/aligned_*.tif
  compare+=(--compare-allfocus "$work/enfuse_aligned.tif")
  aligned=yes
else
  echo "warning: align_image_stack failed (see $work/align.log); enfuse on the raw frames only" >&2
fi
"$bin" eval "$out" --truth "$stack" "${compare[@]}" > "$out/eval_allfocus.json"
python3 - "$out/eval_allfocus.json" "$aligned" <<'PY'
import json, sys
af = json.load(open(sys.argv[1]))["allfocus"]
db = lambda v: "inf" if v is None else f"{v:.2f}"
line = (f"all-in-focus PSNR: focusd {db(af['psnr_db'])} dB, oracle {db(af.get('oracle_psnr_db'))} dB, "
        f"enfuse {db(af['compared'][0]['psnr_db'])} dB")
if sys.argv[2] == "yes":
    line += f", enfuse after align_image_stack -m {db(af['compared'][1]['psnr_db'])} dB"
line += f" (reference frame alone {db(af.get('reference_frame_psnr_db'))} dB)"
print(line)
PY

#!/usr/bin/env bash
# Side by side: the whole `focusd reconstruct` process against enfuse's all-in-focus alone on
# the same frames, run alternately (so both see the same machine), RUNS times each; prints
# every run, the medians and the ratio.
#
#   scripts/versus-enfuse.sh STACKDIR [RUNS]     (default 7 runs; needs Debian's enfuse)
#
# STACKDIR is a stack (stack.toml + frames), e.g. one `focusd-sim render` wrote. The focusd
# binary is target/release/focusd (built here if absent).
set -euo pipefail
stack=${1:?usage: scripts/versus-enfuse.sh STACKDIR [RUNS]}
runs=${2:-7}
root=$(cd "$(dirname "$0")/.." && pwd)
command -v enfuse > /dev/null || { echo "error: enfuse is not installed (apt-get install enfuse)" >&2; exit 2; }
bin="$root/target/release/focusd"
if [ ! -x "$bin" ]; then
  (cd "$root" && cargo build --release --offline -p focusd) >&2
fi
# The frames, in the manifest's order.
mapfile -t frames < <(sed -n 's/^file = "\(.*\)"/\1/p' "$stack/stack.toml" | sed "s|^|$stack/|")
[ "${#frames[@]}" -ge 2 ] || { echo "error: no frames listed in $stack/stack.toml" >&2; exit 2; }
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
now() { date +%s.%N; }
f_times=() e_times=()
for ((i = 0; i < runs; i++)); do
  t0=$(now)
  "$bin" reconstruct "$stack" --out "$tmp/out" > /dev/null 2>&1
  t1=$(now)
  enfuse --exposure-weight=0 --saturation-weight=0 --contrast-weight=1 --hard-mask \
    --contrast-window-size=9 -o "$tmp/enfuse.tif" "${frames[@]}" > /dev/null 2>&1
  t2=$(now)
  f=$(awk -v a="$t0" -v b="$t1" 'BEGIN {print b - a}') e=$(awk -v a="$t1" -v b="$t2" 'BEGIN {print b - a}')
  f_times+=("$f") e_times+=("$e")
  printf 'run %d: focusd reconstruct %.3f s, enfuse %.3f s\n' "$((i + 1))" "$f" "$e"
done
median() { printf '%s\n' "$@" | sort -g | awk '{a[NR] = $1} END {print (NR % 2) ? a[(NR + 1) / 2] : (a[NR / 2] + a[NR / 2 + 1]) / 2}'; }
fm=$(median "${f_times[@]}") em=$(median "${e_times[@]}")
printf '%d frames from %s, %d runs each, alternating\n' "${#frames[@]}" "$stack" "$runs"
printf 'median: focusd reconstruct %.3f s (whole process: decode, depth, all-in-focus, cloud, files), enfuse %.3f s (all-in-focus only): enfuse / focusd = %.2f\n' \
  "$fm" "$em" "$(awk -v a="$em" -v b="$fm" 'BEGIN {print a / b}')"

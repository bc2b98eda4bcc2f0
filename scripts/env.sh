# Sourced by the scripts: point focusd at the ONNX Runtime library and the shared test data.
_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ -z "${ORT_DYLIB_PATH:-}" ] && [ -x "$_root/.venv/bin/python" ]; then
  _ort="$("$_root/.venv/bin/python" - <<'PY' 2>/dev/null || true
import glob, os, onnxruntime
libs = sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), "capi", "libonnxruntime.so*")))
print(libs[-1] if libs else "")
PY
)"
  [ -n "$_ort" ] && export ORT_DYLIB_PATH="$_ort"
fi
export FOCUSD_SHARED_DATA="${FOCUSD_SHARED_DATA:-$_root/../shared/data}"
export PATH="$_root/.venv/bin:$PATH"
unset _root _ort

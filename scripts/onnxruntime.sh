#!/usr/bin/env bash
# Makes sure ONNX Runtime's shared library is on this machine for the Cutie and SAM2 extractors
# and their tests (scripts/python-env.sh installs the pinned `onnxruntime` wheel from PyPI into
# the project's .venv when it is not there yet), then prints the library's path. Idempotent.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
"$root/scripts/python-env.sh" >/dev/null
lib="$(ls "$root"/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* 2>/dev/null | head -n 1)"
[ -n "$lib" ] || { echo "scripts/onnxruntime.sh: no libonnxruntime in $root/.venv" >&2; exit 1; }
echo "$lib"

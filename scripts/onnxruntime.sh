#!/usr/bin/env bash
# Makes sure ONNX Runtime's shared library is on this machine for the Cutie and SAM2 extractors
# and their tests: installs the pinned `onnxruntime` wheel from PyPI into the project's .venv when
# it is not there yet, then prints the library's path. Idempotent.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.venv"
version="1.32.0"

find_lib() {
  ls "$venv"/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* 2>/dev/null | head -n 1
}

lib="$(find_lib || true)"
if [ -z "$lib" ]; then
  echo "scripts/onnxruntime.sh: installing onnxruntime $version into $venv" >&2
  if ! python3 -m venv "$venv" >/dev/null 2>&1; then
    # Debian's python3 keeps venv in its own package.
    sudo=""
    [ "$(id -u)" -eq 0 ] || sudo="sudo"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq python3-venv >/dev/null
    python3 -m venv "$venv"
  fi
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "onnxruntime==$version"
  lib="$(find_lib)"
fi
echo "$lib"

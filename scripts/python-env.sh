#!/usr/bin/env bash
# Makes sure the project's Python environment (.venv) holds what the tests need, pinned:
# ONNX Runtime's shared library for the Cutie and SAM2 extractors, and Gymnasium with two
# environments that need no display (MiniGrid; ale-py, whose wheel bundles the Atari ROMs) plus
# pytest, for the game-protocol tests (tests/remote_python.rs, python/tests). Installs from PyPI
# when something is missing or the pins changed, then prints the interpreter's path.
# Idempotent: a stamp file records what was installed.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.venv"
pins=(onnxruntime==1.32.0 gymnasium==1.4.0 minigrid==3.3.0 ale-py==0.12.1 pytest==9.2.0)
stamp="$venv/.octorm-pins"

if [ ! -x "$venv/bin/python" ]; then
  echo "scripts/python-env.sh: making $venv" >&2
  if ! python3 -m venv "$venv" >/dev/null 2>&1; then
    # Debian's python3 keeps venv in its own package.
    sudo=""
    [ "$(id -u)" -eq 0 ] || sudo="sudo"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq python3-venv >/dev/null
    python3 -m venv "$venv"
  fi
fi
if [ "$(cat "$stamp" 2>/dev/null)" != "${pins[*]}" ]; then
  echo "scripts/python-env.sh: installing ${pins[*]} into $venv" >&2
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "${pins[@]}"
  echo "${pins[*]}" >"$stamp"
fi
echo "$venv/bin/python"

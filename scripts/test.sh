#!/usr/bin/env bash
# The test suite: installs build dependencies and the Python environment (.venv: ONNX Runtime,
# Gymnasium, MiniGrid, ale-py, pytest) if missing, then runs every test, the Hollow Knight bridge's (the `bridge` feature, under Xvfb) and wgpu's against
# flex (the `wgpu` feature, on Mesa's lavapipe where there is no GPU) included. The Cutie and
# SAM2 tests load ONNX Runtime from ORT_DYLIB_PATH. One feature set for every build, so burn
# is compiled once.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/deps.sh
OCTORM_PYTHON="$(scripts/python-env.sh)"
ORT_DYLIB_PATH="$(scripts/onnxruntime.sh)"
export OCTORM_PYTHON ORT_DYLIB_PATH
# Without XDG_RUNTIME_DIR (unset on this machine) Mesa's device-select Vulkan layer prints "XDG_RUNTIME_DIR
# is invalid" at every wgpu start, in every test that opens a device with --device auto.
if [ ! -d "${XDG_RUNTIME_DIR:-}" ]; then
  XDG_RUNTIME_DIR="$(mktemp -d)"
  export XDG_RUNTIME_DIR
  trap 'rm -rf "$XDG_RUNTIME_DIR"' EXIT
fi
# Built first and timed apart from the run, so a slow CI run says which half was slow.
start=$SECONDS
build_args=()
for arg in "$@"; do
  [ "$arg" = "--" ] && break
  build_args+=("$arg")
done
cargo test --locked --features bridge,wgpu --no-run "${build_args[@]}"
echo "test build: $((SECONDS - start)) s"
start=$SECONDS
status=0
cargo test --locked --features bridge,wgpu "$@" || status=$?
echo "tests: $((SECONDS - start)) s"
# The game server's own tests (python/octorm_env), unless a filter was given to cargo.
if [ "$#" -eq 0 ]; then
  start=$SECONDS
  "$OCTORM_PYTHON" -m pytest -q -p no:cacheprovider python/tests || status=$?
  echo "python tests: $((SECONDS - start)) s"
fi
exit "$status"

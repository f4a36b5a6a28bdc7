#!/usr/bin/env bash
# The test suite: installs build dependencies and ONNX Runtime (into .venv) if missing, then runs
# every test, the Hollow Knight bridge's (the `bridge` feature, under Xvfb) and wgpu's against
# flex (the `wgpu` feature, on Mesa's lavapipe where there is no GPU) included. The Cutie and
# SAM2 tests load ONNX Runtime from ORT_DYLIB_PATH. One feature set for every build, so burn
# is compiled once.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/deps.sh
ORT_DYLIB_PATH="$(scripts/onnxruntime.sh)"
export ORT_DYLIB_PATH
cargo test --locked --features bridge,wgpu "$@"

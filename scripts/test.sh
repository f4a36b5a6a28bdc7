#!/usr/bin/env bash
# The test suite: installs build dependencies and ONNX Runtime (into .venv) if missing, then runs
# every test, the Hollow Knight bridge's (the `bridge` feature, under Xvfb) included. The Cutie
# and SAM2 tests load ONNX Runtime from ORT_DYLIB_PATH.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/deps.sh
ORT_DYLIB_PATH="$(scripts/onnxruntime.sh)"
export ORT_DYLIB_PATH
cargo test --locked --features bridge "$@"

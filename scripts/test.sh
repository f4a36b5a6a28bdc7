#!/usr/bin/env bash
# The test suite: installs build dependencies if missing, then runs every test.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/deps.sh
cargo test --locked "$@"

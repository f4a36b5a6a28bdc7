#!/usr/bin/env bash
# Builds octorm (release, CPU backend) after installing its build dependencies, then runs it
# from the current directory with the given arguments, e.g.
#   scripts/run.sh env --config atari/pong.toml
# OCTORM_FEATURES=cuda (or wgpu) adds a GPU backend to the build.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
"$root/scripts/deps.sh"
cargo build --release --locked --quiet --manifest-path "$root/Cargo.toml" \
  ${OCTORM_FEATURES:+--features "$OCTORM_FEATURES"}
exec "$root/target/release/octorm" "$@"

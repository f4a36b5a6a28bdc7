#!/usr/bin/env bash
# Builds octorm for the Windows game machine of a Hollow Knight run (`octorm hk-bridge`) on this
# Linux machine: without ALE (`--no-default-features --features bridge`; the game machine plays
# no Atari, and ALE's C++ core would need a C++ cross toolchain), for x86_64-pc-windows-gnu,
# linked by MinGW-w64. Installs the Rust target (rustup, from static.rust-lang.org) and, through
# scripts/deps.sh, MinGW-w64 when they are missing. Prints the path of the .exe to copy over.
#
#   scripts/windows-bridge.sh            # release build
#   scripts/windows-bridge.sh --check    # type-check only (a minute or two once warm)
set -euo pipefail
cd "$(dirname "$0")/.."
target=x86_64-pc-windows-gnu

if ! command -v rustup >/dev/null 2>&1; then
  echo "scripts/windows-bridge.sh: rustup not found; it installs the $target standard library" >&2
  exit 1
fi
rustup target list --installed | grep -qx "$target" || rustup target add "$target"
scripts/deps.sh --windows-cross
export CARGO_TARGET_X86_64_PC_WINDOWS_GNU_LINKER=x86_64-w64-mingw32-gcc

args=(--locked --target "$target" --no-default-features --features bridge)
if [ "${1:-}" = "--check" ]; then
  cargo check "${args[@]}"
  exit 0
fi
cargo build --release "${args[@]}"
echo "target/$target/release/octorm.exe"

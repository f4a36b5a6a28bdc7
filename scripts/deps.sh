#!/usr/bin/env bash
# Installs what building octorm needs beyond Rust: cmake and a C++ compiler for ALE's core,
# zlib for ALE's ROM loading; for the `bridge` feature (`octorm hk-bridge`) on Linux, the
# headers xcap builds against (libxcb with randr, PipeWire, libgbm, Wayland; libclang for
# bindgen), pkg-config, and Xvfb for its end-to-end tests; for the `wgpu` feature's tests, the
# Vulkan loader and Mesa's lavapipe (a Vulkan driver on the CPU), with vulkaninfo; for the suite's
# Slurm test, slurmctld, slurmd, slurm-client and munge. Idempotent;
# installs nothing that is already there. `scripts/deps.sh --windows-cross` also installs
# MinGW-w64, the linker of the Windows bridge build (`scripts/windows-bridge.sh`).
set -euo pipefail

missing=()
if [ "${1:-}" = "--windows-cross" ]; then
  command -v x86_64-w64-mingw32-gcc >/dev/null 2>&1 || missing+=(gcc-mingw-w64-x86-64)
fi
command -v cmake >/dev/null 2>&1 || missing+=(cmake)
command -v g++ >/dev/null 2>&1 || command -v c++ >/dev/null 2>&1 || missing+=(g++)
command -v make >/dev/null 2>&1 || missing+=(make)
[ -e /usr/include/zlib.h ] || missing+=(zlib1g-dev)
# The bridge feature (xcap, enigo) and its tests.
command -v pkg-config >/dev/null 2>&1 || missing+=(pkg-config)
command -v Xvfb >/dev/null 2>&1 || missing+=(xvfb)
for pc in xcb:libxcb1-dev xcb-randr:libxcb-randr0-dev libpipewire-0.3:libpipewire-0.3-dev \
  gbm:libgbm-dev wayland-client:libwayland-dev; do
  if ! pkg-config --exists "${pc%%:*}" 2>/dev/null; then missing+=("${pc#*:}"); fi
done
# libclang itself, not libclang-cpp (which other packages bring and bindgen cannot use).
compgen -G '/usr/lib/llvm-*/lib/libclang.so*' >/dev/null || compgen -G '/usr/lib/*/libclang-[0-9]*.so*' >/dev/null ||
  compgen -G '/usr/lib/*/libclang.so*' >/dev/null || missing+=(libclang-dev)
# The wgpu feature's tests (tests/wgpu.rs) run on lavapipe: wgpu loads libvulkan.so.1 at run
# time, and the loader finds lavapipe through its ICD manifest.
compgen -G '/usr/lib/*/libvulkan.so.1' >/dev/null || compgen -G /usr/lib/libvulkan.so.1 >/dev/null ||
  missing+=(libvulkan1)
compgen -G '/usr/share/vulkan/icd.d/lvp_icd.*.json' >/dev/null || missing+=(mesa-vulkan-drivers)
command -v vulkaninfo >/dev/null 2>&1 || missing+=(vulkan-tools)
# tests/suite_slurm.rs runs a one-node Slurm cluster (Debian's packages) with munge.
command -v munged >/dev/null 2>&1 || [ -x /usr/sbin/munged ] || missing+=(munge)
command -v slurmctld >/dev/null 2>&1 || [ -x /usr/sbin/slurmctld ] || missing+=(slurmctld)
command -v slurmd >/dev/null 2>&1 || [ -x /usr/sbin/slurmd ] || missing+=(slurmd)
command -v sbatch >/dev/null 2>&1 || missing+=(slurm-client)

if ((${#missing[@]})); then
  echo "scripts/deps.sh: installing ${missing[*]}" >&2
  if ! command -v apt-get >/dev/null 2>&1; then
    echo "scripts/deps.sh: no apt-get here; install ${missing[*]} with your package manager" >&2
    exit 1
  fi
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
fi

if ! command -v cargo >/dev/null 2>&1; then
  echo "scripts/deps.sh: cargo not found; install Rust 1.95 or newer (https://rustup.rs)" >&2
  exit 1
fi

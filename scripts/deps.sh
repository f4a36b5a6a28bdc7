#!/usr/bin/env bash
# Installs what building octorm needs beyond Rust: cmake and a C++ compiler for ALE's core,
# zlib for ALE's ROM loading. Idempotent; installs nothing that is already there.
set -euo pipefail

missing=()
command -v cmake >/dev/null 2>&1 || missing+=(cmake)
command -v g++ >/dev/null 2>&1 || command -v c++ >/dev/null 2>&1 || missing+=(g++)
command -v make >/dev/null 2>&1 || missing+=(make)
[ -e /usr/include/zlib.h ] || missing+=(zlib1g-dev)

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

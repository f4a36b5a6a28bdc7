#!/usr/bin/env bash
# The GPU check: runs a release octorm built beforehand with the wgpu feature on a Linux machine
# with an NVIDIA GPU, no internet and no Rust (it compiles nothing), in under 8 minutes:
#   1. `octorm devices --device wgpu:gpu`: which adapter wgpu opens, and a 1024^3 matmul;
#   2. `octorm bench train-step paper-both-k2`: the paper's shape (batch 32 x 32, imagination
#      4 x 512), per part and amortised;
#   3. 2,000 env steps of Pong (`atari/pong.toml`, the paper's model; 1,024 of warm-up, then
#      one world-model update per step), stopped with Ctrl-C's checkpoint at its time limit.
# Every step runs under `timeout`, its output is kept under the results directory, and every
# figure is printed at the end.
#
# Prepare on the build machine (a release build takes about 25 minutes on 2 cores):
#   cargo build --release --locked --features wgpu
#   mkdir -p gpu-check && cp target/release/octorm gpu-check/ && strip gpu-check/octorm
#   cp -L /usr/lib/x86_64-linux-gnu/libvulkan.so.1 gpu-check/   # if the GPU machine lacks it
#   gzip -9 gpu-check/octorm    # if it is over 60 MiB: this script unpacks gpu-check/octorm.gz
# (or `scripts/gpu-check.sh --prepare`, which does exactly that), then carry the checkout with
# gpu-check/ to the GPU machine and run `scripts/gpu-check.sh` from the checkout.
#
# The machine needs the Vulkan loader (libvulkan.so.1: from the system, from LD_LIBRARY_PATH,
# or carried next to the binary) and the NVIDIA driver's Vulkan ICD (a manifest naming
# libGLX_nvidia.so.0). In a container the NVIDIA runtime mounts the latter only with
# NVIDIA_DRIVER_CAPABILITIES including `graphics`; where the library is there but its manifest
# is not, this script writes the manifest itself.
#
# Environment:
#   OCTORM_BIN           the binary (default: gpu-check/octorm in the checkout, else
#                        gpu-check/octorm.gz unpacked into the results directory)
#   GPU_CHECK_OUT        results directory (default: $OUT/gpu-check, else /tmp/octorm-gpu-check)
#   GPU_CHECK_ALLOW_CPU  1: accept a software adapter (lavapipe) and shrink every case to a
#                        tiny model and a few steps, to test this script without a GPU
#   GPU_CHECK_LIMITS     the three steps' time limits in seconds (default "60 140 200"; with
#                        GPU_CHECK_ALLOW_CPU "120 900 480": lavapipe compiles every kernel on
#                        first use; with empty caches the tiny bench took 496 s)
set -uo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"

if [ "${1:-}" = "--prepare" ]; then
  set -e
  cd "$root"
  cargo build --release --locked --features wgpu
  mkdir -p gpu-check
  cp target/release/octorm gpu-check/octorm
  strip gpu-check/octorm
  rm -f gpu-check/octorm.gz
  # What a GPU machine is lent carries at most 64 MiB; a binary over 60 MiB travels gzipped.
  if [ "$(stat -c %s gpu-check/octorm)" -gt $((60 * 1024 * 1024)) ]; then gzip -9 gpu-check/octorm; fi
  lib="$(ldconfig -p 2>/dev/null | awk '/libvulkan\.so\.1 .*x86-64/ {print $NF; exit}')"
  if [ -n "$lib" ]; then cp -L "$lib" gpu-check/libvulkan.so.1; fi
  ls -l gpu-check
  exit 0
fi

bin="${OCTORM_BIN:-$root/gpu-check/octorm}"
out="${GPU_CHECK_OUT:-${OUT:+$OUT/gpu-check}}"
out="${out:-/tmp/octorm-gpu-check}"
allow_cpu="${GPU_CHECK_ALLOW_CPU:-0}"
mkdir -p "$out"
fail() {
  echo "gpu-check: FAILED: $*" >&2
  exit 1
}
if [ ! -e "$bin" ] && [ -z "${OCTORM_BIN:-}" ] && [ -e "$root/gpu-check/octorm.gz" ]; then
  gzip -dc "$root/gpu-check/octorm.gz" >"$out/octorm" || fail "cannot unpack gpu-check/octorm.gz"
  chmod +x "$out/octorm"
  bin="$out/octorm"
fi
[ -x "$bin" ] || fail "no octorm binary at $bin; build it first (see the top of $0) or set OCTORM_BIN"
bin_dir="$(cd "$(dirname "$bin")" && pwd)"
bin="$bin_dir/$(basename "$bin")"
# From the checkout, so every step shares CubeCL's cache of compiled kernels and autotune
# results (target/environment) and the shipped configs resolve.
cd "$root"
ldc() { { command -v ldconfig >/dev/null && ldconfig -p; } 2>/dev/null || /sbin/ldconfig -p 2>/dev/null; }

# The Vulkan loader: carried beside the binary (or in gpu-check/) first, then the linker's
# search.
for d in "$bin_dir" "$root/gpu-check"; do
  if [ -e "$d/libvulkan.so.1" ]; then
    export LD_LIBRARY_PATH="$d${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    break
  fi
done
loader=""
looked=()
IFS=: read -ra ld_dirs <<<"${LD_LIBRARY_PATH:-}"
for d in "${ld_dirs[@]}" /usr/lib/x86_64-linux-gnu /lib/x86_64-linux-gnu /usr/lib64 /usr/lib \
  /usr/local/lib; do
  [ -n "$d" ] || continue
  looked+=("$d")
  if [ -e "$d/libvulkan.so.1" ]; then loader="$d/libvulkan.so.1"; break; fi
done
if [ -z "$loader" ]; then
  loader="$(ldc | awk '/libvulkan\.so\.1 / {print $NF; exit}')"
  looked+=("ldconfig -p")
fi
[ -n "$loader" ] || fail "the Vulkan loader libvulkan.so.1 is missing (looked in ${looked[*]}); \
install libvulkan1, or copy libvulkan.so.1 next to $bin"
echo "Vulkan loader: $loader"

# The NVIDIA Vulkan ICD: a manifest where the loader looks, naming the driver's library.
icd_dirs=()
for d in ${XDG_CONFIG_DIRS:-/etc/xdg} /etc ${XDG_DATA_DIRS:-/usr/local/share:/usr/share}; do
  for e in ${d//:/ }; do icd_dirs+=("$e/vulkan/icd.d"); done
done
icd_dirs+=(/etc/vulkan/icd.d /usr/share/vulkan/icd.d /usr/local/share/vulkan/icd.d)
read -ra icd_dirs <<<"$(printf '%s\n' "${icd_dirs[@]}" | awk '!seen[$0]++' | tr '\n' ' ')"
nvidia_icd=""
for f in ${VK_DRIVER_FILES:-} ${VK_ICD_FILENAMES:-}; do
  f="${f//:/ }"
  for g in $f; do grep -qi nvidia "$g" 2>/dev/null && nvidia_icd="$g"; done
done
if [ -z "$nvidia_icd" ]; then
  for d in "${icd_dirs[@]}"; do
    for f in "$d"/*.json; do
      [ -e "$f" ] || continue
      if grep -qi nvidia "$f"; then nvidia_icd="$f"; break 2; fi
    done
  done
fi
nvidia_lib=""
for d in "${ld_dirs[@]}" /usr/lib/x86_64-linux-gnu /lib/x86_64-linux-gnu /usr/lib64 /usr/lib; do
  [ -n "$d" ] && [ -e "$d/libGLX_nvidia.so.0" ] && { nvidia_lib="$d/libGLX_nvidia.so.0"; break; }
done
[ -n "$nvidia_lib" ] || nvidia_lib="$(ldc | awk '/libGLX_nvidia\.so\.0 / {print $NF; exit}')"
if [ -z "$nvidia_icd" ] && [ -n "$nvidia_lib" ]; then
  # The driver is there without its manifest (a container mounting the library only).
  nvidia_icd="$out/nvidia_icd.json"
  printf '{"file_format_version": "1.0.0", "ICD": {"library_path": "%s", "api_version": "1.3.0"}}\n' \
    "$nvidia_lib" >"$nvidia_icd"
  export VK_ICD_FILENAMES="$nvidia_icd${VK_ICD_FILENAMES:+:$VK_ICD_FILENAMES}"
  echo "NVIDIA Vulkan ICD: wrote $nvidia_icd for $nvidia_lib"
elif [ -n "$nvidia_icd" ]; then
  echo "NVIDIA Vulkan ICD: $nvidia_icd"
fi
command -v nvidia-smi >/dev/null 2>&1 &&
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>&1 | sed 's/^/GPU: /'
if [ -z "$nvidia_icd" ]; then
  msg="no NVIDIA Vulkan ICD: no manifest naming nvidia in ${icd_dirs[*]} (nor VK_ICD_FILENAMES), \
and no libGLX_nvidia.so.0 to write one for (in a container: NVIDIA_DRIVER_CAPABILITIES=${NVIDIA_DRIVER_CAPABILITIES:-unset} \
needs 'graphics' or 'all')"
  [ "$allow_cpu" = 1 ] || fail "$msg"
  echo "gpu-check: $msg; GPU_CHECK_ALLOW_CPU=1, so going on with whatever adapter there is"
fi

# lavapipe and the loader's Wayland probing print "XDG_RUNTIME_DIR is invalid" without one.
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
  export XDG_RUNTIME_DIR="$out/xdg-runtime"
  mkdir -p -m 700 "$XDG_RUNTIME_DIR"
fi

if [ "$allow_cpu" = 1 ]; then
  device=wgpu
  bench_case=small
  bench_cycles=(--warmup 0 --reps 1)
  pong_steps=40
  # The tiny model of the tests (tests/common TINY_TOY) on Pong, so a few updates run.
  pong_extra=(--set train.warmup_steps=30 --set train.batch_size=4 --set train.batch_length=8
    --set train.imagine_batch_size=8 --set train.imagine_context=2 --set train.imagine_horizon=4
    --set train.env_context=4 --set train.train_ratio=0.25 --set world_model.d_model=32
    --set world_model.ffn_hidden=64 --set world_model.num_heads=2
    --set world_model.object_hidden=32 --set world_model.object_embed=16
    --set world_model.visual_channels=4 --set world_model.max_seq_len=16
    --set agent.hidden=32 --set agent.layers=1 --set train.imagine_every=1
    --set logging.log_every=2)
  # With empty caches (target/environment, Mesa's shader cache) on a 2-core Xeon @ 2.6 GHz
  # (2026-12-22): devices 38 s, the tiny bench 496 s (85 s warm), Pong 110 s.
  limits=(120 900 480)
else
  device=wgpu:gpu
  bench_case=paper-both-k2
  # The first cycle compiles and autotunes every kernel; the timed one is the steady state.
  bench_cycles=(--warmup 1 --reps 1)
  pong_steps=2000
  pong_extra=(--set logging.log_every=50)
  limits=(60 140 200)
fi

if [ -n "${GPU_CHECK_LIMITS:-}" ]; then read -ra limits <<<"$GPU_CHECK_LIMITS"; fi
failed=()
start=$SECONDS
step() { # name, limit in seconds, command...
  local name="$1" limit="$2"
  shift 2
  local t0=$SECONDS
  echo
  echo "== $name (limit ${limit} s): $*"
  # SIGINT, so a training run stops at its next step and writes its checkpoint; timeout then
  # exits 124.
  timeout -s INT -k 20 "$limit" "$@" 2>&1 | tee "$out/$name.txt"
  local rc=${PIPESTATUS[0]}
  echo "== $name: exit $rc after $((SECONDS - t0)) s"
  echo "$name $rc $((SECONDS - t0))" >>"$out/steps.txt"
  return "$rc"
}
: >"$out/steps.txt"

step devices "${limits[0]}" "$bin" devices --device "$device" ||
  fail "octorm could not open or run the wgpu device (output in $out/devices.txt)"

step bench-train-step "${limits[1]}" "$bin" bench train-step "$bench_case" --device "$device" \
  "${bench_cycles[@]}" || failed+=("bench-train-step (exit $?)")

run_dir="$out/pong-run"
rm -rf "$run_dir"
pong_rc=0
step pong-train "${limits[2]}" "$bin" train --config atari/pong.toml --device "$device" \
  --run-dir "$run_dir" --set "train.total_steps=$pong_steps" --set train.checkpoint_every=100000 \
  --set logging.progress=plain "${pong_extra[@]}" || pong_rc=$?
# 124: stopped at the time limit (and checkpointed); its figures count all the same.
[ "$pong_rc" = 0 ] || [ "$pong_rc" = 124 ] || failed+=("pong-train (exit $pong_rc)")

echo
echo "== figures ($((SECONDS - start)) s in all; outputs in $out)"
grep -E '^(adapter|device|wgpu|note)' "$out/devices.txt" | sed 's/^/devices: /'
grep -vE '^(device:|built-in| *WARN)' "$out/bench-train-step.txt" | sed 's/^/bench: /'
metrics="$run_dir/metrics.jsonl"
if [ -s "$metrics" ]; then
  last="$(grep -E '"kind": ?"train"' "$metrics" | tail -1)"
  for key in step train/steps_per_second train/seconds_per_train_step env/steps_per_second \
    env/seconds_per_env_step world_model/total_loss train/actor_critic_steps; do
    v="$(printf '%s' "$last" | grep -oE "\"$key\": ?[^,}]+" | head -1 | sed -E 's/.*: ?//')"
    echo "pong: last train line: $key = ${v:-?}"
  done
  echo "pong: $(grep -cE '"kind": ?"episode"' "$metrics") episodes finished"
else
  echo "pong: no metrics (output in $out/pong-train.txt)"
fi
case "$pong_rc" in
  0) echo "pong: ran to the end" ;;
  124) echo "pong: stopped at the ${limits[2]} s limit" ;;
  *) echo "pong: exit $pong_rc" ;;
esac
((${#failed[@]} == 0)) || fail "${failed[*]} (outputs in $out)"
echo "gpu-check: ok"

#!/usr/bin/env bash
# The GPU check: unattended on any machine with a GPU, in under 8 minutes, one JSON object on
# stdout with everything needed to judge it (logs go to stderr and to $OUT_DIR).
#
#   scripts/gpu-check.sh [OUT_DIR]        (default: out/gpu-check)
#
# 1. builds `vip` with the wgpu backend (and tries cuda, which needs network for its LLVM bundle);
#    VIP_WGPU_BIN=path skips the wgpu build and uses that binary (built with --features wgpu);
# 2. lists the adapters wgpu sees (vulkaninfo / nvidia-smi where present);
# 3. runs the wgpu parity test (one training step on wgpu against flex) on the GPU;
# 4. times `vip bench model --preset virt-s14 --image-size 154x112 --cameras 4` on cpu and on the
#    GPU at batch 1 and 64 (forward) and 8 and 64 (training step).
# Every step has a time limit; a failing step is reported and the others still run.
# On a GPU machine without network (no crates.io), build here and bring the binaries along:
#   make build && cargo test --release --workspace --features vip/wgpu --test wgpu --no-run
#   strip -o gpu/vip target/release/vip; strip -o gpu/wgpu-test target/release/deps/wgpu-<hash>
#   (and third_party/mujoco, which the binary loads), then there:
#   VIP_WGPU_BIN=gpu/vip VIP_WGPU_TEST_BIN=gpu/wgpu-test scripts/gpu-check.sh
# GPU_CHECK_PRESET / GPU_CHECK_SIZE / GPU_CHECK_CAMERAS change the benchmarked model (to try the
# script quickly on a machine without a GPU: GPU_CHECK_PRESET=virt-tiny GPU_CHECK_SIZE=64x48).
set -uo pipefail
cd "$(dirname "$0")/.."
out="${1:-out/gpu-check}"
mkdir -p "$out"
t_start=$(date +%s)
log() { echo "[gpu-check $(($(date +%s) - t_start)) s] $*" >&2; }
json_escape() { python3 -c 'import json,sys; print(json.dumps(sys.stdin.read()))'; }

declare -A status
run_step() { # name limit_s command...
    local name=$1 limit=$2
    shift 2
    log "$name: $*"
    if timeout "$limit" "$@" >"$out/$name.log" 2>&1; then
        status[$name]=ok
    else
        status[$name]="failed (rc $?)"
    fi
    log "$name: ${status[$name]}"
}

./scripts/setup.sh >"$out/setup.log" 2>&1 || log "setup.sh failed (see $out/setup.log); going on"

bin="${VIP_WGPU_BIN:-}"
if [ -z "$bin" ]; then
    run_step build_wgpu 300 cargo build --release --locked --workspace --features vip/wgpu
    bin=target/release/vip
else
    status[build_wgpu]="given: $bin"
fi
[ -n "${VIP_WGPU_BIN:-}" ] || run_step build_cuda 120 cargo build --release --locked --workspace --features vip/cuda --target-dir target/cuda

command -v nvidia-smi >/dev/null && nvidia-smi >"$out/nvidia-smi.txt" 2>&1
command -v vulkaninfo >/dev/null && vulkaninfo --summary >"$out/vulkaninfo.txt" 2>&1

if [ -n "${VIP_WGPU_TEST_BIN:-}" ]; then
    run_step parity 240 "$VIP_WGPU_TEST_BIN" a_training_step_on_wgpu_matches_flex --nocapture
else
    run_step parity 240 cargo test --release --locked --workspace --features vip/wgpu --test wgpu \
        a_training_step_on_wgpu_matches_flex -- --nocapture
fi

bench() { # name device batch train_batch
    run_step "bench_$1" 150 "$bin" bench model --preset "${GPU_CHECK_PRESET:-virt-s14}" \
        --image-size "${GPU_CHECK_SIZE:-154x112}" --cameras "${GPU_CHECK_CAMERAS:-4}" \
        --device "$2" --batch "$3" --train-batch "$4" --iters 3 --json
}
bench cpu cpu 1 8
bench wgpu_b1 wgpu 1 8
bench wgpu_b64 wgpu 64 64
if [ "${status[build_cuda]:-}" = ok ]; then
    bin=target/cuda/release/vip bench cuda_b1 cuda 1 8
    bin=target/cuda/release/vip bench cuda_b64 cuda 64 64
fi

{
    echo "{"
    echo "  \"seconds\": $(($(date +%s) - t_start)),"
    echo "  \"commit\": \"$(git rev-parse --short HEAD 2>/dev/null || echo unknown)\","
    echo "  \"gpu\": $(nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | json_escape),"
    echo "  \"steps\": {"
    first=1
    for k in "${!status[@]}"; do
        [ $first = 1 ] || echo ","
        first=0
        printf '    "%s": {"status": "%s", "tail": %s' "$k" "${status[$k]}" \
            "$(tail -c 1500 "$out/$k.log" 2>/dev/null | json_escape)"
        if [[ $k == bench_* && ${status[$k]} == ok ]]; then
            printf ', "report": %s' "$(tail -n 1 "$out/$k.log")"
        fi
        printf '}'
    done
    echo
    echo "  }"
    echo "}"
} | tee "$out/gpu-check.json"

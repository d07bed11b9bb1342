#!/usr/bin/env bash
# Session 9, call A: what bounds the headline calibration's 4.5 s per LM iteration (#4)? One
# Jacobian (32 starts x 5 tangents, 2 s = 2000 steps of SCM sidewinding) per variant, each in
# its own process: default (and 8 starts, and the 256-start screening loss), float64,
# and XLA while loops as CUDA graphs (command buffer +WHILE,+CONDITIONAL).
# Then the 5 s gradient rollout (#5: forward and backward of 5 s, rigid, 256).
# Usage on the device: bash benchmarks/gpu_session9a.sh OUT
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
CB="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
jb() {  # name timeout flags args...
  local name=$1 t=$2 flags=$3
  shift 3
  XLA_FLAGS="$flags" timeout "$t" python3 benchmarks/bench_jacobian.py --duration 2 \
    --out "$OUT/jac_$name.json" "$@" 2>&1 | grep -v Warn | grep "^{\|Error\|error" | tail -4
}
jb default 160 "" --starts 32,8 --screen 256
jb cbwhile 140 "$CB" --starts 32,8
jb f64 100 "" --starts 32 --dtype float64
timeout 130 python3 -m cobrax bench --terrains rigid --batches 256 --steps 200 \
  --grad rigid --grad-batch 256 --grad-duration 5 --grad-checkpoints none \
  --out "$OUT/bench_grad_5s.json" 2>&1 | grep -v Warn | grep '^{'

#!/usr/bin/env bash
# Device call (session 5, second): the full soil sweep of issue 7 (16 x 16 x 16 = 4096 variants of
# K_phi x phi x yaw amplitude on the 9 x 8 m SCM grid, 12 s, passive node law), then the SCM
# forward vs value-and-gradient cost of issue 5 at batch 1 and 64.
# Usage on the device: bash benchmarks/gpu_session5.sh OUTDIR
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
timeout 420 python3 experiments/soil_sweep.py --out "$OUT/soil_sweep_full" --no-progress 2>&1 \
  | grep -v Warn | tail -22
timeout 170 python3 -m cobrax bench --terrains rigid --batches 1024 --steps 1000 --grad rigid,scm \
  --grad-batch 64 --grad-duration 5 --grad-checkpoints sqrt \
  --out "$OUT/bench_grad.json" 2>&1 | grep -v Warn | tail -12

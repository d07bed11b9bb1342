#!/usr/bin/env bash
# Session 6, last device call: the headline calibration with the new LM (#4: 256 starts screened
# to 32, 5 s, at most 15 iterations, tol 1e-4; cold compile), then the gradient cost with every
# step rematerialised (#5: rigid 1 s at batch 256, flat scan (trimmed to fit the budget); session 6 baseline before the
# change: 7.6x, 51 s compile, 27 MiB/variant) beside the forward throughput at 16384 with MJX's
# native contact (the remat wrapper is in the forward program too).
# Usage on the device: bash benchmarks/gpu_session6c.sh OUT
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
timeout 170 python3 benchmarks/bench_calibrate.py --starts 256 --keep 32 --duration 5 --steps 12 \
  --tol 1e-4 --out /tmp/cal_tol 2>&1 | grep -v Warn | tr '\r' '\n' | grep -v 'it/s\]$' | tail -8
mkdir -p "$OUT/cal_tol"
cp /tmp/cal_tol/bench_calibrate.json /tmp/cal_tol/calibration.json /tmp/cal_tol/fit.png \
  "$OUT/cal_tol/" 2>/dev/null
timeout 110 python3 -m cobrax bench --terrains rigid --batches 256 --steps 200 \
  --grad rigid --grad-batch 256 --grad-duration 1 --grad-checkpoints none \
  --out "$OUT/bench_grad_remat.json" 2>&1 | grep -v Warn | grep '^{'

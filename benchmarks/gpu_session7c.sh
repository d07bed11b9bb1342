#!/usr/bin/env bash
# Session 7: the headline calibration with the session-6 LM (#4: 256 starts screened to 32, 5 s,
# at most 12 iterations, tol 1e-4; cold compile), the gradient cost with every step
# rematerialised (#5: rigid 1 s at batch 256, flat scan; session 6 before the change: 7.6x), and
# the forward throughput at 16384 beside MJX's native contact (#5 goal 3x; 2.6-2.8x before
# fold_damping and remat).
# Usage on the device: bash benchmarks/gpu_session7c.sh OUT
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
# the same case with the run-level rule stop=best, warm compile cache (the goal's setting)
timeout 120 python3 benchmarks/bench_calibrate.py --starts 256 --keep 32 --duration 5 --steps 12 \
  --tol 1e-4 --stop best --out /tmp/cal_best 2>&1 | grep -v Warn | tr '\r' '\n' | grep -v 'it/s\]$' | tail -8
mkdir -p "$OUT/cal_best"
cp /tmp/cal_best/bench_calibrate.json /tmp/cal_best/calibration.json "$OUT/cal_best/" 2>/dev/null
timeout 110 python3 -m cobrax bench --terrains rigid --batches 256 --steps 200 \
  --grad rigid --grad-batch 256 --grad-duration 1 --grad-checkpoints none \
  --out "$OUT/bench_grad_remat.json" 2>&1 | grep -v Warn | grep '^{'
timeout 100 python3 -m cobrax bench --terrains rigid,native,none --batches 16384 --steps 500 \
  --out "$OUT/bench_rigid_native.json" 2>&1 | grep -v Warn | grep '^{'

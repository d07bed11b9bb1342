#!/usr/bin/env bash
# Session 8, call B: the gradient cost with every step rematerialised (#5: rigid 1 s at batch
# 256, flat scan; 7.6x before remat), rigid/native/robot-only at 16384 (#5 goal 3x native;
# 2.6-2.8x before fold_damping and remat), the DEM throughput after the compensated (Kahan)
# update (#6; 7.3-8.1e7 before it), and the headline calibration with stop=all on the warm
# cache of call A (if the machine stayed warm), to compare with stop=best.
# Usage on the device: bash benchmarks/gpu_session8b.sh OUT
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
timeout 110 python3 -m cobrax bench --terrains rigid --batches 256 --steps 200 \
  --grad rigid --grad-batch 256 --grad-duration 1 --grad-checkpoints none \
  --out "$OUT/bench_grad_remat.json" 2>&1 | grep -v Warn | grep '^{'
timeout 100 python3 -m cobrax bench --terrains rigid,native,none --batches 16384 --steps 500 \
  --out "$OUT/bench_rigid_native.json" 2>&1 | grep -v Warn | grep '^{'
timeout 190 python3 benchmarks/bench_dem.py --out "$OUT/dem_kahan.json" 2>&1 | grep -v Warn | tail -12
timeout 120 python3 benchmarks/bench_calibrate.py --starts 256 --keep 32 --duration 5 --steps 12 \
  --tol 1e-4 --stop all --out /tmp/cal_all 2>&1 | grep -v Warn | tr '\r' '\n' | grep -v 'it/s\]$' | tail -6
mkdir -p "$OUT/cal_all"
cp /tmp/cal_all/bench_calibrate.json /tmp/cal_all/calibration.json "$OUT/cal_all/" 2>/dev/null

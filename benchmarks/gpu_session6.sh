#!/usr/bin/env bash
# Next device call (written in session 5), in order of need, each under its own limit:
# 1. DEM step profile with the batched-dot vs elementwise rotations (#6: one torque reduction
#    was 63 % of the H100 step with the dot; does the elementwise form change its layout?);
# 2. the gradient cost at a short horizon, flat scan first (#5: the 5 s sqrt case did not finish
#    in 225 s in session 5);
# 3. the full 4096-variant soil sweep (#7), passive node law.
# Usage on the device: bash benchmarks/gpu_session6.sh OUT
# (Run in session 6 with the soil sweep as a call of its own. --rotate was removed after this run:
# the elementwise form measured the same; profile_kernels.py now takes --reduce, gpu_session6b.sh.)
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
timeout 150 python3 benchmarks/profile_kernels.py --what dem --rotate dot,elementwise \
  --out "$OUT/prof" 2>&1 | grep -v Warn | grep -A6 "^=="
rm -rf "$OUT"/prof/trace_* "$OUT"/prof/hlo_*
timeout 200 python3 -m cobrax bench --terrains rigid --batches 1024 --steps 1000 --grad rigid \
  --grad-batch 256 --grad-duration 1 --grad-checkpoints none,sqrt \
  --out "$OUT/bench_grad.json" 2>&1 | grep -v Warn | tail -8
timeout 420 python3 experiments/soil_sweep.py --out "$OUT/soil_sweep_full" --no-progress 2>&1 \
  | grep -v Warn | tail -4

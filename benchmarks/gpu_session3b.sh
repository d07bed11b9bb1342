#!/usr/bin/env bash
# Device call B (session 3): DEM clump-steps/s against the neighbour capacity K (cost = a + b K)
# and the seed-case estimate at K = 13 (what K=auto picks on a settled bed), then the rigid
# gradient cost (forward vs value-and-grad, flat and sqrt checkpointing).
# Usage on the device: bash benchmarks/gpu_session3b.sh OUTDIR
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
timeout 200 python3 benchmarks/bench_dem.py --sizes 200000 --K 8,13,16,32 --no-seed \
  --out "$OUT/dem_k_gpu.json"
timeout 150 python3 benchmarks/bench_dem.py --sizes 25000,1000000 --K 13 --out "$OUT/dem_gpu.json"
timeout 230 python3 -m cobrax bench --terrains none --batches 4096 --grad rigid --grad-batch 1024 \
  --grad-duration 5 --grad-checkpoints none,sqrt --out "$OUT/bench_grad_gpu.json"

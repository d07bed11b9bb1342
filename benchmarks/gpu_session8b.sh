#!/usr/bin/env bash
# Session 8: SCM sidewinding throughput with the window fitted to the link (window: auto, 9 nodes
# for a COBRA link at 2 cm) against the old fixed 16 in the same call (#5 goal: >= 1M env-steps/s
# at batch >= 4096; 0.49M with 16), beside MJX's native contact, then the DEM throughput after
# the compensated (Kahan) update (bench_dem; session 6's 7.3-8.1e7 predates it).
# Usage on the device: bash benchmarks/gpu_session8b.sh OUT
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
timeout 150 python3 -m cobrax bench --terrains native,scm --batches 4096 --steps 1000 \
  --scm-batches 4096,8192 --scm-steps 500 --set terrain.scm.window=auto \
  --out "$OUT/bench_scm_auto.json" 2>&1 | grep -v Warn | grep '^{'
timeout 110 python3 -m cobrax bench --terrains scm --batches 4096 --steps 500 \
  --set terrain.scm.window=16 --out "$OUT/bench_scm_w16.json" 2>&1 | grep -v Warn | grep '^{'
timeout 200 python3 benchmarks/bench_dem.py --out "$OUT/dem_kahan.json" 2>&1 | grep -v Warn | tail -12

#!/usr/bin/env bash
# Device call A (session 3; one call must do, so the missing numbers in order of need):
# calibration wall time (256 starts, 5 s, SCM; #4), DEM clump-steps/s at K = 13 (K=auto on a
# settled bed) vs the old 32 (#6), SCM throughput with window slices beside the MJX native
# baseline (#5). Usage on the device: bash benchmarks/gpu_session3.sh OUTDIR
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
timeout 230 python3 benchmarks/bench_calibrate.py --starts 256 --duration 5 --steps 6 --out /tmp/cal
cp /tmp/cal/bench_calibrate.json /tmp/cal/calibration.json "$OUT/" 2>/dev/null
timeout 100 python3 benchmarks/bench_dem.py --sizes 200000 --K 13,32 --no-seed --out "$OUT/dem_k_gpu.json"
timeout 120 python3 -m cobrax bench --terrains native,scm --batches 4096 \
  --steps 1000 --scm-batches 4096 --scm-steps 500 --out "$OUT/bench_scm_gpu.json"

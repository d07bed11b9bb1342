#!/usr/bin/env bash
# Device call A (session 3): calibration wall time (256 starts, 5 s, SCM), SCM throughput with
# window slices beside the MJX native baseline, and the SCM cost-vs-grid-area profile.
# Usage on the device: bash benchmarks/gpu_session3.sh OUTDIR
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
timeout 290 python3 benchmarks/bench_calibrate.py --starts 256 --duration 5 --steps 6 --out /tmp/cal
cp /tmp/cal/bench_calibrate.json "$OUT/" 2>/dev/null
timeout 170 python3 -m cobrax bench --terrains native,scm --batches 4096 \
  --steps 1000 --scm-batches 1024,4096 --scm-steps 500 --out "$OUT/bench_scm_gpu.json"
timeout 100 python3 benchmarks/profile_scm.py --batch 1024 --steps 100 --out "$OUT/profile_scm"

#!/usr/bin/env bash
# Device call A (session 3): SCM throughput with window slices beside the MJX native baseline,
# the SCM cost-vs-grid-area profile, and the rigid gradient cost on the GPU.
# Usage on the device: bash benchmarks/gpu_session3.sh OUTDIR
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
timeout 200 python3 -m cobrax bench --terrains native,scm --batches 4096 \
  --steps 1000 --scm-batches 1024,4096 --scm-steps 500 --out "$OUT/bench_scm_gpu.json"
timeout 150 python3 benchmarks/profile_scm.py --batch 1024 --steps 100 --out "$OUT/profile_scm"
timeout 200 python3 -m cobrax bench --terrains none --batches 4096 --grad rigid --grad-batch 1024 \
  --grad-duration 5 --grad-checkpoints none,sqrt --out "$OUT/bench_grad_gpu.json"

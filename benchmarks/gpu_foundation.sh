#!/usr/bin/env bash
# One device call: rollout env-steps/s (no ground / rigid / compliant / SCM / MJX native) and the
# synthetic SCM benchmark. Usage on the device: bash benchmarks/gpu_foundation.sh OUTDIR
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 benchmarks/bench_rollout.py --batches 4096,16384 --steps 1000 --terrains none,rigid,compliant,native --out $OUT/rollout_gpu.json 2>&1 | grep -v warp
python3 benchmarks/bench_rollout.py --batches 1024,4096 --steps 1000 --terrains scm --out $OUT/rollout_scm_gpu.json 2>&1 | grep -v warp
python3 benchmarks/bench_scm.py --out $OUT/scm_gpu.json 2>&1 | grep -v warp | tail -15

#!/usr/bin/env bash
# One device call: rollout env-steps/s (rigid / compliant / SCM / MJX native, one process), the
# gradient cost and the calibration wall time. Usage on the device: bash benchmarks/gpu_foundation.sh OUTDIR
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -m cobrax bench --terrains rigid,native,compliant,scm --batches 1,1024,4096,16384 \
  --steps 1000 --scm-batches 1024,4096 --scm-steps 500 --out "$OUT/bench_throughput_gpu.json"
python3 -m cobrax bench --terrains none --batches 4096 --grad rigid --grad-batch 1024 \
  --grad-duration 5 --grad-checkpoints none,sqrt --out "$OUT/bench_grad_gpu.json"
python3 benchmarks/bench_calibrate.py --starts 256 --duration 5 --steps 6 --out "$OUT/calibrate"
python3 benchmarks/profile_scm.py --batch 1024 --steps 100 --out "$OUT/profile_scm"

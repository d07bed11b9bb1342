#!/usr/bin/env bash
# Device call B (session 3): calibration wall time (256 starts, 5 s, SCM) and the smoothed-gradient
# gait optimisation (medium mode) on the GPU. Usage on the device: bash benchmarks/gpu_session3b.sh OUTDIR
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
timeout 300 python3 benchmarks/bench_calibrate.py --starts 256 --duration 5 --steps 6 --out /tmp/cal
cp /tmp/cal/bench_calibrate.json /tmp/cal/calibration.json "$OUT/" 2>/dev/null
timeout 270 python3 experiments/optimize_gait_scm.py --mode medium --gradient smoothed --pairs 16 \
  --steps 20 --jax-cache '' --out /tmp/gait
for f in gait_opt.json learning_curve.png optimized_gait.yaml; do cp /tmp/gait/$f "$OUT/gait_$f"; done

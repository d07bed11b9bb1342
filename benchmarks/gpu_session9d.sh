#!/usr/bin/env bash
# Session 9, the last try with the device budget left (~640 s after refusals): the headline
# calibration only (#4: 256 starts screened to 32, 5 s, at most 12 LM iterations, tol 1e-4,
# stop=settled; with tie_to, the multi-start intervals and each recorded sample fitted at its
# own time), cold and then on the warm compile cache.
# Usage on the device: bash benchmarks/gpu_session9d.sh OUT
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
for run in cal_cold:200 cal_warm:130; do
  name=${run%%:*}
  timeout "${run##*:}" python3 benchmarks/bench_calibrate.py --starts 256 --keep 32 --duration 5 \
    --steps 12 --tol 1e-4 --stop settled --jacobian tangent --out "/tmp/$name" 2>&1 | grep -v Warn | tr '\r' '\n' \
    | grep -v 'it/s\]$' | tail -3
  mkdir -p "$OUT/$name"
  cp "/tmp/$name/bench_calibrate.json" "/tmp/$name/calibration.json" "$OUT/$name/" 2>/dev/null
done

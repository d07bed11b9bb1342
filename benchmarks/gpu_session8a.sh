#!/usr/bin/env bash
# Session 8, call A (the goals first): the headline calibration (#4: 256 starts screened to 32,
# 5 s, at most 12 LM iterations, tol 1e-4, run-level rule stop=best) cold and then with a warm
# compile cache (the goal's setting: a repeated calibration job), on the fitted SCM window
# (window: auto); then SCM sidewinding throughput at 4096 with window auto against the old fixed
# 16 in the same call (#5 goal >= 1M env-steps/s; 0.49M with 16), MJX native contact beside it.
# Usage on the device: bash benchmarks/gpu_session8a.sh OUT
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
cal() {  # name timeout extra...
  local name=$1 t=$2
  shift 2
  timeout "$t" python3 benchmarks/bench_calibrate.py --starts 256 --keep 32 --duration 5 \
    --steps 12 --tol 1e-4 --stop best --out "/tmp/$name" "$@" 2>&1 | grep -v Warn | tr '\r' '\n' \
    | grep -v 'it/s\]$' | tail -6
  mkdir -p "$OUT/$name"
  cp "/tmp/$name/bench_calibrate.json" "/tmp/$name/calibration.json" "$OUT/$name/" 2>/dev/null
}
cal cal_best_cold 170
cal cal_best_warm 110
timeout 140 python3 -m cobrax bench --terrains native,scm --batches 4096 --steps 1000 \
  --scm-steps 500 --set terrain.scm.window=auto \
  --out "$OUT/bench_scm_auto.json" 2>&1 | grep -v Warn | grep '^{'
timeout 100 python3 -m cobrax bench --terrains scm --batches 4096 --steps 500 \
  --set terrain.scm.window=16 --out "$OUT/bench_scm_w16.json" 2>&1 | grep -v Warn | grep '^{'

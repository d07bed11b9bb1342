#!/usr/bin/env bash
# Session 9, call B: the headline calibration (#4: 256 starts screened to 32, 5 s, at most 12 LM
# iterations, tol 1e-4, stop=best) with tie_to's shorter tracing (session 8, CPU: 12.1 -> 5-6 s)
# and the multi-start 2-sigma intervals, cold and then on a warm compile cache, under the XLA
# flags given as $2 (empty: defaults; call A measured the command-buffer variants).
# Usage on the device: bash benchmarks/gpu_session9b.sh OUT "FLAGS"
set -u
OUT=${1:-benchmarks/results}
export XLA_FLAGS=${2:-}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
echo "XLA_FLAGS=$XLA_FLAGS"
cal() {  # name timeout extra...
  local name=$1 t=$2
  shift 2
  timeout "$t" python3 benchmarks/bench_calibrate.py --starts 256 --keep 32 --duration 5 \
    --steps 12 --tol 1e-4 --stop best --out "/tmp/$name" "$@" 2>&1 | grep -v Warn | tr '\r' '\n' \
    | grep -v 'it/s\]$' | tail -4
  mkdir -p "$OUT/$name"
  cp "/tmp/$name/bench_calibrate.json" "/tmp/$name/calibration.json" "$OUT/$name/" 2>/dev/null
}
cal cal_cold 200
cal cal_warm 130

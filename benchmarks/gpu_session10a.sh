#!/usr/bin/env bash
# Session 10, one call of ~540 s: gpu_session9c.sh's headline calibration (cold, warm), the 5 s
# value-and-gradient cost (rigid, batch 256), and the Jacobian with XLA while loops as CUDA graphs
# (no default-flag Jacobian: the calibration's per-iteration times are its baseline). What 9c said:
# of machines): the headline calibration (#4: 256 starts screened to 32, 5 s, at most 12 LM
# iterations, tol 1e-4, stop=settled (new: the lowest loss fell < 1 chi2 unit in 3 iterations); with tie_to's shorter tracing and the multi-start 2-sigma
# intervals) cold, then on the warm compile cache; then one 5 s Jacobian (32 starts, the LM's
# per-iteration work) timed by benchmarks/bench_jacobian.py on the default flags (its program is
# the calibration's: a cache hit), with XLA while loops as CUDA graphs (command buffer
# +WHILE,+CONDITIONAL) and in float64.
# Usage on the device: bash benchmarks/gpu_session9c.sh OUT
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
cal() {  # name timeout extra...
  local name=$1 t=$2
  shift 2
  timeout "$t" python3 benchmarks/bench_calibrate.py --starts 256 --keep 32 --duration 5 \
    --steps 12 --tol 1e-4 --stop settled --out "/tmp/$name" "$@" 2>&1 | grep -v Warn | tr '\r' '\n' \
    | grep -v 'it/s\]$' | tail -3
  mkdir -p "$OUT/$name"
  cp "/tmp/$name/bench_calibrate.json" "/tmp/$name/calibration.json" "$OUT/$name/" 2>/dev/null
}
jb() {  # name timeout flags args...
  local name=$1 t=$2 flags=$3
  shift 3
  XLA_FLAGS="$flags" timeout "$t" python3 benchmarks/bench_jacobian.py --duration 5 \
    --starts 32 --out "$OUT/jac_$name.json" "$@" 2>&1 | grep -v Warn | grep "^{\|Error" | tail -3
}
cal cal_cold 190
cal cal_warm 120
timeout 130 python3 -m cobrax bench --terrains rigid --batches 256 --steps 200 \
  --grad rigid --grad-batch 256 --grad-duration 5 --grad-checkpoints none \
  --out "$OUT/bench_grad_5s.json" 2>&1 | grep -v Warn | grep '^{'
jb cbwhile 90 "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" --repeats 2

# Shared by the headline device scripts (gpu_session9c.sh, 9d.sh, 10a.sh, 11a.sh): environment,
# card line, and the two timed runs. Source it with OUT set: . benchmarks/gpu_headline_lib.sh
# cal NAME TIMEOUT [bench_calibrate args...]: the headline calibration (256 starts screened to
#   32, 5 s, at most 12 LM iterations, tol 1e-4, stop=settled) into $OUT/NAME/
# jb NAME TIMEOUT XLA_FLAGS [bench_jacobian args...]: one 5 s Jacobian of 32 starts into
#   $OUT/jac_NAME.json
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
cal() {  # name timeout extra...
  local name=$1 t=$2
  shift 2
  mkdir -p "$OUT/$name"
  # jax's debug log of each program's trace, lowering and (cached) compile times -> phases.txt
  JAX_DEBUG_LOG_MODULES=jax._src.dispatch,jax._src.compiler timeout "$t" python3 \
    benchmarks/bench_calibrate.py --starts 256 --keep 32 --duration 5 --steps 12 --tol 1e-4 \
    --stop settled --out "/tmp/$name" "$@" 2>&1 | grep -v Warn | tr '\r' '\n' \
    | grep -v 'it/s\]$' > "/tmp/$name.log"
  grep -v '^DEBUG' "/tmp/$name.log" | tail -3
  grep '^DEBUG' "/tmp/$name.log" | grep 'Finished\|cache hit\|Writing' \
    | grep -v ' in 0\.[0-9]* sec' | sed 's/^DEBUG:jax._src.//' | cut -c1-160 > "$OUT/$name/phases.txt"
  cp "/tmp/$name/bench_calibrate.json" "/tmp/$name/calibration.json" "$OUT/$name/" 2>/dev/null
}
jb() {  # name timeout flags args...
  local name=$1 t=$2 flags=$3
  shift 3
  XLA_FLAGS="$flags" timeout "$t" python3 benchmarks/bench_jacobian.py --duration 5 \
    --starts 32 --out "$OUT/jac_$name.json" "$@" 2>&1 | grep -v Warn | grep "^{\|Error" | tail -3
}

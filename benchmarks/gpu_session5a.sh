#!/usr/bin/env bash
# Device call (session 5, first), the open measurements in order of need, each under its own
# time limit: SCM per-node index windows at batch 4096 (#5; slices gave 282k env-steps/s on the
# H100 in session 4), the 256-start calibration screened to the 32 best (#4) run twice with a
# persistent XLA compilation cache (cold: compile included; warm: a repeated job), then the
# kernel-level profile of the DEM step (#6). Usage on the device: bash benchmarks/gpu_session5a.sh OUT
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
timeout 90 python3 -m cobrax bench --terrains scm --batches 4096 --scm-batches 4096 \
  --scm-steps 500 --set terrain.scm.window_transfer=index --out "$OUT/bench_scm_index.json" \
  2>&1 | grep '"terrain"'
for run in cold warm; do
  lim=170; [ $run = warm ] && lim=120
  timeout $lim python3 benchmarks/bench_calibrate.py --starts 256 --keep 32 --duration 5 --steps 10 \
    --out /tmp/cal_$run 2>&1 | grep -v Warn | tr '\r' '\n' | grep -v 'it/s\]$' | tail -6
  mkdir -p "$OUT/cal_$run"
  cp /tmp/cal_$run/bench_calibrate.json /tmp/cal_$run/calibration.json /tmp/cal_$run/fit.png \
    "$OUT/cal_$run/" 2>/dev/null
done
timeout 90 python3 benchmarks/profile_kernels.py --what dem --out "$OUT/prof" 2>&1 | grep -v Warn
rm -rf "$OUT"/prof/trace_*

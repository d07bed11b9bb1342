#!/usr/bin/env bash
# Device call (session 5, first), the open measurements in order of need, each under its own
# time limit: SCM per-node index windows at batch 4096 (#5; slices gave 282k env-steps/s on the
# H100 in session 4), the 256-start calibration screened to the 32 best (#4; cold: compile
# included, with a persistent XLA compilation cache), the kernel-level profiles of the DEM step
# (#6) and of the SCM step at 4096 (#5), then the same calibration again (warm cache: a repeated
# job). Usage on the device: bash benchmarks/gpu_session5a.sh OUT
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
timeout 90 python3 -m cobrax bench --terrains scm --batches 4096 --scm-batches 4096 \
  --scm-steps 500 --set terrain.scm.window_transfer=index --out "$OUT/bench_scm_index.json" \
  2>&1 | grep '"terrain"'
cal() {
  timeout $2 python3 benchmarks/bench_calibrate.py --starts 256 --keep 32 --duration 5 --steps 10 \
    --out /tmp/cal_$1 2>&1 | grep -v Warn | tr '\r' '\n' | grep -v 'it/s\]$' | tail -6
  mkdir -p "$OUT/cal_$1"
  cp /tmp/cal_$1/bench_calibrate.json /tmp/cal_$1/calibration.json /tmp/cal_$1/fit.png \
    "$OUT/cal_$1/" 2>/dev/null
}
cal cold 170
timeout 150 python3 benchmarks/profile_kernels.py --what dem,scm --out "$OUT/prof" 2>&1 | grep -v Warn
rm -rf "$OUT"/prof/trace_*
cal warm 110

#!/usr/bin/env bash
# Device call (session 4), the open measurements in order of need, each under its own time limit:
# SCM window transfers side by side (index vs slice, batch 4096; #5), a kernel-level profile of
# the 256-start calibration screened to the 32 best (#4, with its report), then a kernel-level
# profile of the DEM step (#6: 7.8 ms/step at 185k clumps whatever K). Usage on the device: bash benchmarks/gpu_session4.sh OUTDIR
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
for tr in index slice; do
  timeout 100 python3 -m cobrax bench --terrains scm --batches 4096 --scm-batches 4096 \
    --scm-steps 500 --set terrain.scm.window_transfer=$tr --out "$OUT/bench_scm_$tr.json" \
    2>&1 | grep '"terrain"'
done
timeout 200 python3 benchmarks/bench_calibrate.py --starts 256 --keep 32 --duration 5 --steps 10 \
  --out /tmp/cal 2>&1 | grep -v Warn | tr '\r' '\n' | grep -v 'it/s\]$' | tail -15
cp /tmp/cal/bench_calibrate.json /tmp/cal/calibration.json /tmp/cal/fit.png "$OUT/" 2>/dev/null
timeout 90 python3 benchmarks/profile_kernels.py --what dem --out "$OUT/prof" 2>&1 | grep -v Warn
rm -rf "$OUT"/prof/trace_*

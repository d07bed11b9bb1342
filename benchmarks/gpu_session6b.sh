#!/usr/bin/env bash
# Session 6, second device call (#6; rerun after the component-first rewrite): profile the three DEMModel.reduce forms of the slot/sphere
# force and torque sums (185k clumps, K = 13), then time the fastest at 25k/200k/1M clumps and
# the seed case with bench_dem.py.   Usage on the device: bash benchmarks/gpu_session6b.sh OUT
set -u
OUT=${1:-benchmarks/results}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
timeout 240 python3 benchmarks/profile_kernels.py --what dem --reduce fused,rows,flat \
  --out "$OUT/prof" 2>&1 | grep -v Warn | grep -A8 "^=="
rm -rf "$OUT"/prof/trace_*
BEST=$(python3 - "$OUT/prof" <<'PY'
import json, sys, os
w = {}
for f in ("fused", "rows", "flat"):
    p = os.path.join(sys.argv[1], f"kernels_dem_{f}.json")
    if os.path.exists(p):
        w[f] = json.load(open(p))["wall_s_untraced"]
print(min(w, key=w.get) if w else "fused")
PY
)
echo "fastest reduce form: $BEST"
timeout 300 python3 benchmarks/bench_dem.py --K 13 --reduce "$BEST" \
  --out "$OUT/dem_h100_reduce_$BEST.json" 2>&1 | grep -v Warn | tail -8

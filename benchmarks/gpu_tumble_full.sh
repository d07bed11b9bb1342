#!/usr/bin/env bash
# The seed's DEM tumbling case end to end in the full mode of experiments/tumbling_terrains.py
# (issues 6 and 7: configs/tumble_dem.yaml, 24 deg, 23k clumps, dt 5e-6, forces logged at 200 FPS),
# over several device calls. Each call resumes from the checkpoint the last one left in
# runs/tumble_full (git-ignored; carry it into the next call) and stops with a new checkpoint
# after MAX_WALL s (exit code 3 while unfinished). The run ends at 14 s of drive or once the axle
# is within simulation.stop_before_end (0.3 m) of the end wall. The whole run directory comes back
# as OUT/tumble_full.tgz.part-* (15 MiB pieces); here: `cat OUT/tumble_full.tgz.part-* | tar xzf -
# -C runs`. OUT/summary.json is the DEM run's summary after this call (wall time summed over calls).
#   Usage on the device: bash benchmarks/gpu_tumble_full.sh OUT [MAX_WALL_S]
set -u
OUT=${1:-/tmp/tumble_full_out}
WALL=${2:-480}
RUN=runs/tumble_full
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
mkdir -p "$RUN" "$OUT"
ls -la "$RUN/tumbling_runs" "$RUN/tumbling_runs/dem" 2>/dev/null
/usr/bin/time -f "call wall %e s" python3 experiments/tumbling_terrains.py --terrains dem \
  --out "$RUN" --max-wall "$WALL" 2>&1 | grep -v Warn | tail -20
python3 - "$RUN/tumbling_runs/dem/summary.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
s.pop("config")
print(json.dumps(s))
PY
cp "$RUN/tumbling_runs/dem/summary.json" "$OUT/summary.json"
tar czf - -C runs tumble_full | split -b 15M - "$OUT/tumble_full.tgz.part-"
ls -la "$OUT"

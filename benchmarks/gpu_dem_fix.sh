#!/usr/bin/env bash
# Session 7: the seed DEM case after compensated integration (cobrax.dem.simulate.kahan_add):
# a fresh bed (does it settle now? before: still 0.16 m/s after 2 s), then the wheel for a short
# drive (before: the bed crept at 3 cm/s and the wheel out-ran omega*r, slip -0.75..-0.87), and
# the bed-motion report. The run comes back as OUT/seed_fix.tgz.part-*.
# Usage on the device: bash benchmarks/gpu_dem_fix.sh OUT [DURATION_S] [MAX_WALL_S]
set -u
OUT=${1:-/tmp/dem_fix_out}
DUR=${2:-1.5}
WALL=${3:-400}
RUN=runs/seed_fix
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
mkdir -p "$RUN" "$OUT"
/usr/bin/time -f "tumble wall %e s" python3 -m cobrax tumble configs/tumble_dem.yaml --out "$RUN" \
  --quiet --duration "$DUR" --set bed.cache="$RUN/bed.npz" --set output.snapshot_every=0.5 \
  --max-wall "$WALL" 2>&1 | grep -v Warn | grep -v '^ \|^{\|^}' | tail -5
python3 -c "import json; s=json.load(open('$RUN/summary.json')); s.pop('config'); print(json.dumps(s))"
python3 benchmarks/dem_bed_motion.py "$RUN" --json "$RUN/bed_motion.json" 2>&1 | grep -v Warn
tar czf - -C runs seed_fix | split -b 15M - "$OUT/seed_fix.tgz.part-"
ls -la "$OUT"

#!/usr/bin/env bash
# R6 study for a later device call (issue 6/7; written in session 7, NOT YET RUN): does the wheel
# on the seed's DEM slope descend slower than omega*r with finer grains? Two short runs
# on a 2 x 0.6 m slice of the seed domain (configs/tumble_dem.yaml otherwise; settle, 0.5 s drop,
# then the drive), each bounded by --max-wall, each printing its summary and bed motion:
#   a) seed grains (scale 0.02, 5,256 clumps in the lattice), as the full-scale run (slip -3.0);
#   b) half-size grains (scale 0.01, fill 0.4 m: 33,075 clumps, R_wheel/d = 10), as DEM.md 3.7
#      step 10 asks (on the CPU half-size grains moved the slip to -0.27).
# (A higher rolling resistance is not in it: on the small CPU bed C_rr 0.05 / 0.2 / 0.5 gave slip
# -0.75 / -1.04 / -0.51, no change of sign.) Estimated at ~5e7 clump-steps/s: a) 110 s, b) 370 s
# with compile. Usage on the device: bash benchmarks/gpu_r6_study.sh OUT
set -u
OUT=${1:-/tmp/r6_out}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
mkdir -p "$OUT"
SLICE=(--set domain.length=2.0 --set domain.width=0.6 --set output.snapshot_every=0.5)
run() {  # name duration max_wall extra --set args...
  local name=$1 dur=$2 wall=$3
  shift 3
  local dir=runs/r6_$name
  mkdir -p "$dir"
  python3 -m cobrax tumble configs/tumble_dem.yaml --out "$dir" --quiet --duration "$dur" \
    --max-wall "$wall" "${SLICE[@]}" --set bed.cache="$dir/bed.npz" "$@" 2>&1 \
    | grep -v Warn | grep -v '^ \|^{\|^}' | tail -3
  python3 -c "import json; s=json.load(open('$dir/summary.json')); s.pop('config'); print('$name', json.dumps(s))"
  python3 benchmarks/dem_bed_motion.py "$dir" --json "$dir/bed_motion.json" 2>&1 | grep -v Warn
  mkdir -p "$OUT/$name"
  cp "$dir/summary.json" "$dir/bed_motion.json" "$OUT/$name/"  # 2 files a run: 8 at most come back
}
run seed_grains 1.5 100
run half_grains 1.5 340 --set grains.scale=0.01 --set bed.fill_height=0.4

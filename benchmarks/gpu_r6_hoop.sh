#!/usr/bin/env bash
# R6 with the hollow hoop of links (session 16; NOT YET RUN): on the CPU the hoop (wheel.sides 12,
# wheel.link_radius 0.04) dug in 2-4.6 cm and brought the slip to -0.12 on half-size grains
# (docs/results/r6_dem_diagnosis.md). Two GPU runs, each bounded by --max-wall:
#   a) the deep half-size-grain bed of session 16 (1.2 x 0.4 m, fill 0.3 m: ~10k clumps, R/d = 10),
#      hoop, 2 s drive (~160 s on an H100 with bed preparation);
#   b) the seed bed at full scale (configs/tumble_dem.yaml, 23k clumps), hoop, 2 s drive (~330 s
#      with the bed's ~100 s of settling).
# Usage on the device: [FINE_WALL=S] [SEED_WALL=S] bash benchmarks/gpu_r6_hoop.sh OUT  (each run's --max-wall)
set -u
OUT=${1:-/tmp/r6_hoop_out}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
HOOP=(--set wheel.sides=12 --set wheel.link_radius=0.04 --set output.fps=20)
run() {  # name duration max_wall extra --set args...
  local name=$1 dur=$2 wall=$3
  shift 3
  local dir=runs/r6_$name
  mkdir -p "$dir" "$OUT/$name"
  python3 -m cobrax tumble configs/tumble_dem.yaml --out "$dir" --quiet --duration "$dur" \
    --max-wall "$wall" "${HOOP[@]}" --set bed.cache="$dir/bed.npz" "$@" 2>&1 | grep -v Warn \
    | tail -2
  python3 -c "import json; s=json.load(open('$dir/summary.json')); s.pop('config'); print('$name', json.dumps(s))"
  cp "$dir/summary.json" "$dir/log.csv" "$OUT/$name/"
}
run fine_deep_hoop 2.0 "${FINE_WALL:-200}" --set domain.length=1.2 --set domain.width=0.4 \
  --set grains.scale=0.01 --set bed.fill_height=0.3 --set bed.settle_time=1.2 \
  --set wheel.x0=0.35 --set simulation.stop_before_end=0.25 --set output.snapshot_every=0.5
# the seed bed settled in session 16 (runs/beds/tumble_dem_seed.npz, 0.7 MB: carry runs/beds to
# skip its ~100 s of settling; without it the bed is prepared again)
[ "${SEED_WALL:-330}" = 0 ] && exit 0  # SEED_WALL=0: the fine-bed run only
run seed_hoop 2.0 "${SEED_WALL:-330}" --set output.snapshot_every=1.0 --set bed.cache=runs/beds/tumble_dem_seed.npz

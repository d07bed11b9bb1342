#!/usr/bin/env bash
# The seed's DEM tumbling case end to end (issue 6/7: configs/tumble_dem.yaml, 24°, 14 s), run
# over several device calls: each call resumes from the checkpoint the last one left and stops
# (with a new checkpoint) after --max-wall seconds. The settled bed and the run directory travel
# in runs/seed_case (git-ignored): after each call copy the returned OUT/seed_case back there and
# pass it in the next call's carry.
#   Usage on the device: bash benchmarks/gpu_seed_case.sh OUT [MAX_WALL_S]
set -u
OUT=${1:-runs}
WALL=${2:-480}
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
mkdir -p "$OUT/seed_case"
[ -d runs/seed_case ] && [ "$OUT" != runs ] && cp -r runs/seed_case/. "$OUT/seed_case/"
ls "$OUT/seed_case"
python3 -m cobrax tumble configs/tumble_dem.yaml --out "$OUT/seed_case" --quiet \
  --set bed.cache="$OUT/seed_case/bed.npz" --max-wall "$WALL" 2>&1 | grep -v Warn | tail -30

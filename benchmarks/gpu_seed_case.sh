#!/usr/bin/env bash
# The seed's DEM tumbling case end to end (issue 6/7: configs/tumble_dem.yaml, 24°, 14 s), run
# over several device calls: each call resumes from the checkpoint the last one left and stops
# (with a new checkpoint) after --max-wall seconds. The run directory (settled bed, checkpoint,
# log, snapshots) lives in runs/seed_case (git-ignored): a warm machine keeps it between calls;
# for a cold one carry it (the compressed checkpoint of the 23k-clump bed is ~4.5 MB, so it
# fits beside .whl in the 64 MiB a call carries). The whole directory comes back as OUT/seed_case.tgz.part-* (15 MiB
# pieces, under the transfer limits): here, `cat OUT/seed_case.tgz.part-* | tar xzf - -C runs`.
#   Usage on the device: bash benchmarks/gpu_seed_case.sh OUT [MAX_WALL_S]
set -u
OUT=${1:-/tmp/seed_case_out}
WALL=${2:-480}
RUN=runs/seed_case
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
mkdir -p "$RUN" "$OUT"
ls "$RUN"
/usr/bin/time -f "tumble wall %e s" python3 -m cobrax tumble configs/tumble_dem.yaml --out "$RUN" \
  --quiet --set bed.cache="$RUN/bed.npz" --max-wall "$WALL" 2>&1 | grep -v Warn | tail -40
tar czf - -C runs seed_case | split -b 15M - "$OUT/seed_case.tgz.part-"
ls -la "$OUT"

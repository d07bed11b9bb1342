#!/usr/bin/env bash
# Session 9, the last try with the device budget left (~640 s after refusals): the headline
# calibration only (#4: 256 starts screened to 32, 5 s, at most 12 LM iterations, tol 1e-4,
# stop=settled; with tie_to, the multi-start intervals and each recorded sample fitted at its
# own time), cold and then on the warm compile cache.
# Usage on the device: bash benchmarks/gpu_session9d.sh OUT
set -u
OUT=${1:-benchmarks/results}
. "$(dirname "$0")/gpu_headline_lib.sh"
cal cal_cold 200 --jacobian tangent
cal cal_warm 130 --jacobian tangent

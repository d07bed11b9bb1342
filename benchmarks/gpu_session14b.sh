#!/usr/bin/env bash
# Session 14, the short call (<= 290 s): the headline calibration with the secant Jacobian pruned
# to 16 starts after 3 LM iterations, cold then warm. Its timing has the 32-start iterations
# (before the pruning) and the 16-start ones. gpu_session14a.sh adds the unpruned warm run.
# Usage on the device: bash benchmarks/gpu_session14b.sh OUT
set -u
OUT=${1:-benchmarks/results}
. "$(dirname "$0")/gpu_headline_lib.sh"
cal prune16_cold 170 --jacobian secant --prune-to 16 --prune-after 3
cal prune16_warm 110 --jacobian secant --prune-to 16 --prune-after 3

#!/usr/bin/env bash
# Session 14 (<= 420 s): the headline calibration with the secant Jacobian (the default on SCM),
# cold then warm (decides issue 4), then warm again pruned to 16 starts after 3 LM iterations
# (the lever of session 13's note; its 16-start program compiles during the first iterations).
# Usage on the device: bash benchmarks/gpu_session14a.sh OUT
set -u
OUT=${1:-benchmarks/results}
. "$(dirname "$0")/gpu_headline_lib.sh"
cal sec_cold 170 --jacobian secant
cal sec_warm 110 --jacobian secant
cal prune16_warm 110 --jacobian secant --prune-to 16 --prune-after 3

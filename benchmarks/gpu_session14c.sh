#!/usr/bin/env bash
# Session 14, the shortest call (<= 190 s): the headline calibration, secant, pruned to 16
# starts after 3 LM iterations, cold only (its timing has the 32- and 16-start iterations and
# phases.txt the compile and trace times, from which the warm run follows).
# Usage on the device: bash benchmarks/gpu_session14c.sh OUT
set -u
OUT=${1:-benchmarks/results}
. "$(dirname "$0")/gpu_headline_lib.sh"
cal prune16_cold 170 --jacobian secant --prune-to 16 --prune-after 3

#!/usr/bin/env bash
# Session 13, the shortest call that decides issue 4 (<= 290 s): the headline calibration with the
# secant Jacobian (the default on SCM), cold, then warm. gpu_session13a.sh adds --keep 16 and
# --jacobian onesided.
# Usage on the device: bash benchmarks/gpu_session13b.sh OUT
set -u
OUT=${1:-benchmarks/results}
. "$(dirname "$0")/gpu_headline_lib.sh"
cal sec_cold 170 --jacobian secant
cal sec_warm 110 --jacobian secant

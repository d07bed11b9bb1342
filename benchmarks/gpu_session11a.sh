#!/usr/bin/env bash
# Session 11, one call of ~340 s (issue 4): the headline calibration (256 starts screened to 32,
# 5 s, at most 12 LM iterations, tol 1e-4, stop=settled) with the Jacobian by central
# differences (--jacobian secant, step 0.05), cold, then on the warm compile cache. The tangent
# baseline is this session's gpu_session10a.sh run (H200): 82.8 s cold, 57.9 s warm, 21 and
# 39 chi2 units above the truth's loss.
# Usage on the device: bash benchmarks/gpu_session11a.sh OUT
set -u
OUT=${1:-benchmarks/results}
. "$(dirname "$0")/gpu_headline_lib.sh"
cal sec_cold 200 --jacobian secant
cal sec_warm 130 --jacobian secant

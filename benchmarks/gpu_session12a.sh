#!/usr/bin/env bash
# Session 12, one call of <= 560 s (issue 4): the headline calibration (256 starts screened to
# 32, 5 s, at most 12 LM iterations, tol 1e-4, stop=settled) with the Jacobian by central
# differences (--jacobian secant, step 0.05; 11 forward worlds per start), cold, then warm;
# then the same screened to 16 starts (half the secant worlds), and the tangent baseline on the
# same card (session 11, H200: 82.8 s cold, 57.9 s warm, 21/39 chi2 units above the truth).
# Usage on the device: bash benchmarks/gpu_session12a.sh OUT
set -u
OUT=${1:-benchmarks/results}
. "$(dirname "$0")/gpu_headline_lib.sh"
cal sec_cold 190 --jacobian secant
cal sec_warm 130 --jacobian secant
cal sec16_warm 100 --jacobian secant --keep 16
cal tan_warm 130 --jacobian tangent

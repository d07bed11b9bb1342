#!/usr/bin/env bash
# Session 13, one call of <= 560 s (issue 4): the headline calibration (256 starts screened to
# 32, 5 s, at most 12 LM iterations, tol 1e-4, stop=settled) with the Jacobian by central
# differences (--jacobian secant: 11 forward worlds per start, the default on SCM), cold then
# warm; the same screened to 16 starts (half the worlds); then one-sided differences
# (--jacobian onesided: 6 worlds per start, the covariance still central; its program is not
# cached yet, so it compiles during the screening).
# Usage on the device: bash benchmarks/gpu_session13a.sh OUT
set -u
OUT=${1:-benchmarks/results}
. "$(dirname "$0")/gpu_headline_lib.sh"
cal sec_cold 190 --jacobian secant
cal sec_warm 120 --jacobian secant
cal sec16_warm 90 --jacobian secant --keep 16
cal one_cold 150 --jacobian onesided

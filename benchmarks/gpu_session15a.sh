#!/usr/bin/env bash
# Session 15's follow-up (<= 450 s): the 2 sigma coverage of the secant headline over noise
# seeds. Session 15 ran seed 1 only (truth just outside the K_phi and n intervals at 2 mm);
# seeds 2-4 at 2 mm noise, warm after the first (the programs do not depend on the noise).
# Usage on the device: bash benchmarks/gpu_session15a.sh OUT
set -u
OUT=${1:-benchmarks/results}
. "$(dirname "$0")/gpu_headline_lib.sh"
cal seed2 170 --jacobian secant --noise-seed 2
cal seed3 110 --jacobian secant --noise-seed 3
cal seed4 110 --jacobian secant --noise-seed 4

#!/usr/bin/env bash
# Session 9, one call for what matters most if only one call runs (9a was refused for lack
# of machines): the headline calibration (#4: 256 starts screened to 32, 5 s, at most 12 LM
# iterations, tol 1e-4, stop=settled (new: the lowest loss fell < 1 chi2 unit in 3 iterations); with tie_to's shorter tracing and the multi-start 2-sigma
# intervals) cold, then on the warm compile cache; then one 5 s Jacobian (32 starts, the LM's
# per-iteration work) timed by benchmarks/bench_jacobian.py on the default flags (its program is
# the calibration's: a cache hit), with XLA while loops as CUDA graphs (command buffer
# +WHILE,+CONDITIONAL) and in float64.
# Usage on the device: bash benchmarks/gpu_session9c.sh OUT
set -u
OUT=${1:-benchmarks/results}
. "$(dirname "$0")/gpu_headline_lib.sh"
cal cal_cold 190 --jacobian tangent
cal cal_warm 120 --jacobian tangent
jb default 90 "" --repeats 2
jb cbwhile 90 "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" --repeats 1
jb f64 90 "" --repeats 1 --dtype float64

#!/usr/bin/env bash
# Session 10, one call of ~540 s (issues 4 and 5): the headline calibration (256 starts screened
# to 32, 5 s, at most 12 LM iterations, tol 1e-4, stop=settled) cold, then on the warm compile
# cache; the 5 s value-and-gradient cost (rigid, batch 256); and one 5 s Jacobian (32 starts)
# with XLA while loops as CUDA graphs (command buffer +WHILE,+CONDITIONAL). No default-flag
# Jacobian: the calibration's per-iteration times are its baseline. gpu_session9c.sh with the
# gradient in place of its default and float64 Jacobians.
# Usage on the device: bash benchmarks/gpu_session10a.sh OUT
set -u
OUT=${1:-benchmarks/results}
. "$(dirname "$0")/gpu_headline_lib.sh"
cal cal_cold 190 --jacobian tangent
cal cal_warm 120 --jacobian tangent
timeout 130 python3 -m cobrax bench --terrains rigid --batches 256 --steps 200 \
  --grad rigid --grad-batch 256 --grad-duration 5 --grad-checkpoints none \
  --out "$OUT/bench_grad_5s.json" 2>&1 | grep -v Warn | grep '^{'
jb cbwhile 90 "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" --repeats 2

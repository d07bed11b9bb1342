"""Env-steps/s of the COBRA rollout on rigid / compliant / SCM ground beside MJX's own contact.

A thin wrapper of ``cobrax bench`` (:mod:`cobrax.bench`), kept for scripts that call it:

    python benchmarks/bench_rollout.py --batches 1,64 --steps 500                  # CPU
    python benchmarks/bench_rollout.py --batches 1,1024,4096,16384 --steps 1000    # GPU
    python benchmarks/bench_rollout.py --terrains scm --batches 1024,4096 --steps 500

Every option of ``cobrax bench`` is accepted (``python -m cobrax bench --help``).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from cobrax.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))

"""Process-wide JAX settings that cobrax needs *before* JAX initialises a backend.

* ``--xla_cpu_use_fusion_emitters=false``: XLA's CPU fusion emitters (jax >= 0.7) generate code
  that makes a vmapped ``mjx.step`` about 1000x slower per world on CPU (see the design notes,
  MJX.md). The flag is appended to any existing ``XLA_FLAGS`` unless the user set it already.
* matmul precision ``highest``: with the default (TF32 on Ampere/Hopper GPUs) MJX snake rollouts
  went NaN within 200 steps. Users can override with ``JAX_DEFAULT_MATMUL_PRECISION``.

Importing :mod:`cobrax` applies both; it must therefore be imported before the first JAX
computation (the CLI, tests and experiments do so).
"""

from __future__ import annotations

import os

_FLAG = "--xla_cpu_use_fusion_emitters"


def configure() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if _FLAG not in flags:
        os.environ["XLA_FLAGS"] = (flags + f" {_FLAG}=false").strip()
    os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
    import jax

    jax.config.update("jax_default_matmul_precision", os.environ["JAX_DEFAULT_MATMUL_PRECISION"])


def enable_x64(on: bool = True) -> None:
    import jax

    jax.config.update("jax_enable_x64", on)

"""Process-wide JAX settings that cobrax needs *before* JAX initialises a backend.

* ``--xla_cpu_use_fusion_emitters=false`` (jaxlib 0.7–0.10 only; 0.11 rejects the flag): XLA's
  CPU fusion emitters generate code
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


def _jaxlib_version() -> tuple[int, ...]:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return tuple(int(x) for x in version("jaxlib").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return (0, 0)


def configure() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    # jaxlib 0.11 no longer knows the flag and aborts at start-up on an unknown XLA flag.
    if _FLAG not in flags and (0, 7) <= _jaxlib_version() < (0, 11):
        os.environ["XLA_FLAGS"] = (flags + f" {_FLAG}=false").strip()
    os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
    import jax

    jax.config.update("jax_default_matmul_precision", os.environ["JAX_DEFAULT_MATMUL_PRECISION"])


def enable_x64(on: bool = True) -> None:
    import jax

    jax.config.update("jax_enable_x64", on)

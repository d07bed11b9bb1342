import os

import jax
import pytest

import cobrax  # noqa: F401  (sets XLA CPU flags and matmul precision before JAX starts)

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="module", autouse=True)
def _x64_per_module():
    """make_simulation with sim.dtype=float64 enables float64 process-wide and leaves it on; reset
    it after every module, so a file sees JAX's default whatever ran before it on its worker (as
    when it runs alone). Left on, it broke test_tumbling.py after test_rollout_modes.py."""
    old = jax.config.read("jax_enable_x64")
    yield
    jax.config.update("jax_enable_x64", old)


@pytest.fixture(scope="module")
def x64():
    """Enable float64 for one test module and restore the previous setting afterwards."""
    old = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", old)

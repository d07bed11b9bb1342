import os

import jax
import pytest

import cobrax  # noqa: F401  (sets XLA CPU flags and matmul precision before JAX starts)

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="module")
def x64():
    """Enable float64 for one test module and restore the previous setting afterwards."""
    old = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", old)

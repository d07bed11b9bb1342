import os

# The suite is bound by XLA:CPU compile time (many small programs run once). LLVM optimisation
# level 0 cut the gradient and SCM-tangent tests by 10-20 % here. Semantics are unchanged. Set
# COBRAX_TEST_XLA_OPT=1 to test with the default level.
if os.environ.get("COBRAX_TEST_XLA_OPT") != "1" and "xla_backend_optimization_level" not in (
    os.environ.get("XLA_FLAGS", "")
):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    ).strip()

import jax  # noqa: E402
import pytest  # noqa: E402

import cobrax  # noqa: F401, E402  (sets XLA CPU flags and matmul precision before JAX starts)

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="module")
def x64():
    """Enable float64 for one test module and restore the previous setting afterwards."""
    old = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", old)

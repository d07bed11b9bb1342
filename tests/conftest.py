import os
import shutil
import tempfile

# One persistent compilation cache per test run, fresh at its start (so a run's time is that of a
# clean machine) and shared by the xdist workers and the subprocesses the tests start (CLI runs,
# notebook kernels), which inherit the variable: a program compiled in one process is loaded, not
# recompiled, by the others. Set before cobrax configures JAX; removed by the process that made it.
_OWN_CACHE = None
if not os.environ.get("COBRAX_COMPILE_CACHE"):
    _OWN_CACHE = tempfile.mkdtemp(prefix="cobrax-test-jax-cache-")
    os.environ["COBRAX_COMPILE_CACHE"] = _OWN_CACHE

import jax  # noqa: E402
import pytest  # noqa: E402

import cobrax  # noqa: E402, F401  (sets XLA CPU flags, matmul precision, the cache)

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


# Seconds per file in a full `pytest -n 2 --dist loadfile` run (2-core CPU machine, measured). With
# --dist loadfile, xdist hands out whole files in collection order; heaviest first (longest
# processing time first) lets the two workers finish together instead of one idling while the
# other runs a heavy file last. Files not listed are light and go last, in name order.
FILE_SECONDS = {
    "test_dem_physics.py": 572,
    "test_calibrate.py": 201,
    "test_notebooks.py": 194,
    "test_tumbling_findings.py": 139,
    "test_brax_env.py": 118,
    "test_gradients.py": 110,
    "test_seed_findings.py": 82,
    "test_rollout_modes.py": 73,
    "test_sweep.py": 70,
    "test_dem_contact.py": 68,
    "test_model.py": 63,
    "test_scm_plate.py": 61,
    "test_robot.py": 58,
    "test_scm_tangents.py": 43,
    "test_soil_sweep.py": 40,
    "test_observations.py": 40,
    "test_design.py": 39,
    "test_scm_smoothing.py": 37,
    "test_gradient_usefulness.py": 34,
    "test_rollout.py": 33,
    "test_dem_sensitivity.py": 32,
    "test_dem_ground.py": 30,
    "test_chain.py": 28,
    "test_scm_bulldozing.py": 27,
    "test_scm_robot.py": 26,
    "test_scm_window_fit.py": 23,
    "test_scm_law.py": 21,
    "test_config_cli.py": 20,
    "test_render.py": 13,
    "test_scm_candidates.py": 13,
    "test_intervals.py": 12,
    "test_dem_neighbors.py": 11,
}


def pytest_unconfigure(config):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


def pytest_configure(config):
    # xdist's default for --dist loadfile reorders files by their number of tests; keep ours
    if getattr(config.option, "loadscopereorder", None):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: -FILE_SECONDS.get(item.path.name, 0))  # stable within a file

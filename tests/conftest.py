import os
import shutil
import sys
import tempfile

# One persistent compilation cache per test run, fresh at its start (so a run's time is that of a
# clean machine) and shared by the xdist workers and the subprocesses the tests start (CLI runs,
# notebook kernels), which inherit the variable: a program compiled in one process is loaded, not
# recompiled, by the others. Set before cobrax configures JAX; removed by the process that made it.
_OWN_CACHE = None
if not os.environ.get("COBRAX_COMPILE_CACHE"):
    _OWN_CACHE = tempfile.mkdtemp(prefix="cobrax-test-jax-cache-")
    os.environ["COBRAX_COMPILE_CACHE"] = _OWN_CACHE


# The default run compiles with XLA's CPU backend at optimisation level 0 and without LLVM's
# expensive passes: it is compile-bound, and this takes about a fifth of its CPU time (half on
# the small DEM files) while every check passes unchanged. The slow checks (`-m slow`) are
# run-bound (bed-scale DEM: 4x slower unoptimised), so they keep XLA's optimised code generation.
# The controller decides and its workers and subprocesses inherit the decision;
# COBRAX_TEST_XLA_OPT=1 / 0 forces it either way.
def _is_slow_run(markexpr) -> bool:
    """Whether a marker expression selects the slow checks (``-m slow``)."""
    return (markexpr or "").replace(" ", "") == "slow"


if "COBRAX_TEST_XLA_OPT" not in os.environ:
    _args = sys.argv[1:]
    _slow = any(a == "-m" and _is_slow_run(b) for a, b in zip(_args, _args[1:]))
    os.environ["COBRAX_TEST_XLA_OPT"] = "1" if _slow or "-mslow" in _args else "0"
if os.environ["COBRAX_TEST_XLA_OPT"] != "1":
    _QUICK_CODEGEN = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
    if _QUICK_CODEGEN not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_QUICK_CODEGEN}".strip()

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


# Seconds per file in a full `pytest -n 2 --dist loadfile` run (2-core CPU machine, measured), of
# the default run (FILE_SECONDS) and of the slow checks (SLOW_FILE_SECONDS, `-m slow`). With
# --dist loadfile, xdist hands out whole files in collection order; heaviest first (longest
# processing time first) lets the two workers finish together instead of one idling while the
# other runs a heavy file last. Files not listed are light and go last, in name order.
FILE_SECONDS = {
    "test_calibrate.py": 111,
    "test_scm_plate.py": 46,
    "test_sweep.py": 35,
    "test_scm_tangents.py": 34,
    "test_dem_ground.py": 33,
    "test_rollout_modes.py": 31,
    "test_model.py": 28,
    "test_notebooks.py": 27,
    "test_gradients.py": 26,
    "test_scm_robot.py": 24,
    "test_tumbling_dem.py": 24,
    "test_dem_contact.py": 23,
    "test_brax_env.py": 21,
    "test_scm_smoothing.py": 20,
    "test_observations.py": 18,
    "test_design.py": 16,
    "test_scm_bulldozing.py": 16,
    "test_gradient_usefulness.py": 16,
    "test_calibrate_lm.py": 16,
    "test_dem_sensitivity.py": 15,
    "test_robot.py": 15,
    "test_scm_window_fit.py": 14,
    "test_scm_raycast.py": 14,
    "test_rollout.py": 13,
    "test_config_cli.py": 13,
    "test_recording.py": 11,
    "test_render.py": 10,
    "test_soil_sweep.py": 10,
    "test_intervals.py": 8,
    "test_scm_law.py": 8,
    "test_dem_neighbors.py": 8,
    "test_chain.py": 7,
}
SLOW_FILE_SECONDS = {
    "test_calibrate.py": 83,
    "test_seed_findings.py": 68,
    "test_notebooks.py": 64,
    "test_tumbling_findings.py": 60,
    "test_brax_env.py": 56,
    "test_dem_physics.py": 45,
    "test_gradients.py": 36,
    "test_soil_sweep.py": 17,
}


def pytest_unconfigure(config):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


def pytest_configure(config):
    # xdist's default for --dist loadfile reorders files by their number of tests; keep ours
    if getattr(config.option, "loadscopereorder", None):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    seconds = SLOW_FILE_SECONDS if _is_slow_run(config.option.markexpr) else FILE_SECONDS
    items.sort(key=lambda item: -seconds.get(item.path.name, 0))  # stable within a file

import dataclasses
import hashlib
import json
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
# One folder per test run for data that several test files prepare the same way (the settled DEM
# bed), made and removed the same way and inherited by the xdist workers.
_OWN_SHARED = None
if not os.environ.get("COBRAX_TEST_SHARED"):
    _OWN_SHARED = tempfile.mkdtemp(prefix="cobrax-test-shared-")
    os.environ["COBRAX_TEST_SHARED"] = _OWN_SHARED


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


@pytest.fixture(scope="session")
def shared_dem_bed():
    """``prepare(sec) -> (bed, path)``: the settled bed of a validated ``terrain.dem`` section
    (:class:`cobrax.dem.ground.DEMSection`), poured once per test run into the run's shared
    folder and loaded by every later caller, in any xdist worker. The file is named by a hash of
    everything the pour reads (:func:`cobrax.dem.ground.bed_request` and the settling
    capacities), so different beds never share a file; a file lock makes one worker pour while
    the others wait, and the bed file is written atomically (cobrax.io.write_npz), so no reader
    sees it half-written."""
    from filelock import FileLock

    from cobrax.dem.ground import bed_request, load_or_prepare_bed

    def prepare(sec):
        inputs = {**bed_request(sec), "capacity": [sec.K, sec.W], "skin": sec.bed.settle_skin,
                  "rebuild": sec.bed.settle_rebuild_every}  # fmt: skip
        key = hashlib.sha1(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]
        path = os.path.join(os.environ["COBRAX_TEST_SHARED"], f"dem-bed-{key}.npz")
        with FileLock(path + ".lock"):
            bed, _ = load_or_prepare_bed(
                dataclasses.replace(sec, bed=dataclasses.replace(sec.bed, cache=path))
            )
        return bed, path

    return prepare


# Seconds per file in a full `pytest -n 2 --dist loadfile` run (2-core CPU machine, measured), of
# the default run (FILE_SECONDS) and of the slow checks (SLOW_FILE_SECONDS, `-m slow`). With
# --dist loadfile, xdist hands out whole files in collection order; heaviest first (longest
# processing time first) lets the two workers finish together instead of one idling while the
# other runs a heavy file last. Files not listed are light and go last, in name order.
FILE_SECONDS = {
    "test_calibrate.py": 215,
    "test_scm_plate.py": 89,
    "test_scm_tangents.py": 63,
    "test_sweep.py": 54,
    "test_rollout_modes.py": 53,
    "test_notebooks.py": 52,
    "test_model.py": 51,
    "test_tumbling_dem.py": 49,
    "test_gradients.py": 48,
    "test_scm_smoothing.py": 44,
    "test_dem_contact.py": 40,
    "test_scm_robot.py": 38,
    "test_observations.py": 37,
    "test_brax_env.py": 35,
    "test_scm_bulldozing.py": 33,
    "test_dem_ground.py": 33,
    "test_design.py": 32,
    "test_gradient_usefulness.py": 31,
    "test_config_cli.py": 30,
    "test_calibrate_lm.py": 29,
    "test_robot.py": 29,
    "test_scm_window_fit.py": 27,
    "test_dem_sensitivity.py": 25,
    "test_scm_raycast.py": 23,
    "test_rollout.py": 23,
    "test_soil_sweep.py": 22,
    "test_recording.py": 21,
    "test_dem_neighbors.py": 20,
    "test_render.py": 19,
    "test_scm_law.py": 17,
    "test_intervals.py": 14,
    "test_scm_patch.py": 12,
    "test_dem_physics.py": 12,
    "test_cli_edges.py": 10,
    "test_tumbling.py": 10,
    "test_scm_windows.py": 10,
    "test_scm_single_body.py": 10,
    "test_contact_laws.py": 10,
    "test_gait.py": 9,
    "test_scm_candidates.py": 8,
}
SLOW_FILE_SECONDS = {
    "test_dem_physics.py": 235,
    "test_notebooks.py": 108,
    "test_calibrate.py": 101,
    "test_seed_findings.py": 75,
    "test_brax_env.py": 68,
    "test_gradients.py": 58,
    "test_tumbling_findings.py": 51,
    "test_soil_sweep.py": 21,
}


def pytest_unconfigure(config):
    for own in (_OWN_CACHE, _OWN_SHARED):
        if own is not None:
            shutil.rmtree(own, ignore_errors=True)


def pytest_configure(config):
    # xdist's default for --dist loadfile reorders files by their number of tests; keep ours
    if getattr(config.option, "loadscopereorder", None):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    seconds = SLOW_FILE_SECONDS if _is_slow_run(config.option.markexpr) else FILE_SECONDS
    items.sort(key=lambda item: -seconds.get(item.path.name, 0))  # stable within a file

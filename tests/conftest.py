import inspect
import os

# One persistent compilation cache per checkout (.pytest_cache/cobrax-jax), shared by the two
# runs of the README's test command, their xdist workers and the subprocesses the tests start
# (CLI runs, notebook kernels), which inherit the variable: a program compiled in one process is
# loaded, not recompiled, by the others (the slow checks reuse the default run's calibration
# programs). Entries are keyed by the program, its compile options and the JAX version, and the
# cache is capped like cobrax's own (least recently used entries go), so a rerun on the same
# checkout loads what did not change; a fresh clone (CI) starts empty. Set before cobrax
# configures JAX; COBRAX_COMPILE_CACHE picks another folder (or off).
if not os.environ.get("COBRAX_COMPILE_CACHE"):
    _cache = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                          ".pytest_cache", "cobrax-jax")  # fmt: skip
    os.makedirs(_cache, exist_ok=True)
    os.environ["COBRAX_COMPILE_CACHE"] = _cache


# Code generation per test. The suite is mostly compile-bound, so every test compiles with XLA's
# CPU backend at optimisation level 0 and without LLVM's expensive passes (about half the XLA
# time; every check passes unchanged). A test marked ``run_bound`` spends its time running
# compiled code instead (long rollouts, bed-scale DEM, many LM iterations, 3-6x slower
# unoptimised): while it runs (set-up included) programs are compiled with XLA's optimised
# defaults, in this process through the compile options' overrides and in the subprocesses it
# starts (CLI runs, notebook kernels) through their XLA_FLAGS. COBRAX_TEST_XLA_OPT=1 compiles
# everything optimised, COBRAX_TEST_XLA_OPT=0 everything at level 0.
_QUICK_CODEGEN = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
_OPTIMISED_OVERRIDES = {
    "xla_backend_optimization_level": 2,
    "xla_llvm_disable_expensive_passes": False,
}
_XLA_FLAGS_OPTIMISED = os.environ.get("XLA_FLAGS", "").replace(_QUICK_CODEGEN, "").strip()
_XLA_OPT = os.environ.get("COBRAX_TEST_XLA_OPT", "")
if _XLA_OPT not in ("", "0", "1"):
    raise RuntimeError(f"COBRAX_TEST_XLA_OPT: expected 0 or 1, got {_XLA_OPT!r}")
os.environ["XLA_FLAGS"] = (
    _XLA_FLAGS_OPTIMISED if _XLA_OPT == "1" else f"{_XLA_FLAGS_OPTIMISED} {_QUICK_CODEGEN}".strip()
)

import jax  # noqa: E402
import pytest  # noqa: E402

import cobrax  # noqa: E402, F401  (sets XLA CPU flags, matmul precision, the cache)

os.environ.setdefault("MPLBACKEND", "Agg")


def _is_slow_run(markexpr) -> bool:
    """Whether a marker expression selects the slow checks (``-m slow``)."""
    return (markexpr or "").replace(" ", "") == "slow"


# run_bound tests: this process compiles with the optimised overrides while one runs. The hook is
# the one place where jit's compiler options become XLA's (jax._src.compiler.get_compile_options,
# called by pxla with ``env_options_overrides=``); the persistent cache keys include them.
from jax._src import compiler as _jax_compiler  # noqa: E402

_get_compile_options = _jax_compiler.get_compile_options
_optimised_codegen = False


def _get_compile_options_per_test(*args, env_options_overrides=None, **kwargs):
    if _optimised_codegen:
        env_options_overrides = {**_OPTIMISED_OVERRIDES, **(env_options_overrides or {})}
    return _get_compile_options(*args, env_options_overrides=env_options_overrides, **kwargs)


if "env_options_overrides" not in inspect.signature(_get_compile_options).parameters:
    raise RuntimeError(
        "tests/conftest.py: jax._src.compiler.get_compile_options has no env_options_overrides "
        "argument in this JAX version; the run_bound marker needs another hook"
    )
_jax_compiler.get_compile_options = _get_compile_options_per_test


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """Optimised XLA code generation for the whole of a ``run_bound`` test: set-up (so the module
    fixtures it is the first to use), call and teardown, in this process and its subprocesses."""
    global _optimised_codegen
    mark = item.get_closest_marker("run_bound")  # a test's run_bound(False) overrides its module's
    if _XLA_OPT or mark is None or not (mark.args[0] if mark.args else True):
        yield
        return
    flags = os.environ.get("XLA_FLAGS", "")  # as cobrax left them (its own CPU flags included)
    _optimised_codegen = True
    os.environ["XLA_FLAGS"] = flags.replace(_QUICK_CODEGEN, "").strip()
    try:
        yield
    finally:
        _optimised_codegen = False
        os.environ["XLA_FLAGS"] = flags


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
    "test_calibrate.py": 149,
    "test_scm_plate.py": 82,
    "test_sweep.py": 58,
    "test_dem_ground.py": 45,
    "test_rollout_modes.py": 45,
    "test_model.py": 43,
    "test_notebooks.py": 40,
    "test_gradients.py": 38,
    "test_tumbling_dem.py": 31,
    "test_brax_env.py": 31,
    "test_scm_smoothing.py": 30,
    "test_scm_tangents.py": 29,
    "test_scm_robot.py": 28,
    "test_dem_contact.py": 26,
    "test_observations.py": 26,
    "test_gradient_usefulness.py": 24,
    "test_robot.py": 24,
    "test_calibrate_lm.py": 23,
    "test_scm_window_fit.py": 23,
    "test_rollout.py": 23,
    "test_design.py": 22,
    "test_scm_raycast.py": 22,
    "test_dem_sensitivity.py": 21,
    "test_scm_bulldozing.py": 20,
    "test_recording.py": 20,
    "test_config_cli.py": 20,
    "test_dem_neighbors.py": 19,
    "test_render.py": 14,
    "test_scm_law.py": 14,
    "test_soil_sweep.py": 13,
    "test_dem_physics.py": 10,
    "test_cli_edges.py": 10,
    "test_surface.py": 10,
}
SLOW_FILE_SECONDS = {
    "test_notebooks.py": 87,
    "test_seed_findings.py": 82,
    "test_brax_env.py": 79,
    "test_dem_physics.py": 69,
    "test_tumbling_findings.py": 67,
    "test_calibrate.py": 63,
    "test_gradients.py": 40,
    "test_soil_sweep.py": 20,
}


def pytest_configure(config):
    # xdist's default for --dist loadfile reorders files by their number of tests; keep ours
    if getattr(config.option, "loadscopereorder", None):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    seconds = SLOW_FILE_SECONDS if _is_slow_run(config.option.markexpr) else FILE_SECONDS
    items.sort(key=lambda item: -seconds.get(item.path.name, 0))  # stable within a file

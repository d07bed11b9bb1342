"""Process-wide JAX settings that cobrax needs *before* JAX initialises a backend.

* ``--xla_cpu_use_fusion_emitters=false`` (jaxlib 0.7–0.10 only; 0.11 rejects the flag): XLA's
  CPU fusion emitters generate code
  that makes a vmapped ``mjx.step`` about 1000x slower per world on CPU (see the design notes,
  docs/mjx.md). The flag is appended to any existing ``XLA_FLAGS`` unless the user set it already.
* ``--xla_cpu_experimental_ynn_fusion_type=`` (jaxlib 0.10 only; other versions may not know the
  flag): no YNNPACK library fusions on the CPU. jaxlib 0.10 hands small reductions and dot
  products (the contact laws' norms, the DEM's per-slot sums, batched 3×3 rotations) to YNNPACK, one
  library call each, whose fixed cost per call dominated those steps: on a 2-core CPU the small
  DEM test bed ran 14.8 → 7.2 ms per step and a 1 s SCM sidewinding rollout (3 × 2.4 m at 2 cm,
  float32) compiled in 17 s instead of 25 s and ran in 1.8 s instead of 2.9 s (process CPU time).
  XLA's own loops compute the same sums in another order (float rounding differences only). GPUs
  are unaffected. Appended to ``XLA_FLAGS`` unless the user set it already.
* matmul precision ``highest``: with the default (TF32 on Ampere/Hopper GPUs) MJX snake rollouts
  went NaN within 200 steps. Users can override with ``JAX_DEFAULT_MATMUL_PRECISION``.

Importing :mod:`cobrax` applies both; it must therefore be imported before the first JAX
computation (the CLI, tests and experiments do so).

* a persistent compilation cache: XLA programs compiled by one cobrax process are stored on disk
  and loaded by the next one that compiles the same program (same model structure, shapes,
  dtype, JAX version and flags: JAX's own cache key), so a second ``cobrax simulate`` or
  ``calibrate`` of the same configuration skips XLA compilation (tracing still runs). The cache
  lives in ``$XDG_CACHE_HOME/cobrax/jax`` (``~/.cache/cobrax/jax``), is capped at
  :data:`CACHE_MAX_BYTES` with least-recently-used eviction, and is controlled by
  ``COBRAX_COMPILE_CACHE``: a folder to use instead, or ``off``. A ``JAX_COMPILATION_CACHE_DIR``
  set by the user is left to JAX.

It also silences the two lines ``Failed to import warp: No module named 'warp'`` and
``Failed to import mujoco_warp: No module named 'warp'`` that ``mujoco.mjx.warp`` prints on
stdout when the optional Warp backend is not installed (cobrax does not use it), so the CLI's
stdout stays parseable: :class:`_QuietImport` runs that one module's code with stdout captured,
drops exactly those lines and passes anything else it printed on to stderr.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import io
import os
import sys

_FLAG = "--xla_cpu_use_fusion_emitters"
_YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"


def _jaxlib_version() -> tuple[int, ...]:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return tuple(int(x) for x in version("jaxlib").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return (0, 0)


def configure() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    # jaxlib 0.11 no longer knows the flag and aborts at start-up on an unknown XLA flag.
    v = _jaxlib_version()
    if _FLAG not in flags and (0, 7) <= v < (0, 11):
        flags = (flags + f" {_FLAG}=false").strip()
    if _YNN_FLAG not in flags and (0, 10) <= v < (0, 11):
        flags = (flags + f" {_YNN_FLAG}=").strip()
    os.environ["XLA_FLAGS"] = flags
    os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
    import jax

    jax.config.update("jax_default_matmul_precision", os.environ["JAX_DEFAULT_MATMUL_PRECISION"])
    cache = compile_cache_dir()
    if cache is not None:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
        # programs that compile in under a second are not worth a disk entry
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    quiet_import(WARP_MODULE, WARP_NOISE)


CACHE_ENV = "COBRAX_COMPILE_CACHE"
#: size cap of the persistent compilation cache (least recently used entries are evicted)
CACHE_MAX_BYTES = 2 * 1024**3
_OFF = ("off", "0", "false", "no", "none")


def compile_cache_dir() -> str | None:
    """The persistent compilation cache folder cobrax configures, or None (disabled by
    ``COBRAX_COMPILE_CACHE=off``, or left to JAX because ``JAX_COMPILATION_CACHE_DIR`` is set)."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    value = os.environ.get(CACHE_ENV, "").strip()
    if value.lower() in _OFF:
        return None
    if value:
        return os.path.abspath(os.path.expanduser(value))
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "cobrax", "jax")


# what mujoco.mjx.warp prints (with print(), on stdout) when the optional warp package is absent
WARP_MODULE = "mujoco.mjx.warp"
WARP_NOISE = (
    "Failed to import warp: No module named 'warp'",
    "Failed to import mujoco_warp: No module named 'warp'",
)


class _QuietLoader(importlib.abc.Loader):
    """Wraps a module's loader: its code runs with stdout captured; captured lines equal to one
    of ``drop`` are discarded, every other line goes to stderr."""

    def __init__(self, loader, drop):
        self.loader, self.drop = loader, frozenset(drop)

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module):
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf):
                self.loader.exec_module(module)
        finally:
            module.__loader__ = module.__spec__.loader = self.loader
            rest = [ln for ln in buf.getvalue().splitlines() if ln.strip() not in self.drop]
            if rest:
                print("\n".join(rest), file=sys.stderr)

    def __getattr__(self, name):  # get_resource_reader, is_package, ... of the real loader
        return getattr(self.loader, name)


class _QuietImport(importlib.abc.MetaPathFinder):
    """Finds module ``name`` with the other finders and gives it a :class:`_QuietLoader`."""

    def __init__(self, name, drop):
        self.name, self.drop = name, tuple(drop)

    def find_spec(self, fullname, path, target=None):
        if fullname != self.name:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(fullname, path, target)
            if spec is not None:
                if spec.loader is not None and hasattr(spec.loader, "exec_module"):
                    spec.loader = _QuietLoader(spec.loader, self.drop)
                return spec
        return None


def quiet_import(name: str, drop) -> None:
    """Drop the lines ``drop`` that importing module ``name`` prints on stdout (once per process;
    nothing to do if it is imported already)."""
    if name in sys.modules:
        return
    if any(isinstance(f, _QuietImport) and f.name == name for f in sys.meta_path):
        return
    sys.meta_path.insert(0, _QuietImport(name, drop))


def enable_x64(on: bool = True) -> None:
    import jax

    jax.config.update("jax_enable_x64", on)

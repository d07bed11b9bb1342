"""The CLI's lines on stderr (stdout stays the command's result): phases of the long commands
(``cobrax: compiling the rollout...``, ``cobrax: simulating 12 s...``, ``cobrax: done in 41.2
s``) and warnings (``cobrax: warning: ...``)."""

from __future__ import annotations

import sys
import time


def say(msg: str) -> None:
    """Print ``cobrax: msg`` on stderr at once."""
    print(f"cobrax: {msg}", file=sys.stderr, flush=True)


def warn(msg: str) -> None:
    """Print ``cobrax: warning: msg`` on stderr."""
    print(f"cobrax: warning: {msg}", file=sys.stderr, flush=True)


def warn_config(*cfgs, metrics: bool = True) -> None:
    """:func:`cobrax.config.config_warnings` of each config, each distinct line once."""
    from cobrax.config import config_warnings

    for w in dict.fromkeys(w for cfg in cfgs for w in config_warnings(cfg, metrics)):
        warn(w)


def quiet(msg: str) -> None:
    """A ``say`` that prints nothing."""


def compile_jit(fn, *args, what: str = "the rollout", progress=None):
    """``jax.jit(fn)`` compiled ahead of time for ``args``, saying so: the compile, often most of
    a short run's time, then shows as its own phase. ``progress``: a ``say``-like callable."""
    import jax

    progress = progress or quiet
    progress(f"compiling {what}...")
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    progress(f"compiled in {time.perf_counter() - t0:.1f} s")
    return compiled

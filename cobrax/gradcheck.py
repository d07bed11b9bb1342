"""Usefulness of a derivative: the forward-mode directional derivative of a function against
central differences over a ladder of steps.

A tangent is useful to an optimiser when it predicts how the function changes over the steps the
optimiser takes. For a piecewise-smooth function with many small jumps (an SCM rollout over
seconds of contact) the tangent is exact for the simulated function but agrees with central
differences only at steps below the spacing of the jumps; at larger steps the differences follow
the *trend* of the function. :func:`ladder` computes, for one direction v, the tangent
t = df(x0)[v] and D(h) = (f(x0 + h v) - f(x0 - h v)) / (2h) for every step h of the ladder;
:func:`agreement` reports where |D(h) - t| <= rtol |t| (the longest run of consecutive agreeing
steps), and the trend slope, the central secant at the largest step, against the tangent.

Functions are ``f(x (P,)) -> (K,)`` (several scalars at once, e.g. one per horizon), so one
compiled program gives every scalar. :func:`head_track` is the rollout side used by
``experiments/scm_gradient_usefulness.py`` and ``tests/test_gradient_usefulness.py``: the
soil (raw calibration coordinates of :mod:`cobrax.reparam`) and gait (the gait optimiser's
unbounded z) parameters -> head positions at the log samples.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

#: default ladder of steps (raw units): 1e-6 ... 0.1
LADDER = (1e-6, 1e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 2e-2, 5e-2, 1e-1)


def make_jvp(f: Callable) -> Callable:
    """jit of ``(x, v) -> (f(x), df(x)[v])``: one compiled program that gives the tangent and,
    with any v, the primal values the central differences need."""
    return jax.jit(lambda x, v: jax.jvp(f, (x,), (v,)))


def ladder(jvp: Callable, x0, v, steps: Sequence[float] = LADDER, primal: Callable | None = None):
    """Tangent and central differences of f along v at x0.

    jvp: ``(x, v) -> (f(x), df(x)[v])`` (:func:`make_jvp`); primal: optional ``x -> f(x)`` (a
    cheaper program for the 2 len(steps) evaluations; default: jvp's primal output).
    Returns dict(f0 (K,), tangent (K,), steps (S,), cd (S, K), f_plus (S, K), f_minus (S, K)),
    NumPy float64."""
    x0 = jnp.asarray(x0)
    v = jnp.asarray(v, x0.dtype)
    ev = primal if primal is not None else (lambda x: jvp(x, v)[0])
    f0, t = jvp(x0, v)
    fp, fm = [], []
    for h in steps:
        fp.append(np.asarray(ev(x0 + h * v), np.float64))
        fm.append(np.asarray(ev(x0 - h * v), np.float64))
    fp, fm = np.atleast_2d(np.stack(fp)), np.atleast_2d(np.stack(fm))
    if fp.shape[0] != len(steps):
        fp, fm = fp.T, fm.T
    h = np.asarray(steps, np.float64)[:, None]
    return dict(
        f0=np.atleast_1d(np.asarray(f0, np.float64)),
        tangent=np.atleast_1d(np.asarray(t, np.float64)),
        steps=np.asarray(steps, np.float64),
        cd=(fp - fm) / (2.0 * h),
        f_plus=fp,
        f_minus=fm,
    )


def agreement(tangent, cd, steps, rtol: float = 0.1, atol: float = 0.0) -> list[dict]:
    """Per scalar k: where the central differences cd (S, K) agree with the tangent (K,) within
    ``rtol`` |t| + ``atol``.

    Returns one dict per scalar: ``agree`` (S,) bools, ``rel_err`` (S,) |cd - t| / |t|,
    ``range`` (h_lo, h_hi) of the longest run of consecutive agreeing steps (None if none),
    ``trend`` the central secant at the largest step and ``trend_ratio`` trend / tangent."""
    t = np.atleast_1d(np.asarray(tangent, np.float64))
    cd = np.asarray(cd, np.float64).reshape(len(steps), -1)
    steps = np.asarray(steps, np.float64)
    out = []
    for k in range(t.shape[0]):
        err = np.abs(cd[:, k] - t[k])
        ok = err <= rtol * abs(t[k]) + atol
        best, cur = (0, -1), None
        for i, a in enumerate(ok):
            if a:
                cur = i if cur is None else cur
                if i - cur > best[1] - best[0]:
                    best = (cur, i)
            else:
                cur = None
        rng = None if best[1] < best[0] else (float(steps[best[0]]), float(steps[best[1]]))
        trend = float(cd[int(np.argmax(steps)), k])
        out.append(
            dict(
                agree=ok.tolist(),
                rel_err=(err / abs(t[k]) if t[k] != 0 else np.full_like(err, math.inf)).tolist(),
                range=rng,
                trend=trend,
                trend_ratio=trend / t[k] if t[k] != 0 else math.inf,
            )
        )
    return out


def agrees_on(steps, result: dict, lo: float, hi: float) -> bool:
    """True if every ladder step in [lo, hi] agrees (``result``: an :func:`agreement` entry)."""
    return all(a for h, a in zip(steps, result["agree"]) if lo <= h <= hi)


def roughness(tangent, cd, steps, lo: float = 1e-4, hi: float = 0.05) -> np.ndarray:
    """(K,) the largest |cd(h) - t| / max(|t|, |cd(h_max)|) over the steps in [lo, hi]: 0 for a
    function that is linear there, >= 1 where jumps dominate the differences. The denominator
    includes the trend so that a tangent near zero does not inflate the score."""
    t = np.atleast_1d(np.asarray(tangent, np.float64))
    cd = np.asarray(cd, np.float64).reshape(len(steps), -1)
    steps = np.asarray(steps, np.float64)
    sel = (steps >= lo) & (steps <= hi)
    trend = cd[int(np.argmax(steps))]
    scale = np.maximum(np.abs(t), np.abs(trend))
    scale = np.where(scale > 0, scale, 1.0)
    return np.max(np.abs(cd[sel] - t[None]) / scale[None], axis=0)


# ------------------------------------------------------------------------------- rollout side
def soil_and_gait(simulation, soil_names=("kphi", "n", "c", "phi", "k"), bounds=None):
    """(x0 (P,), apply(x, base=simulation.params) -> SimParams, n_soil): the rollout
    parameters as one raw vector, the soil's raw calibration coordinates (log / logit,
    :func:`cobrax.reparam.resolve`) followed by the gait optimiser's unbounded z of amp_pitch,
    amp_yaw, phase_step, freq (gait = ``bounds.to_gait(base, tanh(z))``,
    :class:`cobrax.brax_env.GaitBounds`; the offsets stay as they are)."""
    from cobrax.brax_env import GaitBounds
    from cobrax.reparam import resolve

    bounds = bounds or GaitBounds()
    params = simulation.params
    pset = resolve(list(soil_names), params.ground)
    dtype = jnp.asarray(params.gait.freq).dtype
    u0 = np.asarray(pset.to_raw(pset.get(params.ground)), np.float64)
    a0 = np.asarray(bounds.from_gait(params.gait), np.float64)
    z0 = np.arctanh(np.clip(a0[:4], -0.995, 0.995))
    ns = len(pset)

    def apply(x, base=params):
        ground = pset.apply(base.ground, pset.to_physical(x[:ns]))
        a = jnp.concatenate([jnp.tanh(x[ns:]), jnp.asarray(a0[4:], x.dtype)])
        return base._replace(ground=ground, gait=bounds.to_gait(base.gait, a))

    return jnp.asarray(np.concatenate([u0, z0]), dtype), apply, ns


def head_track(simulation, params):
    """((n_log, 3) head positions at the log samples, () int32 ground counters) of one rollout:
    the one call into the rollout API (:func:`cobrax.calibrate.programs.head_positions`, the
    calibration's own forward-mode-friendly scan)."""
    from cobrax.calibrate.programs import ground_flags, head_positions

    xs, final = head_positions(simulation, params, return_final=True)
    return xs, ground_flags(simulation.model, final)

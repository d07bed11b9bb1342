"""Calibrate ground / soil parameters by gradient against recorded head trajectories (SPEC §8).

Problem. For targets i = 1..T (one simulation config + one recording each, e.g. several gaits or
frequencies fitted jointly) and parameters θ (P,) (:mod:`cobrax.reparam` names), the residual is

    r_i(θ) = √w_i · (A_i(θ) s_i(θ) − y_i)[:, comps]          (M_i, |comps|)

with y_i (M_i, 3) the recorded head positions inside the fitted window, as recorded, s_i(θ)
(M_i, 3) the simulated ones at the same times (the simulation's log interpolated linearly, so the
residuals' noise stays independent: :class:`Target`) and A_i(θ) the best rigid transform
of the simulation into the recording's unknown start frame (:func:`cobrax.align.align_jax`, yaw
by default), recomputed inside the loss so gradients see it. The loss is the pooled mean square
L(θ) = Σ_i ‖r_i‖² / N, N = Σ_i M_i·|comps|.

Optimisation. θ = g(u) by a bounded reparameterisation (log for moduli, sigmoid for n, φ, μ);
Levenberg–Marquardt (``optimizer="lm"``, default) or optax (adam, ...) runs on u for S starts at
once (``jax.vmap`` over the starts axis). LM (:func:`_lm_update`) accepts a point by the gain
ratio ρ = actual / predicted loss reduction and updates its damping by Nielsen's rule, bounds
each step by a box trust region (|Δu_j| ≤ 0.5, active-set solution, :func:`_lm_step`),
stops a start once it meets ``tol`` (relative loss change, scaled gradient or step); the run ends
when every optimised start has converged (``stop="all"``), or with ``stop="best"`` as soon as the
lowest-loss start has converged and every start still moving is either at least ``basin_ratio``
times worse or within 10 % and Δχ² ≤ 4 of its loss (:func:`_run_should_stop`), or after
``steps`` iterations (``stop_reason`` and ``iterations`` in the report); ``stop="settled"`` adds
a noise-level test: stop once the lowest loss has fallen by less than one unit of χ²
(N ΔL / σ²) over the last 3 iterations and the best start's next step predicts less than that
too (:func:`_settled`).
All starts run in one vmapped program, so an iteration costs the same however many are still
moving: the ``"best"`` rule stops paying for starts in worse basins.
The loop is pure: ``state = TrainState(u, opt_state, step)``, one jitted evaluation of all starts
and one jitted optax update per iteration. Gradients:

* ``grad="forward"`` (default; cheapest for P ≲ 10): the residual Jacobian ∂r/∂u (N, P) by
  forward mode through a single ``lax.scan`` over integrator steps; memory is independent of the
  horizon, and ∇L = 2 Jᵀr / N. The same compiled function gives the Gauss–Newton matrix at the end.
* ``grad="reverse"``: ``jax.value_and_grad`` through ``Simulator.rollout(checkpoint=True)``, which
  rematerialises each log interval (``jax.checkpoint``), so memory grows with the number of log
  samples, not steps: the choice for many parameters or long horizons. The final Jacobian is
  then one forward-mode evaluation.
* ``jacobian="secant"``: the LM's J (and ``grad="forward"``'s gradient) by central differences
  instead of tangents; see the caveat below for when.

Uncertainty (Laplace / Gauss–Newton). At the best start, J = ∂r/∂log θ (N, P) and
σ² = ‖r‖² / (N − P − T·n_align) (n_align = 4 for yaw, 6 for se3: the alignment is profiled out,
and by variable projection the Jacobian of the profiled residual gives θ's marginal covariance).
Cov(log θ) = σ² (JᵀJ)⁻¹. Identifiability: an eigenvector v_k of JᵀJ is an unidentifiable
direction when its eigenvalue is below ``rel_threshold · λ_max`` (numerically degenerate: only
a combination is seen, even without noise) or when the standard deviation along it,
√(σ²/λ_k), exceeds ``max_sigma_log`` (statistically unconstrained at this noise level). Each is
reported with its parameter combination (in log θ), and every parameter loading on one
(|v_j| ≥ 0.2) is flagged ``identifiable: false``; with noise its σ is then large or infinite.
The Laplace interval is local; the reported 2σ interval is its hull with every start whose loss
is within Δχ² = N ΔL / σ² ≤ 4 of the best (:func:`multistart_interval`: each such point lies
inside that parameter's 2σ profile-likelihood interval), and a parameter whose hull spans more
than a 2σ half-width of 2·``max_sigma_log`` in log θ is flagged too.

Caveat (measured): the tangent is exact on the current branch of every discrete event, and a
long contact-rich rollout has many. The compliant law's stick/slip switch makes its loss
piecewise smooth with many small jumps (a central FD of ∂r/∂log k_t with step 1e-4 is 60× the
AD value at k_t = 4000). SCM over seconds does the same: on the headline problem (Gait 1 on
seed sand, float64, along the line from a fit to the truth) the tangent matches a central FD at
step 1e-6 to 2e-7, but steps of 1e-4 already jump (47× the tangent at 2 s), and at the scale
of the fit (0.1 raw units) the slope is 2.8× the tangent at 2 s and 1/13 of it, with the
opposite sign of dL/dt, at 5 s. Gauss–Newton on tangents then stalls far from the minimum and
its σ's come out too small (the H200 headline, session 11: 21 χ² units above the truth's loss,
the truth outside the 2σ intervals of φ and k). ``jacobian="secant"`` takes the Jacobian by
central differences at ``secant_step`` (0.05 raw units: 5 % in a log parameter) from 2P + 1
forward rollouts per start instead: the slope at the scale the fit moves on. On the rigid law
(C1 along trajectories) and short horizons the two agree (measured on the 1.2 s test problem
at h = 1e-3: within 1e-4 of each column's norm); the difference formula is tested on analytic
residuals.
``jacobian="onesided"`` takes the LM's slope from one-sided differences (P + 1 rollouts per
start, 6 against 11 for the five soil parameters: O(h) bias in each column) and the reported
covariance from central differences at the best start (the backward difference at the end, one
more evaluation of the kept starts, averaged with the forward one). Measured on the 2 s CPU
analog of the headline: half the iteration (21 s against 38 s), but two of four starts
stalled and the fit settled 1.1 χ² units above the truth's loss, where ``secant`` reached the
minimum; so ``auto`` keeps ``secant``.

Checkpoints. With ``out_dir``, ``DIR/checkpoints/`` holds orbax checkpoints of the training state
(u, optax state, step, loss history) every ``checkpoint_every`` iterations and
``DIR/checkpoints/run_config.json`` beside them (everything needed to rebuild the run: parameter
names, settings, per-target config and recording). ``resume=True`` restores the last checkpoint,
checks that the run config is the same, and continues; because every iteration is a
deterministic function of the state, the answer equals that of an uninterrupted run.

Extra loss terms (sinkage against a measured depth, encoder joint angles against the simulated
q) are not implemented: :func:`calibrate` takes only head-trajectory targets. The hook is
``Target``: a term would add its residual block beside the head residual in ``_residual``.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import math
import numbers
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cobrax import io
from cobrax.align import align_jax
from cobrax.config import to_dict
from cobrax.mathx import tie_to
from cobrax.recording import (
    RecordingError,
    Trajectory,
    check_quality,
    read_trajectory,
    synthesize,
)
from cobrax.reparam import describe, resolve
from cobrax.simulate import Simulation
from cobrax.soil.params import nonpassive_message

__all__ = [
    "Target",
    "TrainState",
    "CalibrationResult",
    "prepare_target",
    "calibrate",
    "head_positions",
    "sample_times",
    "identifiability",
    "secant_jacobian",
]

_COMPS = {"xyz": (0, 1, 2), "xy": (0, 1)}
_N_ALIGN = {"yaw": 4, "se3": 6}


# ----------------------------------------------------------------------------- targets


@dataclass(frozen=True, eq=False)
class Target:
    """One recording prepared against one simulation (host data, built once).

    The fit compares each recorded sample, as recorded, with the simulated head position at
    its time: the simulation's log is interpolated linearly between log samples ``index`` and
    ``index + 1`` with weight ``frac``. Interpolating the smooth simulation (not the noisy
    recording) keeps the M residuals' noise independent, as the Gauss–Newton covariance
    assumes: a 30 Hz recording resampled onto a 50 Hz log would give 1.65× as many residuals
    as independent measurements, correlated and with their variance shrunk by the averaging
    (σ² estimated ~0.6× too small), and intervals ~1.6× too narrow.

    Attributes:
        simulation: the :class:`~cobrax.simulate.Simulation` (its config carries this target's
            overrides, e.g. another gait frequency).
        index: (M,) int log-sample indices left of each fitted recorded sample.
        t: (M,) the fitted samples' simulation times [s] (recording time − ``time_offset``).
        rec_xyz: (M, 3) recorded head positions of those samples [m] (not resampled).
        frac: (M,) interpolation weights in [0, 1]: t = (index + frac) · log interval.
        weight: residual weight w (the block is scaled by √w).
        source: the recording's file or label.  time_offset: recording time − sim time [s].
        quality: the quality check's metrics.
    """

    simulation: Simulation
    index: np.ndarray
    t: np.ndarray
    rec_xyz: np.ndarray
    frac: np.ndarray
    weight: float = 1.0
    source: str = "<array>"
    time_offset: float = 0.0
    quality: dict = field(default_factory=dict)


def sample_times(simulation: Simulation) -> np.ndarray:
    """(n_log,) simulation times of the log samples [s]: sample k is the state after
    k·log_every steps (as ``Log.t``)."""
    sim = simulation.sim
    return np.arange(sim.n_log) * sim.log_every * sim.dt


def prepare_target(
    simulation: Simulation,
    recording: Trajectory | str | os.PathLike,
    *,
    time_offset: float = 0.0,
    t_start: float | None = None,
    t_end: float | None = None,
    quality: dict | bool = True,
    weight: float = 1.0,
    min_samples: int = 5,
) -> Target:
    """Validate a recording and place its samples on the simulation's log (host, float64).

    Every recorded sample inside the fitted window is fitted as recorded, against the
    simulated log interpolated at its time (:class:`Target`).

    Args:
        simulation: built with :func:`cobrax.simulate.make_simulation`.
        recording: a :class:`~cobrax.recording.Trajectory` or a file (``.tum``/``.txt`` → TUM,
            ``.csv`` → mocap CSV; read with the recording module's validation).
        time_offset: recording time = simulation time + ``time_offset`` [s].
        t_start, t_end: fitted window in simulation time (default: from the gait's start
            ``t_settle`` to the end); restricted further to where the recording has data.
        quality: ``True`` runs :func:`~cobrax.recording.check_quality` with its defaults, a dict
            passes those keyword arguments, ``False`` skips it.
        weight: residual weight (> 0).  min_samples: fewest fitted samples accepted.

    Raises:
        RecordingError: unreadable or invalid file, the quality check's rejection (with every
            reason), or too little overlap with the simulated window.  ValueError: bad
            arguments.
    """
    if not (weight > 0 and math.isfinite(weight)):
        raise ValueError(f"weight must be a positive number, got {weight}")
    if isinstance(recording, Trajectory):
        rec = recording.validate()
    else:
        if not os.path.isfile(recording):
            raise RecordingError(f"{recording}: recording file not found")
        rec = read_trajectory(recording)
    qmetrics: dict = {}
    if quality is not False:
        rep = check_quality(rec, **(quality if isinstance(quality, dict) else {}))
        rep.raise_if_bad()
        qmetrics = rep.metrics
    t_sim = sample_times(simulation)
    if t_sim.size < 2:
        raise ValueError("the simulation logs fewer than 2 samples: nothing to fit against")
    g = simulation.cfg.gait
    lo = (g.t_settle if not g.csv else 0.0) if t_start is None else float(t_start)
    hi = t_sim[-1] if t_end is None else float(t_end)
    eps = 1e-9
    ts = np.asarray(rec.t, np.float64) - time_offset  # the samples' simulation times
    keep = (ts >= max(lo, 0.0) - eps) & (ts <= min(hi, t_sim[-1]) + eps)
    n_fit = int(np.count_nonzero(keep))
    if n_fit < min_samples:
        raise RecordingError(
            f"{rec.source}: only {n_fit} recorded samples fall inside the simulated window "
            f"[{lo:g}, {hi:g}] s (recording [{rec.t[0]:.6g}, {rec.t[-1]:.6g}] s, time offset "
            f"{time_offset:g} s, simulation [0, {t_sim[-1]:.6g}] s); at least {min_samples} are "
            "needed"
        )
    ts = np.clip(ts[keep], 0.0, t_sim[-1])
    pos = ts / (t_sim[1] - t_sim[0])
    index = np.clip(np.floor(pos + 1e-9).astype(np.int64), 0, t_sim.size - 2)
    frac = np.clip(pos - index, 0.0, 1.0)
    y = np.asarray(rec.pos, np.float64)[keep]
    return Target(
        simulation, index, ts, y, frac, float(weight), rec.source, float(time_offset), qmetrics
    )


def _as_targets(items) -> list[Target]:
    out = []
    for i, it in enumerate(items):
        if isinstance(it, Target):
            out.append(it)
        elif isinstance(it, (tuple, list)) and len(it) in (2, 3):
            kw = it[2] if len(it) == 3 else {}
            out.append(prepare_target(it[0], it[1], **kw))
        else:
            raise ValueError(
                f"target {i}: expected a Target or (Simulation, recording[, kwargs]), got "
                f"{type(it).__name__}"
            )
    if not out:
        raise ValueError("no targets: give at least one (simulation, recording) pair")
    return out


# ----------------------------------------------------------------------------- traced maths


def head_positions(
    simulation: Simulation, params, *, checkpoint: bool | None = None, return_final=False
):
    """(n_log, 3) simulated head positions at the log samples, traceable (with
    ``return_final``: and the final SimState).

    ``checkpoint=None``: a single ``lax.scan`` over integrator steps emitting only the head
    position of the state at each step's start and keeping every ``log_every``-th (the same
    numbers as ``Simulator.rollout``'s ``Log.xpos[:, 0]``). The flat ``Simulator.rollout`` has the
    same single step body but writes the whole log each step; emitting 3 numbers instead keeps
    forward-mode tangents small, so this is the choice for ``jacfwd``. ``True``/``False``:
    ``Simulator.rollout`` with that ``checkpoint`` flag (reverse mode: ``True`` rematerialises
    each log interval).
    """
    sim = simulation.sim
    state = tie_to(sim.init(params, simulation.qpos0), params.ground)
    if checkpoint is not None:
        final, log = sim.rollout(params, state, checkpoint=checkpoint)
        xs = log.xpos[:, 0]
    else:
        head = sim.robot.link_body[0]

        def body(st, _):
            new, _, d_now = sim._step(params, st)
            return new, d_now.xpos[head]

        final, xs = jax.lax.scan(body, state, None, length=sim.n_steps)
        xs = xs[:: sim.log_every]
    return (xs, final) if return_final else xs


def synthetic_recording(
    simulation: Simulation,
    param_names,
    truth,
    *,
    rate_hz: float,
    noise_sigma: float = 0.0,
    drift_rate: float = 0.0,
    seed: int = 0,
    source: str = "synthetic",
) -> Trajectory:
    """A recording of ``simulation`` run with hidden values ``truth`` (P,) of ``param_names``
    (:mod:`cobrax.reparam` names), sampled at ``rate_hz`` in a random start frame with noise and
    drift (:func:`cobrax.recording.synthesize`): the test bench for :func:`calibrate`."""
    pset = resolve(param_names, simulation.params.ground)
    params = simulation.params._replace(
        ground=pset.apply(simulation.params.ground, np.asarray(truth, np.float64))
    )
    sim = simulation.sim
    _, log = jax.jit(sim.rollout)(params, sim.init(params, simulation.qpos0))
    return synthesize(
        np.asarray(log.t, np.float64),
        np.asarray(log.xpos[:, 0], np.float64),
        np.asarray(log.xquat[:, 0], np.float64),
        rate_hz=rate_hz,
        noise_sigma=noise_sigma,
        drift_rate=drift_rate,
        seed=seed,
        source=source,
    )


def _ground_flags(simulation: Simulation, final) -> jax.Array:
    """() int32: the ground model's must-be-zero counters summed (SCM: body-steps whose
    footprint left its window or the grid); 0 for ground models without counters."""
    counters = getattr(simulation.sim.ground, "counters", None)
    if counters is None:
        return jnp.zeros((), jnp.int32)
    return sum(jnp.asarray(v, jnp.int32) for v in counters(final.ground).values())


def _residual_aux(u, data, statics):
    """((N,) stacked residual, (T,) ground flags) for raw parameters u (P,). ``data``:
    per-target (base SimParams, index (M,), frac (M,), rec_xyz (M, 3), sqrt weight) pytree."""
    sims, pset, mode, comps, ck = statics
    theta = pset.to_physical(u)
    blocks, flags = [], []
    for simulation, (base, index, frac, y, sw) in zip(sims, data):
        params = base._replace(ground=pset.apply(base.ground, theta))
        s, final = head_positions(simulation, params, checkpoint=ck, return_final=True)
        f = frac.astype(s.dtype)[:, None]
        s = s[index] * (1.0 - f) + s[index + 1] * f  # the log at the recorded times
        y = y.astype(s.dtype)
        _, _, aligned, _ = align_jax(s, y, None, mode)
        blocks.append(((aligned - y)[:, comps] * sw).ravel())
        flags.append(_ground_flags(simulation, final))
    return jnp.concatenate(blocks), jnp.stack(flags)


def _residual(u, data, statics):
    return _residual_aux(u, data, statics)[0]


_CACHE: dict = {}


#: ``jacobian=`` choices of :func:`calibrate` (``auto``: ``secant`` on SCM ground, whose
#: multi-second loss the tangent misdescribes (measured, module docstring), else ``tangent``;
#: ``onesided``: ``secant``'s slope from one-sided differences, P + 1 rollouts per start)
JACOBIANS = ("auto", "tangent", "secant", "onesided")
#: default difference step of ``jacobian="secant"`` / ``"onesided"``, in raw (log / logit) units
SECANT_STEP = 0.05


def secant_jacobian(residual_aux, U, h, central=True):
    """(r (S, N), J (S, N, P), flags (S, T)) with J by differences at step ``h`` in each raw
    coordinate: ``residual_aux(u (P,)) -> (r (N,), flags (T,))`` at the points u, u ± h·e_p
    (central: 2P + 1 per start) or u, u + h·e_p (one-sided: P + 1; h < 0 gives the backward
    difference, and the mean of the two is the central one) of every start U (S, P),
    evaluated as one flat batch of forward rollouts (no tangents); r and flags are those at
    u. ``h`` may be traced (one compiled program serves both signs)."""
    S, P = U.shape
    E = h * jnp.eye(P, dtype=U.dtype)
    sides = [U[:, None], U[:, None] + E] + ([U[:, None] - E] if central else [])
    pts = jnp.concatenate(sides, 1)
    K = pts.shape[1]
    r_all, fl = jax.vmap(residual_aux)(pts.reshape(S * K, P))
    r_all = r_all.reshape(S, K, -1)
    if central:
        J = jnp.swapaxes(r_all[:, 1 : P + 1] - r_all[:, P + 1 :], 1, 2) / (2.0 * h)
    else:
        J = jnp.swapaxes(r_all[:, 1:] - r_all[:, :1], 1, 2) / h
    return r_all[:, 0], J, fl.reshape(S, K, -1)[:, 0]


def _compiled(targets, pset, mode, comps, grad, jacobian="tangent"):
    """Jitted functions for this problem's structure, cached so that repeated calls (a resumed
    run, tests, several recordings of the same shape) compile once. ``jac(U, data, h)`` gives
    (r, J, flags) of every start; ``h`` (a scalar array) is the difference step of the secant
    modes, unused by the tangent."""
    key = (tuple(id(t.simulation.sim) for t in targets), pset, mode, comps, grad, jacobian)
    hit = _CACHE.get(key)
    if hit is not None:
        return hit[0]
    sims = tuple(t.simulation for t in targets)
    fwd = (sims, pset, mode, comps, None)

    def res_jac(u, data):
        # one primal pass, P tangents (jvp vmapped over the basis): (r, J (N, P), flags (T,))
        def push(t):
            return jax.jvp(lambda v: _residual_aux(v, data, fwd), (u,), (t,), has_aux=True)

        r, J, flags = jax.vmap(push, out_axes=(None, 1, None))(jnp.eye(u.shape[0], dtype=u.dtype))
        return r, J, flags

    if jacobian in ("secant", "onesided"):
        central = jacobian == "secant"

        def jac_secant(U, data, h):
            res = lambda v: _residual_aux(v, data, fwd)  # noqa: E731
            return secant_jacobian(res, U, h.astype(U.dtype), central)

        jac = jax.jit(jac_secant)
    else:
        tangents = jax.vmap(res_jac, in_axes=(0, None))
        jac = jax.jit(lambda U, data, h: tangents(U, data))

    def loss_fwd(u, data):
        r = _residual(u, data, fwd)
        return jnp.sum(r * r) / r.shape[0]

    # screening: no tangents; one program for every Jacobian and gradient mode
    lkey = key[:4] + ("loss_only",)
    if lkey not in _CACHE:
        _CACHE[lkey] = (jax.jit(jax.vmap(loss_fwd, in_axes=(0, None))), sims)
    loss_only = _CACHE[lkey][0]
    if grad == "forward":

        def loss_grad(u, data, h):
            r, J, _ = jac(u, data, h)
            n = r.shape[-1]
            return jnp.sum(r * r, -1) / n, 2.0 * jnp.einsum("sn,snp->sp", r, J) / n

    else:
        rev = (sims, pset, mode, comps, True)

        def loss1(u, data):
            r = _residual(u, data, rev)
            return jnp.sum(r * r) / r.shape[0]

        vg = jax.jit(jax.vmap(jax.value_and_grad(loss1), in_axes=(0, None)))

        def loss_grad(u, data, h):
            return vg(u, data)

    fns = (loss_grad, jac, loss_only)
    # the Simulator objects are kept alive with the entry so their ids are not reused
    _CACHE[key] = (fns, sims)
    return fns


#: one background thread that compiles the Jacobian program while the screening runs
_AHEAD = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="cobrax-compile")
_AOT: dict = {}


def _compiled_for(fn, u_shape, dtype, data):
    """``fn`` (jitted, ``fn(u, data, h)``) compiled ahead of time for u of ``u_shape``,
    ``data``'s shapes and a scalar h of ``dtype``, cached
    (the jit's own cache does not see ahead-of-time compilations, so repeated calibrations in one
    process would otherwise compile again)."""
    leaves = tuple((a.shape, str(a.dtype)) for a in jax.tree.leaves(data))
    key = (id(fn), tuple(u_shape), str(jnp.dtype(dtype)), leaves)
    if key not in _AOT:
        u, h = jax.ShapeDtypeStruct(u_shape, dtype), jax.ShapeDtypeStruct((), dtype)
        _AOT[key] = (fn.lower(u, data, h).compile(), fn)
    return _AOT[key][0]


def _target_data(targets, dtype):
    return [
        (
            t.simulation.params,
            jnp.asarray(t.index),
            jnp.asarray(t.frac, dtype),
            jnp.asarray(t.rec_xyz, dtype),
            jnp.asarray(math.sqrt(t.weight), dtype),
        )
        for t in targets
    ]


# ----------------------------------------------------------------------------- optimisation


class TrainState(NamedTuple):
    """u: (S, P) raw parameters per start; opt_state: optax state (leading axis S); step: ()
    int32 iterations done; history: (steps, S) loss before each iteration (NaN = not yet)."""

    u: jax.Array
    opt_state: Any
    step: jax.Array
    history: jax.Array


class LMState(NamedTuple):
    """Levenberg–Marquardt state per start (leading axis S in :class:`TrainState`): the last
    accepted point's raw parameters ``u`` (P,), normal matrix ``A = JᵀJ`` (P, P), ``b = Jᵀr``
    (P,) and loss ``L`` (); the damping ``lam`` () and Nielsen's rejection factor ``nu`` (); the
    step ``du`` (P,) proposed from ``u`` and its predicted loss reduction ``pred`` (); ``conv``
    () int32 1 once the start met the tolerance (it then stays at ``u``); ``reason`` () int32
    (:data:`LM_REASONS`); ``iters`` () int32 iterations the start was live; ``radius`` () the
    trust-region box half-width (≤ ``_MAX_STEP``)."""

    u: jax.Array
    A: jax.Array
    b: jax.Array
    L: jax.Array
    lam: jax.Array
    nu: jax.Array
    du: jax.Array
    pred: jax.Array
    conv: jax.Array
    reason: jax.Array
    iters: jax.Array
    radius: jax.Array


#: per-start stopping reasons of :func:`_lm_update` (``LMState.reason``)
LM_REASONS = {
    0: None,
    1: "ftol: an accepted step changed the loss by <= tol (relative), actual and predicted",
    2: "gtol: the residual is orthogonal to every Jacobian column (|cos| <= tol)",
    3: "xtol: the next step is <= tol in every raw parameter (relative change of theta)",
    4: "stall: the trust region shrank 32-fold (5 net halvings by rejected or poorly "
    "predicted steps: a noise or non-smooth plateau)",
}
_LAM0 = 1e-3  # initial damping, relative to the Marquardt-scaled (unit-diagonal) normal matrix
_LAM_MAX = 1e20
_MAX_STEP = 0.5  # trust-region bound on |du_j| in raw units (a factor e^0.5 for log parameters)
# stall test: a start whose box has shrunk to this (5 net halvings by rejected steps or by accepted
# ones the model predicted badly, rho < 1/4) stops. Measured on the CPU analog of the headline fit
# with 2 mm noise: the best start reached its plateau (2.785e-6) at iteration 7 and then spent 12
# more halving the box from 0.5 down to xtol's 1e-4, every trial rejected.
_STALL_RADIUS = _MAX_STEP / 32


def _lm_init(u):
    p = u.shape[-1]
    z = jnp.zeros_like(u[..., 0])
    i = jnp.zeros(u.shape[:-1], jnp.int32)
    return LMState(
        u, jnp.zeros(u.shape + (p,), u.dtype), jnp.zeros_like(u), z + jnp.inf, z + _LAM0,
        z + 2.0, jnp.zeros_like(u), z, i, i, i, z + _MAX_STEP,
    )  # fmt: skip


def _lm_step(A, b, lam, max_step=_MAX_STEP):
    """The damped Gauss–Newton step in a box trust region |du_j| ≤ ``max_step`` (raw units).

    Minimises the damped model q(du) = bᵀdu + ½ duᵀ H du, H = A + λ D, D = diag A
    (+ 1e-6 tr A / P; Marquardt scaling) over the box by an active-set pass: solve without the
    box, fix every component beyond it at the bound (its sign), re-solve the free components
    with the fixed ones moved to the right-hand side, and repeat (at most P rounds; a last
    violation is clipped). Fixing a component changes the best values of the others through
    H's off-diagonal terms, which plain clipping ignores, while scaling the whole step back
    (or raising λ until it fits) shrinks the identified directions with an uninformed one:
    measured on the rigid-law test fit, where μ_s and v_crit see 10⁻⁷ of μ_d's curvature,
    λ-raising crawled (μ_d 0.0012 per step vs the 0.32 the box step takes). Safeguard: if the
    result does not decrease q (possible for an active set guessed wrong), the unboxed step
    scaled into the box is used, which always does. So the predicted reduction of the step
    taken is positive and a direction without information (A's row ≈ 0) cannot throw a
    parameter to its bound. Returns du (P,)."""
    p = b.shape[0]
    d = jnp.diag(A) + 1e-6 * jnp.trace(A) / p + jnp.finfo(A.dtype).tiny
    H = A + lam * jnp.diag(d)
    eye = jnp.eye(p, dtype=A.dtype)
    free = jnp.ones(p, bool)
    fixed = jnp.zeros_like(b)
    du = du0 = jnp.linalg.solve(H, -b)
    for _ in range(p):  # P is small and static: unrolled
        over = free & (jnp.abs(du) > max_step)
        fixed = jnp.where(over, jnp.sign(du) * max_step, fixed)
        free = free & ~over
        ff = free[:, None] & free[None, :]
        rhs = jnp.where(free, -b - H @ jnp.where(free, 0.0, fixed), 0.0)
        x = jnp.linalg.solve(jnp.where(ff, H, eye), rhs)
        du = jnp.where(free, x, fixed)
    du = jnp.clip(du, -max_step, max_step)
    scaled = du0 * jnp.minimum(1.0, max_step / jnp.maximum(jnp.max(jnp.abs(du0)), 1e-30))
    descent = b @ du + 0.5 * (du @ (H @ du)) < 0
    return jnp.where(descent, du, scaled)


@jax.jit
def _lm_update(state: TrainState, r, J, tol=1e-4):
    """One pure Levenberg–Marquardt iteration for all starts from the residual r (S, N) and
    Jacobian J (S, N, P) evaluated at ``state.u`` (the points proposed last iteration).

    Per start (``jax.vmap``): the gain ratio ρ = (L_acc − L) / pred compares the actual loss
    reduction with the one the Gauss–Newton model predicted for the step taken. ρ > 0 accepts
    the point, and Nielsen's rule (1999) updates the damping, λ ← λ·max(1/3, 1 − (2ρ − 1)³),
    ν ← 2; otherwise the start returns to its accepted point with λ ← λ·ν, ν ← 2ν and the box
    radius is halved. On acceptance the radius doubles (up to 0.5) for ρ > 3/4, halves for
    ρ < 1/4 and stays otherwise (Nocedal & Wright, Alg. 4.1). The next
    step is :func:`_lm_step` (Marquardt scaling, box trust region).
    Convergence (any of, with
    ``tol``): an accepted step whose actual and predicted relative loss reductions are both
    ≤ tol (ftol); every |cos| between the residual and a Jacobian column ≤ tol (gtol, MINPACK's
    scaled gradient); the next step ≤ tol in every raw parameter (xtol); the box radius, halved
    on each rejection and each poorly predicted acceptance, has fallen to 1/32 of its maximum
    (stall: the loss is at a noise or
    non-smooth plateau the Gauss–Newton model cannot see; off with tol = 0). A converged start
    stays at its accepted point (later evaluations repeat it) and its state is frozen; the
    caller's stop rule (:func:`_run_should_stop`) reads ``conv`` and ``L``."""

    def one(u, lm, r, J):
        n = r.shape[0]
        tiny = jnp.finfo(r.dtype).tiny
        L = jnp.sum(r * r) / n
        live = lm.conv == 0
        first = ~jnp.isfinite(lm.L)
        rho = (lm.L - L) / jnp.where(lm.pred > 0, lm.pred, 1.0)
        rho = jnp.where(lm.pred > 0, rho, -jnp.inf)
        ok = jnp.isfinite(L) & (first | ((L < lm.L) & (rho > 0)))
        A = jnp.where(ok, J.T @ J, lm.A)
        b = jnp.where(ok, J.T @ r, lm.b)
        ua = jnp.where(ok, u, lm.u)
        La = jnp.where(ok, L, lm.L)
        shrink = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        lam = jnp.where(ok, jnp.where(first, lm.lam, lm.lam * shrink), lm.lam * lm.nu)
        lam = jnp.clip(lam, 1e-12, _LAM_MAX)
        nu = jnp.where(ok, 2.0, jnp.minimum(2.0 * lm.nu, 2.0**30))
        # trust-region radius: halved on a rejection (a step pinned at the box's corner does
        # not shrink with λ, measured: six identical rejected trials on SCM). On an acceptance
        # Nocedal & Wright's rule 4.1: a poor model fit (ρ < 1/4) halves it too, a good one
        # (ρ > 3/4) doubles it towards _MAX_STEP; a noise plateau's tiny gains (ρ ~ 0.01) then
        # shrink it towards the stall test instead of resetting it
        grow = jnp.where(rho > 0.75, 2.0, jnp.where(rho < 0.25, 0.5, 1.0))
        grow = jnp.where(first, 1.0, grow)
        radius = jnp.where(ok, jnp.minimum(grow * lm.radius, _MAX_STEP), 0.5 * lm.radius)
        du = _lm_step(A, b, lam, radius)
        pred = -(2.0 * (b @ du) + du @ (A @ du)) / n
        # convergence tests
        scale = jnp.maximum(lm.L, tiny)
        ftol = ok & ~first & (lm.L - L <= tol * scale) & (lm.pred <= tol * scale)
        rr = n * La
        colsq = jnp.diag(A)
        cos = jnp.where(colsq > 0, jnp.abs(b) / jnp.sqrt(colsq * rr + tiny), 0.0)
        gtol = jnp.isfinite(La) & (jnp.max(cos) <= tol)
        xtol = jnp.isfinite(La) & (jnp.max(jnp.abs(du)) <= tol)
        stall = jnp.isfinite(La) & (radius <= _STALL_RADIUS) & (tol > 0)
        done = ftol | gtol | xtol | stall
        reason = jnp.where(
            ftol, 1, jnp.where(gtol, 2, jnp.where(xtol, 3, jnp.where(stall, 4, 0)))
        ).astype(jnp.int32)
        du = jnp.where(done, 0.0, du)
        new = LMState(
            ua, A, b, La, lam, nu, du, jnp.where(done, 0.0, pred), done.astype(jnp.int32),
            reason, lm.iters + 1, radius,
        )  # fmt: skip
        new = jax.tree.map(lambda a, o: jnp.where(live, a, o), new, lm)
        return new.u + new.du, new, L

    u, lm, L = jax.vmap(one)(state.u, state.opt_state, r, J)
    history = state.history.at[state.step].set(L)
    return TrainState(u, lm, state.step + 1, history)


#: run-level stop rules of :func:`calibrate` (``stop=``)
STOP_RULES = ("all", "best", "settled")
#: ``stop="settled"``: the run stops once the lowest loss found has improved by less than
#: SETTLE_CHI2 units of χ² over the last SETTLE_WINDOW iterations
SETTLE_WINDOW = 3
SETTLE_CHI2 = 1.0
#: settings a run config written before ``stop``/``basin_ratio``/``jacobian`` existed implied
#: (resume)
_SETTINGS_BEFORE_STOP_RULE = dict(
    stop="all", basin_ratio=2.0, jacobian="tangent", secant_step=SECANT_STEP,
    prune_to=None, prune_after=None,
)  # fmt: skip


def _run_should_stop(
    conv, L, rule: str = "all", basin_ratio: float = 2.0, confirm: float = 0.1,
    dof: int | None = None,
) -> str | None:  # fmt: skip
    """The run-level stop decision of the LM loop from the per-start convergence flags ``conv``
    (S,) (``LMState.conv``, non-zero = converged and frozen) and accepted-point losses ``L`` (S,)
    (``LMState.L``; NaN/±inf count as the worst loss, +inf).

    ``"converged"`` when every start has converged (either rule). With ``rule="best"`` also
    ``"best_converged"`` when the lowest loss L_b is finite, a start with that loss has
    converged, and no start still moving has (1 + ``confirm``)·L_b ≤ L < ``basin_ratio``·L_b.
    A moving start in that band could still overtake the best, so the run waits for it (or for
    its convergence). One at or beyond ``basin_ratio``·L_b is in a worse basin and not worth
    more iterations. One within ``confirm`` of L_b has reached the best's loss, within the
    tolerance that :func:`convergence` counts as confirming it: given the residual ``dof``, also
    within Δχ² = dof·ΔL/L_b ≤ 4 (``DELTA_CHI2_2SIGMA``; 10 % alone is 44 units at the headline's
    441 dof, a statistically different point). Measured on the CPU analog of the headline fit
    with 2 mm noise: the best start stalled at iteration 12, and the second crept on at +2 % of
    its loss until the budget ran out. Otherwise None (go on). Pure, host-side (numpy)."""
    conv = np.asarray(conv) != 0
    if conv.size and bool(np.all(conv)):
        return "converged"
    if rule != "best" or not conv.any():
        return None
    L = np.asarray(L, np.float64)
    L = np.where(np.isfinite(L), L, np.inf)
    lb = float(np.min(L))
    if not math.isfinite(lb) or not bool(np.any(conv & (L == lb))):
        return None
    Lm = L[~conv]
    confirm = _confirm_band(confirm, dof)
    if bool(np.any((Lm >= (1.0 + confirm) * lb) & (Lm < basin_ratio * lb))):
        return None
    return "best_converged"


def _settled(history, n_done: int, dof: int, pred_best: float | None = None,
             window: int = SETTLE_WINDOW, chi2: float = SETTLE_CHI2) -> str | None:  # fmt: skip
    """The ``stop="settled"`` test: ``"settled"`` when the lowest loss evaluated so far has
    fallen by less than ``chi2`` units of χ² over the last ``window`` iterations and the
    Gauss–Newton model no longer promises that much either (``pred_best``: the predicted loss
    reduction of the best start's pending step, ``LMState.pred``; None skips that test), else
    None. Without the second test a run of rejected trials looks settled: measured on the
    float64 CPU analog, three rejections after iteration 1 stopped it 29 χ² units above the
    truth's loss.

    ``history`` (steps, S): the loss of every start at each evaluation (NaN = not yet); with LM
    an accepted point is the lowest loss its start has seen, so the running minimum over
    ``history[:n_done]`` is the best accepted loss L_b. With σ² ≈ N L_b / dof (the residual
    variance the report estimates) a fall ΔL is Δχ² = N ΔL / σ² = dof ΔL / L_b: less than one
    unit means the best fit moved by less than 1σ of any one parameter combination's profile
    (the data cannot tell the points apart), so more iterations spend time on changes inside
    the reported intervals. Measured on the headline fit (H100, session 8, 32 starts, 743
    residuals of the 30 Hz recording then resampled onto the 50 Hz log, 2 mm noise; now 450
    fitted as recorded): the best loss fell 2.63 → 2.48e-6 m² and then by Δχ² < 1 over
    iterations 5-8 (run A) and 2-11 (run B). Noise-free fits (L_b → rounding) keep falling by
    many units per iteration and do not stop by it. Pure, host-side (numpy)."""
    if n_done <= window:
        return None
    h = np.asarray(history, np.float64)[:n_done]
    h = np.where(np.isfinite(h), h, np.inf)
    run = np.minimum.accumulate(h.min(1))
    lb, old = float(run[-1]), float(run[-1 - window])
    if not (math.isfinite(lb) and lb > 0 and math.isfinite(old)):
        return None
    if pred_best is not None and not (float(pred_best) * dof / lb < chi2):
        return None
    return "settled" if (old - lb) * dof / lb < chi2 else None


def _optimizer(name: str, lr: float) -> optax.GradientTransformation | None:
    if name in ("lm", "gauss-newton"):
        return None
    makers = {"adam": optax.adam, "sgd": optax.sgd, "adamw": optax.adamw, "lion": optax.lion}
    if name not in makers:
        raise ValueError(f"unknown optimizer {name!r}; expected one of {sorted(makers)}")
    return makers[name](lr)


def _make_update(opt):
    @jax.jit
    def update(state: TrainState, loss, grads):
        """One pure optax step for all starts: (state, loss (S,), grads (S, P)) → state."""
        upd, opt_state = jax.vmap(opt.update)(grads, state.opt_state, state.u)
        u = jax.vmap(optax.apply_updates)(state.u, upd)
        history = state.history.at[state.step].set(loss)
        return TrainState(u, opt_state, state.step + 1, history)

    return update


# ----------------------------------------------------------------------------- uncertainty


def residual_dof(n_resid: int, n_params: int, n_nuisance: int = 0) -> int:
    """Degrees of freedom of the residual variance σ² = ‖r‖² / dof (at least 1)."""
    return max(n_resid - n_params - n_nuisance, 1)


def identifiability(
    J,
    r,
    names: Sequence[str],
    *,
    n_nuisance: int = 0,
    rel_threshold: float = 1e-4,
    max_sigma_log: float = 1.0,
) -> dict:
    """Gauss–Newton / Laplace uncertainty and Fisher eigen-analysis.

    Args:
        J: (N, P) Jacobian of the residual w.r.t. log θ at the optimum.  r: (N,) residual.
        names: (P,) parameter names.  n_nuisance: other fitted degrees of freedom (alignment).
        rel_threshold: eigenvalues of JᵀJ below ``rel_threshold · λ_max`` are unidentifiable
            (numerically degenerate: the data see only a combination, whatever the noise).
        max_sigma_log: an eigen-direction v_k whose standard deviation √(σ²/λ_k) in log θ
            exceeds this is unidentifiable too (statistically unconstrained at this noise level:
            1.0 means a 2σ interval wider than a factor e² either way).

    Returns:
        dict with ``sigma2`` (residual variance), ``sigma_log`` (P,) standard deviations of
        log θ (inf where the direction carries no information), ``cov_log`` (P, P),
        ``eigenvalues`` (P,) of JᵀJ ascending, ``relative_eigenvalues``, ``eigenvectors`` (P, P)
        columns, ``unidentifiable`` (list of directions: eigenvalue, relative, combination
        {name: loading}, sigma_log along it, reason, text) and ``identifiable`` (P,) bools
        (False for every parameter loading ≥ 0.2 on an unidentifiable direction).
    """
    J = np.asarray(J, np.float64)
    r = np.asarray(r, np.float64)
    if not (np.isfinite(J).all() and np.isfinite(r).all()):
        raise FloatingPointError("non-finite residual or Jacobian at the optimum (diverged?)")
    n, p = J.shape
    dof = residual_dof(n, p, n_nuisance)
    s2 = float(r @ r / dof)
    lam, V = np.linalg.eigh(J.T @ J)
    lam = np.maximum(lam, 0.0)
    lmax = float(lam.max()) if lam.size else 0.0
    rel = lam / lmax if lmax > 0 else np.zeros_like(lam)
    with np.errstate(divide="ignore"):
        inv = np.where(lam > 0, 1.0 / np.where(lam > 0, lam, 1.0), np.inf)
    with np.errstate(invalid="ignore"):
        sig_dir = np.sqrt(s2 * inv)  # 1σ along each eigen-direction, log θ units
    degenerate = rel < rel_threshold
    loose = ~degenerate & (sig_dir > max_sigma_log)
    weak = degenerate | loose
    V2 = V**2
    with np.errstate(invalid="ignore"):
        contrib = np.where(V2 > 1e-30, V2 * inv[None, :], 0.0)
    var = s2 * contrib.sum(1)
    cov = s2 * (V * np.where(np.isfinite(inv), inv, 0.0)) @ V.T
    flagged = np.zeros(p, bool)
    dirs = []
    for k in np.flatnonzero(weak):
        v = V[:, k] * np.sign(V[np.argmax(np.abs(V[:, k])), k])
        flagged |= np.abs(v) >= 0.2
        comb = {nm: float(c) for nm, c in zip(names, v) if abs(c) >= 0.05}
        text = " ".join(f"{c:+.3f}*log({nm})" for nm, c in comb.items())
        reason = (
            f"relative eigenvalue {rel[k]:.2e} < {rel_threshold:g}"
            if degenerate[k]
            else f"sigma along it {sig_dir[k]:.3g} > {max_sigma_log:g} (log units)"
        )
        dirs.append(
            dict(
                eigenvalue=float(lam[k]),
                relative=float(rel[k]),
                sigma_log=float(sig_dir[k]) if np.isfinite(sig_dir[k]) else None,
                combination=comb,
                reason=reason,
                text=text,
            )
        )
    return dict(
        sigma2=s2,
        dof=dof,
        sigma_log=np.sqrt(var),
        cov_log=cov,
        eigenvalues=lam,
        relative_eigenvalues=rel,
        eigenvectors=V,
        unidentifiable=dirs,
        identifiable=~flagged,
        rel_threshold=rel_threshold,
        max_sigma_log=max_sigma_log,
    )


#: Δχ² of one parameter's 2σ (95.4 %) profile-likelihood interval
DELTA_CHI2_2SIGMA = 4.0


def _confirm_band(rel: float, dof: int | None, delta_chi2: float = DELTA_CHI2_2SIGMA) -> float:
    """The relative loss band within which another start confirms the best (L ≤ (1 + band)·L_b):
    ``rel``, and given the residual ``dof`` also Δχ² = dof·ΔL/L_b ≤ ``delta_chi2``. Shared by
    the run's stop rule (:func:`_run_should_stop`) and the report (:func:`convergence`)."""
    return rel if dof is None else min(rel, delta_chi2 / max(dof, 1))


def multistart_interval(
    interval, theta_starts, final_losses, best: int, sigma2: float, n_resid: int,
    delta_chi2: float = DELTA_CHI2_2SIGMA,
) -> dict:  # fmt: skip
    """Widen the local (Laplace) 2σ intervals by the other starts that fit as well as the best.

    A start s whose loss L_s is within Δχ²_s = N (L_s − L_b) / σ² ≤ ``delta_chi2`` of the best's
    L_b is a point where the likelihood is inside the 2σ region of a one-parameter profile:
    the profile of parameter j at θ_s,j is at most L_s, so θ_s,j lies inside the profile
    likelihood's 2σ interval of j. The Laplace interval, from the curvature at the best point,
    misses such points where the valley of good fits is curved or has several minima (measured:
    two H100 runs of the headline fit ended at φ 24.9 ± 1.0° and 33.4 ± 1.0° with Δχ² 0.8
    between their losses, before :class:`Target` fitted samples as recorded). Returned
    interval per parameter: the hull of the Laplace interval and every such start's value; a
    lower bound of the profile interval, tighter with more starts.

    Args:
        interval: (P, 2) Laplace 2σ intervals at the best.  theta_starts: (S, P) every start's
            final estimate.  final_losses: (S,) their losses (mean squared residual; inf/NaN
            where diverged).  best: the best start.  sigma2: residual variance σ² (per
            residual, from :func:`identifiability`).  n_resid: N residuals in the loss.
        delta_chi2: the threshold (4: 2σ of one parameter).

    Returns:
        dict with ``interval`` (P, 2), ``members`` (indices of the starts within the threshold,
        the best included), ``delta_chi2`` (S,) of every start (inf where non-finite) and
        ``widened`` (P,) bools (the hull is wider than the Laplace interval).
    """
    interval = np.asarray(interval, np.float64)
    th = np.asarray(theta_starts, np.float64)
    L = np.asarray(final_losses, np.float64)
    L = np.where(np.isfinite(L), L, np.inf)
    with np.errstate(invalid="ignore"):
        d = n_resid * (L - L[best]) / max(float(sigma2), np.finfo(np.float64).tiny)
    d = np.where(np.isfinite(d), d, np.inf)
    members = np.flatnonzero(d <= delta_chi2)
    vals = th[members]
    lo = np.fmin(interval[:, 0], vals.min(0))
    hi = np.fmax(interval[:, 1], vals.max(0))
    out = np.stack([lo, hi], 1)
    widened = (lo < interval[:, 0]) | (hi > interval[:, 1])
    return dict(interval=out, members=members, delta_chi2=d, widened=widened)


# ----------------------------------------------------------------------------- result


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Outcome of :func:`calibrate` (host NumPy).

    Attributes:
        names: (P,) parameter names.  theta: (P,) best estimate, physical units.
        sigma: (P,) 1σ in physical units (delta method, θ·σ_log).  sigma_log: (P,) 1σ of log θ.
        interval: (P, 2) 2σ interval θ·exp(∓2σ_log).  identifiable: (P,) bools.
        theta_starts: (S, P) final estimate of every start.  final_losses: (S,).
        best_start: index of the best start.  history: (iterations, S) loss per iteration
            run (fewer rows than ``steps`` when LM stopped early).
        theta0: (S, P) initial guesses.  analysis: :func:`identifiability`'s dict.
        residual: (N,) at the optimum.  fitted: list over targets of (M, 3) aligned simulated
            head positions at the optimum.  wall_time_s: time of this call.  report: the dict
            written to ``calibration.json`` (or that would be).
    """

    names: list[str]
    theta: np.ndarray
    sigma: np.ndarray
    sigma_log: np.ndarray
    interval: np.ndarray
    identifiable: np.ndarray
    theta_starts: np.ndarray
    final_losses: np.ndarray
    best_start: int
    history: np.ndarray
    theta0: np.ndarray
    analysis: dict
    residual: np.ndarray
    fitted: list
    wall_time_s: float
    report: dict

    def as_dict(self) -> dict[str, float]:
        return dict(zip(self.names, self.theta.tolist()))


def _rec_digest(t: Target) -> str:
    h = hashlib.sha256(np.ascontiguousarray(t.rec_xyz).tobytes())
    h.update(np.ascontiguousarray(t.index).tobytes())
    h.update(np.ascontiguousarray(t.frac).tobytes())
    return h.hexdigest()[:16]


def _take_rows(rows, new, old):
    """Per start (leading axis): ``new``'s entries where ``rows``, ``old``'s elsewhere."""
    rows = jnp.asarray(rows)
    return jax.tree.map(
        lambda a, b: jnp.where(rows.reshape(rows.shape + (1,) * (a.ndim - 1)), a, b), new, old
    )


def _run_config(targets, pset, settings) -> dict:
    return dict(
        params=describe(pset),
        settings=settings,
        targets=[
            dict(
                source=t.source,
                weight=t.weight,
                time_offset=t.time_offset,
                samples=int(t.index.size),
                t_window=[float(t.t[0]), float(t.t[-1])],
                data_sha256=_rec_digest(t),
                config=to_dict(t.simulation.cfg),
            )
            for t in targets
        ],
    )


def _ckpt_dir(out_dir):
    return os.path.join(os.path.abspath(out_dir), "checkpoints")


def _manager(out_dir):
    import orbax.checkpoint as ocp

    opts = ocp.CheckpointManagerOptions(max_to_keep=2, create=True)
    return ocp.CheckpointManager(_ckpt_dir(out_dir), options=opts)


def _to_host(tree):
    return jax.tree.map(np.asarray, tree)


def calibrate(
    targets,
    param_names,
    *,
    starts: int = 4,
    keep: int | None = None,
    prune_to: int | None = None,
    prune_after: int = 3,
    steps: int = 100,
    tol: float = 1e-4,
    stop: str = "all",
    basin_ratio: float = 2.0,
    lr: float = 0.05,
    seed: int = 0,
    optimizer: str = "lm",
    align_mode: str = "yaw",
    components: str = "xyz",
    grad: str = "forward",
    jacobian: str = "auto",
    secant_step: float = SECANT_STEP,
    init: np.ndarray | None = None,
    init_ranges: dict[str, tuple[float, float]] | None = None,
    init_spread: float = 3.0,
    include_nominal: bool = True,
    rel_threshold: float = 1e-4,
    max_sigma_log: float = 1.0,
    out_dir: str | None = None,
    resume: bool = False,
    checkpoint_every: int = 10,
    max_steps_this_run: int | None = None,
    progress: bool = True,
    plot: bool = True,
) -> CalibrationResult | None:
    """Fit ``param_names`` to the targets; see the module docstring for the maths.

    Args:
        targets: list of :class:`Target`, or of ``(Simulation, recording[, prepare_kwargs])``
            (prepared with :func:`prepare_target`). All must use the same terrain model; each
            target's base parameters (gait, other ground params) come from its own config.
        param_names: list or comma-separated string of :mod:`cobrax.reparam` names.
        starts: multi-start size: initial guesses drawn (vmapped).
        keep: screen the starts first: evaluate the loss at every initial guess (forward
            rollouts only, no tangents: ~1/(P+1) of an LM iteration) and optimise only the
            ``keep`` lowest (None: all ``starts``). The screening is saved beside the
            checkpoints, so a resumed run keeps the same starts.
        prune_to, prune_after: LM only: after ``prune_after`` iterations go on with only the
            ``prune_to`` optimised starts of lowest accepted loss (None: no pruning; must be
            fewer than the optimised starts). Their Jacobian program is compiled in the
            background during the first iterations; the choice is saved beside the checkpoints
            (``pruning.json``), so a resumed run keeps the same starts. The report's
            per-start arrays then refer to the pruned starts, and ``report["pruning"]`` lists
            every optimised start's losses up to the pruning.
        steps: most optimiser iterations.  lr: step (optax optimizers).
        tol: Levenberg–Marquardt convergence tolerance (:func:`_lm_update`: relative loss
            change of an accepted step, |cos| of the residual with each Jacobian column, largest
            raw step). A start that meets it stops moving; the run stops early by ``stop``,
            else after ``steps`` (``report["stop_reason"] == "max_steps"``). 0 disables the
            test. The optax optimizers ignore it.
        stop: the run-level stop rule (LM only; :func:`_run_should_stop`). ``"all"``: stop when
            every optimised start has converged (``stop_reason == "converged"``). ``"best"``:
            also stop as soon as the start with the lowest accepted loss (NaN/inf worst) has
            converged and every start still moving has a loss ≥ ``basin_ratio`` × the best's
            or within 10 % and Δχ² ≤ 4 of it (it then confirms the best) (``"best_converged"``;
            ``"converged"`` when all have): a moving start between the two could still overtake
            the best, so the run waits for it. The still-moving
            starts are then reported at their last accepted points (their pending proposals
            are not evaluated). Every start costs the same per iteration (one vmapped program),
            so ``"best"`` stops paying for starts in worse basins; the best estimate is the same
            as with ``"all"`` unless a worse start would later have overtaken it. The optax
            optimizers have no per-start convergence: ``"best"`` is a ValueError there.
            ``"settled"``: ``"best"``'s rules, and also stop when the lowest loss has fallen by
            less than one unit of χ² (N ΔL / σ²) over the last 3 iterations and the best start's
            next step predicts less than that too (:func:`_settled`;
            ``"settled"``): the fit is converged at the noise level, its remaining moves inside
            the reported intervals. Starts then end at their accepted points.
        basin_ratio: the factor of ``stop="best"`` (a finite number > 1; on the mean-square
            loss, so 2 is √2 in RMSE).
        seed: draws the initial guesses (start 0 is the configs' nominal values when
            ``include_nominal``).  init: (S, P) explicit physical initial guesses instead.
        init_ranges, init_spread: see :meth:`cobrax.reparam.ParamSet.sample`.
        optimizer: optax ``adam`` | ``adamw`` | ``sgd`` | ``lion``, or ``lm`` (Levenberg–Marquardt
            on the residual Jacobian, :func:`_lm_update`; ``lr`` unused; converges in far fewer
            iterations for small P).  align_mode: ``yaw`` | ``se3``.
        components: ``xyz`` or ``xy`` (head coordinates in the residual).
        grad: ``forward`` | ``reverse`` (module docstring).
        jacobian: how the LM (and ``grad="forward"``) gets ∂r/∂u: ``tangent`` (forward-mode
            AD, exact on the current contact branch) or ``secant`` (central differences at
            ``secant_step`` raw units, 2P + 1 forward rollouts per start: the slope over that
            scale, for long horizons where the tangent describes small-scale roughness, not
            the loss; module docstring) or ``onesided`` (the LM on one-sided differences,
            P + 1 rollouts per start; the reported covariance still from central differences,
            at the cost of one more evaluation). ``auto`` (default): ``secant`` on SCM ground,
            ``tangent`` on rigid and compliant ground (the report's ``settings.jacobian``
            says which ran).  secant_step: that step (> 0; 0.05 is 5 % in a log parameter).
        rel_threshold, max_sigma_log: identifiability thresholds (:func:`identifiability`).
        out_dir: where checkpoints, ``calibration.json`` and ``fit.png`` go (None: nothing written).
        resume: continue from ``out_dir``'s last checkpoint (must have the same run config).
        checkpoint_every: iterations between checkpoints.
        max_steps_this_run: stop after this many iterations in this call (a checkpoint is saved;
            returns None unless all ``steps`` are done or the ``stop`` rule is met) — for
            time-limited jobs and tests.
        progress: tqdm bar with the best loss.  plot: write ``fit.png``.

    Returns:
        :class:`CalibrationResult`, or None when stopped by ``max_steps_this_run`` before the
        run finished (all ``steps`` done or the ``stop`` rule met).

    Everything is validated before any work and before anything is written: ValueError for
    bad names/arguments, RecordingError for bad recordings or quality rejections.
    """
    t_wall = time.perf_counter()
    if not isinstance(stop, str) or stop not in STOP_RULES:
        raise ValueError(f"stop must be one of {list(STOP_RULES)}, got {stop!r}")
    ok_ratio = isinstance(basin_ratio, numbers.Real) and not isinstance(basin_ratio, bool)
    if not (ok_ratio and math.isfinite(basin_ratio) and basin_ratio > 1):
        raise ValueError(f"basin_ratio must be a finite number > 1, got {basin_ratio!r}")
    keep = starts if keep is None else keep
    counts = dict(starts=starts, keep=keep, steps=steps, checkpoint_every=checkpoint_every)
    for nm, v in counts.items():
        if not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{nm} must be an integer >= 1, got {v!r}")
    if keep > starts:
        raise ValueError(f"keep must be <= starts ({starts}), got {keep}")
    if prune_to is not None:
        for nm, v in dict(prune_to=prune_to, prune_after=prune_after).items():
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{nm} must be an integer >= 1, got {v!r}")
        if prune_to >= keep:
            raise ValueError(f"prune_to must be < the optimised starts ({keep}), got {prune_to}")
        if prune_after >= steps:
            raise ValueError(f"prune_after must be < steps ({steps}), got {prune_after}")
        if optimizer not in ("lm", "gauss-newton"):
            raise ValueError(f"prune_to needs optimizer 'lm' (accepted losses), got {optimizer!r}")
    targets = _as_targets(targets)
    if not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"lr must be > 0, got {lr}")
    if not (tol >= 0 and math.isfinite(tol)):
        raise ValueError(f"tol must be a number >= 0, got {tol}")
    if align_mode not in _N_ALIGN:
        raise ValueError(f"align_mode must be one of {sorted(_N_ALIGN)}, got {align_mode!r}")
    if components not in _COMPS:
        raise ValueError(f"components must be one of {sorted(_COMPS)}, got {components!r}")
    if grad not in ("forward", "reverse"):
        raise ValueError(f"grad must be 'forward' or 'reverse', got {grad!r}")
    if jacobian not in JACOBIANS:
        raise ValueError(f"jacobian must be one of {list(JACOBIANS)}, got {jacobian!r}")
    ok_step = isinstance(secant_step, numbers.Real) and not isinstance(secant_step, bool)
    if not (ok_step and math.isfinite(secant_step) and secant_step > 0):
        raise ValueError(f"secant_step must be a finite number > 0, got {secant_step!r}")
    if max_steps_this_run is not None and max_steps_this_run < 1:
        raise ValueError(f"max_steps_this_run must be >= 1, got {max_steps_this_run}")
    opt = _optimizer(optimizer, lr)
    if opt is None and grad != "forward":
        raise ValueError(f"optimizer {optimizer!r} needs grad='forward' (it uses the Jacobian)")
    if opt is not None and stop != "all":
        raise ValueError(
            f"stop={stop!r} needs optimizer 'lm' (per-start convergence); optimizer {optimizer!r} "
            f"has none: use stop='all'"
        )
    models = {t.simulation.cfg.terrain.model for t in targets}
    if len(models) != 1:
        raise ValueError(f"all targets must use one terrain model, got {sorted(models)}")
    model = models.pop()
    if jacobian == "auto":
        jacobian = "secant" if model == "scm" else "tangent"
    where = f"terrain model {model!r}"
    psets = [resolve(param_names, t.simulation.params.ground, where) for t in targets]
    pset = psets[0]
    if any(p.paths != pset.paths for p in psets):
        raise ValueError("the targets' ground params differ in structure")
    P = len(pset)
    nominal = pset.get(targets[0].simulation.params.ground)
    if init is not None:
        theta0 = np.asarray(init, np.float64)
        if theta0.shape != (starts, P):
            raise ValueError(f"init must be (starts, P) = ({starts}, {P}), got {theta0.shape}")
    else:
        rng = np.random.default_rng(seed)
        theta0 = pset.sample(rng, starts, nominal, ranges=init_ranges, spread=init_spread)
        if include_nominal:
            eps = 1e-6
            theta0[0] = [
                min(max(v, s.lo + eps * (s.hi - s.lo)), s.hi - eps * (s.hi - s.lo))
                if s.transform == "logit"
                else v
                for v, s in zip(nominal, pset.specs)
            ]
    pset.check_inside(theta0)
    u0 = pset.to_raw(theta0)
    settings = dict(
        starts=int(starts), keep=int(keep), steps=int(steps), tol=float(tol), stop=stop,
        prune_to=None if prune_to is None else int(prune_to),
        prune_after=None if prune_to is None else int(prune_after),
        basin_ratio=float(basin_ratio), lr=float(lr), seed=int(seed),
        optimizer=optimizer,
        align_mode=align_mode, components=components, grad=grad, jacobian=jacobian,
        secant_step=float(secant_step), init_spread=float(init_spread),
        include_nominal=bool(include_nominal), init_ranges=init_ranges,
        theta0=theta0.tolist(),
    )  # fmt: skip
    run_cfg = _run_config(targets, pset, settings)
    mngr = None
    restored = None
    if out_dir is not None:
        cdir = _ckpt_dir(out_dir)
        cfg_path = os.path.join(cdir, "run_config.json")
        have = os.path.isdir(cdir) and any(e.isdigit() for e in os.listdir(cdir))
        if have and not resume:
            raise ValueError(
                f"{out_dir}: holds checkpoints of an earlier run; pass resume=True (--resume) to "
                f"continue it or choose another directory"
            )
        if have:
            with open(cfg_path) as f:
                old = json.load(f)
            # a run checkpointed before the stop rule existed ran under today's defaults
            for k, v in _SETTINGS_BEFORE_STOP_RULE.items():
                old.get("settings", {}).setdefault(k, v)
            if old != json.loads(json.dumps(run_cfg, default=io._json_default)):
                raise ValueError(
                    f"{out_dir}: cannot resume: the run configuration (parameters, settings, "
                    f"targets) differs from the checkpointed one in {cfg_path}"
                )
            restored = True
    # the saved choice of the pruned starts: restored here if the last checkpoint came after it
    # (the run then needs no program for the unpruned starts), else made at the pruning
    pruning = _restored_pruning(out_dir, prune_to, _latest_step(out_dir)) if restored else None

    dtype = targets[0].simulation.params.ground.__getattribute__(pset.paths[0][0])
    dtype = jax.tree.leaves(dtype)[0].dtype
    data = _target_data(targets, dtype)
    loss_grad, jac, loss_only = _compiled(
        targets, pset, align_mode, _COMPS[components], grad, jacobian
    )
    h = jnp.asarray(secant_step, dtype)
    update = _make_update(opt) if opt is not None else None
    screening = None
    jac_run = jac
    t_screen = t_wait = None
    if keep < starts:
        ahead = None
        if update is None and pruning is None:  # the LM's program compiles while screening
            ahead = _AHEAD.submit(_compiled_for, jac, (keep, u0.shape[1]), dtype, data)
        t0 = time.perf_counter()
        screening = _screen(loss_only, u0, data, dtype, keep, out_dir, restored)
        t_screen = time.perf_counter() - t0
        if ahead is not None:
            jac_run = ahead.result()
        t_wait = time.perf_counter() - t0 - t_screen
        kept = np.asarray(screening["kept"])
        theta0, u0 = theta0[kept], u0[kept]
    u = jnp.asarray(u0, dtype)
    state = TrainState(
        u,
        jax.vmap(opt.init)(u) if opt is not None else _lm_init(u),
        jnp.asarray(0, jnp.int32),
        jnp.full((steps, keep), jnp.nan, dtype),
    )
    if out_dir is not None:
        import orbax.checkpoint as ocp

        mngr = _manager(out_dir)
        io.write_json(cfg_path, run_cfg)
        if restored:
            last = mngr.latest_step()
            if pruning is not None:  # checkpointed after the pruning: the pruned shapes
                state = _take_starts(state, pruning["kept"])
                theta0 = theta0[np.asarray(pruning["kept"])]
                jac_run = jac
            abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _to_host(state))
            state = mngr.restore(last, args=ocp.args.StandardRestore(abstract))
            state = TrainState(*jax.tree.map(jnp.asarray, tuple(state)))

    done0 = int(state.step)
    end = steps if max_steps_this_run is None else min(steps, done0 + max_steps_this_run)
    bar = None
    if progress and end > done0:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, initial=done0, desc="calibrate", unit="it", dynamic_ncols=True)
    t_iter = []
    last = None  # (u, r, J, flags) of the last LM evaluation
    # (r, J, flags) at each start's accepted point and whether this process evaluated it there:
    # the final report then needs no second evaluation of points it has already seen
    acc, known = None, np.zeros(state.u.shape[0], bool)

    n_resid = sum(t.index.size for t in targets) * len(_COMPS[components])
    dof = residual_dof(n_resid, len(pset.names), _N_ALIGN[align_mode] * len(targets))

    def run_stop(st):  # the stop rule's reason, or None to go on (optax: never early)
        if update is not None:
            return None
        rule = "best" if stop == "settled" else stop
        why = _run_should_stop(st.opt_state.conv, st.opt_state.L, rule, basin_ratio, dof=dof)
        if why is None and stop == "settled":
            L = np.asarray(st.opt_state.L, np.float64)
            b = int(np.argmin(np.where(np.isfinite(L), L, np.inf)))
            hist = np.asarray(st.history, np.float64)
            if pruning is not None:  # the pruned starts' losses count for the running best
                hist = np.concatenate([hist, _dropped_history(pruning, hist.shape[0])], 1)
            why = _settled(hist, int(st.step), dof, np.asarray(st.opt_state.pred)[b])
        return why

    # n_full: the iterations run at the unpruned size (0: resumed after the pruning)
    ahead_prune, t_prune_wait, n_full = None, None, (None if pruning is None else 0)
    if prune_to is not None and pruning is None:  # compile the pruned starts' Jacobian now
        ahead_prune = _AHEAD.submit(_compiled_for, jac, (prune_to, u0.shape[1]), dtype, data)

    it = done0
    stop_reason = run_stop(state)
    stop_now = stop_reason is not None
    while it < end and not stop_now:
        t_it = time.perf_counter()
        if update is None:
            u_eval = state.u
            r, J, fl = jac_run(u_eval, data, h)
            state = _lm_update(state, r, J, tol)
            last = (u_eval, r, J, fl)
            took = np.all(np.asarray(state.opt_state.u) == np.asarray(u_eval), axis=1)
            acc = last[1:] if acc is None else _take_rows(took, last[1:], acc)
            known |= took
        else:
            loss, g = loss_grad(state.u, data, h)
            state = update(state, loss, g)
        jax.block_until_ready(state.u)
        t_iter.append(time.perf_counter() - t_it)
        it += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(jnp.nanmin(state.history[it - 1])):.4e}")
        stop_reason = run_stop(state)
        stop_now = stop_reason is not None
        if ahead_prune is not None and it == prune_after and not stop_now:
            t0 = time.perf_counter()
            jac_run = ahead_prune.result()
            t_prune_wait, n_full = time.perf_counter() - t0, len(t_iter)
            pruning = _choose_pruning(state, prune_to, out_dir)
            sel = np.asarray(pruning["kept"])
            state, theta0, known = _take_starts(state, sel), theta0[sel], known[sel]
            acc = tuple(a[sel] for a in acc)
            last = tuple(a[sel] for a in last)
        if mngr is not None and (it % checkpoint_every == 0 or it == end or stop_now):
            mngr.save(it, args=ocp.args.StandardSave(_to_host(state)))
    if bar is not None:
        bar.close()
    if mngr is not None:
        mngr.wait_until_finished()
        mngr.close()
    if int(state.step) < steps and not stop_now:
        return None
    n_done = int(state.step)

    # final evaluation of every start: one call of the compiled Jacobian function, none where
    # every final point was evaluated already (by the last iteration, or where each start
    # accepted it: ``acc``), which saves one Jacobian's time (4.5 s of the GPU headline)
    u_fin = state.u
    if stop_reason in ("best_converged", "settled"):
        # the still-moving starts end at their accepted points, on which the rule judged them:
        # their pending proposals are not evaluated (none at all where each accepted its last)
        u_fin = state.opt_state.u
    if last is not None and np.array_equal(np.asarray(last[0]), np.asarray(u_fin)):
        r_all, Ju_all, flags_all = last[1:]
    elif known.all() and np.array_equal(np.asarray(state.opt_state.u), np.asarray(u_fin)):
        r_all, Ju_all, flags_all = acc
    else:
        r_all, Ju_all, flags_all = jac_run(u_fin, data, h)
    if update is None and stop_reason not in ("best_converged", "settled"):
        # LM: a start still moving ends at its last proposal only if that improved on its last
        # accepted point; otherwise it reports (and is evaluated at) the accepted point
        lm = state.opt_state
        Lf = np.sum(np.asarray(r_all, np.float64) ** 2, 1) / r_all.shape[1]
        back = ~(Lf < np.asarray(lm.L, np.float64)) & (np.asarray(lm.conv) == 0)
        if back.any():
            u_fin = jnp.where(jnp.asarray(back)[:, None], lm.u, u_fin)
            if known[back].all():  # evaluated there already: take those rows
                r_all, Ju_all, flags_all = _take_rows(back, acc, (r_all, Ju_all, flags_all))
            else:
                r_all, Ju_all, flags_all = jac_run(u_fin, data, h)
    r_all, Ju_all = np.asarray(r_all, np.float64), np.asarray(Ju_all, np.float64)
    t_central = None
    if jacobian == "onesided":
        # the reported covariance from central differences, as with "secant": the backward
        # difference at the same points (the same program at -h: one more evaluation of the
        # kept starts) averaged with the forward one the LM used
        t0 = time.perf_counter()
        Ju_all = 0.5 * (Ju_all + np.asarray(jac_run(u_fin, data, -h)[1], np.float64))
        t_central = time.perf_counter() - t0
    final = np.sum(r_all**2, 1) / r_all.shape[1]
    final = np.where(np.isfinite(final), final, np.inf)
    best = int(np.argmin(final))
    u_best = np.asarray(u_fin[best], np.float64)
    theta = np.asarray(pset.to_physical(jnp.asarray(u_best)))
    dl = np.asarray(pset.dlogtheta_du(jnp.asarray(u_best)))
    J_log = Ju_all[best] / dl[None, :]
    ana = identifiability(
        J_log,
        r_all[best],
        pset.names,
        n_nuisance=_N_ALIGN[align_mode] * len(targets),
        rel_threshold=rel_threshold,
        max_sigma_log=max_sigma_log,
    )
    sl = ana["sigma_log"]
    with np.errstate(over="ignore", invalid="ignore"):
        interval = np.stack([theta * np.exp(-2 * sl), theta * np.exp(2 * sl)], 1)
    # a bounded (logit) parameter's interval cannot leave its bounds
    lo_b = np.asarray([s.lo for s in pset.specs])
    hi_b = np.asarray([s.hi for s in pset.specs])
    interval = np.clip(interval, lo_b[:, None], hi_b[:, None])
    with np.errstate(invalid="ignore"):
        sigma = theta * sl
    theta_starts = np.asarray(pset.to_physical(u_fin), np.float64)
    ms = multistart_interval(
        interval, theta_starts, final, best, ana["sigma2"], int(r_all.shape[1])
    )
    ana = dict(ana, laplace_interval=interval, multistart=ms)
    interval = ms["interval"]
    # a parameter whose good fits span more than the Laplace bound on an identifiable one (a 2σ
    # half-width of 2·max_sigma_log in log θ) is not identified either
    with np.errstate(divide="ignore", invalid="ignore"):
        half_log = 0.5 * np.log(interval[:, 1] / interval[:, 0])
    spread = ms["widened"] & (half_log > 2.0 * max_sigma_log)
    ana["identifiable"] = np.asarray(ana["identifiable"]) & ~spread
    history = np.asarray(state.history, np.float64)[:n_done]
    fitted = _fitted(r_all[best], targets, components)
    wall = time.perf_counter() - t_wall
    settings = dict(
        settings,
        timing=dict(
            screening_s=t_screen,
            jacobian_compile_wait_s=t_wait,
            first_iteration_s=t_iter[0] if t_iter else None,
            per_iteration_s=(
                float(np.median(t_iter[1:n_full])) if len(t_iter[:n_full]) > 1 else None
            ),
            pruned_per_iteration_s=(
                float(np.median(t_iter[n_full:]))
                if n_full is not None and t_iter[n_full:]
                else None
            ),
            prune_compile_wait_s=t_prune_wait,
            central_jacobian_s=t_central,
            note="with screening, the Jacobian compiles during it (screening_s, then the wait"
            " after it); without, the first iteration includes compiling (unless cached);"
            " central_jacobian_s: jacobian='onesided's backward differences at the end;"
            " with prune_to, per_iteration_s is before the pruning and pruned_per_iteration_s"
            " after it (prune_compile_wait_s: the wait for its program, compiled meanwhile)",
        ),
    )
    report = _report(
        pset, theta, sigma, sl, interval, ana, theta0, theta_starts, final, best, history,
        targets, settings, wall, float(final[best]),
    )  # fmt: skip
    flags = np.asarray(flags_all)[best]
    report["ground_check"] = dict(
        valid=bool(np.all(flags == 0)),
        flags_per_target=[int(v) for v in flags],
        note="ground-model counters that must stay 0 at the best estimate (SCM: body-steps whose "
        "footprint left its window or the grid); non-zero means the fit used invalid terrain",
    )
    if not report["ground_check"]["valid"]:
        bad = [t.source for t, v in zip(targets, flags) if v]
        warnings.warn(
            f"calibration: the best estimate's rollout left the SCM grid or a window for "
            f"{bad} (counters {flags.tolist()}): enlarge terrain.scm.size/window; the fit is "
            "flagged invalid in calibration.json (ground_check)",
            stacklevel=2,
        )
    msg = _nonpassive_at(targets, pset, theta)
    report["soil_check"] = dict(
        passive=msg is None,
        note="SCM with node_law chrono: whether the best estimate keeps Chrono's node law passive "
        "beyond 1 mm of sinkage (cobrax.soil.params.nonpassive_sinkage); false means the fitted "
        "soil is an energy source and the fit may be exploiting it",
        message=msg,
    )
    if msg is not None:
        warnings.warn(f"calibration: at the best estimate {msg}", stacklevel=2)
    if screening is not None:
        report["screening"] = dict(
            screening,
            note="the loss at every initial guess (theta0 of all starts, settings.theta0); the "
            "kept starts (indices into them) were optimised; theta0/final_losses/best_start "
            "refer to the kept starts",
        )
    if pruning is not None:
        report["pruning"] = dict(
            pruning,
            note="after `after` LM iterations only the `kept` optimised starts (indices into "
            "them, screening's order) went on, the prune_to of lowest accepted loss "
            "(`accepted_losses`, every optimised start's then; `history`: every optimised "
            "start's loss at each iteration up to then); theta0/final_losses/best_start/"
            "loss_history refer to the kept starts",
        )
    best_conv = bool(np.asarray(state.opt_state.conv)[best] != 0) if update is None else None
    if stop_reason == "settled":
        best_conv = True  # no longer falling by the run's own (χ²) test
    report["convergence"] = conv = convergence(
        history, final, best, best_converged=best_conv, dof=int(ana["dof"])
    )
    report["iterations"] = n_done
    report["stop_reason"] = stop_reason or "max_steps"
    stop_rep = dict(
        reason=report["stop_reason"],
        iterations=n_done,
        steps=int(steps),
        tol=float(tol),
        stop=stop,
        basin_ratio=float(basin_ratio),
        note="converged: every optimised start met the tolerance and the run stopped early; "
        "best_converged (stop='best' or 'settled'): the start with the lowest accepted loss "
        "met the tolerance and every start still moving had a loss >= basin_ratio times the "
        "best's (a worse basin) or within 10% of it (confirming it), so the run stopped early "
        "without them (they are reported at their last accepted points); settled (stop='settled' "
        "only): the lowest loss fell by less than 1 unit of chi2 (N dL / sigma2) over the last "
        "3 iterations, so the starts are reported at their accepted points; max_steps: the "
        "iteration "
        "budget ran out first (per_start says which starts had converged, after how many "
        "iterations and why)",
    )
    if update is None:
        lm = state.opt_state
        stop_rep["per_start"] = [
            dict(converged=bool(c), iterations=int(k), reason=LM_REASONS[int(w)])
            for c, k, w in zip(np.asarray(lm.conv), np.asarray(lm.iters), np.asarray(lm.reason))
        ]
    report["stop"] = stop_rep
    if not conv["confirmed"]:
        warnings.warn(f"calibration: {conv['note']}", stacklevel=2)
    res = CalibrationResult(
        pset.names, theta, sigma, sl, interval, ana["identifiable"], theta_starts, final, best,
        history, theta0, ana, r_all[best], fitted, wall, report,
    )  # fmt: skip
    if out_dir is not None:
        if plot:
            _plot(os.path.join(out_dir, "fit.png"), res, targets)
        io.write_json(os.path.join(out_dir, "calibration.json"), report)
    return res


def _nonpassive_at(targets, pset, theta) -> str | None:
    """:func:`cobrax.soil.params.nonpassive_message` for the first SCM target with Chrono's node
    law, its soil set to the estimate θ; None if passive or not SCM."""
    for t in targets:
        tc = t.simulation.cfg.terrain
        if tc.model != "scm" or (tc.scm or {}).get("node_law", "chrono") != "chrono":
            continue
        soil = pset.apply(t.simulation.params.ground, jnp.asarray(theta)).soil
        return nonpassive_message(np.asarray(soil.K_phi), np.asarray(soil.K), np.asarray(soil.n),
                                  "terrain.scm")  # fmt: skip
    return None


def _take_starts(state: TrainState, sel) -> TrainState:
    """``state`` restricted to the starts ``sel`` (the per-start rows; history's columns)."""
    sel = np.asarray(sel)
    return TrainState(
        state.u[sel], jax.tree.map(lambda a: a[sel], state.opt_state), state.step,
        state.history[:, sel],
    )  # fmt: skip


def _latest_step(out_dir) -> int | None:
    """The last finished checkpoint's step in ``out_dir`` (orbax names them by step)."""
    steps = [int(e) for e in os.listdir(_ckpt_dir(out_dir)) if e.isdigit()]
    return max(steps, default=None)


def _pruning_path(out_dir) -> str:
    return os.path.join(_ckpt_dir(out_dir), "pruning.json")


def _choose_pruning(state: TrainState, n: int, out_dir) -> dict:
    """The ``n`` starts of lowest accepted loss (``LMState.L``; NaN/inf worst; stable; kept in
    their order, so start 0 stays first when kept), with every start's accepted loss and loss
    history so far. Saved to ``DIR/checkpoints/pruning.json`` before the checkpoint of that
    iteration, so a resumed run restores the pruned shapes."""
    L = np.asarray(state.opt_state.L, np.float64)
    order = np.argsort(np.where(np.isfinite(L), L, np.inf), kind="stable")
    k = int(state.step)
    hist = np.asarray(state.history, np.float64)[:k]
    out = dict(
        after=k,
        kept=sorted(int(i) for i in order[:n]),
        accepted_losses=[float(v) if np.isfinite(v) else None for v in L],
        history=[[float(v) if np.isfinite(v) else None for v in row] for row in hist],
    )
    if out_dir is not None:
        io.write_json(_pruning_path(out_dir), out)
    return out


def _restored_pruning(out_dir, prune_to, step) -> dict | None:
    """The saved pruning if the checkpoint at ``step`` was written after it, else None."""
    path = _pruning_path(out_dir)
    if prune_to is None or step is None or not os.path.isfile(path):
        return None
    with open(path) as f:
        pruning = json.load(f)
    return pruning if step >= pruning["after"] else None


def _dropped_history(pruning: dict, steps: int) -> np.ndarray:
    """(steps, dropped) losses of the starts the pruning dropped: theirs up to it, NaN after."""
    rows = [[np.nan if v is None else v for v in row] for row in pruning["history"]]
    h = np.asarray(rows, np.float64).reshape(pruning["after"], -1)
    drop = np.setdiff1d(np.arange(h.shape[1]), pruning["kept"])
    out = np.full((steps, drop.size), np.nan)
    out[: h.shape[0]] = h[:, drop]
    return out


def _screen(loss_only, u0, data, dtype, keep: int, out_dir, restored) -> dict:
    """Loss at every initial guess and the ``keep`` lowest (stable order, NaN last). Saved to
    (and on resume read from) ``DIR/checkpoints/screening.json``, so a resumed run optimises the
    same starts even where the device's float sums are not bit-reproducible."""
    path = os.path.join(_ckpt_dir(out_dir), "screening.json") if out_dir is not None else None
    if restored and path is not None and os.path.isfile(path):
        with open(path) as f:
            return json.load(f)
    losses = np.asarray(loss_only(jnp.asarray(u0, dtype), data), np.float64)
    order = np.argsort(np.where(np.isfinite(losses), losses, np.inf), kind="stable")
    out = dict(
        candidates=int(len(losses)),
        kept=[int(i) for i in order[:keep]],
        candidate_losses=[float(v) if np.isfinite(v) else None for v in losses],
    )
    if path is not None:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        io.write_json(path, out)
    return out


def convergence(
    history, final, best: int, near: float = 0.1, window: int = 2, stall=0.01, best_converged=None,
    dof: int | None = None, delta_chi2: float = DELTA_CHI2_2SIGMA,
):  # fmt: skip
    """Is the best start's end point the minimum the intervals assume? Two checks:

    * agreement: the number of starts whose final loss is within ``near`` (relative) of the
      best and, given the residual ``dof``, also within ``delta_chi2`` units of χ²
      (dof·ΔL/L_b, the multi-start interval's threshold). With 441 dof, 10 % is 44 units: a
      start that far is a statistically different point and confirms nothing (measured on the
      H200 headline, session 11: the nearest other start ended 15.8 units above the best, and
      the truth's loss was 21 units below it);
    * settling: the best start's loss decrease over its last ``window`` iterations as a
      fraction of its whole decrease (so a noise-free fit that reaches rounding level counts as
      converged).

    ``confirmed`` when at least two starts agree and that fraction is at most ``stall``. The
    Laplace intervals are local: an unconverged or single-basin fit can put the truth outside
    them (measured on SCM over 5 s with 2 starts and 6 LM steps: the loss at the truth,
    2.20e-6 m², was below the estimate's 2.85e-6, and the truth lay outside the 2σ interval of
    φ and k). ``history`` (steps, S) are the losses before each step, ``final`` (S,) after the
    last. ``best_converged``: whether the LM's own per-start test (``tol``) stopped the best
    start; if so, the loss counts as no longer falling whatever its last decrease (a noise-free
    fit can still gain 10 % per step near 1e-9 m²)."""
    final = np.asarray(final, np.float64)
    seq = np.append(np.asarray(history, np.float64).reshape(-1, final.size)[:, best], final[best])
    seq = seq[np.isfinite(seq)]
    k = min(window, seq.size - 1)
    lb = float(final[best])
    total = float(seq[0] - lb) if seq.size else 0.0
    change = float((seq[-1 - k] - lb) / total) if k > 0 and total > 0 else (0.0 if k else None)
    # losses under 1e-9 of the starting loss are rounding level: equal for this purpose
    floor = 1e-9 * float(seq[0]) if seq.size else 0.0
    rel = _confirm_band(near, dof, delta_chi2)
    n_near = int(np.sum(final <= max((1.0 + rel) * lb, floor)))
    settled = bool(best_converged) or (change is not None and change <= stall)
    ok = n_near >= 2 and settled
    why = []
    if n_near < 2:
        within = f"{near:.0%}" if dof is None else f"{rel:.2%} (Δχ² ≤ {delta_chi2:g})"
        why.append(f"only {n_near} of {final.size} starts ended within {within} of the best loss")
    if not settled:
        why.append(
            "the loss was still falling"
            + (
                f" (by {change:.1%} of its total decrease over the last {k} iterations)"
                if change is not None
                else ""
            )
        )
    note = (
        "the best start looks converged and is confirmed by another start"
        if ok
        else "the best estimate is not confirmed as the minimum ("
        + "; ".join(why)
        + "): its 2σ intervals assume it is; run more --starts or --steps"
    )
    return dict(
        confirmed=bool(ok), starts_near_best=n_near, near=rel, last_rel_decrease=change,
        window=k, stall=stall, best_converged=best_converged, note=note,
    )  # fmt: skip


def _fitted(r, targets, components):
    """Aligned simulated head positions (M, 3) per target, rebuilt from the residual: the
    fitted coordinates are y + r/√w; an unfitted z is shown as recorded."""
    comps = _COMPS[components]
    out, k = [], 0
    for t in targets:
        m = t.index.size * len(comps)
        block = r[k : k + m].reshape(t.index.size, len(comps)) / math.sqrt(t.weight)
        k += m
        s = t.rec_xyz.copy()
        s[:, comps] += block
        out.append(s)
    return out


def _jsonable(x):
    x = np.asarray(x, np.float64)
    return np.where(np.isfinite(x), x, np.nan).tolist() if x.ndim else (
        float(x) if np.isfinite(x) else None
    )  # fmt: skip


def _report(pset, theta, sigma, sl, interval, ana, theta0, theta_starts, final, best, history, targets, settings, wall, loss):  # noqa: E501  # fmt: skip
    def fin(v):
        v = float(v)
        return v if math.isfinite(v) else None

    params = {}
    lap = np.asarray(ana["laplace_interval"])
    ms = ana["multistart"]
    for j, s in enumerate(pset.specs):
        params[s.name] = dict(
            value=float(theta[j]),
            unit=s.unit,
            sigma=fin(sigma[j]),
            sigma_log=fin(sl[j]),
            interval_2sigma=[fin(interval[j, 0]), fin(interval[j, 1])],
            interval_laplace_2sigma=[fin(lap[j, 0]), fin(lap[j, 1])],
            widened_by_starts=bool(ms["widened"][j]),
            identifiable=bool(ana["identifiable"][j]),
            transform=s.transform,
            bounds=[s.lo, s.hi if math.isfinite(s.hi) else None],
        )
    hist = np.where(np.isfinite(history), history, np.nan)
    return dict(
        parameters=params,
        best_loss=loss,
        best_rmse_m=math.sqrt(loss),
        best_start=best,
        final_losses=[fin(v) for v in final],
        theta0=theta0.tolist(),
        theta_starts=theta_starts.tolist(),
        loss_history=[[fin(v) for v in row] for row in hist],
        uncertainty=dict(
            method="Gauss-Newton/Laplace in log(theta): cov = sigma2 (J^T J)^-1",
            sigma2_m2=ana["sigma2"],
            dof=ana["dof"],
            cov_log=[[fin(v) for v in row] for row in ana["cov_log"]],
            multi_start=dict(
                delta_chi2_max=DELTA_CHI2_2SIGMA,
                starts=[int(i) for i in ms["members"]],
                delta_chi2=[fin(v) for v in ms["delta_chi2"]],
                note="interval_2sigma is the hull of the Laplace interval at the best start "
                "(interval_laplace_2sigma) and of every start whose loss is within "
                "delta_chi2_max (N dL / sigma2) of the best's (starts): each such point lies "
                "inside that parameter's 2-sigma profile-likelihood interval, which a curved or "
                "multi-minimum valley puts outside the local curvature's interval",
            ),
        ),
        identifiability=dict(
            rel_threshold=ana["rel_threshold"],
            max_sigma_log=ana["max_sigma_log"],
            eigenvalues=[float(v) for v in ana["eigenvalues"]],
            relative_eigenvalues=[float(v) for v in ana["relative_eigenvalues"]],
            eigenvectors=ana["eigenvectors"].tolist(),
            unidentifiable_directions=ana["unidentifiable"],
            unidentifiable_parameters=[
                n for n, ok in zip(pset.names, ana["identifiable"]) if not ok
            ],
        ),
        targets=[
            dict(source=t.source, samples=int(t.index.size), weight=t.weight, quality=t.quality)
            for t in targets
        ],
        settings=settings,
        wall_time_s=wall,
    )


def _plot(path, res: CalibrationResult, targets):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(targets)
    fig, axes = plt.subplots(1, n + 1, figsize=(4.5 * (n + 1), 4.2))
    for ax, t, s in zip(axes[:n], targets, res.fitted):
        ax.plot(t.rec_xyz[:, 0], t.rec_xyz[:, 1], "k.", ms=3, label="recorded")
        ax.plot(s[:, 0], s[:, 1], "r-", lw=1.5, label="fitted (aligned)")
        ax.set_aspect("equal", "datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(os.path.basename(t.source), fontsize=9)
        ax.legend(fontsize=8)
    ax = axes[n]
    h = res.history
    for k in range(h.shape[1]):
        ax.semilogy(h[:, k], lw=2 if k == res.best_start else 0.8, label=f"start {k}")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss [m²]")
    ax.set_title("loss")
    ax.legend(fontsize=7)
    txt = ", ".join(f"{nm}={v:.4g}" for nm, v in zip(res.names, res.theta))
    fig.suptitle(txt, fontsize=9)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)

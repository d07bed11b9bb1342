"""The traced maths of the fit and its compiled programs: the head positions of a rollout, the
residual of every start, its Jacobian (tangent or secant) and the cache of compiled programs."""

from __future__ import annotations

import concurrent.futures
import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from cobrax import rollout as ro
from cobrax.align import align_jax
from cobrax.mathx import tie_to
from cobrax.recording import (
    Trajectory,
    synthesize,
)
from cobrax.reparam import resolve
from cobrax.rollout import Model
from cobrax.simulate import Simulation


def head_positions(
    simulation: Simulation, params, *, checkpoint: bool | None = None, return_final=False
):
    """(n_log, 3) simulated head positions at the log samples, traceable (with
    ``return_final``: and the final SimState). See :func:`model_head_positions`."""
    return model_head_positions(
        simulation.model, params, simulation.qpos0, checkpoint=checkpoint, return_final=return_final
    )


def model_head_positions(
    model: Model, params, qpos0, *, checkpoint: bool | None = None, return_final=False
):
    """:func:`head_positions` of ``model`` started at ``qpos0``.

    ``checkpoint=None``: a single ``lax.scan`` over integrator steps emitting only the head
    position of the state at each step's start and keeping every ``log_every``-th (the same
    numbers as :func:`cobrax.rollout.rollout`'s ``Log.xpos[:, 0]``). The flat rollout has the
    same single step body but writes the whole log each step; emitting 3 numbers instead keeps
    forward-mode tangents small, so this is the choice for ``jacfwd``. ``True``/``False``:
    :func:`cobrax.rollout.rollout` with that ``checkpoint`` flag (reverse mode: ``True``
    rematerialises each log interval).
    """
    state = tie_to(ro.init(model, params, qpos0), params.ground)
    if checkpoint is not None:
        final, log = ro.rollout(model, params, state, checkpoint=checkpoint)
        xs = log.xpos[:, 0]
    else:
        head = model.link_body[0]
        m = ro.robot_model(model, params.robot)

        def body(st, _):
            new, out = ro.advance(m, model, params, st)
            return new, out.data.xpos[head]

        final, xs = jax.lax.scan(body, state, None, length=model.n_steps)
        xs = xs[:: model.log_every]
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
    pset = resolve(param_names, simulation.params)
    params = pset.apply(simulation.params, np.asarray(truth, np.float64))
    model = simulation.model
    _, log = ro.rollout_jit(model, params, ro.init(model, params, simulation.qpos0))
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


def ground_flags(model: Model, final) -> jax.Array:
    """() int32: the ground model's must-be-zero counters summed (SCM: body-steps whose
    footprint left its window or the grid); 0 for ground models without counters."""
    counters = getattr(model.ground, "counters", None)
    if counters is None:
        return jnp.zeros((), jnp.int32)
    return sum(jnp.asarray(v, jnp.int32) for v in counters(final.ground).values())


def model_observables(model: Model, params, qpos0, links, joints: bool, checkpoint=None):
    """What the residual blocks of one simulation compare, traceable: (xpos (n_log, L, 3) of the
    links ``links``, q (n_log, nj) and torque (n_log, nj) (None unless ``joints``), the final
    SimState). The numbers of :func:`cobrax.rollout.rollout`'s ``Log.xpos[:, links]``,
    ``Log.q``, ``Log.torque`` (the actuator force of each step); ``checkpoint`` as in
    :func:`model_head_positions` (None: a scan emitting only these)."""
    state = tie_to(ro.init(model, params, qpos0), params.ground)
    links = list(links)
    if checkpoint is not None:
        final, log = ro.rollout(model, params, state, checkpoint=checkpoint)
        q, tau = (log.q, log.torque) if joints else (None, None)
        return log.xpos[:, links], q, tau, final
    bodies = np.asarray(model.link_body)[links]
    m = ro.robot_model(model, params.robot)

    def body(st, _):
        new, out = ro.advance(m, model, params, st)
        d = out.data
        return new, (d.xpos[bodies],) + ((d.qpos[7:], d.actuator_force) if joints else ())

    final, xs = jax.lax.scan(body, state, None, length=model.n_steps)
    xs = [x[:: model.log_every] for x in xs]
    q, tau = (xs[1], xs[2]) if joints else (None, None)
    return xs[0], q, tau, final


def _interp_log(a, index, frac, slot):
    """(M, ...) log rows ``a[index, slot]`` interpolated toward ``a[index + 1, slot]``."""
    f = frac.astype(a.dtype).reshape(frac.shape + (1,) * (a.ndim - 2))
    return a[index, slot] * (1.0 - f) + a[index + 1, slot] * f


def block_residual(b: BlockData, xpos, q, tau, level, mode, comps):
    """(n,) residual of one observation block (docs/calibration.md §10): head / links: the
    aligned simulated positions minus the recorded ones, fitted components; servo: the joint
    angles' then the joint torques' differences; scan: the final SCM level at the covered nodes
    minus the scan (less their mean difference for a ``world_dz`` scan). Each is scaled by
    ``b.scale`` (√w, or √w/σ)."""
    if b.kind in ("head", "links"):
        s = _interp_log(xpos, b.index, b.frac, b.slot)
        y = b.y.astype(s.dtype)
        _, _, aligned, _ = align_jax(s, y, None, mode)
        return ((aligned - y)[:, comps] * b.scale).ravel()
    if b.kind == "servo":
        qs = _interp_log(q, b.index, b.frac, b.slot)
        ts = _interp_log(tau, b.index, b.frac, b.slot)
        return jnp.concatenate([(qs - b.y[:, 0]) * b.scale[0], (ts - b.y[:, 1]) * b.scale[1]])
    d = level.reshape(-1)[b.nodes] - b.y
    if b.free_dz:
        d = d - jnp.mean(d)
    return d * b.scale


def residual_and_flags(u, data, statics):
    """((N,) stacked residual, (T,) ground flags, one per target) for raw parameters u (P,).
    ``data``: a list of :class:`Group` (one rollout each, :func:`target_data`); ``statics``:
    (pset, mode, comps, checkpoint)."""
    pset, mode, comps, ck = statics
    theta = pset.to_physical(u)
    blocks, flags = [], []
    for g in data:
        params = pset.apply(g.base, theta)
        xpos, q, tau, final = model_observables(g.model, params, g.qpos0, g.links, g.joints, ck)
        flag = ground_flags(g.model, final)
        level = None
        if any(b.kind == "scan" for b in g.blocks):  # the final height field (ny, nx)
            level = g.model.ground.heights(params.ground, final.ground)
        for b in g.blocks:
            blocks.append(block_residual(b, xpos, q, tau, level, mode, comps))
            flags.append(flag)
    return jnp.concatenate(blocks), jnp.stack(flags)


def residual_vector(u, data, statics):
    return residual_and_flags(u, data, statics)[0]


_CACHE: dict = {}


def clear_cache() -> None:
    """Forget the cached programs (the next fit traces and compiles again: for timing studies)."""
    _CACHE.clear()
    _AOT.clear()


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


def compiled_programs(targets, pset, mode, comps, grad, jacobian="tangent"):
    """Jitted functions ``(U, data, h)`` of this fit, cached by its static settings; the models
    travel in ``data`` (:func:`target_data`), so ``jax.jit`` caches the compiled programs by
    their structure and repeated calls (a resumed run, tests, several recordings of the same
    shape) compile once. ``jac(U, data, h)`` gives (r, J, flags) of every start; ``h`` (a scalar
    array) is the difference step of the secant modes, unused by the tangent. ``targets`` is
    accepted for the call's symmetry with :func:`target_data` and not used."""
    del targets
    key = (pset, mode, comps, grad, jacobian)
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    fwd = (pset, mode, comps, None)

    def res_jac(u, data):
        # one primal pass, P tangents (jvp vmapped over the basis): (r, J (N, P), flags (T,))
        def push(t):
            return jax.jvp(lambda v: residual_and_flags(v, data, fwd), (u,), (t,), has_aux=True)

        r, J, flags = jax.vmap(push, out_axes=(None, 1, None))(jnp.eye(u.shape[0], dtype=u.dtype))
        return r, J, flags

    if jacobian in ("secant", "onesided"):
        central = jacobian == "secant"

        def jac_secant(U, data, h):
            res = lambda v: residual_and_flags(v, data, fwd)  # noqa: E731
            return secant_jacobian(res, U, h.astype(U.dtype), central)

        jac = jax.jit(jac_secant)
    else:
        tangents = jax.vmap(res_jac, in_axes=(0, None))
        jac = jax.jit(lambda U, data, h: tangents(U, data))

    def loss_fwd(u, data):
        r = residual_vector(u, data, fwd)
        return jnp.sum(r * r) / r.shape[0]

    # screening: no tangents; one program for every Jacobian and gradient mode
    lkey = key[:3] + ("loss_only",)
    if lkey not in _CACHE:
        _CACHE[lkey] = jax.jit(jax.vmap(loss_fwd, in_axes=(0, None)))
    loss_only = _CACHE[lkey]
    if grad == "forward":

        def loss_grad(u, data, h):
            r, J, _ = jac(u, data, h)
            n = r.shape[-1]
            return jnp.sum(r * r, -1) / n, 2.0 * jnp.einsum("sn,snp->sp", r, J) / n

    else:
        rev = (pset, mode, comps, True)

        def loss1(u, data):
            r = residual_vector(u, data, rev)
            return jnp.sum(r * r) / r.shape[0]

        vg = jax.jit(jax.vmap(jax.value_and_grad(loss1), in_axes=(0, None)))

        def loss_grad(u, data, h):
            return vg(u, data)

    fns = (loss_grad, jac, loss_only)
    _CACHE[key] = fns
    return fns


#: one background thread that compiles the Jacobian program while the screening runs
COMPILE_AHEAD = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="cobrax-compile")
_AOT: dict = {}


def data_signature(data) -> tuple:
    """What an ahead-of-time compiled program of ``data`` depends on: its tree structure and
    every leaf's shape and dtype (a cache key part of :func:`compiled_for` and
    :func:`cobrax.calibrate.bootstrap.compile_replicates`)."""
    leaves = tuple((a.shape, str(a.dtype)) for a in jax.tree.leaves(data))
    return jax.tree.structure(data), leaves


def compiled_for(fn, u_shape, dtype, data):
    """``fn`` (jitted, ``fn(u, data, h)``) compiled ahead of time for u of ``u_shape``,
    ``data``'s shapes and a scalar h of ``dtype``, cached
    (the jit's own cache does not see ahead-of-time compilations, so repeated calibrations in one
    process would otherwise compile again)."""
    key = (fn, tuple(u_shape), str(jnp.dtype(dtype)), *data_signature(data))
    if key not in _AOT:
        u, h = jax.ShapeDtypeStruct(u_shape, dtype), jax.ShapeDtypeStruct((), dtype)
        _AOT[key] = fn.lower(u, data, h).compile()
    return _AOT[key]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class BlockData:
    """One target's residual block on the device (:func:`block_residual`). ``kind`` and
    ``free_dz`` are static; unused arrays are empty.

    index, frac: (M,) log interval and weight of each row.  slot: (M,) column of the row's
    link in the group's emitted links, or its joint.  y: (M, 3) positions, (M, 2) angle and
    torque, or (Q,) scan heights.  scale: () or (2,) √w/σ (√w without σ).  nodes: (Q,) flat SCM
    node indices of a scan.
    """

    index: jax.Array
    frac: jax.Array
    slot: jax.Array
    y: jax.Array
    scale: jax.Array
    nodes: jax.Array
    kind: str = field(metadata=dict(static=True))
    free_dz: bool = field(default=False, metadata=dict(static=True))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Group:
    """The targets of one simulation, evaluated by one rollout: its model, initial pose, base
    parameters and blocks; ``links`` (the link indices whose positions the rollout emits) and
    ``joints`` (whether it emits joint angles and torques) are static."""

    model: Model
    qpos0: jax.Array
    base: object
    blocks: tuple
    links: tuple = field(metadata=dict(static=True))
    joints: bool = field(metadata=dict(static=True))


def _block(t, links, whiten, dtype):
    a = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    i64 = lambda x: jnp.asarray(x)  # noqa: E731
    none = jnp.zeros((0,), jnp.int32)
    sw = math.sqrt(t.weight)
    if t.kind in ("head", "links"):
        link = np.zeros(t.index.size, np.int64) if t.kind == "head" else t.link
        slot = np.searchsorted(np.asarray(links), link)
        scale = sw / t.sigma if whiten else sw
        return BlockData(i64(t.index), a(t.frac), i64(slot), a(t.rec_xyz), a(scale), none, t.kind)
    if t.kind == "servo":
        y = np.stack([t.q, t.torque], 1)
        scale = [sw / t.sigma_q, sw / t.sigma_tau]
        return BlockData(i64(t.index), a(t.frac), i64(t.joint), a(y), a(scale), none, "servo")
    empty = jnp.zeros((0,), dtype)
    return BlockData(
        none, empty, none, a(t.z), a(sw / t.sigma), i64(t.nodes), "scan", bool(t.free_dz)
    )


def target_data(targets, dtype, whiten: bool = False):
    """The fit's device data: a list of :class:`Group`, one per simulation (the targets of one
    simulation, contiguous as :func:`cobrax.calibrate.targets.as_targets` orders them, share one
    rollout). ``whiten``: scale each block by √w/σ (:func:`cobrax.calibrate.targets.
    check_sigmas`)."""
    groups: list[list] = []
    for t in targets:
        if groups and groups[-1][0].simulation is t.simulation:
            groups[-1].append(t)
        else:
            groups.append([t])
    out = []
    for ts in groups:
        sim = ts[0].simulation
        links = set()
        for t in ts:
            if t.kind == "head":
                links.add(0)
            elif t.kind == "links":
                links.update(int(k) for k in np.unique(t.link))
        links = tuple(sorted(links)) or (0,)
        joints = any(t.kind == "servo" for t in ts)
        blocks = tuple(_block(t, links, whiten, dtype) for t in ts)
        out.append(
            Group(sim.model, jnp.asarray(sim.qpos0, dtype), sim.params, blocks, links, joints)
        )
    return out

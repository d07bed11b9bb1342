"""The DEM time step and the chunked, overflow-safe time loop (docs/dem.md §1.1, §3.5).

Static structure lives in :class:`DEMModel` (counts, capacities, grid, rebuild period, flags
that change the compiled program); traced data in :class:`DEMParams` (materials, masses,
gravity, dt, planes); the evolving state in :class:`DEMState`. One pure step::

    state, aux = step(model, params, state)

chains named stages: clump poses → sphere kinematics → sphere–sphere contacts (dense both-sided
neighbour slots, row sums, no scatter) → sphere–plane contacts → contacts with moving bodies
(the ``bodies`` function: the robot's links or the tumbling body, :mod:`cobrax.dem.ground`) →
clump reduction (reshape-and-sum) → extended-Taylor integration.

Time loop: :func:`advance` runs ``n_chunks`` × [neighbour rebuild with history remap;
``rebuild_every`` steps] as nested ``lax.scan``s. Capacities are fixed; overflow and
skin-violation flags come back as data and :func:`run_frames` reallocates on the host and
replays the frame from its saved start state.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cobrax.dem.clumps import ClumpTemplate, quat_expm1, quat_mul, quat_to_mat
from cobrax.dem.contact import hertz_mindlin_soa
from cobrax.dem.materials import BOUNDARY, TERRAIN, MaterialParams, pair_coeffs
from cobrax.dem.neighbors import Grid, build_neighbors, remap_history
from cobrax.mathx import safe_norm


@dataclass(frozen=True, eq=False)
class DEMModel:
    """Static structure (changing any field recompiles). Equal and hashed by value
    (:func:`model_key`), so it is a static argument of ``jax.jit``: equal models built
    separately (by two tests, or a resumed run) share one compiled program.

    n_clumps, template (one clump template per bed), grid (cell list), K (neighbour slots per
    sphere), W (cell window), skin (neighbour-list margin, m), rebuild_every (steps between
    rebuilds), n_planes, gyroscopic (add −ω×Iω to the clump Euler equations; DEM-Engine omits
    it, so the default is off for parity), build_chunk (spheres per batch in the neighbour
    build), reduce (how contact forces and torques are summed over slots and spheres,
    :func:`_clump_sums`: "fused", "rows", "flat" or "auto", which is "fused" on the CPU and
    "flat" elsewhere — the fastest of each, measured on an H100; same numbers, different
    kernels).
    """

    n_clumps: int
    template: ClumpTemplate
    grid: Grid
    K: int = 32
    W: int = 12
    skin: float = 2e-3
    rebuild_every: int = 40
    n_planes: int = 5
    gyroscopic: bool = False
    build_chunk: int = 32768
    reduce: str = "auto"

    @property
    def n_spheres(self) -> int:
        return self.n_clumps * self.template.n_spheres

    def replace(self, **kw) -> DEMModel:
        return dataclasses.replace(self, **kw)

    def __eq__(self, other):
        return isinstance(other, DEMModel) and model_key(self) == model_key(other)

    def __hash__(self):
        return hash(model_key(self))


class DEMParams(NamedTuple):
    """Traced parameters.

    mat: MaterialParams; clump_mass: (); clump_inertia: (3,) principal; local: (S, 3) and
    radius: (S,) template spheres; gravity: (3,); dt: (); v_cap, v_err: () velocity cap and
    error threshold (m/s); plane_point, plane_normal: (P, 3) analytic planes (normals point into
    the domain).
    """

    mat: MaterialParams
    clump_mass: jax.Array
    clump_inertia: jax.Array
    local: jax.Array
    radius: jax.Array
    gravity: jax.Array
    dt: jax.Array
    v_cap: jax.Array
    v_err: jax.Array
    plane_point: jax.Array
    plane_normal: jax.Array


class Flags(NamedTuple):
    """Errors as data, OR-accumulated over a frame. ``max_count``/``max_cell`` are the largest
    candidate count per sphere and occupancy per cell seen (for reallocation)."""

    nbr_overflow: jax.Array
    cell_overflow: jax.Array
    skin_violation: jax.Array
    vel_error: jax.Array
    max_count: jax.Array
    max_cell: jax.Array


def no_flags() -> Flags:
    f = jnp.zeros((), bool)
    z = jnp.zeros((), jnp.int32)
    return Flags(f, f, f, f, z, z)


class DEMState(NamedTuple):
    """pos (Nc, 3), quat (Nc, 4) body→world, vel (Nc, 3), omega (Nc, 3) *body frame* (as DEME's
    omgBar); nbr (Ns, K) int32 (padding = Ns); pair_xi (Ns, K, 3), pair_age (Ns, K);
    wall_xi (Ns, P, 3), wall_age (Ns, P);
    ref_x (Ns, 3) sphere positions at the last rebuild; t () the time (a
    plain float32 sum: past 4 s each 5 µs step adds ~5 % too little or too much; nothing in
    the physics reads it, the drivers count frames); flags;
    pos_lo (Nc, 3), quat_lo (Nc, 4): the rounding remainders of pos and quat (compensated
    integration, :func:`kahan_add`; the pose is pos + pos_lo, contacts read pos alone)."""

    pos: jax.Array
    quat: jax.Array
    vel: jax.Array
    omega: jax.Array
    nbr: jax.Array
    pair_xi: jax.Array
    pair_age: jax.Array
    wall_xi: jax.Array
    wall_age: jax.Array
    ref_x: jax.Array
    t: jax.Array
    flags: Flags
    pos_lo: jax.Array
    quat_lo: jax.Array


#: layout version of DEMState leaves (checkpoints of another layout are not resumed)
STATE_LAYOUT = 3


def kahan_add(hi, lo, inc):
    """Compensated (Kahan) sum: (hi', lo') with hi' = fl(hi + (inc + lo)) and lo' its rounding
    error, so that hi + lo accumulates increments far below ulp(hi).

    Why: at the seed's step (5 µs) a float32 position of 4 m (ulp 4.8e-7 m) loses every
    increment below 2.4e-7 m, i.e. any motion slower than 4.8 cm/s, and rounds faster ones
    to whole ulps (a 10 cm/s clump moved 4.6 % short). A settling bed then cannot come to rest:
    its overlaps do not follow its velocities (measured on the H100, 23k clumps: still 0.16 m/s
    after 2 s of settling, and the whole 24° bed creeping at 3 cm/s). Forward-mode tangents
    pass through hi (lo's tangent is 0). XLA does not reassociate float adds, so
    (t − hi) − y is kept."""
    y = inc + lo
    t = hi + y
    return t, y - (t - hi)


class StepAux(NamedTuple):
    """bodies: what the ``bodies`` contact function of :func:`step` returned beside its forces
    (None without one)."""

    bodies: Any = None


def init_state(
    model: DEMModel,
    pos,
    quat,
    vel=None,
    omega=None,
    dtype=jnp.float32,
):
    """State with empty neighbour list and zero histories (the first chunk rebuilds)."""
    nc, ns, K, P = model.n_clumps, model.n_spheres, model.K, model.n_planes
    pos = jnp.asarray(pos, dtype).reshape(nc, 3)
    z3 = jnp.zeros((nc, 3), dtype)
    return DEMState(
        pos=pos,
        quat=jnp.asarray(quat, dtype).reshape(nc, 4),
        vel=z3 if vel is None else jnp.asarray(vel, dtype).reshape(nc, 3),
        omega=z3 if omega is None else jnp.asarray(omega, dtype).reshape(nc, 3),
        nbr=jnp.full((ns, K), ns, jnp.int32),
        pair_xi=jnp.zeros((ns, K, 3), dtype),
        pair_age=jnp.zeros((ns, K), dtype),
        wall_xi=jnp.zeros((ns, P, 3), dtype),
        wall_age=jnp.zeros((ns, P), dtype),
        ref_x=jnp.zeros((ns, 3), dtype),
        t=jnp.zeros((), dtype),
        flags=no_flags(),
        pos_lo=jnp.zeros((nc, 3), dtype),
        quat_lo=jnp.zeros((nc, 4), dtype),
    )


REDUCES = ("auto", "fused", "rows", "flat")


def _rotate(rot, v):
    """rot (..., 3, 3) @ v (..., 3), a batched ``dot_general``. (An elementwise form was
    measured on the H100: the same kernels, the same time.)"""
    return jnp.einsum("...ij,...j->...i", rot, v)


def reduce_form(how: str) -> str:
    """The form "auto" stands for on this backend: "fused" on the CPU, "flat" elsewhere."""
    if how == "auto":
        return "fused" if jax.default_backend() == "cpu" else "flat"
    return how


def _clump_sums(groups, nc: int, S: int, how: str):
    """Force Σ f and torque Σ r × g on each clump from its spheres' contact slots.

    ``groups``: (r, f, g) triples of component-first (3, Ns, M_k) arrays (lever arm from the
    clump centre, force, force + rolling moment force), one per contact kind; Ns = nc·S.
    Returns (nc, 3) each. ``how`` picks the form XLA sees (same numbers):

    * "fused": per-sphere sums ``sum(cross(r, g), slots)`` then a sum over the S spheres, left
      to XLA's fusion — on the H100 (component-last arrays) one loop fusion nesting
      both reductions with a component-major output was 63 % of the step;
    * "rows": per-component slot sums, then the sphere sum — a nested loop fusion in row
      layout (1.5× faster step than fused, component-last);
    * "flat": per component, the products of all slots of a clump's spheres as one (nc, S·M)
      row, one row reduction each (a reduction root, no nesting), materialised before stacking.

    H100, 185k clumps, K = 13, 40 steps (concatenating the contact groups alone
    took "fused" from 308 to 164 ms): component-last arrays fused 164 ms, rows 171 ms, flat
    134 ms; component-first (this code) fused 225 ms, rows 161 ms, flat 84 ms. On this
    repository's 2-core CPU (3,325 clumps): fused 1.3× faster than flat.
    """
    r, f, g = (jnp.concatenate(x, axis=2) if len(x) > 1 else x[0] for x in zip(*groups))
    how = reduce_form(how)
    if how not in REDUCES:
        raise ValueError(f"reduce {how!r}: expected one of {REDUCES}")
    if how == "fused":
        f_s, t_s = jnp.sum(f, axis=2), jnp.sum(_cross0(r, g), axis=2)  # (3, Ns)
        f_c, t_c = jnp.sum(f_s.reshape(3, nc, S), axis=2), jnp.sum(t_s.reshape(3, nc, S), axis=2)
        return f_c.T, t_c.T
    parts = (*f, *_cross0(r, g))
    if how == "rows":
        sums = [jnp.sum(jnp.sum(x, axis=1).reshape(nc, S), axis=1) for x in parts]
    else:
        sums = jax.lax.optimization_barrier([jnp.sum(x.reshape(nc, -1), axis=1) for x in parts])
    return jnp.stack(sums[:3], axis=-1), jnp.stack(sums[3:], axis=-1)


def _cross0(a, b):
    """a × b for component-first (3, ...) arrays."""
    return jnp.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def sphere_kinematics(model: DEMModel, p: DEMParams, s: DEMState):
    """World sphere centres xs (Ns, 3), lever arms arm = xs − X_owner (Ns, 3), owner linear and
    world angular velocities (Ns, 3) each, radii (Ns,), and the clump rotations (Nc, 3, 3)."""
    nc, S = model.n_clumps, model.template.n_spheres
    rot = quat_to_mat(s.quat)
    arm = _rotate(rot[:, None], p.local[None])  # (Nc, S, 3)
    xs = (s.pos[:, None, :] + arm).reshape(-1, 3)
    w = _rotate(rot, s.omega)
    v_s = jnp.broadcast_to(s.vel[:, None, :], (nc, S, 3)).reshape(-1, 3)
    w_s = jnp.broadcast_to(w[:, None, :], (nc, S, 3)).reshape(-1, 3)
    r_s = jnp.broadcast_to(p.radius[None, :], (nc, S)).reshape(-1)
    return xs, arm.reshape(-1, 3), v_s, w_s, r_s, rot


def owners(model: DEMModel):
    return jnp.repeat(jnp.arange(model.n_clumps, dtype=jnp.int32), model.template.n_spheres)


def rebuild(model: DEMModel, p: DEMParams, s: DEMState) -> DEMState:
    """Neighbour rebuild (§3.5 step 2) and history remap by pair id (step 3)."""
    ns = model.n_spheres
    if ns == 0:
        return s
    xs, _, _, _, r_s, _ = sphere_kinematics(model, p, s)
    nbr, ovf, covf, maxc = build_neighbors(
        model.grid,
        xs,
        r_s,
        owners(model),
        model.skin,
        model.K,
        model.W,
        model.build_chunk,
    )
    xi, age = remap_history(s.nbr, nbr, ns, s.pair_xi, s.pair_age)
    # Largest cell occupancy, for reallocating W (cheap: one segment_sum over cells).
    from cobrax.dem.neighbors import cell_coords, cell_hash

    occ = jax.ops.segment_sum(
        jnp.ones(ns, jnp.int32),
        cell_hash(model.grid, cell_coords(model.grid, xs)),
        model.grid.n_cells,
    )
    f = s.flags
    flags = f._replace(
        nbr_overflow=f.nbr_overflow | ovf,
        cell_overflow=f.cell_overflow | covf,
        max_count=jnp.maximum(f.max_count, maxc),
        max_cell=jnp.maximum(f.max_cell, jnp.max(occ)),
    )
    return s._replace(
        nbr=nbr, pair_xi=xi, pair_age=age, ref_x=jax.lax.stop_gradient(xs), flags=flags
    )


def _cross(a, b):
    return jnp.cross(a, b)


class SphereKin(NamedTuple):
    """Sphere kinematics of one step, component-first, for a ``bodies`` contact function:
    x (3, Ns) centres, arm (3, Ns) lever arms from the owning clump's centre, v (3, Ns) clump
    velocities, w (3, Ns) world angular velocities, r (Ns,) radii, m () clump mass."""

    x: jax.Array
    arm: jax.Array
    v: jax.Array
    w: jax.Array
    r: jax.Array
    m: jax.Array


def step(model: DEMModel, p: DEMParams, s: DEMState, bodies=None):
    """Advance one time step h = p.dt. Returns (state, StepAux).

    ``bodies``: optional contact function of external bodies moving with the step (the robot's
    links, :mod:`cobrax.dem.ground`): ``bodies(SphereKin) -> ((r_a, force, force + roll), out)``
    with (3, Ns, M) slot arrays (lever arm from the clump centre to the contact point, force on
    the sphere, force plus rolling-resistance force) reduced onto the clumps with the other
    contact kinds, and ``out`` any pytree, returned as ``StepAux.bodies``."""
    h = p.dt
    dtype = s.pos.dtype
    ns, nc, S = model.n_spheres, model.n_clumps, model.template.n_spheres
    xs, arm, v_s, w_s, r_s, rot = sphere_kinematics(model, p, s)
    m_c = p.clump_mass

    groups = []  # component-first (3, Ns, M) slot arrays (r_a, force, force + roll)
    if ns > 0:
        # Slot work is component-first (3, Ns, K) (hertz_mindlin_soa); the state keeps the
        # histories component-last, and XLA's layout assignment makes the moves free.
        xs_c, arm_c, v_c, w_c = xs.T, arm.T, v_s.T, w_s.T
        # sphere–sphere (both-sided dense slots)
        j = s.nbr
        active = j < ns
        take = lambda a: jnp.take(a, j, axis=-1, mode="fill", fill_value=0)  # noqa: E731
        xj, armj, vj, wj, rj = take(xs_c), take(arm_c), take(v_c), take(w_c), take(r_s)
        d = xs_c[:, :, None] - xj
        dist = safe_norm(d, axis=0)
        nrm = d / jnp.where(dist > 0, dist, 1.0)
        delta = r_s[:, None] + rj - dist
        lever = (r_s[:, None] - 0.5 * delta) * nrm
        r_a = arm_c[:, :, None] - lever
        r_b = (xs_c[:, :, None] - lever - xj) + armj
        rot_a = _cross0(w_c[:, :, None], r_a)
        rot_b = _cross0(wj, r_b)
        v_rel = v_c[:, :, None] + rot_a - vj - rot_b
        r_eff = r_s[:, None] * rj / jnp.where(active, r_s[:, None] + rj, 1.0)
        c = pair_coeffs(p.mat, TERRAIN, TERRAIN)
        pp = hertz_mindlin_soa(
            delta,
            nrm,
            v_rel,
            rot_a,
            rot_b,
            jnp.moveaxis(s.pair_xi, -1, 0),
            s.pair_age,
            r_eff,
            0.5 * m_c,
            c.E,
            c.G,
            c.beta,
            c.mu,
            c.crr,
            h,
            active,
        )
        groups.append((r_a, pp.force, pp.force + pp.roll))
        pair_xi = jnp.moveaxis(pp.xi, 0, -1)

        # sphere–plane
        pn = p.plane_normal.T[:, None, :]  # (3, 1, P)
        dist_p = jnp.sum((xs_c[:, :, None] - p.plane_point.T[:, None, :]) * pn, axis=0)
        delta_p = r_s[:, None] - dist_p
        n_p = jnp.broadcast_to(pn, (3, ns, model.n_planes))
        r_a = arm_c[:, :, None] - (r_s[:, None] - 0.5 * delta_p) * n_p
        rot_a = _cross0(w_c[:, :, None], r_a)
        v_rel = v_c[:, :, None] + rot_a
        c = pair_coeffs(p.mat, TERRAIN, BOUNDARY)
        wp = hertz_mindlin_soa(
            delta_p,
            n_p,
            v_rel,
            rot_a,
            jnp.zeros_like(rot_a),
            jnp.moveaxis(s.wall_xi, -1, 0),
            s.wall_age,
            r_s[:, None],
            m_c,
            c.E,
            c.G,
            c.beta,
            c.mu,
            c.crr,
            h,
        )
        groups.append((r_a, wp.force, wp.force + wp.roll))
        pair_age, wall_xi, wall_age = pp.age, jnp.moveaxis(wp.xi, 0, -1), wp.age
    else:
        pair_xi, pair_age, wall_xi, wall_age = s.pair_xi, s.pair_age, s.wall_xi, s.wall_age

    bodies_out = None
    if bodies is not None and ns > 0:
        group, bodies_out = bodies(SphereKin(xs.T, arm.T, v_s.T, w_s.T, r_s, m_c))
        groups.append(group)

    # clump reduction and extended-Taylor integration (docs/dem.md §1.1)
    if groups:
        f_c, t_c = _clump_sums(groups, nc, S, model.reduce)
    else:
        f_c = t_c = jnp.zeros((nc, 3), dtype)
    acc = f_c / m_c + p.gravity
    pos, pos_lo = kahan_add(s.pos, s.pos_lo, h * (s.vel + 0.5 * h * acc))
    vel = s.vel + h * acc
    speed = safe_norm(vel)
    vel_err = jnp.any(speed > p.v_err)
    vel = vel * jnp.minimum(1.0, p.v_cap / jnp.maximum(speed, 1e-30))[:, None]
    inertia = p.clump_inertia
    tau_b = _rotate(jnp.swapaxes(rot, -1, -2), t_c)  # body frame: Rᵀ τ
    if model.gyroscopic:
        tau_b = tau_b - _cross(s.omega, inertia * s.omega)
    alpha = tau_b / inertia
    # q ⊗ exp(θ) = q + q ⊗ (exp(θ) − 1), summed with compensation; |q| is kept to rounding by
    # the exact rotation, so it is renormalised only where it has drifted (a per-step division
    # would add ulp-sized errors every step, the very ones the compensation removes)
    dq = quat_mul(s.quat, quat_expm1(h * (s.omega + 0.5 * h * alpha)))
    quat, quat_lo = kahan_add(s.quat, s.quat_lo, dq)
    qn = jnp.linalg.norm(quat, axis=-1, keepdims=True)
    drift = jnp.abs(qn - 1.0) > 1e-6
    quat = jnp.where(drift, quat / qn, quat)
    quat_lo = jnp.where(drift, 0.0, quat_lo)
    omega = s.omega + h * alpha

    flags = s.flags._replace(vel_error=s.flags.vel_error | vel_err)
    new = DEMState(
        pos,
        quat,
        vel,
        omega,
        s.nbr,
        pair_xi,
        pair_age,
        wall_xi,
        wall_age,
        s.ref_x,
        s.t + h,
        flags,
        pos_lo,
        quat_lo,
    )
    return new, StepAux(bodies_out)


def chunk(model: DEMModel, p: DEMParams, s: DEMState):
    """Rebuild, then ``model.rebuild_every`` steps; sets the skin-violation flag if a sphere
    moved more than skin/2 since the rebuild. Returns (state, mean StepAux over the chunk)."""
    s = rebuild(model, p, s)
    s, aux = jax.lax.scan(lambda st, _: step(model, p, st), s, None, length=model.rebuild_every)
    xs, *_ = sphere_kinematics(model, p, s)
    moved = jnp.max(safe_norm(xs - s.ref_x)) if model.n_spheres else 0.0
    s = s._replace(
        flags=s.flags._replace(skin_violation=s.flags.skin_violation | (moved > 0.5 * model.skin))
    )
    return s, jax.tree_util.tree_map(lambda a: jnp.mean(a, axis=0), aux)


def advance(model: DEMModel, p: DEMParams, s: DEMState, n_chunks: int):
    """``n_chunks`` chunks with flags reset at the start. Returns (state, frame-mean StepAux)."""
    s = s._replace(flags=no_flags())
    s, aux = jax.lax.scan(lambda st, _: chunk(model, p, st), s, None, length=n_chunks)
    return s, jax.tree_util.tree_map(lambda a: jnp.mean(a, axis=0), aux)


def model_key(model: DEMModel) -> tuple:
    """Value key of a model (all static fields; the template by its geometry)."""
    t = model.template
    tk = (t.name, t.local.tobytes(), t.radius.tobytes(), float(t.volume), t.moi.tobytes())
    fields = tuple(
        getattr(model, f.name) for f in dataclasses.fields(model) if f.name != "template"
    )
    return (tk, *fields)


_advance = jax.jit(advance, static_argnums=(0, 3))


def advance_jit(model: DEMModel, n_chunks: int):
    """Compiled :func:`advance` for (model, n_chunks): ``f(params, state)``. ``jax.jit`` caches
    by the model's value, so equal models share one program."""
    return lambda p, s: _advance(model, p, s, n_chunks)


def grow_state(s: DEMState, K_new: int) -> DEMState:
    """Pad the neighbour slots of a state to a larger capacity K_new (history kept)."""
    ns, K = s.nbr.shape
    if K_new <= K:
        return s
    pad = K_new - K
    return s._replace(
        nbr=jnp.concatenate([s.nbr, jnp.full((ns, pad), ns, jnp.int32)], axis=1),
        pair_xi=jnp.concatenate([s.pair_xi, jnp.zeros((ns, pad, 3), s.pair_xi.dtype)], axis=1),
        pair_age=jnp.concatenate([s.pair_age, jnp.zeros((ns, pad), s.pair_age.dtype)], axis=1),
    )


def fit_capacity(
    model: DEMModel,
    params: DEMParams,
    state: DEMState,
    margin: float = 1.5,
    k_min: int = 8,
    k_probe: int = 64,
) -> tuple[DEMModel, DEMState]:
    """Size the neighbour capacity K to the bed: one neighbour build at the state's positions with
    a generous probe capacity gives the largest candidate count c_max of any sphere, and
    K = max(k_min, ceil(margin · c_max) + 2). Every sphere–sphere slot costs the full contact law
    each step whether it holds a neighbour or not, so K sets the step's cost; a settled bed of
    seed grains at the default skin has c_max = 7 (mean 2.2), so K = 13, where the old fixed
    K = 32 did 2.5× the slot work. Contacts added later (a body pressing in) overflow K, and
    :func:`run_frames` grows it and replays the frame, as before.

    Only for a state without contact history (fresh from :func:`init_state`); returns the new
    model and the state with empty slots of the new capacity."""
    ns = model.n_spheres
    if ns == 0:
        return model, state
    if bool(jnp.any(state.nbr < ns)):
        raise ValueError("fit_capacity needs a state without contact history (from init_state)")
    xs, _, _, _, r_s, _ = sphere_kinematics(model, params, state)
    _, _, _, c_max = build_neighbors(
        model.grid, xs, r_s, owners(model), model.skin, max(k_probe, model.K), model.W,
        model.build_chunk,
    )  # fmt: skip
    K = max(int(k_min), int(np.ceil(margin * int(c_max))) + 2)
    new = model.replace(K=K)
    z = jnp.zeros((), state.pair_xi.dtype)
    return new, state._replace(
        nbr=jnp.full((ns, K), ns, jnp.int32),
        pair_xi=jnp.broadcast_to(z, (ns, K, 3)),
        pair_age=jnp.broadcast_to(z, (ns, K)),
    )


def reallocate(model: DEMModel, s: DEMState, flags: Flags, r_max: float, min_rebuild: int = 5):
    """Host-side reallocation after an overflow: grow K and/or W by the observed maxima × 1.25.
    After a skin violation, rebuild twice as often when ``rebuild_every`` is even and ≥ 2 ×
    ``min_rebuild`` (keeps K small: a fast grain costs more rebuilds, not a bigger list for all
    spheres); otherwise grow the skin (and so the cell size) by 1.5."""
    kw = {}
    if bool(flags.nbr_overflow):
        kw["K"] = max(int(np.ceil(int(flags.max_count) * 1.25)) + 2, model.K + 4)
    if bool(flags.cell_overflow):
        kw["W"] = max(int(np.ceil(int(flags.max_cell) * 1.25)) + 1, model.W + 2)
    if bool(flags.skin_violation):
        N = model.rebuild_every
        if N % 2 == 0 and N >= 2 * min_rebuild:
            kw["rebuild_every"] = N // 2
        else:
            skin = model.skin * 1.5
            g = model.grid
            lo = np.asarray(g.origin)
            hi = lo + np.asarray(g.dims) * g.cell_size
            kw["skin"] = skin
            kw["grid"] = Grid.covering(lo, hi, 2.0 * r_max + skin)
    new = model.replace(**kw)
    return new, grow_state(s, new.K)


def run_frames(
    model,
    params,
    state,
    n_frames: int,
    n_chunks: int,
    on_frame=None,
    max_retries: int = 8,
    log=None,
):
    """Host loop: ``n_frames`` × :func:`advance` (``n_chunks`` chunks each, i.e. a fixed number of
    steps per frame: if a reallocation halves ``rebuild_every``, the chunk count doubles). On
    neighbour/cell overflow or skin violation, reallocate and replay the frame from its start
    state. On a
    velocity error (> v_err) stop and return. ``on_frame(i, state, aux)`` is called after each
    accepted frame. Returns (model, state, error message or None)."""
    r_max = float(np.max(model.template.radius))
    steps_per_frame = n_chunks * model.rebuild_every
    frame = 0
    retries = 0
    while frame < n_frames:
        n_chunks = steps_per_frame // model.rebuild_every
        s1, aux = advance_jit(model, n_chunks)(params, state)
        f = jax.device_get(s1.flags)
        if bool(f.nbr_overflow) or bool(f.cell_overflow) or bool(f.skin_violation):
            retries += 1
            if retries > max_retries:
                return model, state, f"reallocation failed after {max_retries} retries ({f})"
            model, state = reallocate(model, state, f, r_max)
            if log:
                log(
                    f"frame {frame}: reallocated K={model.K} W={model.W} skin={model.skin:.3g} "
                    f"rebuild_every={model.rebuild_every}"
                )
            continue
        retries = 0
        state = s1
        if bool(f.vel_error):
            return model, state, f"velocity above v_err in frame {frame}"
        if on_frame is not None:
            on_frame(frame, state, aux)
        frame += 1
    return model, state, None


def box_planes(lx: float, ly: float, walls: bool = True, dtype=jnp.float32):
    """Floor z = 0 and (optionally) the four side walls x = 0, x = lx, y = 0, y = ly, with
    inward normals. Returns (points (P, 3), normals (P, 3))."""
    pts = [[0.0, 0.0, 0.0]]
    nrm = [[0.0, 0.0, 1.0]]
    if walls:
        pts += [[0.0, 0.0, 0.0], [lx, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, ly, 0.0]]
        nrm += [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]
    return jnp.asarray(pts, dtype), jnp.asarray(nrm, dtype)


def tilted_gravity(g: float, slope_deg: float, dtype=jnp.float32):
    """g (−z on a flat bed) tilted by the slope: (g sin θ, 0, −g cos θ); down-slope is +x."""
    th = np.deg2rad(slope_deg)
    return jnp.asarray([g * np.sin(th), 0.0, -g * np.cos(th)], dtype)


def make_params(
    template: ClumpTemplate,
    mat: MaterialParams,
    density: float,
    dt: float,
    gravity,
    planes,
    v_cap: float = 20.0,
    v_err: float = 35.0,
    dtype=jnp.float32,
) -> DEMParams:
    """Assemble :class:`DEMParams`; mass = ρV and inertia = ρ·MOI of the (scaled) template."""
    if density <= 0 or dt <= 0:
        raise ValueError("density and dt must be > 0")
    pts, nrm = planes
    return DEMParams(
        mat=jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), mat),
        clump_mass=jnp.asarray(template.mass(density), dtype),
        clump_inertia=jnp.asarray(template.inertia(density), dtype),
        local=jnp.asarray(template.local, dtype),
        radius=jnp.asarray(template.radius, dtype),
        gravity=jnp.asarray(gravity, dtype),
        dt=jnp.asarray(dt, dtype),
        v_cap=jnp.asarray(v_cap, dtype),
        v_err=jnp.asarray(v_err, dtype),
        plane_point=jnp.asarray(pts, dtype),
        plane_normal=jnp.asarray(nrm, dtype),
    )

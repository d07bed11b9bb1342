"""The DEM granular bed as a ground model (:class:`cobrax.contact.base.GroundModel`): the robot's
link capsules move through a bed of clumps, with the same Hertz–Mindlin law the grains use among
themselves (docs/dem.md §1.1, §4).

State: the DEM state (clump poses and velocities, neighbour list, grain–grain and grain–wall
histories) and a tangential history per (grain sphere, link) pair. One robot step of length dt:

1. The links are prescribed bodies for the step. Their pose is **linearly advanced** with the
   robot's velocities of t_n over the step: at sub-step k (τ = k h) the capsule centre is
   c + v_c τ (v_c the velocity of the centre point), the centre of mass com + v τ, and the axis
   a + τ ω × a (renormalised); v and ω are held. The pose follows the velocities the grains see,
   so overlaps grow as the relative velocities say.
2. ``n_sub = dt / h`` DEM sub-steps (``h`` the DEM step, sub-cycling): each computes the
   sphere–capsule contacts (closest point on the capsule's segment; overlap
   δ = r_s + R_cap − |x_s − q|, normal from that point q to the sphere centre, contact point at
   mid-overlap), the law of :func:`cobrax.dem.contact.hertz_mindlin_soa` with the
   ``terrain``–``wheel`` pair coefficients (the ``wheel`` material is the moving body's, here
   the robot's links), R* = r_sphere (the analytic-body convention of DEM-Engine, as for the
   wheel) and m* = m_clump m_link/(m_clump + m_link), and reduces the reaction onto the clumps
   with the grain–grain and grain–wall contacts (:func:`cobrax.dem.simulate.step`'s ``bodies``).
   Every (sphere, link) pair is evaluated (no neighbour search: Ns × n_links work per sub-step,
   no capacity to overflow) and keeps its tangential history ξ and age, zeroed out of contact as
   the law does. The grain neighbour list is rebuilt every ``n_sub / n_chunks`` sub-steps.
3. The output is the per-link wrench about the link's centre of mass **averaged over the
   sub-steps** (the force held over the robot step: the robot's impulse is then exactly minus
   the impulse given to the grains), the upward component of that force (``normal_force``, up
   being −gravity), whether any sphere touched the link during the step, and the largest
   sphere–capsule overlap δ (``penetration``).

Capacities are fixed (docs/code-style.md §5): neighbour or cell overflow, a grain moving more
than skin/2 between rebuilds and a grain above ``v_err`` set the DEM flags, which stay set for
the rollout; :meth:`DEMGround.diagnostics` reports them and ``cobrax simulate`` marks the run
diverged. Raise ``terrain.dem.K``/``W``/``skin`` (or lower ``rebuild_every``) and rerun.

Config (``terrain: {model: dem, dem: {...}}``, :class:`DEMSection`) and build
(:func:`make_dem_ground`): the bed is prepared (HCP fill to ``depth``, settling) and cached by
:func:`load_or_prepare_bed` (one bed cache for the robot and the tumbling body).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cobrax.config import ConfigError, from_dict
from cobrax.contact.base import Kinematics, LinkShape, TerrainOutput
from cobrax.contact.ground import Surface, SurfaceParams
from cobrax.dem import bed as bed_mod
from cobrax.dem import simulate as sim
from cobrax.dem.clumps import TEMPLATES, get_template, quat_to_mat
from cobrax.dem.contact import ContactOut, hertz_mindlin_soa
from cobrax.dem.materials import MATERIAL_KEYS, MATERIAL_NAMES, TERRAIN, WHEEL, pair_coeffs
from cobrax.dem.neighbors import Grid
from cobrax.mathx import safe_norm

FLAG_NAMES = ("nbr_overflow", "cell_overflow", "skin_violation", "vel_error")


# ----------------------------------------------------------------------------- contact kernel


class Capsules(NamedTuple):
    """Link capsules at one instant, component-first: center (3, L), axis (3, L) unit,
    com (3, L), vel (3, L) centre-of-mass velocity, omega (3, L), radius (L,), half (L,) half
    segment length, mass (L,)."""

    center: jax.Array
    axis: jax.Array
    com: jax.Array
    vel: jax.Array
    omega: jax.Array
    radius: jax.Array
    half: jax.Array
    mass: jax.Array


class CapsuleContacts(NamedTuple):
    """Sphere–capsule contacts, (3, Ns, L) or (Ns, L): law output ``law`` (force on the sphere,
    rolling force, new history; :class:`cobrax.dem.contact.ContactOut`, component-first),
    r_a lever arm from the clump centre to the contact point, r_b from the link's centre of mass
    to it, delta overlap."""

    law: ContactOut
    r_a: jax.Array
    r_b: jax.Array
    delta: jax.Array


def _cross0(a, b):
    return jnp.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _segment_offset(x, c, a, half):
    """x − q with q = c + clip((x − c)·a, −half, half) a the closest point of the segment
    (component-first arrays, broadcast against each other)."""
    rel = x - c
    t = jnp.clip(jnp.sum(rel * a, axis=0), -half, half)
    return rel - t * a


def capsule_contacts(sk: sim.SphereKin, caps: Capsules, xi, age, coeffs, h) -> CapsuleContacts:
    """The Hertz–Mindlin contacts of every sphere (A) with every capsule (B), or with the
    capsules of its own slots.

    Capsule: the segment c + t a, |t| ≤ half, with radius R. Closest point
    q = c + clip((x − c)·a, −half, half) a; d = x − q, n = d/|d| (B → A), δ = r + R − |d|;
    contact point p = x − (r − δ/2) n; v_rel = v_A(p) − v_B(p) with v_B(p) = v + ω × (p − com).
    sk: the spheres (:class:`cobrax.dem.simulate.SphereKin`); caps: one capsule per link
    ((3, L) and (L,) fields: every pair) or per slot ((3, Ns, M) and (Ns, M): each sphere's
    slots); xi (3, Ns, L|M), age (Ns, L|M): the pairs' tangential history; coeffs:
    :class:`cobrax.dem.materials.PairCoeffs`; h: time step.
    """
    e = lambda v: v if v.ndim == 3 else v[:, None, :]  # noqa: E731  (3, L) -> (3, 1, L)
    x = sk.x[:, :, None]
    d = _segment_offset(x, e(caps.center), e(caps.axis), caps.half)
    dist = safe_norm(d, axis=0)
    nrm = d / jnp.where(dist > 0, dist, 1.0)
    r = sk.r[:, None]
    delta = r + caps.radius - dist
    lever = (r - 0.5 * delta) * nrm
    r_a = sk.arm[:, :, None] - lever
    r_b = x - lever - e(caps.com)
    rot_a = _cross0(sk.w[:, :, None], r_a)
    rot_b = _cross0(e(caps.omega), r_b)
    v_rel = sk.v[:, :, None] + rot_a - e(caps.vel) - rot_b
    m_eff = sk.m * caps.mass / (sk.m + caps.mass)
    law = hertz_mindlin_soa(
        delta, nrm, v_rel, rot_a, rot_b, xi, age, r, m_eff,
        coeffs.E, coeffs.G, coeffs.beta, coeffs.mu, coeffs.crr, h,
    )  # fmt: skip
    return CapsuleContacts(law, r_a, r_b, delta)


def link_sums(cc: CapsuleContacts, onehot=None):
    """Per-link reaction of the spheres' contacts: force (L, 3) = −Σ f and torque (L, 3) about
    the link's centre of mass = Σ r_b × −(f + f_roll) (the rolling-resistance force acts on
    both bodies, as between two grains). ``onehot`` (Ns, M, L): which link each slot holds
    (slotted contacts); None: the contacts are (sphere, link) pairs."""
    tq = _cross0(cc.r_b, cc.law.force + cc.law.roll)
    if onehot is None:
        return -jnp.sum(cc.law.force, axis=1).T, -jnp.sum(tq, axis=1).T
    return (-jnp.einsum("cnm,nml->lc", cc.law.force, onehot),
            -jnp.einsum("cnm,nml->lc", tq, onehot))  # fmt: skip


def capsule_gaps(x, r, caps: Capsules):
    """Gap |x − q| − r − R of every sphere (x (3, Ns), r (Ns,)) to every capsule ((3, L)):
    (Ns, L); negative where they overlap."""
    d = _segment_offset(x[:, :, None], caps.center[:, None, :], caps.axis[:, None, :], caps.half)
    return safe_norm(d, axis=0) - r[:, None] - caps.radius


# ----------------------------------------------------------------------------- ground model


class DEMGroundParams(NamedTuple):
    """dem: the bed's :class:`cobrax.dem.simulate.DEMParams` (its ``dt`` is replaced by
    dt / n_sub each step); pos0 (Nc, 3), quat0 (Nc, 4): the settled bed at t = 0; surface: a
    plane at the highest sphere top of the settled bed (where a body placed on the bed starts out
    of contact; used to place the robot)."""

    dem: sim.DEMParams
    pos0: jax.Array
    quat0: jax.Array
    surface: SurfaceParams


class DEMGroundState(NamedTuple):
    """dem: :class:`cobrax.dem.simulate.DEMState`; xi (Ns, L, 3), age (Ns, L): the tangential
    history of each (sphere, link) pair; body_flags (2,) bool, OR-accumulated over the rollout:
    [a sphere had more links within ``body_skin`` than its slots hold, a sphere came within
    touching distance of a link outside its slots in one robot step] (slotted contacts);
    since () int32: robot steps since the last neighbour rebuild (when a robot step is shorter
    than the rebuild interval, :meth:`DEMGround.step`; a fresh state rebuilds on its first
    step)."""

    dem: sim.DEMState
    xi: jax.Array
    age: jax.Array
    body_flags: jax.Array
    since: jax.Array


class _Acc(NamedTuple):
    force: jax.Array  # (L, 3) summed over sub-steps
    torque: jax.Array  # (L, 3)
    up: jax.Array  # (L,)
    delta: jax.Array  # (L,) max
    touch: jax.Array  # (L,) bool


@dataclass(frozen=True, eq=False)
class DEMGround:
    """Static: the bed's :class:`cobrax.dem.simulate.DEMModel` (its ``rebuild_every`` is the
    sub-steps between neighbour rebuilds: n_sub / n_chunks, or a whole number of robot steps,
    :attr:`rebuild_steps`), n_links, n_sub (DEM sub-steps per robot step),
    n_chunks (neighbour rebuilds per robot step; n_sub is a multiple of it), surface (the
    placement plane's kind), slots and body_skin (the sphere–link pairs evaluated: 0, every
    pair each sub-step; M > 0, each sphere's M nearest links, chosen once per robot step among
    those within ``body_skin`` of touching; see :meth:`step`). Equal by value (the DEM model by
    :func:`cobrax.dem.simulate.model_key`), so grounds built from equal configs share compiled
    programs."""

    dem: sim.DEMModel
    n_links: int
    n_sub: int
    n_chunks: int
    surface: Surface = Surface("plane")
    slots: int = 0
    body_skin: float = 0.0

    def _key(self):
        return (sim.model_key(self.dem), self.n_links, self.n_sub, self.n_chunks, self.surface,
                self.slots, self.body_skin)  # fmt: skip

    def __eq__(self, other):
        return isinstance(other, DEMGround) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

    def init(self, params: DEMGroundParams) -> DEMGroundState:
        dtype = params.pos0.dtype
        s = sim.init_state(self.dem, params.pos0, params.quat0, dtype=dtype)
        ns, L = self.dem.n_spheres, self.n_links
        return DEMGroundState(s, jnp.zeros((ns, L, 3), dtype), jnp.zeros((ns, L), dtype),
                              jnp.zeros((2,), bool),
                              jnp.asarray(self.rebuild_steps - 1, jnp.int32))  # fmt: skip

    @property
    def rebuild_steps(self) -> int:
        """Most robot steps between neighbour rebuilds: 1 when a robot step holds at least
        ``rebuild_every`` sub-steps (it rebuilds ``n_chunks`` times per step), else as many
        whole robot steps as fit in ``rebuild_every`` sub-steps (and fewer where the grains move
        fast, :meth:`step`)."""
        return max(1, self.dem.rebuild_every // self.n_sub)

    @property
    def slotted(self) -> bool:
        """Whether contacts are evaluated in per-sphere slots (fewer than n_links)."""
        return 0 < self.slots < self.n_links

    def step(self, params: DEMGroundParams, state: DEMGroundState, kin: Kinematics,
             shape: LinkShape, dt):  # fmt: skip
        """One robot step: ``n_sub`` DEM sub-steps with the links as prescribed capsules.

        Slotted contacts (``slots`` M < n_links): at the step's start each sphere keeps the M
        links with the smallest gap (:func:`capsule_gaps`) and evaluates only those pairs in the
        sub-steps; the pairs' histories are gathered into the slots and scattered back, and a
        pair not in a sphere's slots ends the step with zero history, as the law leaves a pair
        out of contact. This equals every-pair evaluation as long as no pair outside the slots
        touches within the step: ``body_flags[1]`` is set when, for some sphere, its displacement
        over the step plus the largest point displacement of any link reached its gap to the
        nearest link outside its slots (the only way such a pair can touch); ``body_flags[0]``
        when a sphere had more than M links within ``body_skin`` of touching at the start
        (slots too few for that margin).

        Neighbour rebuilds: ``n_chunks`` per step when a step holds at least ``rebuild_every``
        sub-steps; otherwise at the start of a step once :attr:`rebuild_steps` steps have passed
        since the last one, or earlier when a sphere's displacement since it plus twice its
        current speed times dt would exceed half the skin (the Verlet-list criterion; a
        displacement beyond half the skin at a chunk's end still sets ``skin_violation``)."""
        dem = self.dem
        dtype = params.pos0.dtype
        h = jnp.asarray(dt, dtype) / self.n_sub
        p = params.dem._replace(dt=h)
        coeffs = pair_coeffs(p.mat, TERRAIN, WHEEL)
        g = p.gravity
        gn = safe_norm(g)
        up = jnp.where(gn > 0, -g / jnp.where(gn > 0, gn, 1.0), jnp.asarray([0.0, 0.0, 1.0], dtype))
        a = lambda v: jnp.asarray(v, dtype).T  # noqa: E731  (L, 3) -> (3, L)
        center, com, vel, omega = a(kin.center), a(kin.com), a(kin.vel), a(kin.omega)
        axis = a(kin.axis)
        v_center = vel + _cross0(omega, center - com)
        w_axis = _cross0(omega, axis)
        radius, half, mass = (jnp.asarray(x, dtype) for x in shape)
        L = self.n_links
        per_chunk = self.n_sub // self.n_chunks
        xi0 = jnp.moveaxis(state.xi, -1, 0)  # (3, Ns, L)
        age0 = state.age
        body_flags = state.body_flags
        onehot = None
        if self.slotted or self.rebuild_steps > 1:  # the spheres at the step's start
            x0, arm0, v0, w0, r0, _ = sim.sphere_kinematics(dem, p, state.dem)
        if self.slotted:
            # the largest displacement of any point of any link over the step
            reach = safe_norm(v_center, axis=0) + safe_norm(omega, axis=0) * (half + radius)
            link_move = jnp.max(reach) * jnp.asarray(dt, dtype)
            start = Capsules(center, axis, com, vel, omega, radius, half, mass)
            gap = capsule_gaps(x0.T, r0, start)
            neg, idx = jax.lax.top_k(-gap, min(self.slots + 1, L))
            g_next = -neg[:, self.slots]  # each sphere's nearest link outside its slots
            overflow = jnp.any(g_next < self.body_skin)
            idx = idx[:, : self.slots]  # (Ns, M), distinct per row
            onehot = (idx[..., None] == jnp.arange(L)).astype(dtype)  # (Ns, M, L)
            pick = lambda v: v[:, idx]  # noqa: E731  (3, L) -> (3, Ns, M)
            center, axis, com, vel, omega = (pick(v) for v in (center, axis, com, vel, omega))
            v_center, w_axis = pick(v_center), pick(w_axis)
            radius, half, mass = radius[idx], half[idx], mass[idx]
            xi0 = jnp.take_along_axis(xi0, idx[None], axis=2)
            age0 = jnp.take_along_axis(age0, idx, axis=1)

        def caps_at(tau):
            ax = axis + tau * w_axis
            ax = ax / safe_norm(ax, axis=0, keepdims=True)
            return Capsules(center + tau * v_center, ax, com + tau * vel, vel, omega, radius,
                            half, mass)  # fmt: skip

        def per_link(cc):
            f, tq = link_sums(cc, onehot)
            pen = jnp.maximum(cc.delta, 0.0)
            if onehot is None:
                return f, tq, jnp.any(cc.delta > 0.0, axis=0), jnp.max(pen, axis=0)
            touch = jnp.einsum("nm,nml->l", (cc.delta > 0.0).astype(dtype), onehot) > 0
            return f, tq, touch, jnp.max(pen[..., None] * onehot, axis=(0, 1))

        def sub(carry, k):
            s, xi, age, acc = carry
            caps = caps_at(k.astype(dtype) * h)

            def bodies(sk):
                cc = capsule_contacts(sk, caps, xi, age, coeffs, h)
                out = (cc.law.xi, cc.law.age, *per_link(cc))
                return (cc.r_a, cc.law.force, cc.law.force + cc.law.roll), out

            s, aux = sim.step(dem, p, s, bodies)
            xi, age, f, tq, touch, dmax = aux.bodies
            acc = _Acc(acc.force + f, acc.torque + tq, acc.up + f @ up,
                       jnp.maximum(acc.delta, dmax), acc.touch | touch)  # fmt: skip
            return (s, xi, age, acc), None

        since = jnp.zeros((), jnp.int32)
        if self.rebuild_steps > 1:  # one chunk per step: rebuild at its start when due
            speed = safe_norm(v0) + safe_norm(w0) * safe_norm(arm0)
            ahead = jnp.max(safe_norm(x0 - state.dem.ref_x) + 2.0 * speed * dt)
            due = (state.since + 1 >= self.rebuild_steps) | (ahead > 0.5 * dem.skin)
            since = jnp.where(due, 0, state.since + 1).astype(jnp.int32)

        def chunk(carry, c):
            s, xi, age, acc = carry
            if self.rebuild_steps == 1:
                s = sim.rebuild(dem, p, s)
            else:
                s = jax.lax.cond(due, lambda q: sim.rebuild(dem, p, q), lambda q: q, s)
            ks = c * per_chunk + jnp.arange(per_chunk)
            (s, xi, age, acc), _ = jax.lax.scan(sub, (s, xi, age, acc), ks)
            xs, *_ = sim.sphere_kinematics(dem, p, s)
            moved = jnp.max(safe_norm(xs - s.ref_x))
            f = s.flags
            s = s._replace(
                flags=f._replace(skin_violation=f.skin_violation | (moved > 0.5 * dem.skin))
            )
            return (s, xi, age, acc), None

        z3 = jnp.zeros((L, 3), dtype)
        z1 = jnp.zeros((L,), dtype)
        acc0 = _Acc(z3, z3, z1, z1, jnp.zeros((L,), bool))
        carry = (state.dem, xi0, age0, acc0)
        (s, xi, age, acc), _ = jax.lax.scan(chunk, carry, jnp.arange(self.n_chunks))
        if self.slotted:
            x1, *_ = sim.sphere_kinematics(dem, p, s)
            # a pair outside a sphere's slots can have touched within the step only where the
            # sphere's motion plus the links' largest closed the gap to its nearest such link
            moved = safe_norm(x1 - x0, axis=-1)
            missed = jnp.any(g_next < moved + link_move)
            body_flags = body_flags | jnp.stack([overflow, missed])
            xi = jnp.einsum("cnm,nml->cnl", xi, onehot)  # back to (sphere, link) pairs
            age = jnp.einsum("nm,nml->nl", age, onehot)
        n = jnp.asarray(self.n_sub, dtype)
        out = TerrainOutput(
            wrench=jnp.concatenate([acc.force, acc.torque], axis=-1) / n,
            normal_force=acc.up / n,
            in_contact=acc.touch.astype(dtype),
            penetration=acc.delta,
        )
        return out, DEMGroundState(s, jnp.moveaxis(xi, 0, -1), age, body_flags, since)

    def diagnostics(self, state: DEMGroundState) -> dict:
        """The DEM's error flags over the rollout so far (True: the run is not to be trusted)."""
        f = jax.device_get(state.dem.flags)
        out = {k: bool(np.any(getattr(f, k))) for k in FLAG_NAMES}
        b = np.asarray(jax.device_get(state.body_flags)).reshape(-1, 2)
        out.update(body_overflow=bool(np.any(b[:, 0])), body_skin_violation=bool(np.any(b[:, 1])))
        return out


# ----------------------------------------------------------------------------- config


def _positive(obj, path, names):
    for n in names:
        v = getattr(obj, n)
        if v is not None and not v > 0:
            raise ConfigError(f"{path}.{n}: must be > 0, got {v}")


@dataclass
class GrainsSection:
    template: str = "triangular_flat"  # cobrax.dem.clumps.TEMPLATES
    scale: float = 0.02  # template scale (triangular_flat: sphere radius 0.8 × scale)
    density: float = 2600.0  # kg/m³

    def validate(self, path):
        if self.template not in TEMPLATES:
            raise ConfigError(
                f"{path}.template: unknown template {self.template!r} (have {sorted(TEMPLATES)})"
            )
        _positive(self, path, ("scale", "density"))


@dataclass
class BedSection:
    """Bed preparation (docs/dem.md §1.2; :func:`cobrax.dem.bed.prepare_bed`)."""

    spacing_factor: float = 2.7  # HCP pitch = spacing_factor × grains.scale
    settle_time: float = 2.0  # s, upper bound of settling
    settle_dt: float = 5e-6  # s
    settle_v_tol: float | None = 0.01  # m/s: settled once every clump is slower (null: settle_time)
    settle_min_time: float = 0.3  # s
    settle_rebuild_every: int = 40
    settle_skin: float | None = None  # m; null: 0.1 r_sphere
    settle_mu: float | None = None  # grain friction while settling (null: the terrain's)
    seed: int = 0  # orientation RNG seed
    cache: str | None = "beds/sidewinding_dem_bed.npz"  # null: no cache

    def validate(self, path):
        _positive(self, path, ("spacing_factor", "settle_time", "settle_dt", "settle_v_tol",
                               "settle_rebuild_every", "settle_skin"))  # fmt: skip
        if self.settle_min_time < 0:
            raise ConfigError(f"{path}.settle_min_time: must be >= 0, got {self.settle_min_time}")
        if self.settle_mu is not None and self.settle_mu < 0:
            raise ConfigError(f"{path}.settle_mu: must be null or >= 0, got {self.settle_mu}")


def _default_materials():
    return {
        "terrain": {"E": 1.0e8, "nu": 0.3, "cor": 0.1, "mu": 0.67, "crr": 0.05},
        "wheel": {"E": 1.0e9, "nu": 0.3, "cor": 0.4, "mu": 0.6, "crr": 0.02},
        "boundary": {"E": 1.0e9, "nu": 0.3, "cor": 0.4, "mu": 0.6, "crr": 0.02},
    }


@dataclass
class DEMSection:
    """``terrain.dem``: a bed of ``size`` (x, y) m centred at ``center``, filled to ``depth`` m
    before settling; materials as :func:`cobrax.dem.materials.make_materials` (``wheel`` is the
    robot links' material; a material given in part keeps the defaults' other keys); the DEM step
    ``dt`` must divide the robot's ``sim.dt``. K: neighbour slots per sphere ("auto": fitted to
    the settled bed, :func:`cobrax.dem.simulate.fit_capacity`); skin: null = max(0.1 r_sphere,
    2 · 3 m/s · rebuild_every · dt). body_slots: links each sphere evaluates contacts with in a
    robot step (its nearest, chosen at the step's start; 0: every link; at least the number
    of links: every link), body_skin: how close to touching (m) a link must be to need a slot
    (null: ``skin``); a sphere with more links that close than slots sets the ground's
    ``body_overflow`` flag, a step in which a sphere could have touched a link outside its slots
    ``body_skin_violation`` (:meth:`DEMGround.step`)."""

    size: list[float] = field(default_factory=lambda: [3.0, 2.0])
    center: list[float] = field(default_factory=lambda: [0.0, 0.0])
    depth: float = 0.15
    grains: GrainsSection = field(default_factory=GrainsSection)
    materials: dict = field(default_factory=dict)
    pairs: dict | None = None  # null: {wheel-terrain: {cor: 0.2, mu: 0.67}}
    bed: BedSection = field(default_factory=BedSection)
    walls: bool = True  # side walls around the bed (the floor is always there)
    dt: float = 5e-6
    rebuild_every: int = 40
    K: int | str = "auto"
    W: int = 12
    skin: float | None = None
    v_cap: float = 20.0
    v_err: float = 35.0
    body_slots: int = 4
    body_skin: float | None = None

    def validate(self, path):
        if isinstance(self.body_slots, bool) or self.body_slots < 0:
            raise ConfigError(f"{path}.body_slots: must be an integer >= 0, got {self.body_slots}")
        for n, v in (("size", self.size), ("center", self.center)):
            if len(v) != 2:
                raise ConfigError(f"{path}.{n}: expected [x, y], got {v}")
        if not min(self.size) > 0:
            raise ConfigError(f"{path}.size: must be > 0, got {self.size}")
        _positive(self, path, ("depth", "dt", "rebuild_every", "W", "skin", "v_cap", "v_err",
                               "body_skin"))  # fmt: skip
        if isinstance(self.K, str) and self.K != "auto":
            raise ConfigError(f"{path}.K: expected 'auto' or an integer > 0, got {self.K!r}")
        if isinstance(self.K, int) and self.K <= 0:
            raise ConfigError(f"{path}.K: must be > 0, got {self.K}")
        if self.v_err < self.v_cap:
            raise ConfigError(f"{path}.v_err: must be >= v_cap ({self.v_cap}), got {self.v_err}")
        for name, m in self.materials.items():
            if name not in MATERIAL_NAMES:
                raise ConfigError(
                    f"{path}.materials.{name}: unknown material (have {list(MATERIAL_NAMES)})"
                )
            if not isinstance(m, dict):
                raise ConfigError(f"{path}.materials.{name}: expected a mapping")
            for k, v in m.items():
                if k not in MATERIAL_KEYS:
                    raise ConfigError(f"{path}.materials.{name}.{k}: unknown key "
                                      f"(have {list(MATERIAL_KEYS)})")  # fmt: skip
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise ConfigError(f"{path}.materials.{name}.{k}: expected a number, got {v!r}")
        for pname, pv in (self.pairs or {}).items():
            if not isinstance(pv, dict):
                raise ConfigError(f"{path}.pairs.{pname}: expected a mapping")
            for k, v in pv.items():
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise ConfigError(f"{path}.pairs.{pname}.{k}: expected a number, got {v!r}")
        try:
            self.material_params()
        except ValueError as e:  # make_materials names the field from "materials." / "pairs."
            raise ConfigError(f"{path}.{e}") from None
        d_eq = _template(self).equivalent_diameter
        if self.depth < 2 * d_eq:
            raise ConfigError(f"{path}.depth: {self.depth} m holds no two grain layers "
                              f"(grain size {d_eq:.3g} m)")  # fmt: skip

    def merged_materials(self) -> dict:
        out = _default_materials()
        for name, m in self.materials.items():
            out[name].update(m)
        return out

    def merged_pairs(self) -> dict:
        return {"wheel-terrain": {"cor": 0.2, "mu": 0.67}} if self.pairs is None else self.pairs

    def material_params(self, dtype=jnp.float32):
        from cobrax.dem.materials import make_materials

        return make_materials(self.merged_materials(), self.merged_pairs(), dtype)


def _template(sec: DEMSection):
    return get_template(sec.grains.template, sec.grains.scale)


def parse_dem_config(
    d: dict | DEMSection | None, path: str = "terrain.dem", robot_dt: float | None = None
) -> DEMSection:
    """Validate a ``terrain.dem`` mapping (with ``robot_dt``, also its sub-cycling of the robot
    step, :func:`substeps`); errors (:class:`cobrax.config.ConfigError`) name the dotted field."""
    if not isinstance(d, DEMSection):
        if d is None:
            d = {}
        if not isinstance(d, dict):
            raise ConfigError(f"{path}: expected a mapping, got {type(d).__name__}")
        d = from_dict(DEMSection, d, path)
    if robot_dt is not None:
        substeps(d, robot_dt, path)
    return d


def substeps(sec: DEMSection, robot_dt: float, path: str = "terrain.dem") -> tuple[int, int]:
    """(n_sub, n_chunks): DEM sub-steps per robot step and neighbour rebuilds per robot step
    (n_sub / n_chunks ≤ ``rebuild_every`` sub-steps each)."""
    n_sub = int(round(robot_dt / sec.dt))
    if n_sub < 1 or abs(n_sub * sec.dt - robot_dt) > 1e-9 * robot_dt:
        raise ConfigError(f"{path}.dt: {sec.dt:g} s must divide the robot step sim.dt = "
                          f"{robot_dt:g} s")  # fmt: skip
    n_chunks = math.ceil(n_sub / sec.rebuild_every)
    if n_sub % n_chunks:
        raise ConfigError(
            f"{path}.rebuild_every: {sec.rebuild_every} does not split the {n_sub} sub-steps of a "
            f"robot step into equal chunks (use a divisor of {n_sub})"
        )
    return n_sub, n_chunks


# Starting neighbour capacity while settling a lattice with K: auto (grown on overflow as the
# bed compacts).
_K_SETTLE = 16


def bed_request(sec: DEMSection) -> dict:
    """What a settled bed depends on, as JSON values: a cached bed is reused only when its
    metadata hold every entry (:func:`cobrax.dem.bed.get_bed`)."""
    b, mat = sec.bed, sec.merged_materials()
    return {
        "template_name": sec.grains.template,
        "scale": sec.grains.scale,
        "density": sec.grains.density,
        "domain_lw": [sec.size[0], sec.size[1]],
        "fill_height": sec.depth,
        "spacing_factor": b.spacing_factor,
        "settle_time_req": b.settle_time,
        "settle_dt": b.settle_dt,
        "settle_v_tol": b.settle_v_tol,
        "settle_min_time": b.settle_min_time,
        "seed": b.seed,
        "terrain": mat["terrain"],
        "boundary": mat["boundary"],
        "settle_mu": b.settle_mu,  # a bed saved before the option existed reads as None
    }


def settling_materials(mat, settle_mu):
    """``mat`` with the grains' friction (grain–grain and grain–wall) replaced by ``settle_mu``
    for bed preparation: a pour with little friction packs denser (0: close to random close
    packing), and the run then uses the configured friction on that denser bed."""
    if settle_mu is None:
        return mat
    t, w = MATERIAL_NAMES.index("terrain"), MATERIAL_NAMES.index("boundary")
    mu = mat.mu.at[t, t].set(settle_mu).at[t, w].set(settle_mu).at[w, t].set(settle_mu)
    return mat._replace(mu=mu)


def load_or_prepare_bed(
    sec: DEMSection, progress: bool = False, path: str = "terrain.dem"
) -> tuple[bed_mod.Bed, bool]:
    """The settled flat bed of a ``terrain.dem`` section: from ``bed.cache`` if the cached bed's
    metadata match :func:`bed_request`, else poured (HCP lattice filled to ``depth`` in a box
    ``size`` × 2 ``depth``, settled under vertical gravity, docs/dem.md §1.2) and saved there
    (atomically). Returns (bed, loaded from the cache). A bed that did not settle within
    ``bed.settle_time`` warns, naming the field."""
    b = sec.bed
    tmpl = _template(sec)

    def make():
        return bed_mod.prepare_bed(
            tmpl,
            settling_materials(sec.material_params(), b.settle_mu),
            (sec.size[0], sec.size[1], 2.0 * sec.depth),
            sec.depth,
            sec.grains.density,
            b.settle_dt,
            b.settle_time,
            spacing=b.spacing_factor * sec.grains.scale,
            seed=b.seed,
            progress=progress,
            v_tol=b.settle_v_tol,
            min_time=b.settle_min_time,
            rebuild_every=int(b.settle_rebuild_every),
            skin=b.settle_skin,
            K=_K_SETTLE if sec.K == "auto" else int(sec.K),
            W=int(sec.W),
        )

    bed, cached = bed_mod.get_bed(b.cache, bed_request(sec), make)
    if bed.meta.get("settled") is False:
        warnings.warn(
            f"{path}.bed.settle_time: the bed did not settle within "
            f"{bed.meta.get('settle_time')} s (fastest clump "
            f"{bed.meta.get('final_max_speed', float('nan')):.3g} m/s, bed.settle_v_tol "
            f"{b.settle_v_tol} m/s); the run starts from a moving bed. Raise bed.settle_time "
            f"(and change bed.cache) to settle it further",
            stacklevel=2,
        )
    return bed, cached


def make_dem_ground(
    cfg: dict | DEMSection | None,
    n_links: int,
    robot_dt: float,
    gravity: float = 9.81,
    dtype=jnp.float32,
    path: str = "terrain.dem",
    progress: bool = False,
    bed=None,
    slope_deg: float = 0.0,
) -> tuple[DEMGround, DEMGroundParams]:
    """Build ``(DEMGround, DEMGroundParams)`` on the host: validate, load the settled bed from the
    cache or prepare it (``bed``: a :class:`cobrax.dem.bed.Bed` to use instead), place it with its
    centre at ``center``, size the sub-cycling and the neighbour capacity. ``slope_deg``: gravity
    on the grains tilted by this angle about y, (g sin θ, 0, −g cos θ), so that the flat bed is a
    slope descending along +x (docs/dem.md §3.1); 0: gravity −z."""
    sec = parse_dem_config(cfg, path)
    n_sub, n_chunks = substeps(sec, robot_dt, path)
    # sub-steps between neighbour rebuilds: a chunk of the robot step, or whole robot steps when
    # one robot step is shorter than rebuild_every (DEMGround.rebuild_steps)
    per_chunk = n_sub // n_chunks
    interval = per_chunk if n_chunks > 1 else max(1, sec.rebuild_every // n_sub) * n_sub
    tmpl = _template(sec)
    K0 = 16 if sec.K == "auto" else int(sec.K)
    if bed is None:
        bed, _ = load_or_prepare_bed(sec, progress, path)
    if bed.n_clumps == 0:
        raise ConfigError(f"{path}.depth: the bed holds no grains")
    L, Wd = sec.size
    off = np.array([sec.center[0] - 0.5 * L, sec.center[1] - 0.5 * Wd, 0.0])
    pos = np.asarray(bed.pos, np.float64) + off
    r_max = float(np.max(tmpl.radius))
    rot = np.asarray(quat_to_mat(np.asarray(bed.quat, np.float64)))
    xs = pos[:, None, :] + np.einsum("cij,sj->csi", rot, tmpl.local)
    z_top = float(np.max(xs[..., 2] + tmpl.radius[None, :]))
    skin = sec.skin if sec.skin is not None else max(0.1 * r_max, 2 * 3.0 * interval * sec.dt)
    grid = Grid.covering(off, off + np.array([L, Wd, z_top + 0.2]), 2.0 * r_max + skin)
    model = sim.DEMModel(bed.n_clumps, tmpl, grid, K=K0, W=sec.W, skin=skin,
                         rebuild_every=interval, n_planes=5 if sec.walls else 1)  # fmt: skip
    pts, nrm = sim.box_planes(L, Wd, sec.walls, dtype=dtype)
    planes = (np.asarray(pts) + off, np.asarray(nrm))
    mat = sec.material_params(dtype)
    th = np.deg2rad(slope_deg)  # as sim.tilted_gravity, in float64 before the cast to dtype
    g_vec = [0.0, 0.0, -gravity] if slope_deg == 0 else [gravity * np.sin(th), 0.0,
                                                          -gravity * np.cos(th)]  # fmt: skip
    params = sim.make_params(tmpl, mat, sec.grains.density, sec.dt, g_vec, planes,
                             sec.v_cap, sec.v_err, dtype)  # fmt: skip
    if sec.K == "auto":
        s0 = sim.init_state(model, pos, bed.quat, dtype=dtype)
        model, _ = sim.fit_capacity(model, params, s0)
    surface = SurfaceParams(
        normal=jnp.asarray([0.0, 0.0, 1.0], dtype),
        z0=jnp.asarray(z_top, dtype),
        hmap=jnp.zeros((2, 2), dtype),
        origin=jnp.zeros((2,), dtype),
        spacing=jnp.asarray(1.0, dtype),
    )
    gp = DEMGroundParams(params, jnp.asarray(pos, dtype), jnp.asarray(bed.quat, dtype), surface)
    body_skin = float(skin if sec.body_skin is None else sec.body_skin)
    return DEMGround(model, int(n_links), n_sub, n_chunks, slots=int(sec.body_slots),
                     body_skin=body_skin), gp  # fmt: skip

"""Rigid tumbling: COBRA's closed ring (or the seed's equivalent wheel) rolling down a slope, on
any ground model of the common interface (rigid, compliant, SCM, the DEM bed). docs/model.md §6,
seed finding R6.

The body is a rigid ring of N capsules whose centre lines form a regular N-gon in the body's x–z
plane (axle = body y):

* ``ring``: the robot with head latched to tail: N = robot links (12), link length L = 1.7/12,
  capsule radius 0.04 m, mass 6 kg; centre-line circumradius L / (2 sin(π/N)).
* ``wheel``: the seed's equivalent rigid wheel (r = 0.20 m, width 0.12 m, m = 6 kg,
  I_yy = 0.75 m r²) as a fine ring (default N = 36 capsules of radius 0.015 m) whose outer
  envelope has the wheel's perimeter 2πr, so a no-slip roll covers exactly ω r t.

Motion (docs/model.md §6): rotation about the axle either prescribed (θ̇ = ω) or free (I_yy θ̇̇ = τ_y);
the other two rotations are locked; translation is free (down-slope and normal) and the lateral
(axle-direction) translation is free for the ring (so lateral drift shows) or locked (wheel).
The integrator is semi-implicit Euler with the ground forces from the state at t_n, as the robot
rollout does.

Frame (``frame``): ``incline`` inclines the ground by ``slope_deg`` (descending along +x) under
gravity −z; ``tilted_gravity`` keeps the ground flat (z up, down-slope +x) and tilts gravity to
g (sin θ, 0, −cos θ), the DEM bed's frame (a flat settled bed, docs/dem.md §3.1). The two are
one rotation about y apart (by −θ; the ring's angle differs by −θ), so on a plane they give the
same motion and forces in slope axes (tests/test_tumbling_dem.py). ``auto``: ``tilted_gravity``
on the DEM bed, ``incline`` otherwise; SCM runs in the incline frame only.

Runs (:func:`run_tumble`): rigid, compliant and SCM grounds run as one compiled rollout
(:func:`run_rigid_tumble`); the DEM bed runs frame by frame (one compiled frame of ``log_every``
steps), with an optional drop phase (``motion.drop_time``: spin held at 0 while the ring settles
onto the bed and the bed takes the tilted load), a checkpoint written atomically every
``sim.checkpoint_every`` s, and a wall-clock budget (``max_wall_s``) after which it stops with a
checkpoint that the next call resumes from. Both write the same outputs and summary.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cobrax import io
from cobrax.config import ConfigError, OutputSection, TerrainSection, from_dict
from cobrax.contact.base import Kinematics, LinkShape


@dataclass
class BodySection:
    kind: str = "wheel"  # wheel | ring
    radius: float = 0.20  # wheel radius (m)
    width: float = 0.12
    mass: float = 6.0
    n_links: int = 36  # wheel: capsules in the ring; ring: robot links (12)
    link_radius: float = 0.015  # capsule radius (wheel); ring: robot capsule radius
    length: float = 1.7  # ring: total robot length

    def validate(self, path):
        if self.kind not in ("wheel", "ring"):
            raise ConfigError(f"{path}.kind: expected wheel or ring, got {self.kind!r}")
        for n in ("radius", "width", "mass", "link_radius", "length"):
            if not getattr(self, n) > 0:
                raise ConfigError(f"{path}.{n}: must be > 0, got {getattr(self, n)}")
        if self.n_links < 3:
            raise ConfigError(f"{path}.n_links: must be >= 3, got {self.n_links}")
        side = self.geometry()[1]
        if side / 2 < self.link_radius:
            raise ConfigError(
                f"{path}.link_radius: {self.link_radius} exceeds half the ring "
                f"side {side / 2:.4f}; use fewer links or a smaller radius"
            )

    def geometry(self):
        """(centre-line circumradius R_c, side length, I_yy)."""
        n = self.n_links
        if self.kind == "ring":
            side = self.length / n
            rc = side / (2 * np.sin(np.pi / n))
            return rc, side, self.mass * rc**2
        # envelope perimeter N·side + 2π r_c = 2π r with side = 2 R_c sin(π/N)
        rc = np.pi * (self.radius - self.link_radius) / (n * np.sin(np.pi / n))
        return rc, 2 * rc * np.sin(np.pi / n), 0.75 * self.mass * self.radius**2

    def rolling_radius(self):
        rc, side, _ = self.geometry()
        return (self.n_links * side + 2 * np.pi * self.link_radius) / (2 * np.pi)


@dataclass
class MotionSection:
    omega: float = float(np.pi / 4)  # rad/s about the axle
    prescribed: bool = True
    lock_lateral: bool = True
    x0: float = 0.0  # initial down-slope position (m)
    drop_time: float = 0.0  # s before the drive with the spin held at 0 (not in the summary)
    drop_height: float = 0.0  # m, gap between the body and the ground at release

    def validate(self, path):
        for n in ("drop_time", "drop_height"):
            if not getattr(self, n) >= 0:
                raise ConfigError(f"{path}.{n}: must be >= 0, got {getattr(self, n)}")


@dataclass
class TumbleSimSection:
    duration: float = 14.0
    dt: float = 1e-3
    log_rate: float = 100.0
    gravity: float = 9.81
    checkpoint_every: float = 1.0  # s of simulated time between checkpoints (DEM runs)

    def validate(self, path):
        for n in ("duration", "dt", "log_rate", "checkpoint_every"):
            if not getattr(self, n) > 0:
                raise ConfigError(f"{path}.{n}: must be > 0, got {getattr(self, n)}")
        r = 1 / (self.dt * self.log_rate)
        if abs(r - round(r)) > 1e-6:
            raise ConfigError(f"{path}.log_rate: must divide 1/dt = {1 / self.dt:g} Hz")


@dataclass
class TumbleConfig:
    name: str = "tumble_rigid"
    model: str = "body"  # the body stepper: a rigid ring or wheel on any terrain.model
    slope_deg: float = 24.0
    frame: str = "auto"  # auto | incline | tilted_gravity
    body: BodySection = field(default_factory=BodySection)
    motion: MotionSection = field(default_factory=MotionSection)
    terrain: TerrainSection = field(default_factory=TerrainSection)
    sim: TumbleSimSection = field(default_factory=TumbleSimSection)
    output: OutputSection = field(default_factory=lambda: OutputSection(dir="runs/tumble"))

    def validate(self, path):
        if self.model != "body":
            raise ConfigError(
                f"model: expected body (a ring or wheel on terrain.model), got {self.model!r}; "
                f"the wheel on the DEM bed is body.kind: wheel with terrain.model: dem "
                f"(configs/tumble_dem.yaml)"
            )
        if not 0 <= self.slope_deg < 80:
            raise ConfigError(f"slope_deg: must be within [0, 80), got {self.slope_deg}")
        if self.frame not in ("auto", "incline", "tilted_gravity"):
            raise ConfigError(
                f"frame: expected auto, incline or tilted_gravity, got {self.frame!r}"
            )
        if self.terrain.model == "dem" and self.frame == "incline":
            raise ConfigError("frame: the DEM bed is flat; use tilted_gravity (or auto)")
        if self.terrain.model == "scm" and self.frame == "tilted_gravity":
            raise ConfigError("frame: SCM runs on the inclined soil; use incline (or auto)")
        if self.terrain.model == "dem":
            from cobrax.dem.ground import substeps

            substeps(self.terrain.dem, self.sim.dt, "terrain.dem")

    def resolved_frame(self) -> str:
        if self.frame != "auto":
            return self.frame
        return "tilted_gravity" if self.terrain.model == "dem" else "incline"


CONTACT_SHARE = 3.0


class TumbleState(NamedTuple):
    p: jax.Array  # (3,) ring centre
    v: jax.Array  # (3,)
    theta: jax.Array  # () rotation about the axle
    omega: jax.Array  # ()
    ground: object


@dataclass(frozen=True)
class Tumbler:
    ground: object
    n: int
    rc: float
    half_length: float
    link_radius: float
    mass: float
    inertia: float
    prescribed: bool
    lock_lateral: bool
    dt: float
    log_every: int
    n_log: int
    gravity: float
    g_vec: tuple | None = None  # (3,) gravity; None: (0, 0, −gravity)
    gravity_from_ground: bool = False  # DEM bed: the grains' gravity (params.dem.gravity)

    def kinematics(self, st: TumbleState) -> Kinematics:
        phi = 2 * jnp.pi * jnp.arange(self.n) / self.n + st.theta
        c, s = jnp.cos(phi), jnp.sin(phi)
        zero = jnp.zeros_like(c)
        # rotation about +y by θ maps body (cos φ0, 0, sin φ0) to angle φ0 − θ in x–z; we use
        # the parametrisation x = cos(φ), z = −sin(φ) so that θ̇ > 0 rolls toward +x
        # capsules are the polygon's sides: centred at the inradius R_c cos(π/N)
        center = st.p + self.rc * np.cos(np.pi / self.n) * jnp.stack([c, zero, -s], -1)
        axis = jnp.stack([-s, zero, -c], -1)  # tangent d/dφ
        e2 = jnp.broadcast_to(jnp.array([0.0, 1.0, 0.0], center.dtype), center.shape)
        e1 = jnp.cross(e2, axis)
        rot = jnp.stack([e1, e2, axis], -1)
        w = jnp.array([0.0, 1.0, 0.0], center.dtype) * st.omega
        vel = st.v + jnp.cross(jnp.broadcast_to(w, center.shape), center - st.p)
        return Kinematics(
            center=center, rot=rot, com=center, vel=vel, omega=jnp.broadcast_to(w, center.shape)
        )

    def shape(self, dtype):
        """Capsules of the ring. ``mass`` is what the point-contact laws use for their
        per-contact effective mass (their linearly implicit dissipation): for one rigid body with
        locked rotations every contact sees the whole body's mass in translation, shared among
        the links touching at once, so each link gets M / CONTACT_SHARE (about three links touch
        an incline at once). The per-link inertial mass M/N would make the friction's implicit
        correction ~10x too strong and the wheel slide."""
        return LinkShape(
            radius=jnp.full((self.n,), self.link_radius, dtype),
            half_length=jnp.full((self.n,), self.half_length, dtype),
            mass=jnp.full((self.n,), self.mass / CONTACT_SHARE, dtype),
        )

    def step(self, params, st: TumbleState):
        kin = self.kinematics(st)
        out, g = self.ground.step(params, st.ground, kin, self.shape(st.p.dtype), self.dt)
        F = jnp.sum(out.wrench[:, :3], 0)
        tau = jnp.sum(out.wrench[:, 3:] + jnp.cross(kin.com - st.p, out.wrench[:, :3]), 0)
        if self.gravity_from_ground:  # one gravity for the body and the grains, traced
            grav = params.dem.gravity.astype(F.dtype)
        else:
            grav = jnp.array((0.0, 0.0, -self.gravity) if self.g_vec is None else self.g_vec,
                             F.dtype)  # fmt: skip
        acc = F / self.mass + grav
        if self.lock_lateral:
            acc = acc.at[1].set(0.0)
        v = st.v + self.dt * acc
        omega = st.omega if self.prescribed else st.omega + self.dt * tau[1] / self.inertia
        new = TumbleState(
            p=st.p + self.dt * v, v=v, theta=st.theta + self.dt * omega, omega=omega, ground=g
        )
        return new, (out, F, tau)

    def rollout(self, params, st: TumbleState):
        def inner(s, _):
            s, (out, F, tau) = self.step(params, s)
            return s, None

        def outer(s, _):
            s1, (out, F, tau) = self.step(params, s)
            s1, _ = jax.lax.scan(inner, s1, None, length=self.log_every - 1)
            rec = dict(
                p=s.p,
                v=s.v,
                theta=s.theta,
                omega=s.omega,
                force=F,
                torque=tau,
                in_contact=out.in_contact,
                penetration=jnp.max(out.penetration),
            )
            return s1, rec

        return jax.lax.scan(outer, st, None, length=self.n_log)

    def frame(self, params, st: TumbleState):
        """One log interval of ``log_every`` steps: (state after it, record). The record has the
        state at the interval's start and the ground's force and torque on the body averaged
        over its steps, ``in_contact`` (n,) whether each link touched in any step and the
        largest penetration."""

        def body(c, _):
            s, f, t, touch, pen = c
            s, (out, F, tau) = self.step(params, s)
            return (s, f + F, t + tau, jnp.maximum(touch, out.in_contact),
                    jnp.maximum(pen, jnp.max(out.penetration))), None  # fmt: skip

        z = jnp.zeros(3, st.p.dtype)
        c0 = (st, z, z, jnp.zeros(self.n, st.p.dtype), jnp.zeros((), st.p.dtype))
        (s1, f, t, touch, pen), _ = jax.lax.scan(body, c0, None, length=self.log_every)
        rec = dict(p=st.p, v=st.v, theta=st.theta, omega=st.omega, force=f / self.log_every,
                   torque=t / self.log_every, in_contact=touch, penetration=pen)  # fmt: skip
        return s1, rec


#: :meth:`Tumbler.frame` compiled; ``jax.jit`` caches it by the tumbler's value
frame_jit = jax.jit(Tumbler.frame, static_argnums=0)


def make_tumbler(cfg: TumbleConfig, dtype=jnp.float32, bed=None, progress=False):
    """(Tumbler, ground params, initial state, frame) for a validated config. ``frame``: the
    slope's unit vectors ``down`` and ``normal`` in world axes, ``p0`` the start, ``kind``
    (incline | tilted_gravity) and, on the DEM bed, ``bed_x`` (x range of the bed) and
    ``bed_y``. ``bed``: a settled :class:`cobrax.dem.bed.Bed` to use instead of the cache."""
    from cobrax.simulate import make_ground

    b = cfg.body
    rc, side, inertia = b.geometry()
    link_r = b.link_radius
    n = b.n_links
    kind = cfg.resolved_frame()
    a = np.deg2rad(cfg.slope_deg)
    g = cfg.sim.gravity
    extra = {}
    tcfg = dataclasses.replace(cfg.terrain)
    s = tcfg.surface
    if kind == "incline":
        tcfg.surface = dataclasses.replace(
            s, kind="incline", incline_deg=cfg.slope_deg, incline_dir_deg=0.0
        )
        ground, gparams = make_ground(tcfg, n, 3, dtype, extent=side / 2)
        g_vec = None
        n_hat = np.array([np.sin(a), 0.0, np.cos(a)])
        down = np.array([np.cos(a), 0.0, -np.sin(a)])
        theta0 = np.pi / 2 + a
    else:
        if tcfg.model == "dem":
            from cobrax.dem.ground import make_dem_ground

            ground, gparams = make_dem_ground(
                tcfg.dem, n, cfg.sim.dt, g, dtype, progress=progress, bed=bed,
                slope_deg=cfg.slope_deg,
            )  # fmt: skip
        else:
            tcfg.surface = dataclasses.replace(s, kind="flat")
            ground, gparams = make_ground(tcfg, n, 3, dtype, extent=side / 2)
        g_vec = (float(g * np.sin(a)), 0.0, float(-g * np.cos(a)))
        n_hat = np.array([0.0, 0.0, 1.0])
        down = np.array([1.0, 0.0, 0.0])
        theta0 = np.pi / 2
    log_every = int(round(1 / (cfg.sim.dt * cfg.sim.log_rate)))
    n_log = max(1, int(round(cfg.sim.duration / (cfg.sim.dt * log_every))))
    tum = Tumbler(
        ground=ground,
        n=n,
        rc=float(rc),
        half_length=float(side / 2 - link_r),
        link_radius=float(link_r),
        mass=b.mass,
        inertia=float(inertia),
        prescribed=cfg.motion.prescribed,
        lock_lateral=cfg.motion.lock_lateral,
        dt=cfg.sim.dt,
        log_every=log_every,
        n_log=n_log,
        gravity=cfg.sim.gravity,
        g_vec=g_vec,
        gravity_from_ground=tcfg.model == "dem",
    )
    # resting on the ground: link 0 lies flat on it (its centre direction is −n̂), the ring
    # centre at R_c cos(π/N) + r_c along the normal
    rest = rc * np.cos(np.pi / n) + link_r
    if kind == "incline":
        p0 = cfg.motion.x0 * down + (rest + cfg.motion.drop_height) * n_hat
    elif tcfg.model == "dem":
        extra = _dem_placement(cfg, tum, gparams, theta0)
        p0 = np.array([cfg.motion.x0, 0.0, extra.pop("z_clear") + cfg.motion.drop_height])
    else:
        p0 = np.array([cfg.motion.x0, 0.0, s.z0 + rest + cfg.motion.drop_height])
    st = TumbleState(
        p=jnp.asarray(p0, dtype),
        v=jnp.zeros(3, dtype),
        theta=jnp.asarray(theta0, dtype),
        omega=jnp.asarray(cfg.motion.omega if cfg.motion.prescribed else 0.0, dtype),
        ground=ground.init(gparams),
    )
    return tum, gparams, st, dict(down=down, normal=n_hat, p0=p0, kind=kind, **extra)


def outer_radius(tum: Tumbler) -> float:
    """The body's largest distance from its centre: a polygon vertex plus the capsule radius."""
    return float(np.hypot(tum.rc * np.cos(np.pi / tum.n), tum.half_length) + tum.link_radius)


def _dem_placement(cfg: TumbleConfig, tum: Tumbler, gp, theta0) -> dict:
    """Check that the body starts over the DEM bed and find its lowest clear height: the ring
    centre height at which no capsule touches any grain sphere (the capsules sampled at 65
    points along their segments), at x = motion.x0, y = 0, angle theta0."""
    sec = cfg.terrain.dem
    cx, cy = sec.center
    L, W = sec.size
    R = outer_radius(tum)
    if not (cx - L / 2 + R <= cfg.motion.x0 <= cx + L / 2 - R):
        raise ConfigError(
            f"motion.x0: the body (outer radius {R:.3f} m) at x0 = {cfg.motion.x0} m does not "
            f"lie over the bed x in [{cx - L / 2:g}, {cx + L / 2:g}] m (terrain.dem.center, size)"
        )
    if not abs(cy) + tum.link_radius < W / 2:
        raise ConfigError(
            f"terrain.dem.center: the bed y in [{cy - W / 2:g}, {cy + W / 2:g}] m does not hold "
            f"the body at y = 0"
        )
    from cobrax.dem.clumps import quat_to_mat

    dem = gp.dem
    pos = np.asarray(gp.pos0, np.float64)
    rot = np.asarray(quat_to_mat(np.asarray(gp.quat0, np.float64)))
    local, rad = np.asarray(dem.local, np.float64), np.asarray(dem.radius, np.float64)
    xs = (pos[:, None, :] + np.einsum("cij,sj->csi", rot, local)).reshape(-1, 3)
    r = np.broadcast_to(rad, (len(pos), len(rad))).reshape(-1)
    near = (np.abs(xs[:, 0] - cfg.motion.x0) < R + r) & (np.abs(xs[:, 1]) < tum.link_radius + r)
    z_top = float(np.max(xs[:, 2] + r))
    rest = tum.rc * np.cos(np.pi / tum.n) + tum.link_radius
    z = rest  # on the floor (z = 0) where no grain lies under the body
    if np.any(near):
        phi = 2 * np.pi * np.arange(tum.n) / tum.n + theta0
        c = tum.rc * np.cos(np.pi / tum.n) * np.stack([np.cos(phi), -np.sin(phi)], -1)
        ax = np.stack([-np.sin(phi), -np.cos(phi)], -1)
        t = np.linspace(-tum.half_length, tum.half_length, 65)
        q = (c[:, None, :] + t[None, :, None] * ax[:, None, :]).reshape(-1, 2)  # (x, z) offsets
        x, rr = xs[near], r[near]
        dx = x[:, None, 0] - cfg.motion.x0 - q[None, :, 0]
        d2 = (rr + tum.link_radius)[:, None] ** 2 - dx**2 - x[:, None, 1] ** 2
        hit = x[:, None, 2] - q[None, :, 1] + np.sqrt(np.maximum(d2, 0.0))
        hit = np.where(d2 > 0, hit, -np.inf)
        z = max(z, float(np.max(hit)))
    return dict(z_clear=z, bed_x=(cx - L / 2, cx + L / 2), bed_y=(cy - W / 2, cy + W / 2),
                bed_top=z_top)  # fmt: skip


def run_rigid_tumble(raw: dict, out_dir: str, duration=None, progress=True) -> dict:
    """Validate, run and write the rigid-incline tumbling case; returns the summary.
    ``progress``: a line per phase (compiling, simulating) on stderr."""
    if duration is not None:
        raw = dict(raw)
        raw["sim"] = dict(raw.get("sim") or {}, duration=float(duration))
    cfg = from_dict(TumbleConfig, raw, "")
    from cobrax.console import compile_jit, quiet, say

    say = say if progress else quiet
    tum, params, st, frame = make_tumbler(cfg)
    t0 = time.perf_counter()
    roll = compile_jit(tum.rollout, params, st, progress=say)
    say(f"simulating {tum.n_log * tum.log_every * tum.dt:g} s of tumbling...")
    final, rec = roll(params, st)
    rec = jax.tree.map(np.asarray, rec)
    wall = time.perf_counter() - t0
    say(f"simulated in {wall:.1f} s (with the compile)")
    summary = summarize_tumble(cfg, tum, rec, frame)
    summary.update(wall_time_s=wall)
    write_tumble_outputs(out_dir, cfg, tum, rec, frame, summary)
    return summary


def run_tumble(raw: dict, out_dir: str, duration=None, progress=True, *, max_wall_s=None,
               stop_after=None, resume=True, bed=None) -> dict:  # fmt: skip
    """Validate and run a tumbling config on any ground; returns the summary (also written to
    ``out_dir/summary.json``, last). Rigid, compliant and SCM: :func:`run_rigid_tumble`. The DEM
    bed: frame by frame from ``out_dir/checkpoint.npz`` when it was written by the same config
    (``resume``; its duration may differ), checkpointing every ``sim.checkpoint_every`` s;
    ``max_wall_s``: stop after the first frame that ends this many seconds after the call
    started (bed preparation included) and ``stop_after``: after this many frames of this call,
    both with a checkpoint and ``complete`` False in the summary; ``bed``: a settled
    :class:`cobrax.dem.bed.Bed` instead of the bed cache."""
    if duration is not None:
        if not duration > 0:
            raise ConfigError(f"--duration: must be > 0, got {duration}")
        raw = dict(raw)
        raw["sim"] = dict(raw.get("sim") or {}, duration=float(duration))
    cfg = from_dict(TumbleConfig, raw, "")
    if max_wall_s is not None and not max_wall_s > 0:
        raise ConfigError(f"--max-wall: must be > 0, got {max_wall_s}")
    if cfg.terrain.model != "dem":
        if max_wall_s is not None or stop_after is not None:
            raise ConfigError("--max-wall: only for a run on the DEM bed (terrain.model: dem)")
        return run_rigid_tumble(raw, out_dir, progress=progress)
    return _run_frames(cfg, out_dir, progress, max_wall_s, stop_after, resume, bed)


def _config_hash(cfg: TumbleConfig, gparams, state) -> str:
    """The checkpoint key: the config (less sim.duration and output), the settled bed and the
    state's layout (shapes and dtypes of its leaves)."""
    d = dataclasses.asdict(cfg)
    d.pop("output")
    d["sim"].pop("duration")
    layout = [(tuple(x.shape), str(x.dtype)) for x in jax.tree.leaves(state)]
    h = hashlib.sha1(json.dumps([d, layout], sort_keys=True, default=str).encode())
    h.update(np.asarray(gparams.pos0).tobytes())
    h.update(np.asarray(gparams.quat0).tobytes())
    return h.hexdigest()[:16]


def _run_frames(cfg, out_dir, progress, max_wall_s, stop_after, resume, bed):
    from cobrax.console import quiet, say
    from cobrax.dem.ground import _template

    say = say if progress else quiet
    t_wall = time.time()
    tum, params, st, frame = make_tumbler(cfg, bed=bed, progress=progress)
    os.makedirs(out_dir, exist_ok=True)
    dtype = st.p.dtype
    fdt = tum.log_every * tum.dt
    n_drop = int(round(cfg.motion.drop_time / fdt))
    total = n_drop + tum.n_log
    ckpt_every = max(1, int(round(cfg.sim.checkpoint_every / fdt)))
    drop_tum = dataclasses.replace(tum, prescribed=True)
    omega_drive = cfg.motion.omega if cfg.motion.prescribed else 0.0
    if n_drop:
        st = st._replace(omega=jnp.zeros((), dtype))
    # the run ends where the body would reach the bed's end wall or side (grains pile there)
    margin = 2 * _template(cfg.terrain.dem).equivalent_diameter
    x_end = frame["bed_x"][1] - outer_radius(tum) - margin
    y_side = 0.5 * (frame["bed_y"][1] - frame["bed_y"][0]) - tum.link_radius
    y_mid = 0.5 * (frame["bed_y"][0] + frame["bed_y"][1])
    key = _config_hash(cfg, params, st)
    ckpt = os.path.join(out_dir, "checkpoint.npz")
    treedef = jax.tree.structure(st)
    rows: list[dict] = []
    start, ended, wall_before = 0, None, 0.0
    if resume and os.path.exists(ckpt):
        with np.load(ckpt, allow_pickle=False) as z:
            if str(z["cfg_hash"]) == key:
                leaves = [jnp.asarray(z[f"s{i}"]) for i in range(treedef.num_leaves)]
                st = jax.tree.unflatten(treedef, leaves)
                names = [str(k) for k in z["rec_keys"]]
                n = int(z["frame"])
                rows = [{k: z[f"rec_{k}"][i] for k in names} for i in range(n)]
                start, ended, wall_before = n, str(z["ended"]) or None, float(z["wall_s"])
                say(f"resuming from frame {n} of {total} ({ckpt})")
            else:
                say(f"{ckpt} was written by another config or bed: starting afresh")
    if ended == "duration" and start < total:  # a longer duration continues a finished run
        ended = None
    if ended is not None:
        total = start
    stop_at = total if stop_after is None else min(total, start + int(stop_after))
    say(f"simulating {total * fdt:g} s on the DEM bed, {total} frames of {fdt:g} s "
        f"(the first one compiles)...")  # fmt: skip
    fr = start
    t_report = time.time()
    while fr < stop_at:
        if fr == n_drop and n_drop > 0:
            st = st._replace(omega=jnp.asarray(omega_drive, dtype))
        st, rec = frame_jit(drop_tum if fr < n_drop else tum, params, st)
        rows.append(jax.device_get(rec))
        fr += 1
        pe = np.asarray(st.p)
        if not np.all(np.isfinite(pe)):
            ended, total = "diverged", fr
        elif pe[0] > x_end or abs(pe[1] - y_mid) > y_side:
            ended, total = "edge_of_bed", fr
        elif fr == total:
            ended = "duration"
        if max_wall_s is not None and time.time() - t_wall > max_wall_s:
            stop_at = fr
        stop_at = min(stop_at, total)
        if fr % ckpt_every == 0 or fr == stop_at:
            _write_checkpoint(ckpt, key, fr, ended, wall_before + time.time() - t_wall, rows, st)
        if progress and (time.time() - t_report > 30 or fr == stop_at):
            t_report = time.time()
            say(f"frame {fr}/{total} ({time.time() - t_wall:.0f} s)")
    wall = time.time() - t_wall
    rec = {k: np.stack([r[k] for r in rows]) for k in rows[0]} if rows else {}
    t = (np.arange(len(rows)) - n_drop) * fdt
    drive = {k: v[n_drop:] for k, v in rec.items()}
    summary = {"name": cfg.name, "terrain": "dem", "body": cfg.body.kind}
    if len(rows) > n_drop:
        summary = summarize_tumble(cfg, tum, drive, frame)
    diag = tum.ground.diagnostics(st.ground)
    summary.update(
        diverged=bool(summary.get("diverged", False) or ended == "diverged" or any(diag.values())),
        complete=fr >= total,
        ended=ended,
        frames=fr,
        frames_this_call=fr - start,
        resumed_from_frame=start,
        drop_time=n_drop * fdt,
        wall_time_s=wall,
        wall_time_total_s=wall_before + wall,
        dem=dict(
            n_clumps=int(tum.ground.dem.n_clumps),
            n_sub=int(tum.ground.n_sub),
            bed_top=frame["bed_top"],
            start_height=float(frame["p0"][2]),
            flags=diag,
        ),
        jax_backend=jax.default_backend(),
    )
    if rows:
        write_tumble_outputs(
            out_dir, cfg, tum, rec, frame, summary, t=t, i0=min(n_drop, len(rows) - 1)
        )
    else:
        io.write_json(os.path.join(out_dir, "summary.json"), summary)
    return summary


def _write_checkpoint(path, key, frame, ended, wall_s, rows, state):
    """Atomic (:func:`cobrax.io.write_npz`: temp file, then os.replace)."""
    names = list(rows[0])
    io.write_npz(
        path,
        cfg_hash=np.asarray(key),
        frame=np.asarray(frame),
        ended=np.asarray(ended or ""),
        wall_s=np.asarray(wall_s),
        rec_keys=np.asarray(names),
        **{f"rec_{k}": np.stack([r[k] for r in rows]) for k in names},
        **{f"s{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(state))},
    )


def summarize_tumble(cfg, tum, rec, frame):
    """The summary of one drive: ``rec`` the log from the drive's start (state at each log
    time; ground force per interval)."""
    t = np.arange(len(rec["p"])) * tum.log_every * tum.dt
    p = rec["p"]
    down, nrm = frame["down"], frame["normal"]
    dist = (p - p[0]) @ down
    F = rec["force"]
    fn = F @ nrm
    ft = F @ down
    r = cfg.body.rolling_radius()
    T = t[-1] + tum.log_every * tum.dt
    expected = cfg.motion.omega * r * T if cfg.motion.prescribed else None
    h = (p - p[0]) @ nrm
    return {
        "name": cfg.name,
        "terrain": cfg.terrain.model,
        "body": cfg.body.kind,
        "duration": float(T),
        "descent_distance": float(dist[-1] + (rec["v"][-1] @ down) * tum.log_every * tum.dt),
        "no_slip_distance": expected,
        "lateral_drift": float(p[-1, 1] - p[0, 1]),
        "mean_speed": float(dist[-1] / t[-1]) if t[-1] > 0 else 0.0,
        "mean_normal_force": float(np.mean(fn[len(fn) // 10 :])),
        "peak_normal_force": float(np.max(fn)),
        "mean_tangential_force": float(np.mean(ft[len(ft) // 10 :])),
        "com_height_range": float(np.ptp(h[len(h) // 10 :])),
        "support_lost_fraction": float(np.mean(np.sum(rec["in_contact"], 1) == 0)),
        "max_penetration": float(np.max(rec["penetration"])),
        "diverged": bool(not np.all(np.isfinite(p))),
    }


def write_tumble_outputs(out_dir, cfg, tum, rec, frame, summary, t=None, i0=0):
    """tumble.csv/.npz, tumble.png (output.plot) and summary.json (last). ``t``: the log times
    (default from 0); ``i0``: the record the distance is measured from (the drive's start)."""
    os.makedirs(out_dir, exist_ok=True)
    if t is None:
        t = np.arange(len(rec["p"])) * tum.log_every * tum.dt
    p, v, F = rec["p"], rec["v"], rec["force"]
    down, nrm = frame["down"], frame["normal"]
    rows = np.column_stack(
        [t, p, v, rec["theta"], rec["omega"], F @ nrm, F @ down, (p - p[i0]) @ down]
    )
    io.write_csv(
        os.path.join(out_dir, "tumble.csv"),
        [
            "t",
            "x",
            "y",
            "z",
            "vx",
            "vy",
            "vz",
            "theta",
            "omega",
            "f_normal",
            "f_tangential",
            "distance",
        ],
        rows,
    )
    io.write_npz(os.path.join(out_dir, "tumble.npz"), t=t, **rec)
    if cfg.output.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 3, figsize=(14, 4))
        ax[0].plot(t, (p - p[i0]) @ down, label="simulated")
        if summary["no_slip_distance"]:
            ax[0].plot(
                t,
                cfg.motion.omega * cfg.body.rolling_radius() * np.maximum(t, 0.0),
                "k--",
                lw=0.8,
                label="ω r t",
            )
        ax[0].set_xlabel("t (s)")
        ax[0].set_ylabel("down-slope distance (m)")
        ax[0].legend()
        ax[1].plot(t, F @ nrm, label="normal")
        ax[1].plot(t, F @ down, label="tangential (down-slope)")
        ax[1].set_xlabel("t (s)")
        ax[1].set_ylabel("ground force (N)")
        ax[1].legend()
        ax[2].plot(p[:, 0], p[:, 1])
        ax[2].set_xlabel("x (m)")
        ax[2].set_ylabel("lateral y (m)")
        ax[2].set_title("trajectory")
        if summary.get("descent_distance") is not None:
            fig.suptitle(
                f"{cfg.name}: {summary['descent_distance']:.3f} m in {summary['duration']:.1f} s"
            )
        fig.tight_layout()
        io.save_figure(fig, os.path.join(out_dir, "tumble.png"))
        plt.close(fig)
    io.write_json(os.path.join(out_dir, "summary.json"), summary)

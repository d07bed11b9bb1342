"""Rigid tumbling: COBRA's closed ring (or the seed's equivalent wheel) rolling down an incline,
on any ground model of the common interface (rigid, compliant, SCM). docs/model.md §6, seed finding
R6.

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
rollout does. The incline descends along +x; gravity is world −z.
"""

from __future__ import annotations

import dataclasses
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

    def validate(self, path):
        pass


@dataclass
class TumbleSimSection:
    duration: float = 14.0
    dt: float = 1e-3
    log_rate: float = 100.0
    gravity: float = 9.81

    def validate(self, path):
        for n in ("duration", "dt", "log_rate"):
            if not getattr(self, n) > 0:
                raise ConfigError(f"{path}.{n}: must be > 0, got {getattr(self, n)}")
        r = 1 / (self.dt * self.log_rate)
        if abs(r - round(r)) > 1e-6:
            raise ConfigError(f"{path}.log_rate: must divide 1/dt = {1 / self.dt:g} Hz")


@dataclass
class TumbleConfig:
    name: str = "tumble_rigid"
    model: str = "rigid_incline"
    slope_deg: float = 24.0
    body: BodySection = field(default_factory=BodySection)
    motion: MotionSection = field(default_factory=MotionSection)
    terrain: TerrainSection = field(default_factory=TerrainSection)
    sim: TumbleSimSection = field(default_factory=TumbleSimSection)
    output: OutputSection = field(default_factory=lambda: OutputSection(dir="runs/tumble"))

    def validate(self, path):
        if self.model != "rigid_incline":
            raise ConfigError(
                f"model: expected rigid_incline (or dem for the DEM driver), got {self.model!r}"
            )
        if not 0 <= self.slope_deg < 80:
            raise ConfigError(f"slope_deg: must be within [0, 80), got {self.slope_deg}")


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
        acc = F / self.mass + jnp.array([0.0, 0.0, -self.gravity], F.dtype)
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


def make_tumbler(cfg: TumbleConfig, dtype=jnp.float32):
    from cobrax.simulate import make_ground

    b = cfg.body
    rc, side, inertia = b.geometry()
    link_r = b.link_radius
    n = b.n_links

    tcfg = dataclasses.replace(cfg.terrain)
    s = tcfg.surface
    tcfg.surface = dataclasses.replace(
        s, kind="incline", incline_deg=cfg.slope_deg, incline_dir_deg=0.0
    )
    ground, gparams = make_ground(tcfg, n, 3, dtype, extent=side / 2)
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
    )
    a = np.deg2rad(cfg.slope_deg)
    n_hat = np.array([np.sin(a), 0.0, np.cos(a)])
    down = np.array([np.cos(a), 0.0, -np.sin(a)])
    # resting on the plane: link 0 lies flat on it (its centre direction is −n̂, at angle
    # φ = π/2 + slope), the ring centre at R_c cos(π/N) + r_c along the normal
    p0 = cfg.motion.x0 * down + (rc * np.cos(np.pi / n) + link_r) * n_hat
    st = TumbleState(
        p=jnp.asarray(p0, dtype),
        v=jnp.zeros(3, dtype),
        theta=jnp.asarray(np.pi / 2 + a, dtype),
        omega=jnp.asarray(cfg.motion.omega if cfg.motion.prescribed else 0.0, dtype),
        ground=ground.init(gparams),
    )
    return tum, gparams, st, dict(down=down, normal=n_hat, p0=p0)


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


def summarize_tumble(cfg, tum, rec, frame):
    t = np.arange(tum.n_log) * tum.log_every * tum.dt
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


def write_tumble_outputs(out_dir, cfg, tum, rec, frame, summary):
    os.makedirs(out_dir, exist_ok=True)
    t = np.arange(tum.n_log) * tum.log_every * tum.dt
    p, v, F = rec["p"], rec["v"], rec["force"]
    down, nrm = frame["down"], frame["normal"]
    rows = np.column_stack(
        [t, p, v, rec["theta"], rec["omega"], F @ nrm, F @ down, (p - p[0]) @ down]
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
        ax[0].plot(t, (p - p[0]) @ down, label="simulated")
        if summary["no_slip_distance"]:
            ax[0].plot(
                t, cfg.motion.omega * cfg.body.rolling_radius() * t, "k--", lw=0.8, label="ω r t"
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
        fig.suptitle(
            f"{cfg.name}: {summary['descent_distance']:.3f} m in {summary['duration']:.1f} s"
        )
        fig.tight_layout()
        io.save_figure(fig, os.path.join(out_dir, "tumble.png"))
        plt.close(fig)
    io.write_json(os.path.join(out_dir, "summary.json"), summary)

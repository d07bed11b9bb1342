"""From a validated Config to a simulation (model, parameters, initial pose) and outputs on disk."""

from __future__ import annotations

import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cobrax import io
from cobrax import rollout as ro
from cobrax.config import Config, to_dict
from cobrax.contact.compliant import CompliantGround, CompliantParams
from cobrax.contact.ground import make_surface
from cobrax.contact.rigid import RigidGround, RigidParams
from cobrax.gait import make_gait, read_command_csv
from cobrax.robot import Robot, build_robot, initial_qpos, model_from_urdf
from cobrax.rollout import Log, Model, SimParams
from cobrax.summary import FORCE_BOUND_WEIGHTS, plot_summary, summarize


class Simulation(NamedTuple):
    """model: the world's :class:`cobrax.rollout.Model`; params: its traced parameters;
    qpos0: the initial pose; cfg: the validated config; robot: the host-side robot (MuJoCo
    model, config) the model was built from."""

    model: Model
    params: SimParams
    qpos0: np.ndarray
    cfg: Config
    robot: Robot


def _dtype(cfg: Config):
    if cfg.sim.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
        return jnp.float64
    return jnp.float32


def make_ground(
    t,
    n_links: int,
    contact_points: int,
    dtype,
    extent: float | None = None,
    dt: float | None = None,
    gravity: float = 9.81,
):
    """(static ground model, traced ground params) for a terrain section (``cfg.terrain``, its
    ``scm``/``dem`` sections parsed) and ``n_links`` capsule bodies with ``contact_points``
    spheres each (point-contact laws); ``terrain.surface`` is the surface of the rigid and
    compliant laws and SCM's undeformed soil; extent: a body's largest distance from its centre
    (m), sizing SCM's ``window: auto``; dt, gravity: the robot's step (s) and gravity (m/s²),
    for the DEM bed's sub-cycling and grains."""
    if t.model == "dem":
        from cobrax.dem.ground import make_dem_ground

        return make_dem_ground(t.dem, n_links, dt, gravity, dtype, progress=True)
    s = t.surface
    hmap = None
    if s.kind == "heightmap":
        hmap = np.load(s.heightmap, allow_pickle=False)
    surf, sp = make_surface(
        s.kind,
        incline_deg=s.incline_deg,
        incline_dir_deg=s.incline_dir_deg,
        z0=s.z0,
        heightmap=hmap,
        origin=tuple(s.origin),
        spacing=s.spacing,
        dtype=dtype,
    )
    a = lambda x: jnp.asarray(x, dtype)
    npt = contact_points
    if t.model == "rigid":
        r = t.rigid
        params = RigidParams(
            k=a(r.k),
            b=a(r.b),
            w=a(r.w),
            mu_s=a(r.mu_s),
            mu_d=a(r.mu_d),
            v_crit=a(r.v_crit),
            surface=sp,
        )
        return RigidGround(surf, npt, r.implicit), params
    if t.model == "compliant":
        c = t.compliant
        params = CompliantParams(
            k_n=a(c.k_n),
            d_n=a(c.d_n),
            k_t=a(c.k_t),
            d_t=a(c.d_t),
            mu=a(c.mu),
            alpha=a(c.alpha),
            eps_v=a(c.eps_v),
            surface=sp,
        )
        return CompliantGround(surf, npt, n_links, c.implicit), params
    from cobrax.soil import make_scm

    return make_scm(t.scm, n_links, dtype=dtype, extent=extent, surface=(surf, sp))


def make_simulation(cfg: Config) -> Simulation:
    dtype = _dtype(cfg)
    rcfg = cfg.robot.to_robot_config(cfg.sim.dt, cfg.sim.gravity)
    mj = model_from_urdf(cfg.robot.urdf, rcfg) if cfg.robot.urdf else None
    robot = build_robot(rcfg, mj)
    ground, gparams = make_ground(
        cfg.terrain,
        rcfg.n_links,
        rcfg.contact_points,
        dtype,
        extent=link_extent(rcfg),
        dt=cfg.sim.dt,
        gravity=cfg.sim.gravity,
    )
    g = cfg.gait
    table = gait = None
    if g.csv:
        table = read_command_csv(g.csv, rcfg.n_joints, dtype)
    else:
        ap, ay, f = g.resolved()
        gait = make_gait(
            rcfg.joint_is_pitch(),
            amp_pitch_deg=ap,
            amp_yaw_deg=ay,
            freq=f,
            phase_step_deg=g.phase_step_deg,
            phase0_deg=g.phase0_deg,
            signs=g.sign_array(rcfg.n_joints),
            offsets_deg=g.offsets_deg,
            t_settle=g.t_settle,
            t_ramp=g.t_ramp,
            dtype=dtype,
        )
    log_every = int(round(1.0 / (cfg.sim.dt * cfg.sim.log_rate)))
    n_log = max(1, int(round(cfg.sim.duration / (cfg.sim.dt * log_every))))
    model = ro.make_model(robot, ground, log_every, n_log, dtype, dynamics=cfg.robot.dynamics)
    init = cfg.sim.init
    z = init.height
    if z is None:
        h, n = sim_surface_height(ground, gparams, init.pos)
        z = h + rcfg.radius / max(n, 1e-6)
    qpos0 = initial_qpos(robot, (init.pos[0], init.pos[1], z), np.deg2rad(init.yaw_deg))
    params = SimParams(gait=gait, table=table, ground=gparams, robot=model.ref)
    return Simulation(model, params, qpos0, cfg, robot)


def link_extent(rcfg) -> float:
    """The largest distance of a link capsule's point from its centre (m)."""
    return rcfg.half_length + rcfg.radius


def robot_weight(simulation: Simulation) -> float:
    """The robot's weight (N): total body mass × |gravity| of its MuJoCo model."""
    m = simulation.robot.mj_model
    return float(np.sum(m.body_mass) * np.linalg.norm(m.opt.gravity))


def force_bound(simulation: Simulation) -> float:
    """Divergence bound on a link's normal force (N) for :func:`cobrax.summary.summarize`."""
    return FORCE_BOUND_WEIGHTS * robot_weight(simulation)


def sim_surface_height(ground, params, xy):
    surf = getattr(ground, "surface", None)
    sp = getattr(params, "surface", None)
    if surf is None or sp is None:
        return 0.0, 1.0
    h, n = surf.height_normal(sp, jnp.asarray(xy, sp.z0.dtype))
    return float(h), float(n[2])


def _segments(n_log: int, most: int = 8) -> int:
    return max(k for k in range(1, most + 1) if n_log % k == 0)


def run(simulation: Simulation, snapshots: bool = False, progress=None):
    """Jit and run one rollout; returns (final state, Log as numpy, wall seconds, snapshots).

    With ``snapshots`` the rollout runs in equal segments (at most 8, one compiled program) and
    the ground model's ``snapshot(params, state)`` fields are collected at each segment end.
    ``progress``: a callable taking one line per phase (compiling, simulating), e.g.
    :func:`cobrax.console.say`; wall seconds include the compile.
    """
    from cobrax.console import compile_jit, quiet

    say = progress or quiet
    model, params = simulation.model, simulation.params
    state = ro.init(model, params, simulation.qpos0)
    t0 = time.perf_counter()
    snaps = []
    seconds = model.n_steps * float(simulation.cfg.sim.dt)
    if snapshots and hasattr(model.ground, "snapshot"):
        k = _segments(model.n_log)
        seg = model.replace(n_log=model.n_log // k)
        # Each segment's output state is committed to the device, while init leaves a few leaves
        # uncommitted; commit them all (where mjx.make_data put the data), or the second segment
        # would need a program for another input placement.
        state = jax.device_put(state, state.data.qvel.sharding)
        roll = compile_jit(ro.rollout, seg, params, state, progress=say)
        say(f"simulating {seconds:g} s in {k} segments...")
        logs = []
        for _ in range(k):
            state, log = roll(seg, params, state)
            logs.append(jax.tree.map(np.asarray, log))
            snaps.append(
                {"t": float(state.data.time), **model.ground.snapshot(params.ground, state.ground)}
            )
        log = jax.tree.map(lambda *x: np.concatenate(x, axis=0), *logs)
    else:
        roll = compile_jit(ro.rollout, model, params, state, progress=say)
        say(f"simulating {seconds:g} s...")
        state, log = roll(model, params, state)
        log = jax.tree.map(np.asarray, log)
    wall = time.perf_counter() - t0
    say(f"simulated in {wall:.1f} s (with the compile)")
    return state, log, wall, snaps


def write_outputs(
    out_dir: str,
    simulation: Simulation,
    log: Log,
    final,
    wall: float,
    extra_arrays: dict | None = None,
) -> dict:
    cfg = simulation.cfg
    g = cfg.gait
    freq = g.resolved()[2] if not g.csv else None
    summary = summarize(
        log,
        t_start=g.t_settle + (g.t_ramp if not g.csv else 0.0),
        freq=freq,
        force_bound=force_bound(simulation),
    )
    summary.update(
        name=cfg.name,
        terrain=cfg.terrain.model,
        duration=cfg.sim.duration,
        steps=simulation.model.n_steps,
        wall_time_s=wall,
        steps_per_s=simulation.model.n_steps / wall if wall > 0 else None,
    )
    ground = simulation.model.ground
    if hasattr(ground, "diagnostics"):
        diag = ground.diagnostics(final.ground)
        summary["ground_diagnostics"] = diag
        if any(diag.values()) and not summary["diverged"]:
            summary["diverged"] = True
            summary["divergence_reason"] = f"ground model overflow: {diag}"
    os.makedirs(out_dir, exist_ok=True)
    arrays = {k: np.asarray(v) for k, v in log._asdict().items()}
    if extra_arrays:
        arrays.update(extra_arrays)
    io.write_npz(os.path.join(out_dir, "rollout.npz"), **arrays)
    head = np.concatenate([arrays["t"][:, None], arrays["xpos"][:, 0], arrays["xquat"][:, 0]], 1)
    io.write_csv(
        os.path.join(out_dir, "head.csv"), ["t", "x", "y", "z", "qw", "qx", "qy", "qz"], head
    )
    io.write_json(os.path.join(out_dir, "config.json"), to_dict(cfg))
    if cfg.output.plot:
        import matplotlib.pyplot as plt

        fig = plot_summary(log, summary, cfg.name)
        io.save_figure(fig, os.path.join(out_dir, "summary.png"))
        plt.close(fig)
    # summary.json last: its presence marks a complete output directory
    io.write_json(os.path.join(out_dir, "summary.json"), summary)
    return summary


def simulate(cfg: Config, out_dir: str | None = None, progress=None) -> dict:
    """Build, run and write a simulation; returns the summary dict. ``out_dir`` is checked
    (:func:`cobrax.io.check_out_dir`) and an old ``summary.json`` removed from it before any
    work; the new one is written last. ``progress``: see :func:`run`."""
    out_dir = out_dir or cfg.output.dir
    io.check_out_dir(out_dir, clear=("summary.json",))
    simulation = make_simulation(cfg)
    final, log, wall, snaps = run(simulation, snapshots=True, progress=progress)
    extra = {}
    ground = simulation.model.ground
    if snaps:
        extra = {f"snap_{k}": np.stack([s[k] for s in snaps]) for k in snaps[0]}
        extra.update(
            {
                f"final_{k}": v
                for k, v in ground.snapshot(simulation.params.ground, final.ground).items()
            }
        )
        if cfg.output.plot:  # before write_outputs, which writes summary.json last
            import matplotlib.pyplot as plt

            from cobrax.soil.plots import plot_terrain

            fig = plot_terrain(ground, extra, np.asarray(log.xpos))
            io.save_figure(fig, os.path.join(out_dir, "sinkage.png"))
            plt.close(fig)
    return write_outputs(out_dir, simulation, log, final, wall, extra)

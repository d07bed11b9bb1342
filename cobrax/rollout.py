"""One simulated world: robot kinematics → ground forces → servo commands → MJX dynamics.

:class:`Simulator` is static structure (the robot's MJX model, the ground model, log sizes);
:class:`SimParams` holds every traced parameter (gait, command table, ground law / soil), so
``jax.grad`` and ``jax.vmap`` act on it directly. One world per function; batch with
``jax.vmap(sim.rollout, in_axes=(axes, None))`` at the edge (:mod:`cobrax.batch`).

The step is MuJoCo's forward pass split open, so the ground forces see the kinematics of the
current state and no work is done twice::

    fwd_position, fwd_velocity   (kinematics, com, inertia, bias forces at q_n, v_n)
    ground.step                  (per-link wrench from the state at t_n  → xfrc_applied)
    servo set-point              (rate-limited gait command → ctrl)
    fwd_actuation, fwd_acceleration, euler   (semi-implicit Euler to q_{n+1}, v_{n+1})

MJX's constraint solver and contacts are disabled in the model, so this is differentiable.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from cobrax.contact.base import Kinematics, TerrainOutput
from cobrax.gait import CommandTable, GaitParams, joint_targets, table_targets
from cobrax.robot import Robot


class SimParams(NamedTuple):
    """gait: GaitParams or None; table: CommandTable or None (exactly one is set); ground: the
    ground model's params pytree."""

    gait: GaitParams | None
    table: CommandTable | None
    ground: Any


class SimState(NamedTuple):
    data: mjx.Data
    ground: Any
    target: jax.Array  # (n_joints,) servo set-point


class Log(NamedTuple):
    """Samples at the logging rate; leading axis n_log (then batch axes if vmapped)."""

    t: jax.Array  # (n_log,)
    xpos: jax.Array  # (n_log, nlink, 3) link body-frame origins (link 0 = head)
    xquat: jax.Array  # (n_log, nlink, 4) w, x, y, z
    com: jax.Array  # (n_log, 3) whole-robot centre of mass
    q: jax.Array  # (n_log, n_joints)
    qd: jax.Array  # (n_log, n_joints)
    ctrl: jax.Array  # (n_log, n_joints) servo set-points
    torque: jax.Array  # (n_log, n_joints) actuator torques
    wrench: jax.Array  # (n_log, nlink, 6)
    normal_force: jax.Array  # (n_log, nlink)
    in_contact: jax.Array  # (n_log, nlink)
    penetration: jax.Array  # (n_log, nlink)
    peak_normal: jax.Array  # (n_log, nlink) max normal force since the previous sample


def kinematics(robot: Robot, d: mjx.Data) -> Kinematics:
    """Per-link Kinematics from MJX data after fwd_position/fwd_velocity."""
    b, gid = robot.link_body, robot.link_geom
    com = d.xipos[b]
    cvel = d.cvel[b]
    ref = d.subtree_com[robot.root_body]
    omega, lin = cvel[:, :3], cvel[:, 3:]
    vel = lin + jnp.cross(omega, com - ref)
    return Kinematics(center=d.geom_xpos[gid], rot=d.geom_xmat[gid], com=com, vel=vel, omega=omega)


@dataclass(frozen=True)
class Simulator:
    robot: Robot
    ground: Any  # a GroundModel
    log_every: int  # integrator steps per log sample
    n_log: int  # number of log samples

    @property
    def dt(self) -> float:
        return self.robot.cfg.dt

    @property
    def n_steps(self) -> int:
        return self.log_every * self.n_log

    def init(self, params: SimParams, qpos0) -> SimState:
        m = self.robot.mjx_model
        d = mjx.make_data(m)
        d = d.replace(qpos=jnp.asarray(qpos0, d.qpos.dtype))
        nj = self.robot.cfg.n_joints
        return SimState(
            data=d, ground=self.ground.init(params.ground), target=jnp.zeros((nj,), d.qpos.dtype)
        )

    def command(self, params: SimParams, t):
        if params.table is not None:
            return table_targets(params.table, t)
        return joint_targets(params.gait, t)

    def step(self, params: SimParams, state: SimState) -> tuple[SimState, TerrainOutput]:
        new, out, _ = self._step(params, state)
        return new, out

    def _step(self, params: SimParams, state: SimState):
        """Returns (next state, ground output, data at t_n with kinematics and actuation)."""
        m = self.robot.mjx_model
        cfg = self.robot.cfg
        d = mjx.fwd_position(m, state.data)
        d = mjx.fwd_velocity(m, d)
        kin = kinematics(self.robot, d)
        shape = self.robot.link_shape(d.qpos.dtype)
        out, ground = self.ground.step(params.ground, state.ground, kin, shape, self.dt)
        xfrc = d.xfrc_applied.at[self.robot.link_body].set(out.wrench.astype(d.qpos.dtype))
        cmd = self.command(params, d.time).astype(d.qpos.dtype)
        dmax = cfg.speed_limit * self.dt
        target = state.target + jnp.clip(cmd - state.target, -dmax, dmax)
        d = d.replace(xfrc_applied=xfrc, ctrl=target)
        d = mjx.fwd_actuation(m, d)
        d = mjx.fwd_acceleration(m, d)
        # no constraints: q̈ = (M + h·D)⁻¹ f_smooth, the implicit-damping Euler acceleration, as
        # the model's armature holds h·D (robot.fold_damping) and the integrator's own damping
        # step (a second factorisation) is off
        d = d.replace(qacc=d.qacc_smooth)
        d_now = d
        d = mjx.euler(m, d)
        return SimState(data=d, ground=ground, target=target), out, d_now

    def _sample(self, d: mjx.Data, out: TerrainOutput, peak) -> Log:
        b = self.robot.link_body
        mass = self.robot.mjx_model.body_mass[b]
        com = jnp.sum(d.xipos[b] * mass[:, None], 0) / jnp.sum(mass)
        return Log(
            t=d.time,
            xpos=d.xpos[b],
            xquat=d.xquat[b],
            com=com,
            q=d.qpos[7:],
            qd=d.qvel[6:],
            ctrl=d.ctrl,
            torque=d.actuator_force,
            wrench=out.wrench,
            normal_force=out.normal_force,
            in_contact=out.in_contact,
            penetration=out.penetration,
            peak_normal=peak,
        )

    def rollout(self, params: SimParams, state: SimState, checkpoint: bool | str = False):
        """Run ``n_steps``; returns (final state, Log). Sample k is the state at the start of log
        interval k (step k·log_every) with the ground output of that step; ``peak_normal`` is
        the maximum normal force over the interval.

        Each step is rematerialised in reverse mode (``jax.checkpoint`` on the step: its residual
        is its input state, not the ~1400 intermediates of an MJX step that a scan would otherwise
        stack every step and unstack in the backward pass). ``checkpoint`` picks how much of the
        trajectory reverse mode keeps beyond that (all give the same numbers):

        * ``False``: one flat ``lax.scan`` over steps writing each sample into a preallocated log
          (the forward program of throughput runs); reverse mode keeps every step's input state
          (memory ∝ n_steps states) and runs one extra forward pass.
        * ``True``: a scan over log intervals of a scan over steps, each interval rematerialised
          too: memory ∝ n_log + log_every states, two extra forward passes.
        * ``"sqrt"``: the log intervals grouped into G ≈ √n_log segments, each segment
          rematerialised: memory ∝ G + (n_log/G)·log_every states, i.e. grows as √horizon; two
          extra forward passes.

        Each program holds the MJX step once (the step is most of the program: copies multiply
        compile time).
        """
        if checkpoint not in (False, True, "sqrt"):
            raise ValueError(f"checkpoint must be False, True or 'sqrt', got {checkpoint!r}")
        if checkpoint is False:
            return self._rollout_flat(params, state)
        interval = self._interval_fn(params)
        if checkpoint is True:
            interval = jax.checkpoint(interval, prevent_cse=False)
            return jax.lax.scan(interval, state, None, length=self.n_log)
        n = self.n_log
        seg = segment_length(n)

        @partial(jax.checkpoint, prevent_cse=False)
        def segment(st, _):
            return jax.lax.scan(interval, st, None, length=seg)

        final, log = jax.lax.scan(segment, state, None, length=n // seg)
        return final, jax.tree.map(lambda x: x.reshape((n,) + x.shape[2:]), log)

    def _rollout_flat(self, params: SimParams, state: SimState):
        L = self.log_every
        step = self._remat_step(params)
        spec = jax.eval_shape(step, state)[1]
        log0 = jax.tree.map(lambda x: jnp.zeros((self.n_log,) + x.shape, x.dtype), spec)

        def body(carry, i):
            st, log, peak = carry
            new, sample = step(st)
            k = i // L
            first = (i % L) == 0
            peak = jnp.where(first, sample.peak_normal, jnp.maximum(peak, sample.peak_normal))

            def put(buf, x):
                old = jax.lax.dynamic_index_in_dim(buf, k, 0, keepdims=False)
                return jax.lax.dynamic_update_index_in_dim(buf, jnp.where(first, x, old), k, 0)

            log = jax.tree.map(put, log, sample)
            log = log._replace(
                peak_normal=jax.lax.dynamic_update_index_in_dim(log.peak_normal, peak, k, 0)
            )
            return (new, log, peak), None

        peak0 = jnp.zeros(spec.peak_normal.shape, spec.peak_normal.dtype)
        (final, log, _), _ = jax.lax.scan(body, (state, log0, peak0), jnp.arange(self.n_steps))
        return final, log

    def _remat_step(self, params: SimParams):
        """``state -> (next state, sample)``, rematerialised in reverse mode (inside a scan, so
        no ``prevent_cse`` barrier)."""
        return jax.checkpoint(lambda st: self._step_sample(params, st), prevent_cse=False)

    def _step_sample(self, params: SimParams, st: SimState) -> tuple[SimState, Log]:
        """One step and the sample of its start (``peak_normal``: this step's normal force)."""
        new, out, d_now = self._step(params, st)
        return new, self._sample(d_now, out, out.normal_force)

    def _interval_fn(self, params: SimParams):
        """scan body ``(state, _) -> (state after log_every steps, sample at its start)``.

        One step body per interval (the sample of the first step is selected into the carry),
        so the program holds the MJX step once per loop level rather than twice."""
        step = self._remat_step(params)

        def body(carry, i):
            s, sample = carry
            new, smp = step(s)
            first = i == 0
            peak = jnp.maximum(sample.peak_normal, smp.peak_normal)
            sample = jax.tree.map(lambda a, b: jnp.where(first, a, b), smp, sample)
            sample = sample._replace(peak_normal=jnp.where(first, smp.peak_normal, peak))
            return (new, sample), None

        def interval(st, _):
            spec = jax.eval_shape(step, st)[1]
            sample0 = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), spec)
            (new, sample), _ = jax.lax.scan(body, (st, sample0), jnp.arange(self.log_every))
            return new, sample

        return interval


def segment_length(n: int) -> int:
    """The divisor of n closest to √n (segments of the ``"sqrt"`` checkpoint schedule)."""
    divs = [d for d in range(1, n + 1) if n % d == 0]
    return min(divs, key=lambda d: (abs(d - n**0.5), d))

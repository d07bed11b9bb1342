"""COBRA as a Brax environment, and gait-parameter optimisation through the differentiable rollout.

:class:`CobraEnv` is a ``brax.envs.base.Env`` built from a cobrax config (rigid, compliant or SCM
ground). One env step is ``n_substeps`` simulator steps (dt from the config, 1 ms by default, so
20 substeps = control at 50 Hz). Registered as ``"cobra"``::

    env = brax.envs.get_environment("cobra", config="configs/sidewinding_rigid.yaml")
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    state = jax.jit(env.step)(state, jnp.zeros(env.action_size))

Action modes (all actions in [-1, 1], clipped):

* ``"joint_targets"``: (n_joints,) joint commands, scaled by ``action_scale_deg``. They enter the
  simulator as the ``offsets`` of a gait with zero amplitudes, so the servo's speed bound
  (set-point rate limit) and torque saturation apply exactly as for a gait.
* ``"gait"``: (4 + n_joints,) gait parameters ``[amp_pitch, amp_yaw, phase_step, freq,
  offsets...]`` mapped affinely onto the ranges of a :class:`GaitBounds`. The gait formula uses
  absolute time, so changing ``freq`` between steps jumps the phase; the rate limit smooths it.

Task: move the whole-robot centre of mass (COM) along the heading ``heading_deg`` (degrees from
+x in the ground plane). Per env step::

    reward = forward_scale · Δcom·h  −  energy_weight · Σ_substeps Σ_j |τ_j q̇_j| dt

``done`` when the state goes non-finite, a link penetrates / sinks deeper than
``penetration_limit`` or the COM leaves a ±``height_limit`` band around its start height; a
non-finite step's observation, reward and metrics are zeroed so a batch stays finite (auto-reset
then restarts it).
Observation: joint q (n_j), q̇ (n_j), head orientation quaternion (4, w x y z), head height (1),
COM velocity in the heading frame (forward, lateral, up; 3), previous action.

The differentiable alternative to RL, gait optimisation through the rollout, is
:mod:`cobrax.gait_opt` (no Brax needed); its :class:`GaitBounds` map the ``"gait"`` actions.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import brax.envs
import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from cobrax import rollout as ro
from cobrax.config import load_config
from cobrax.gait_opt import GaitBounds, heading_vector
from cobrax.rollout import Model, SimParams, SimState
from cobrax.simulate import Simulation, make_simulation

DEFAULT_CONFIG = os.path.join(
    os.path.dirname(os.path.abspath(__file__)), "..", "configs", "sidewinding_rigid.yaml"
)


# ----------------------------------------------------------------------------- environment


class CobraPipelineState(NamedTuple):
    """What auto-reset restores: simulator state, COM (3,) and previous action."""

    sim: SimState
    com: jax.Array
    prev_action: jax.Array


def robot_com(model: Model, d: mjx.Data, m: mjx.Model | None = None) -> jax.Array:
    """(3,) whole-robot COM of the state ``d`` (runs MJX forward kinematics) with the MJX model
    ``m`` (default: the model's reference one)."""
    m = model.mjx if m is None else m
    b = np.asarray(model.link_body)
    d = mjx.kinematics(m, d)
    mass = m.body_mass[b]
    return jnp.sum(d.xipos[b] * mass[:, None], 0) / jnp.sum(mass)


class CobraEnv(Env):
    """COBRA on rigid / compliant / SCM ground; see the module docstring for the task."""

    def __init__(
        self,
        config: str | None = None,
        overrides: list[str] | tuple[str, ...] = (),
        action_mode: str = "joint_targets",
        n_substeps: int = 20,
        heading_deg: float = 90.0,
        action_scale_deg: float = 90.0,
        gait_bounds: GaitBounds | None = None,
        gait_ramp: float = 0.5,
        forward_scale: float = 100.0,
        energy_weight: float = 0.01,
        penetration_limit: float = 0.2,
        height_limit: float = 1.0,
        init_noise_deg: float = 0.0,
        simulation: Simulation | None = None,
    ):
        if action_mode not in ("joint_targets", "gait"):
            raise ValueError(f"action_mode: expected joint_targets or gait, got {action_mode!r}")
        if n_substeps < 1:
            raise ValueError(f"n_substeps must be >= 1, got {n_substeps}")
        if simulation is None:
            simulation = make_simulation(load_config(config or DEFAULT_CONFIG, list(overrides)))
        self.simulation = simulation
        self.model = simulation.model
        self.action_mode = action_mode
        self.n_substeps = int(n_substeps)
        self.heading_deg = float(heading_deg)
        self.action_scale = float(np.deg2rad(action_scale_deg))
        self.gait_bounds = gait_bounds or GaitBounds()
        self.forward_scale = float(forward_scale)
        self.energy_weight = float(energy_weight)
        self.penetration_limit = float(penetration_limit)
        self.height_limit = float(height_limit)
        self.init_noise = float(np.deg2rad(init_noise_deg))
        base = simulation.params.gait
        if base is None:  # a CSV command table in the config: the env brings its own gait
            raise ValueError("CobraEnv needs a formula gait in the config (gait.csv is not used)")
        dtype = base.freq.dtype
        self._dtype = dtype
        z = jnp.zeros((), dtype)
        if action_mode == "joint_targets":
            base = base._replace(amp_pitch=z, amp_yaw=z, t_settle=z, t_ramp=z)
        else:
            base = base._replace(t_settle=z, t_ramp=jnp.asarray(gait_ramp, dtype))
        self._base_gait = base
        self._params = simulation.params._replace(gait=base, table=None)
        self._h = heading_vector(self.heading_deg, dtype)
        self._nj = self.model.n_joints

    # -- Env API
    @property
    def observation_size(self) -> int:
        return 2 * self._nj + 4 + 1 + 3 + self.action_size

    @property
    def action_size(self) -> int:
        return self._nj if self.action_mode == "joint_targets" else 4 + self._nj

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return self.n_substeps * self.model.dt

    def sim_params(self, action) -> SimParams:
        """SimParams that command ``action`` ((action_size,) in [-1, 1])."""
        a = jnp.clip(jnp.asarray(action, self._dtype), -1.0, 1.0)
        if self.action_mode == "joint_targets":
            g = self._base_gait._replace(offsets=a * self.action_scale)
        else:
            g = self.gait_bounds.to_gait(self._base_gait, a)
        return self._params._replace(gait=g)

    def reset(self, rng: jax.Array) -> State:
        st = ro.init(self.model, self._params, self.simulation.qpos0)
        if self.init_noise > 0:
            dq = self.init_noise * jax.random.uniform(rng, (self._nj,), self._dtype, -1.0, 1.0)
            d = st.data
            st = st._replace(data=d.replace(qpos=d.qpos.at[7:].add(dq)), target=dq)
        com = robot_com(self.model, st.data, ro.robot_model(self.model, self._params.robot))
        prev = jnp.zeros((self.action_size,), self._dtype)
        ps = CobraPipelineState(sim=st, com=com, prev_action=prev)
        zero = jnp.zeros((), self._dtype)
        metrics = {
            "forward_speed": zero,
            "reward_forward": zero,
            "torque_penalty": zero,
            "energy": zero,
            "torque_sq": zero,
        }
        info = {"com0_z": com[2]}
        obs = self._obs(st.data, jnp.zeros((3,), self._dtype), prev)
        return State(ps, obs, zero, zero, metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        ps: CobraPipelineState = state.pipeline_state
        a = jnp.clip(jnp.asarray(action, self._dtype), -1.0, 1.0)
        params = self.sim_params(a)
        dt = self.model.dt
        m = ro.robot_model(self.model, params.robot)

        def body(carry, _):
            st, energy, tau_sq, pen = carry
            new, o = ro.advance(m, self.model, params, st)
            out = o.ground
            tau, qd = o.data.actuator_force, o.data.qvel[6:]
            energy = energy + jnp.sum(jnp.abs(tau * qd)) * dt
            tau_sq = tau_sq + jnp.sum(tau**2) * dt
            pen = jnp.maximum(pen, jnp.max(out.penetration).astype(pen.dtype))
            return (new, energy, tau_sq, pen), None

        z = jnp.zeros((), self._dtype)
        (st, energy, tau_sq, pen), _ = jax.lax.scan(
            body, (ps.sim, z, z, z), None, length=self.n_substeps
        )
        com = robot_com(self.model, st.data, m)
        dcom = com - ps.com
        fwd = jnp.dot(dcom[:2], self._h)
        vel = self._heading_frame(dcom) / self.dt
        obs = self._obs(st.data, vel, a)
        r_fwd = self.forward_scale * fwd
        penalty = self.energy_weight * energy
        reward = r_fwd - penalty
        finite = (
            jnp.all(jnp.isfinite(st.data.qpos))
            & jnp.all(jnp.isfinite(st.data.qvel))
            & jnp.all(jnp.isfinite(obs))
            & jnp.isfinite(reward)
        )
        blown = (pen > self.penetration_limit) | (
            jnp.abs(com[2] - state.info["com0_z"]) > self.height_limit
        )
        done = (~finite | blown).astype(self._dtype)
        clean = lambda x: jnp.where(finite, x, jnp.zeros_like(x))
        metrics = dict(state.metrics)  # keep keys wrappers added (EvalWrapper's "reward")
        metrics.update(
            forward_speed=clean(vel[0]),
            reward_forward=clean(r_fwd),
            torque_penalty=clean(penalty),
            energy=clean(energy),
            torque_sq=clean(tau_sq),
        )
        ps = CobraPipelineState(sim=st, com=jnp.where(finite, com, ps.com), prev_action=a)
        return state.replace(
            pipeline_state=ps,
            obs=clean(obs),
            reward=clean(reward),
            done=done,
            metrics=metrics,
        )

    # -- helpers
    def _heading_frame(self, v):
        c, s = self._h[0], self._h[1]
        return jnp.stack([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])

    def _obs(self, d: mjx.Data, vel, prev_action):
        return jnp.concatenate(
            [d.qpos[7:], d.qvel[6:], d.qpos[3:7], d.qpos[2:3], vel, prev_action]
        ).astype(self._dtype)


brax.envs.register_environment("cobra", CobraEnv)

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

The second half of the module is the differentiable alternative to RL: :func:`make_gait_optimizer`
runs optax on bounded gait parameters with gradients through :func:`cobrax.rollout.rollout` (exact
reverse mode) or of the Gaussian-smoothed loss (antithetic perturbations, forward rollouts only),
for losses that are jagged on small scales, as on SCM ground.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, NamedTuple

import brax.envs
import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import Env, State
from mujoco import mjx

from cobrax import rollout as ro
from cobrax.config import load_config
from cobrax.gait import GaitParams
from cobrax.rollout import Model, SimParams, SimState
from cobrax.simulate import Simulation, make_simulation

DEFAULT_CONFIG = os.path.join(
    os.path.dirname(os.path.abspath(__file__)), "..", "configs", "sidewinding_rigid.yaml"
)


# ----------------------------------------------------------------------------- gait bounds


@dataclass(frozen=True)
class GaitBounds:
    """Ranges (lo, hi) of the bounded gait parameters, degrees / Hz. A range with lo == hi fixes
    that parameter. Vector layout ``[amp_pitch, amp_yaw, phase_step, freq, offsets (n_j)]``."""

    amp_pitch_deg: tuple[float, float] = (0.0, 60.0)
    amp_yaw_deg: tuple[float, float] = (0.0, 45.0)
    phase_step_deg: tuple[float, float] = (0.0, 90.0)
    freq: tuple[float, float] = (0.2, 0.6)
    offsets_deg: tuple[float, float] = (-20.0, 20.0)

    def arrays(self, n_joints: int, dtype=jnp.float32):
        """(lo, hi): (4 + n_joints,) each, in rad / Hz."""
        r = np.deg2rad
        lo = [r(self.amp_pitch_deg[0]), r(self.amp_yaw_deg[0]), r(self.phase_step_deg[0])]
        hi = [r(self.amp_pitch_deg[1]), r(self.amp_yaw_deg[1]), r(self.phase_step_deg[1])]
        lo += [self.freq[0]] + [r(self.offsets_deg[0])] * n_joints
        hi += [self.freq[1]] + [r(self.offsets_deg[1])] * n_joints
        return jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)

    def to_gait(self, base: GaitParams, a) -> GaitParams:
        """Gait with the bounded fields set from ``a`` ∈ [-1, 1]^(4+n_j) (clipped); signs, phase0,
        t_settle, t_ramp come from ``base``."""
        nj = base.signs.shape[0]
        lo, hi = self.arrays(nj, base.freq.dtype)
        x = lo + 0.5 * (jnp.clip(a, -1.0, 1.0).astype(lo.dtype) + 1.0) * (hi - lo)
        return base._replace(
            amp_pitch=x[0], amp_yaw=x[1], phase_step=x[2], freq=x[3], offsets=x[4:]
        )

    def from_gait(self, g: GaitParams) -> jax.Array:
        """Inverse of :meth:`to_gait` (clipped into [-1, 1]; fixed fields map to 0)."""
        nj = g.signs.shape[0]
        lo, hi = self.arrays(nj, g.freq.dtype)
        x = jnp.concatenate(
            [jnp.stack([g.amp_pitch, g.amp_yaw, g.phase_step, g.freq]), g.offsets]
        ).astype(lo.dtype)
        span = hi - lo
        a = jnp.where(span > 0, 2.0 * (x - lo) / jnp.where(span > 0, span, 1.0) - 1.0, 0.0)
        return jnp.clip(a, -1.0, 1.0)


def gait_to_yaml_dict(g: GaitParams) -> dict:
    """The ``gait:`` section (plain floats) that reproduces ``g`` with ``cobrax simulate``."""
    f = lambda x: round(float(np.asarray(x)), 6)
    return {
        "preset": None,
        "amp_pitch_deg": f(np.rad2deg(g.amp_pitch)),
        "amp_yaw_deg": f(np.rad2deg(g.amp_yaw)),
        "freq": f(g.freq),
        "phase_step_deg": f(np.rad2deg(g.phase_step)),
        "phase0_deg": f(np.rad2deg(g.phase0)),
        "signs": [f(s) for s in np.asarray(g.signs)],
        "offsets_deg": [f(o) for o in np.rad2deg(np.asarray(g.offsets))],
        "t_settle": f(g.t_settle),
        "t_ramp": f(g.t_ramp),
    }


# ----------------------------------------------------------------------------- environment


class CobraPipelineState(NamedTuple):
    """What auto-reset restores: simulator state, COM (3,) and previous action."""

    sim: SimState
    com: jax.Array
    prev_action: jax.Array


def _heading(deg: float, dtype):
    h = np.deg2rad(deg)
    return jnp.asarray([np.cos(h), np.sin(h)], dtype)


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
        self._h = _heading(self.heading_deg, dtype)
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


# ----------------------------------------------------------------------------- gait optimisation


class GaitOptState(NamedTuple):
    z: jax.Array  # (4 + n_j,) unbounded parameters; gait = bounds.to_gait(base, tanh(z))
    opt_state: Any
    step: jax.Array


def displacement_per_cycle(
    model: Model,
    params: SimParams,
    qpos0,
    heading_deg: float,
    t_start: float,
    checkpoint=True,
    n_cycles: float | None = None,
):
    """COM displacement (m) along the heading per gait cycle of one rollout of ``params.gait``
    (formula gait), measured from the log sample at ``t_start`` to the last log sample, or, with
    ``n_cycles``, over the first ``n_cycles`` gait cycles after ``t_start`` (end index from the
    gait frequency, clipped to the log: the rollout must be long enough for the lowest frequency).
    Dividing by the cycles actually spanned keeps gaits of different frequency comparable over
    whole cycles. Returns (value, Log)."""
    params = params._replace(table=None)
    _, log = ro.rollout(model, params, ro.init(model, params, qpos0), checkpoint)
    dt_log = model.dt * model.log_every
    i0 = min(int(round(t_start / dt_log)), model.n_log - 2)
    if n_cycles is None:
        i1 = model.n_log - 1
    else:
        i1 = i0 + jnp.round(n_cycles / (params.gait.freq * dt_log)).astype(jnp.int32)
        i1 = jnp.clip(i1, i0 + 1, model.n_log - 1)
    h = _heading(heading_deg, log.com.dtype)
    d = jnp.dot(log.com[i1, :2] - log.com[i0, :2], h)
    cycles = params.gait.freq * (log.t[i1] - log.t[i0])
    return d / cycles, log


def make_gait_optimizer(
    simulation: Simulation,
    bounds: GaitBounds,
    heading_deg: float,
    t_start: float,
    learning_rate: float = 0.05,
    checkpoint: bool = True,
    n_cycles: float | None = None,
    gradient: str = "analytic",
    sigma: float = 0.05,
    pairs: int = 8,
    seed: int = 0,
):
    """Pure optax loop on bounded gait parameters (STYLE §12).

    Returns ``(init, train_step, to_gait)``: ``init(gait) -> GaitOptState`` starts from a gait
    (clipped into the bounds), ``train_step(state) -> (state, metrics)`` is one adam step on
    ``loss = −displacement per cycle along the heading`` (jit it), ``to_gait(z)`` maps parameters
    back to a GaitParams; ``n_cycles`` as in :func:`displacement_per_cycle`.

    ``gradient`` picks the estimator:

    * ``"analytic"``: reverse mode through the whole rollout (``checkpoint`` rematerialises each
      log interval to bound memory). Exact for the simulated loss, but on SCM ground that loss is
      jagged on small scales (nodes entering and leaving footprints, bulldozing): forward mode
      equals central differences at step 1e-7 while differences at 1e-5 and 1e-3 give other
      values and even other signs (README, gait optimisation), so over seconds of rollout the
      exact gradient says little about the trend.
    * ``"smoothed"``: the gradient of the Gaussian-smoothed loss E[L(z + σε)], estimated with
      ``pairs`` antithetic pairs, Σ (L(z+σε) − L(z−σε)) ε / (2σ·pairs): 2·pairs + 1 forward
      rollouts in one vmapped batch, no reverse pass. σ (in the unbounded z space) sets the
      scale below which the loss's roughness is averaged out. The perturbations come from
      ``fold_in(PRNGKey(seed), step)``, so a resumed run draws the same ones. ``loss`` is
      L(z) (the centre), ``smoothed_loss`` the mean over the perturbed rollouts.
    """
    if gradient not in ("analytic", "smoothed"):
        raise ValueError(f"gradient must be 'analytic' or 'smoothed', got {gradient!r}")
    if gradient == "smoothed" and (sigma <= 0 or pairs < 1):
        raise ValueError(f"smoothed gradient needs sigma > 0 and pairs >= 1 (got {sigma}, {pairs})")
    model, params, qpos0 = simulation.model, simulation.params, simulation.qpos0
    base = params.gait
    opt = optax.adam(learning_rate)

    def to_gait(z):
        return bounds.to_gait(base, jnp.tanh(z))

    def loss_fn(z, ckpt=checkpoint):
        d, _ = displacement_per_cycle(
            model, params._replace(gait=to_gait(z)), qpos0, heading_deg, t_start, ckpt, n_cycles
        )
        return -d

    def init(gait: GaitParams) -> GaitOptState:
        z = jnp.arctanh(jnp.clip(bounds.from_gait(gait), -0.995, 0.995))
        return GaitOptState(z=z, opt_state=opt.init(z), step=jnp.zeros((), jnp.int32))

    def smoothed_value_and_grad(z, step):
        key = jax.random.fold_in(jax.random.PRNGKey(seed), step)
        eps = jax.random.normal(key, (pairs, z.shape[0]), z.dtype)
        zs = jnp.concatenate([z[None], z + sigma * eps, z - sigma * eps])
        losses = jax.vmap(lambda zz: loss_fn(zz, False))(zs)
        lp, lm = losses[1 : pairs + 1], losses[pairs + 1 :]
        diff = jnp.where(jnp.isfinite(lp - lm), lp - lm, 0.0)
        g = jnp.einsum("k,ki->i", diff, eps) / (2.0 * sigma * pairs)
        return losses[0], g, jnp.mean(losses[1:])

    def train_step(state: GaitOptState):
        if gradient == "analytic":
            loss, g = jax.value_and_grad(loss_fn)(state.z)
            extra = {}
        else:
            loss, g, sm = smoothed_value_and_grad(state.z, state.step)
            extra = {"smoothed_loss": sm}
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        updates, opt_state = opt.update(g, state.opt_state, state.z)
        z = optax.apply_updates(state.z, updates)
        metrics = {"loss": loss, "grad": g, "grad_norm": jnp.linalg.norm(g), **extra}
        return GaitOptState(z=z, opt_state=opt_state, step=state.step + 1), metrics

    return init, train_step, to_gait

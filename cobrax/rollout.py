"""One simulated world: robot kinematics → ground forces → servo commands → MJX dynamics.

In the MJX manner, the model is an argument of pure functions::

    state = init(model, params, qpos0)
    state, out = step(model, params, state)           # one integrator step
    state, log = rollout(model, params, state)        # n_steps, sampled every log_every

:class:`Model` is a pytree: its leaves are the robot's MJX model (as built, at the reference
robot parameters) and those reference values; its static metadata are the ground model, the
link index arrays, dt and the log sizes. ``jax.jit`` therefore caches compiled programs by the
model's structure (two models built from equal configs share one program). :class:`SimParams`
holds every traced parameter: gait or command table, ground law / soil, and the robot's physical
parameters (:class:`RobotParams`: mass, servo gain, joint damping, torque and speed limits),
applied to the MJX model by :func:`robot_model`, so ``jax.grad`` and ``jax.vmap`` act on all of
them. One world per function; batch with ``jax.vmap`` at the edge (:mod:`cobrax.batch`).

The step is MuJoCo's forward pass split open, so the ground forces see the kinematics of the
current state and no work is done twice::

    fwd_position, fwd_velocity   (kinematics, com, inertia, bias forces at q_n, v_n)
    ground.step                  (per-link wrench from the state at t_n  → xfrc_applied)
    servo set-point              (rate-limited gait command → ctrl)
    fwd_actuation, fwd_acceleration, euler   (semi-implicit Euler to q_{n+1}, v_{n+1})

MJX's constraint solver and contacts are disabled in the model, so this is differentiable.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from cobrax import chain
from cobrax.contact.base import Kinematics, LinkShape, TerrainOutput
from cobrax.gait import CommandTable, GaitParams, joint_targets, table_targets
from cobrax.robot import Robot


class RobotParams(NamedTuple):
    """The robot's traced physical parameters (scalars, one value for every link or joint).

    mass:          () total link mass (kg); every link keeps its share and shape, so its mass and
                   inertia scale by mass / the model's reference mass
    kp:            () servo position gain (N·m/rad)
    joint_damping: () joint viscous damping (N·m·s/rad), integrated implicitly
    torque_limit:  () servo torque saturation (N·m)
    speed_limit:   () servo set-point rate limit (rad/s)
    """

    mass: jax.Array
    kp: jax.Array
    joint_damping: jax.Array
    torque_limit: jax.Array
    speed_limit: jax.Array


class SimParams(NamedTuple):
    """gait: GaitParams or None; table: CommandTable or None (exactly one is set); ground: the
    ground model's params pytree; robot: RobotParams."""

    gait: GaitParams | None
    table: CommandTable | None
    ground: Any
    robot: RobotParams


class SimState(NamedTuple):
    data: mjx.Data
    ground: Any
    target: jax.Array  # (n_joints,) servo set-point


class StepOutput(NamedTuple):
    """What one step reports: the ground model's output and the MJX data at the step's start
    (kinematics, actuator forces and accelerations of t_n, before integration)."""

    ground: TerrainOutput
    data: mjx.Data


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


_static = partial(field, metadata=dict(static=True))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Model:
    """The robot and ground of one world, as a pytree (see the module docstring).

    mjx:        the robot's MJX model at the reference parameters ``ref`` (damping folded into
                the armature, :func:`cobrax.robot.fold_damping`; constraints off)
    ref:        RobotParams the MJX model was built with (read back from it)
    link_mass:  (n_links,) per-link masses the contact laws use, at ``ref.mass``
    ground:     the ground model (static structure, :class:`cobrax.contact.base.GroundModel`)
    link_body, link_geom, root_body: MuJoCo body / geom ids of the links and their root bodies
    radius, half_length: link capsule dimensions (m); dt: integrator step (s)
    log_every:  integrator steps per log sample; n_log: log samples per rollout
    dynamics:   ``"mjx"`` (MJX's tree passes) or ``"chain"`` (:mod:`cobrax.chain`, the same
                dynamics as prefix sums over a serial chain)
    """

    mjx: mjx.Model
    ref: RobotParams
    link_mass: jax.Array
    ground: Any = _static()
    link_body: tuple[int, ...] = _static()
    link_geom: tuple[int, ...] = _static()
    root_body: tuple[int, ...] = _static()
    radius: float = _static()
    half_length: float = _static()
    dt: float = _static()
    log_every: int = _static()
    n_log: int = _static()
    dynamics: str = _static(default="mjx")

    @property
    def n_steps(self) -> int:
        return self.log_every * self.n_log

    @property
    def n_links(self) -> int:
        return len(self.link_body)

    @property
    def n_joints(self) -> int:
        return self.mjx.nu

    def replace(self, **changes) -> Model:
        return dataclasses.replace(self, **changes)


DYNAMICS = ("auto", "mjx", "chain")


def auto_dynamics(mjx_model, backend: str | None = None) -> str:
    """``"chain"`` for a serial-chain model, ``"mjx"`` otherwise, on every backend (``backend``
    is accepted for callers that name one). Measured (BENCHMARKS.md, "Multibody dynamics"): at
    12 links the chain's rollout traces and compiles 3-5x faster than MJX's on a CPU and runs
    no slower per step; on an H100 it runs the robot step 12-24 % faster (rigid ground at 16384
    worlds: 17.5M against 15.4M env-steps/s)."""
    del backend
    try:
        chain.check_chain(mjx_model)
    except ValueError:
        return "mjx"
    return "chain"


def make_model(
    robot: Robot, ground, log_every: int, n_log: int, dtype=None, dynamics: str = "auto"
) -> Model:
    """The :class:`Model` of a built robot (:func:`cobrax.robot.build_robot`) on ``ground``;
    ``dtype`` (default: the MJX model's float type) for the reference values; ``dynamics``:
    ``"mjx"`` or ``"chain"`` (refused with ``ValueError`` for a model that is not a serial
    chain, :func:`cobrax.chain.check_chain`), or ``"auto"``: :func:`auto_dynamics`."""
    if dynamics not in DYNAMICS:
        raise ValueError(f"robot.dynamics: expected one of {DYNAMICS}, got {dynamics!r}")
    if dynamics == "auto":
        dynamics = auto_dynamics(robot.mjx_model)
    if dynamics == "chain":
        chain.check_chain(robot.mjx_model)
    # uncommitted copies of the MJX model's arrays (mjx.put_model commits them to a device): a
    # committed argument makes jit's cache tell apart calls whose other arguments are committed
    # or not (a fresh array vs an output), so the same program would compile twice
    m = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), robot.mjx_model)
    dtype = dtype or m.body_mass.dtype
    cfg = robot.cfg
    b = np.asarray(robot.link_body)
    mj = robot.mj_model
    a = lambda x: jnp.asarray(x, dtype)
    ref = RobotParams(
        mass=a(np.sum(mj.body_mass[b])),
        kp=a(mj.actuator_gainprm[0, 0]),
        joint_damping=a(mj.dof_damping[6]),
        torque_limit=a(mj.actuator_forcerange[0, 1]),
        speed_limit=a(cfg.speed_limit),
    )
    return Model(
        mjx=m,
        ref=ref,
        link_mass=jnp.full((cfg.n_links,), cfg.link_mass, dtype),
        ground=ground,
        link_body=tuple(int(i) for i in b),
        link_geom=tuple(int(i) for i in robot.link_geom),
        root_body=tuple(int(i) for i in robot.root_body),
        radius=float(cfg.radius),
        half_length=float(cfg.half_length),
        dt=float(cfg.dt),
        log_every=int(log_every),
        n_log=int(n_log),
        dynamics=dynamics,
    )


def robot_model(model: Model, rp: RobotParams) -> mjx.Model:
    """The MJX model with the robot parameters ``rp`` in place of the reference ones: body masses
    and inertias scaled by rp.mass / ref.mass, servo gain and bias, joint damping (and the
    folded h·D armature, shifted by h·(D - D_ref)), torque range. At rp = ref every field is
    the reference one bit for bit."""
    m, ref = model.mjx, model.ref
    dt = m.body_mass.dtype
    s = (rp.mass / ref.mass).astype(dt)
    kp = rp.kp.astype(dt)
    joint = np.arange(m.nv) >= 6  # the free joint's 6 dofs first
    dd = jnp.where(joint, (rp.joint_damping - ref.joint_damping).astype(dt), 0.0)
    tau = rp.torque_limit.astype(dt)
    return m.replace(
        body_mass=m.body_mass * s,
        body_inertia=m.body_inertia * s,
        actuator_gainprm=m.actuator_gainprm.at[:, 0].set(kp),
        actuator_biasprm=m.actuator_biasprm.at[:, 1].set(-kp),
        dof_damping=jnp.where(joint, rp.joint_damping.astype(dt), m.dof_damping),
        dof_armature=m.dof_armature + m.opt.timestep * dd,
        actuator_forcerange=jnp.stack([-tau, tau])[None].repeat(m.nu, 0),
    )


def link_shape(model: Model, rp: RobotParams, dtype) -> LinkShape:
    n = model.n_links
    return LinkShape(
        radius=jnp.full((n,), model.radius, dtype),
        half_length=jnp.full((n,), model.half_length, dtype),
        mass=(model.link_mass * (rp.mass / model.ref.mass)).astype(dtype),
    )


def kinematics(model: Model, d: mjx.Data) -> Kinematics:
    """Per-link Kinematics from MJX data after fwd_position/fwd_velocity."""
    b, gid = np.asarray(model.link_body), np.asarray(model.link_geom)
    com = d.xipos[b]
    cvel = d.cvel[b]
    ref = d.subtree_com[np.asarray(model.root_body)]
    omega, lin = cvel[:, :3], cvel[:, 3:]
    vel = lin + jnp.cross(omega, com - ref)
    return Kinematics(center=d.geom_xpos[gid], rot=d.geom_xmat[gid], com=com, vel=vel, omega=omega)


def init(model: Model, params: SimParams, qpos0) -> SimState:
    """The state at t = 0: the robot at rest at ``qpos0``, the ground's initial state."""
    d = mjx.make_data(model.mjx)
    d = d.replace(qpos=jnp.asarray(qpos0, d.qpos.dtype))
    return SimState(
        data=d,
        ground=model.ground.init(params.ground),
        target=jnp.zeros((model.n_joints,), d.qpos.dtype),
    )


def command(params: SimParams, t):
    """The gait (or command table) joint targets at time t."""
    if params.table is not None:
        return table_targets(params.table, t)
    return joint_targets(params.gait, t)


def step(model: Model, params: SimParams, state: SimState) -> tuple[SimState, StepOutput]:
    """One integrator step: (state at t_{n+1}, output of t_n)."""
    return advance(robot_model(model, params.robot), model, params, state)


# The step's pieces are jitted on their own so that every program built from one model
# structure in a process (rollouts of any length or log rate, batched, forward- or reverse-mode)
# shares one trace of each: tracing MJX's kinematic tree is most of a rollout's trace time, and
# nested jit caches the traced step (and its vmap / jvp / partial-eval transforms) by the
# pieces' own arguments, which do not include the rollout's length. XLA inlines the calls, so
# the compiled program is the same.
@jax.jit
def _kinematics(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    return mjx.fwd_velocity(m, mjx.fwd_position(m, d))


@jax.jit
def _dynamics(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    d = mjx.fwd_actuation(m, d)
    d = mjx.fwd_acceleration(m, d)
    # no constraints: q̈ = (M + h·D)⁻¹ f_smooth, the implicit-damping Euler acceleration, as
    # the model's armature holds h·D (robot.fold_damping) and the integrator's own damping
    # step (a second factorisation) is off
    return d.replace(qacc=d.qacc_smooth)


@partial(jax.jit, static_argnames=("ground", "dt"))
def _ground_step(ground, params, state, kin: Kinematics, shape: LinkShape, dt: float):
    return ground.step(params, state, kin, shape, dt)


def advance(m: mjx.Model, model: Model, params: SimParams, state: SimState):
    """:func:`step` with the robot parameters already applied to the MJX model ``m`` (a rollout
    applies them once, outside its loop)."""
    if model.dynamics == "chain":
        kinematics_fn, dynamics_fn = chain.kinematics_jit, chain.dynamics_jit
    else:
        kinematics_fn, dynamics_fn = _kinematics, _dynamics
    d = kinematics_fn(m, state.data)
    kin = kinematics(model, d)
    shape = link_shape(model, params.robot, d.qpos.dtype)
    out, ground = _ground_step(model.ground, params.ground, state.ground, kin, shape, model.dt)
    b = np.asarray(model.link_body)
    xfrc = d.xfrc_applied.at[b].set(out.wrench.astype(d.qpos.dtype))
    cmd = command(params, d.time).astype(d.qpos.dtype)
    dmax = params.robot.speed_limit.astype(d.qpos.dtype) * model.dt
    target = state.target + jnp.clip(cmd - state.target, -dmax, dmax)
    d = dynamics_fn(m, d.replace(xfrc_applied=xfrc, ctrl=target))
    d_now = d
    d = mjx.euler(m, d)
    return SimState(data=d, ground=ground, target=target), StepOutput(ground=out, data=d_now)


def _sample(m: mjx.Model, model: Model, d: mjx.Data, out: TerrainOutput, peak) -> Log:
    b = np.asarray(model.link_body)
    mass = m.body_mass[b]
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


def rollout(
    model: Model, params: SimParams, state: SimState, checkpoint: bool | str = False
) -> tuple[SimState, Log]:
    """Run ``model.n_steps``; returns (final state, Log). Sample k is the state at the start of
    log interval k (step k·log_every) with the ground output of that step; ``peak_normal`` is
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
    compile time). Not jitted here: ``jax.jit(rollout, static_argnames="checkpoint")``.
    """
    if checkpoint not in (False, True, "sqrt"):
        raise ValueError(f"checkpoint must be False, True or 'sqrt', got {checkpoint!r}")
    m = robot_model(model, params.robot)
    step = _remat_step(m, model, params)
    if checkpoint is False:
        return _rollout_flat(model, step, state)
    interval = _interval_fn(model, step)
    if checkpoint is True:
        interval = jax.checkpoint(interval, prevent_cse=False)
        return jax.lax.scan(interval, state, None, length=model.n_log)
    n = model.n_log
    seg = segment_length(n)

    @partial(jax.checkpoint, prevent_cse=False)
    def segment(st, _):
        return jax.lax.scan(interval, st, None, length=seg)

    final, log = jax.lax.scan(segment, state, None, length=n // seg)
    return final, jax.tree.map(lambda x: x.reshape((n,) + x.shape[2:]), log)


def _remat_step(m: mjx.Model, model: Model, params: SimParams):
    """``state -> (next state, sample of its start)`` (``peak_normal``: this step's normal
    force), rematerialised in reverse mode (inside a scan, so no ``prevent_cse`` barrier)."""

    def step_sample(st):
        new, o = advance(m, model, params, st)
        return new, _sample(m, model, o.data, o.ground, o.ground.normal_force)

    return jax.checkpoint(step_sample, prevent_cse=False)


def _rollout_flat(model: Model, step, state: SimState):
    L = model.log_every
    spec = jax.eval_shape(step, state)[1]
    log0 = jax.tree.map(lambda x: jnp.zeros((model.n_log,) + x.shape, x.dtype), spec)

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
    (final, log, _), _ = jax.lax.scan(body, (state, log0, peak0), jnp.arange(model.n_steps))
    return final, log


def _interval_fn(model: Model, step):
    """scan body ``(state, _) -> (state after log_every steps, sample at its start)``.

    One step body per interval (the sample of the first step is selected into the carry),
    so the program holds the MJX step once per loop level rather than twice."""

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
        (new, sample), _ = jax.lax.scan(body, (st, sample0), jnp.arange(model.log_every))
        return new, sample

    return interval


#: ``rollout`` jitted once for the process: programs are cached by the model's structure
rollout_jit = jax.jit(rollout, static_argnames="checkpoint")


def segment_length(n: int) -> int:
    """The divisor of n closest to √n (segments of the ``"sqrt"`` checkpoint schedule)."""
    divs = [d for d in range(1, n + 1) if n % d == 0]
    return min(divs, key=lambda d: (abs(d - n**0.5), d))

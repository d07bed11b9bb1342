"""cobrax.chain, the serial-chain forward pass, against MuJoCo C (the slow obvious reference) on
the 12-link robot: every field it fills and the mass matrix at random states with random robot
parameters, and one Euler step; a rigid-ground rollout with ``robot.dynamics=chain`` against the
MJX dynamics' stored rollout; models that are not a serial chain are refused. One compiled
forward program serves the MuJoCo checks (float64)."""

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from cobrax import chain
from cobrax import rollout as ro
from cobrax.config import ConfigError, load_config
from cobrax.robot import RobotConfig, build_robot, fold_damping
from cobrax.simulate import make_simulation

KIN_FIELDS = (
    "qpos",
    "xpos",
    "xquat",
    "xmat",
    "xipos",
    "ximat",
    "xanchor",
    "xaxis",
    "geom_xpos",
    "geom_xmat",
    "subtree_com",
    "cdof",
    "cvel",
    "cdof_dot",
    "qfrc_passive",
    "qfrc_bias",
    "actuator_length",
)
DYN_FIELDS = ("actuator_force", "qfrc_actuator", "qfrc_smooth", "qacc_smooth", "qacc")


@jax.jit
def _forward(m, d):
    """(data after kinematics and dynamics, mass matrix, data after one Euler step)"""
    kin = chain.kinematics(m, d)
    dyn = chain.dynamics(m, kin)
    return dyn, chain.mass_matrix(m, kin), mjx.euler(m, dyn)


def _random_state(mj: mujoco.MjModel, rng) -> mujoco.MjData:
    """A random free-joint pose (unit quaternion), joint angles, velocities, controls (beyond the
    torque limit for some joints) and body wrenches."""
    md = mujoco.MjData(mj)
    q = rng.normal(size=4)
    md.qpos[:3] = rng.normal(size=3)
    md.qpos[3:7] = q / np.linalg.norm(q)
    md.qpos[7:] = rng.uniform(-1.5, 1.5, mj.nv - 6)
    md.qvel[:] = rng.normal(size=mj.nv) * 2
    md.ctrl[:] = rng.uniform(-1.5, 1.5, mj.nu)
    md.xfrc_applied[1:] = rng.normal(size=(mj.nbody - 1, 6)) * 5
    return md


def _to_mjx(m: mjx.Model, md: mujoco.MjData) -> mjx.Data:
    return mjx.make_data(m).replace(
        qpos=jnp.asarray(md.qpos),
        qvel=jnp.asarray(md.qvel),
        ctrl=jnp.asarray(md.ctrl),
        xfrc_applied=jnp.asarray(md.xfrc_applied),
    )


def _assert_fields(got: mjx.Data, want: mujoco.MjData, fields, tol=1e-10):
    for k in fields:
        g = np.asarray(getattr(got, k))
        w = np.asarray(getattr(want, k)).reshape(g.shape)
        err = np.max(np.abs(g - w))
        assert err <= tol * max(1.0, np.max(np.abs(w))), (k, err)


def _with_params(model: ro.Model, mj: mujoco.MjModel, rng):
    """Random robot parameters applied as rollout.robot_model applies them (MJX model) and the same
    values written into a copy of the folded MuJoCo model; hinge springs too, so every term of
    the forward pass is exercised."""
    ref = model.ref
    mass, kp, damp, tau = rng.uniform([4.0, 20.0, 0.2, 4.0], [8.0, 40.0, 0.9, 9.0])
    rp = ro.RobotParams(*(jnp.asarray(v, jnp.float64) for v in (mass, kp, damp, tau, 3.1)))
    stiff = rng.uniform(0.5, 2.0, mj.njnt - 1)
    spring = rng.uniform(-0.3, 0.3, mj.nq - 7)
    mx = ro.robot_model(model, rp)
    mx = mx.replace(
        jnt_stiffness=mx.jnt_stiffness.at[1:].set(stiff),
        qpos_spring=mx.qpos_spring.at[7:].set(spring),
    )
    c = fold_damping(mj)  # a copy
    s = mass / float(ref.mass)
    c.body_mass[:] *= s
    c.body_inertia[:] *= s
    c.body_subtreemass[:] *= s
    c.actuator_gainprm[:, 0] = kp
    c.actuator_biasprm[:, 1] = -kp
    c.dof_damping[6:] = damp
    c.dof_armature[6:] += c.opt.timestep * (damp - float(ref.joint_damping))
    c.actuator_forcerange[:] = [-tau, tau]
    c.jnt_stiffness[1:] = stiff
    c.qpos_spring[7:] = spring
    return mx, c


@pytest.fixture(scope="module")
def twelve(x64):
    r = build_robot(RobotConfig(n_links=12))
    return ro.make_model(r, None, 1, 1, dynamics="chain"), r.mj_model


def test_every_filled_field_and_the_mass_matrix_match_mujoco_c(twelve):
    model, mj = twelve
    rng = np.random.default_rng(3)
    saturated = []
    for _ in range(3):
        mx, c = _with_params(model, mj, rng)
        md = _random_state(c, rng)
        got, mass_matrix, _ = _forward(mx, _to_mjx(mx, md))
        mujoco.mj_forward(c, md)
        _assert_fields(got, md, KIN_FIELDS + DYN_FIELDS)
        want = np.zeros((c.nv, c.nv))
        mujoco.mj_fullM(c, md, want)
        np.testing.assert_allclose(np.asarray(mass_matrix), want, rtol=0, atol=1e-12)
        tau = np.asarray(mx.actuator_forcerange)[0, 1]
        saturated += list(np.isclose(np.abs(np.asarray(got.actuator_force)), tau, rtol=1e-12))
        assert np.max(np.abs(md.qacc)) > 1.0
    # the draws reach both branches of the torque limit
    assert any(saturated) and not all(saturated)


def test_one_euler_step_matches_mj_step(twelve):
    m, c = twelve[0].mjx, fold_damping(twelve[1])
    md = _random_state(c, np.random.default_rng(7))
    _, _, nxt = _forward(m, _to_mjx(m, md))
    mujoco.mj_step(c, md)
    np.testing.assert_allclose(np.asarray(nxt.qpos), md.qpos, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(nxt.qvel), md.qvel, rtol=0, atol=1e-10)


# the rollout of tests/test_model.py, whose MJX run is held to tests/data/rollout_reference.npz
# at 1e-9 there: 300 steps of Gait 1 on rigid ground, 12 links, float64
MODEL_SETS = [
    "sim.dtype=float64",
    "sim.duration=0.3",
    "sim.log_rate=100",
    "gait.t_settle=0.05",
    "gait.t_ramp=0.05",
    "gait.freq=1.0",
    "output.plot=false",
]
REFERENCE = os.path.join(os.path.dirname(__file__), "data", "rollout_reference.npz")


def test_rigid_rollout_with_chain_dynamics_matches_mjx(x64):
    cfg = load_config("configs/sidewinding_rigid.yaml", MODEL_SETS + ["robot.dynamics=chain"])
    s = make_simulation(cfg)
    assert s.model.dynamics == "chain" and s.model.n_steps == 300
    log = ro.rollout_jit(s.model, s.params, ro.init(s.model, s.params, s.qpos0))[1]
    ref = np.load(REFERENCE, allow_pickle=False)
    for k in ("xpos", "xquat", "q", "torque", "normal_force"):
        got, want = np.asarray(getattr(log, k)), ref[f"rigid_{k}"]
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9, err_msg=k)
    # the robot moved and touched the ground
    assert np.ptp(ref["rigid_q"], 0).min() > 0.01
    assert np.max(ref["rigid_normal_force"]) > 1.0


BRANCHED = """
<mujoco>
  <option><flag constraint="disable" eulerdamp="disable"/></option>
  <worldbody>
    <body name="link0"><freejoint/><geom size="0.1" mass="1"/>
      <body name="link1"><joint type="hinge"/><geom size="0.1" mass="1"/></body>
      <body name="link2"><joint type="hinge"/><geom size="0.1" mass="1"/></body>
    </body>
  </worldbody>
</mujoco>
"""


def test_models_that_are_not_a_serial_chain_are_refused():
    with pytest.raises(ValueError, match=r"robot.dynamics=chain: .*not one serial chain"):
        chain.check_chain(mujoco.MjModel.from_xml_string(BRANCHED))
    unfolded = build_robot(RobotConfig(n_links=3)).mj_model  # damping not folded
    with pytest.raises(ValueError, match="folded into the armature"):
        chain.check_chain(unfolded)
    ball = BRANCHED.replace(
        '<body name="link2"><joint type="hinge"/>', "<body><joint type='ball'/>"
    )
    with pytest.raises(ValueError, match="one hinge on each later body"):
        chain.check_chain(mujoco.MjModel.from_xml_string(ball))
    chain.check_chain(fold_damping(unfolded))  # the COBRA model itself is accepted


def test_dynamics_config_field_is_validated():
    with pytest.raises(ConfigError, match="robot.dynamics: expected auto, mjx or chain"):
        load_config("configs/sidewinding_rigid.yaml", ["robot.dynamics=warp"])
    assert load_config("configs/sidewinding_rigid.yaml").robot.dynamics == "auto"
    # auto: the chain for COBRA on every backend, MJX for a model that is not a chain
    r = build_robot(RobotConfig(n_links=3))
    assert ro.auto_dynamics(r.mjx_model, "cpu") == "chain"
    assert ro.auto_dynamics(r.mjx_model, "gpu") == "chain"
    assert ro.auto_dynamics(mjx.put_model(mujoco.MjModel.from_xml_string(BRANCHED)), "cpu") == "mjx"
    assert ro.make_model(r, None, 1, 1).dynamics == ro.auto_dynamics(r.mjx_model)

"""The model as an argument (cobrax.rollout): the rollout keeps the numbers of the implementation
that closed the model over, robot parameters are traced (a batch over them equals a loop and
equals models built with those values), jit caches programs by the model's structure, and the
robot parameters are in the calibration registry. (The gradient with respect to the robot
parameters is checked against central differences in tests/test_gradients.py.)"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax import rollout as ro
from cobrax.batch import batched_rollout, make_batch, set_leaf
from cobrax.config import load_config
from cobrax.reparam import available_names, resolve
from cobrax.simulate import make_simulation

SETS = [
    "sim.dtype=float64",
    "sim.duration=0.3",
    "sim.log_rate=100",
    "gait.t_settle=0.05",
    "gait.t_ramp=0.05",
    "gait.freq=1.0",
    "output.plot=false",
]
REFERENCE = os.path.join(os.path.dirname(__file__), "data", "rollout_reference.npz")
RIGID = "configs/sidewinding_rigid.yaml"
SCM = "configs/sidewinding_scm.yaml"


def _sim(config=RIGID, extra=()):
    return make_simulation(load_config(config, SETS + list(extra)))


def _run(s, params=None):
    p = s.params if params is None else params
    return ro.rollout_jit(s.model, p, ro.init(s.model, p, s.qpos0))[1]


def test_rollout_keeps_the_numbers_of_the_closed_over_model():
    """tests/data/rollout_reference.npz was written by the implementation that held the MJX
    model as a compile-time constant. XLA now sees the model's fields as traced values and
    fuses differently, so the match is to rounding (measured: 2e-15 m in positions after 300
    steps), not bit for bit."""
    ref = np.load(REFERENCE, allow_pickle=False)
    # MJX's dynamics (the GPU default; on the CPU auto picks the chain's, which test_chain.py
    # checks against the same reference)
    log = _run(_sim(extra=["robot.dynamics=mjx"]))
    for k in ("xpos", "xquat", "q", "torque", "normal_force"):
        got, want = np.asarray(getattr(log, k)), ref[f"rigid_{k}"]
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9, err_msg=k)


def test_batch_over_robot_parameters_equals_loop_and_built_models():
    s = _sim()
    mass, kp, damping = [4.5, 6.0, 7.5], [24.0, 30.0, 40.0], [0.3, 0.5, 0.8]
    vals = {"robot.mass": mass, "robot.kp": kp, "robot.joint_damping": damping}
    params, axes = make_batch(s.params, vals)
    _, blog = jax.jit(lambda p: batched_rollout(s.model, p, axes, s.qpos0))(params)
    size = ro.rollout_jit._cache_size()
    for i in range(3):
        p = s.params
        for k, v in vals.items():
            p = set_leaf(p, k, jnp.asarray(v[i], jnp.float64))
        loop = _run(s, p)
        np.testing.assert_allclose(blog.xpos[i], loop.xpos, rtol=0, atol=1e-12)
        # the same robot built from the config: MJCF masses and inertias at 10 digits
        built = _run(
            _sim(
                extra=[
                    f"robot.mass={mass[i]}",
                    f"robot.kp={kp[i]}",
                    f"robot.joint_damping={damping[i]}",
                ]
            )  # fmt: skip
        )
        np.testing.assert_allclose(loop.xpos, built.xpos, rtol=0, atol=1e-8)
        np.testing.assert_allclose(loop.torque, built.torque, rtol=0, atol=1e-6)
    # the parameters change the motion (the check above is not vacuous)
    assert np.max(np.abs(blog.xpos[0] - blog.xpos[2])) > 1e-3
    # equal configs give models of one structure: every rollout above used one program
    assert ro.rollout_jit._cache_size() - size <= 1


def test_robot_parameters_are_in_the_calibration_registry():
    s = make_simulation(load_config(RIGID, ["output.plot=false"]))
    names = available_names(s.params)
    assert {"mass", "kp", "joint_damping", "torque_limit", "speed_limit", "mu_s"} <= set(names)
    pset = resolve("mass,mu_s", s.params)
    assert pset.paths == (("robot", "mass"), ("ground", "mu_s"))
    np.testing.assert_allclose(pset.get(s.params), [6.0, float(s.params.ground.mu_s)])
    p = pset.apply(s.params, np.asarray([7.0, 0.4]))
    assert float(p.robot.mass) == 7.0 and abs(float(p.ground.mu_s) - 0.4) < 1e-6
    # ground params alone have no robot section: the error says so and lists what there is
    with pytest.raises(ValueError, match="no robot section.*mu_s"):
        resolve("mass", s.params.ground)
    # one name, one quantity: 'k' is SCM's Janosi modulus only; the rigid law's stiffness, a
    # field also called k, is 'k_rigid'
    assert resolve("k_rigid", s.params).paths == (("ground", "k"),)
    assert resolve("k_rigid", s.params.ground).paths == (("k",),)
    with pytest.raises(ValueError, match="'k'.*does not exist.*k_rigid"):
        resolve("k", s.params)
    scm = make_simulation(load_config(SCM, ["output.plot=false"]))
    assert resolve("k", scm.params).paths == (("ground", "soil", "k"),)
    assert "k_rigid" not in available_names(scm.params)
    # the gait's names, as the gait optimiser's vector uses them
    from cobrax.gait_opt import GaitBounds

    assert resolve(",".join(GaitBounds.NAMES), s.params).paths == tuple(
        ("gait", n) for n in ("amp_pitch", "amp_yaw", "phase_step", "freq")
    )
    b = GaitBounds()
    g = b.to_gait(s.params.gait, b.from_gait(s.params.gait))
    for n in GaitBounds.NAMES:
        np.testing.assert_allclose(getattr(g, n), getattr(s.params.gait, n), rtol=1e-6)


def test_public_api_resolves():
    import cobrax

    for name in cobrax.__all__:
        assert getattr(cobrax, name) is not None, name
    # the submodules keep their names (no function shadows them)
    assert cobrax.rollout.rollout is cobrax.rollout_jit.__wrapped__
    assert cobrax.calibrate.calibrate and cobrax.simulate.simulate


def test_cli_params_lists_the_registry(capsys):
    import json

    from cobrax.cli import main

    assert main(["params"]) == 0
    out = capsys.readouterr().out
    assert "kphi" in out and "joint_damping" in out and "logit" in out
    assert main(["params", RIGID, "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["mass"]["path"] == "robot.mass" and rows["mu_s"]["path"] == "ground.mu_s"
    assert "kphi" not in rows  # rigid ground has no soil

"""The COBRA model: MJCF vs URDF, MJX vs MuJoCo C, inertia, export."""

import copy

import mujoco
import numpy as np
import pytest
from mujoco import mjx

from cobrax.robot import (
    RobotConfig,
    build_robot,
    capsule_inertia,
    export_model,
    fold_damping,
    initial_qpos,
    model_from_config,
    model_from_urdf,
)


def _random_state(m, rng):
    d = mujoco.MjData(m)
    d.qpos[:] = initial_qpos(build_robot(RobotConfig(), m), (0.1, -0.2, 0.3), 0.4)
    d.qpos[7:] = rng.uniform(-0.8, 0.8, m.nq - 7)
    d.qvel[:] = rng.normal(0, 0.5, m.nv)
    d.ctrl[:] = rng.uniform(-0.5, 0.5, m.nu)
    d.xfrc_applied[1:] = rng.normal(0, 2.0, (m.nbody - 1, 6))
    return d


def test_spec_geometry():
    cfg = RobotConfig()
    m = model_from_config(cfg)
    assert m.nbody - 1 == 12 and m.njnt == 12 and m.nu == 11
    assert np.isclose(m.body_mass.sum(), 6.0)
    axes = m.jnt_axis[1:]
    assert np.all(axes[0::2] == [0, 1, 0]) and np.all(axes[1::2] == [0, 0, 1])
    assert np.allclose(m.actuator_forcerange, [[-10.6, 10.6]] * 11)
    # total length: joint offsets plus the last link
    assert np.isclose(m.body_pos[2:, 0].sum() + cfg.link_length, 1.7)


def test_capsule_inertia_matches_mujoco():
    r, h, mass = 0.04, 0.05, 0.5
    xml = f"""<mujoco><worldbody><body><freejoint/><geom type="capsule" size="{r} {h}"
    mass="{mass}"/></body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    np.testing.assert_allclose(
        np.sort(m.body_inertia[1]), np.sort(capsule_inertia(mass, r, h)), rtol=1e-10
    )


def test_urdf_same_dynamics_as_mjcf(tmp_path):
    cfg = RobotConfig()
    p = tmp_path / "cobra.urdf"
    export_model(cfg, "urdf", str(p))
    m1, m2 = model_from_config(cfg), model_from_urdf(str(p), cfg)
    rng = np.random.default_rng(0)
    d1 = _random_state(m1, rng)
    d2 = mujoco.MjData(m2)
    for f in ("qpos", "qvel", "ctrl", "xfrc_applied"):
        getattr(d2, f)[:] = getattr(d1, f)
    for _ in range(50):
        mujoco.mj_step(m1, d1)
        mujoco.mj_step(m2, d2)
    np.testing.assert_allclose(d2.qpos, d1.qpos, rtol=0, atol=1e-12)
    np.testing.assert_allclose(d2.qvel, d1.qvel, rtol=0, atol=1e-10)


def test_export_mjcf_roundtrip(tmp_path):
    cfg = RobotConfig(n_links=8, length=1.0)
    p = tmp_path / "m.xml"
    export_model(cfg, "mjcf", str(p))
    m = mujoco.MjModel.from_xml_path(str(p))
    assert m.nu == 7
    with pytest.raises(ValueError, match="format"):
        export_model(cfg, "sdf", str(tmp_path / "x"))


def test_mjx_matches_mujoco_c(x64):
    """MJX (float64) vs mj_step on the model the simulator runs (:func:`fold_damping`'s), field by
    field after 100 steps with applied wrenches.

    Tolerance 1e-9: both run the same algorithms in float64; differences are summation order in
    the mass-matrix factorisation and RNE (≈1e-14 per step), grown by the dynamics over 100 steps.
    (MJX's path on the unfolded model is pinned by tests/test_model.py's reference rollout.)
    """
    import jax

    m = fold_damping(model_from_config(RobotConfig()))
    mx = mjx.put_model(m)
    d = _random_state(m, np.random.default_rng(1))
    dx = mjx.put_data(m, d)
    step = jax.jit(mjx.step)
    for _ in range(100):
        mujoco.mj_step(m, d)
        dx = step(mx, dx)
    assert np.abs(d.qvel).max() > 0.1
    for f in ("qpos", "qvel", "qacc", "xpos", "xquat", "actuator_force", "qfrc_bias"):
        np.testing.assert_allclose(
            np.asarray(getattr(dx, f)), getattr(d, f), rtol=1e-9, atol=1e-9, err_msg=f
        )


def test_fold_damping_same_dynamics():
    """The simulator's MJX model folds h·D into the armature (one mass-matrix factorisation per
    step instead of two): MuJoCo C on the folded model follows MuJoCo C on the physical model, with
    its implicit Euler damping, to 1e-9 over 100 steps with applied wrenches and moving joints
    (MJX on the folded model follows MuJoCo C on it: test_mjx_matches_mujoco_c); the physical
    model is left unchanged."""
    m = model_from_config(RobotConfig())
    f = fold_damping(m)
    assert m.dof_damping[6:].min() > 0  # the hinges are damped: the fold changes something
    np.testing.assert_allclose(f.dof_armature, m.dof_armature + m.opt.timestep * m.dof_damping)
    assert not m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    assert f.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    d = _random_state(m, np.random.default_rng(2))
    df = _random_state(f, np.random.default_rng(2))
    for _ in range(100):
        mujoco.mj_step(m, d)
        mujoco.mj_step(f, df)
    assert np.abs(d.qvel).max() > 0.1
    for name in ("qpos", "qvel", "xpos", "xquat"):
        np.testing.assert_allclose(
            getattr(df, name), getattr(d, name), rtol=1e-9, atol=1e-9, err_msg=name
        )
    c = copy.copy(m)
    c.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    with pytest.raises(ValueError, match="constraints disabled"):
        fold_damping(c)

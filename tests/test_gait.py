import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax.gait import (
    CommandTable,
    joint_targets,
    make_gait,
    read_command_csv,
    sample_gait,
    table_targets,
    write_command_csv,
)
from cobrax.robot import RobotConfig

PITCH = RobotConfig().joint_is_pitch()


def test_formula_values():
    g = make_gait(PITCH, amp_pitch_deg=40, amp_yaw_deg=20, freq=0.4, t_settle=2.0, t_ramp=0.0)
    assert np.allclose(joint_targets(g, 1.0), 0.0)  # settling: zero amplitude
    t = 3.3
    q = np.asarray(joint_targets(g, t))
    k = np.arange(11)
    amp = np.where(PITCH, np.deg2rad(40), np.deg2rad(20))
    ref = amp * np.sin(2 * np.pi * 0.4 * (t - 2.0) + k * np.pi / 6)
    np.testing.assert_allclose(q, ref, rtol=1e-5, atol=1e-6)


def test_ramp_is_smooth_and_bounded():
    g = make_gait(PITCH, amp_pitch_deg=60, amp_yaw_deg=30, freq=0.3, t_settle=1.0, t_ramp=2.0)
    ts = jnp.linspace(0, 6, 601)
    q = jax.vmap(lambda t: joint_targets(g, t))(ts)
    assert np.all(np.abs(q) <= np.deg2rad(60) + 1e-6)
    assert np.max(np.abs(np.diff(np.asarray(q), axis=0))) < 0.05


def test_gait_vmappable_and_differentiable():
    g = make_gait(PITCH, amp_pitch_deg=40, amp_yaw_deg=20, freq=0.4, t_settle=0.0, t_ramp=0.0)
    gb = g._replace(freq=jnp.array([0.2, 0.4]))
    axes = g._replace(**{f: None for f in g._fields})._replace(freq=0)
    q = jax.vmap(joint_targets, in_axes=(axes, None))(gb, 1.0)
    assert q.shape == (2, 11)
    dq = jax.grad(lambda a: joint_targets(g._replace(amp_yaw=a), 1.0)[1])(g.amp_yaw)
    np.testing.assert_allclose(dq, np.sin(2 * np.pi * 0.4 + np.pi / 6), rtol=1e-5)


def test_csv_roundtrip(tmp_path):
    g = make_gait(PITCH, amp_pitch_deg=40, amp_yaw_deg=20, freq=0.4)
    tab = sample_gait(g, 4.0, 100.0)
    p = tmp_path / "cmd.csv"
    write_command_csv(str(p), tab)
    back = read_command_csv(str(p), 11)
    np.testing.assert_allclose(back.q, tab.q, atol=1e-6)
    # interpolated table equals the formula at an off-grid time (linear interpolation error)
    np.testing.assert_allclose(table_targets(back, 3.333), joint_targets(g, 3.333), atol=2e-3)


@pytest.mark.parametrize(
    "text, msg",
    [
        ("t,j0\n0,1\n1,2\n", "header must be"),
        (
            "t,"
            + ",".join(f"j{i}" for i in range(11))
            + "\n0"
            + ",0" * 11
            + "\n0"
            + ",0" * 11
            + "\n",
            "not strictly increasing",
        ),
        ("t," + ",".join(f"j{i}" for i in range(11)) + "\n0" + ",0" * 10 + "\n", "expected 12"),
        ("t," + ",".join(f"j{i}" for i in range(11)) + "\n0" + ",x" * 11 + "\n", "non-numeric"),
    ],
)
def test_csv_errors(tmp_path, text, msg):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ValueError, match=msg):
        read_command_csv(str(p), 11)


def test_table_interp_holds_outside():
    tab = CommandTable(t=jnp.array([0.0, 1.0]), q=jnp.array([[0.0, 1.0], [1.0, 3.0]]))
    np.testing.assert_allclose(table_targets(tab, 2.0), [1.0, 3.0])
    np.testing.assert_allclose(table_targets(tab, 0.5), [0.5, 2.0])

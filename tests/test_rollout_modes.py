"""The flat rollout and the checkpointed rollouts (per interval, √ schedule) give the same log."""

import jax
import numpy as np
import pytest

from cobrax.config import load_config
from cobrax.rollout import segment_length
from cobrax.simulate import make_simulation

# A 6-link, 5-joint robot: compile time grows with the number of links (MJX unrolls the body
# tree) and the rollout modes' loop structure does not depend on it.
SMALL = ["robot.n_links=6", "robot.length=0.85", "robot.mass=3.0"]


def test_segment_length():
    assert [segment_length(n) for n in (1, 7, 30, 100, 500, 2500)] == [1, 1, 5, 10, 20, 50]


@pytest.fixture(scope="module")
def flat():
    """The simulation, its initial state and the flat rollout (compiled once for both modes)."""
    s = make_simulation(
        load_config(
            "configs/sidewinding_rigid.yaml",
            SMALL
            + [
                "sim.duration=0.3",
                "sim.log_rate=100",
                "gait.t_settle=0.0",
                "gait.t_ramp=0.1",
                "output.plot=false",
                "sim.dtype=float64",
            ],
        )
    )
    st = s.sim.init(s.params, s.qpos0)
    return s, st, jax.jit(lambda p, x: s.sim.rollout(p, x))(s.params, st)


@pytest.mark.parametrize("mode", [True, "sqrt"])
def test_flat_equals_checkpointed(flat, mode):
    s, st, (f1, a) = flat
    f2, b = jax.jit(lambda p, x: s.sim.rollout(p, x, checkpoint=mode))(s.params, st)
    # the same arithmetic compiled into different loop structures: XLA may fuse and reorder
    # differently, so allow rounding (float64), amplified by the stiff contact and servo gains
    for name in a._fields:
        np.testing.assert_allclose(
            np.asarray(getattr(a, name)),
            np.asarray(getattr(b, name)),
            rtol=1e-9,
            atol=1e-9,
            err_msg=name,
        )
    np.testing.assert_allclose(np.asarray(f1.data.qpos), np.asarray(f2.data.qpos), atol=1e-12)
    # sample k is taken at step k·log_every
    np.testing.assert_allclose(np.asarray(a.t), np.arange(30) * 0.01, atol=1e-6)

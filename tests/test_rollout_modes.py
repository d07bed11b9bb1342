"""The flat rollout and the checkpointed (nested) rollout give the same log."""

import jax
import numpy as np

from cobrax.config import load_config
from cobrax.simulate import make_simulation


def test_flat_equals_checkpointed():
    s = make_simulation(
        load_config(
            "configs/sidewinding_rigid.yaml",
            [
                "sim.duration=0.3",
                "sim.log_rate=100",
                "gait.t_settle=0.0",
                "gait.t_ramp=0.1",
                "output.plot=false",
            ],
        )
    )
    st = s.sim.init(s.params, s.qpos0)
    f1, a = jax.jit(lambda p, x: s.sim.rollout(p, x))(s.params, st)
    f2, b = jax.jit(lambda p, x: s.sim.rollout(p, x, checkpoint=True))(s.params, st)
    # the same float32 arithmetic compiled into two loop structures: XLA may fuse and reorder
    # differently, so allow a few float32 ulps, amplified by the servo gain (kp = 30) in torques
    for name in a._fields:
        np.testing.assert_allclose(
            np.asarray(getattr(a, name)),
            np.asarray(getattr(b, name)),
            rtol=1e-4,
            atol=1e-4,
            err_msg=name,
        )
    np.testing.assert_allclose(np.asarray(f1.data.qpos), np.asarray(f2.data.qpos), atol=1e-6)
    # sample k is taken at step k·log_every
    np.testing.assert_allclose(np.asarray(a.t), np.arange(30) * 0.01, atol=1e-6)

"""Whole-robot rollouts: static equilibrium on compliant ground, vmap = loop, batch errors. (The
rigid equilibrium and the R1 direction checks share the rigid run of test_seed_findings.py.)"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax import rollout as ro
from cobrax.batch import batched_rollout, make_batch, set_leaf
from cobrax.config import load_config
from cobrax.simulate import make_simulation


def _sim(model="rigid", **over):
    sets = [f"terrain.model={model}", "output.plot=false"] + [f"{k}={v}" for k, v in over.items()]
    return make_simulation(load_config("configs/sidewinding_rigid.yaml", sets))


def test_static_equilibrium_compliant():
    s = _sim("compliant", **{"sim.duration": 0.6, "sim.log_rate": 100, "gait.t_settle": 5.0})
    _, log = ro.rollout_jit(s.model, s.params, ro.init(s.model, s.params, s.qpos0))
    total = np.asarray(log.normal_force)[-10:].sum(axis=1)
    np.testing.assert_allclose(total, 6.0 * 9.81, rtol=0.01)


def test_vmap_equals_loop():
    """A batch of 3 worlds (a ground and a gait leaf varied) equals 3 single rollouts. On a 6-link,
    5-joint robot: compile time grows with the number of links (MJX unrolls the body tree) and
    batching does not depend on it."""
    small = {"robot.n_links": 6, "robot.length": 0.85, "robot.mass": 3.0}
    s = _sim(
        **small,
        **{"sim.duration": 0.4, "sim.log_rate": 100, "gait.t_settle": 0.0, "gait.t_ramp": 0.1},
    )
    vals = {
        "ground.mu_s": np.array([0.3, 0.5, 0.8]),
        "gait.amp_yaw": np.deg2rad([10.0, 20.0, 35.0]),
        "ground.k": np.array([5e3, 1e4, 2e4]),
    }
    params, axes = make_batch(s.params, vals)
    _, blog = jax.jit(lambda p: batched_rollout(s.model, p, axes, s.qpos0))(params)
    roll = jax.jit(lambda p, st: ro.rollout(s.model, p, st))
    for i in range(3):
        p = s.params
        for k, v in vals.items():
            p = set_leaf(p, k, jnp.asarray(v[i], jnp.float32))
        _, log = roll(p, ro.init(s.model, p, s.qpos0))
        # identical programs per world; XLA may fuse the batched version differently, so allow
        # float32 rounding-level differences only
        np.testing.assert_allclose(
            np.asarray(blog.xpos[i]), np.asarray(log.xpos), rtol=0, atol=2e-5
        )
        np.testing.assert_allclose(
            np.asarray(blog.normal_force[i]), np.asarray(log.normal_force), rtol=1e-3, atol=2e-2
        )


def test_make_batch_errors():
    s = _sim(**{"sim.duration": 0.1})
    with pytest.raises(ValueError, match="no field 'nope'"):
        make_batch(s.params, {"ground.nope": [1.0, 2.0]})
    with pytest.raises(ValueError, match="different batch sizes"):
        make_batch(s.params, {"ground.k": [1.0, 2.0], "ground.b": [1.0]})

"""Long-horizon derivatives through SCM: with the shear direction regularised
(terrain.scm.slip_eps), the forward-mode derivative of a 2 s sidewinding rollout w.r.t. a gait
parameter matches central finite differences (float64). Without it the tangents grow without
bound after ~1 s (module docstring of cobrax.soil.scm: ~1e4x the FD value at 2 s)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax import rollout as ro
from cobrax.batch import get_leaf, set_leaf
from cobrax.config import load_config
from cobrax.simulate import make_simulation

SCM = (
    "terrain.scm={soil: seed_sand, size: [2.4, 1.2], center: [0.8, 0.3], spacing: 0.04, "
    "window: 8, slip_eps: 0.01, bulldozing: {enabled: false}}"
)


@pytest.mark.run_bound  # three 2 s float64 SCM rollouts, tangents: 29 s optimised, 51 at level 0
def test_forward_derivative_over_2s_matches_fd(x64):
    sets = [SCM, "gait.t_settle=0.1", "gait.t_ramp=0.2", "sim.duration=2.0", "sim.log_rate=50",
            "sim.dtype=float64", "output.plot=false"]  # fmt: skip
    s = make_simulation(load_config("configs/sidewinding_scm.yaml", sets))
    assert s.model.ground.slip_eps == 0.01

    def lateral(a):
        p = set_leaf(s.params, "gait.amp_yaw", a)
        _, log = ro.rollout(s.model, p, ro.init(s.model, p, s.qpos0))
        return log.xpos[-1, 0, 1] - log.xpos[0, 0, 1]

    a0 = jnp.asarray(get_leaf(s.params, "gait.amp_yaw"))
    eps = 1e-7  # the loss is piecewise smooth (nodes enter/leave footprints): a small step
    # one compiled single-point jvp, run three times: the derivative at a0 and the primal values
    # at a0 ± eps. (A vmapped batch of the three points is one program too, but XLA:CPU compiled
    # it in 36 s against 26 s for this one, which then runs 3 x 1.8 s.)
    jvp = jax.jit(lambda a: jax.jvp(lateral, (a,), (jnp.ones_like(a),)))
    _, d_ad = jvp(a0)
    d_fd = (jvp(a0 + eps)[0] - jvp(a0 - eps)[0]) / (2 * eps)
    assert np.isfinite(float(d_ad)) and abs(float(d_ad)) < 10.0
    assert float(d_ad) == pytest.approx(float(d_fd), rel=1e-3, abs=1e-4)


def test_slip_eps_must_be_nonnegative():
    with pytest.raises(ValueError, match=r"terrain\.scm\.slip_eps"):
        load_config("configs/sidewinding_scm.yaml", ["terrain.scm.slip_eps=-1"])

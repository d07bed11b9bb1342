"""jax.grad through a 2000-step rollout vs central finite differences (float64)."""

import jax
import jax.numpy as jnp
import numpy as np

from cobrax.batch import get_leaf, set_leaf
from cobrax.config import load_config
from cobrax.simulate import make_simulation


def test_grad_matches_finite_differences(x64):
    """d(final head x + y)/dθ for contact (μ, k_n, d_t) and gait (A_yaw, f) parameters, compliant
    ground, 2000 steps (0.2 s settle, 0.3 s ramp, 1.5 s of sidewinding). Central differences with a
    relative step 1e-5; float64 makes their truncation and rounding error ~1e-7 relative, and the
    tolerance 2e-3 leaves room for the non-smooth stick/slip switches the trajectory crosses."""
    s = make_simulation(
        load_config(
            "configs/sidewinding_compliant.yaml",
            [
                "sim.dtype=float64",
                "sim.duration=2.0",
                "sim.log_rate=100",
                "gait.t_settle=0.2",
                "gait.t_ramp=0.3",
                "output.plot=false",
            ],
        )
    )
    assert s.sim.n_steps == 2000
    names = ["ground.mu", "ground.k_n", "ground.d_t", "gait.amp_yaw", "gait.freq"]
    base = s.params

    def loss(theta):
        p = base
        for n, v in zip(names, theta):
            p = set_leaf(p, n, v)
        _, log = s.sim.rollout(p, s.sim.init(p, s.qpos0))
        return log.xpos[-1, 0, 0] + log.xpos[-1, 0, 1]

    theta0 = jnp.stack([jnp.asarray(get_leaf(base, n), jnp.float64) for n in names])
    f = jax.jit(loss)
    g = np.asarray(jax.jit(jax.grad(loss))(theta0))
    assert np.all(np.isfinite(g))
    fd = np.zeros(len(names))
    for i in range(len(names)):
        h = 1e-5 * abs(float(theta0[i]))
        e = jnp.zeros(len(names)).at[i].set(h)
        fd[i] = (float(f(theta0 + e)) - float(f(theta0 - e))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=2e-3, atol=1e-9 * np.abs(fd).max())
    assert np.all(np.abs(fd) > 0)  # every parameter matters over this horizon

"""jax.grad through whole-robot rollouts vs central finite differences (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax import rollout as ro
from cobrax.batch import get_leaf, set_leaf
from cobrax.config import load_config
from cobrax.simulate import make_simulation


def _check(config, duration, names, rel_step, rtol, fd_on_grad_program=False):
    """jax.grad of d(final head x + y) vs central differences. The 2P difference points are one
    vmapped forward rollout (one extra compile, one batched run), or, with
    ``fd_on_grad_program``, the values of the compiled value_and_grad program itself run at
    each point (no second compile: cheaper when the reverse pass is short)."""
    s = make_simulation(
        load_config(
            config,
            [
                "sim.dtype=float64",
                f"sim.duration={duration}",
                "sim.log_rate=100",
                "gait.t_settle=0.2",
                "gait.t_ramp=0.3",
                "output.plot=false",
            ],
        )
    )
    base = s.params

    def loss(theta):
        p = base
        for n, v in zip(names, theta):
            p = set_leaf(p, n, v)
        _, log = ro.rollout(s.model, p, ro.init(s.model, p, s.qpos0))
        return log.xpos[-1, 0, 0] + log.xpos[-1, 0, 1]

    theta0 = jnp.stack([jnp.asarray(get_leaf(base, n), jnp.float64) for n in names])
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    g = np.asarray(value_and_grad(theta0)[1])
    assert np.all(np.isfinite(g))
    h = rel_step * np.abs(np.asarray(theta0))
    E = np.diag(h)
    points = jnp.concatenate([theta0 + E, theta0 - E])
    if fd_on_grad_program:
        vals = np.array([float(value_and_grad(x)[0]) for x in points])
    else:
        vals = np.asarray(jax.jit(jax.vmap(loss))(points))
    fd = (vals[: len(names)] - vals[len(names) :]) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=rtol)
    assert np.all(np.abs(fd) > 0)  # every parameter matters over this horizon
    return s


@pytest.mark.slow
def test_grad_rigid_2000_steps(x64):
    """d(final head x + y)/dθ for contact (μ_s, k, b), gait (A_yaw, f) and robot (mass, servo
    gain, joint damping) parameters over 2000
    steps (0.2 s settle, 0.3 s ramp, 1.5 s of sidewinding) on the rigid law, whose regularised
    friction and smooth-step normal force are C1 along the trajectory. Relative FD step 1e-6:
    float64 truncation and rounding error ≈1e-9 relative; measured agreement 1e-7 to 1.4e-5
    (μ_s, whose effect is smallest), tolerance 1e-4."""
    s = _check(
        "configs/sidewinding_rigid.yaml",
        2.0,
        [
            "ground.mu_s",
            "ground.k",
            "ground.b",
            "gait.amp_yaw",
            "gait.freq",
            "robot.mass",
            "robot.kp",
            "robot.joint_damping",
        ],  # fmt: skip
        1e-6,
        1e-4,
    )
    assert s.model.n_steps == 2000


def test_grad_compliant(x64):
    """The compliant law switches discontinuously between stick and slip (f_T jumps from the
    spring proposal to the Coulomb value), so its rollout is piecewise smooth: jax.grad is the
    derivative of the branch sequence taken. It matches central differences whose step (1e-6
    relative) is small enough not to cross a switch; at 1e-4 the difference quotient jumps
    (measured: 0.0616 vs 0.00127 for μ), which is the discontinuity, not a gradient bug.
    The 8 difference points run on the compiled value_and_grad program (0.5 s horizon: 8 x 0.4 s
    instead of an 11 s compile of the vmapped forward)."""
    _check(
        "configs/sidewinding_compliant.yaml",
        0.5,
        ["ground.mu", "ground.k_n", "ground.d_t", "gait.amp_yaw"],
        1e-6,
        1e-4,
        fd_on_grad_program=True,
    )


@pytest.mark.parametrize("terrain", ["rigid", "compliant"])
def test_grad_of_a_step_from_rest_is_finite(terrain):
    """At exact rest (t = 0, zero tangential velocity) the slip speed |u_t| is at its
    non-differentiable point; its gradient must be finite for every ground parameter, the
    surface normal included (a plain sqrt gave NaN there)."""
    from cobrax.bench import simulation_for

    s = simulation_for(terrain, 0.01)
    st = ro.init(s.model, s.params, s.qpos0)

    def f(ground):
        _, out = ro.step(s.model, s.params._replace(ground=ground), st)
        return jnp.sum(out.ground.wrench)

    g = jax.jit(jax.grad(f))(s.params.ground)
    for path, x in jax.tree_util.tree_leaves_with_path(g):
        assert np.all(np.isfinite(np.asarray(x))), jax.tree_util.keystr(path)

"""The flat rollout and the checkpointed rollouts (per interval, √ schedule) give the same log."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax import rollout as ro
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
    st = ro.init(s.model, s.params, s.qpos0)
    return s, st, jax.jit(lambda p, x: ro.rollout(s.model, p, x))(s.params, st)


@pytest.mark.parametrize("mode", [True, "sqrt"])
def test_flat_equals_checkpointed(flat, mode):
    s, st, (f1, a) = flat
    f2, b = jax.jit(lambda p, x: ro.rollout(s.model, p, x, checkpoint=mode))(s.params, st)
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


def _count(jaxpr, name: str) -> int:
    """Occurrences of primitive ``name`` in a jaxpr and all its sub-jaxprs."""
    n = 0
    for e in jaxpr.eqns:
        n += e.primitive.name == name
        for v in e.params.values():
            for sub in v if isinstance(v, tuple | list) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    n += _count(inner, name)
    return n


@pytest.mark.parametrize("mode", [False, True, "sqrt"])
def test_rollout_holds_one_step(flat, mode):
    """Every schedule's program holds the MJX step once (one Cholesky factorisation, of
    M + dt·D: ``robot.fold_damping``), not once per loop level or peeled first step: the step
    is most of the program, so copies multiply compile time."""
    s, st, _ = flat
    one = _count(
        jax.make_jaxpr(lambda p, x: ro.step(s.model, p, x))(s.params, st).jaxpr, "cholesky"
    )
    assert one == 1
    jp = jax.make_jaxpr(lambda p, x: ro.rollout(s.model, p, x, checkpoint=mode))(s.params, st)
    assert _count(jp.jaxpr, "cholesky") == one


def test_sqrt_schedule_gradient_matches_finite_differences():
    """Reverse mode through the √ schedule (segments of log intervals of rematerialised steps:
    every checkpoint level this module has) equals central finite differences of the plain
    forward rollout, float64, for a loss on the log and the final state. (The flat schedule's
    gradient is checked against finite differences in ``test_gradients.py``; ``True`` is the
    √ schedule's inner level.)"""
    s = make_simulation(
        load_config(
            "configs/sidewinding_rigid.yaml",
            SMALL
            + [
                "sim.duration=0.06",
                "sim.log_rate=100",
                "gait.t_settle=0.0",
                "gait.t_ramp=0.05",
                "output.plot=false",
                "sim.dtype=float64",
            ],
        )
    )
    assert s.model.n_log == 6 and segment_length(6) == 2  # √ schedule: 3 segments of 2 intervals
    theta0 = jnp.stack([s.params.ground.mu_s, s.params.ground.k])
    scale = np.abs(np.asarray(theta0))

    def loss(theta, mode):
        p = s.params._replace(ground=s.params.ground._replace(mu_s=theta[0], k=theta[1]))
        final, log = ro.rollout(s.model, p, ro.init(s.model, p, s.qpos0), checkpoint=mode)
        return (
            log.xpos[-1, 0, 0]
            + 1e-3 * jnp.sum(log.peak_normal * jnp.arange(6.0)[:, None])
            + final.data.qvel[0]
        )

    h = 1e-5 * scale
    pts = np.concatenate([np.diag(h), -np.diag(h)]) + np.asarray(theta0)  # (4, 2): ±h per param
    # the difference points run on the gradient's own compiled program (its value is the √
    # schedule's forward rollout, equal to the flat one: test_flat_equals_checkpointed), so the
    # test compiles one program
    value_and_grad = jax.jit(jax.value_and_grad(lambda th: loss(th, "sqrt")))
    vals = np.array([float(value_and_grad(jnp.asarray(x))[0]) for x in pts])
    fd = (vals[:2] - vals[2:]) / (2 * h)
    assert np.all(np.isfinite(fd)) and np.all(fd != 0)
    g = value_and_grad(theta0)[1]
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-5)

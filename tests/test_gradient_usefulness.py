"""The gradient-usefulness measure (cobrax.gradcheck): checked on functions whose answer is known,
then on a short SCM rollout (float64, small grid, one compiled program)."""

import jax.numpy as jnp
import numpy as np
import pytest

from cobrax import gradcheck

# the rough function's ripple: amplitude A and wavelength scale W (f = x + A sin(x / W))
A, W = 1e-4, 1e-4


def _f(x):
    return jnp.stack([x[0] + x[0] ** 3, x[0] + A * jnp.sin(x[0] / W), x[1] * 0.0 + 2.0 * x[1]])


def test_measure_on_known_functions(x64):
    jvp = gradcheck.make_jvp(_f)
    x0 = jnp.zeros(2)
    r = gradcheck.ladder(jvp, x0, jnp.array([1.0, 0.0]))
    steps = r["steps"]
    np.testing.assert_allclose(r["tangent"], [1.0, 1.0 + A / W, 0.0], rtol=1e-12)
    # smooth cubic: CD(h) = 1 + h^2 exactly, within 10 % over the whole ladder
    np.testing.assert_allclose(r["cd"][:, 0], 1.0 + steps**2, rtol=1e-9)
    smooth, rough, flat = gradcheck.agreement(r["tangent"], r["cd"], steps, atol=1e-12)
    assert smooth["range"] == (steps[0], steps[-1])
    assert gradcheck.agrees_on(steps, smooth, 1e-4, 0.05)
    assert smooth["trend_ratio"] == pytest.approx(1.01, rel=1e-9)
    # ripple: CD(h) = 1 + sinc(h / W); agreement within 10 % of the tangent 2 needs
    # sinc(h / W) >= 0.8, i.e. h <= 1.1 W: the steps 1e-6, 1e-5, 1e-4 and no larger one
    assert rough["range"] == (1e-6, 1e-4)
    assert not any(rough["agree"][3:])
    assert not gradcheck.agrees_on(steps, rough, 1e-4, 0.05)
    assert rough["trend"] == pytest.approx(1.0 + A * np.sin(0.1 / W) / 0.1, rel=1e-9)
    assert rough["trend_ratio"] == pytest.approx(0.5, abs=1e-3)
    # a direction the scalar does not depend on: tangent 0 and differences 0 agree (atol)
    assert flat["range"] == (steps[0], steps[-1])
    rough_score = gradcheck.roughness(r["tangent"], r["cd"], steps)
    assert rough_score[0] < 0.01 and rough_score[1] > 0.4


def test_longest_run_and_no_agreement():
    steps = np.array([1e-6, 1e-5, 1e-4, 1e-3, 1e-2])
    cd = np.array([1.0, 3.0, 1.05, 0.95, 1.02])[:, None]
    (res,) = gradcheck.agreement(np.array([1.0]), cd, steps)
    assert res["agree"] == [True, False, True, True, True]
    assert res["range"] == (1e-4, 1e-2)  # the longest run, not the first
    (none,) = gradcheck.agreement(np.array([1.0]), 5.0 + cd, steps)
    assert none["range"] is None and not any(none["agree"])


def test_measure_on_short_scm_rollout(x64):
    """0.3 s of Gait 1 on a small SCM grid: at the smallest step the central differences of the
    lateral head displacement equal the tangent (exact tangents of the simulated function) along
    a direction of soil and gait parameters; one compiled jvp program serves every evaluation."""
    from cobrax.config import load_config
    from cobrax.simulate import make_simulation

    scm = ("terrain.scm={soil: seed_sand, size: [2.4, 1.2], center: [0.8, 0.3], spacing: 0.04, "
           "window: 8, slip_eps: 0.01, bulldozing: {enabled: false}}")  # fmt: skip
    sets = [scm, "gait.t_settle=0.1", "gait.t_ramp=0.2", "sim.duration=0.3", "sim.log_rate=50",
            "sim.dtype=float64", "output.plot=false"]  # fmt: skip
    s = make_simulation(load_config("configs/sidewinding_scm.yaml", sets))
    x0, apply, ns = gradcheck.soil_and_gait(s)
    assert x0.shape == (ns + 4,) and ns == 5

    def f(x):
        xs, flags = gradcheck.head_track(s, apply(x))
        return jnp.stack([xs[-1, 1] - xs[0, 1], flags.astype(xs.dtype)])

    jvp = gradcheck.make_jvp(f)
    steps = (1e-6, 0.1)
    v = np.ones(x0.shape[0]) / np.sqrt(x0.shape[0])  # soil and gait together
    r = gradcheck.ladder(jvp, x0, v, steps)
    assert r["f_plus"][:, 1].max() == 0 and r["f_minus"][:, 1].max() == 0  # stayed on the grid
    (res, _) = gradcheck.agreement(r["tangent"], r["cd"], steps, rtol=1e-3)
    assert np.isfinite(r["tangent"][0]) and abs(r["tangent"][0]) > 1e-6
    assert res["agree"][0], (r["tangent"][0], r["cd"][:, 0])
    assert res["range"][0] == 1e-6

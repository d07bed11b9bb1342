"""Profile-likelihood intervals and the identifiability rule (docs/calibration.md §6–7), on
residuals written in jnp (no rollouts): a linear-Gaussian model (profile = Laplace, exactly), a
two-parameter exponential decay against a brute-force grid profile, and a banana-shaped valley
over many noise seeds, where the Laplace interval undercovers and the profile one does not."""

from collections import namedtuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax.calibrate.uncertainty import (
    DELTA_CHI2_2SIGMA,
    IDENT_FACTOR,
    interval_identifiable,
    prior_range,
    profile_intervals,
)
from cobrax.reparam import resolve


@pytest.fixture(scope="module", autouse=True)
def x64():
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", old)


def batched_jac(res, data):
    """jac(U (B, P), fit (B,)) of ``res(u, d)`` with per-fit data rows ``data`` (F, ...)."""

    def one(u, d):
        return res(u, d), jax.jacfwd(res)(u, d)

    f = jax.jit(jax.vmap(one))
    return lambda U, fit: f(jnp.asarray(U), jnp.asarray(data)[np.asarray(fit)])


def test_linear_gaussian_profile_is_the_exact_interval():
    """r = X u − y: the profile of u_j is quadratic, its 2σ bounds û_j ± 2√(σ²(XᵀX)⁻¹_jj)."""
    rng = np.random.default_rng(3)
    n, p = 40, 3
    X = rng.normal(size=(n, p)) @ np.array([[1, 0.9, 0], [0, 0.4, 0.3], [0, 0, 1.0]])
    ys = X @ np.array([0.5, -1.0, 2.0]) + 0.1 * rng.normal(size=(2, n))
    jac = batched_jac(lambda u, y: jnp.asarray(X) @ u - y, ys)
    u_hat = np.stack([np.linalg.lstsq(X, y, rcond=None)[0] for y in ys])
    r_hat, J_hat = jac(u_hat, np.arange(2))
    s2 = np.sum(np.asarray(r_hat) ** 2, 1) / (n - p)
    prof = profile_intervals(jac, u_hat, r_hat, J_hat, s2)
    half = 2.0 * np.sqrt(s2[:, None] * np.diag(np.linalg.inv(X.T @ X))[None, :])
    want = np.stack([u_hat - half, u_hat + half], -1)
    np.testing.assert_allclose(prof.bound_u, want, rtol=0, atol=1e-9)
    assert prof.converged.all() and not prof.open.any()
    np.testing.assert_allclose(prof.delta_chi2, DELTA_CHI2_2SIGMA, atol=1e-9)
    assert prof.iterations <= 2  # the first step is the exact root; the second confirms it


def test_nonlinear_profile_matches_a_brute_force_grid():
    """y = a·exp(−b x) + noise, u = (log a, log b): the profile of each coordinate against a
    dense 2-D grid (the inner minimum taken over the other axis), σ² estimated."""
    rng = np.random.default_rng(5)
    x = np.linspace(0.0, 3.0, 12)
    y = 2.0 * np.exp(-1.3 * x) + 0.08 * rng.normal(size=x.size)

    def res(u, y):
        return jnp.exp(u[0]) * jnp.exp(-jnp.exp(u[1]) * jnp.asarray(x)) - y

    jac = batched_jac(res, y[None])
    u_hat = np.array([[np.log(1.5), np.log(1.0)]])
    for _ in range(25):  # Gauss-Newton to the estimate
        r, J = (np.asarray(a)[0] for a in jac(u_hat, [0]))
        u_hat = u_hat - np.linalg.lstsq(J, r, rcond=None)[0]
    r_hat, J_hat = jac(u_hat, [0])
    s2 = float(np.sum(np.asarray(r_hat) ** 2) / (x.size - 2))
    prof = profile_intervals(jac, u_hat, r_hat, J_hat, s2, tol=0.01)
    assert prof.converged.all() and prof.min_delta_chi2[0] > -1e-6
    # brute force
    g0 = u_hat[0, 0] + np.linspace(-0.6, 0.6, 901)
    g1 = u_hat[0, 1] + np.linspace(-1.2, 1.2, 901)
    pred = np.exp(g0)[:, None, None] * np.exp(-np.exp(g1)[None, :, None] * x)
    chi = np.sum((pred - y) ** 2, -1) / s2
    chi -= np.sum(np.asarray(r_hat) ** 2) / s2
    for j, prof_j in enumerate([chi.min(1), chi.min(0)]):
        grid = (g0, g1)[j]
        k = int(np.argmin(prof_j))
        lo = np.interp(4.0, prof_j[k::-1], grid[k::-1])  # descending side: increasing values
        hi = np.interp(4.0, prof_j[k:], grid[k:])
        width = hi - lo
        np.testing.assert_allclose(prof.bound_u[0, j], [lo, hi], atol=2e-3 * width)


def test_banana_valley_profile_covers_where_laplace_does_not():
    """r = ((a − y₁)/σ₁, (b + a² − y₂)/σ₂), σ₂ ≪ σ₁, truth a = 1.5, b = 0: the data fix
    b + a² and a only loosely, so b's valley is a parabola. 400 noise seeds fitted at once; the
    truth's b inside the 2σ interval: the Laplace one misses whenever ŷ₁ < 1.5 − 1.39σ₁ or
    ŷ₁ > 1.5 + 2.6σ₁ (≈ 9 %), the profile one is an exact pivot here (95.4 %)."""
    s1, s2_, a0 = 0.5, 0.05, 1.5
    rng = np.random.default_rng(11)
    F = 400
    ys = np.stack([a0 + s1 * rng.normal(size=F), a0**2 + s2_ * rng.normal(size=F)], 1)

    def res(u, y):
        return jnp.stack([(u[0] - y[0]) / s1, (u[1] + u[0] ** 2 - y[1]) / s2_])

    jac = batched_jac(res, ys)
    u_hat = np.stack([ys[:, 0], ys[:, 1] - ys[:, 0] ** 2], 1)  # the exact fits (r = 0)
    r_hat, J_hat = jac(u_hat, np.arange(F))
    prof = profile_intervals(jac, u_hat, r_hat, J_hat, 1.0, steps=30)  # σ given: r in σ units
    assert prof.converged.mean() > 0.95
    A = np.einsum("fnp,fnk->fpk", J_hat, J_hat)
    half = 2.0 * np.sqrt(np.linalg.inv(A)[:, 1, 1])
    laplace = np.mean(np.abs(u_hat[:, 1]) <= half)
    profile = np.mean((prof.bound_u[:, 1, 0] <= 0.0) & (prof.bound_u[:, 1, 1] >= 0.0))
    assert laplace < 0.93, laplace
    assert abs(profile - 0.954) < 0.02, profile
    # a (linear in the data) is covered the same by both
    cov_a = np.mean((prof.bound_u[:, 0, 0] <= a0) & (prof.bound_u[:, 0, 1] >= a0))
    assert abs(cov_a - np.mean(np.abs(u_hat[:, 0] - a0) <= 2 * s1)) < 0.01


def test_open_side_is_reported_open():
    """A residual that flattens out: r = (tanh(u) − y)/σ; with y near 1 the upper Δχ² never
    reaches 4, so that side is open at the search span."""
    jac = batched_jac(lambda u, y: jnp.stack([(jnp.tanh(u[0]) - y[0]) / 0.05]), np.array([[0.97]]))
    u_hat = np.array([[np.arctanh(0.97)]])
    r_hat, J_hat = jac(u_hat, [0])
    prof = profile_intervals(jac, u_hat, r_hat, J_hat, 1.0, span=4.0)
    assert prof.open[0, 0, 1] and not prof.open[0, 0, 0]
    assert prof.bound_u[0, 0, 1] == pytest.approx(u_hat[0, 0] + 4.0)
    assert np.tanh(prof.bound_u[0, 0, 0]) == pytest.approx(0.97 - 2 * 0.05, abs=1e-3)


def test_identifiability_rule():
    """Identifiable iff the interval is finite and IDENT_FACTOR times narrower than the prior
    range: log θ widths for log parameters, θ widths for logit ones."""
    Soil = namedtuple("Soil", ["K_phi", "n"])
    pset = resolve("kphi,n", Soil(np.float64(8e5), np.float64(1.0)))
    nominal = np.array([8.0e5, 1.0])
    prior = prior_range(pset, nominal, init_spread=3.0)
    np.testing.assert_allclose(prior, [[8e5 / 3, 8e5 * 3], [0.1, 2.0]])
    assert prior_range(pset, nominal, {"kphi": (1e5, 1e6)})[0].tolist() == [1e5, 1e6]
    tr = [s.transform for s in pset.specs]
    # log width of the prior: log 9 = 2.197; a factor-1.2 interval (width 0.182) is 12x narrower
    ok, ratio = interval_identifiable([[1e5, 1.2e5], [0.6, 0.7]], prior, tr)
    assert ok.tolist() == [True, True] and ratio[0] == pytest.approx(np.log(9) / np.log(1.2))
    assert ratio[1] == pytest.approx(1.9 / 0.1)
    # a factor-1.3 interval (8.4x) and an n interval 0.2 wide (9.5x) are not
    ok, _ = interval_identifiable([[1e5, 1.3e5], [0.5, 0.7]], prior, tr)
    assert ok.tolist() == [False, False]
    # overridable factor; infinite or zero-based intervals are never identifiable
    ok, _ = interval_identifiable([[1e5, 1.3e5], [0.5, 0.7]], prior, tr, factor=5.0)
    assert ok.tolist() == [True, True]
    ok, ratio = interval_identifiable([[1e5, np.inf], [0.0, 0.05]], prior, tr)
    assert ok.tolist() == [False, True] and ratio[0] == 0.0
    ok, _ = interval_identifiable([[0.0, 1e5], [0.6, 0.6]], prior, tr)
    assert ok.tolist() == [False, True]  # log interval reaching 0; a point interval
    assert IDENT_FACTOR == 10.0

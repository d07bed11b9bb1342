"""Profile-likelihood intervals and the identifiability rule (docs/calibration.md §6–7), on
residuals written in jnp (no rollouts): a linear-Gaussian model (profile = Laplace, exactly), a
two-parameter exponential decay against a brute-force grid profile, and a banana-shaped valley
over many noise seeds, where the Laplace interval undercovers and the profile one does not."""

import math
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


# ---- the parametric bootstrap (cobrax.calibrate.bootstrap)


def _block(kind, y, scale):
    from cobrax.calibrate.programs import BlockData

    z = jnp.zeros((0,), jnp.int32)
    return BlockData(z, jnp.zeros((0,)), z, jnp.asarray(y), jnp.asarray(scale), z, kind)


def test_replicate_ys_adds_the_fitted_residual_and_noise_to_each_block_kind():
    """y* = y + (r̂ + σ̂ z)/scale on the fitted entries, block by block in the residual's order:
    a head block's fitted columns (xy here; z kept as recorded), a servo block's angle rows then
    torque rows, a scan's heights; against a NumPy loop over the entries."""
    from cobrax.calibrate.bootstrap import block_sizes, replicate_ys, with_ys
    from cobrax.calibrate.programs import Group

    rng = np.random.default_rng(2)
    M, Q, B, s2 = 5, 4, 3, 0.25
    head = _block("head", rng.normal(size=(M, 3)), 2.0)
    servo = _block("servo", rng.normal(size=(M, 2)), np.array([4.0, 0.5]))
    scan = _block("scan", rng.normal(size=Q), 10.0)
    data = [
        Group(None, None, None, (head, servo), (0,), True),
        Group(None, None, None, (scan,), (0,), False),
    ]
    comps = (0, 1)
    assert block_sizes(data, comps) == [2 * M, 2 * M, Q]
    r_hat = rng.normal(size=4 * M + Q)
    ys = replicate_ys(data, r_hat, s2, comps, B, seed=9)
    z = np.random.default_rng(9)
    noise = [z.standard_normal((B, m)) for m in (2 * M, 2 * M, Q)]
    for b in range(B):
        want_h = np.array(head.y)
        for i in range(M):
            for c in range(2):
                want_h[i, c] += (r_hat[2 * i + c] + 0.5 * noise[0][b, 2 * i + c]) / 2.0
        np.testing.assert_allclose(ys[0][b], want_h, rtol=1e-12)
        want_s = np.array(servo.y)
        for i in range(M):
            want_s[i, 0] += (r_hat[2 * M + i] + 0.5 * noise[1][b, i]) / 4.0
            want_s[i, 1] += (r_hat[3 * M + i] + 0.5 * noise[1][b, M + i]) / 0.5
        np.testing.assert_allclose(ys[1][b], want_s, rtol=1e-12)
        want_q = np.array(scan.y) + (r_hat[4 * M :] + 0.5 * noise[2][b]) / 10.0
        np.testing.assert_allclose(ys[2][b], want_q, rtol=1e-12)
    swapped = with_ys(data, [y[0] for y in ys])
    np.testing.assert_array_equal(swapped[1].blocks[0].y, ys[2][0])
    with pytest.raises(ValueError, match="residual of"):
        replicate_ys(data, r_hat[:-1], s2, comps, B, seed=9)
    with pytest.raises(ValueError, match="variance"):
        replicate_ys(data, r_hat, float("nan"), comps, B, seed=9)


def test_t_factor_is_the_two_sigma_student_quantile():
    from cobrax.calibrate.bootstrap import t_factor

    assert t_factor(10_000) == pytest.approx(2.0, abs=2e-3)
    for n in (3, 8, 20):  # the Student-t CDF at the factor, by quadrature of its density
        nu, f = n - 1, t_factor(n)
        x = np.linspace(-400.0, f, 400_001)
        c = math.exp(math.lgamma((nu + 1) / 2) - math.lgamma(nu / 2)) / math.sqrt(nu * math.pi)
        cdf = np.trapezoid(c * (1 + x * x / nu) ** (-(nu + 1) / 2), x)
        assert cdf == pytest.approx(0.9772499, abs=2e-5), (n, f, cdf)
    assert t_factor(3) > t_factor(8) > t_factor(32) > 2.0


def _bootstrap_toy(res, u_hat, y_fit, scale, B, seed, u0):
    """The bootstrap of a fit of ``res(u, y)`` (residual in σ units, σ² = 1) by refit: B
    replicates y_fit + z/scale per fit, all fits' replicates in one batch from ``u0``."""
    from cobrax.calibrate.bootstrap import refit

    F, P = u_hat.shape
    z = np.random.default_rng(seed).standard_normal((F, B, y_fit.shape[1]))
    Y = (y_fit[:, None] + z / scale).reshape(F * B, -1)
    f = jax.jit(jax.vmap(lambda u, y: (res(u, y), jax.jacfwd(res)(u, y))))

    def jac_rows(U):
        r, J = f(jnp.asarray(U), jnp.asarray(Y))
        return r, J, np.zeros((U.shape[0], 1), bool)

    U0 = jnp.asarray(np.repeat(np.asarray(u0, np.float64)[None], F * B, 0))
    u, L, flagged, _ = refit(jac_rows, U0, 60, 1e-10, dof=None)
    assert np.isfinite(L).all() and not flagged.any()
    return u.reshape(F, B, P)


def test_refit_resumes_from_its_saved_state(tmp_path):
    """refit with state_path saves the LM state after every iteration: a run cut off after 3
    iterations and resumed continues from there (no iteration repeated) and ends where an uncut
    run ends; a finished state returns at once; another digest starts again."""
    from cobrax.calibrate.bootstrap import refit

    rng = np.random.default_rng(0)
    X = rng.normal(size=(20, 2))
    Y = X @ np.array([0.7, -1.2]) + 0.1 * rng.normal(size=(4, 20))  # 4 replicates
    f = jax.jit(jax.vmap(lambda u, y: (jnp.tanh(X @ u) - jnp.tanh(y), jax.jacfwd(
        lambda v: jnp.tanh(X @ v) - jnp.tanh(y))(u))))  # fmt: skip
    calls = []

    def jac_rows(U):
        calls.append(1)
        r, J = f(jnp.asarray(U), jnp.asarray(Y))
        return r, J, np.zeros((U.shape[0], 1), bool)

    U0 = jnp.zeros((4, 2))
    u_full, L_full, _, it_full = refit(jac_rows, U0, 12, 1e-12, dof=None)
    assert it_full > 4
    path = str(tmp_path / "bootstrap_fit.npz")
    refit(jac_rows, U0, 3, 1e-12, dof=None, state_path=path, digest="d")
    z = np.load(path, allow_pickle=False)
    assert int(z["it"]) == 3 and not bool(z["done"])
    # the same run with more steps allowed: its history is (steps, B), so a state saved with
    # another number of steps is not this run's and starts again; with the same steps it goes on
    calls.clear()
    u, L, _, it = refit(jac_rows, U0, 12, 1e-12, dof=None, state_path=path, digest="d",
                        resume=True)  # fmt: skip
    assert it == it_full and len(calls) == it_full  # 3-step state: not this run's shape
    calls.clear()
    u2, L2, _, it2 = refit(jac_rows, U0, 12, 1e-12, dof=None, state_path=path, digest="d",
                           resume=True)  # fmt: skip
    assert len(calls) == 0 and it2 == it_full  # finished: returned at once
    np.testing.assert_array_equal(u2, u_full)
    np.testing.assert_array_equal(L2, L_full)
    np.testing.assert_array_equal(u, u_full)
    # cut off: a state of this run's shape after 3 of its 12 iterations
    cut = str(tmp_path / "cut.npz")
    n_seen = []

    def stop_after_3(U):
        if len(n_seen) == 3:
            raise KeyboardInterrupt
        n_seen.append(1)
        return jac_rows(U)

    with pytest.raises(KeyboardInterrupt):
        refit(stop_after_3, U0, 12, 1e-12, dof=None, state_path=cut, digest="d")
    calls.clear()
    u3, L3, _, it3 = refit(jac_rows, U0, 12, 1e-12, dof=None, state_path=cut, digest="d",
                           resume=True)  # fmt: skip
    assert len(calls) == it_full - 3 and it3 == it_full
    np.testing.assert_array_equal(u3, u_full)
    calls.clear()
    refit(jac_rows, U0, 12, 1e-12, dof=None, state_path=cut, digest="other", resume=True)
    assert len(calls) == it_full  # another run's state: from the start


def test_bootstrap_equals_laplace_on_a_linear_gaussian_model():
    """r = X u − y (σ = 1): the replicates' estimates are Gaussian around û with the Laplace
    covariance, so the bootstrap interval û ± t·s tends to û ± 2√((XᵀX)⁻¹_jj)."""
    from cobrax.calibrate.bootstrap import bootstrap_interval

    Soil = namedtuple("Soil", ["K_phi", "n"])
    pset = resolve("kphi,n", Soil(np.float64(8e5), np.float64(1.0)))  # raw: log K_φ, logit n
    rng = np.random.default_rng(4)
    X = rng.normal(size=(30, 2))
    u_true = np.asarray(pset.to_raw(np.array([8e5, 1.0])), np.float64)
    y = X @ u_true + rng.normal(size=30)
    u_hat = np.linalg.lstsq(X, y, rcond=None)[0]
    res = lambda u, yy: jnp.asarray(X) @ u - yy  # noqa: E731
    u_star = _bootstrap_toy(res, u_hat[None], (X @ u_hat)[None], 1.0, 2000, 1, u_hat + 0.3)[0]
    bs = bootstrap_interval(pset, u_hat, u_star, np.ones(len(u_star), bool))
    half = 2.0 * np.sqrt(np.diag(np.linalg.inv(X.T @ X)))
    np.testing.assert_allclose(bs["sd_raw"] * bs["factor"], half, rtol=0.05)
    np.testing.assert_allclose(bs["bias_raw"], 0.0, atol=0.05 * half.max())
    want = np.asarray(pset.to_physical(jnp.asarray(np.stack([u_hat - half, u_hat + half]))))
    np.testing.assert_allclose(bs["interval"], np.sort(want.T, 1), rtol=0.02)
    few = bootstrap_interval(pset, u_hat, u_star[:5], np.array([1, 1, 0, 0, 0], bool))
    assert few["used"] == 2 and few["bias_raw"] is None
    np.testing.assert_array_equal(few["interval"][0], [0.0, np.inf])  # a log parameter's bounds


def test_bootstrap_interval_corrects_the_bias_of_a_procedure_that_stops_short():
    """Replicates that land on average 0.1 raw units from û on one side (a fit that stops
    short toward its start does so in the bootstrap world too): the interval is centred at
    û − bias = 2û − mean(u*), half-width t·sd(u*), in raw units, then mapped to θ."""
    from cobrax.calibrate.bootstrap import bootstrap_interval, t_factor

    Soil = namedtuple("Soil", ["K_phi", "n"])
    pset = resolve("kphi,n", Soil(np.float64(8e5), np.float64(1.0)))
    u_hat = np.asarray(pset.to_raw(np.array([6e4, 0.7])), np.float64)
    rng = np.random.default_rng(8)
    u_star = u_hat + np.array([0.1, -0.05]) + rng.normal(size=(12, 2)) * np.array([0.03, 0.02])
    bs = bootstrap_interval(pset, u_hat, u_star, np.ones(12, bool))
    c = 2 * u_hat - u_star.mean(0)
    s = u_star.std(0, ddof=1)
    np.testing.assert_allclose(bs["center_raw"], c, rtol=1e-12)
    assert bs["factor"] == t_factor(12)
    ends = np.asarray(
        pset.to_physical(jnp.asarray(np.stack([c - bs["factor"] * s, c + bs["factor"] * s])))
    )
    np.testing.assert_allclose(bs["interval"], ends.T, rtol=1e-12)
    # the bias-corrected interval lies on the far side of û from the replicates' mean
    assert bs["interval"][0, 1] < np.exp(u_star[:, 0].mean())

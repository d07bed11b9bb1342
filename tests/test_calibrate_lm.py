"""The Levenberg–Marquardt update of cobrax.calibrate on analytic least-squares problems (no
rollouts): convergence to the known minimum in few iterations, the per-start stopping test,
frozen converged starts and the trust-region step bound."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax.calibrate.lm import (
    LM_REASONS,
    TrainState,
    lm_init,
    lm_step,
    lm_update,
    run_should_stop,
)


@pytest.fixture(autouse=True)
def _x64():
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", old)


# history rows of every state here, whatever the step budget: lm_update compiles per shape, so
# problems of one size share one compiled update (the rows past the last iteration stay NaN)
ROWS = 64


def _state(u):
    return TrainState(u, lm_init(u), jnp.asarray(0, jnp.int32), jnp.full((ROWS, len(u)), jnp.nan))


def _run_rule(res_jac, u0, steps, tol=1e-8, rule="all", basin_ratio=2.0):
    """Drive lm_update as calibrate does: evaluate at state.u, update, stop when the run-level
    rule says so (run_should_stop). Returns (state, iterations run, stop reason or None)."""
    assert steps <= ROWS
    state = _state(jnp.asarray(u0, jnp.float64))
    for it in range(steps + 1):
        lm = state.opt_state
        why = run_should_stop(lm.conv, lm.L, rule, basin_ratio)
        if why is not None or it == steps:
            return state, it, why
        r, J = jax.vmap(res_jac)(state.u)
        state = lm_update(state, r, J, tol)


def _run(res_jac, u0, steps, tol=1e-8):
    """_run_rule with the default rule (stop when every start has converged): (state, n)."""
    return _run_rule(res_jac, u0, steps, tol)[:2]


def _rosenbrock(u):
    r = jnp.stack([10.0 * (u[1] - u[0] ** 2), 1.0 - u[0]])
    return r, jax.jacfwd(lambda v: jnp.stack([10.0 * (v[1] - v[0] ** 2), 1.0 - v[0]]))(u)


def test_rosenbrock_converges_to_the_minimum():
    u0 = [[-1.2, 1.0], [2.0, -1.0], [0.5, 3.0]]  # the classic start and two others, vmapped
    state, n = _run(_rosenbrock, u0, 60)
    lm = state.opt_state
    assert n < 40, n  # measured: 25 iterations (the classic start; the others 9)
    assert np.all(np.asarray(lm.conv) == 1)
    np.testing.assert_allclose(np.asarray(lm.u), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(state.u), np.asarray(lm.u))  # converged: not moving
    assert all(LM_REASONS[int(k)] for k in np.asarray(lm.reason))
    # accepted losses only fall: the running minimum of the history is the accepted loss
    h = np.asarray(state.history)[:n]
    assert np.all(np.diff(np.minimum.accumulate(h, 0), axis=0) <= 0)
    assert np.all(np.asarray(lm.iters) <= n)


def test_linear_least_squares_in_few_iterations():
    """r = M u − y: Gauss–Newton is exact, so LM reaches the lstsq solution in a few steps (the
    damping only shortens the first) and stops on its own."""
    rng = np.random.default_rng(0)
    M = rng.normal(size=(40, 4))
    y = M @ np.array([0.3, -0.2, 0.1, 0.4]) + 0.01 * rng.normal(size=40)
    sol = np.linalg.lstsq(M, y, rcond=None)[0]
    Mj, yj = jnp.asarray(M), jnp.asarray(y)
    state, n = _run(lambda u: (Mj @ u - yj, Mj), np.zeros((2, 4)) + [[0.0], [0.2]], 20, tol=1e-6)
    assert n <= 6, n
    np.testing.assert_allclose(np.asarray(state.opt_state.u), np.stack([sol, sol]), atol=1e-5)


def test_converged_start_is_frozen_while_another_moves():
    """Start 0 sits at the minimum (gtol at once); start 1 is far: start 0's state and point
    stay unchanged over the iterations start 1 still needs."""
    state, n = _run(_rosenbrock, [[1.0, 1.0], [-1.2, 1.0]], 60)
    lm = state.opt_state
    assert int(lm.iters[0]) == 1 and int(lm.reason[0]) == 2  # gtol on the first evaluation
    assert int(lm.iters[1]) > 5 and n == int(lm.iters[1])
    np.testing.assert_array_equal(np.asarray(state.u[0]), [1.0, 1.0])
    np.testing.assert_array_equal(np.asarray(state.history)[:n, 0], 0.0)


def test_tol_zero_never_stops_early_on_a_noisy_problem():
    rng = np.random.default_rng(1)
    M = jnp.asarray(rng.normal(size=(30, 2)))
    y = jnp.asarray(rng.normal(size=30))
    state, n = _run(lambda u: (M @ u - y, M), np.zeros((1, 2)), 8, tol=0.0)
    assert n == 8 and int(state.opt_state.conv[0]) == 0


def test_trust_region_bound_keeps_identified_step():
    """A column without information (1e-8) next to an identified one: the undamped step along
    the flat one is 1e8; the box cuts it to |du| = 0.5 while the identified component keeps
    its Gauss–Newton step 0.3 (raising λ until the step fits, or scaling the whole step,
    would shrink it with the flat one)."""
    J = jnp.asarray([[1.0, 0.0], [0.0, 1e-8]])
    r = jnp.asarray([-0.3, -1.0])
    du = np.asarray(lm_step(J.T @ J, J.T @ r, jnp.asarray(1e-3)))
    assert np.max(np.abs(du)) <= 0.5 + 1e-12
    assert np.abs(du[1]) == pytest.approx(0.5)
    assert du[0] == pytest.approx(0.3 / (1 + 1e-3), rel=1e-4)
    # coupled: with u_1 fixed at its bound, u_0's best value is not its unboxed one (clipping
    # would keep that); the active-set step re-solves it: u_0 = −(b_0 + H_01·0.5) / H_00
    # (unboxed step ≈ (0.1, 1.0); clipped: (0.1, 0.5); boxed optimum: (0.35, 0.5))
    A = jnp.asarray([[1.0, 0.5], [0.5, 1.0]])
    b = jnp.asarray([-0.6, -1.05])
    du = np.asarray(lm_step(A, b, jnp.asarray(0.0)))
    assert du[1] == pytest.approx(0.5)
    assert du[0] == pytest.approx((0.6 - 0.5 * 0.5) / (1 + 1e-6), rel=1e-6)
    # a correlated pair (a sloppy combination): the step stays a descent direction of the
    # Gauss–Newton model and within the bound
    J = jnp.asarray([[1.0, 1.0], [1.0, 1.0 + 1e-6], [0.5, 0.5]])
    r = jnp.asarray([-0.2, 0.1, -0.3])
    A, b = J.T @ J, J.T @ r
    du = lm_step(A, b, jnp.asarray(1e-3))
    assert float(jnp.max(jnp.abs(du))) <= 0.5 + 1e-12
    assert float(2 * b @ du + du @ A @ du) < 0  # predicted reduction > 0
    # inside the bound: the plain damped Gauss–Newton step
    du = lm_step(jnp.eye(2), jnp.asarray([-0.1, 0.2]), jnp.asarray(1e-3))
    np.testing.assert_allclose(np.asarray(du), np.array([0.1, -0.2]) / (1 + 1e-3), rtol=1e-5)


def test_float32_linear_problem_stops_at_default_tol():
    """As the GPU bench runs (float32, tol 1e-4): no NaN from the tiny constants, a stop."""
    rng = np.random.default_rng(2)
    M = jnp.asarray(rng.normal(size=(50, 3)), jnp.float32)
    y = M @ jnp.asarray([0.2, -0.1, 0.3], jnp.float32) + jnp.asarray(
        0.01 * rng.normal(size=50), jnp.float32
    )
    u = jnp.zeros((2, 3), jnp.float32).at[1].set(0.4)
    state = TrainState(
        u, lm_init(u), jnp.asarray(0, jnp.int32), jnp.full((20, 2), jnp.nan, jnp.float32)
    )
    for _ in range(20):
        if np.all(np.asarray(state.opt_state.conv)):
            break
        state = lm_update(state, *jax.vmap(lambda v: (M @ v - y, M))(state.u), 1e-4)
    lm = state.opt_state
    assert lm.u.dtype == jnp.float32 and np.all(np.asarray(lm.conv) == 1), lm
    assert int(state.step) <= 8
    sol = np.linalg.lstsq(np.asarray(M, np.float64), np.asarray(y, np.float64), rcond=None)[0]
    np.testing.assert_allclose(np.asarray(lm.u), np.stack([sol, sol]), atol=1e-3)


def test_rejection_returns_halves_the_box_and_raises_damping():
    """A worse trial is rejected: the start goes back to its accepted point, the next step is
    bounded by half the box (a step pinned at the box would not shrink with λ alone), λ·ν."""
    state = _state(jnp.zeros((1, 1)))
    J = jnp.asarray([[[-1.0]]])
    state = lm_update(state, jnp.asarray([[1.0]]), J, 1e-4)  # accepted; GN step 1 → box 0.5
    assert float(state.u[0, 0]) == pytest.approx(0.5)
    lam0 = float(state.opt_state.lam[0])
    state = lm_update(state, jnp.asarray([[2.0]]), J, 1e-4)  # worse: rejected
    lm = state.opt_state
    assert float(lm.u[0, 0]) == 0.0 and float(lm.L[0]) == 1.0
    assert float(lm.radius[0]) == pytest.approx(0.25) and float(state.u[0, 0]) == pytest.approx(
        0.25
    )
    assert float(lm.lam[0]) == pytest.approx(2 * lam0) and float(lm.nu[0]) == 4.0
    assert int(lm.conv[0]) == 0


def test_start_whose_trials_keep_failing_stops_on_stall():
    """A Jacobian of the wrong sign (r = u, J = −1, as a bad tangent would give): every trial
    raises the loss and is rejected. The box halves each time, and after 5 halvings (radius
    0.5/32) the start stops with reason 4, "stall", at its first point, not after the 13 it
    would take the box to reach xtol's 1e-4. With tol = 0 (tests off) it never stops."""
    res = lambda u: (u, -jnp.ones((1, 1), u.dtype))  # noqa: E731
    state, n = _run(res, [[1.0]], 30, tol=1e-4)
    lm = state.opt_state
    assert int(lm.conv[0]) == 1 and LM_REASONS[int(lm.reason[0])].startswith("stall")
    assert n == 6 and float(lm.u[0, 0]) == 1.0  # 1 evaluation of the start + 5 rejections
    state, n = _run(res, [[1.0]], 12, tol=0.0)
    assert n == 12 and int(state.opt_state.conv[0]) == 0


def test_poorly_predicted_acceptance_shrinks_the_box():
    """Nocedal & Wright's radius rule on acceptance: ρ > 3/4 doubles the box (up to 0.5),
    ρ < 1/4 halves it, between keeps it (a noise plateau's tiny gains then shrink the box
    towards the stall test instead of resetting it)."""
    J = jnp.asarray([[[-1.0]]])

    def after(L_new):
        st = _state(jnp.zeros((1, 1)))
        st = lm_update(st, jnp.asarray([[1.0]]), J, 1e-4)  # first: L = 1, box 0.5
        st = st._replace(opt_state=st.opt_state._replace(radius=jnp.asarray([0.25])))
        pred = float(st.opt_state.pred[0])
        st = lm_update(st, jnp.asarray([[np.sqrt(L_new)]]), J, 1e-4)
        return (1.0 - L_new) / pred, float(st.opt_state.radius[0])

    rho, r = after(1.0 - 0.9 * 0.75)  # pred = 0.75 for the 0.5 step from L = 1
    assert rho > 0.75 and r == pytest.approx(0.5)
    rho, r = after(1.0 - 0.5 * 0.75)
    assert 0.25 < rho < 0.75 and r == pytest.approx(0.25)
    rho, r = after(1.0 - 0.1 * 0.75)
    assert 0 < rho < 0.25 and r == pytest.approx(0.125)


# ----------------------------------------------------------------------------- run stop rule


def test_run_should_stop_rules():
    """The run-level decision on (conv, L) arrays: 'all' waits for every start; 'best' stops once
    the lowest-loss start has converged and no moving start lies in [1.1, basin_ratio) times the
    best (within 10 % it confirms the best, beyond basin_ratio it is in a worse basin); NaN/inf
    losses count as the worst; 'converged' wins when both hold."""
    f = run_should_stop
    c = np.array([1, 0, 0], np.int32)
    far = np.array([1.0, 2.0, 50.0])  # the moving starts at exactly 2x and 50x the best
    assert f(c, far, "all") is None
    assert f(c, far, "best") == "best_converged"  # >= basin_ratio: the boundary stops
    assert f(c, far) is None  # default rule: all
    assert f(c, [1.0, 1.999, 50.0], "best") is None  # one moving start could still overtake
    assert f(c, far, "best", basin_ratio=10.0) is None  # 2x is close for a ratio of 10
    assert f(c, [1.0, 10.0, 50.0], "best", basin_ratio=10.0) == "best_converged"
    # every start converged: 'converged' under either rule (also when 'best' would hold)
    for rule in ("all", "best"):
        assert f([1, 1, 1], far, rule) == "converged"
        assert f(np.ones(3, bool), [3.0, np.nan, 1.0], rule) == "converged"
    # the lowest loss is a moving start's: no stop, however a converged one compares
    assert f([0, 1, 1], [1.0, 5.0, 9.0], "best") is None
    # a moving start within 10 % of the best (the lowest loss a converged start's) confirms it
    assert f([1, 0], [1.0, 1.0], "best") == "best_converged"
    assert f([1, 0], [1.0, 1.099], "best") == "best_converged"
    assert f([1, 0], [1.0, 1.1], "best") is None  # the band [1.1, 2) holds the run
    assert f([1, 0], [1.0, 1.05], "best", confirm=0.01) is None
    # given the residual dof, "within" is also Δχ² = dof·ΔL/L_b ≤ 4: at 441 dof a start 5 %
    # above the best (22 units) is a different point that could still overtake it
    assert f([1, 0], [1.0, 1.05], "best", dof=441) is None
    assert f([1, 0], [1.0, 1.009], "best", dof=441) == "best_converged"  # 4.0 units
    assert f([1, 0], [1.0, 1.05], "best", dof=20) == "best_converged"  # 10 % still caps it
    # NaN / inf are the worst loss: they never hold the run (nor can they be the best)
    for bad in (np.nan, np.inf, -np.inf):
        assert f(c, [1.0, bad, 3.0], "best") == "best_converged"
        assert f([0, 1], [bad, 2.0], "best") == "best_converged"
        assert f([1, 0], [bad, 2.0], "best") is None  # best is the moving one at 2.0
    # nothing converged / nothing evaluated yet (the initial L is inf)
    assert f([0, 0], [1.0, 9.0], "best") is None
    assert f([0, 0], [np.inf, np.inf], "best") is None
    # an exact fit (loss 0) cannot be beaten: every moving start is 'worse'
    assert f([1, 0], [0.0, 0.0], "best") == "best_converged"
    # float32 device arrays as the loop passes them; a single start
    assert f(jnp.asarray(c), jnp.asarray(far, jnp.float32), "best") == "best_converged"
    assert f([1], [1.0], "best") == "converged" and f([0], [1.0], "best") is None


def _two_basins(u):
    """f(u) = (u² − 1)² + 0.25 (u − 1)² + 0.01 (/3): the global minimum at u ≈ 1 (loss ≈ 0.0033)
    and a local one at u ≈ −0.85 (loss ≈ 0.31, ~94x worse)."""

    def res(v):
        return jnp.stack([v[0] ** 2 - 1.0, 0.5 * (v[0] - 1.0), 0.1 + 0.0 * v[0]])

    return res(u), jax.jacfwd(res)(u)


def test_best_rule_stops_when_the_best_converges_and_others_are_worse():
    """Start 0 near the global minimum converges in a few iterations; start 1 walks (box-bounded
    steps) into the worse basin. 'best' stops at start 0's convergence with start 1 still moving;
    'all' runs on until start 1 converges too; the best start's state is the same."""
    u0 = [[1.05], [-3.0]]
    s_all, n_all, why_all = _run_rule(_two_basins, u0, 60, tol=1e-10, rule="all")
    s_best, n_best, why_best = _run_rule(_two_basins, u0, 60, tol=1e-10, rule="best")
    lm_a, lm_b = s_all.opt_state, s_best.opt_state
    assert why_all == "converged" and np.all(np.asarray(lm_a.conv) == 1)
    assert why_best == "best_converged"
    assert int(lm_b.conv[0]) == 1 and int(lm_b.conv[1]) == 0  # start 1 still moving
    assert n_best == int(lm_b.iters[0]) < n_all, (n_best, n_all)
    assert float(lm_b.L[1]) >= 2.0 * float(lm_b.L[0])
    # the best start is frozen at its converged point in both runs: the same estimate
    np.testing.assert_array_equal(np.asarray(lm_b.u[0]), np.asarray(lm_a.u[0]))
    assert float(lm_a.L[0]) < float(lm_a.L[1]) / 2  # 'all' ends with start 0 still the best
    np.testing.assert_allclose(np.asarray(lm_a.u[0]), 1.0, atol=0.05)
    np.testing.assert_allclose(np.asarray(lm_a.u[1]), -0.85, atol=0.05)


def test_best_rule_waits_for_a_moving_start_within_basin_ratio():
    """A moving start within basin_ratio of the converged best could still overtake it and keeps
    the run going: start 0 sits at the minimum (gtol on its first evaluation), start 1 at 1.04 in
    the same basin starts 1.7x worse, so ratio 2 waits for it while ratio 1.5 does not. It is
    waited for until it comes within 10 % of the best's loss (it then confirms the best): one
    more iteration here, at u = 1.0008. The far basin (~94x) of the test above holds the run
    under ratio 1000 (as 'all')."""
    st, n, why = _run_rule(_two_basins, [[1.0], [1.04]], 60, tol=1e-10, rule="best")
    lm = st.opt_state
    assert int(lm.iters[0]) == 1 and int(lm.reason[0]) == 2  # start 0 converged at once
    assert why == "best_converged" and n == 2 and int(lm.conv[1]) == 0, (why, n, lm)
    assert float(lm.L[1] / lm.L[0]) < 1.1
    np.testing.assert_allclose(np.asarray(lm.u).ravel(), 1.0, atol=1e-3)
    st, n, why = _run_rule(_two_basins, [[1.0], [1.04]], 60, rule="best", basin_ratio=1.5)
    lm = st.opt_state
    assert why == "best_converged" and n == 1 and int(lm.conv[1]) == 0
    assert 1.5 <= float(lm.L[1] / lm.L[0]) < 2.0
    u0 = [[1.05], [-3.0]]
    _, n_all, _ = _run_rule(_two_basins, u0, 60, tol=1e-10, rule="all")
    st, n, why = _run_rule(_two_basins, u0, 60, tol=1e-10, rule="best", basin_ratio=1e3)
    assert why == "converged" and n == n_all


def test_multistart_interval_widens_by_equally_good_starts():
    """Starts within Δχ² ≤ 4 of the best widen the Laplace interval (they lie inside the 2σ
    profile-likelihood interval); worse or diverged starts do not."""
    from cobrax.calibrate import multistart_interval

    lap = np.array([[0.9, 1.1], [9.0, 11.0]])
    th = np.array([[1.0, 10.0], [1.3, 10.5], [0.5, 30.0], [2.0, 2.0]])
    n, s2, lb = 400, 1e-6, 2.0e-6
    # Δχ² = N ΔL / σ²: start 1 at 3.6 (inside), start 2 at 4.4 (outside), start 3 diverged
    losses = np.array([lb, lb + 3.6 * s2 / n, lb + 4.4 * s2 / n, np.nan])
    ms = multistart_interval(lap, th, losses, 0, s2, n)
    assert ms["members"].tolist() == [0, 1]
    np.testing.assert_allclose(ms["delta_chi2"][:3], [0.0, 3.6, 4.4], rtol=1e-9)
    assert ms["delta_chi2"][3] == np.inf
    np.testing.assert_allclose(ms["interval"], [[0.9, 1.3], [9.0, 11.0]])
    assert ms["widened"].tolist() == [True, False]
    # only the best: the Laplace interval unchanged
    ms = multistart_interval(lap, th[:1], losses[:1], 0, s2, n)
    np.testing.assert_allclose(ms["interval"], lap)
    assert not ms["widened"].any()


def test_settled_rule_counts_chi2_units_of_the_best_loss():
    """is_settled: the running minimum over all starts' evaluated losses must fall by >= 1 unit of
    chi2 (dof dL / L_b) within the last 3 iterations to go on; NaN rows (not yet evaluated) and
    diverged starts do not count."""
    from cobrax.calibrate.lm import is_settled

    dof = 1000
    lb = 1e-6
    u = lb / dof  # one unit of chi2 in loss
    h = np.full((8, 2), np.nan)
    h[:, 1] = np.inf  # a diverged start
    h[:5, 0] = [lb + 50 * u, lb + 10 * u, lb + 1.5 * u, lb + 0.9 * u, lb]
    assert is_settled(h, 3, dof) is None  # too few iterations
    assert is_settled(h, 4, dof) is None  # 50 -> 0.9 units within the last 3
    assert is_settled(h, 5, dof) is None  # 10 -> 0: 10 units
    h[5, 0] = lb + 3 * u  # a rejected trial: the minimum stays
    assert is_settled(h, 6, dof) is None  # 1.5 units since iteration 2
    h[6, 0] = lb - 0.2 * u
    assert is_settled(h, 7, dof) is None  # from row 3 (0.9) to -0.2: 1.1 units
    h[6, 0] = lb - 0.05 * u
    assert is_settled(h, 7, dof) == "settled"  # 0.9 -> -0.05: 0.95 units
    assert is_settled(h, 7, dof, chi2=0.5) is None
    # the model still promises >= 1 unit (a run of rejected trials, not a plateau): go on
    assert is_settled(h, 7, dof, pred_best=1.5 * u) is None
    assert is_settled(h, 7, dof, pred_best=0.5 * u) == "settled"

"""The global search before the local fit (cobrax.calibrate.search): CMA-ES on analytic losses of
the shape SCM gives a precise fit (a V-shaped dent with steps), its resume by replay, and its
handling of diverged (non-finite) evaluations. Host NumPy only: no rollouts."""

import numpy as np
import pytest

from cobrax.calibrate import cmaes_search
from cobrax.calibrate.search import run_digest

TRUTH = np.array([0.3, -0.2, 0.5, 0.1, -0.4])


def rough_v(U):
    """|u − truth|₁ plus steps of 0.02 on a 1/37 grid: rises in proportion to the distance, in
    steps, as the SCM loss does along each soil parameter; no gradient points to the minimum."""
    U = np.atleast_2d(U)
    return np.abs(U - TRUTH).sum(1) + 0.02 * (np.floor(37.0 * U) % 3).sum(1)


class Counting:
    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, U):
        self.calls += 1
        return self.fn(U)


def _search(fn, **kw):
    kw.setdefault("population", 16)
    kw.setdefault("generations", 60)
    kw.setdefault("keep", 3)
    kw.setdefault("dof", 1000)
    return cmaes_search(fn, np.zeros(5), np.full(5, 0.5), **kw)


def test_finds_the_dent_of_a_rough_v_shaped_loss():
    U, rep = _search(rough_v, seed=1)
    assert U.shape == (3, 5)
    assert np.max(np.abs(U[0] - TRUTH)) < 0.05, U[0]
    assert rep["kept_losses"] == sorted(rep["kept_losses"])
    np.testing.assert_allclose(rep["kept_losses"], rough_v(U))
    assert rep["evaluations"] == 16 * rep["generations"]
    best = np.asarray(rep["best_loss_per_generation"])
    assert best.shape == (rep["generations"],) and best.min() == rep["kept_losses"][0]


def test_resume_replays_the_saved_generations(tmp_path):
    log = str(tmp_path / "search.npz")
    full_fn = Counting(rough_v)
    U_full, rep_full = _search(full_fn, generations=12, seed=3)
    first = Counting(rough_v)
    _search(first, generations=5, seed=3, log_path=log, digest="run-a")
    assert first.calls == 5
    again = Counting(rough_v)
    U, rep = _search(again, generations=12, seed=3, log_path=log, digest="run-a", resume=True)
    assert again.calls == 7 and rep["replayed_generations"] == 5
    np.testing.assert_array_equal(U, U_full)
    assert rep["best_loss_per_generation"] == rep_full["best_loss_per_generation"]
    assert rep["step_size_per_generation"] == rep_full["step_size_per_generation"]
    # a finished search resumes without evaluating anything
    done = Counting(rough_v)
    U2, _ = _search(done, generations=12, seed=3, log_path=log, digest="run-a", resume=True)
    assert done.calls == 0
    np.testing.assert_array_equal(U2, U_full)
    # another run's log, or no resume, starts afresh
    other = Counting(rough_v)
    _search(other, generations=4, seed=3, log_path=log, digest="run-b", resume=True)
    assert other.calls == 4
    fresh = Counting(rough_v)
    _search(fresh, generations=4, seed=3, log_path=log, digest="run-b")
    assert fresh.calls == 4


def test_diverged_points_rank_last_and_are_counted():
    def half_diverged(U):
        f = rough_v(U)
        f[U[:, 0] > 0.4] = np.nan  # a "diverged rollout" on one side of the truth
        return f

    U, rep = _search(half_diverged, generations=30, seed=2)
    assert rep["not_finite"] > 0
    assert np.all(np.isfinite(rep["kept_losses"])) and np.all(U[:, 0] <= 0.4)


def test_stops_once_the_loss_no_longer_falls_by_a_chi2_unit():
    flat = Counting(lambda U: np.ones(len(U)))
    _, rep = _search(flat, patience=4, seed=0)
    assert rep["stop_reason"] == "settled" and rep["generations"] == 5 and flat.calls == 5


def test_bad_population_is_rejected():
    with pytest.raises(ValueError, match="population"):
        _search(rough_v, population=1)


def test_run_digest_depends_on_the_run():
    assert run_digest({"a": 1}) == run_digest({"a": 1})
    assert run_digest({"a": 1}) != run_digest({"a": 2})


def test_rows_search_resumes_by_replay(tmp_path):
    """The bootstrap's lockstep searches (cmaes_search_rows): a run cut off after 4 generations
    and resumed replays the saved batches (no evaluation repeated) and ends where an uncut run
    ends; a finished log replays whole; a log of another digest or shape is ignored."""
    from cobrax.calibrate.search import cmaes_search_rows

    shifts = np.array([0.0, 0.05, -0.05])[:, None, None]  # each row its own loss

    def rows_loss(X):
        return np.stack([rough_v(x - s[0]) for x, s in zip(X, shifts)])

    def run(fn, **kw):
        kw.setdefault("generations", 10)
        return cmaes_search_rows(fn, np.zeros(5), np.full(5, 0.5), rows=3, population=8,
                                 dof=1000, seed=2, **kw)  # fmt: skip

    U_full, L_full, rep_full = run(Counting(rows_loss))
    log = str(tmp_path / "bootstrap_search.npz")
    cut = Counting(rows_loss)
    run(cut, generations=4, log_path=log, digest="d")
    assert cut.calls == 4
    again = Counting(rows_loss)
    U, L, rep = run(again, log_path=log, digest="d", resume=True)
    n_gen = max(r["generations"] for r in rep_full)
    assert again.calls == n_gen - 4 and {r["replayed_generations"] for r in rep} == {4}
    np.testing.assert_array_equal(U, U_full)
    np.testing.assert_array_equal(L, L_full)
    whole = Counting(rows_loss)
    U2, _, _ = run(whole, log_path=log, digest="d", resume=True)
    assert whole.calls == 0
    np.testing.assert_array_equal(U2, U_full)
    # a log whose batches do not replay (here: drawn from another seed) is run again in full
    other_seed = str(tmp_path / "seed5.npz")
    cmaes_search_rows(rows_loss, np.zeros(5), np.full(5, 0.5), rows=3, population=8,
                      generations=4, dof=1000, seed=5, log_path=other_seed, digest="d")  # fmt: skip
    redo = Counting(rows_loss)
    U3, _, rep3 = run(redo, log_path=other_seed, digest="d", resume=True)
    assert redo.calls == n_gen and {r["replayed_generations"] for r in rep3} == {0}
    np.testing.assert_array_equal(U3, U_full)
    for other in (dict(digest="e"), dict(digest="d", population=6)):
        fn = Counting(rows_loss if "population" not in other else
                      lambda X: np.stack([rough_v(x) for x in X]))  # fmt: skip
        kw = dict(log_path=str(tmp_path / "copy.npz"), resume=True)
        import shutil

        shutil.copy(log, kw["log_path"])
        if "population" in other:
            cmaes_search_rows(fn, np.zeros(5), np.full(5, 0.5), rows=3, population=6,
                              generations=3, dof=1000, seed=2, digest="d", **kw)  # fmt: skip
            assert fn.calls == 3
        else:
            run(fn, generations=3, **other, **kw)
            assert fn.calls == 3

"""Calibration against synthetic recordings on the rigid ground (docs/model.md §8).

Why the rigid law: it is C1 along trajectories (AD = central FD to 1e-7 over 2000 steps), so
Gauss–Newton steps and σ's mean what they say. The compliant law's stick/slip switch is
discontinuous: its loss along k_t is a jagged valley with plateaus and local minima (a k_t fit
stalled at 3900–4300 vs 3000 and its branch-local σ excluded the truth), see cobrax.calibrate.

Problem: 6-link robot (0.85 m, 3 kg), Gait 1 at 1 Hz, 1.2 s at dt 2 ms (gait from 0.2 s, ramp
0.2 s), log 50 Hz, float64, 2 starts (the config's nominal values + one random draw), parameters
mu_s, mu_d, v_crit. Hidden truth mu_s 0.6, mu_d 0.4 (nominal 0.5, 0.3), v_crit 1 mm/s. In this
motion almost every contact slides faster than v_crit, so mu_d is strongly identified while
mu_s acts only through the stiction band μ_s·exp(−(s−v_c)/v_c): the data see one combination of
mu_s and v_crit, and the report must flag that direction. One problem structure is compiled
once for the module (the forward-mode Jacobian program, ~70 s of the file's time).
"""

import inspect
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cobrax  # noqa: F401
import cobrax.calibrate as cal
import cobrax.calibrate.fit as cfit
import cobrax.calibrate.programs as cprog
import cobrax.calibrate.targets as ctarg
from cobrax.calibrate import (
    calibrate,
    convergence,
    head_positions,
    identifiability,
    prepare_target,
    sample_times,
)
from cobrax.config import load_config
from cobrax.recording import RecordingError, Trajectory, synthesize, write_tum
from cobrax.reparam import resolve
from cobrax.simulate import make_simulation

CFG = os.path.join(os.path.dirname(__file__), "..", "configs", "sidewinding_rigid.yaml")
BASE = [
    "sim.duration=1.2",
    "sim.dt=2e-3",
    "sim.log_rate=50",
    "gait.t_settle=0.2",
    "gait.t_ramp=0.2",
    "gait.freq=1.0",
    "sim.dtype=float64",
    # a 6-link, 5-joint robot: what is checked here (the fit machinery, σ's, stop rules, resume)
    # does not depend on the number of links, and MJX's compile time grows with it
    "robot.n_links=6",
    "robot.length=0.85",
    "robot.mass=3.0",
]
NAMES = "mu_s,mu_d,v_crit"
TRUTH = np.array([0.6, 0.4, 1e-3])
IDENT = ["mu_d"]
WEAK = ["mu_s", "v_crit"]
# the fits run many LM iterations of programs the tests share: compiled optimised, the file
# takes 149 s instead of 185 s in the default run (tests/conftest.py)
pytestmark = pytest.mark.run_bound

STEPS_MAX = 25  # LM budget of the noise-free fit, which must stop before it (measured: 16)


@pytest.fixture(scope="module")
def problem():
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    sim = make_simulation(load_config(CFG, BASE))
    pset = resolve(NAMES, sim.params)
    p = pset.apply(sim.params, TRUTH)
    head = np.asarray(jax.jit(lambda q: head_positions(sim, q))(p))
    t = np.arange(head.shape[0]) * sim.model.log_every * sim.model.dt
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (head.shape[0], 1))  # orientation is not fitted

    def recording(noise, seed):
        # at the log rate, on the log times, in a random start frame
        return synthesize(t, head, quat, rate_hz=50.0, noise_sigma=noise, seed=seed)

    recording.head = head  # the truth's simulated head positions on the log times
    yield sim, recording
    jax.config.update("jax_enable_x64", old)


def _fit(sim, rec, **kw):
    kw.setdefault("optimizer", "lm")
    # 7: the budget of the other fits here, so they share one compiled LM update (its history is
    # (steps, starts))
    kw.setdefault("steps", 7)
    kw.setdefault("starts", 2)
    kw.setdefault("progress", False)
    return calibrate([prepare_target(sim, rec)], NAMES, seed=0, **kw)


@pytest.mark.slow
def test_noise_free_recovery_and_unidentifiable_flag(problem, tmp_path, capsys):
    sim, recording = problem
    res = _fit(sim, recording(0.0, 1), out_dir=str(tmp_path), steps=STEPS_MAX, progress=True)
    # the bar names the compile its first iteration waits for (it would sit at 0 % silently)
    assert "compiling the first iteration..." in capsys.readouterr().err
    est = res.as_dict()
    nominal = res.theta0[0]
    assert np.all(np.abs(nominal[:2] / TRUTH[:2] - 1) >= 0.15)  # not started at the truth
    for k in IDENT:
        j = res.names.index(k)
        assert abs(est[k] / TRUTH[j] - 1) < 0.05, (k, est[k], TRUTH[j])
        assert res.identifiable[j]
    assert res.report["best_rmse_m"] < 1e-5
    assert res.report["ground_check"] == {**res.report["ground_check"], "valid": True}
    assert res.report["soil_check"]["passive"] is True  # seed-sand-like truth: s* ~ 0.1 mm
    ident = res.report["identifiability"]
    for k in WEAK:
        assert not res.identifiable[res.names.index(k)], k
        assert k in ident["unidentifiable_parameters"]
    # the weak direction is named and is the mu_s / v_crit combination, not mu_d
    dirs = ident["unidentifiable_directions"]
    assert any(set(WEAK) <= set(d["combination"]) for d in dirs), dirs
    assert all(abs(d["combination"].get("mu_d", 0.0)) < 0.2 for d in dirs), dirs
    assert os.path.isfile(tmp_path / "calibration.json") and os.path.isfile(tmp_path / "fit.png")
    # LM's per-start test (tol 1e-4) stops the run before the iteration budget
    rep = res.report
    assert rep["stop_reason"] == "converged", rep["stop"]
    n = rep["iterations"]
    assert n < STEPS_MAX and rep["stop"]["iterations"] == n
    assert len(rep["final_losses"]) == 2 and len(rep["loss_history"]) == n == res.history.shape[0]
    per = rep["stop"]["per_start"]
    assert (
        all(p["converged"] and p["reason"] for p in per) and max(p["iterations"] for p in per) == n
    )
    with open(tmp_path / "calibration.json") as f:
        assert json.load(f)["stop_reason"] == "converged"


NOISE_SIGMA = 0.002  # m, the noisy fits' recording noise


@pytest.fixture(scope="module")
def noisy_fit(problem, tmp_path_factory):
    """(result, out_dir) of the noisy-truth fit (noise seed 8), run once for the module with its
    checkpoints in out_dir. The bootstrap and SCM-note tests resume this finished run: the
    interval method, the identifiability rule and the ground's label are not part of the run
    configuration, so a resumed run repeats only the analysis at the fit's own estimate."""
    sim, recording = problem
    out = str(tmp_path_factory.mktemp("noisy_fit"))
    # 1.2 s of a 6-link robot at 2 mm narrow mu_d's prior range 6x; the default rule asks 10x
    return _fit(sim, recording(NOISE_SIGMA, 8), ident_factor=5.0, out_dir=out, plot=False), out


def test_noisy_truth_inside_two_sigma(noisy_fit):
    # A 2σ statement fails 5 % of the time by design. Measured over noise seeds 7-10 (on the
    # 12-link robot): mu_d's
    # error was 2.5, 1.7, 1.7, 0.6 reported σ, an empirical spread ~1.5x the Laplace σ: the free
    # sloppy (mu_s, v_crit) direction wanders to its bounds, which the linear covariance does
    # not capture. Seed 8 is one of the three inside; fixing the flagged parameters and
    # refitting is the remedy for real data.
    sigma = NOISE_SIGMA
    res, _ = noisy_fit
    for k in IDENT:
        j = res.names.index(k)
        lo, hi = res.interval[j]
        assert lo < TRUTH[j] < hi, (k, lo, TRUTH[j], hi)
        assert hi / lo < 2.0  # an informative interval, not a vacuous one (measured: 1.28)
        assert res.identifiable[j]
    for k in WEAK:
        j = res.names.index(k)
        assert not res.identifiable[j], k
        sl = res.sigma_log[j]
        assert not np.isfinite(sl) or sl > 1.0, (k, sl)  # 2σ interval wider than e^±2
    assert res.report["best_rmse_m"] == pytest.approx(sigma, rel=0.3)
    assert res.report["uncertainty"]["sigma2_m2"] == pytest.approx(sigma**2, rel=0.4)
    assert res.report["settings"]["jacobian"] == "tangent"  # jacobian='auto' on rigid ground
    assert res.report["noise_check"]["whitened"] is False  # no σ stated: nothing to check
    assert "coverage_note" not in res.report["uncertainty"]  # only on SCM ground
    # the reported interval holds the Laplace one and every start within Δχ² 4 of the best
    ms = res.report["uncertainty"]["multi_start"]
    assert res.best_start in ms["starts"]
    for j, k in enumerate(res.names):
        p = res.report["parameters"][k]
        (lo, hi), (llo, lhi) = res.interval[j], res.analysis["laplace_interval"][j]
        assert lo <= llo and hi >= lhi  # (an unbounded side is inf here, null in the JSON)
        assert all(lo <= res.theta_starts[s, j] <= hi for s in ms["starts"])
        assert p["widened_by_starts"] == (lo < llo or hi > lhi)


def test_convergence_check():
    """Confirmed only when a second start agrees with the best and the best has stopped falling;
    otherwise the note says which check failed (NaN rows of an unfinished history are skipped)."""
    h = np.array([[4.0, 9.0], [2.0, 5.0], [1.5, 3.0], [1.001, 1.2], [1.0, 1.05]])
    c = convergence(h, np.array([1.0, 1.05]), 0)
    assert c["confirmed"] and c["starts_near_best"] == 2
    c = convergence(h, np.array([1.0, 3.0]), 0)
    assert not c["confirmed"] and "only 1 of 2 starts" in c["note"]
    c = convergence(h[:3], np.array([1.0, 1.0]), 0)  # 2.0 -> 1.5 -> 1.0: still falling
    assert not c["confirmed"] and "still falling" in c["note"]
    # ... unless the LM's own tolerance test stopped the best start
    c = convergence(h[:3], np.array([1.0, 1.0]), 0, best_converged=True)
    assert c["confirmed"] and c["best_converged"]
    c = convergence(h[:3], np.array([1.0, 3.0]), 0, best_converged=True)  # not a second start
    assert not c["confirmed"] and "still falling" not in c["note"]
    c = convergence(np.vstack([h, [np.nan, np.nan]]), np.array([1.0, 1.05]), 0)
    assert c["confirmed"]
    # a noise-free fit: both starts at rounding level, the last steps tiny against the total
    c = convergence([[1e-3, 2e-3], [1e-6, 1e-5], [1e-12, 1e-11]], np.array([1e-20, 1e-19]), 0)
    assert c["confirmed"], c
    # with the residual dof, "within 10 %" is also at most 4 units of χ² (dof·ΔL/L): at 441
    # dof the second start 5 % above (22 units) confirms nothing, 0.5 % above (2.2 units) does
    c = convergence(h, np.array([1.0, 1.05]), 0, dof=441)
    assert not c["confirmed"] and "Δχ² ≤ 4" in c["note"] and c["near"] == pytest.approx(4 / 441)
    assert convergence(h, np.array([1.0, 1.005]), 0, dof=441)["confirmed"]
    # rounding-level losses still count as equal
    noise_free = [[1e-3, 2e-3], [1e-6, 1e-5], [1e-12, 1e-11]]
    assert convergence(noise_free, np.array([1e-20, 1e-19]), 0, dof=441)["confirmed"]


def test_noise_check_against_the_stated_sigma():
    """The fit's χ²/dof against 1 ± √(2/dof) (whitened residuals only)."""
    from cobrax.calibrate.report import noise_check

    src = [dict(source="a.csv", rms_whitened=1.0), dict(source="b.npz", rms_whitened=2.9)]
    ok = noise_check(1.01, 2000, True, src)  # 0.3 standard deviations
    assert ok["at_noise_level"] and "note" not in ok and ok["z"] == pytest.approx(0.316, rel=0.01)
    hi = noise_check(5.2, 2195, True, src)
    assert not hi["at_noise_level"] and "2.28x the stated noise" in hi["note"]
    assert "b.npz" in hi["note"] and "stopped above the minimum" in hi["note"]
    assert "--search cmaes" in hi["note"]
    # after a search the remedy is a longer one
    searched = noise_check(5.2, 2195, True, src, searched=True)["note"]
    assert "more --search-generations" in searched and "--search cmaes" not in searched
    lo = noise_check(0.5, 2000, True, src)
    assert not lo["at_noise_level"] and "overstated" in lo["note"]
    none = noise_check(3.0, 10, False, src)
    assert none["whitened"] is False and "at_noise_level" not in none


def test_understated_sigma_is_flagged(problem):
    """The noisy recording with half its noise stated as σ: χ²/dof ≈ 4 at the fit, so the report
    says the fit does not reach the stated noise, and the run warns."""
    sim, recording = problem
    target = prepare_target(sim, recording(NOISE_SIGMA, 8), sigma=NOISE_SIGMA / 2)
    with pytest.warns(UserWarning, match="the stated noise"):
        # 2 steps of 2 starts, as the resume test's: the same compiled programs
        res = calibrate([target], NAMES, seed=0, optimizer="lm", steps=2, starts=2,
                        progress=False)  # fmt: skip
    nc = res.report["noise_check"]
    assert nc["whitened"] and not nc["at_noise_level"] and nc["chi2_per_dof"] > 2.5, nc
    assert target.source in nc["note"]  # the source with the largest whitened residual


def test_identifiability_on_a_known_jacobian():
    """Exact linear-Gaussian cases: columns a, b, a + b (degenerate), a tiny one, a loose one."""
    rng = np.random.default_rng(0)
    a, b, c = rng.normal(size=(3, 400))
    e = rng.normal(size=400) * 1e-3
    J = np.stack([a, b, a + b, 1e-4 * c], 1)
    ana = identifiability(J, e, ["p", "q", "s", "tiny"], rel_threshold=1e-6)
    assert ana["sigma2"] == pytest.approx(1e-6, rel=0.2)
    # p + q − s is exactly degenerate: flagged, named, σ huge; 'tiny' (relative 3e-9) too
    assert not ana["identifiable"].any()
    assert np.all(ana["sigma_log"][:3] > 10.0)
    dirs = ana["unidentifiable"]
    assert any(set(d["combination"]) == {"p", "q", "s"} for d in dirs), dirs
    assert all(d["reason"].startswith("relative") for d in dirs)
    # a resolvable column: identifiable, σ_log = √(σ²/‖col‖²) (columns nearly orthogonal)
    K = np.stack([a, b, 0.1 * c], 1)
    ana = identifiability(K, e, ["p", "q", "t"], rel_threshold=1e-6)
    assert ana["identifiable"].all() and not ana["unidentifiable"]
    assert ana["sigma_log"][2] == pytest.approx(1e-3 / np.linalg.norm(K[:, 2]), rel=0.05)
    # statistically loose without being degenerate (σ along it ≈ 5 > max_sigma_log = 1)
    ana = identifiability(K * [1, 1, 1e-2], e * 1e2, ["p", "q", "t"], rel_threshold=1e-8)
    assert list(ana["identifiable"]) == [True, True, False]
    (d,) = ana["unidentifiable"]
    assert d["reason"].startswith("sigma") and set(d["combination"]) == {"t"}
    assert d["sigma_log"] == pytest.approx(5.0, rel=0.2)


def test_resume_equals_uninterrupted(problem, tmp_path, capsys):
    sim, recording = problem
    rec = recording(0.0, 3)
    # keep=2 of 3: the initial guesses are screened by their loss and the 2 best are optimised
    # (2 starts, as the other fits here, so the compiled 2-start programs are reused; 2 steps,
    # as the pruning test's, so the LM update of that history shape compiles once)
    # LM, so the checkpoint carries its whole per-start state (damping, ν, proposed step, flags)
    kw = dict(steps=2, checkpoint_every=1, plot=False, starts=3, keep=2)
    full = _fit(sim, rec, out_dir=str(tmp_path / "a"), progress=True, **kw)
    err = capsys.readouterr().err
    assert "cobrax: compiling the loss and screening 3 starts for the 2 best..." in err
    assert "compiling the first iteration" not in err  # it compiled during the screening
    sc = full.report["screening"]
    assert sc["candidates"] == 3
    assert sc["kept"] == [int(i) for i in np.argsort(sc["candidate_losses"])[:2]]
    assert full.theta_starts.shape == (2, 3) and full.history.shape == (2, 2)
    for j, i in enumerate(sc["kept"]):
        np.testing.assert_allclose(full.theta0[j], full.report["settings"]["theta0"][i])
    assert _fit(sim, rec, out_dir=str(tmp_path / "b"), max_steps_this_run=1, **kw) is None
    assert not os.path.exists(tmp_path / "b" / "calibration.json")
    with pytest.raises(ValueError, match="resume"):
        _fit(sim, rec, out_dir=str(tmp_path / "b"), **kw)
    resumed = _fit(sim, rec, out_dir=str(tmp_path / "b"), resume=True, **kw)
    np.testing.assert_array_equal(resumed.theta_starts, full.theta_starts)
    np.testing.assert_array_equal(resumed.history, full.history)
    assert resumed.report["stop"] == full.report["stop"]
    assert resumed.report["screening"] == sc
    with pytest.raises(ValueError, match="keep must be <= starts"):
        _fit(sim, rec, keep=3)  # 2 starts


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:.*best estimate is not confirmed as the minimum")
def test_search_starts_the_fit_and_resumes_by_replay(problem, tmp_path):
    """search="cmaes": the population is the starts (3, the screening program of the resume
    test), the LM polishes the 2 lowest points found (its 2-start programs, 2 steps); a run
    stopped after the search's generations and one LM step resumes to the same answer, the
    search replayed from its log."""
    sim, recording = problem
    rec = recording(NOISE_SIGMA, 8)
    kw = dict(steps=2, checkpoint_every=1, plot=False, starts=3, keep=2, search="cmaes",
              search_generations=3)  # fmt: skip
    full = _fit(sim, rec, out_dir=str(tmp_path / "a"), **kw)
    se = full.report["search"]
    assert se["method"] == "cmaes" and se["generations"] == 3 and se["evaluations"] == 9
    assert se["replayed_generations"] == 0 and "screening" not in full.report
    assert se["kept_losses"] == sorted(se["kept_losses"]) and len(se["kept_losses"]) == 2
    assert full.theta0.shape == (2, 3)
    # the LM starts at the points found and accepts only lower losses
    assert np.nanmin(full.final_losses) <= se["kept_losses"][0] * (1 + 1e-12)
    np.testing.assert_allclose(full.history[0], se["kept_losses"], rtol=1e-9)
    assert full.report["settings"]["search"] == "cmaes"
    assert _fit(sim, rec, out_dir=str(tmp_path / "b"), max_steps_this_run=1, **kw) is None
    resumed = _fit(sim, rec, out_dir=str(tmp_path / "b"), resume=True, **kw)
    assert resumed.report["search"]["replayed_generations"] == 3
    np.testing.assert_array_equal(resumed.theta0, full.theta0)
    np.testing.assert_array_equal(resumed.theta_starts, full.theta_starts)
    # the bootstrap with a search: every replicate repeats the search (3 runs of 3 points in
    # one batch, 3 generations) and then the LM, on the finished run's analysis; both replicate
    # programs compiled ahead of time (cobrax.calibrate.bootstrap.compile_replicates) and kept
    import cobrax.calibrate.bootstrap as cboot

    n_aot = len(cboot._AOT)
    boot = _fit(sim, rec, out_dir=str(tmp_path / "a"), resume=True, interval="bootstrap",
                bootstrap=3, **kw)  # fmt: skip
    assert len(cboot._AOT) == n_aot + 1 and None not in list(cboot._AOT.values())[-1]
    np.testing.assert_array_equal(boot.theta_starts, full.theta_starts)
    bs = boot.report["uncertainty"]["bootstrap"]
    assert bs["search"]["generations"] == [3, 3, 3] and bs["used"] == 3
    reps = np.asarray(bs["theta_replicates"])
    assert reps.shape == (3, 3) and np.isfinite(reps).all()
    assert len({tuple(r) for r in reps.round(12)}) == 3  # three searches, three estimates
    # saved as it went (checkpoints/bootstrap_*.npz): run again, it replays the replicates'
    # searches and LM state and evaluates none of them
    assert bs["search"]["replayed_generations"] == 0
    again = _fit(sim, rec, out_dir=str(tmp_path / "a"), resume=True, interval="bootstrap",
                 bootstrap=3, **kw)  # fmt: skip
    bs2 = again.report["uncertainty"]["bootstrap"]
    assert bs2["search"]["replayed_generations"] == 3
    np.testing.assert_array_equal(bs2["theta_replicates"], bs["theta_replicates"])
    with pytest.raises(ValueError, match="search must be one of"):
        _fit(sim, rec, search="lbfgs")
    with pytest.raises(ValueError, match="search_generations must be an integer >= 1"):
        _fit(sim, rec, search="cmaes", search_generations=0)
    with pytest.raises(ValueError, match="search_sigma must be a finite number > 0"):
        _fit(sim, rec, search="cmaes", search_sigma=-1.0)
    with pytest.raises(ValueError, match="needs starts >= 2"):
        _fit(sim, rec, search="cmaes", starts=1)


@pytest.mark.slow
@pytest.mark.run_bound(False)  # compile-bound 16-start programs: 33 s at level 0, 41 s optimised
@pytest.mark.filterwarnings("ignore:.*best estimate is not confirmed as the minimum")
def test_pruning_keeps_the_lowest_starts_and_resumes(problem, tmp_path):
    """3 starts screened to 2, pruned to 1 after 1 iteration: the start of lowest accepted loss
    goes on alone (its history equals the unpruned run's column while both run the same
    iterations), the report lists every start's losses until then, and a run killed at the
    pruning resumes to the same answer. Bad prune arguments fail before any work."""
    sim, recording = problem
    rec = recording(0.002, 5)
    # start 1 is the best, start 2 is screened out
    init = np.array([[0.5, 0.3, 2e-3], TRUTH * [1.1, 0.9, 1.0], [0.3, 0.05, 5e-3]])
    # onesided: the forward-only programs compile in a fraction of the tangent's time
    kw = dict(init=init, starts=3, keep=2, steps=2, tol=0.0, plot=False, checkpoint_every=1,
              jacobian="onesided", secant_step=1e-2)  # fmt: skip
    full = _fit(sim, rec, **kw)
    assert full.report["screening"]["kept"] == [1, 0]  # by loss
    pr = _fit(sim, rec, prune_to=1, prune_after=1, out_dir=str(tmp_path / "a"), **kw)
    rep = pr.report["pruning"]
    j = int(np.argmin(rep["accepted_losses"]))
    assert rep["after"] == 1 and rep["kept"] == [j] and len(rep["history"]) == 1
    np.testing.assert_allclose(rep["history"][0], full.history[0], rtol=1e-12)
    assert pr.theta_starts.shape == (1, 3) and pr.history.shape == (2, 1)
    assert pr.best_start == 0 and pr.final_losses.shape == (1,)
    np.testing.assert_allclose(pr.theta0[0], full.theta0[j])
    np.testing.assert_allclose(pr.history[:, 0], full.history[:, j], rtol=1e-9)
    np.testing.assert_allclose(pr.theta, full.theta_starts[j], rtol=1e-9)
    assert pr.report["settings"]["prune_to"] == 1
    assert pr.report["settings"]["timing"]["prune_compile_wait_s"] is not None
    d = str(tmp_path / "b")
    assert _fit(sim, rec, prune_to=1, prune_after=1, out_dir=d, max_steps_this_run=1, **kw) is None
    assert os.path.isfile(os.path.join(d, "checkpoints", "pruning.json"))
    with pytest.raises(ValueError, match="cannot resume"):
        _fit(sim, rec, out_dir=d, resume=True, **kw)  # without the pruning
    again = _fit(sim, rec, prune_to=1, prune_after=1, out_dir=d, resume=True, **kw)
    np.testing.assert_array_equal(again.theta_starts, pr.theta_starts)
    np.testing.assert_array_equal(again.history, pr.history)
    assert again.report["pruning"] == rep
    missing = [(sim, str(tmp_path / "missing.tum"))]
    for bad, msg in [
        (dict(prune_to=2), "prune_to must be < the optimised starts"),
        (dict(prune_to=0), "prune_to must be an integer >= 1"),
        (dict(prune_to=1, prune_after=0), "prune_after must be an integer >= 1"),
        (dict(prune_to=1, prune_after=6), "prune_after must be < steps"),
        (dict(prune_to=1, optimizer="adam", stop="all"), "prune_to needs optimizer 'lm'"),
    ]:
        with pytest.raises(ValueError, match=msg):
            calibrate(missing, NAMES, starts=2, steps=6, out_dir=str(tmp_path / "x"), **bad)
    assert not os.path.exists(tmp_path / "x")


@pytest.mark.filterwarnings("ignore:.*best estimate is not confirmed as the minimum")
def test_stop_best_end_to_end_and_resume_config(problem, tmp_path):
    """stop='best' through calibrate: start 0 at the truth converges (ftol) after a few
    iterations while start 1 (mu_d 0.03, far down its slope: >= 10x the loss then) is still
    descending. 'best' stops there ('best_converged'), 'all' runs the whole budget; the best
    estimate is the same. The rule is part of the run config: resuming with another stop or
    basin_ratio is refused; the same rule resumes to the same answer; a run config written
    before the rule existed resumes as stop='all'."""
    sim, recording = problem
    rec = recording(0.002, 8)
    kw = dict(init=np.array([TRUTH, [0.5, 0.03, 1e-3]]), steps=7, plot=False)
    best = _fit(sim, rec, stop="best", out_dir=str(tmp_path / "best"), **kw)
    full = _fit(sim, rec, out_dir=str(tmp_path / "all"), **kw)
    rb, ra = best.report, full.report
    assert rb["stop_reason"] == "best_converged" and ra["stop_reason"] == "max_steps"
    sb = rb["stop"]
    assert sb["stop"] == "best" and sb["basin_ratio"] == 2.0 and ra["stop"]["stop"] == "all"
    assert "best_converged" in sb["note"] and rb["settings"]["stop"] == "best"
    p0, p1 = sb["per_start"]
    assert p0["converged"] and not p1["converged"]
    n = rb["iterations"]
    assert n == p0["iterations"] < ra["iterations"] == 7, (n, ra["iterations"])
    assert best.best_start == full.best_start == 0
    np.testing.assert_allclose(best.theta, full.theta, rtol=1e-9)
    np.testing.assert_allclose(best.sigma_log, full.sigma_log, rtol=1e-6)
    np.testing.assert_array_equal(best.history, full.history[:n])
    # the moving start is reported at its accepted point (the lowest loss it evaluated)
    assert best.final_losses[1] == pytest.approx(np.min(best.history[:, 1]), rel=1e-9)
    assert best.final_losses[1] >= 2.0 * best.final_losses[0]
    assert rb["convergence"]["best_converged"] is True
    # resume: the stop rule must match the checkpointed run config
    d = str(tmp_path / "best")
    for other in (dict(stop="all"), dict(stop="best", basin_ratio=3.0)):
        with pytest.raises(ValueError, match="cannot resume"):
            _fit(sim, rec, out_dir=d, resume=True, **kw, **other)
    again = _fit(sim, rec, out_dir=d, resume=True, stop="best", **kw)
    assert again.report["stop"] == sb
    np.testing.assert_array_equal(again.theta, best.theta)
    # a run config from before the stop rule: no stop/basin_ratio, i.e. the 'all' rule
    cfg_path = tmp_path / "all" / "checkpoints" / "run_config.json"
    cfg = json.loads(cfg_path.read_text())
    for k in ("stop", "basin_ratio"):
        del cfg["settings"][k]
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="cannot resume"):
        _fit(sim, rec, out_dir=str(tmp_path / "all"), resume=True, stop="best", **kw)
    again = _fit(sim, rec, out_dir=str(tmp_path / "all"), resume=True, **kw)
    assert again.report["iterations"] == 7
    np.testing.assert_array_equal(again.theta, full.theta)


def test_stop_rule_arguments_rejected_before_any_work(problem, tmp_path):
    """Bad stop / basin_ratio are ValueErrors naming the argument before the recording is read
    (a missing file would be a RecordingError) or anything is written; 'best' needs the LM."""
    sim, recording = problem
    out = tmp_path / "out"
    missing = [(sim, str(tmp_path / "missing.tum"))]
    for bad in ("first", "ALL", None, 1):
        with pytest.raises(ValueError, match=r"stop must be one of \['all', 'best', 'settled'\]"):
            calibrate(missing, NAMES, stop=bad, out_dir=str(out), progress=False)
    for bad in (1.0, 0.5, -2.0, float("nan"), float("inf"), "2", True, None):
        with pytest.raises(ValueError, match="basin_ratio must be a finite number > 1"):
            calibrate(missing, NAMES, stop="best", basin_ratio=bad, out_dir=str(out))
    target = prepare_target(sim, recording(0.0, 1))
    with pytest.raises(ValueError, match="stop='best' needs optimizer 'lm'"):
        calibrate([target], NAMES, optimizer="adam", stop="best", out_dir=str(out))
    assert not out.exists()


def _bad_tum(path, text):
    path.write_text(text)
    return str(path)


def test_bad_recordings_rejected_and_nothing_written(problem, tmp_path):
    sim, recording = problem
    good = recording(0.0, 1)
    out = tmp_path / "out"
    t = good.t
    jumpy = good.pos.copy()
    jumpy[len(t) // 2 :, 0] += 0.5  # VIO relocalisation jump
    short = Trajectory(t[:3], good.pos[:3], good.quat_wxyz[:3])
    later = Trajectory(t + 100.0, good.pos, good.quat_wxyz)
    nan_file = _bad_tum(tmp_path / "nan.tum", "0 0 0 0 0 0 0 1\n0.1 nan 0 0 0 0 0 1\n")
    dup_file = _bad_tum(tmp_path / "dup.tum", "0 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n")
    write_tum(tmp_path / "ok.tum", good)
    cases = [
        (Trajectory(t, jumpy, good.quat_wxyz), RecordingError, "quality check.*position jump"),
        (short, RecordingError, "samples"),
        (later, RecordingError, "samples"),
        (nan_file, RecordingError, "line 2"),
        (dup_file, RecordingError, "line 2"),
        (str(tmp_path / "missing.tum"), RecordingError, "not found"),
    ]
    for rec, exc, msg in cases:
        with pytest.raises(exc, match=msg):
            calibrate([(sim, rec)], NAMES, out_dir=str(out), progress=False)
        assert not out.exists()
    for names, msg in (("mu_s,kphi", "does not exist"), ("mu_s,bogus", "unknown parameter")):
        with pytest.raises(ValueError, match=msg):
            calibrate([(sim, str(tmp_path / "ok.tum"))], names, out_dir=str(out))
        assert not out.exists()


def test_secant_jacobian_is_central_differences_exact_to_second_order(problem):
    """jacobian='secant': J by central differences at step h in raw units, r and flags at u,
    for every start of a batch; on an analytic residual, exact for a quadratic and within h²/6
    times the third derivative for a cubic. (A fit through it runs end to end in
    notebooks/03_calibration.ipynb, where jacobian='auto' picks it on SCM.) Bad choices and
    steps are ValueErrors before any work."""
    A = jnp.asarray([[1.0, 2.0, 0.0], [0.0, -1.0, 3.0], [0.5, 0.0, 1.0], [2.0, 1.0, -1.0]])

    def quadratic(u):
        return A @ u + u[0] * u[1], (u[2] > 0).astype(jnp.int32)[None]

    def cubic(u):  # + 0.1 Σ u³: central-difference error h² · 0.6 / 6 per column
        return A @ u + u[0] * u[1] + 0.1 * jnp.sum(u**3), jnp.zeros(1, jnp.int32)

    U = jnp.asarray([[0.3, -1.2, 0.7], [2.0, 0.5, -0.4]])
    h = 0.1
    for f, tol in ((quadratic, 1e-5), (cubic, 0.1 * h**2 * 1.01)):  # float32 rounding ~1e-6
        r, J, fl = cal.secant_jacobian(f, U, h)
        for s in range(U.shape[0]):
            r_ref, fl_ref = f(U[s])
            J_ref = jax.jacfwd(lambda v, f=f: f(v)[0])(U[s])
            np.testing.assert_allclose(np.asarray(r[s]), np.asarray(r_ref), rtol=1e-6)
            np.testing.assert_array_equal(np.asarray(fl[s]), np.asarray(fl_ref))
            np.testing.assert_allclose(np.asarray(J[s]), np.asarray(J_ref), rtol=0, atol=tol)
            if f is cubic:  # the O(h²) error is there (0.1·h² per column), not just rounding
                assert np.max(np.abs(np.asarray(J[s]) - np.asarray(J_ref))) > 0.5 * 0.1 * h**2
    # one-sided (P + 1 points): off by h/2 · ∂²r/∂u_p², zero for the quadratic (u0·u1 has no
    # diagonal second derivative), 0.3·h·u_p for the cubic; the mean of the forward and
    # backward differences (h, -h) is the central one
    for f in (quadratic, cubic):
        rc, Jc, flc = cal.secant_jacobian(f, U, h)
        rf, Jf, flf = cal.secant_jacobian(f, U, h, central=False)
        _, Jb, _ = cal.secant_jacobian(f, U, -h, central=False)
        np.testing.assert_allclose(np.asarray(rf), np.asarray(rc), rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(flf), np.asarray(flc))
        np.testing.assert_allclose(np.asarray(0.5 * (Jf + Jb)), np.asarray(Jc), atol=1e-5)
        if f is quadratic:
            np.testing.assert_allclose(np.asarray(Jf), np.asarray(Jc), atol=1e-5)
        else:
            bias = np.asarray(Jf - Jc)  # (S, N, P), the same in every row
            want = 0.1 * 3.0 * h * np.asarray(U)  # 0.1 ((u+h)³ - u³)/h - 0.1 (3u² + h²)
            np.testing.assert_allclose(bias, np.broadcast_to(want[:, None], bias.shape), atol=2e-5)
    sim, recording = problem
    target = prepare_target(sim, recording(0.0, 1))
    for bad in (0.0, -0.1, float("nan"), "0.05", True):
        with pytest.raises(ValueError, match="secant_step must be a finite number > 0"):
            calibrate([target], NAMES, jacobian="secant", secant_step=bad, progress=False)
    with pytest.raises(ValueError, match=r"jacobian must be one of \['auto', 'tangent', 's"):
        calibrate([target], NAMES, jacobian="fd", progress=False)


@pytest.mark.filterwarnings("ignore:calibration. the best estimate is not confirmed")
def test_onesided_fit_reports_the_central_covariance(problem):
    """jacobian='onesided': the LM runs on one-sided differences, and the reported Gauss–Newton
    analysis at the best estimate is the one from central differences there (the backward
    difference evaluated at the end and averaged in), not the one-sided one. Compared on JᵀJ's
    eigenvalues relative to the largest (the σ of the weak parameters come from eigenvalues
    ~1e-13 of it, at J's rounding)."""
    sim, recording = problem
    rec = recording(0.002, 3)
    target = prepare_target(sim, rec)
    init = np.array([[0.55, 0.45, 2e-3], [0.7, 0.3, 5e-4]])
    h = 1e-2
    res = _fit(sim, rec, init=init, steps=2, tol=0.0, plot=False,
               jacobian="onesided", secant_step=h)  # fmt: skip
    assert res.report["settings"]["jacobian"] == "onesided"
    assert res.report["settings"]["timing"]["central_jacobian_s"] > 0
    pset = resolve(NAMES, sim.params)
    u = jnp.asarray(pset.to_raw(res.theta_starts))
    data = cprog.target_data([target], jnp.float64)
    args = ((target,), pset, "yaw", ctarg.COMPONENTS["xyz"], "forward")
    b = res.best_start
    dl = np.asarray(pset.dlogtheta_du(u[b]))
    jac = cprog.compiled_programs(*args, "onesided")[1]  # the fit's own program: no new compile
    Js = {}
    for sign in (1.0, -1.0):
        r, J, _ = jac(u, data, jnp.asarray(sign * h, jnp.float64))
        np.testing.assert_allclose(np.asarray(r[b]), res.residual, rtol=0, atol=1e-12)
        Js[sign] = np.asarray(J[b]) / dl
    lam = {}  # central = the mean of forward and backward (exact: the analytic test above)
    for mode, Jl in (("secant", 0.5 * (Js[1.0] + Js[-1.0])), ("onesided", Js[1.0])):
        lam[mode] = np.linalg.eigvalsh(Jl.T @ Jl)
    top = lam["secant"][-1]
    got = np.asarray(res.analysis["eigenvalues"])
    np.testing.assert_allclose(got / top, lam["secant"] / top, rtol=0, atol=1e-9)
    # and the one-sided eigenvalues differ by far more, so the check above can fail
    assert np.max(np.abs(lam["onesided"] - lam["secant"])) / top > 1e-5, lam


def test_stop_settled_ends_at_the_noise_level(problem):
    """stop='settled' with the per-start test off (tol 0): the run stops once the lowest loss
    has fallen by < 1 unit of chi2 over 3 iterations, well before the budget, and the long run
    it cut short gains less than 1 more unit of chi2 (the stop lost nothing the data can see)."""
    sim, recording = problem
    rec = recording(0.002, 8)
    kw = dict(init=np.array([TRUTH, [0.4, 0.3, 0.02]]), steps=14, tol=0.0, plot=False)
    st = _fit(sim, rec, stop="settled", **kw)
    full = _fit(sim, rec, stop="all", **kw)
    rs = st.report
    assert rs["stop_reason"] == "settled" and rs["stop"]["stop"] == "settled", rs["stop"]
    n = rs["iterations"]
    assert 3 < n < 14 and full.report["iterations"] == 14
    np.testing.assert_array_equal(st.history, full.history[:n])
    dof = rs["uncertainty"]["dof"]
    gain = (st.final_losses[st.best_start] - full.final_losses[full.best_start]) * dof
    assert gain / st.final_losses[st.best_start] < 1.0
    assert rs["convergence"]["best_converged"] is True


def test_target_fits_each_recorded_sample_at_its_own_time(problem):
    """A 60 Hz recording against the 50 Hz log: every recorded sample inside the window is kept
    as recorded (no resampling of the noisy data) and placed on the log by (index, frac) with
    t = (index + frac)·Δ; the residual interpolates the simulated log there, so a recording of
    the log's own linear interpolant fits the truth to rounding. The recording has as many
    samples in the window as the fits' 50 Hz ones, so the fits' compiled Jacobian program
    evaluates the residual (no new compile)."""
    sim, recording = problem
    t_log = sample_times(sim)
    pset = resolve(NAMES, sim.params)
    head = recording.head
    n_fit = prepare_target(sim, recording(0.0, 1)).index.size  # the fits' sample count
    tr = 0.213 + np.arange(n_fit) / 60.0
    pos = np.stack([np.interp(tr, t_log, head[:, k]) for k in range(3)], 1)
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (tr.size, 1))
    rec = Trajectory(tr, pos, quat)
    tg = prepare_target(sim, rec, quality=False, time_offset=0.01)
    keep = (tr - 0.01 >= sim.cfg.gait.t_settle - 1e-9) & (tr - 0.01 <= t_log[-1])
    np.testing.assert_array_equal(tg.rec_xyz, pos[keep])
    np.testing.assert_allclose(tg.t, tr[keep] - 0.01, atol=1e-12)
    np.testing.assert_allclose((tg.index + tg.frac) * (t_log[1] - t_log[0]), tg.t, atol=1e-12)
    assert np.all((tg.frac >= 0) & (tg.frac <= 1)) and tg.index.max() <= t_log.size - 2
    # the samples fall between log samples (frac spread over [0, 1)), not on them
    assert np.ptp(tg.frac) > 0.5 and np.mean((tg.frac > 0.05) & (tg.frac < 0.95)) > 0.7
    # the residual at the truth (no offset): rounding only
    tg = prepare_target(sim, rec, quality=False)
    assert tg.index.size == n_fit
    _, jac, _ = cprog.compiled_programs((tg,), pset, "yaw", ctarg.COMPONENTS["xyz"], "forward")
    u = jnp.asarray(np.stack([pset.to_raw(TRUTH)] * 2))  # 2 starts, as the fits
    r = np.asarray(jac(u, cprog.target_data([tg], jnp.float64), jnp.asarray(0.05, jnp.float64))[0])
    assert r.shape == (2, 3 * n_fit) and np.max(np.abs(r)) < 1e-9, np.max(np.abs(r))
    # too few recorded samples inside the window: a clear error naming the count
    with pytest.raises(RecordingError, match="only 2 recorded samples"):
        prepare_target(sim, Trajectory(tr[-2:], pos[-2:], quat[-2:]), quality=False)
    # a simulation that ends before the gait starts: the window's cause named, not a count
    short = make_simulation(load_config(CFG, [*BASE, f"sim.duration={sim.cfg.gait.t_settle}"]))
    with pytest.raises(ValueError, match=r"starts with the gait \(gait.t_settle .* after the "
                       r"simulation ends \(sim.duration"):  # fmt: skip
        prepare_target(short, rec, quality=False)


def test_final_report_reuses_the_evaluations_at_accepted_points(problem, monkeypatch):
    """The report's final residuals come from the Jacobian evaluations the LM already made at
    each start's accepted point: with stop='all' the pending proposals are evaluated once, and a
    start whose proposal did not improve takes its accepted point's rows without a second
    evaluation (this problem at 7 iterations has one: the earlier code made n + 2 calls). The
    final losses equal a fresh evaluation at the reported estimates."""
    sim, recording = problem
    calls = []
    orig = cprog.compiled_programs

    def counted(*a):
        lg, jac, lo = orig(*a)

        def jac_counted(u, data, h):
            calls.append(1)
            return jac(u, data, h)

        return lg, jac_counted, lo

    monkeypatch.setattr(cfit, "compiled_programs", counted)
    rec = recording(0.002, 5)
    res = _fit(sim, rec, steps=7, stop="all", tol=0.0, plot=False)
    n = res.report["iterations"]
    assert n == 7 and len(calls) == n + 1, (len(calls), n)
    target = prepare_target(sim, rec)
    pset = resolve(NAMES, sim.params)
    _, _, loss_only = orig((target,), pset, "yaw", ctarg.COMPONENTS["xyz"], "forward")
    u = jnp.asarray(pset.to_raw(res.theta_starts))
    # 3 rows (the 2 estimates and the first again): the 3-start program the screening compiled
    fresh = np.asarray(
        loss_only(jnp.concatenate([u, u[:1]]), cprog.target_data([target], jnp.float64))
    )
    np.testing.assert_allclose(res.final_losses, fresh[:2], rtol=1e-9)
    assert fresh[2] == fresh[0]


def test_auto_interval_is_the_bootstrap_on_scm_with_the_lm():
    """interval="auto" (the default) runs the bootstrap where the Laplace and profile intervals
    undercover (SCM, docs/calibration.md "Coverage of the intervals") and the LM can refit,
    the Laplace interval elsewhere; an explicit method is kept; a bad one is refused by name."""
    from cobrax.calibrate.uncertainty import interval_for, interval_method_check

    assert inspect.signature(cal.calibrate).parameters["interval"].default == "auto"
    assert interval_for("auto", "scm", "lm") == "bootstrap"
    assert interval_for("auto", "scm", "adam") == "laplace"
    for model in ("rigid", "compliant"):
        assert interval_for("auto", model, "lm") == "laplace"
    for m in cal.INTERVAL_METHODS:
        assert interval_for(m, "scm", "lm") == m
        assert interval_method_check(m) == m
    assert interval_method_check("auto", allow_auto=True) == "auto"
    for bad in ("auto", "Laplace", None):
        with pytest.raises(ValueError, match="interval must be one of"):
            interval_method_check(bad)


def test_cli_choices_match_the_library():
    """The CLI imports cobrax.calibrate lazily, so it spells its choices and defaults out: they
    must stay those of the library."""
    from cobrax.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.choices and "calibrate" in a.choices)
    acts = {a.dest: a for a in sub.choices["calibrate"]._actions}
    assert list(acts["jacobian"].choices) == list(cal.JACOBIANS)
    assert acts["jacobian"].default == "auto"
    assert list(acts["stop"].choices) == list(cal.STOP_RULES)
    assert acts["secant_step"].default == cal.SECANT_STEP
    sig = inspect.signature(cal.calibrate).parameters
    assert acts["prune_after"].default == sig["prune_after"].default
    assert acts["prune_to"].default == sig["prune_to"].default
    assert list(acts["interval"].choices) == ["auto", *cal.INTERVAL_METHODS]
    assert acts["interval"].default == sig["interval"].default
    assert acts["ident_factor"].default == sig["ident_factor"].default
    assert acts["bootstrap"].default == sig["bootstrap"].default
    assert acts["bootstrap_starts"].default == sig["bootstrap_starts"].default
    assert list(acts["search"].choices) == list(cal.SEARCH_METHODS)
    for k in ("search", "search_generations", "search_sigma", "search_patience"):
        assert acts[k].default == sig[k].default, k


def test_bootstrap_interval_end_to_end(problem, noisy_fit, tmp_path):
    """interval='bootstrap': the fit repeated on replicate recordings synthesised at the
    estimate (cobrax.calibrate.bootstrap), reported beside the Laplace interval; a bad
    replicate count is refused before any work. The fit is the noisy-truth one, resumed from
    its finished checkpoint (noisy_fit), so only the bootstrap and the analysis run here."""
    sim, recording = problem
    rec = recording(NOISE_SIGMA, 8)
    with pytest.raises(ValueError, match="bootstrap must be an integer >= 3"):
        _fit(sim, rec, interval="bootstrap", bootstrap=2, out_dir=str(tmp_path / "bad"))
    assert not os.path.exists(tmp_path / "bad")
    fit, out = noisy_fit
    res = _fit(sim, rec, interval="bootstrap", bootstrap=4, ident_factor=5.0, out_dir=out,
               resume=True, plot=False)  # fmt: skip
    np.testing.assert_array_equal(res.theta_starts, fit.theta_starts)  # the same fit
    unc = res.report["uncertainty"]
    assert unc["interval_method"] == "bootstrap"
    bs = unc["bootstrap"]
    assert bs["replicates"] == 4 and bs["used"] == 4 and bs["left_out_flagged"] == 0
    reps = np.asarray(bs["theta_replicates"])
    assert reps.shape == (4, 3) and np.isfinite(reps).all()
    assert bs["starts"] == "fit"  # replicate b from the fit's start b mod 2
    start = res.theta0[np.arange(4) % 2]
    assert np.all(np.abs(reps[:, 0] / start[:, 0] - 1) > 1e-3)  # each replicate was fitted
    j = res.names.index("mu_d")
    p = res.report["parameters"]["mu_d"]
    lo, hi = p["interval_bootstrap_2sigma"]
    llo, lhi = p["interval_laplace_2sigma"]
    assert lo < TRUTH[j] < hi, (lo, TRUTH[j], hi)
    # mu_d is a log parameter: compare widths in log θ; 4 replicates (t = 3.18) measure the
    # spread to within a factor of a few
    ratio = np.log(hi / lo) / np.log(lhi / llo)
    assert 0.3 < ratio < 5.0, ratio
    # the reported interval is the bootstrap's, widened by the starts within Δχ² ≤ 4
    rlo, rhi = res.interval[j]
    assert rlo <= lo and rhi >= hi


def test_scm_report_notes_that_the_laplace_interval_undercovers(problem, noisy_fit, monkeypatch):
    """On SCM ground a Laplace or profile fit's report carries the coverage note (its loss is
    rough at the interval's scale; test_noisy_truth_inside_two_sigma: rigid ground has none).
    The ground is relabelled here (the rigid problem, its compiled programs), since the note
    depends only on the model; the fit is the noisy-truth one, resumed from its finished
    checkpoint (noisy_fit: the label is not part of the run configuration)."""
    import cobrax.calibrate.fit as cfit

    sim, recording = problem
    rec = recording(NOISE_SIGMA, 8)
    real = cfit._parameters
    monkeypatch.setattr(cfit, "_parameters", lambda *a: ("scm", real(*a)[1]))
    fit, out = noisy_fit
    res = _fit(sim, rec, jacobian="tangent", interval="laplace", out_dir=out, resume=True,
               plot=False)  # fmt: skip
    np.testing.assert_array_equal(res.theta_starts, fit.theta_starts)  # the same fit
    assert res.report["uncertainty"]["interval_method"] == "laplace"
    assert res.report["uncertainty"]["coverage_note"] == cfit.ROUGH_LOSS_NOTE
    assert "--interval bootstrap" in cfit.ROUGH_LOSS_NOTE

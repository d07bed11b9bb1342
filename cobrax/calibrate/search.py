"""A global search before the local fit: CMA-ES over the raw parameters (docs/calibration.md §12).

Why. On SCM ground the simulated function of the soil parameters jumps on small scales (nodes
enter and leave footprints, bulldozing moves soil by thresholds), so the loss of a fit to precise
data is a narrow dent dented at every scale a Jacobian sees: along one parameter it rises roughly
in proportion to the distance from the truth, in steps, not as a parabola. Levenberg–Marquardt
assumes the parabola and stops in the first dent (docs/calibration.md §12 has the measured
landscape). CMA-ES uses only the ranks of the losses of a population, so steps and dents
smaller than its spread do not stop it, and it narrows its spread as it closes in.

The search. pycma's CMA-ES (:mod:`cma`, N. Hansen's reference implementation) in the raw
(log/logit, :mod:`cobrax.reparam`) coordinates: the mean starts at the nominal guess, the
per-coordinate standard deviation is ``sigma`` × the width of the initial-guess range
(:meth:`cobrax.reparam.ParamSet.raw_box`), the population is the run's ``starts``, and each
generation is one batch of forward rollouts (the screening program: no tangents). It ends after
``generations``, when the lowest loss has fallen by less than one unit of χ² (N ΔL / σ², with
σ² = N L_best / dof) over the last ``patience`` generations, or when CMA-ES's own tests end it
(its step size below 1e-4 raw units: 0.01 % of a log parameter). The ``keep`` lowest points of
all it evaluated become the local fit's starts (:func:`cobrax.calibrate.calibrate` polishes them
with its Levenberg–Marquardt iterations, and takes the uncertainty there).

Non-finite losses (a diverged rollout) rank last. Resume: each generation's points and losses go
to ``DIR/checkpoints/search.npz`` (atomically); a resumed run replays them through a new CMA-ES
drawn from the same seed, checks that it asks for the same points, and goes on from there.
"""

from __future__ import annotations

import hashlib
import json
import os
import time

import numpy as np

from cobrax import io

#: ``search=`` choices of :func:`cobrax.calibrate.calibrate`
SEARCH_METHODS = ("none", "cmaes")
#: CMA-ES's own end: its step size (× the largest coordinate scale) below this, in raw units
TOLX = 1e-4


def run_digest(run_cfg: dict) -> str:
    """A digest of the run configuration (parameters, settings, targets) a search log belongs to."""
    text = json.dumps(run_cfg, sort_keys=True, default=io._json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _ranking_values(f: np.ndarray) -> np.ndarray:
    """Losses for CMA-ES's ranking: non-finite ones after every finite one."""
    f = np.asarray(f, np.float64)
    ok = np.isfinite(f)
    worst = np.max(f[ok]) if ok.any() else 0.0
    return np.where(ok, f, abs(worst) * 10.0 + 1e30)


def _empty(P: int, population: int):
    return np.zeros((0, population, P)), np.zeros((0, population)), np.zeros((0,))


def _finite_min(f) -> float:
    f = np.asarray(f, np.float64)
    f = f[np.isfinite(f)]
    return float(f.min()) if f.size else float("nan")


def _load_log(path: str | None, digest: str, P: int, population: int):
    """(X (G, pop, P), f (G, pop), step sizes (G,)) of a saved search of this run, or empty
    arrays (no log, or one of another run or shape)."""
    if path is None or not os.path.isfile(path):
        return _empty(P, population)
    z = io.load_npz(path)
    if str(z.get("run", "")) != digest or z["X"].shape[1:] != (population, P):
        return _empty(P, population)
    return z["X"], z["f"], z["sigma"]


def cmaes_search(
    loss_batch,
    center_u: np.ndarray,
    scale_u: np.ndarray,
    *,
    population: int,
    generations: int,
    keep: int,
    dof: int,
    patience: int = 15,
    seed: int = 0,
    log_path: str | None = None,
    digest: str = "",
    resume: bool = False,
    progress=None,
) -> tuple[np.ndarray, dict]:
    """CMA-ES on ``loss_batch(U (population, P)) -> (population,)`` losses (host float64).

    center_u (P,), scale_u (P,): the raw mean and per-coordinate standard deviation to start
    from; keep: how many of the lowest points evaluated to return; dof: the fit's degrees of
    freedom (the χ² unit of the stall test); patience: generations without a χ² unit of progress
    that end it; log_path, digest: the saved log and the run it belongs to (``resume`` replays
    it); progress: a callable ``(generation, best_loss, sigma)`` or None.

    Returns ``(U (keep, P) raw, report)``; the report lists each generation's lowest loss and
    step size, the number of evaluations, why it ended and its wall time.
    """
    import cma

    center_u = np.asarray(center_u, np.float64)
    scale_u = np.asarray(scale_u, np.float64)
    P = center_u.shape[0]
    if population < 2:
        raise ValueError(f"search: the CMA-ES population (starts) must be >= 2, got {population}")
    rng = np.random.default_rng(seed)
    opts = {
        "popsize": int(population),
        "CMA_stds": scale_u.tolist(),
        "randn": lambda *shape: rng.standard_normal(shape),
        "seed": np.nan,  # our own generator: pycma leaves numpy's global one alone
        "tolx": TOLX,
        "tolfun": 0.0,
        "tolfunhist": 0.0,
        "tolflatfitness": 10**9,
        "verbose": -9,
        "verb_log": 0,
        "verb_disp": 0,
    }
    es = cma.CMAEvolutionStrategy(center_u.tolist(), 1.0, opts)
    X_log, f_log, s_log = (
        _load_log(log_path, digest, P, population) if resume else _empty(P, population)
    )
    replayed = 0
    for g in range(X_log.shape[0]):  # a resumed search: the same draws, the same ranking
        X = np.asarray(es.ask(), np.float64)
        if not np.allclose(X, X_log[g], rtol=0, atol=1e-12):
            break
        es.tell(list(X), _ranking_values(f_log[g]).tolist())
        replayed += 1
    if replayed < X_log.shape[0]:  # a log that does not replay (another pycma): start again
        rng = np.random.default_rng(seed)  # the sampler's closure reads this name
        es = cma.CMAEvolutionStrategy(center_u.tolist(), 1.0, opts)
        X_log, f_log, s_log = _empty(P, population)
        replayed = 0
    t0 = time.perf_counter()
    X_all, f_all, sigma_hist = list(X_log), list(f_log), [float(v) for v in s_log]
    best_hist = [_finite_min(f) for f in f_all]

    def settled() -> bool:  # no χ² unit of progress over the last ``patience`` generations
        g = len(best_hist)
        if g <= patience:
            return False
        best = _finite_min(best_hist)
        before = _finite_min(best_hist[: g - patience])
        return bool(np.isfinite(best) and before - best < best / max(dof, 1))

    reason = "generations"
    while len(f_all) < generations:
        if settled():
            reason = "settled"
            break
        stop = es.stop()
        if stop:
            reason = "cmaes_" + "_".join(sorted(stop))
            break
        X = np.asarray(es.ask(), np.float64)
        f = np.asarray(loss_batch(X), np.float64).reshape(population)
        es.tell(list(X), _ranking_values(f).tolist())
        X_all.append(X)
        f_all.append(f)
        best_hist.append(_finite_min(f))
        sigma_hist.append(float(es.sigma))
        if log_path is not None:
            io.write_npz(log_path, X=np.stack(X_all), f=np.stack(f_all),
                         sigma=np.asarray(sigma_hist), run=np.asarray(digest))  # fmt: skip
        if progress is not None:
            progress(len(f_all), _finite_min(best_hist), float(es.sigma))
    X_cat = np.concatenate(X_all) if X_all else np.zeros((0, P))
    f_cat = np.concatenate(f_all) if f_all else np.zeros((0,))
    order = np.argsort(np.where(np.isfinite(f_cat), f_cat, np.inf), kind="stable")
    picked: list[int] = []
    for i in order:  # the lowest distinct points (a point can be drawn once only, but be safe)
        if all(not np.array_equal(X_cat[i], X_cat[j]) for j in picked):
            picked.append(int(i))
        if len(picked) == keep:
            break
    U = X_cat[picked]
    report = dict(
        method="cmaes",
        population=int(population),
        generations=len(f_all),
        replayed_generations=replayed,
        evaluations=int(f_cat.size),
        not_finite=int(np.sum(~np.isfinite(f_cat))),
        stop_reason=reason,
        patience=int(patience),
        best_loss_per_generation=[float(v) if np.isfinite(v) else None for v in best_hist],
        step_size_per_generation=sigma_hist,
        center_raw=center_u.tolist(),
        scale_raw=scale_u.tolist(),
        kept_losses=[float(f_cat[i]) for i in picked],
        wall_s=time.perf_counter() - t0,
    )
    return U, report

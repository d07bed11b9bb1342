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
#: CMA-ES's own end: every coordinate's step (and evolution path) below this, in raw units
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


def _empty(shape: tuple):
    """An empty log of batches of ``shape`` (population, P) or (rows, population, P)."""
    return np.zeros((0, *shape)), np.zeros((0, *shape[:-1])), np.zeros((0, *shape[:-2]))


def _finite_min(f) -> float:
    f = np.asarray(f, np.float64)
    f = f[np.isfinite(f)]
    return float(f.min()) if f.size else float("nan")


def _load_log(path: str | None, digest: str, shape: tuple):
    """(X (G, *shape), f (G, *shape[:-1]), step sizes (G, *shape[:-2])) of a saved search of
    this run whose batches have ``shape`` ((population, P), or (rows, population, P) for
    :func:`cmaes_search_rows`), or empty arrays (no log, or one of another run or shape)."""
    if path is None or not os.path.isfile(path):
        return _empty(shape)
    z = io.load_npz(path)
    if str(z.get("run", "")) != digest or z["X"].shape[1:] != tuple(shape):
        return _empty(shape)
    return z["X"], z["f"], z["sigma"]


class _Strategy:
    """One CMA-ES run (pycma) with its own normal sampler drawn from ``seed`` and the per-
    generation record the stop tests read."""

    def __init__(self, center_u, scale_u, population: int, seed: int):
        import cma

        self.rng = np.random.default_rng(seed)
        opts = {
            "popsize": int(population),
            "CMA_stds": np.asarray(scale_u, np.float64).tolist(),
            "randn": lambda *shape: self.rng.standard_normal(shape),
            "seed": np.nan,  # our own generator: pycma leaves numpy's global one alone
            "tolx": TOLX,
            "tolfun": 0.0,
            "tolfunhist": 0.0,
            "tolflatfitness": 10**9,
            "verbose": -9,
            "verb_log": 0,
            "verb_disp": 0,
        }
        self.es = cma.CMAEvolutionStrategy(np.asarray(center_u, np.float64).tolist(), 1.0, opts)
        self.X: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.best: list[float] = []
        self.sigma: list[float] = []
        self.reason: str | None = None

    def ask(self) -> np.ndarray:
        return np.asarray(self.es.ask(), np.float64)

    def tell(self, X, f, sigma=None) -> None:
        f = np.asarray(f, np.float64)
        self.es.tell(list(X), _ranking_values(f).tolist())
        self.X.append(np.asarray(X, np.float64))
        self.f.append(f)
        self.best.append(_finite_min(f))
        self.sigma.append(float(self.es.sigma) if sigma is None else float(sigma))

    def check_stop(self, generations: int, patience: int, dof: int) -> bool:
        """Set and return whether this run has ended: ``generations`` done, no χ² unit of
        progress over the last ``patience`` generations (``settled``), or CMA-ES's own tests."""
        if self.reason is None:
            g = len(self.best)
            if g >= generations:
                self.reason = "generations"
            elif g > patience:
                best, before = _finite_min(self.best), _finite_min(self.best[: g - patience])
                if np.isfinite(best) and before - best < best / max(dof, 1):
                    self.reason = "settled"
            if self.reason is None:
                stop = self.es.stop()
                if stop:
                    self.reason = "cmaes_" + "_".join(sorted(stop))
        return self.reason is not None

    def lowest(self, keep: int):
        """(U (keep, P), losses (keep,)): the lowest distinct points evaluated."""
        X = np.concatenate(self.X)
        f = np.concatenate(self.f)
        order = np.argsort(np.where(np.isfinite(f), f, np.inf), kind="stable")
        picked: list[int] = []
        for i in order:
            if all(not np.array_equal(X[i], X[j]) for j in picked):
                picked.append(int(i))
            if len(picked) == keep:
                break
        return X[picked], f[picked]

    def report(self, kept_losses, replayed: int, patience: int, wall: float) -> dict:
        f = np.concatenate(self.f) if self.f else np.zeros(0)
        return dict(
            method="cmaes",
            population=int(self.es.popsize),
            generations=len(self.f),
            replayed_generations=int(replayed),
            evaluations=int(f.size),
            not_finite=int(np.sum(~np.isfinite(f))),
            stop_reason=self.reason,
            patience=int(patience),
            best_loss_per_generation=[float(v) if np.isfinite(v) else None for v in self.best],
            step_size_per_generation=list(self.sigma),
            kept_losses=[float(v) for v in kept_losses],
            wall_s=wall,
        )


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
    center_u = np.asarray(center_u, np.float64)
    scale_u = np.asarray(scale_u, np.float64)
    P = center_u.shape[0]
    if population < 2:
        raise ValueError(f"search: the CMA-ES population (starts) must be >= 2, got {population}")
    run = _Strategy(center_u, scale_u, population, seed)
    X_log, f_log, s_log = (
        _load_log(log_path, digest, (population, P)) if resume else _empty((population, P))
    )
    replayed = 0
    for g in range(X_log.shape[0]):  # a resumed search: the same draws, the same ranking
        X = run.ask()
        if not np.allclose(X, X_log[g], rtol=0, atol=1e-12):
            break
        run.tell(X, f_log[g], s_log[g])
        replayed += 1
    if replayed < X_log.shape[0]:  # a log that does not replay (another pycma): start again
        run = _Strategy(center_u, scale_u, population, seed)
        replayed = 0
    t0 = time.perf_counter()
    while not run.check_stop(generations, patience, dof):
        X = run.ask()
        run.tell(X, np.asarray(loss_batch(X), np.float64).reshape(population))
        if log_path is not None:
            io.write_npz(log_path, X=np.stack(run.X), f=np.stack(run.f),
                         sigma=np.asarray(run.sigma), run=np.asarray(digest))  # fmt: skip
        if progress is not None:
            progress(len(run.f), _finite_min(run.best), run.sigma[-1])
    U, kept = run.lowest(keep)
    rep = run.report(kept, replayed, patience, time.perf_counter() - t0)
    rep.update(center_raw=center_u.tolist(), scale_raw=scale_u.tolist())
    return U, rep


def cmaes_search_rows(
    loss_rows,
    center_u: np.ndarray,
    scale_u: np.ndarray,
    *,
    rows: int,
    population: int,
    generations: int,
    dof: int,
    patience: int = 15,
    seed: int = 0,
    log_path: str | None = None,
    digest: str = "",
    resume: bool = False,
    progress=None,
) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """``rows`` independent CMA-ES runs in lockstep, each on its own loss: ``loss_rows(X (rows,
    population, P)) -> (rows, population)`` evaluates every run's population in one batch (a
    bootstrap replicate per row). Run b draws from ``seed + b``; a run that has ended keeps its
    last population in the batch (its losses are not read) until every run has ended.
    ``log_path``, ``digest``, ``resume``: as :func:`cmaes_search` (each generation's batch saved;
    a resumed search replays the saved batches and evaluates none of them again).

    Returns ``(U (rows, P) each run's lowest point, L (rows,) its loss, reports)``.
    """
    center_u = np.asarray(center_u, np.float64)
    P = center_u.shape[0]

    def fresh():  # the runs, and each run's last population
        runs = [_Strategy(center_u, scale_u, population, seed + b) for b in range(rows)]
        return runs, [None] * rows

    runs, last = fresh()
    shape = (rows, population, P)
    X_log, f_log, s_log = _load_log(log_path, digest, shape) if resume else _empty(shape)
    t0 = time.perf_counter()
    logged: list = []  # (X, f, sigma) of every generation so far, for the log
    replayed = 0
    while not all([r.check_stop(generations, patience, dof) for r in runs]):
        X = np.stack(
            [
                r.ask() if r.reason is None or last[b] is None else last[b]
                for b, r in enumerate(runs)
            ]
        )
        g = len(logged)
        sig = None
        if g < X_log.shape[0]:  # a resumed search: the saved batch
            if not np.allclose(X, X_log[g], rtol=0, atol=1e-12):  # it does not replay: again
                (runs, last), logged, replayed = fresh(), [], 0
                X_log, f_log, s_log = _empty(shape)
                continue
            f, sig = f_log[g], s_log[g]
            replayed += 1
        else:
            f = np.asarray(loss_rows(X), np.float64).reshape(rows, population)
        for b, r in enumerate(runs):
            if r.reason is None:
                r.tell(X[b], f[b], None if sig is None else sig[b])
                last[b] = X[b]
        logged.append((X, f, np.array([r.sigma[-1] if r.sigma else np.nan for r in runs])))
        if log_path is not None and replayed < len(logged):
            Xs, fs, ss = (np.stack(a) for a in zip(*logged))
            io.write_npz(log_path, X=Xs, f=fs, sigma=ss, run=np.asarray(digest))
        if progress is not None:
            progress(len(logged), sum(r.reason is not None for r in runs), rows)
    wall = time.perf_counter() - t0
    out = [r.lowest(1) for r in runs]
    U = np.concatenate([u for u, _ in out])
    L = np.concatenate([f for _, f in out])
    reports = [r.report(f, replayed, patience, wall) for r, (_, f) in zip(runs, out)]
    return U, L, reports

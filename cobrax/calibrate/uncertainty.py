"""Uncertainty and identifiability at the estimate: Laplace / Gauss–Newton covariance, Fisher
eigen-analysis, the multi-start interval and the convergence check."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


def residual_dof(n_resid: int, n_params: int, n_nuisance: int = 0) -> int:
    """Degrees of freedom of the residual variance σ² = ‖r‖² / dof (at least 1)."""
    return max(n_resid - n_params - n_nuisance, 1)


def identifiability(
    J,
    r,
    names: Sequence[str],
    *,
    n_nuisance: int = 0,
    rel_threshold: float = 1e-4,
    max_sigma_log: float = 1.0,
) -> dict:
    """Gauss–Newton / Laplace uncertainty and Fisher eigen-analysis.

    Args:
        J: (N, P) Jacobian of the residual w.r.t. log θ at the optimum.  r: (N,) residual.
        names: (P,) parameter names.  n_nuisance: other fitted degrees of freedom (alignment).
        rel_threshold: eigenvalues of JᵀJ below ``rel_threshold · λ_max`` are unidentifiable
            (numerically degenerate: the data see only a combination, whatever the noise).
        max_sigma_log: an eigen-direction v_k whose standard deviation √(σ²/λ_k) in log θ
            exceeds this is unidentifiable too (statistically unconstrained at this noise level:
            1.0 means a 2σ interval wider than a factor e² either way).

    Returns:
        dict with ``sigma2`` (residual variance), ``sigma_log`` (P,) standard deviations of
        log θ (inf where the direction carries no information), ``cov_log`` (P, P),
        ``eigenvalues`` (P,) of JᵀJ ascending, ``relative_eigenvalues``, ``eigenvectors`` (P, P)
        columns, ``unidentifiable`` (list of directions: eigenvalue, relative, combination
        {name: loading}, sigma_log along it, reason, text) and ``identifiable`` (P,) bools
        (False for every parameter loading ≥ 0.2 on an unidentifiable direction).
    """
    J = np.asarray(J, np.float64)
    r = np.asarray(r, np.float64)
    if not (np.isfinite(J).all() and np.isfinite(r).all()):
        raise FloatingPointError("non-finite residual or Jacobian at the optimum (diverged?)")
    n, p = J.shape
    dof = residual_dof(n, p, n_nuisance)
    s2 = float(r @ r / dof)
    lam, V = np.linalg.eigh(J.T @ J)
    lam = np.maximum(lam, 0.0)
    lmax = float(lam.max()) if lam.size else 0.0
    rel = lam / lmax if lmax > 0 else np.zeros_like(lam)
    with np.errstate(divide="ignore"):
        inv = np.where(lam > 0, 1.0 / np.where(lam > 0, lam, 1.0), np.inf)
    with np.errstate(invalid="ignore"):
        sig_dir = np.sqrt(s2 * inv)  # 1σ along each eigen-direction, log θ units
    degenerate = rel < rel_threshold
    loose = ~degenerate & (sig_dir > max_sigma_log)
    weak = degenerate | loose
    V2 = V**2
    with np.errstate(invalid="ignore"):
        contrib = np.where(V2 > 1e-30, V2 * inv[None, :], 0.0)
    var = s2 * contrib.sum(1)
    cov = s2 * (V * np.where(np.isfinite(inv), inv, 0.0)) @ V.T
    flagged = np.zeros(p, bool)
    dirs = []
    for k in np.flatnonzero(weak):
        v = V[:, k] * np.sign(V[np.argmax(np.abs(V[:, k])), k])
        flagged |= np.abs(v) >= 0.2
        comb = {nm: float(c) for nm, c in zip(names, v) if abs(c) >= 0.05}
        text = " ".join(f"{c:+.3f}*log({nm})" for nm, c in comb.items())
        reason = (
            f"relative eigenvalue {rel[k]:.2e} < {rel_threshold:g}"
            if degenerate[k]
            else f"sigma along it {sig_dir[k]:.3g} > {max_sigma_log:g} (log units)"
        )
        dirs.append(
            dict(
                eigenvalue=float(lam[k]),
                relative=float(rel[k]),
                sigma_log=float(sig_dir[k]) if np.isfinite(sig_dir[k]) else None,
                combination=comb,
                reason=reason,
                text=text,
            )
        )
    return dict(
        sigma2=s2,
        dof=dof,
        sigma_log=np.sqrt(var),
        cov_log=cov,
        eigenvalues=lam,
        relative_eigenvalues=rel,
        eigenvectors=V,
        unidentifiable=dirs,
        identifiable=~flagged,
        rel_threshold=rel_threshold,
        max_sigma_log=max_sigma_log,
    )


#: Δχ² of one parameter's 2σ (95.4 %) profile-likelihood interval
DELTA_CHI2_2SIGMA = 4.0


#: ``interval=`` choices of :func:`cobrax.calibrate.calibrate` (``"auto"``: :func:`interval_for`)
INTERVAL_METHODS = ("laplace", "profile", "bootstrap")
#: a parameter is identifiable iff its 2σ interval is finite and at least this many times
#: narrower than its prior range (:func:`interval_identifiable`)
IDENT_FACTOR = 10.0
#: raw-unit reach of a profile search either side of the estimate (log θ: a factor e^8)
PROFILE_SPAN = 8.0


def confirm_band(rel: float, dof: int | None, delta_chi2: float = DELTA_CHI2_2SIGMA) -> float:
    """The relative loss band within which another start confirms the best (L ≤ (1 + band)·L_b):
    ``rel``, and given the residual ``dof`` also Δχ² = dof·ΔL/L_b ≤ ``delta_chi2``. Shared by
    the run's stop rule (:func:`run_should_stop`) and the report (:func:`convergence`)."""
    return rel if dof is None else min(rel, delta_chi2 / max(dof, 1))


def multistart_interval(
    interval, theta_starts, final_losses, best: int, sigma2: float, n_resid: int,
    delta_chi2: float = DELTA_CHI2_2SIGMA,
) -> dict:  # fmt: skip
    """Widen the local (Laplace) 2σ intervals by the other starts that fit as well as the best.

    A start s whose loss L_s is within Δχ²_s = N (L_s − L_b) / σ² ≤ ``delta_chi2`` of the best's
    L_b is a point where the likelihood is inside the 2σ region of a one-parameter profile:
    the profile of parameter j at θ_s,j is at most L_s, so θ_s,j lies inside the profile
    likelihood's 2σ interval of j. The Laplace interval, from the curvature at the best point,
    misses such points where the valley of good fits is curved or has several minima (measured:
    two H100 runs of the headline fit ended at φ 24.9 ± 1.0° and 33.4 ± 1.0° with Δχ² 0.8
    between their losses, before :class:`Target` fitted samples as recorded). Returned
    interval per parameter: the hull of the Laplace interval and every such start's value; a
    lower bound of the profile interval, tighter with more starts.

    Args:
        interval: (P, 2) Laplace 2σ intervals at the best.  theta_starts: (S, P) every start's
            final estimate.  final_losses: (S,) their losses (mean squared residual; inf/NaN
            where diverged).  best: the best start.  sigma2: residual variance σ² (per
            residual, from :func:`identifiability`).  n_resid: N residuals in the loss.
        delta_chi2: the threshold (4: 2σ of one parameter).

    Returns:
        dict with ``interval`` (P, 2), ``members`` (indices of the starts within the threshold,
        the best included), ``delta_chi2`` (S,) of every start (inf where non-finite) and
        ``widened`` (P,) bools (the hull is wider than the Laplace interval).
    """
    interval = np.asarray(interval, np.float64)
    th = np.asarray(theta_starts, np.float64)
    L = np.asarray(final_losses, np.float64)
    L = np.where(np.isfinite(L), L, np.inf)
    with np.errstate(invalid="ignore"):
        d = n_resid * (L - L[best]) / max(float(sigma2), np.finfo(np.float64).tiny)
    d = np.where(np.isfinite(d), d, np.inf)
    members = np.flatnonzero(d <= delta_chi2)
    vals = th[members]
    lo = np.fmin(interval[:, 0], vals.min(0))
    hi = np.fmax(interval[:, 1], vals.max(0))
    out = np.stack([lo, hi], 1)
    widened = (lo < interval[:, 0]) | (hi > interval[:, 1])
    return dict(interval=out, members=members, delta_chi2=d, widened=widened)


def convergence(
    history, final, best: int, near: float = 0.1, window: int = 2, stall=0.01, best_converged=None,
    dof: int | None = None, delta_chi2: float = DELTA_CHI2_2SIGMA,
):  # fmt: skip
    """Is the best start's end point the minimum the intervals assume? Two checks:

    * agreement: the number of starts whose final loss is within ``near`` (relative) of the
      best and, given the residual ``dof``, also within ``delta_chi2`` units of χ²
      (dof·ΔL/L_b, the multi-start interval's threshold). With 441 dof, 10 % is 44 units: a
      start that far is a statistically different point and confirms nothing (measured on the
      H200 headline: the nearest other start ended 15.8 units above the best, and
      the truth's loss was 21 units below it);
    * settling: the best start's loss decrease over its last ``window`` iterations as a
      fraction of its whole decrease (so a noise-free fit that reaches rounding level counts as
      converged).

    ``confirmed`` when at least two starts agree and that fraction is at most ``stall``. The
    Laplace intervals are local: an unconverged or single-basin fit can put the truth outside
    them (measured on SCM over 5 s with 2 starts and 6 LM steps: the loss at the truth,
    2.20e-6 m², was below the estimate's 2.85e-6, and the truth lay outside the 2σ interval of
    φ and k). ``history`` (steps, S) are the losses before each step, ``final`` (S,) after the
    last. ``best_converged``: whether the LM's own per-start test (``tol``) stopped the best
    start; if so, the loss counts as no longer falling whatever its last decrease (a noise-free
    fit can still gain 10 % per step near 1e-9 m²)."""
    final = np.asarray(final, np.float64)
    seq = np.append(np.asarray(history, np.float64).reshape(-1, final.size)[:, best], final[best])
    seq = seq[np.isfinite(seq)]
    k = min(window, seq.size - 1)
    lb = float(final[best])
    total = float(seq[0] - lb) if seq.size else 0.0
    change = float((seq[-1 - k] - lb) / total) if k > 0 and total > 0 else (0.0 if k else None)
    # losses under 1e-9 of the starting loss are rounding level: equal for this purpose
    floor = 1e-9 * float(seq[0]) if seq.size else 0.0
    rel = confirm_band(near, dof, delta_chi2)
    n_near = int(np.sum(final <= max((1.0 + rel) * lb, floor)))
    settled = bool(best_converged) or (change is not None and change <= stall)
    ok = n_near >= 2 and settled
    why = []
    if n_near < 2:
        within = f"{near:.0%}" if dof is None else f"{rel:.2%} (Δχ² ≤ {delta_chi2:g})"
        why.append(f"only {n_near} of {final.size} starts ended within {within} of the best loss")
    if not settled:
        why.append(
            "the loss was still falling"
            + (
                f" (by {change:.1%} of its total decrease over the last {k} iterations)"
                if change is not None
                else ""
            )
        )
    note = (
        "the best start looks converged and is confirmed by another start"
        if ok
        else "the best estimate is not confirmed as the minimum ("
        + "; ".join(why)
        + "): its 2σ intervals assume it is; run more --starts or --steps"
    )
    return dict(
        confirmed=bool(ok), starts_near_best=n_near, near=rel, last_rel_decrease=change,
        window=k, stall=stall, best_converged=best_converged, note=note,
    )  # fmt: skip


class Estimate(NamedTuple):
    """The best start's estimate and its uncertainty (host NumPy; see :func:`estimate`)."""

    theta: np.ndarray  # (P,) physical
    sigma: np.ndarray  # (P,) 1σ, physical (θ·σ_log)
    sigma_log: np.ndarray  # (P,) 1σ of log θ
    interval: np.ndarray  # (P, 2) reported 2σ interval (Laplace or profile, ∪ multi-start)
    analysis: dict  # identifiability()'s dict + laplace_interval, multistart, profile, rule
    theta_starts: np.ndarray  # (S, P) every start's end point
    final: np.ndarray  # (S,) final loss (inf where not finite)
    best: int


def estimate(
    pset, u_fin, r_all, Ju_all, n_nuisance, rel_threshold, max_sigma_log, *,
    interval: str = "laplace", jac=None, batch: int | None = None, prior=None,
    ident_factor: float = IDENT_FACTOR, profile_steps: int = 20, boot=None,
) -> Estimate:  # fmt: skip
    """The best start of ``u_fin`` (S, P raw) by final loss, and its uncertainty from the
    residuals ``r_all`` (S, N) and their Jacobian ``Ju_all`` (S, N, P) with respect to u.

    ``interval="laplace"``: the Laplace interval from J = ∂r/∂log θ (:func:`identifiability`),
    clipped to a bounded parameter's bounds. ``"profile"``: the profile-likelihood interval
    (:func:`profile_intervals`, ``jac(U (B, P)) -> (r, ∂r/∂u)`` evaluating ``batch`` rows a
    call, ``profile_steps`` rounds). ``"bootstrap"``: the parametric bootstrap
    (:mod:`cobrax.calibrate.bootstrap`; ``boot(u_best, r_best, sigma2, best) -> dict`` with the
    interval (P, 2) under ``"interval"``, run by the caller's programs). Each is then widened
    to every start within Δχ² ≤ 4
    (:func:`multistart_interval`). Identifiable (:func:`interval_identifiable`): the interval
    is finite and ``ident_factor`` times narrower than ``prior`` ((P, 2) ranges,
    :func:`prior_range`), and the parameter loads (|v_j| ≥ 0.2) on no numerically degenerate
    Fisher direction (relative eigenvalue < ``rel_threshold``: there σ² (JᵀJ)⁻¹ and the
    profile measure rounding, not information)."""
    method = interval_method_check(interval)
    final = np.sum(r_all**2, 1) / r_all.shape[1]
    final = np.where(np.isfinite(final), final, np.inf)
    best = int(np.argmin(final))
    u_best = np.asarray(u_fin[best], np.float64)
    theta = np.asarray(pset.to_physical(jnp.asarray(u_best)))
    dl = np.asarray(pset.dlogtheta_du(jnp.asarray(u_best)))
    J_log = Ju_all[best] / dl[None, :]
    ana = identifiability(
        J_log,
        r_all[best],
        pset.names,
        n_nuisance=n_nuisance,
        rel_threshold=rel_threshold,
        max_sigma_log=max_sigma_log,
    )
    sl = ana["sigma_log"]
    with np.errstate(over="ignore", invalid="ignore"):
        interval = np.stack([theta * np.exp(-2 * sl), theta * np.exp(2 * sl)], 1)
    # a bounded (logit) parameter's interval cannot leave its bounds
    lo_b = np.asarray([s.lo for s in pset.specs])
    hi_b = np.asarray([s.hi for s in pset.specs])
    interval = np.clip(interval, lo_b[:, None], hi_b[:, None])
    with np.errstate(invalid="ignore"):
        sigma = theta * sl
    theta_starts = np.asarray(pset.to_physical(u_fin), np.float64)
    ana = dict(ana, laplace_interval=interval, interval_method=method)
    local = interval
    if method == "profile":
        if jac is None:
            raise ValueError("interval='profile' needs the residual Jacobian function jac")
        t0 = time.perf_counter()
        prof = profile_intervals(
            lambda U, fit: jac(U), u_best[None], r_all[best][None], Ju_all[best][None],
            ana["sigma2"], batch=batch, steps=profile_steps,
        )  # fmt: skip
        local = profile_to_physical(pset, prof.bound_u[0], prof.open[0])
        ana["profile_interval"] = local
        ana["profile"] = dict(prof._asdict(), wall_s=time.perf_counter() - t0)
    elif method == "bootstrap":
        if boot is None:
            raise ValueError("interval='bootstrap' needs the replicate fit function boot")
        t0 = time.perf_counter()
        bs = boot(u_best, r_all[best], float(ana["sigma2"]), best)
        local = np.asarray(bs["interval"], np.float64)
        ana["bootstrap_interval"] = local
        ana["bootstrap"] = dict(bs, wall_s=time.perf_counter() - t0)
    ms = multistart_interval(local, theta_starts, final, best, ana["sigma2"], int(r_all.shape[1]))
    ana["multistart"] = ms
    interval = ms["interval"]
    V, rel = np.asarray(ana["eigenvectors"]), np.asarray(ana["relative_eigenvalues"])
    degenerate = (np.abs(V[:, rel < rel_threshold]) >= 0.2).any(1)
    if prior is None:
        prior = np.stack([np.full(len(pset), np.nan)] * 2, 1)
    ok, ratio = interval_identifiable(
        interval, prior, [s.transform for s in pset.specs], ident_factor
    )
    ana.update(
        fisher_identifiable=np.asarray(ana["identifiable"]),
        identifiable=ok & ~degenerate,
        degenerate=degenerate,
        width_ratio=ratio,
        prior_range=np.asarray(prior, np.float64),
        ident_factor=float(ident_factor),
    )
    return Estimate(theta, sigma, sl, interval, ana, theta_starts, final, best)


def interval_method_check(method, allow_auto: bool = False) -> str:
    """``method`` if it is one of :data:`INTERVAL_METHODS` (or ``"auto"`` where allowed), else
    ValueError naming it."""
    known = INTERVAL_METHODS + (("auto",) if allow_auto else ())
    if not isinstance(method, str) or method not in known:
        raise ValueError(f"interval must be one of {list(known)}, got {method!r}")
    return method


def interval_for(method: str, model: str, optimizer: str) -> str:
    """The interval method ``"auto"`` stands for: the bootstrap on SCM ground, where the loss
    over seconds of contact is rough at the interval's scale and the Laplace and profile
    intervals undercover (docs/calibration.md "Coverage of the intervals"), when the optimiser
    is Levenberg–Marquardt (the bootstrap refits by it); the Laplace interval otherwise. Any
    other ``method`` is returned as given."""
    if method != "auto":
        return method
    return "bootstrap" if model == "scm" and optimizer == "lm" else "laplace"


def profile_to_physical(pset, bound_u, is_open) -> np.ndarray:
    """(P, 2) physical interval from raw profile bounds (P, 2); an open side is the parameter's
    bound (lo, hi; 0 and inf for a log parameter)."""
    th = np.asarray(pset.to_physical(jnp.asarray(bound_u.T)), np.float64).T
    lo = np.asarray([s.lo for s in pset.specs], np.float64)
    hi = np.asarray([s.hi for s in pset.specs], np.float64)
    return np.where(is_open, np.stack([lo, hi], 1), th)


class Profile(NamedTuple):
    """:func:`profile_intervals`'s result for F fits of P parameters (host NumPy)."""

    bound_u: np.ndarray  # (F, P, 2) raw bound of the 2σ profile interval, lower then upper
    open: np.ndarray  # (F, P, 2) bool: Δχ² stayed below the threshold out to PROFILE_SPAN
    converged: np.ndarray  # (F, P, 2) bool: the bound meets the tolerances (or is open)
    delta_chi2: np.ndarray  # (F, P, 2) Δχ² at the reported bound
    min_delta_chi2: np.ndarray  # (F,) lowest Δχ² met on any profile (< 0: a lower minimum)
    evaluations: int  # rows evaluated, padding included (each one residual + Jacobian)
    iterations: int  # rounds of evaluation (each one or more calls of jac)


def profile_intervals(
    jac, u_hat, r_hat, J_hat, sigma2, *, delta_chi2: float = DELTA_CHI2_2SIGMA,
    steps: int = 20, tol: float = 0.1, span: float = PROFILE_SPAN, radius: float = 1.0,
    batch: int | None = None,
) -> Profile:  # fmt: skip
    """Profile-likelihood 2σ intervals in the raw coordinates u, for F fits at once.

    For parameter j of fit f, the profile is χ²_j(t) = min over the other coordinates of
    ‖r(u)‖²/σ² with u_j = t; the interval's bounds are the t either side of û_j where
    Δχ² = χ²_j(t) − ‖r̂‖²/σ² = ``delta_chi2`` (4: 2σ of one parameter). Unlike the Laplace
    interval it follows a curved valley, and it is the same in any parameterisation of θ.

    Every (f, j, side) is one root-finding problem, all run as one batch (one call of ``jac``
    per round for every problem still open). Each round, from r and J at the current point,
    the Gauss–Newton model ‖r + J δ‖² is minimised over the free coordinates for each offset s
    of u_j, which gives the model's profile m(s) = c0 + c1 s + c2 s² (c2 the Schur complement
    of A = JᵀJ at j); the step is the root of m(s) = ‖r̂‖² + δχ²·σ² on that side, with the free
    coordinates at their conditional optimum for it, in a box trust region of half-width
    ``radius`` raw units. A step whose actual ‖r‖² departs from the model's by more than
    0.5 σ² and by a factor outside (1/4, 4) of the predicted change is rejected and the box
    halved; a good prediction doubles it (to at most 2·``radius``). The first step from the
    estimate is the Laplace bound (c1 = 0 there). A problem is done when Δχ² is within ``tol``
    of ``delta_chi2`` and the free coordinates' remaining model reduction is ≤ ``tol`` (χ²
    units), or when u_j reaches ``span`` raw units from û_j with Δχ² still below the threshold
    (an open side: θ's bound for a logit parameter, 0 or ∞ for a log one). After ``steps``
    rounds an unfinished side reports its last accepted point if that is inside the region
    (Δχ² ≤ ``delta_chi2``: a lower bound on the side's reach), else û_j, and is not
    ``converged``.

    Args:
        jac: ``jac(U (B, P), fit (B,) int) -> (r (B, N), J (B, N, P))``, J = ∂r/∂u, for rows of
            any fits (``fit`` says whose data each row uses). Called with ``batch`` rows each
            time (None: 2·F·P, every problem), padded by repeating a row, so a compiled ``jac``
            sees one shape.
        u_hat: (F, P) the estimates.  r_hat: (F, N) their residuals.  J_hat: (F, N, P) ∂r/∂u
            there.  sigma2: (F,) or scalar: the residual variance σ² (per residual) that makes
            ‖r‖²/σ² a χ² (estimated from the residuals or given).

    Returns:
        :class:`Profile`.
    """
    u_hat = np.atleast_2d(np.asarray(u_hat, np.float64))
    F, P = u_hat.shape
    r_hat = np.asarray(r_hat, np.float64).reshape(F, -1)
    J_hat = np.asarray(J_hat, np.float64).reshape(F, r_hat.shape[1], P)
    s2 = np.broadcast_to(np.asarray(sigma2, np.float64), (F,)).copy()
    s2 = np.maximum(s2, np.finfo(np.float64).tiny)
    S_hat = np.sum(r_hat**2, 1)
    # problems q = (f, j, side): side 0 lower, 1 upper
    fq, jq, sq = (a.ravel() for a in np.meshgrid(np.arange(F), np.arange(P), [0, 1], indexing="ij"))
    Q = fq.size
    sign = np.where(sq == 1, 1.0, -1.0)
    onej = np.eye(P, dtype=bool)[jq]  # (Q, P) the profiled coordinate
    u = u_hat[fq].copy()
    S = S_hat[fq].copy()
    A = np.einsum("qnp,qnk->qpk", J_hat[fq], J_hat[fq])
    b = np.einsum("qnp,qn->qp", J_hat[fq], r_hat[fq])
    sig = s2[fq]
    T = S_hat[fq] + delta_chi2 * sig
    uj_hat = u_hat[fq, jq]
    rad = np.full(Q, float(radius))  # the moves' box
    rin = np.full(Q, float(radius))  # the inner steps' box
    done = np.zeros(Q, bool)
    is_open = np.zeros(Q, bool)
    conv = np.zeros(Q, bool)
    dmin = np.zeros(F)
    n_eval = n_round = 0
    rows = np.arange(Q)
    # the bracket of the bound, as distances from û_j on the problem's side: a_in is reached
    # with Δχ² ≤ threshold (an upper bound of the profile there), a_out above it with the free
    # coordinates optimised (the profile itself); moves outside it bisect instead
    a_in = np.zeros(Q)
    a_out = np.full(Q, np.inf)
    for _ in range(steps + 1):
        # the model's profile at each current point: M is A with row/column j replaced by the
        # identity's, so M⁻¹ (b, A[:, j]) with their j-th entries zeroed solves the free block
        M = np.where(onej[:, :, None] | onej[:, None, :], 0.0, A)
        tr = np.trace(M, axis1=1, axis2=2) / max(P - 1, 1)
        M = (
            M
            + (onej[:, :, None] & onej[:, None, :])
            + (1e-10 * tr + 1e-300)[:, None, None] * (~onej[:, :, None] & np.eye(P, dtype=bool))
        )
        bf = np.where(onej, 0.0, b)
        aj = np.where(onej, 0.0, A[rows, :, jq])
        x_b = np.linalg.solve(M, bf[..., None])[..., 0]
        x_a = np.linalg.solve(M, aj[..., None])[..., 0]
        c0 = S - np.sum(bf * x_b, 1)
        c1 = 2.0 * (b[rows, jq] - np.sum(aj * x_b, 1))
        c2 = A[rows, jq, jq] - np.sum(aj * x_a, 1)
        red = (S - c0) / sig  # what re-optimising the free coordinates would gain (χ² units)
        # inner steps that shrank their box 1000-fold have found what they can: optimised
        red = np.where(rin < 1e-3 * radius, 0.0, red)
        gap = (S - T) / sig
        dist = sign * (u[rows, jq] - uj_hat)
        a_in = np.where(gap <= 0, np.maximum(a_in, dist), a_in)
        a_out = np.where((gap > tol) & (red <= tol), np.minimum(a_out, dist), a_out)
        at_edge = dist >= span - 1e-9
        fin = ~done & (red <= tol)
        hit = fin & (np.abs(gap) <= tol)
        narrow = ~done & (a_out - a_in <= 1e-6 * (1.0 + a_in))
        conv |= narrow
        done |= narrow
        u[narrow, jq[narrow]] = uj_hat[narrow] + sign[narrow] * a_in[narrow]  # inside: Δχ² ≤ 4
        S[narrow] = np.minimum(S[narrow], T[narrow])
        edge = fin & ~hit & at_edge & (gap < 0)
        conv |= hit | edge
        is_open |= edge
        done |= hit | edge | (rad < 1e-6)  # a collapsed trust region ends unconverged
        live = np.flatnonzero(~done)
        if live.size == 0 or n_round == steps:
            break
        inner = red > tol
        # move: the root of m(s) = T on this side (the model's minimum if none), in the box
        curved = c2 > 1e-12 * np.maximum(A[rows, jq, jq], 1e-300)
        c2s = np.where(curved, c2, 1.0)
        s_min = -c1 / (2.0 * c2s)
        gap_m = T - (c0 + c1 * s_min + c2s * s_min**2)
        s = np.where(gap_m > 0, s_min + sign * np.sqrt(np.maximum(gap_m, 0.0) / c2s), s_min)
        s = np.where(curved, s, sign * rad)
        s = np.clip(s, -rad, rad)
        a_new = dist + sign * s
        bisect = np.where(np.isfinite(a_out), 0.5 * (a_in + a_out), a_in + rad)
        a_new = np.where((a_new > a_in) & (a_new < a_out), a_new, bisect)
        a_new = np.clip(a_new, 0.0, span)
        s = np.where(inner, 0.0, uj_hat + sign * a_new - u[rows, jq])
        box = np.where(inner, rin, rad)[:, None]
        d = np.clip(-(x_b + x_a * s[:, None]), -box, box)
        d = np.where(onej, s[:, None], d)
        pred = S + 2.0 * np.sum(b * d, 1) + np.einsum("qp,qpk,qk->q", d, A, d)
        U = u[live] + d[live]
        r, J, calls = _batched(jac, U, fq[live], Q if batch is None else int(batch))
        n_eval += calls
        n_round += 1
        Sn = np.sum(r**2, 1)
        ok = np.isfinite(Sn) & np.isfinite(J).all((1, 2))
        np.minimum.at(dmin, fq[live[ok]], (Sn[ok] - S_hat[fq[live[ok]]]) / sig[live[ok]])
        ch_pred, ch_act = pred[live] - S[live], Sn - S[live]
        close = np.abs(Sn - pred[live]) <= 0.5 * sig[live]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(ch_pred != 0, ch_act / ch_pred, np.inf)
        good = close | ((ratio > 0.75) & (ratio < 4.0 / 3.0))
        fair = close | ((ratio > 0.25) & (ratio < 4.0))
        # an inner step is taken if it lowers ‖r‖²; a move is taken whatever its ‖r‖² (the
        # next inner steps re-optimise the free coordinates), its box set by the model's fit
        take = ok & np.where(inner[live], Sn < S[live], True)
        inn = inner[live]
        grow = take & good
        shrink = ~ok | (inn & ~take) | (~inn & ~fair)
        box = np.where(inn, rin[live], rad[live])
        box = np.where(grow, np.minimum(2.0 * box, 2.0 * radius), np.where(shrink, 0.5 * box, box))
        rad[live] = np.where(inn, rad[live], box)
        rin[live] = np.where(inn, box, np.where(take, float(radius), rin[live]))
        q = live[take]
        u[q], S[q] = U[take], Sn[take]
        A[q] = np.einsum("qnp,qnk->qpk", J[take], J[take])
        b[q] = np.einsum("qnp,qn->qp", J[take], r[take])
    # unfinished sides: the last point if inside the 2σ region, else the estimate
    keep = done | (S <= T)
    bound = np.where(keep, u[rows, jq], uj_hat)
    dchi = (np.where(keep, S, S_hat[fq]) - S_hat[fq]) / sig
    shape = (F, P, 2)
    return Profile(
        bound.reshape(shape), is_open.reshape(shape), conv.reshape(shape), dchi.reshape(shape),
        dmin, n_eval, n_round,
    )  # fmt: skip


def _batched(jac, U, fit, size):
    """``jac`` on the rows (U, fit) in calls of exactly ``size`` rows (the last padded with
    copies of its first row): (r, J) as float64 host arrays and the rows evaluated."""
    rs, Js, calls = [], [], 0
    for k in range(0, len(U), size):
        Uk, fk = U[k : k + size], fit[k : k + size]
        pad = size - len(Uk)
        if pad:
            Uk = np.concatenate([Uk, np.repeat(Uk[:1], pad, 0)])
            fk = np.concatenate([fk, np.repeat(fk[:1], pad, 0)])
        r, J = jac(Uk, fk)
        rs.append(np.asarray(r, np.float64)[: size - pad])
        Js.append(np.asarray(J, np.float64)[: size - pad])
        calls += size
    return np.concatenate(rs), np.concatenate(Js), calls


def prior_range(pset, nominal, init_ranges=None, init_spread: float = 3.0) -> np.ndarray:
    """(P, 2) each parameter's prior range: a logit parameter's bounds (lo, hi); a log
    parameter's initial-guess range (``init_ranges[name]``, else [nominal/``init_spread``,
    nominal·``init_spread``]), as :meth:`cobrax.reparam.ParamSet.sample` draws the starts."""
    ranges = dict(init_ranges or {})
    out = np.empty((len(pset.specs), 2))
    for j, s in enumerate(pset.specs):
        if s.transform == "logit":
            out[j] = s.lo, s.hi
        elif s.name in ranges:
            out[j] = ranges[s.name]
        else:
            out[j] = nominal[j] / init_spread, nominal[j] * init_spread
    return out


def interval_identifiable(interval, prior, transforms, factor: float = IDENT_FACTOR):
    """((P,) bools, (P,) width ratios): a parameter is identifiable iff its 2σ interval is
    finite and ``factor`` times narrower than its prior range, both measured in log θ for a log
    parameter and in θ for a logit one (ratio = prior width / interval width; inf for a point
    interval, 0 for an infinite one)."""
    iv = np.asarray(interval, np.float64)
    pr = np.asarray(prior, np.float64)
    ratio = np.zeros(iv.shape[0])
    for j, tr in enumerate(transforms):
        lo, hi = iv[j]
        if not (np.isfinite(lo) and np.isfinite(hi)) or (tr == "log" and not lo > 0):
            continue
        if tr == "log":
            w, wp = np.log(hi / lo), np.log(pr[j, 1] / pr[j, 0])
        else:
            w, wp = hi - lo, pr[j, 1] - pr[j, 0]
        ratio[j] = np.inf if w <= 0 else wp / w
    return ratio >= factor, ratio

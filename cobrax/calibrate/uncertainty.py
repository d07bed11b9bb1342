"""Uncertainty and identifiability at the estimate: Laplace / Gauss–Newton covariance, Fisher
eigen-analysis, the multi-start interval and the convergence check."""

from __future__ import annotations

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
    interval: np.ndarray  # (P, 2) reported 2σ interval (Laplace ∪ multi-start)
    analysis: dict  # identifiability()'s dict + laplace_interval, multistart
    theta_starts: np.ndarray  # (S, P) every start's end point
    final: np.ndarray  # (S,) final loss (inf where not finite)
    best: int


def estimate(pset, u_fin, r_all, Ju_all, n_nuisance, rel_threshold, max_sigma_log) -> Estimate:
    """The best start of ``u_fin`` (S, P raw) by final loss, and its uncertainty from the
    residuals ``r_all`` (S, N) and their Jacobian ``Ju_all`` (S, N, P) with respect to u: the
    Laplace interval from J = ∂r/∂log θ (:func:`identifiability`), widened to every start within
    Δχ² ≤ 4 (:func:`multistart_interval`), clipped to a bounded parameter's bounds; a parameter
    whose good fits span more than a 2σ half-width of 2·``max_sigma_log`` is not identified."""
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
    ms = multistart_interval(
        interval, theta_starts, final, best, ana["sigma2"], int(r_all.shape[1])
    )
    ana = dict(ana, laplace_interval=interval, multistart=ms)
    interval = ms["interval"]
    # a parameter whose good fits span more than the Laplace bound on an identifiable one (a 2σ
    # half-width of 2·max_sigma_log in log θ) is not identified either
    with np.errstate(divide="ignore", invalid="ignore"):
        half_log = 0.5 * np.log(interval[:, 1] / interval[:, 0])
    spread = ms["widened"] & (half_log > 2.0 * max_sigma_log)
    ana["identifiable"] = np.asarray(ana["identifiable"]) & ~spread
    return Estimate(theta, sigma, sl, interval, ana, theta_starts, final, best)

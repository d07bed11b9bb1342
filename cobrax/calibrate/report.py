"""The result object, ``calibration.json`` and ``fit.png``."""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from cobrax import io
from cobrax.calibrate.lm import LM_REASONS
from cobrax.calibrate.targets import COMPONENTS
from cobrax.calibrate.uncertainty import DELTA_CHI2_2SIGMA
from cobrax.soil.params import nonpassive_message


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Outcome of :func:`calibrate` (host NumPy).

    Attributes:
        names: (P,) parameter names.  theta: (P,) best estimate, physical units.
        sigma: (P,) 1σ in physical units (delta method, θ·σ_log).  sigma_log: (P,) 1σ of log θ.
        interval: (P, 2) the reported 2σ interval (``report['uncertainty']['interval_method']``:
            Laplace θ·exp(∓2σ_log) or profile likelihood, widened by the starts).
        identifiable: (P,) bools (``report['identifiability']['rule']``).
        theta_starts: (S, P) final estimate of every start.  final_losses: (S,).
        best_start: index of the best start.  history: (iterations, S) loss per iteration
            run (fewer rows than ``steps`` when LM stopped early).
        theta0: (S, P) initial guesses.  analysis: :func:`identifiability`'s dict.
        residual: (N,) at the optimum.  fitted: list over targets of (M, 3) aligned simulated
            head positions at the optimum.  wall_time_s: time of this call.  report: the dict
            written to ``calibration.json`` (or that would be).
    """

    names: list[str]
    theta: np.ndarray
    sigma: np.ndarray
    sigma_log: np.ndarray
    interval: np.ndarray
    identifiable: np.ndarray
    theta_starts: np.ndarray
    final_losses: np.ndarray
    best_start: int
    history: np.ndarray
    theta0: np.ndarray
    analysis: dict
    residual: np.ndarray
    fitted: list
    wall_time_s: float
    report: dict

    def as_dict(self) -> dict[str, float]:
        return dict(zip(self.names, self.theta.tolist()))


def nonpassive_at(targets, pset, theta) -> str | None:
    """:func:`cobrax.soil.params.nonpassive_message` for the first SCM target with Chrono's node
    law, its soil set to the estimate θ; None if passive or not SCM."""
    for t in targets:
        tc = t.simulation.cfg.terrain
        if tc.model != "scm" or tc.scm.node_law != "chrono":
            continue
        soil = pset.apply(t.simulation.params, jnp.asarray(theta)).ground.soil
        return nonpassive_message(np.asarray(soil.K_phi), np.asarray(soil.K), np.asarray(soil.n),
                                  "terrain.scm")  # fmt: skip
    return None


def _scale(t, whiten):
    return math.sqrt(t.weight) / t.sigma if whiten else math.sqrt(t.weight)


def split_residual(r, targets, components):
    """The residual ``r`` (N,) cut into one block per target (the order of the targets)."""
    ncomp = len(COMPONENTS[components])
    out, k = [], 0
    for t in targets:
        m = t.n_resid(ncomp)
        out.append(np.asarray(r[k : k + m]))
        k += m
    return out


def fitted_positions(r, targets, components, whiten: bool | None = None):
    """Aligned simulated positions (M, 3) per head or link-pose target, rebuilt from the
    residual: the fitted coordinates are y + r/scale (scale √w, or √w/σ when the residual is
    whitened); an unfitted z is shown as recorded. None for the other kinds."""
    comps = COMPONENTS[components]
    if whiten is None:
        whiten = all(t.sigma is not None for t in targets)
    out = []
    for t, block in zip(targets, split_residual(r, targets, components)):
        if t.kind not in ("head", "links"):
            out.append(None)
            continue
        s = t.rec_xyz.copy()
        s[:, comps] += block.reshape(t.index.size, len(comps)) / _scale(t, whiten)
        out.append(s)
    return out


def position_rmse(r, targets, components, whiten: bool) -> float | None:
    """RMS distance [m] between the fitted and the recorded positions of the head and link-pose
    targets (per fitted coordinate, unweighted; None when there are none): the residual blocks
    unscaled by √w (and σ where whitened): :func:`fitted_positions` against the recording."""
    n_comp = len(COMPONENTS[components])
    ss, n = 0.0, 0
    for t, s in zip(targets, fitted_positions(r, targets, components, whiten)):
        if s is not None:
            d = s - t.rec_xyz  # 0 in the unfitted coordinates
            ss, n = ss + float(np.sum(d * d)), n + d.shape[0] * n_comp
    return math.sqrt(ss / n) if n else None


def source_report(r, targets, components, whiten: bool) -> list[dict]:
    """The report's ``sources``: per target its kind, file, residual count, σ, χ² (the sum of
    its squared residuals: whitened, a χ² with about that many degrees of freedom at the right
    σ; in m² otherwise) and its share of the total."""
    blocks = split_residual(r, targets, components)
    ss = [float(np.sum(np.asarray(b, np.float64) ** 2)) for b in blocks]
    tot = sum(ss) or 1.0
    return [
        dict(
            kind=t.kind,
            source=t.source,
            residuals=int(b.size),
            sigma=(list(t.sigma) if isinstance(t.sigma, tuple) else t.sigma),
            weight=t.weight,
            chi2=v,
            chi2_share=v / tot,
            rms_whitened=(math.sqrt(v / max(b.size, 1)) if whiten else None),
        )
        for t, b, v in zip(targets, blocks, ss)
    ]


#: how many standard deviations of χ²/dof (√(2/dof)) from 1 the whitened fit may lie and still
#: count as at the stated noise level
NOISE_Z = 4.0


#: the noise check's remedy for a fit that stopped above the minimum, without and with a search
REMEDY = "--search cmaes goes past them"
REMEDY_SEARCHED = "more --search-generations or a larger --starts population take the search there"


def noise_check(sigma2: float, dof: int, whiten: bool, sources, searched: bool = False) -> dict:
    """Whether the fit reaches the noise its recordings state. With every source's σ given the
    residual is whitened, and at the minimum of a model that describes the data its sum of
    squares is χ² with ``dof`` degrees of freedom: χ²/dof (the covariance's ``sigma2``) is
    1 ± √(2/dof). ``at_noise_level`` is False beyond :data:`NOISE_Z` of those, with a note:
    above, the optimiser stopped above the minimum (on SCM: the rough loss) or a σ is
    understated; below, a σ is overstated. Without σ (head tracks in metres) there is nothing to
    compare with: the noise is estimated from the residual. ``sources``:
    :func:`source_report`'s rows (the note names the source of the largest RMS whitened
    residual); ``searched``: the fit began with a global search (the note's remedy is then a
    longer one)."""
    if not whiten:
        return {
            "whitened": False,
            "note": "no noise sigma stated: the noise level is estimated from the residual "
            "(uncertainty.sigma2_m2), so the fit cannot be checked against it",
        }
    dof = max(int(dof), 1)
    sd = math.sqrt(2.0 / dof)
    z = (float(sigma2) - 1.0) / sd
    out = {
        "whitened": True,
        "chi2_per_dof": float(sigma2),
        "dof": dof,
        "z": z,
        "at_noise_level": bool(abs(z) <= NOISE_Z),
    }
    if z > NOISE_Z:
        worst = max(sources, key=lambda s: s["rms_whitened"] or 0.0)
        out["note"] = (
            f"the residuals are {math.sqrt(sigma2):.2f}x the stated noise (chi2/dof "
            f"{sigma2:.3f} over {dof} dof, {z:.0f} standard deviations above 1): the fit does "
            "not reach the noise level. Either the optimiser stopped above the minimum (on SCM "
            "ground the loss is rough, and precise data make its dents deep: "
            f"{REMEDY_SEARCHED if searched else REMEDY}, docs/calibration.md section 12) or a "
            "sigma is understated (largest "
            f"RMS: {worst['source']}, "
            f"{worst['rms_whitened']:.2f}); the intervals are scaled by chi2/dof and assume the "
            "fit is at the minimum"
        )
    elif z < -NOISE_Z:
        out["note"] = (
            f"the residuals are {math.sqrt(sigma2):.2f}x the stated noise (chi2/dof "
            f"{sigma2:.3f} over {dof} dof): a sigma is overstated, or the model overfits"
        )
    return out


def _jsonable(x):
    x = np.asarray(x, np.float64)
    return np.where(np.isfinite(x), x, np.nan).tolist() if x.ndim else (
        float(x) if np.isfinite(x) else None
    )  # fmt: skip


def _bootstrap_report(b: dict) -> dict:
    def lst(x):
        return None if x is None else _jsonable(np.asarray(x, np.float64))

    return dict(
        replicates=int(b["replicates"]),
        used=int(b["used"]),
        left_out_not_finite=int(b["not_finite"]),
        left_out_flagged=int(b["flagged"]),
        iterations=int(b["iterations"]),
        seed=int(b["seed"]),
        starts=b["starts"],
        **({} if b.get("search") is None else dict(search=b["search"])),
        t_factor=b["factor"],
        bias_raw=lst(b["bias_raw"]),
        sd_raw=lst(b["sd_raw"]),
        theta_replicates=_jsonable(np.asarray(b["theta_replicates"], np.float64)),
        wall_s=float(b["wall_s"]),
        note="each replicate: the fitted model's observations plus white noise of variance "
        "sigma2, fitted by the same LM and Jacobian from one start (starts: 'fit', the fit's "
        "optimised starts in turn, or with a search (the search field) the lowest point of the "
        "replicate's own search, repeated from the fit's centre and spread; 'best', the best "
        "start's initial guess); "
        "interval = u_hat - (mean(u*) - u_hat) +- t sd(u*) in raw (log/logit) units, t the "
        "Student-t quantile at Phi(2) with used - 1 degrees of freedom",
    )


def build_report(pset, theta, sigma, sl, interval, ana, theta0, theta_starts, final, best, history, targets, settings, wall, loss):  # noqa: E501  # fmt: skip
    def fin(v):
        v = float(v)
        return v if math.isfinite(v) else None

    params = {}
    lap = np.asarray(ana["laplace_interval"])
    ms = ana["multistart"]
    prof = ana.get("profile")
    pro = ana.get("profile_interval")
    boot = ana.get("bootstrap")
    bst = ana.get("bootstrap_interval")
    for j, s in enumerate(pset.specs):
        params[s.name] = dict(
            value=float(theta[j]),
            unit=s.unit,
            sigma=fin(sigma[j]),
            sigma_log=fin(sl[j]),
            interval_2sigma=[fin(interval[j, 0]), fin(interval[j, 1])],
            interval_laplace_2sigma=[fin(lap[j, 0]), fin(lap[j, 1])],
            **(
                dict(interval_profile_2sigma=[fin(pro[j, 0]), fin(pro[j, 1])])
                if pro is not None
                else {}
            ),
            **(
                dict(interval_bootstrap_2sigma=[fin(bst[j, 0]), fin(bst[j, 1])])
                if bst is not None
                else {}
            ),
            widened_by_starts=bool(ms["widened"][j]),
            identifiable=bool(ana["identifiable"][j]),
            prior_range=[fin(v) for v in ana["prior_range"][j]],
            width_ratio=fin(ana["width_ratio"][j]),
            transform=s.transform,
            bounds=[s.lo, s.hi if math.isfinite(s.hi) else None],
        )
    hist = np.where(np.isfinite(history), history, np.nan)
    return dict(
        parameters=params,
        best_loss=loss,
        best_rmse_m=None,  # the positions' RMS in metres (position_rmse), set by the fit
        best_start=best,
        final_losses=[fin(v) for v in final],
        theta0=theta0.tolist(),
        theta_starts=theta_starts.tolist(),
        loss_history=[[fin(v) for v in row] for row in hist],
        uncertainty=dict(
            interval_method=ana["interval_method"],
            method="Gauss-Newton/Laplace in log(theta): cov = sigma2 (J^T J)^-1"
            + (
                "; interval_2sigma from the profile likelihood (delta chi2 = 4 with the other "
                "parameters re-optimised, sigma2 as here)"
                if prof is not None
                else "; interval_2sigma from the parametric bootstrap (the fit repeated on "
                "recordings synthesised at the estimate with noise of variance sigma2: "
                "u_hat - bias +- t s in raw units)"
                if boot is not None
                else "; interval_2sigma from it"
            ),
            **(dict(profile=_profile_report(prof)) if prof is not None else {}),
            **(dict(bootstrap=_bootstrap_report(boot)) if boot is not None else {}),
            sigma2_m2=ana["sigma2"],
            dof=ana["dof"],
            cov_log=[[fin(v) for v in row] for row in ana["cov_log"]],
            multi_start=dict(
                delta_chi2_max=DELTA_CHI2_2SIGMA,
                starts=[int(i) for i in ms["members"]],
                delta_chi2=[fin(v) for v in ms["delta_chi2"]],
                note="interval_2sigma is the hull of the interval_method's interval at the best "
                "start and of every start whose loss is within "
                "delta_chi2_max (N dL / sigma2) of the best's (starts): each such point lies "
                "inside that parameter's 2-sigma profile-likelihood interval, which a curved or "
                "multi-minimum valley puts outside the local curvature's interval",
            ),
        ),
        identifiability=dict(
            rule=f"identifiable iff interval_2sigma is finite and at least ident_factor "
            f"({ana['ident_factor']:g}) times narrower than prior_range (width_ratio = prior "
            f"width / interval width, in log(theta) for log parameters and theta for logit "
            f"ones; prior_range: a logit parameter's bounds, a log parameter's initial-guess "
            f"range), and the parameter loads >= 0.2 on no numerically degenerate Fisher "
            f"direction (relative eigenvalue < rel_threshold)",
            ident_factor=ana["ident_factor"],
            rel_threshold=ana["rel_threshold"],
            max_sigma_log=ana["max_sigma_log"],
            eigenvalues=[float(v) for v in ana["eigenvalues"]],
            relative_eigenvalues=[float(v) for v in ana["relative_eigenvalues"]],
            eigenvectors=ana["eigenvectors"].tolist(),
            unidentifiable_directions=ana["unidentifiable"],
            unidentifiable_parameters=[
                n for n, ok in zip(pset.names, ana["identifiable"]) if not ok
            ],
        ),
        targets=[
            dict(
                kind=t.kind,
                source=t.source,
                samples=_samples(t),
                weight=t.weight,
                quality=t.quality,
            )
            for t in targets
        ],
        settings=settings,
        wall_time_s=wall,
    )


def _samples(t) -> int:
    return int(t.nodes.size if t.kind == "scan" else t.index.size)


def _profile_report(prof: dict) -> dict:
    """The report's ``uncertainty.profile``: per parameter [lower, upper] side flags."""
    return dict(
        converged=np.asarray(prof["converged"])[0].tolist(),
        open=np.asarray(prof["open"])[0].tolist(),
        delta_chi2=_jsonable(np.asarray(prof["delta_chi2"])[0]),
        min_delta_chi2=float(np.asarray(prof["min_delta_chi2"])[0]),
        evaluations=int(prof["evaluations"]),
        rounds=int(prof["iterations"]),
        wall_s=float(prof["wall_s"]),
        note="per parameter [lower, upper]: converged (Delta chi2 within 0.1 of 4 with the "
        "others re-optimised, or open); open (Delta chi2 < 4 out to 8 raw units: the bound is "
        "the parameter's limit); min_delta_chi2 < 0 means a profile found a lower loss than "
        "the best start's; an unconverged side reports its last point inside the region",
    )


def plot_fit(path, res: CalibrationResult, targets):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = [(t, s) for t, s in zip(targets, res.fitted) if s is not None]
    n = len(pairs)
    fig, axes = plt.subplots(1, n + 1, figsize=(4.5 * (n + 1), 4.2), squeeze=False)
    axes = axes[0]
    for ax, (t, s) in zip(axes[:n], pairs):
        ax.plot(t.rec_xyz[:, 0], t.rec_xyz[:, 1], "k.", ms=3, label="recorded")
        ax.plot(s[:, 0], s[:, 1], "r-", lw=1.5, label="fitted (aligned)")
        ax.set_aspect("equal", "datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(os.path.basename(t.source), fontsize=9)
        ax.legend(fontsize=8)
    ax = axes[n]
    h = res.history
    for k in range(h.shape[1]):
        ax.semilogy(h[:, k], lw=2 if k == res.best_start else 0.8, label=f"start {k}")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss [m²]")
    ax.set_title("loss")
    ax.legend(fontsize=7)
    txt = ", ".join(f"{nm}={v:.4g}" for nm, v in zip(res.names, res.theta))
    fig.suptitle(txt, fontsize=9)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


SCREENING_NOTE = (
    "the loss at every initial guess (theta0 of all starts, settings.theta0); the kept starts "
    "(indices into them) were optimised; theta0/final_losses/best_start refer to the kept starts"
)
SEARCH_NOTE = (
    "the global search before the local fit (CMA-ES, cobrax.calibrate.search): "
    "best_loss_per_generation is the lowest loss of each generation's population; the "
    "kept_losses points (the lowest it evaluated) were the local fit's starts, so theta0 holds "
    "them"
)
PRUNING_NOTE = (
    "after `after` LM iterations only the `kept` optimised starts (indices into them, "
    "screening's order) went on, the prune_to of lowest accepted loss (`accepted_losses`, every "
    "optimised start's then; `history`: every optimised start's loss at each iteration up to "
    "then); theta0/final_losses/best_start/loss_history refer to the kept starts"
)


def timing_report(t_screen, t_wait, t_iter, n_full, t_prune_wait, t_central) -> dict:
    """The report's ``settings.timing``: ``t_iter`` the iterations' wall times, the first
    ``n_full`` of them before the pruning (None: no pruning; 0: resumed after it)."""
    return dict(
        screening_s=t_screen,
        jacobian_compile_wait_s=t_wait,
        first_iteration_s=t_iter[0] if t_iter else None,
        per_iteration_s=(float(np.median(t_iter[1:n_full])) if len(t_iter[:n_full]) > 1 else None),
        pruned_per_iteration_s=(
            float(np.median(t_iter[n_full:])) if n_full is not None and t_iter[n_full:] else None
        ),
        prune_compile_wait_s=t_prune_wait,
        central_jacobian_s=t_central,
        note="with screening or the search, the Jacobian compiles during it (screening_s: its"
        " wall, then the wait after it); without, the first iteration includes compiling"
        " (unless cached);"
        " central_jacobian_s: jacobian='onesided's backward differences at the end;"
        " with prune_to, per_iteration_s is before the pruning and pruned_per_iteration_s"
        " after it (prune_compile_wait_s: the wait for its program, compiled meanwhile)",
    )


def check_estimate(report: dict, targets, pset, theta, flags) -> None:
    """The report's ``ground_check`` (the best rollout's ground-model counters ``flags``, one per
    target) and ``soil_check`` (Chrono's node law passive at θ), each with a warning when it
    fails."""
    report["ground_check"] = dict(
        valid=bool(np.all(flags == 0)),
        flags_per_target=[int(v) for v in flags],
        note="ground-model counters that must stay 0 at the best estimate (SCM: body-steps whose "
        "footprint left its window or the grid); non-zero means the fit used invalid terrain",
    )
    if not report["ground_check"]["valid"]:
        bad = [t.source for t, v in zip(targets, flags) if v]
        warnings.warn(
            f"calibration: the best estimate's rollout left the SCM grid or a window for "
            f"{bad} (counters {flags.tolist()}): enlarge terrain.scm.size/window; the fit is "
            "flagged invalid in calibration.json (ground_check)",
            stacklevel=3,
        )
    msg = nonpassive_at(targets, pset, theta)
    report["soil_check"] = dict(
        passive=msg is None,
        note="SCM with node_law chrono: whether the best estimate keeps Chrono's node law passive "
        "beyond 1 mm of sinkage (cobrax.soil.params.nonpassive_sinkage); false means the fitted "
        "soil is an energy source and the fit may be exploiting it",
        message=msg,
    )
    if msg is not None:
        warnings.warn(f"calibration: at the best estimate {msg}", stacklevel=3)


def stop_report(reason, n_done, steps, tol, stop, basin_ratio, lm) -> dict:
    """The report's ``stop`` entry; ``lm``: the LM state (None for optax) for ``per_start``."""
    out = dict(
        reason=reason,
        iterations=n_done,
        steps=int(steps),
        tol=float(tol),
        stop=stop,
        basin_ratio=float(basin_ratio),
        note="converged: every optimised start met the tolerance and the run stopped early; "
        "best_converged (stop='best' or 'settled'): the start with the lowest accepted loss "
        "met the tolerance and every start still moving had a loss >= basin_ratio times the "
        "best's (a worse basin) or within 10% of it (confirming it), so the run stopped early "
        "without them (they are reported at their last accepted points); settled (stop='settled' "
        "only): the lowest loss fell by less than 1 unit of chi2 (N dL / sigma2) over the last "
        "3 iterations, so the starts are reported at their accepted points; max_steps: the "
        "iteration "
        "budget ran out first (per_start says which starts had converged, after how many "
        "iterations and why)",
    )
    if lm is not None:
        out["per_start"] = [
            dict(converged=bool(c), iterations=int(k), reason=LM_REASONS[int(w)])
            for c, k, w in zip(np.asarray(lm.conv), np.asarray(lm.iters), np.asarray(lm.reason))
        ]
    return out

"""Rollout metrics (summary.json) and the summary plot, computed on the host from a Log."""

from __future__ import annotations

import numpy as np

FORCE_BOUND_WEIGHTS = 5.0
"""Default divergence bound on any link's normal force, in robot weights (see :func:`summarize`)."""


def summarize(
    log,
    *,
    t_start: float,
    freq: float | None,
    penetration_bound: float = 0.2,
    force_bound: float | None = None,
):
    """Metrics over the locomotion phase t >= t_start (after settling).

    net displacement of the head (xy and xyz), mean speed, displacement per gait cycle
    (|Δxy| / number of cycles), heading of the net displacement (deg from +x), per-link peak and
    mean normal force, per-link contact duty factor, and a divergence verdict (NaN/Inf state,
    penetration beyond ``penetration_bound`` (m), or a link normal force beyond ``force_bound``
    (N; None: not checked)) with its reason.

    The force bound catches a failure that stays finite: a ground model outside its valid range
    makes the robot chatter (measured: SCM seed sand with K_φ raised to 2e6, next to its elastic
    K = 2.5e6, where Chrono's node law is an energy source below 0.57 m of sinkage
    (:func:`cobrax.soil.params.nonpassive_sinkage`): link forces of 550–3250 N, 10–55 weights of
    the 6 kg robot, contact duty 0.05, at dt = 1 ms and worse at 0.25 ms, while every other
    variant of the same sweep stayed under 46 N). Callers pass
    :data:`FORCE_BOUND_WEIGHTS` × the robot's weight.
    """
    t = np.asarray(log.t)
    head = np.asarray(log.xpos)[:, 0, :]
    fn = np.asarray(log.normal_force)
    peak = np.asarray(log.peak_normal)
    contact = np.asarray(log.in_contact)
    pen = np.asarray(log.penetration)
    finite = np.all(np.isfinite(head)) and np.all(np.isfinite(fn))
    reason = None
    if not finite:
        bad = (
            int(np.flatnonzero(~np.all(np.isfinite(head), axis=1))[0])
            if not np.all(np.isfinite(head))
            else 0
        )
        reason = f"non-finite state at t = {t[bad]:.3f} s"
    elif np.nanmax(pen) > penetration_bound:
        i = int(np.flatnonzero(np.max(pen, axis=1) > penetration_bound)[0])
        reason = f"penetration {np.max(pen[i]):.3f} m > {penetration_bound} m at t = {t[i]:.3f} s"
    elif force_bound is not None and np.nanmax(peak) > force_bound:
        i = int(np.flatnonzero(np.max(peak, axis=1) > force_bound)[0])
        reason = (
            f"link normal force {np.max(peak[i]):.0f} N > {force_bound:.0f} N at t = {t[i]:.3f} s "
            "(the robot chatters: check the ground parameters, e.g. SCM K >> K_phi, or sim.dt)"
        )
    sel = t >= t_start - 1e-9
    if not np.any(sel):
        sel = np.ones_like(t, bool)
    i0 = int(np.flatnonzero(sel)[0])
    disp = head[-1] - head[i0]
    dur = float(t[-1] - t[i0])
    dxy = float(np.hypot(disp[0], disp[1]))
    cycles = freq * dur if freq else None
    com = np.asarray(log.com)
    return {
        "diverged": reason is not None,
        "divergence_reason": reason,
        "t_start": float(t[i0]),
        "t_end": float(t[-1]),
        "net_displacement": disp.tolist(),
        "net_displacement_xy": dxy,
        "com_displacement": (com[-1] - com[i0]).tolist(),
        "mean_speed": dxy / dur if dur > 0 else 0.0,
        "gait_cycles": cycles,
        "displacement_per_cycle": dxy / cycles if cycles else None,
        "heading_deg": float(np.degrees(np.arctan2(disp[1], disp[0]))),
        "peak_normal_force": np.max(peak[sel], axis=0).tolist(),
        "mean_normal_force": np.mean(fn[sel], axis=0).tolist(),
        "contact_duty_factor": np.mean(contact[sel] > 0, axis=0).tolist(),
        "total_mean_normal_force": float(np.mean(np.sum(fn[sel], axis=1))),
        "max_penetration": float(np.nanmax(pen)),
    }


def plot_summary(log, summary: dict, title: str = ""):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(log.t)
    head = np.asarray(log.xpos)[:, 0, :]
    fn = np.asarray(log.normal_force)
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    ax[0].plot(head[:, 0], head[:, 1], lw=1)
    ax[0].plot(head[0, 0], head[0, 1], "go", label="start")
    ax[0].plot(head[-1, 0], head[-1, 1], "rs", label="end")
    ax[0].set_aspect("equal", adjustable="datalim")
    ax[0].set_xlabel("x (m)")
    ax[0].set_ylabel("y (m)")
    ax[0].set_title("head path")
    ax[0].legend(loc="best", fontsize=8)
    im = ax[1].imshow(
        fn.T,
        aspect="auto",
        origin="lower",
        extent=[t[0], t[-1], -0.5, fn.shape[1] - 0.5],
        cmap="viridis",
    )
    fig.colorbar(im, ax=ax[1], label="normal force (N)")
    ax[1].set_xlabel("t (s)")
    ax[1].set_ylabel("link")
    ax[1].set_title("normal ground force per link")
    fig.suptitle(f"{title}  Δ/cycle = {summary.get('displacement_per_cycle') or 0:.3f} m")
    fig.tight_layout()
    return fig

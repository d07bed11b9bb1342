"""Alignment of a simulated head trajectory to a recording made in an unknown start frame.

Find the rigid transform (R, t), no scale, that minimises the weighted squared residual

    E(R, t) = Σ_i w_i ‖R s_i + t - r_i‖²  /  Σ_i w_i

between simulated positions s_i and recorded positions r_i, in one of two modes:

* ``"yaw"`` (default): R a rotation about z, t a 3-vector. For a gravity-aligned recording (VIO,
  mocap) only the heading and origin are unknown. With centred points p = s - s̄, q = r - r̄ the
  optimum is θ = atan2(Σ w (p_x q_y - p_y q_x), Σ w (p_x q_x + p_y q_y)), t = r̄ - R s̄.
* ``"se3"``: any rotation, by the Kabsch/Umeyama SVD of the weighted cross-covariance
  H = Σ w p qᵀ = U S Vᵀ: R = V diag(1, 1, det(V Uᵀ)) Uᵀ (Umeyama 1991, without scale).

:func:`align` is the NumPy host version (validates input). :func:`align_jax` is the same closed
form in JAX, differentiable, for the calibration loss inside ``jax.grad``; it assumes valid input
(docs/code-style.md §3). :func:`align_time_offset` additionally searches a bounded time offset on
the host.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from cobrax.recording import RecordingError, Trajectory, resample

__all__ = ["Alignment", "TimeAlignment", "align", "align_jax", "align_time_offset"]

_MODES = ("yaw", "se3")


@dataclass(frozen=True, eq=False)
class Alignment:
    """Result of :func:`align`: ``aligned = sim @ R.T + t`` best matches the recording.

    Attributes:
        R: (3, 3) rotation, sim frame → recording frame.  t: (3,) translation [m].
        aligned: (N, 3) simulated positions in the recording frame.
        rmse: weighted root-mean-square residual [m].
    """

    R: np.ndarray
    t: np.ndarray
    aligned: np.ndarray
    rmse: float


@dataclass(frozen=True, eq=False)
class TimeAlignment:
    """Result of :func:`align_time_offset`. Simulation time τ corresponds to recording time
    τ + ``offset``.

    Attributes:
        offset: time offset [s].  R, t, aligned, rmse: the spatial :class:`Alignment` at it.
        rec_xyz: (N, 3) recording resampled at t_sim + offset, the target of ``aligned``.
    """

    offset: float
    R: np.ndarray
    t: np.ndarray
    aligned: np.ndarray
    rmse: float
    rec_xyz: np.ndarray


def _check_inputs(sim_xyz, rec_xyz, weights, mode):
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    sim = np.asarray(sim_xyz, dtype=np.float64)
    rec = np.asarray(rec_xyz, dtype=np.float64)
    if sim.ndim != 2 or sim.shape[1] != 3 or sim.shape != rec.shape:
        raise ValueError(f"sim_xyz and rec_xyz must both be (N, 3); got {sim.shape}, {rec.shape}")
    need = 2 if mode == "yaw" else 3
    if sim.shape[0] < need:
        raise ValueError(f"mode {mode!r} needs at least {need} points, got {sim.shape[0]}")
    if not (np.isfinite(sim).all() and np.isfinite(rec).all()):
        raise ValueError("sim_xyz and rec_xyz must be finite")
    if weights is None:
        w = np.ones(sim.shape[0])
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (sim.shape[0],) or (w < 0).any() or not np.isfinite(w).all():
            raise ValueError(f"weights must be (N,) = ({sim.shape[0]},), finite and >= 0")
        if w.sum() <= 0:
            raise ValueError("weights must not all be zero")
    return sim, rec, w


def align(sim_xyz, rec_xyz, weights=None, mode: str = "yaw") -> Alignment:
    """Closed-form rigid alignment of simulation to recording (NumPy, float64, host).

    Args:
        sim_xyz: (N, 3) simulated positions [m].
        rec_xyz: (N, 3) recorded positions at the same times [m].
        weights: (N,) non-negative weights, or None for uniform.
        mode: ``"yaw"`` (rotation about z + translation) or ``"se3"`` (rotation + translation).

    Returns:
        :class:`Alignment`. Raises ``ValueError`` for bad shapes, too few points, non-finite
        values or bad weights.
    """
    sim, rec, w = _check_inputs(sim_xyz, rec_xyz, weights, mode)
    wn = w / w.sum()
    ms, mr = wn @ sim, wn @ rec
    p, q = sim - ms, rec - mr
    if mode == "yaw":
        s = np.sum(wn * (p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]))
        c = np.sum(wn * (p[:, 0] * q[:, 0] + p[:, 1] * q[:, 1]))
        th = math.atan2(s, c) if (s != 0.0 or c != 0.0) else 0.0
        R = np.array(
            [[math.cos(th), -math.sin(th), 0.0], [math.sin(th), math.cos(th), 0.0], [0, 0, 1.0]]
        )
    else:
        H = (p * wn[:, None]).T @ q
        U, _, Vt = np.linalg.svd(H)
        d = 1.0 if np.linalg.det(Vt.T @ U.T) >= 0 else -1.0
        R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    t = mr - R @ ms
    aligned = sim @ R.T + t
    rmse = float(np.sqrt(np.sum(wn * np.sum((aligned - rec) ** 2, axis=1))))
    return Alignment(R, t, aligned, rmse)


def _safe_sqrt(x):
    """sqrt with a zero (not infinite) gradient at x = 0: a perfect fit must not give NaN."""
    pos = x > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def align_jax(sim_xyz, rec_xyz, weights=None, mode: str = "yaw"):
    """Differentiable closed-form rigid alignment (JAX); same maths as :func:`align`.

    Gradients flow through R and t (the optimal transform depends on ``sim_xyz``). Hazards
    handled: atan2 at (0, 0) (all points coincident) and sqrt at a perfect fit both use the
    double-``where`` pattern, so gradients stay finite. For ``"se3"`` the SVD's gradient needs
    distinct singular values of H (a non-collinear trajectory; a planar one is fine). ``mode`` is
    static (``jax.jit(align_jax, static_argnames="mode")``). Dtype follows the inputs.

    Args:
        sim_xyz: (N, 3) simulated positions.  rec_xyz: (N, 3) recorded positions.
        weights: (N,) non-negative, not all zero, or None for uniform.
        mode: ``"yaw"`` or ``"se3"``.

    Returns:
        (R (3, 3), t (3,), aligned_sim (N, 3), rmse ()) with aligned_sim = sim @ R.T + t.
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    sim = jnp.asarray(sim_xyz)
    rec = jnp.asarray(rec_xyz, dtype=sim.dtype)
    w = jnp.ones(sim.shape[:1], sim.dtype) if weights is None else jnp.asarray(weights, sim.dtype)
    wn = w / jnp.sum(w)
    ms, mr = wn @ sim, wn @ rec
    p, q = sim - ms, rec - mr
    if mode == "yaw":
        s = jnp.sum(wn * (p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]))
        c = jnp.sum(wn * (p[:, 0] * q[:, 0] + p[:, 1] * q[:, 1]))
        ok = (s * s + c * c) > 0.0
        th = jnp.where(ok, jnp.arctan2(jnp.where(ok, s, 0.0), jnp.where(ok, c, 1.0)), 0.0)
        ct, st = jnp.cos(th), jnp.sin(th)
        z, o = jnp.zeros_like(th), jnp.ones_like(th)
        R = jnp.stack([jnp.stack([ct, -st, z]), jnp.stack([st, ct, z]), jnp.stack([z, z, o])])
    else:
        H = (p * wn[:, None]).T @ q
        U, _, Vt = jnp.linalg.svd(H)
        d = jnp.sign(jnp.linalg.det(Vt.T @ U.T))
        d = jnp.where(d == 0.0, 1.0, d)
        D = jnp.diag(jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d]))
        R = Vt.T @ D @ U.T
    t = mr - R @ ms
    aligned = sim @ R.T + t
    rmse = _safe_sqrt(jnp.sum(wn * jnp.sum((aligned - rec) ** 2, axis=1)))
    return R, t, aligned, rmse


def align_time_offset(
    t_sim,
    sim_xyz,
    rec: Trajectory,
    *,
    bounds: tuple[float, float],
    mode: str = "yaw",
    weights=None,
    n_grid: int = 41,
    xtol: float = 1e-6,
    tol: float = 1e-9,
) -> TimeAlignment:
    """Find the time offset (and the rigid alignment at it) minimising the alignment RMSE.

    The residual ρ(δ) = rmse(align(sim_xyz, resample(rec, t_sim + δ))) is evaluated on a grid
    of ``n_grid`` offsets over ``bounds``, then refined by golden-section search on the bracket
    around the best grid point down to ``xtol`` [s]. ρ is not convex in general; the grid must be
    fine enough (spacing below about a quarter gait period) to land in the right basin.

    Args:
        t_sim: (N,) simulation times [s].  sim_xyz: (N, 3) simulated head positions.
        rec: recording; it must cover t_sim + δ for every δ in ``bounds`` (within ``tol``).
        bounds: (lo, hi) offsets [s] to search, lo <= hi.
        mode, weights: as in :func:`align`.

    Returns:
        :class:`TimeAlignment`. Raises :class:`RecordingError` if the recording does not cover
        the searched window, ``ValueError`` for bad arguments.
    """
    t_sim = np.asarray(t_sim, dtype=np.float64)
    lo, hi = (float(b) for b in bounds)
    if not lo <= hi:
        raise ValueError(f"bounds must be (lo, hi) with lo <= hi, got {bounds}")
    if n_grid < 3:
        raise ValueError(f"n_grid must be >= 3, got {n_grid}")
    _check_inputs(sim_xyz, sim_xyz, weights, mode)
    if t_sim.min() + lo < rec.t[0] - tol or t_sim.max() + hi > rec.t[-1] + tol:
        raise RecordingError(
            f"{rec.source}: the recording [{rec.t[0]:.9g}, {rec.t[-1]:.9g}] s does not cover "
            f"t_sim + offset = [{t_sim.min() + lo:.9g}, {t_sim.max() + hi:.9g}] s for offsets "
            f"in {bounds}; narrow the bounds or shorten the simulated window"
        )

    def rho(d):
        r = resample(rec, t_sim + d, tol=tol).pos
        return align(sim_xyz, r, weights, mode).rmse

    grid = np.linspace(lo, hi, n_grid)
    vals = np.array([rho(d) for d in grid])
    k = int(np.argmin(vals))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, n_grid - 1)]
    invphi = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - invphi * (b - a), a + invphi * (b - a)
    fc, fd = rho(c), rho(d)
    while b - a > xtol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - invphi * (b - a)
            fc = rho(c)
        else:
            a, c, fc = c, d, fd
            d = a + invphi * (b - a)
            fd = rho(d)
    cands = [(vals[k], grid[k]), (fc, c), (fd, d)]
    best = min(cands)[1]
    r = resample(rec, t_sim + best, tol=tol).pos
    al = align(sim_xyz, r, weights, mode)
    return TimeAlignment(float(best), al.R, al.t, al.aligned, al.rmse, r)

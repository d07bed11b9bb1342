"""Targets: one simulation and one observation file, prepared for the residual (sampling times,
interpolation weights, the fitted window): the head trajectory (:class:`Target`), poses of
several links (:class:`LinkTarget`), servo telemetry (:class:`ServoTarget`) and a post-run terrain
scan (:class:`ScanTarget`)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from cobrax.recording import (
    RecordingError,
    Trajectory,
    check_quality,
    read_trajectory,
)
from cobrax.simulate import Simulation

COMPONENTS = {"xyz": (0, 1, 2), "xy": (0, 1)}
N_ALIGN = {"yaw": 4, "se3": 6}


@dataclass(frozen=True, eq=False)
class Target:
    """One recording prepared against one simulation (host data, built once).

    The fit compares each recorded sample, as recorded, with the simulated head position at
    its time: the simulation's log is interpolated linearly between log samples ``index`` and
    ``index + 1`` with weight ``frac``. Interpolating the smooth simulation (not the noisy
    recording) keeps the M residuals' noise independent, as the Gauss–Newton covariance
    assumes: a 30 Hz recording resampled onto a 50 Hz log would give 1.65× as many residuals
    as independent measurements, correlated and with their variance shrunk by the averaging
    (σ² estimated ~0.6× too small), and intervals ~1.6× too narrow.

    Attributes:
        simulation: the :class:`~cobrax.simulate.Simulation` (its config carries this target's
            overrides, e.g. another gait frequency).
        index: (M,) int log-sample indices left of each fitted recorded sample.
        t: (M,) the fitted samples' simulation times [s] (recording time − ``time_offset``).
        rec_xyz: (M, 3) recorded head positions of those samples [m] (not resampled).
        frac: (M,) interpolation weights in [0, 1]: t = (index + frac) · log interval.
        weight: residual weight w (the block is scaled by √w).
        source: the recording's file or label.  time_offset: recording time − sim time [s].
        quality: the quality check's metrics.
        sigma: the recording's position noise σ [m] (None: the residual stays in metres; a
            calibration combining several kinds of observation needs σ for every one, and then
            the block is scaled by √w/σ).
    """

    kind = "head"

    simulation: Simulation
    index: np.ndarray
    t: np.ndarray
    rec_xyz: np.ndarray
    frac: np.ndarray
    weight: float = 1.0
    source: str = "<array>"
    time_offset: float = 0.0
    quality: dict = field(default_factory=dict)
    sigma: float | None = None

    def n_resid(self, ncomp: int) -> int:
        return int(self.index.size) * ncomp

    def n_nuisance(self, align_mode: str) -> int:
        return N_ALIGN[align_mode]


def sample_times(simulation: Simulation) -> np.ndarray:
    """(n_log,) simulation times of the log samples [s]: sample k is the state after
    k·log_every steps (as ``Log.t``)."""
    model = simulation.model
    return np.arange(model.n_log) * model.log_every * model.dt


def prepare_target(
    simulation: Simulation,
    recording: Trajectory | str | os.PathLike,
    *,
    time_offset: float = 0.0,
    t_start: float | None = None,
    t_end: float | None = None,
    quality: dict | bool = True,
    weight: float = 1.0,
    min_samples: int = 5,
    sigma: float | None = None,
) -> Target:
    """Validate a recording and place its samples on the simulation's log (host, float64).

    Every recorded sample inside the fitted window is fitted as recorded, against the
    simulated log interpolated at its time (:class:`Target`).

    Args:
        simulation: built with :func:`cobrax.simulate.make_simulation`.
        recording: a :class:`~cobrax.recording.Trajectory` or a file (``.tum``/``.txt`` → TUM,
            ``.csv`` → mocap CSV; read with the recording module's validation).
        time_offset: recording time = simulation time + ``time_offset`` [s].
        t_start, t_end: fitted window in simulation time (default: from the gait's start
            ``t_settle`` to the end); restricted further to where the recording has data.
        quality: ``True`` runs :func:`~cobrax.recording.check_quality` with its defaults, a dict
            passes those keyword arguments, ``False`` skips it.
        weight: residual weight (> 0).  min_samples: fewest fitted samples accepted.
        sigma: position noise σ [m] (:class:`Target`); default the recording's own
            (:attr:`~cobrax.recording.Trajectory.sigma`: a ``# sigma_m:`` header), else None.

    Raises:
        RecordingError: unreadable or invalid file, the quality check's rejection (with every
            reason), or too little overlap with the simulated window.  ValueError: bad
            arguments.
    """
    _check_weight_sigma(weight, sigma)
    if isinstance(recording, Trajectory):
        rec = recording.validate()
    else:
        if not os.path.isfile(recording):
            raise RecordingError(f"{recording}: recording file not found")
        rec = read_trajectory(recording)
    qmetrics: dict = {}
    if quality is not False:
        rep = check_quality(rec, **(quality if isinstance(quality, dict) else {}))
        rep.raise_if_bad()
        qmetrics = rep.metrics
    keep, ts, index, frac = _place(
        simulation, rec.t, rec.source, time_offset, t_start, t_end, min_samples
    )
    y = np.asarray(rec.pos, np.float64)[keep]
    sigma = rec.sigma if sigma is None else sigma  # the recording's own (a header), if stated
    return Target(
        simulation, index, ts, y, frac, float(weight), rec.source, float(time_offset), qmetrics,
        None if sigma is None else float(sigma),
    )  # fmt: skip


def _check_weight_sigma(weight, *sigmas):
    if not (weight > 0 and math.isfinite(weight)):
        raise ValueError(f"weight must be a positive number, got {weight}")
    for s in sigmas:
        if s is not None and not (s > 0 and math.isfinite(s)):
            raise ValueError(f"sigma must be a positive number, got {s}")


def _place(simulation, t_rec, source, time_offset, t_start, t_end, min_samples):
    """The recorded samples inside the fitted window placed on the simulation's log: (keep (N,)
    bool mask of the fitted samples, ts (M,) their simulation times, index (M,), frac (M,))."""
    t_sim = sample_times(simulation)
    if t_sim.size < 2:
        raise ValueError("the simulation logs fewer than 2 samples: nothing to fit against")
    g = simulation.cfg.gait
    lo = (g.t_settle if not g.csv else 0.0) if t_start is None else float(t_start)
    hi = t_sim[-1] if t_end is None else float(t_end)
    if t_start is None and lo >= t_sim[-1]:  # nothing of the gait is simulated
        raise ValueError(
            f"{source}: the fitted window starts with the gait (gait.t_settle {lo:g} s) after "
            f"the simulation ends (sim.duration {simulation.cfg.sim.duration:g} s): lengthen "
            "sim.duration or shorten gait.t_settle"
        )
    eps = 1e-9
    t_rec = np.asarray(t_rec, np.float64)
    ts = t_rec - time_offset  # the samples' simulation times
    keep = (ts >= max(lo, 0.0) - eps) & (ts <= min(hi, t_sim[-1]) + eps)
    n_fit = int(np.count_nonzero(keep))
    if n_fit < min_samples:
        raise RecordingError(
            f"{source}: only {n_fit} recorded samples fall inside the simulated window "
            f"[{lo:g}, {hi:g}] s (recording [{t_rec.min():.6g}, {t_rec.max():.6g}] s, time "
            f"offset {time_offset:g} s, simulation [0, {t_sim[-1]:.6g}] s); at least "
            f"{min_samples} are needed"
        )
    ts = np.clip(ts[keep], 0.0, t_sim[-1])
    pos = ts / (t_sim[1] - t_sim[0])
    index = np.clip(np.floor(pos + 1e-9).astype(np.int64), 0, t_sim.size - 2)
    frac = np.clip(pos - index, 0.0, 1.0)
    return keep, ts, index, frac


@dataclass(frozen=True, eq=False)
class LinkTarget:
    """Poses of several links prepared against one simulation: each fitted row compares the
    tracked link's recorded position with the simulated one at its time (log interpolated as in
    :class:`Target`), after the best rigid transform of the simulation into the file's frame
    (:func:`cobrax.align.align_jax`, fitted to all the file's rows at once: its own start frame,
    ``N_ALIGN`` nuisance parameters).

    Attributes:
        simulation: the :class:`~cobrax.simulate.Simulation`.
        link: (M,) link index of each fitted row.  index, frac, t: as :class:`Target`.
        rec_xyz: (M, 3) recorded positions [m].  weight, source, time_offset: as :class:`Target`.
        sigma: position noise σ [m] per coordinate, or None.
    """

    simulation: Simulation
    link: np.ndarray
    index: np.ndarray
    t: np.ndarray
    rec_xyz: np.ndarray
    frac: np.ndarray
    weight: float = 1.0
    source: str = "<array>"
    time_offset: float = 0.0
    sigma: float | None = None
    kind = "links"
    quality = {}

    def n_resid(self, ncomp: int) -> int:
        return int(self.index.size) * ncomp

    def n_nuisance(self, align_mode: str) -> int:
        return N_ALIGN[align_mode]


@dataclass(frozen=True, eq=False)
class ServoTarget:
    """Servo telemetry prepared against one simulation: at each fitted row the joint angle and
    the joint torque (the actuator force the MJX model applies, ``Log.torque``), interpolated on
    the log, against the recorded position and ``torque_constant`` × present current.

    Attributes:
        joint: (M,) joint index of each row.  index, frac, t: as :class:`Target`.
        q: (M,) recorded angles [rad].  torque: (M,) recorded torques k_t·I [N·m].
        sigma_q: angle noise σ [rad].  sigma_tau: torque noise σ [N·m] (k_t·σ_I).
        torque_constant: k_t [N·m/A] used.  weight, source, time_offset: as :class:`Target`.
    """

    simulation: Simulation
    joint: np.ndarray
    index: np.ndarray
    t: np.ndarray
    q: np.ndarray
    torque: np.ndarray
    frac: np.ndarray
    sigma_q: float | None = None
    sigma_tau: float | None = None
    torque_constant: float = 1.0
    weight: float = 1.0
    source: str = "<array>"
    time_offset: float = 0.0
    kind = "servo"
    quality = {}

    @property
    def sigma(self):
        if self.sigma_q is None or self.sigma_tau is None:
            return None
        return (self.sigma_q, self.sigma_tau)

    def n_resid(self, ncomp: int) -> int:
        return 2 * int(self.index.size)

    def n_nuisance(self, align_mode: str) -> int:
        return 0


@dataclass(frozen=True, eq=False)
class ScanTarget:
    """A terrain scan prepared against one SCM simulation: the scan resampled (bilinear) onto the
    SCM nodes it covers, compared with the final SCM height field (``SCMState.level``) there.

    Attributes:
        nodes: (Q,) flat indices (iy·nx + ix) of the covered SCM nodes.  z: (Q,) scan heights.
        free_dz: the scan's frame is ``world_dz``: one height offset is profiled out (the mean
            difference), 1 nuisance parameter.  sigma: height noise σ [m].
    """

    simulation: Simulation
    nodes: np.ndarray
    z: np.ndarray
    free_dz: bool = False
    sigma: float | None = None
    weight: float = 1.0
    source: str = "<array>"
    kind = "scan"
    quality = {}
    time_offset = 0.0

    def n_resid(self, ncomp: int) -> int:
        return int(self.nodes.size)

    def n_nuisance(self, align_mode: str) -> int:
        return int(self.free_dz)


def _read(kind, recording, cls, n_links):
    from cobrax.observations import read_observation

    if isinstance(recording, cls):
        return recording
    return read_observation(kind, recording, n_links=n_links)


def prepare_link_target(
    simulation: Simulation, recording, *, time_offset: float = 0.0, t_start=None, t_end=None,
    weight: float = 1.0, sigma: float | None = None, min_samples: int = 5,
) -> LinkTarget:  # fmt: skip
    """A :class:`LinkTarget` from a :class:`~cobrax.observations.LinkPoses` or a link-pose CSV
    (read with its validation). ``sigma`` [m] overrides the file's ``# sigma_m``."""
    from cobrax.observations import LinkPoses

    n = simulation.cfg.robot.n_links
    rec = _read("links", recording, LinkPoses, n)
    sigma = rec.sigma if sigma is None else sigma
    _check_weight_sigma(weight, sigma)
    if rec.n_links != n or int(rec.link.max()) >= n:
        raise RecordingError(
            f"{rec.source}: recorded for {rec.n_links} links, the simulation has {n}"
        )
    keep, ts, index, frac = _place(
        simulation, rec.t, rec.source, time_offset, t_start, t_end, min_samples
    )
    return LinkTarget(
        simulation, rec.link[keep], index, ts, rec.pos[keep], frac, float(weight), rec.source,
        float(time_offset), None if sigma is None else float(sigma),
    )  # fmt: skip


def prepare_servo_target(
    simulation: Simulation, recording, *, time_offset: float = 0.0, t_start=None, t_end=None,
    weight: float = 1.0, sigma_q: float | None = None, sigma_current: float | None = None,
    torque_constant: float | None = None, min_samples: int = 5,
) -> ServoTarget:  # fmt: skip
    """A :class:`ServoTarget` from a :class:`~cobrax.observations.ServoLog` or a servo CSV.
    ``torque_constant`` [N·m/A] defaults to the config's ``robot.torque_constant``; ``sigma_q``
    [rad] and ``sigma_current`` [A] override the file's ``# sigma_rad`` / ``# sigma_A``."""
    from cobrax.observations import ServoLog

    n = simulation.cfg.robot.n_links
    rec = _read("servo", recording, ServoLog, n)
    kt = simulation.cfg.robot.torque_constant if torque_constant is None else torque_constant
    if not (kt > 0 and math.isfinite(kt)):
        raise ValueError(f"torque_constant must be a positive number, got {kt}")
    sq = rec.sigma_q if sigma_q is None else sigma_q
    si = rec.sigma_current if sigma_current is None else sigma_current
    _check_weight_sigma(weight, sq, si)
    if rec.n_links != n or int(rec.joint.max()) >= n - 1:
        raise RecordingError(
            f"{rec.source}: recorded for {rec.n_links} links, the simulation has {n}"
        )
    keep, ts, index, frac = _place(
        simulation, rec.t, rec.source, time_offset, t_start, t_end, min_samples
    )
    return ServoTarget(
        simulation, rec.joint[keep], index, ts, rec.q[keep], kt * rec.current[keep], frac,
        None if sq is None else float(sq), None if si is None else float(kt * si), float(kt),
        float(weight), rec.source, float(time_offset),
    )  # fmt: skip


def prepare_scan_target(
    simulation: Simulation, recording, *, weight: float = 1.0, sigma: float | None = None,
    min_nodes: int = 4,
) -> ScanTarget:  # fmt: skip
    """A :class:`ScanTarget` from a :class:`~cobrax.observations.TerrainScan` or a scan
    ``.npz``: the scan interpolated onto the SCM nodes it covers. ``sigma`` [m] overrides the
    file's.

    Raises:
        ValueError: the simulation is not on SCM ground (a scan compares the final SCM height
            field; rigid and compliant ground do not deform).  RecordingError: a bad file, or
            fewer than ``min_nodes`` SCM nodes covered.
    """
    from cobrax.observations import TerrainScan, scan_on_grid

    model = simulation.cfg.terrain.model
    src = recording.source if isinstance(recording, TerrainScan) else str(recording)
    if model != "scm":
        raise ValueError(
            f"{src}: a terrain scan needs SCM ground (terrain.model: scm), this simulation is on "
            f"{model!r} ground, which does not deform; drop the scan or fit on SCM"
        )
    rec = _read("scan", recording, TerrainScan, simulation.cfg.robot.n_links)
    sigma = rec.sigma if sigma is None else sigma
    _check_weight_sigma(weight, sigma)
    xs, ys = simulation.model.ground.node_axes()
    zi, ok = scan_on_grid(rec, xs, ys)
    nodes = np.flatnonzero(ok.ravel())
    if nodes.size < min_nodes:
        raise RecordingError(
            f"{rec.source}: the scan (x [{rec.x[0]:g}, {rec.x[-1]:g}], y [{rec.y[0]:g}, "
            f"{rec.y[-1]:g}] m) covers {nodes.size} SCM node(s) of the grid (x [{xs[0]:g}, "
            f"{xs[-1]:g}], y [{ys[0]:g}, {ys[-1]:g}] m); at least {min_nodes} needed"
        )
    return ScanTarget(
        simulation, nodes, zi.ravel()[nodes], rec.frame == "world_dz",
        None if sigma is None else float(sigma), float(weight), rec.source,
    )  # fmt: skip


def prepare(kind: str, simulation: Simulation, recording, **kwargs):
    """The target of observation ``kind`` (``head``, ``links``, ``servo``, ``scan``)."""
    fns = dict(head=prepare_target, links=prepare_link_target, servo=prepare_servo_target,
               scan=prepare_scan_target)  # fmt: skip
    if kind not in fns:
        raise ValueError(f"unknown observation kind {kind!r}; expected one of {list(fns)}")
    return fns[kind](simulation, recording, **kwargs)


TARGET_TYPES = (Target, LinkTarget, ServoTarget, ScanTarget)


def check_sigmas(targets) -> bool:
    """Whether the residual is whitened (every block divided by its σ): True when any target
    states σ, which then every target must (a ValueError naming those without); False when all
    are head trajectories without σ (the residual in metres). Several kinds without σ cannot be
    weighted against each other: a ValueError."""
    have = [t.sigma is not None for t in targets]
    if any(have) and not all(have):
        miss = [f"{t.kind}:{t.source}" for t, h in zip(targets, have) if not h]
        raise ValueError(
            f"the noise sigma is given for some sources but not for {miss}: give sigma for every "
            "source (file header or sigma=...), so the residual blocks can be weighted"
        )
    if not any(have) and any(t.kind != "head" for t in targets):
        raise ValueError(
            "a calibration with observations other than the head trajectory needs the noise "
            "sigma of every source (file header or sigma=...) to weight them; missing for "
            f"{[f'{t.kind}:{t.source}' for t in targets]}"
        )
    return all(have)


def as_targets(items) -> list[Target]:
    out = []
    for i, it in enumerate(items):
        if isinstance(it, TARGET_TYPES):
            out.append(it)
        elif isinstance(it, (tuple, list)) and len(it) in (2, 3):
            kw = it[2] if len(it) == 3 else {}
            out.append(prepare_target(it[0], it[1], **kw))
        else:
            raise ValueError(
                f"target {i}: expected a Target or (Simulation, recording[, kwargs]), got "
                f"{type(it).__name__}"
            )
    if not out:
        raise ValueError("no targets: give at least one (simulation, recording) pair")
    # the targets of one simulation are evaluated by one rollout: keep them together (stable)
    first = {}
    for t in out:
        first.setdefault(id(t.simulation), len(first))
    return sorted(out, key=lambda t: first[id(t.simulation)])

"""Targets: one simulation and one recording, prepared for the residual (sampling times,
interpolation weights, the fitted window)."""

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
    """

    simulation: Simulation
    index: np.ndarray
    t: np.ndarray
    rec_xyz: np.ndarray
    frac: np.ndarray
    weight: float = 1.0
    source: str = "<array>"
    time_offset: float = 0.0
    quality: dict = field(default_factory=dict)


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

    Raises:
        RecordingError: unreadable or invalid file, the quality check's rejection (with every
            reason), or too little overlap with the simulated window.  ValueError: bad
            arguments.
    """
    if not (weight > 0 and math.isfinite(weight)):
        raise ValueError(f"weight must be a positive number, got {weight}")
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
    t_sim = sample_times(simulation)
    if t_sim.size < 2:
        raise ValueError("the simulation logs fewer than 2 samples: nothing to fit against")
    g = simulation.cfg.gait
    lo = (g.t_settle if not g.csv else 0.0) if t_start is None else float(t_start)
    hi = t_sim[-1] if t_end is None else float(t_end)
    eps = 1e-9
    ts = np.asarray(rec.t, np.float64) - time_offset  # the samples' simulation times
    keep = (ts >= max(lo, 0.0) - eps) & (ts <= min(hi, t_sim[-1]) + eps)
    n_fit = int(np.count_nonzero(keep))
    if n_fit < min_samples:
        raise RecordingError(
            f"{rec.source}: only {n_fit} recorded samples fall inside the simulated window "
            f"[{lo:g}, {hi:g}] s (recording [{rec.t[0]:.6g}, {rec.t[-1]:.6g}] s, time offset "
            f"{time_offset:g} s, simulation [0, {t_sim[-1]:.6g}] s); at least {min_samples} are "
            "needed"
        )
    ts = np.clip(ts[keep], 0.0, t_sim[-1])
    pos = ts / (t_sim[1] - t_sim[0])
    index = np.clip(np.floor(pos + 1e-9).astype(np.int64), 0, t_sim.size - 2)
    frac = np.clip(pos - index, 0.0, 1.0)
    y = np.asarray(rec.pos, np.float64)[keep]
    return Target(
        simulation, index, ts, y, frac, float(weight), rec.source, float(time_offset), qmetrics
    )


def as_targets(items) -> list[Target]:
    out = []
    for i, it in enumerate(items):
        if isinstance(it, Target):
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
    return out

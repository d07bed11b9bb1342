"""Recorded head trajectories and joint recordings: read, validate, write, resample, quality-check
and synthesise (docs/model.md §8, the "recorded data in" half of calibration).

Everything here runs on the host in NumPy float64: recordings are data, prepared once before a
calibration and handed to the traced loss as arrays (docs/code-style.md §3). Frame alignment, which
the loss calls inside ``jax.grad``, lives in :mod:`cobrax.align`.

Conventions
-----------
* Units are SI: seconds, metres, radians. Readers convert with ``units=`` (see :func:`parse_units`)
  and, unless ``check_units=False``, refuse data whose scale looks like another unit.
* Quaternions are stored **w, x, y, z** (scalar first, as MuJoCo / MJX). The TUM format (VIO, evo)
  stores them **x, y, z, w**; :func:`read_tum` and :func:`write_tum` reorder. A quaternion
  ``q_wxyz`` maps head-frame vectors into the recording frame.
* Time stamps must increase strictly. They are kept as recorded (no shift to zero).

Every problem with a file raises :class:`RecordingError` naming the file, the line (or row) and
what is wrong, so that a bad trial fails loudly instead of being silently fitted.
"""

from __future__ import annotations

import csv
import io as _io
import math
import os
import re
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cobrax.io import file_mode

__all__ = [
    "RecordingError",
    "Trajectory",
    "JointRecording",
    "QualityReport",
    "parse_units",
    "read_tum",
    "write_tum",
    "read_mocap_csv",
    "write_trajectory_csv",
    "read_joint_csv",
    "write_joint_csv",
    "read_trajectory",
    "resample",
    "resample_joints",
    "check_quality",
    "synthesize",
    "random_start_frame",
    "quat_mul",
    "quat_from_matrix",
    "quat_to_matrix",
]

QUAT_TOL = 1e-3
"""Default tolerance on | |q| - 1 | below which a quaternion is silently renormalised (exporters
that round to 4-6 decimals stay well inside it; anything beyond is a corrupt row)."""

# Scale plausibility for a snake robot's head (metres, seconds). A recording beyond these after
# unit conversion is almost certainly in another unit (or lost tracking).
_MAX_PLAUSIBLE_STEP_M = 10.0
_MAX_PLAUSIBLE_EXTENT_M = 100.0
_MAX_PLAUSIBLE_MEDIAN_SPEED = 5.0
_MAX_PLAUSIBLE_DT_S = 0.5
_MAX_PLAUSIBLE_ANGLE_RAD = 2.0 * math.pi

_LENGTH_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
_TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
_ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
_UNIT_WORDS = {
    "cm": "centimetres",
    "mm": "millimetres",
    "ms": "milliseconds",
    "us": "microseconds",
    "ns": "nanoseconds",
    "deg": "degrees",
}

TUM_FIELDS = ("t", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
TRAJ_KEYS = ("t", "x", "y", "z", "qw", "qx", "qy", "qz")


class RecordingError(ValueError):
    """A recording file (or a recording about to be written) is unusable. The message names the
    file, the line/row where known, and the problem."""


# --------------------------------------------------------------------------- data classes


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A recorded (or synthetic) head-link trajectory, SI units, host NumPy float64.

    Attributes:
        t: (N,) time stamps [s], strictly increasing.
        pos: (N, 3) head position [m] in the recording's frame.
        quat_wxyz: (N, 4) unit head orientation, scalar first (w, x, y, z) like MuJoCo. (TUM
            files store x, y, z, w; the readers reorder.)
        source: where it came from (file path or a label), used in error messages.
        sigma: position noise σ per coordinate [m] where the recording states it (a file's
            ``# sigma_m:`` header, in the file's length unit), else None. The calibration
            weights the recording by it.

    Construction checks shapes only; the readers (or :meth:`validate`) check values.
    """

    t: np.ndarray
    pos: np.ndarray
    quat_wxyz: np.ndarray
    source: str = "<array>"
    sigma: float | None = None

    def __post_init__(self):
        t = np.asarray(self.t, dtype=np.float64)
        pos = np.asarray(self.pos, dtype=np.float64)
        quat = np.asarray(self.quat_wxyz, dtype=np.float64)
        n = t.shape[0] if t.ndim == 1 else -1
        if t.ndim != 1 or pos.shape != (n, 3) or quat.shape != (n, 4):
            raise ValueError(
                f"{self.source}: Trajectory needs t (N,), pos (N, 3), quat_wxyz (N, 4); got "
                f"{t.shape}, {pos.shape}, {quat.shape}"
            )
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "pos", pos)
        object.__setattr__(self, "quat_wxyz", quat)

    def __len__(self) -> int:
        return self.t.shape[0]

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def rate_hz(self) -> float:
        """Median sampling rate [Hz]."""
        return float(1.0 / np.median(np.diff(self.t)))

    def validate(self, *, min_rows: int = 2, quat_tol: float = QUAT_TOL) -> Trajectory:
        """Full value checks (finite, strictly increasing time, unit quaternions); returns a copy
        with quaternions renormalised. Raises :class:`RecordingError`."""
        rows = np.arange(len(self))
        t, pos, quat = _validate_pose_rows(
            self.t, self.pos, self.quat_wxyz, self.source, rows, "row", min_rows, quat_tol
        )
        return Trajectory(t, pos, quat, self.source, self.sigma)

    def transformed(self, R, t) -> Trajectory:
        """The trajectory expressed in another frame: pos' = R pos + t, q' = q_R ⊗ q.

        Args:
            R: (3, 3) rotation matrix.  t: (3,) translation [m].
        """
        R = np.asarray(R, dtype=np.float64)
        qr = quat_from_matrix(R)
        return Trajectory(
            self.t.copy(),
            self.pos @ R.T + np.asarray(t, dtype=np.float64),
            quat_mul(np.broadcast_to(qr, self.quat_wxyz.shape), self.quat_wxyz),
            self.source,
            self.sigma,
        )


@dataclass(frozen=True, eq=False)
class JointRecording:
    """Commanded or encoder joint trajectories, SI units, host NumPy float64.

    Attributes:
        t: (N,) time stamps [s], strictly increasing.
        q: (N, nj) joint angles [rad].
        names: (nj,) joint/column names, in the order of ``q``'s columns.
        source: file path or label.
    """

    t: np.ndarray
    q: np.ndarray
    names: tuple[str, ...]
    source: str = "<array>"

    def __post_init__(self):
        t = np.asarray(self.t, dtype=np.float64)
        q = np.asarray(self.q, dtype=np.float64)
        names = tuple(str(s) for s in self.names)
        if t.ndim != 1 or q.ndim != 2 or q.shape != (t.shape[0], len(names)):
            raise ValueError(
                f"{self.source}: JointRecording needs t (N,), q (N, nj) and nj names; got "
                f"{t.shape}, {q.shape}, {len(names)} names"
            )
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "names", names)

    def __len__(self) -> int:
        return self.t.shape[0]


@dataclass
class QualityReport:
    """Result of :func:`check_quality`.

    Attributes:
        ok: True when no check failed.
        reasons: one human-readable line per failed check (empty when ok).
        metrics: the measured values (max gap, max jump, max speed, height wander, loop error).
        source: the trajectory's source, for messages.
    """

    ok: bool
    reasons: list[str] = field(default_factory=list)
    metrics: dict[str, float] = field(default_factory=dict)
    source: str = "<array>"

    def raise_if_bad(self) -> None:
        """Raise :class:`RecordingError` listing every reason if the recording was rejected."""
        if not self.ok:
            raise RecordingError(
                f"{self.source}: recording rejected by the quality check: "
                + "; ".join(self.reasons)
            )


# --------------------------------------------------------------------------- quaternions


def quat_mul(a, b):
    """Hamilton product a ⊗ b of (..., 4) w,x,y,z quaternions."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_to_matrix(q):
    """(..., 4) unit w,x,y,z quaternions -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def quat_from_matrix(R):
    """(3, 3) rotation matrix -> (4,) unit w,x,y,z quaternion with w >= 0 (Shepperd's method,
    which picks the largest pivot so it is accurate for every rotation)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    diag = np.diag(R)
    k = int(np.argmax(np.concatenate([[tr], diag])))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def _slerp(q0, q1, a):
    """Spherical interpolation between (M, 4) unit quaternions at fractions a (M,), along the
    shorter arc (q and -q are the same rotation). Falls back to normalised lerp for nearly equal
    quaternions, where slerp's 1/sin(angle) is ill-conditioned."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[:, None] < 0.0, -q1, q1)
    dot = np.abs(dot)
    a = a[:, None]
    theta = np.arccos(np.clip(dot, -1.0, 1.0))[:, None]
    small = theta < 1e-6
    sin_t = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / sin_t)
    w1 = np.where(small, a, np.sin(a * theta) / sin_t)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


# --------------------------------------------------------------------------- units


@dataclass(frozen=True)
class _Units:
    length: str = "m"
    time: str = "s"
    angle: str = "rad"

    def suggest(self, **change: str) -> str:
        """The ``units=`` string to suggest in an error message, keeping the other units."""
        u = {"length": self.length, "time": self.time, "angle": self.angle, **change}
        toks = [u["length"] != "m" and u["length"], u["time"] != "s" and u["time"]]
        toks.append(u["angle"] != "rad" and u["angle"])
        return ",".join(t for t in toks if t) or "m,s"


def parse_units(units: str | Mapping[str, str] | None) -> tuple[float, float, float]:
    """Scale factors (length→m, time→s, angle→rad) from a ``units=`` argument.

    Args:
        units: ``None`` (SI); a string of comma/space separated unit names, each recognised as a
            length (``m, cm, mm``), time (``s, ms, us, ns``) or angle (``rad, deg``) unit, e.g.
            ``"mm"``, ``"mm,ms"``, ``"ms deg"``; or a mapping ``{"length": "mm", "time": "ms",
            "angle": "deg"}``.

    Returns:
        (length_scale, time_scale, angle_scale): multiply file values by these to get SI.
    """
    u = _parse_units(units)
    return _LENGTH_UNITS[u.length], _TIME_UNITS[u.time], _ANGLE_UNITS[u.angle]


def _parse_units(units) -> _Units:
    if units is None:
        return _Units()
    kinds = {"length": _LENGTH_UNITS, "time": _TIME_UNITS, "angle": _ANGLE_UNITS}
    if isinstance(units, Mapping):
        out = {}
        for kind, name in units.items():
            if kind not in kinds or name not in kinds[kind]:
                raise ValueError(f"unknown unit {kind}={name!r}; known: {kinds}")
            out[kind] = name
        return _Units(**out)
    out = {}
    for tok in re.split(r"[,\s/]+", str(units).strip()):
        if not tok:
            continue
        kind = next((k for k, table in kinds.items() if tok in table), None)
        if kind is None:
            known = ", ".join(n for table in kinds.values() for n in table)
            raise ValueError(f"unknown unit {tok!r} in units={units!r}; known: {known}")
        if kind in out and out[kind] != tok:
            raise ValueError(f"units={units!r} gives two {kind} units")
        out[kind] = tok
    return _Units(**out)


def _check_time_scale(t, source, units: _Units):
    dt = np.diff(t)
    if dt.size == 0:
        return
    med = float(np.median(dt))
    if med <= _MAX_PLAUSIBLE_DT_S:
        return
    for name in ("ms", "us", "ns"):
        cand = med * _TIME_UNITS[name] / _TIME_UNITS[units.time]
        if 1e-4 <= cand <= _MAX_PLAUSIBLE_DT_S:
            raise RecordingError(
                f"{source}: median time step is {med:.6g} s ({1.0 / med:.3g} Hz), implausibly "
                f"slow for a head trajectory: looks like {_UNIT_WORDS[name]}; pass "
                f"units={units.suggest(time=name)!r} (or check_units=False)"
            )
    raise RecordingError(
        f"{source}: median time step is {med:.6g} s ({1.0 / med:.3g} Hz), implausibly slow for "
        f"a head trajectory; check the time unit (pass units=..., or check_units=False)"
    )


def _check_length_scale(t, pos, source, units: _Units, rows, row_word):
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    extent = float(np.max(np.abs(pos))) if pos.size else 0.0
    med_speed = float(np.median(step / np.diff(t))) if step.size else 0.0
    problem = None
    if step.size and step.max() > _MAX_PLAUSIBLE_STEP_M:
        i = int(np.argmax(step))
        problem = (
            f"position jumps by {step[i]:.6g} m between {row_word}s {rows[i]} and {rows[i + 1]}"
        )
        worst = step[i] / _MAX_PLAUSIBLE_STEP_M
    elif extent > _MAX_PLAUSIBLE_EXTENT_M:
        problem = f"positions reach {extent:.6g} m from the origin"
        worst = extent / _MAX_PLAUSIBLE_EXTENT_M
    elif med_speed > _MAX_PLAUSIBLE_MEDIAN_SPEED:
        problem = f"median head speed is {med_speed:.6g} m/s"
        worst = med_speed / _MAX_PLAUSIBLE_MEDIAN_SPEED
    if problem is None:
        return
    for name in ("mm", "cm"):
        if worst * _LENGTH_UNITS[name] / _LENGTH_UNITS[units.length] <= 1.0:
            raise RecordingError(
                f"{source}: {problem}: looks like {_UNIT_WORDS[name]}; pass "
                f"units={units.suggest(length=name)!r} (or check_units=False if this is a "
                f"tracking loss, then reject it with check_quality)"
            )
    raise RecordingError(
        f"{source}: {problem}, implausible for the robot's head; check the length unit "
        f"(units=...) or pass check_units=False and inspect it with check_quality"
    )


# --------------------------------------------------------------------------- validation


def _validate_time(t, source, rows, row_word, min_rows):
    if t.shape[0] < min_rows:
        raise RecordingError(
            f"{source}: too few rows: {t.shape[0]} data row(s), at least {min_rows} needed"
        )
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0.0)
    if bad.size:
        i = int(bad[0])
        if dt[i] == 0.0:
            raise RecordingError(
                f"{source}, {row_word} {rows[i + 1]}: duplicate time stamp {float(t[i + 1])!r} "
                f"(same as {row_word} {rows[i]}); time stamps must increase strictly"
            )
        raise RecordingError(
            f"{source}, {row_word} {rows[i + 1]}: non-monotone time stamp {float(t[i + 1])!r} "
            f"is before {float(t[i])!r} on {row_word} {rows[i]}; time stamps must increase strictly"
        )


def _check_finite(arr, names, source, rows, row_word):
    bad = ~np.isfinite(arr)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise RecordingError(
            f"{source}, {row_word} {rows[r]}: value {float(arr[r, c])!r} in column {names[c]!r} is "
            f"NaN or infinite"
        )


def _validate_pose_rows(t, pos, quat, source, rows, row_word, min_rows, quat_tol, names=TRAJ_KEYS):
    """``names``: the 8 column names in TRAJ_KEYS order, for messages."""
    _check_finite(t[:, None], names[:1], source, rows, row_word)
    _check_finite(pos, names[1:4], source, rows, row_word)
    _check_finite(quat, names[4:], source, rows, row_word)
    _validate_time(t, source, rows, row_word, min_rows)
    norm = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > quat_tol)
    if bad.size:
        i = int(bad[0])
        raise RecordingError(
            f"{source}, {row_word} {rows[i]}: non-unit quaternion (norm {norm[i]:.6g}, tolerance "
            f"{quat_tol:g}); {bad.size} row(s) affected"
        )
    return t, pos, quat / norm[:, None]


def _finish_trajectory(
    t, pos, quat, source, rows, row_word, units, check_units, min_rows, tol, names, sigma=None
):
    lscale, tscale, _ = parse_units(units)
    t, pos, quat = _validate_pose_rows(t, pos, quat, source, rows, row_word, min_rows, tol, names)
    t = t * tscale
    pos = pos * lscale
    if check_units:
        u = _parse_units(units)
        _check_time_scale(t, source, u)
        _check_length_scale(t, pos, source, u, rows, row_word)
    return Trajectory(t, pos, quat, source, None if sigma is None else sigma * lscale)


_META = re.compile(r"^#\s*([A-Za-z_]\w*)\s*:\s*(.*?)\s*$")


def leading_meta(path, source) -> dict[str, tuple[str, int]]:
    """``# key: value`` comment lines before a file's first other line: {key (lower case):
    (value, line)}. Other comments (a TUM field list) are skipped."""
    meta: dict[str, tuple[str, int]] = {}
    with _open_text(path, source, newline="") as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line:
                continue
            if not line.startswith("#"):
                break
            m = _META.match(line)
            if m:
                meta[m.group(1).lower()] = (m.group(2), lineno)
    return meta


def meta_float(meta, key, source) -> float | None:
    """The positive number of header field ``key`` of :func:`leading_meta`'s ``meta``, None
    where absent; :class:`RecordingError` naming the file, line and field otherwise."""
    if key not in meta:
        return None
    tok, line = meta[key]
    try:
        v = float(tok)
    except ValueError:
        raise RecordingError(
            f"{source}, line {line}: cannot parse {tok!r} in header field {key!r} as a number"
        ) from None
    if not (v > 0 and math.isfinite(v)):
        raise RecordingError(f"{source}, line {line}: header field {key!r} must be > 0, got {v}")
    return v


def _sigma_line(traj) -> str:
    return "" if traj.sigma is None else f"# sigma_m: {_fmt(traj.sigma)}\n"


def _parse_float(tok, source, where, col):
    tok = tok.strip()
    if tok == "":
        raise RecordingError(f"{source}, {where}: missing value in column {col!r}")
    try:
        return float(tok)
    except ValueError:
        raise RecordingError(
            f"{source}, {where}: cannot parse {tok!r} in column {col!r} as a number"
        ) from None


# --------------------------------------------------------------------------- TUM


def read_tum(
    path,
    *,
    units: str | Mapping[str, str] | None = None,
    check_units: bool = True,
    min_rows: int = 2,
    quat_tol: float = QUAT_TOL,
) -> Trajectory:
    """Read a TUM trajectory (``t tx ty tz qx qy qz qw`` per line, whitespace separated, ``#``
    comments and blank lines ignored): the format of VIO exports and of the evo tool. An optional
    ``# sigma_m: 0.002`` comment before the data states the position noise σ
    (:attr:`Trajectory.sigma`, in the file's length unit).

    Args:
        path: file to read.
        units: units of the file's numbers (see :func:`parse_units`); default SI.
        check_units: refuse positions/time spans that look like another unit.
        min_rows: fewest data rows accepted.
        quat_tol: quaternions with | |q| - 1 | <= quat_tol are renormalised, others rejected.

    Returns:
        :class:`Trajectory` with ``quat_wxyz`` reordered from the file's x, y, z, w.

    Raises:
        RecordingError: naming the file and line (wrong field count, unparsable or missing
            numbers, NaN, non-monotone or duplicate time, too few rows, non-unit quaternion,
            implausible units).
    """
    source = str(path)
    rows, lines = [], []
    with _open_text(path, source) as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            toks = line.split()
            if len(toks) != 8:
                raise RecordingError(
                    f"{source}, line {lineno}: expected 8 values ({' '.join(TUM_FIELDS)}), "
                    f"found {len(toks)}"
                )
            where = f"line {lineno}"
            rows.append([_parse_float(tok, source, where, c) for tok, c in zip(toks, TUM_FIELDS)])
            lines.append(lineno)
    data = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    quat = data[:, [7, 4, 5, 6]]
    sigma = meta_float(leading_meta(path, source), "sigma_m", source)
    return _finish_trajectory(
        data[:, 0],
        data[:, 1:4],
        quat,
        source,
        lines,
        "line",
        units,
        check_units,
        min_rows,
        quat_tol,
        ("t", "tx", "ty", "tz", "qw", "qx", "qy", "qz"),
        sigma,
    )


def write_tum(path, traj: Trajectory, *, comment: str | None = None) -> None:
    """Write ``traj`` as a TUM file (``t tx ty tz qx qy qz qw``, SI, full float64 precision so a
    read returns the same numbers; ``# sigma_m:`` where the trajectory states its noise).
    Atomic: the trajectory is validated and the whole text formatted first, then written to a
    temporary file beside ``path`` and moved over it with ``os.replace``; on any error nothing
    is left at ``path`` (or its old content stays).

    Raises:
        RecordingError: invalid trajectory, or ``path`` is a directory / its folder is missing.
    """
    traj = traj.validate(min_rows=1)
    q = traj.quat_wxyz[:, [1, 2, 3, 0]]
    data = np.concatenate([traj.t[:, None], traj.pos, q], axis=1)
    head = _sigma_line(traj) + "# " + " ".join(TUM_FIELDS) + "\n"
    if comment:
        head = "".join(f"# {c}\n" for c in comment.splitlines()) + head
    body = "".join(" ".join(_fmt(v) for v in row) + "\n" for row in data)
    _atomic_write_text(path, head + body)


def _fmt(v: float) -> str:
    return repr(float(v))


def _open_text(path, source, newline=None):
    """The whole file as a text stream (UTF-8): a file that cannot be read or is not UTF-8
    raises :class:`RecordingError` naming it (and, for bad bytes, their line)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise RecordingError(f"{source}: cannot read the recording: {e.strerror}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise RecordingError(
            f"{source}, line {line}: not UTF-8 text (byte 0x{data[e.start]:02x} at offset "
            f"{e.start}); save the recording as UTF-8 or ASCII"
        ) from None
    return _io.StringIO(text, newline=newline)


def _atomic_write_text(path, text: str) -> None:
    path = Path(path)
    if path.is_dir():
        raise RecordingError(f"{path}: cannot write a recording: the target is a directory")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise RecordingError(f"{path}: cannot write a recording: folder {parent} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:
        raise RecordingError(f"{path}: cannot write a recording: {e.strerror}") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode())  # mkstemp makes 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


# --------------------------------------------------------------------------- CSV


def _read_csv_table(path, delimiter, needed: Sequence[str | int], source):
    """Header-row CSV -> (header, (M, len(needed)) float array, row line numbers). ``needed``
    names columns by header name (exact, then case-insensitive) or by 0-based index."""
    with _open_text(path, source, newline="") as f:
        reader = csv.reader(f, delimiter=delimiter)
        header = None
        for row in reader:
            if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                continue
            header = [h.strip() for h in row]
            header_line = reader.line_num
            break
        if header is None:
            raise RecordingError(f"{source}: no header row (the file is empty)")
        idx = [_column_index(header, c, source, header_line) for c in needed]
        names = [header[i] for i in idx]
        rows, lines = [], []
        for row in reader:
            if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                continue
            where = f"row at line {reader.line_num}"
            if len(row) != len(header):
                raise RecordingError(
                    f"{source}, {where}: wrong column count: {len(row)} values, the header "
                    f"(line {header_line}) has {len(header)}"
                )
            rows.append([_parse_float(row[i], source, where, n) for i, n in zip(idx, names)])
            lines.append(reader.line_num)
    return header, names, np.asarray(rows, dtype=np.float64).reshape(-1, len(idx)), lines


def _column_index(header, col, source, header_line) -> int:
    if isinstance(col, int | np.integer):
        if not 0 <= col < len(header):
            raise RecordingError(
                f"{source}, line {header_line}: column index {col} out of range "
                f"(header has {len(header)} columns)"
            )
        return int(col)
    if col in header:
        return header.index(col)
    low = [h.lower() for h in header]
    if low.count(str(col).lower()) == 1:
        return low.index(str(col).lower())
    raise RecordingError(
        f"{source}, line {header_line}: column {col!r} not in the header {header}; pass "
        f"columns= to map them"
    )


def _pose_columns(columns, quat_order) -> list[str | int]:
    """Normalise ``columns`` to a list in TRAJ_KEYS order (t, x, y, z, qw, qx, qy, qz)."""
    if quat_order not in ("wxyz", "xyzw"):
        raise ValueError(f"quat_order must be 'wxyz' or 'xyzw', got {quat_order!r}")
    if columns is None:
        return list(TRAJ_KEYS)
    if isinstance(columns, Mapping):
        missing = [k for k in TRAJ_KEYS if k not in columns]
        extra = [k for k in columns if k not in TRAJ_KEYS]
        if missing or extra:
            raise ValueError(
                f"columns needs exactly the keys {TRAJ_KEYS}; missing {missing}, unknown {extra}"
            )
        return [columns[k] for k in TRAJ_KEYS]
    cols = list(columns)
    if len(cols) != 8:
        raise ValueError(f"columns as a sequence needs 8 entries (t, x, y, z, q*4), got {cols}")
    q = cols[4:]
    if quat_order == "xyzw":
        q = [q[3], q[0], q[1], q[2]]
    return cols[:4] + q


def read_mocap_csv(
    path,
    *,
    columns: Mapping[str, str | int] | Sequence[str | int] | None = None,
    quat_order: str = "wxyz",
    delimiter: str = ",",
    units: str | Mapping[str, str] | None = None,
    check_units: bool = True,
    min_rows: int = 2,
    quat_tol: float = QUAT_TOL,
) -> Trajectory:
    """Read a motion-capture CSV with a header row (extra columns are ignored).

    Args:
        path: file to read.
        columns: which columns hold what. A mapping with keys ``t, x, y, z, qw, qx, qy, qz``
            (values: header names, matched exactly then case-insensitively, or 0-based indices),
            e.g. ``{"t": "Time", "x": "X", ..., "qw": "QW"}``; or a sequence of 8 names/indices
            ``(t, x, y, z, q1, q2, q3, q4)`` whose quaternion part is in ``quat_order``. Default:
            columns named ``t, x, y, z, qw, qx, qy, qz``.
        quat_order: ``"wxyz"`` or ``"xyzw"``, for the sequence form of ``columns``.
        delimiter: field separator.
        units: units of the file (e.g. ``"mm,ms"``); see :func:`parse_units`.
        check_units, min_rows, quat_tol: as in :func:`read_tum`.

    Returns:
        :class:`Trajectory` (SI, w,x,y,z quaternions).

    A ``# sigma_m: 0.002`` comment line before the header states the position noise σ (as in
    :func:`read_tum`).

    Raises:
        RecordingError: naming the file and the row's line (see :func:`read_tum`), or a column
            missing from the header.
    """
    source = str(path)
    cols = _pose_columns(columns, quat_order)
    _, names, data, lines = _read_csv_table(path, delimiter, cols, source)
    sigma = meta_float(leading_meta(path, source), "sigma_m", source)
    return _finish_trajectory(
        data[:, 0],
        data[:, 1:4],
        data[:, 4:8],
        source,
        lines,
        "row at line",
        units,
        check_units,
        min_rows,
        quat_tol,
        names,
        sigma,
    )


def write_trajectory_csv(
    path,
    traj: Trajectory,
    *,
    columns: Mapping[str, str] | None = None,
    delimiter: str = ",",
) -> None:
    """Write ``traj`` as a CSV with a header row, SI units, full precision; atomic as
    :func:`write_tum`.

    Args:
        columns: header names for the keys ``t, x, y, z, qw, qx, qy, qz`` (default: the keys);
            the columns are written in that key order.
    """
    traj = traj.validate(min_rows=1)
    names = [(columns or {}).get(k, k) for k in TRAJ_KEYS]
    data = np.concatenate([traj.t[:, None], traj.pos, traj.quat_wxyz], axis=1)
    text = _sigma_line(traj) + delimiter.join(names) + "\n"
    text += "".join(delimiter.join(_fmt(v) for v in row) + "\n" for row in data)
    _atomic_write_text(path, text)


def read_joint_csv(
    path,
    *,
    time_column: str | int = "t",
    joint_columns: Sequence[str | int] | None = None,
    delimiter: str = ",",
    units: str | Mapping[str, str] | None = None,
    check_units: bool = True,
    min_rows: int = 2,
    source: str | None = None,
) -> JointRecording:
    """Read commanded or encoder joint angles from a CSV with a header (``t, q0, ..., q10``).

    Args:
        path: file to read.
        time_column: header name or index of the time column.
        joint_columns: header names or indices of the joint columns, in joint order; default
            every other column in header order.
        delimiter: field separator.
        units: time and angle units of the file (e.g. ``"ms,deg"``).
        check_units: refuse time steps that look like ms and angles beyond 2π (degrees).
        min_rows: fewest data rows accepted.
        source: label for messages (default: the path).

    Returns:
        :class:`JointRecording` with ``q`` (N, nj) in radians and ``names`` from the header.
    """
    source = str(path) if source is None else source
    with _open_text(path, source, newline="") as f:
        first = next(
            (r for r in csv.reader(f, delimiter=delimiter) if r and not r[0].startswith("#")),
            None,
        )
    if first is None:
        raise RecordingError(f"{source}: no header row (the file is empty)")
    header = [h.strip() for h in first]
    if joint_columns is None:
        ti = _column_index(header, time_column, source, 1)
        joint_columns = [i for i in range(len(header)) if i != ti]
    needed = [time_column, *joint_columns]
    _, names, data, lines = _read_csv_table(path, delimiter, needed, source)
    u = _parse_units(units)
    _, tscale, ascale = parse_units(units)
    rw = "row at line"
    _check_finite(data, names, source, lines, rw)
    _validate_time(data[:, 0], source, lines, rw, min_rows)
    t = data[:, 0] * tscale
    q = data[:, 1:] * ascale
    if check_units:
        _check_time_scale(t, source, u)
        amax = float(np.max(np.abs(q))) if q.size else 0.0
        if amax > _MAX_PLAUSIBLE_ANGLE_RAD:
            r, c = np.unravel_index(int(np.argmax(np.abs(q))), q.shape)
            raise RecordingError(
                f"{source}, {rw} {lines[r]}: joint angle {q[r, c]:.6g} rad in column "
                f"{names[c + 1]!r} exceeds 2π: looks like degrees; pass "
                f"units={u.suggest(angle='deg')!r} (or check_units=False)"
            )
    return JointRecording(t, q, tuple(names[1:]), source)


def write_joint_csv(
    path, rec: JointRecording, *, time_column: str = "t", delimiter: str = ","
) -> None:
    """Write ``rec`` (SI: s, rad) as ``t, <names...>`` CSV, full precision; atomic as
    :func:`write_tum`. Raises :class:`RecordingError` for NaN values or non-increasing time."""
    rows = np.arange(len(rec))
    data = np.concatenate([rec.t[:, None], rec.q], axis=1)
    names = [time_column, *rec.names]
    _check_finite(data, names, rec.source, rows, "row")
    _validate_time(rec.t, rec.source, rows, "row", 1)
    text = delimiter.join(names) + "\n"
    text += "".join(delimiter.join(_fmt(v) for v in row) + "\n" for row in data)
    _atomic_write_text(path, text)


def read_trajectory(path, **kwargs) -> Trajectory:
    """Read a head trajectory choosing the reader by extension: ``.csv`` →
    :func:`read_mocap_csv`, anything else (``.tum``, ``.txt``) → :func:`read_tum`."""
    if Path(path).suffix.lower() == ".csv":
        return read_mocap_csv(path, **kwargs)
    return read_tum(path, **kwargs)


# --------------------------------------------------------------------------- resampling


def _bracket(t, t_new, tol, source):
    t_new = np.asarray(t_new, dtype=np.float64)
    lo, hi = t[0] - tol, t[-1] + tol
    out = (t_new < lo) | (t_new > hi)
    if out.any():
        raise RecordingError(
            f"{source}: requested times [{t_new.min():.9g}, {t_new.max():.9g}] s fall outside "
            f"the recording [{t[0]:.9g}, {t[-1]:.9g}] s (tolerance {tol:g} s); "
            f"{int(out.sum())} of {t_new.size} outside"
        )
    tc = np.clip(t_new, t[0], t[-1])
    i = np.clip(np.searchsorted(t, tc, side="right") - 1, 0, t.shape[0] - 2)
    a = (tc - t[i]) / (t[i + 1] - t[i])
    return tc, i, a


def resample(traj: Trajectory, t_new, *, tol: float = 1e-9) -> Trajectory:
    """Resample onto new times: linear interpolation for position, slerp (shorter arc) for
    orientation.

    Args:
        traj: recording with N >= 2 rows.
        t_new: (M,) times [s], any order.
        tol: how far [s] ``t_new`` may reach beyond the first/last stamp (values there are
            clamped to the end sample); beyond it :class:`RecordingError` is raised.

    Returns:
        :class:`Trajectory` with t = t_new (M,), pos (M, 3), quat_wxyz (M, 4).
    """
    tc, i, a = _bracket(traj.t, t_new, tol, traj.source)
    pos = traj.pos[i] + a[:, None] * (traj.pos[i + 1] - traj.pos[i])
    quat = _slerp(traj.quat_wxyz[i], traj.quat_wxyz[i + 1], a)
    return Trajectory(np.asarray(t_new, dtype=np.float64), pos, quat, traj.source, traj.sigma)


def resample_joints(rec: JointRecording, t_new, *, tol: float = 1e-9) -> JointRecording:
    """Linear resampling of joint angles onto (M,) times; same range rule as :func:`resample`."""
    _, i, a = _bracket(rec.t, t_new, tol, rec.source)
    q = rec.q[i] + a[:, None] * (rec.q[i + 1] - rec.q[i])
    return JointRecording(np.asarray(t_new, dtype=np.float64), q, rec.names, rec.source)


# --------------------------------------------------------------------------- quality


def check_quality(
    traj: Trajectory,
    *,
    max_gap_s: float | None = 0.25,
    max_jump_m: float | None = 0.10,
    max_speed: float | None = 2.0,
    max_height_wander_m: float | None = 0.10,
    max_loop_error_m: float | None = None,
    up_axis: int = 2,
    min_duration_s: float | None = None,
) -> QualityReport:
    """Decide whether a recording is fit to calibrate against, and why not.

    Checks (each disabled by passing ``None``):
      * gap: a time step longer than ``max_gap_s`` [s] (tracking dropped out);
      * jump: a sample-to-sample displacement beyond ``max_jump_m`` [m] (relocalisation jump);
      * speed spike: a finite-difference speed beyond ``max_speed`` [m/s];
      * drift, height: for a robot on level ground in a gravity-aligned frame, the peak-to-peak
        wander of the ``up_axis`` coordinate beyond ``max_height_wander_m`` [m];
      * drift, loop: for a trial known to end where it started, ‖pos[-1] - pos[0]‖ beyond
        ``max_loop_error_m`` [m] (default off);
      * duration shorter than ``min_duration_s`` [s].

    Defaults suit COBRA (head speed below ~0.5 m/s, 30-120 Hz). Returns a
    :class:`QualityReport`; call ``.raise_if_bad()`` to turn a rejection into an error.
    """
    t, pos = traj.t, traj.pos
    dt = np.diff(t)
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    speed = step / np.where(dt > 0, dt, np.inf)
    metrics = {
        "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
        "max_gap_s": float(dt.max()) if dt.size else 0.0,
        "max_jump_m": float(step.max()) if step.size else 0.0,
        "max_speed": float(speed.max()) if speed.size else 0.0,
        "height_wander_m": float(np.ptp(pos[:, up_axis])) if len(t) else 0.0,
        "loop_error_m": float(np.linalg.norm(pos[-1] - pos[0])) if len(t) else 0.0,
    }
    reasons = []

    def worst(values, limit, what, unit):
        bad = np.flatnonzero(values > limit)
        if bad.size:
            i = int(bad[np.argmax(values[bad])])
            reasons.append(
                f"{what} of {values[i]:.4g} {unit} at t={t[i]:.6g} s (rows {i}-{i + 1}; "
                f"{bad.size} over the limit {limit:g} {unit})"
            )

    if max_gap_s is not None:
        worst(dt, max_gap_s, "gap in time stamps", "s")
    if max_jump_m is not None:
        worst(step, max_jump_m, "position jump", "m")
    if max_speed is not None:
        worst(speed, max_speed, "speed spike", "m/s")
    if max_height_wander_m is not None and metrics["height_wander_m"] > max_height_wander_m:
        reasons.append(
            f"drift: height (axis {up_axis}) wanders by {metrics['height_wander_m']:.4g} m "
            f"peak to peak, over the limit {max_height_wander_m:g} m"
        )
    if max_loop_error_m is not None and metrics["loop_error_m"] > max_loop_error_m:
        reasons.append(
            f"drift: end-to-start loop error {metrics['loop_error_m']:.4g} m over the limit "
            f"{max_loop_error_m:g} m"
        )
    if min_duration_s is not None and metrics["duration_s"] < min_duration_s:
        reasons.append(
            f"too short: {metrics['duration_s']:.4g} s, at least {min_duration_s:g} s needed"
        )
    return QualityReport(not reasons, reasons, metrics, traj.source)


# --------------------------------------------------------------------------- synthesis


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_start_frame(
    rng: np.random.Generator | int, *, max_offset_m: float = 5.0, max_z_offset_m: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """A random gravity-aligned frame: yaw uniform in [-π, π), translation uniform in
    ±max_offset_m (x, y) and ±max_z_offset_m (z). Returns (R (3, 3), t (3,))."""
    rng = np.random.default_rng(rng)
    yaw = rng.uniform(-math.pi, math.pi)
    t = rng.uniform(-1.0, 1.0, 3) * np.array([max_offset_m, max_offset_m, max_z_offset_m])
    return _yaw_matrix(yaw), t


def synthesize(
    t_sim,
    pos,
    quat,
    *,
    rate_hz: float,
    noise_sigma: float = 0.0,
    drift_rate: float = 0.0,
    random_walk: float = 0.0,
    seed: int = 0,
    start_frame=None,
    t_start: float | None = None,
    source: str = "synthetic",
    return_frame: bool = False,
):
    """Turn a simulated head trajectory into a realistic recording.

    The simulation is resampled at ``rate_hz`` (30 Hz VIO-like, 120 Hz mocap-like) from
    ``t_start`` (default t_sim[0]) while inside the simulated span, then, in the simulation
    frame, gets

      * white Gaussian position noise, std ``noise_sigma`` [m] per axis;
      * linear drift ``drift_rate`` [m/s] along a random unit direction;
      * random-walk drift with increments N(0, random_walk² dt) per axis (``random_walk`` in
        m/√s);

    and is finally expressed in ``start_frame``: pos_rec = R pos + t, q_rec = q_R ⊗ q. The
    result states no ``sigma`` (``dataclasses.replace(rec, sigma=noise_sigma)`` where white noise
    is all it has, as ``cobrax make-recording`` does).

    Args:
        t_sim: (N,) simulation times [s], strictly increasing.
        pos: (N, 3) head positions [m].  quat: (N, 4) head orientation, w,x,y,z.
        rate_hz: recording rate [Hz].
        seed: all randomness (noise, drift direction, random walk, random frame) comes from
            ``np.random.default_rng(seed)``, so equal seeds give identical recordings.
        start_frame: ``None`` for a random yaw + translation (:func:`random_start_frame`),
            ``"identity"``, or an explicit ``(R (3, 3), t (3,))``.
        return_frame: also return the (R, t) used.

    Returns:
        :class:`Trajectory` (M,), or ``(Trajectory, (R, t))`` with ``return_frame=True``.
    """
    sim = Trajectory(t_sim, pos, quat, source).validate()
    if rate_hz <= 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    rng = np.random.default_rng(seed)
    t0 = sim.t[0] if t_start is None else float(t_start)
    n = int(math.floor((sim.t[-1] - t0) * rate_hz + 1e-9)) + 1
    if n < 2:
        raise ValueError(f"the simulated span gives {n} sample(s) at {rate_hz} Hz; need >= 2")
    t_rec = t0 + np.arange(n) / rate_hz
    rec = resample(sim, t_rec)
    noise = rng.normal(0.0, 1.0, (n, 3)) * noise_sigma
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    dt = np.diff(t_rec, prepend=t_rec[0])
    walk = np.cumsum(rng.normal(0.0, 1.0, (n, 3)) * np.sqrt(dt)[:, None], axis=0) * random_walk
    p = rec.pos + noise + drift_rate * (t_rec - t0)[:, None] * direction + walk
    if start_frame is None:
        R, t = random_start_frame(rng)
    elif isinstance(start_frame, str) and start_frame == "identity":
        R, t = np.eye(3), np.zeros(3)
    else:
        R, t = (np.asarray(a, dtype=np.float64) for a in start_frame)
    out = Trajectory(t_rec, p, rec.quat_wxyz, source).transformed(R, t)
    return (out, (R, t)) if return_frame else out

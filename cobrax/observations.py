"""Observations of a COBRA trial beyond the head trajectory: motion capture of several modules,
servo telemetry and a post-run terrain scan (docs/calibration.md §10). Read, validate, write and
synthesise, on the host in NumPy float64, like :mod:`cobrax.recording`.

File formats
------------
* **Link poses** (``.csv``, long format): a header row ``t,link,x,y,z,qw,qx,qy,qz`` and one row
  per tracked link per sample; ``link`` is a link body name ``link0`` … ``link{n-1}`` (link 0 is
  the head). Any subset of links, rows of different links in any order; per link the time
  stamps increase strictly. Optional header comments ``# units: mm,ms`` and ``# sigma_m: 0.001``
  (the position noise σ per coordinate, in the file's length unit).
* **Servo telemetry** (``.csv``, long format): ``t,joint,position,current``; ``joint`` is a
  joint name ``j0`` … ``j{n-2}`` (joint k between links k and k + 1), ``position`` the present
  position [rad], ``current`` the present current [A]. Optional header comments ``# units: ms,
  deg``, ``# current_unit: mA``, ``# sigma_rad: …`` and ``# sigma_A: …`` (noise σ of position and
  current, in the file's units; a quantisation step Δ gives σ = Δ/√12).
* **Terrain scan** (``.npz``, read with ``allow_pickle=False``): ``x`` (nx,) and ``y`` (ny,)
  strictly increasing node coordinates [m] and ``z`` (ny, nx) heights [m] (row iy at y[iy]);
  optional ``valid`` (ny, nx) bool (False: no return), ``sigma`` () [m], ``frame`` () string:
  ``world`` (the simulation's frame, absolute heights) or ``world_dz`` (the simulation's x, y,
  heights known up to one constant that the fit profiles out).

Every problem raises :class:`cobrax.recording.RecordingError` naming the file, the line (for a
scan: the array and its index) and the field.
"""

from __future__ import annotations

import csv
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cobrax.io import file_mode
from cobrax.recording import (
    _META,
    QUAT_TOL,
    RecordingError,
    _atomic_write_text,
    _check_length_scale,
    _check_time_scale,
    _fmt,
    _open_text,
    _parse_float,
    _parse_units,
    _slerp,
    meta_float,
    parse_units,
    quat_from_matrix,
    quat_mul,
    random_start_frame,
)

__all__ = [
    "LinkPoses",
    "ServoLog",
    "TerrainScan",
    "XH540_TORQUE_CONSTANT",
    "XH540_CURRENT_LSB",
    "XH540_POSITION_LSB",
    "link_names",
    "joint_names",
    "read_link_poses",
    "write_link_poses",
    "read_servo_log",
    "write_servo_log",
    "read_scan",
    "write_scan",
    "synthesize_link_poses",
    "synthesize_servo_log",
    "synthesize_scan",
    "read_observation",
    "KINDS",
]

#: Dynamixel XH540-W270 torque constant [N·m/A]: stall torque / stall current of the datasheet
#: (ROBOTIS e-Manual, XH540-W270-T/R: 10.6 N·m at 4.4 A, 12 V; 12.9 N·m at 5.5 A, 14.8 V gives
#: 2.35), the 12 V value to match the default ``robot.torque_limit`` = 10.6 N·m
XH540_TORQUE_CONSTANT = 10.6 / 4.4
#: present-current resolution of the X series' ``Present Current`` register [A]
XH540_CURRENT_LSB = 2.69e-3
#: present-position resolution: 4096 counts per revolution [rad]
XH540_POSITION_LSB = 2.0 * math.pi / 4096
#: current beyond which a file is taken to be in mA (the XH540's stall current is 4.4-5.5 A)
_MAX_PLAUSIBLE_CURRENT_A = 10.0
_MAX_PLAUSIBLE_ANGLE_RAD = 2.0 * math.pi
_MAX_PLAUSIBLE_SCAN_RANGE_M = 2.0
_CURRENT_UNITS = {"A": 1.0, "mA": 1e-3}
_FRAMES = ("world", "world_dz")
LINK_FIELDS = ("t", "link", "x", "y", "z", "qw", "qx", "qy", "qz")
SERVO_FIELDS = ("t", "joint", "position", "current")
#: observation kinds of a calibration (``head``: :mod:`cobrax.recording`'s head trajectory)
KINDS = ("head", "links", "servo", "scan")


def link_names(n_links: int) -> tuple[str, ...]:
    """The link body names ``link0`` … ``link{n-1}`` (:func:`cobrax.robot.to_mjcf`)."""
    return tuple(f"link{i}" for i in range(n_links))


def joint_names(n_links: int) -> tuple[str, ...]:
    """The joint names ``j0`` … ``j{n-2}`` (:func:`cobrax.robot.to_mjcf`)."""
    return tuple(f"j{k}" for k in range(n_links - 1))


# --------------------------------------------------------------------------- data classes


@dataclass(frozen=True, eq=False)
class LinkPoses:
    """Poses of several tracked links, long format, SI, host NumPy float64.

    Attributes:
        t: (N,) time stamps [s]; per link strictly increasing.
        link: (N,) int link index of each row (0 = head).
        pos: (N, 3) positions [m] in the recording's frame.  quat_wxyz: (N, 4) unit, w first.
        n_links: the robot's link count (link names ``link0`` …).
        sigma: position noise σ per coordinate [m] stated by the file, or None.
        source: file or label.
        lines: (N,) the rows' file lines (0 for arrays), for messages.
    """

    t: np.ndarray
    link: np.ndarray
    pos: np.ndarray
    quat_wxyz: np.ndarray
    n_links: int = 12
    sigma: float | None = None
    source: str = "<array>"
    lines: np.ndarray | None = None

    def __post_init__(self):
        n = np.asarray(self.t).shape[0]
        for nm, shp in (("link", (n,)), ("pos", (n, 3)), ("quat_wxyz", (n, 4))):
            if np.shape(getattr(self, nm)) != shp:
                raise ValueError(f"{self.source}: LinkPoses.{nm} must be {shp}")
        object.__setattr__(self, "t", np.asarray(self.t, np.float64))
        object.__setattr__(self, "link", np.asarray(self.link, np.int64))
        object.__setattr__(self, "pos", np.asarray(self.pos, np.float64))
        object.__setattr__(self, "quat_wxyz", np.asarray(self.quat_wxyz, np.float64))
        if self.lines is None:
            object.__setattr__(self, "lines", np.zeros(n, np.int64))

    def __len__(self) -> int:
        return self.t.shape[0]

    @property
    def tracked(self) -> tuple[int, ...]:
        """The tracked link indices, ascending."""
        return tuple(int(i) for i in np.unique(self.link))


@dataclass(frozen=True, eq=False)
class ServoLog:
    """Servo telemetry, long format, SI, host NumPy float64.

    Attributes:
        t: (N,) time stamps [s]; per joint strictly increasing.
        joint: (N,) int joint index (0 = the joint between links 0 and 1).
        q: (N,) present position [rad].  current: (N,) present current [A].
        n_links: the robot's link count (joint names ``j0`` …).
        sigma_q: position noise σ [rad], sigma_current: current noise σ [A], or None.
        source: file or label.  lines: (N,) file lines, for messages.
    """

    t: np.ndarray
    joint: np.ndarray
    q: np.ndarray
    current: np.ndarray
    n_links: int = 12
    sigma_q: float | None = None
    sigma_current: float | None = None
    source: str = "<array>"
    lines: np.ndarray | None = None

    def __post_init__(self):
        n = np.asarray(self.t).shape[0]
        for nm in ("joint", "q", "current"):
            if np.shape(getattr(self, nm)) != (n,):
                raise ValueError(f"{self.source}: ServoLog.{nm} must be ({n},)")
        object.__setattr__(self, "t", np.asarray(self.t, np.float64))
        object.__setattr__(self, "joint", np.asarray(self.joint, np.int64))
        object.__setattr__(self, "q", np.asarray(self.q, np.float64))
        object.__setattr__(self, "current", np.asarray(self.current, np.float64))
        if self.lines is None:
            object.__setattr__(self, "lines", np.zeros(n, np.int64))

    def __len__(self) -> int:
        return self.t.shape[0]


@dataclass(frozen=True, eq=False)
class TerrainScan:
    """A gridded height map of the terrain after the run.

    Attributes:
        x: (nx,) and y: (ny,) strictly increasing node coordinates [m].
        z: (ny, nx) heights [m].  valid: (ny, nx) bool, False where the scanner had no return.
        frame: ``world`` (absolute heights in the simulation frame) or ``world_dz`` (heights up
            to an unknown constant).  sigma: height noise σ [m], or None.  source: file or label.
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    valid: np.ndarray | None = None
    frame: str = "world"
    sigma: float | None = None
    source: str = "<array>"

    def __post_init__(self):
        x, y = np.asarray(self.x, np.float64), np.asarray(self.y, np.float64)
        z = np.asarray(self.z, np.float64)
        if x.ndim != 1 or y.ndim != 1 or z.shape != (y.size, x.size):
            raise ValueError(
                f"{self.source}: TerrainScan needs x (nx,), y (ny,), z (ny, nx); got {x.shape}, "
                f"{y.shape}, {z.shape}"
            )
        valid = np.ones(z.shape, bool) if self.valid is None else np.asarray(self.valid, bool)
        if valid.shape != z.shape:
            raise ValueError(f"{self.source}: TerrainScan.valid must be {z.shape}")
        for nm, v in (("x", x), ("y", y), ("z", z), ("valid", valid)):
            object.__setattr__(self, nm, v)


# --------------------------------------------------------------------------- CSV helpers


def _read_long_csv(path, source, fields, name_field):
    """A long-format CSV: ({meta key: (value, line)}, (N,) name tokens, (N, k) floats of the
    other fields, (N,) lines). ``# key: value`` comment lines before the header are metadata."""
    meta: dict[str, tuple[str, int]] = {}
    with _open_text(path, source, newline="") as f:
        reader = csv.reader(f)
        header = None
        for row in reader:
            if not row or not "".join(row).strip():
                continue
            if row[0].lstrip().startswith("#"):
                m = _META.match(",".join(row).strip())
                if m and header is None:
                    meta[m.group(1).lower()] = (m.group(2), reader.line_num)
                continue
            header = [h.strip() for h in row]
            hline = reader.line_num
            break
        if header is None:
            raise RecordingError(f"{source}: no header row (the file is empty)")
        if tuple(header) != tuple(fields):
            raise RecordingError(
                f"{source}, line {hline}: header {','.join(header)!r} is not the expected "
                f"{','.join(fields)!r} (columns in this order)"
            )
        ni = fields.index(name_field)
        names, rows, lines = [], [], []
        for row in reader:
            if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                continue
            where = f"line {reader.line_num}"
            if len(row) != len(fields):
                raise RecordingError(
                    f"{source}, {where}: wrong column count: {len(row)} values, the header "
                    f"(line {hline}) has {len(fields)} ({','.join(fields)})"
                )
            names.append(row[ni].strip())
            vals = []
            for i, (tok, col) in enumerate(zip(row, fields)):
                if i == ni:
                    continue
                v = _parse_float(tok, source, where, col)
                if not math.isfinite(v):
                    raise RecordingError(
                        f"{source}, {where}: value {v!r} in column {col!r} is NaN or infinite"
                    )
                vals.append(v)
            rows.append(vals)
            lines.append(reader.line_num)
    data = np.asarray(rows, np.float64).reshape(-1, len(fields) - 1)
    return meta, names, data, np.asarray(lines, np.int64)


def _meta_units(meta, units, source):
    """The ``units=`` argument, or the header's ``# units:``; both given and different is a
    unit mismatch."""
    if "units" not in meta:
        return units
    tok, line = meta["units"]
    try:
        file_u = _parse_units(tok)
    except ValueError as e:
        raise RecordingError(f"{source}, line {line}: header field 'units': {e}") from None
    if units is not None and _parse_units(units) != file_u:
        raise RecordingError(
            f"{source}, line {line}: header field 'units' says {tok!r} but units={units!r} was "
            f"passed: unit mismatch"
        )
    return tok


def _name_index(names, known, source, lines, field):
    lookup = {n: i for i, n in enumerate(known)}
    out = np.empty(len(names), np.int64)
    for k, nm in enumerate(names):
        if nm not in lookup:
            raise RecordingError(
                f"{source}, line {lines[k]}: unknown {field} name {nm!r} in column {field!r}; "
                f"expected one of {known[0]} … {known[-1]}"
            )
        out[k] = lookup[nm]
    return out


def _per_name_time(t, ids, source, lines, field, known, min_rows):
    """Per name: strictly increasing time, at least ``min_rows`` rows."""
    for i in np.unique(ids):
        rows = np.flatnonzero(ids == i)
        if rows.size < min_rows:
            raise RecordingError(
                f"{source}: {field} {known[i]!r} has {rows.size} row(s), at least {min_rows} needed"
            )
        dt = np.diff(t[rows])
        bad = np.flatnonzero(dt <= 0.0)
        if bad.size:
            a, b = rows[bad[0]], rows[bad[0] + 1]
            what = "duplicate" if dt[bad[0]] == 0 else "non-monotone"
            raise RecordingError(
                f"{source}, line {lines[b]}: {what} time stamp {t[b]!r} in column 't' for "
                f"{field} {known[i]!r} (line {lines[a]} has {t[a]!r}); per {field} the time "
                f"stamps must increase strictly"
            )


# --------------------------------------------------------------------------- link poses


def read_link_poses(
    path,
    *,
    n_links: int = 12,
    units=None,
    check_units: bool = True,
    min_rows: int = 2,
    quat_tol: float = QUAT_TOL,
) -> LinkPoses:
    """Read a link-pose CSV (module docstring). ``units``: the file's units if its header has
    no ``# units:`` line (both, and different: an error).

    Raises:
        RecordingError: naming the file, line and field: wrong header or column count,
            unparsable, missing or non-finite values, unknown link name, per-link time not
            strictly increasing, too few rows of a link, non-unit quaternion, a unit mismatch
            or a scale that looks like another unit.
    """
    source = str(path)
    meta, names, data, lines = _read_long_csv(path, source, LINK_FIELDS, "link")
    units = _meta_units(meta, units, source)
    lscale, tscale, _ = parse_units(units)
    sigma = meta_float(meta, "sigma_m", source)
    if data.shape[0] == 0:
        raise RecordingError(f"{source}: no data rows")
    known = link_names(n_links)
    ids = _name_index(names, known, source, lines, "link")
    t = data[:, 0]
    _per_name_time(t, ids, source, lines, "link", known, min_rows)
    quat = data[:, 4:8]
    norm = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > quat_tol)
    if bad.size:
        raise RecordingError(
            f"{source}, line {lines[bad[0]]}: non-unit quaternion in columns qw,qx,qy,qz (norm "
            f"{norm[bad[0]]:.6g}, tolerance {quat_tol:g})"
        )
    t, pos = t * tscale, data[:, 1:4] * lscale
    if check_units:
        u = _parse_units(units)
        for i in np.unique(ids):
            rows = np.flatnonzero(ids == i)
            src = f"{source} (link {known[i]})"
            _check_time_scale(t[rows], src, u)
            _check_length_scale(t[rows], pos[rows], src, u, lines[rows], "row at line")
    return LinkPoses(
        t, ids, pos, quat / norm[:, None], n_links,
        None if sigma is None else sigma * lscale, source, lines,
    )  # fmt: skip


def write_link_poses(path, rec: LinkPoses) -> None:
    """Write ``rec`` as a link-pose CSV (SI, full precision, ``# sigma_m`` when known); atomic
    (temporary file, then ``os.replace``)."""
    _check_arrays(rec.source, t=rec.t, pos=rec.pos, quat=rec.quat_wxyz)
    known = link_names(rec.n_links)
    head = "# cobrax link poses\n"
    if rec.sigma is not None:
        head += f"# sigma_m: {_fmt(rec.sigma)}\n"
    head += ",".join(LINK_FIELDS) + "\n"
    body = "".join(
        ",".join([_fmt(t), known[i], *(_fmt(v) for v in p), *(_fmt(v) for v in q)]) + "\n"
        for t, i, p, q in zip(rec.t, rec.link, rec.pos, rec.quat_wxyz)
    )
    _atomic_write_text(path, head + body)


def _check_arrays(source, **arrays):
    for nm, a in arrays.items():
        if not np.isfinite(a).all():
            raise RecordingError(f"{source}: {nm} holds NaN or infinite values; nothing written")


# --------------------------------------------------------------------------- servo telemetry


def read_servo_log(
    path,
    *,
    n_links: int = 12,
    units=None,
    current_unit: str | None = None,
    check_units: bool = True,
    min_rows: int = 2,
) -> ServoLog:
    """Read a servo-telemetry CSV (module docstring). ``units``: time and angle units (e.g.
    ``"ms,deg"``), ``current_unit``: ``A`` or ``mA``, each when the header does not say.

    Raises:
        RecordingError: naming the file, line and field, as :func:`read_link_poses` (unknown
            joint name; currents beyond 10 A look like mA, angles beyond 2π like degrees).
    """
    source = str(path)
    meta, names, data, lines = _read_long_csv(path, source, SERVO_FIELDS, "joint")
    units = _meta_units(meta, units, source)
    cu = current_unit
    if "current_unit" in meta:
        tok, line = meta["current_unit"]
        if tok not in _CURRENT_UNITS:
            raise RecordingError(
                f"{source}, line {line}: header field 'current_unit' {tok!r} is not one of "
                f"{list(_CURRENT_UNITS)}"
            )
        if cu is not None and cu != tok:
            raise RecordingError(
                f"{source}, line {line}: header field 'current_unit' says {tok!r} but "
                f"current_unit={cu!r} was passed: unit mismatch"
            )
        cu = tok
    cu = cu or "A"
    if cu not in _CURRENT_UNITS:
        raise ValueError(f"current_unit must be one of {list(_CURRENT_UNITS)}, got {cu!r}")
    _, tscale, ascale = parse_units(units)
    iscale = _CURRENT_UNITS[cu]
    sq = meta_float(meta, "sigma_rad", source)
    si = meta_float(meta, "sigma_a", source)
    if data.shape[0] == 0:
        raise RecordingError(f"{source}: no data rows")
    known = joint_names(n_links)
    ids = _name_index(names, known, source, lines, "joint")
    _per_name_time(data[:, 0], ids, source, lines, "joint", known, min_rows)
    t, q, cur = data[:, 0] * tscale, data[:, 1] * ascale, data[:, 2] * iscale
    if check_units:
        u = _parse_units(units)
        for i in np.unique(ids):
            _check_time_scale(t[ids == i], f"{source} (joint {known[i]})", u)
        k = int(np.argmax(np.abs(q)))
        if abs(q[k]) > _MAX_PLAUSIBLE_ANGLE_RAD:
            raise RecordingError(
                f"{source}, line {lines[k]}: position {q[k]:.6g} rad in column 'position' "
                f"exceeds 2π: looks like degrees (or raw counts); pass "
                f"units={u.suggest(angle='deg')!r} or add '# units: deg' (or check_units=False)"
            )
        k = int(np.argmax(np.abs(cur)))
        if abs(cur[k]) > _MAX_PLAUSIBLE_CURRENT_A:
            raise RecordingError(
                f"{source}, line {lines[k]}: current {cur[k]:.6g} A in column 'current' exceeds "
                f"{_MAX_PLAUSIBLE_CURRENT_A:g} A (the XH540 stalls at 4.4-5.5 A): looks like "
                "milliamperes; pass current_unit='mA' or add '# current_unit: mA' (or "
                "check_units=False)"
            )
    return ServoLog(
        t, ids, q, cur, n_links,
        None if sq is None else sq * ascale, None if si is None else si * iscale, source, lines,
    )  # fmt: skip


def write_servo_log(path, rec: ServoLog) -> None:
    """Write ``rec`` as a servo-telemetry CSV (SI: s, rad, A; ``# sigma_rad`` / ``# sigma_A``
    when known); atomic."""
    _check_arrays(rec.source, t=rec.t, q=rec.q, current=rec.current)
    known = joint_names(rec.n_links)
    head = "# cobrax servo telemetry\n"
    if rec.sigma_q is not None:
        head += f"# sigma_rad: {_fmt(rec.sigma_q)}\n"
    if rec.sigma_current is not None:
        head += f"# sigma_A: {_fmt(rec.sigma_current)}\n"
    head += ",".join(SERVO_FIELDS) + "\n"
    body = "".join(
        f"{_fmt(t)},{known[j]},{_fmt(q)},{_fmt(c)}\n"
        for t, j, q, c in zip(rec.t, rec.joint, rec.q, rec.current)
    )
    _atomic_write_text(path, head + body)


# --------------------------------------------------------------------------- terrain scan


def read_scan(path, *, check_units: bool = True) -> TerrainScan:
    """Read a terrain-scan ``.npz`` (module docstring; ``allow_pickle=False``).

    Raises:
        RecordingError: naming the file, the array and the index: unreadable file, a missing or
            unknown array, wrong shapes, NaN/inf at a valid node, x or y not strictly
            increasing, unknown frame, σ not > 0, heights or coordinates on a scale that looks
            like millimetres.
    """
    source = str(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError) as e:
        raise RecordingError(f"{source}: cannot read the scan as an .npz archive: {e}") from None
    allowed = ("x", "y", "z", "valid", "sigma", "frame")
    for k in arrays:
        if k not in allowed:
            raise RecordingError(f"{source}: unknown array {k!r}; a scan holds {allowed}")
    for k in ("x", "y", "z"):
        if k not in arrays:
            raise RecordingError(f"{source}: array {k!r} is missing (a scan needs x, y, z)")
    x, y, z = arrays["x"], arrays["y"], arrays["z"]
    for nm, a, nd in (("x", x, 1), ("y", y, 1), ("z", z, 2)):
        if a.ndim != nd or not np.issubdtype(a.dtype, np.number):
            raise RecordingError(
                f"{source}: array {nm!r} must be a {nd}-d numeric array, got shape {a.shape} "
                f"dtype {a.dtype}"
            )
    if z.shape != (y.size, x.size):
        raise RecordingError(
            f"{source}: array 'z' has shape {z.shape}; with x ({x.size},) and y ({y.size},) it "
            f"must be (ny, nx) = ({y.size}, {x.size})"
        )
    for nm, a in (("x", x), ("y", y)):
        if a.size < 2:
            raise RecordingError(f"{source}: array {nm!r} needs at least 2 nodes, has {a.size}")
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise RecordingError(f"{source}: array {nm!r}[{bad[0]}] is {a[bad[0]]!r} (NaN/inf)")
        d = np.flatnonzero(np.diff(a) <= 0)
        if d.size:
            i = int(d[0]) + 1
            raise RecordingError(
                f"{source}: array {nm!r}[{i}] = {a[i]!r} is not above {nm}[{i - 1}] = "
                f"{a[i - 1]!r}: coordinates must increase strictly"
            )
    valid = np.ones(z.shape, bool)
    if "valid" in arrays:
        valid = arrays["valid"]
        if valid.shape != z.shape or valid.dtype != bool:
            raise RecordingError(
                f"{source}: array 'valid' must be bool of shape {z.shape}, got {valid.dtype} "
                f"{valid.shape}"
            )
    bad = np.argwhere(valid & ~np.isfinite(z))
    if bad.size:
        iy, ix = (int(v) for v in bad[0])
        raise RecordingError(
            f"{source}: array 'z'[{iy}, {ix}] (row {iy}, column {ix}) is {z[iy, ix]!r}: NaN or "
            f"infinite at a valid node (mark missing returns in 'valid')"
        )
    if not valid.any():
        raise RecordingError(f"{source}: array 'valid' marks no node as valid")
    frame = "world"
    if "frame" in arrays:
        frame = str(arrays["frame"].reshape(()).item()) if arrays["frame"].size == 1 else None
        if frame not in _FRAMES:
            raise RecordingError(
                f"{source}: array 'frame' is {arrays['frame']!r}, expected one of {_FRAMES}"
            )
    sigma = None
    if "sigma" in arrays:
        s = arrays["sigma"]
        sigma = float(s.reshape(())) if s.size == 1 and np.issubdtype(s.dtype, np.number) else -1
        if not (sigma > 0 and math.isfinite(sigma)):
            raise RecordingError(f"{source}: array 'sigma' must be one number > 0, got {s!r}")
    if check_units:
        zr = float(np.ptp(z[valid]))
        ext = float(max(np.ptp(x), np.ptp(y)))
        if zr > _MAX_PLAUSIBLE_SCAN_RANGE_M or ext > 100.0:
            raise RecordingError(
                f"{source}: array {'z' if zr > _MAX_PLAUSIBLE_SCAN_RANGE_M else 'x/y'} spans "
                f"{max(zr, ext):.6g}, implausible in metres for a trench scan: looks like "
                "millimetres; convert to metres (or check_units=False)"
            )
    return TerrainScan(x, y, z, valid, frame, sigma, source)


def write_scan(path, scan: TerrainScan) -> None:
    """Write ``scan`` as an ``.npz`` (no pickled objects); atomic (temporary file in the same
    folder, then ``os.replace``)."""
    z = np.where(scan.valid, scan.z, np.nan)
    if not np.isfinite(z[scan.valid]).all():
        raise RecordingError(f"{scan.source}: z holds NaN at valid nodes; nothing written")
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise RecordingError(f"{path}: cannot write a scan: folder {parent} does not exist")
    arrays = dict(x=scan.x, y=scan.y, z=z, valid=scan.valid, frame=np.array(scan.frame))
    if scan.sigma is not None:
        arrays["sigma"] = np.array(float(scan.sigma))
    fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{path.name}.", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def scan_on_grid(scan: TerrainScan, xs, ys):
    """Bilinear interpolation of the scan at grid nodes (xs (nx,), ys (ny,)): ((ny, nx) heights,
    (ny, nx) covered), a node covered where it lies inside the scan and all four scan nodes
    around it are valid."""
    xs, ys = np.asarray(xs, np.float64), np.asarray(ys, np.float64)
    X, Y = np.meshgrid(xs, ys)
    inside = (X >= scan.x[0]) & (X <= scan.x[-1]) & (Y >= scan.y[0]) & (Y <= scan.y[-1])
    i = np.clip(np.searchsorted(scan.x, X, side="right") - 1, 0, scan.x.size - 2)
    j = np.clip(np.searchsorted(scan.y, Y, side="right") - 1, 0, scan.y.size - 2)
    a = np.clip((X - scan.x[i]) / (scan.x[i + 1] - scan.x[i]), 0.0, 1.0)
    b = np.clip((Y - scan.y[j]) / (scan.y[j + 1] - scan.y[j]), 0.0, 1.0)
    z, v = np.where(scan.valid, scan.z, 0.0), scan.valid
    zi = (
        (1 - a) * (1 - b) * z[j, i] + a * (1 - b) * z[j, i + 1]
        + (1 - a) * b * z[j + 1, i] + a * b * z[j + 1, i + 1]
    )  # fmt: skip
    ok = inside & v[j, i] & v[j, i + 1] & v[j + 1, i] & v[j + 1, i + 1]
    return np.where(ok, zi, np.nan), ok


# --------------------------------------------------------------------------- synthesis


def _times(t_sim, rate_hz, t_start):
    t0 = t_sim[0] if t_start is None else float(t_start)
    n = int(math.floor((t_sim[-1] - t0) * rate_hz + 1e-9)) + 1
    if rate_hz <= 0 or n < 2:
        raise ValueError(f"rate {rate_hz} Hz gives {n} sample(s) in the simulated span")
    return t0 + np.arange(n) / rate_hz


def _interp(t_sim, v, t_new):
    i = np.clip(np.searchsorted(t_sim, t_new, side="right") - 1, 0, t_sim.size - 2)
    a = np.clip((t_new - t_sim[i]) / (t_sim[i + 1] - t_sim[i]), 0.0, 1.0)
    a = a.reshape(a.shape + (1,) * (v.ndim - 1))
    return v[i] + a * (v[i + 1] - v[i]), i, a


def synthesize_link_poses(
    t_sim, xpos, xquat, links, *, rate_hz: float, noise_sigma: float = 0.0, seed: int = 0,
    start_frame=None, t_start: float | None = None, source: str = "synthetic",
    return_frame: bool = False,
):  # fmt: skip
    """Motion capture of the links ``links`` from a simulated log: every link sampled at
    ``rate_hz``, white position noise σ = ``noise_sigma`` [m] per coordinate, all expressed in one
    start frame (``None``: random yaw + translation, ``"identity"`` or ``(R, t)``).

    Args:
        t_sim: (N,) log times.  xpos: (N, nlink, 3), xquat: (N, nlink, 4) link poses (w first).
        links: tracked link indices.

    Returns:
        :class:`LinkPoses` (rows time-major), or with ``return_frame`` also (R, t).
    """
    t_sim = np.asarray(t_sim, np.float64)
    xpos, xquat = np.asarray(xpos, np.float64), np.asarray(xquat, np.float64)
    rng = np.random.default_rng(seed)
    t_rec = _times(t_sim, rate_hz, t_start)
    links = [int(k) for k in links]
    p, _, _ = _interp(t_sim, xpos[:, links], t_rec)  # (M, L, 3)
    i = np.clip(np.searchsorted(t_sim, t_rec, side="right") - 1, 0, t_sim.size - 2)
    a = np.clip((t_rec - t_sim[i]) / (t_sim[i + 1] - t_sim[i]), 0.0, 1.0)
    q = np.stack([_slerp(xquat[i, k], xquat[i + 1, k], a) for k in links], 1)
    p = p + rng.normal(0.0, 1.0, p.shape) * noise_sigma
    if start_frame is None:
        R, tr = random_start_frame(rng)
    elif isinstance(start_frame, str) and start_frame == "identity":
        R, tr = np.eye(3), np.zeros(3)
    else:
        R, tr = (np.asarray(v, np.float64) for v in start_frame)
    p = p @ R.T + tr
    q = quat_mul(np.broadcast_to(quat_from_matrix(R), q.shape), q)
    M, L = p.shape[:2]
    rec = LinkPoses(
        np.repeat(t_rec, L), np.tile(links, M), p.reshape(-1, 3), q.reshape(-1, 4),
        xpos.shape[1], float(noise_sigma) if noise_sigma > 0 else None, source,
    )  # fmt: skip
    return (rec, (R, tr)) if return_frame else rec


def synthesize_servo_log(
    t_sim, q, torque, *, rate_hz: float, torque_constant: float = XH540_TORQUE_CONSTANT,
    current_lsb: float = XH540_CURRENT_LSB, position_lsb: float = XH540_POSITION_LSB,
    joints=None, seed: int = 0, t_start: float | None = None, source: str = "synthetic",
):  # fmt: skip
    """Servo telemetry from a simulated log: joint angle and actuator torque sampled at
    ``rate_hz``, current = torque / ``torque_constant``, both rounded to the register
    resolution (``position_lsb`` [rad], ``current_lsb`` [A]; 0: not rounded) after a uniform
    random offset of ±Δ/2 per sample (dither: the errors are independent between samples, the
    sum of two uniform errors, σ = Δ/√6, written as the file's σ).

    Args:
        t_sim: (N,) log times.  q, torque: (N, nj) joint angles and actuator forces.
        joints: logged joint indices (default all).
    """
    t_sim = np.asarray(t_sim, np.float64)
    q, torque = np.asarray(q, np.float64), np.asarray(torque, np.float64)
    joints = list(range(q.shape[1])) if joints is None else [int(j) for j in joints]
    rng = np.random.default_rng(seed)
    t_rec = _times(t_sim, rate_hz, t_start)
    qs, _, _ = _interp(t_sim, q[:, joints], t_rec)
    cs, _, _ = _interp(t_sim, torque[:, joints] / torque_constant, t_rec)

    def rnd(v, lsb):
        if lsb <= 0:
            return v
        return np.round(v / lsb + rng.uniform(-0.5, 0.5, v.shape)) * lsb

    qs, cs = rnd(qs, position_lsb), rnd(cs, current_lsb)
    M, J = qs.shape
    sq = position_lsb / math.sqrt(6.0) if position_lsb > 0 else None
    si = current_lsb / math.sqrt(6.0) if current_lsb > 0 else None
    return ServoLog(
        np.repeat(t_rec, J), np.tile(joints, M), qs.ravel(), cs.ravel(), q.shape[1] + 1, sq, si,
        source,
    )  # fmt: skip


def synthesize_scan(
    x, y, level, *, noise_sigma: float = 0.0, seed: int = 0, frame: str = "world",
    dz: float = 0.0, source: str = "synthetic",
) -> TerrainScan:  # fmt: skip
    """A scan of a final SCM height field ``level`` (ny, nx) on its nodes x (nx,), y (ny,), with
    white height noise σ = ``noise_sigma`` [m] and, for ``frame="world_dz"``, a datum shift
    ``dz`` [m]."""
    if frame not in _FRAMES:
        raise ValueError(f"frame must be one of {_FRAMES}, got {frame!r}")
    rng = np.random.default_rng(seed)
    z = np.asarray(level, np.float64) + rng.normal(0.0, 1.0, np.shape(level)) * noise_sigma
    if frame == "world_dz":
        z = z + dz
    return TerrainScan(x, y, z, None, frame, float(noise_sigma) if noise_sigma > 0 else None,
                       source)  # fmt: skip


def read_observation(kind: str, path, *, n_links: int = 12):
    """Read a file of observation ``kind`` (:data:`KINDS`; ``head``: by extension, as
    :func:`cobrax.recording.read_trajectory`)."""
    if kind == "head":
        from cobrax.recording import read_trajectory

        return read_trajectory(path)
    if not os.path.isfile(path):
        raise RecordingError(f"{path}: {kind} file not found")
    if kind == "links":
        return read_link_poses(path, n_links=n_links)
    if kind == "servo":
        return read_servo_log(path, n_links=n_links)
    if kind == "scan":
        return read_scan(path)
    raise ValueError(f"unknown observation kind {kind!r}; expected one of {KINDS}")

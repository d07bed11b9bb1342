"""Sidewinding gaits (docs/model.md §2) and time-indexed joint-command tables.

Joint k = 0..n_joints-1 along the body::

    q_k(t) = e(t) · s_k · A_k · sin(2π f (t − t_settle) + k·Δφ + φ0) + o_k

with ``A_k = A_pitch`` on pitch joints and ``A_yaw`` on yaw joints, per-joint signs ``s_k`` and
offsets ``o_k``, and an envelope ``e(t)`` that is 0 during the settling period and rises with a
smooth (C1) ramp of duration ``t_ramp`` to 1. All fields are arrays, so a gait is a pytree that can
be vmapped over (a batch of gaits) and differentiated (gait optimisation).
"""

from __future__ import annotations

import csv
import os
import tempfile
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cobrax.mathx import smoothstep


class GaitParams(NamedTuple):
    """amp_pitch, amp_yaw: () rad; freq: () Hz; phase_step, phase0: () rad;
    signs, offsets: (n_joints,); is_pitch: (n_joints,) 0/1 mask; t_settle, t_ramp: () s."""

    amp_pitch: jnp.ndarray
    amp_yaw: jnp.ndarray
    freq: jnp.ndarray
    phase_step: jnp.ndarray
    phase0: jnp.ndarray
    signs: jnp.ndarray
    offsets: jnp.ndarray
    is_pitch: jnp.ndarray
    t_settle: jnp.ndarray
    t_ramp: jnp.ndarray


# name: (A_pitch deg, A_yaw deg, default frequency Hz) — docs/model.md §2 table
PRESETS = {"gait1": (40.0, 20.0, 0.4), "gait2": (60.0, 30.0, 0.3)}


def make_gait(
    is_pitch,
    *,
    amp_pitch_deg,
    amp_yaw_deg,
    freq,
    phase_step_deg=30.0,
    phase0_deg=0.0,
    signs=None,
    offsets_deg=None,
    t_settle=2.0,
    t_ramp=1.0,
    dtype=jnp.float32,
) -> GaitParams:
    is_pitch = np.asarray(is_pitch, dtype=bool)
    nj = is_pitch.size
    signs = np.ones(nj) if signs is None else np.asarray(signs, float)
    offsets = np.zeros(nj) if offsets_deg is None else np.deg2rad(np.asarray(offsets_deg, float))
    if signs.shape != (nj,):
        raise ValueError(f"gait.signs: expected {nj} values, got {signs.size}")
    if offsets.shape != (nj,):
        raise ValueError(f"gait.offsets_deg: expected {nj} values, got {offsets.size}")
    a = lambda x: jnp.asarray(x, dtype)
    return GaitParams(
        amp_pitch=a(np.deg2rad(amp_pitch_deg)),
        amp_yaw=a(np.deg2rad(amp_yaw_deg)),
        freq=a(freq),
        phase_step=a(np.deg2rad(phase_step_deg)),
        phase0=a(np.deg2rad(phase0_deg)),
        signs=a(signs),
        offsets=a(offsets),
        is_pitch=a(is_pitch.astype(float)),
        t_settle=a(t_settle),
        t_ramp=a(t_ramp),
    )


def envelope(g: GaitParams, t):
    """0 before t_settle, smooth ramp to 1 over t_ramp (a step if t_ramp = 0)."""
    width = jnp.maximum(g.t_ramp, 1e-9)
    return smoothstep(t - g.t_settle, width)


def joint_targets(g: GaitParams, t):
    """(n_joints,) commanded joint angles at time ``t`` (rad)."""
    k = jnp.arange(g.signs.shape[0], dtype=g.freq.dtype)
    amp = g.is_pitch * g.amp_pitch + (1.0 - g.is_pitch) * g.amp_yaw
    phase = 2.0 * jnp.pi * g.freq * (t - g.t_settle) + k * g.phase_step + g.phase0
    return envelope(g, t) * g.signs * amp * jnp.sin(phase) + g.offsets


class CommandTable(NamedTuple):
    """Time-indexed joint commands: t (T,) strictly increasing, q (T, n_joints); linear
    interpolation between rows, held constant outside."""

    t: jnp.ndarray
    q: jnp.ndarray


def table_targets(tab: CommandTable, t):
    return jnp.stack([jnp.interp(t, tab.t, tab.q[:, j]) for j in range(tab.q.shape[1])])


def sample_gait(g: GaitParams, duration: float, rate: float) -> CommandTable:
    n = int(round(duration * rate)) + 1
    t = jnp.arange(n, dtype=g.freq.dtype) / rate
    return CommandTable(t=t, q=jax.vmap(lambda ti: joint_targets(g, ti))(t))


def write_command_csv(path: str, tab: CommandTable) -> None:
    """CSV with header ``t,j0,...,j{n-1}`` (s, rad), written atomically."""
    t = np.asarray(tab.t)
    q = np.asarray(tab.q)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".csv")
    try:
        with os.fdopen(fd, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t"] + [f"j{j}" for j in range(q.shape[1])])
            for i in range(t.size):
                w.writerow([f"{t[i]:.9g}"] + [f"{x:.9g}" for x in q[i]])
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def read_command_csv(path: str, n_joints: int, dtype=jnp.float32) -> CommandTable:
    """Read a command CSV (header ``t,j0..``); errors name the file, row and problem."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise ValueError(f"gait.csv: cannot read {path!r}: {e.strerror}") from None
    if not rows:
        raise ValueError(f"{path}: empty command file")
    header = [h.strip() for h in rows[0]]
    expected = ["t"] + [f"j{j}" for j in range(n_joints)]
    if header != expected:
        raise ValueError(f"{path}: header must be {','.join(expected)}; got {','.join(header)}")
    data = []
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != n_joints + 1:
            raise ValueError(f"{path}:{i}: expected {n_joints + 1} columns, got {len(r)}")
        try:
            vals = [float(x) for x in r]
        except ValueError:
            raise ValueError(f"{path}:{i}: non-numeric value in {r}") from None
        if not np.all(np.isfinite(vals)):
            raise ValueError(f"{path}:{i}: NaN or Inf value")
        data.append(vals)
    if len(data) < 2:
        raise ValueError(f"{path}: need at least 2 command rows, got {len(data)}")
    arr = np.asarray(data)
    dt = np.diff(arr[:, 0])
    if np.any(dt <= 0):
        i = int(np.flatnonzero(dt <= 0)[0]) + 3
        raise ValueError(f"{path}:{i}: time is not strictly increasing")
    return CommandTable(t=jnp.asarray(arr[:, 0], dtype), q=jnp.asarray(arr[:, 1:], dtype))

"""What a run keeps on disk beside its checkpoints: the run configuration it must match on resume,
the orbax manager, the screening and the pruning of the starts."""

from __future__ import annotations

import hashlib
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from cobrax import io
from cobrax.calibrate.lm import TrainState
from cobrax.calibrate.programs import SECANT_STEP
from cobrax.calibrate.targets import Target
from cobrax.config import to_dict
from cobrax.reparam import describe

#: settings a run config written before ``stop``/``basin_ratio``/``jacobian`` existed implied
#: (resume)
_SETTINGS_BEFORE_STOP_RULE = dict(
    stop="all", basin_ratio=2.0, jacobian="tangent", secant_step=SECANT_STEP,
    prune_to=None, prune_after=None,
)  # fmt: skip


def _rec_digest(t: Target) -> str:
    """A digest of the target's fitted data (every array it holds: samples, times, weights)."""
    h = hashlib.sha256(b"" if t.kind == "head" else t.kind.encode())
    for nm in ("rec_xyz", "index", "frac", "link", "joint", "q", "torque", "nodes", "z"):
        if hasattr(t, nm):
            h.update(np.ascontiguousarray(getattr(t, nm)).tobytes())
    return h.hexdigest()[:16]


def take_rows(rows, new, old):
    """Per start (leading axis): ``new``'s entries where ``rows``, ``old``'s elsewhere."""
    rows = jnp.asarray(rows)
    return jax.tree.map(
        lambda a, b: jnp.where(rows.reshape(rows.shape + (1,) * (a.ndim - 1)), a, b), new, old
    )


def make_run_config(targets, pset, settings) -> dict:
    return dict(
        params=describe(pset),
        settings=settings,
        targets=[
            dict(
                source=t.source,
                weight=t.weight,
                time_offset=t.time_offset,
                samples=int(t.nodes.size if t.kind == "scan" else t.index.size),
                t_window=None if t.kind == "scan" else [float(t.t[0]), float(t.t[-1])],
                data_sha256=_rec_digest(t),
                config=to_dict(t.simulation.cfg),
            )
            | (
                {}
                if t.kind == "head" and t.sigma is None
                else dict(
                    kind=t.kind, sigma=list(t.sigma) if isinstance(t.sigma, tuple) else t.sigma
                )
            )
            for t in targets
        ],
    )


def _ckpt_dir(out_dir):
    return os.path.join(os.path.abspath(out_dir), "checkpoints")


def search_log_path(out_dir):
    """Where the global search saves its generations (:mod:`cobrax.calibrate.search`)."""
    return os.path.join(_ckpt_dir(out_dir), "search.npz")


def bootstrap_paths(out_dir):
    """Where the bootstrap saves its replicate data, its replicates' search and their LM state
    (:mod:`cobrax.calibrate.bootstrap`); None for each without ``out_dir``."""
    if out_dir is None:
        return None, None, None
    d = _ckpt_dir(out_dir)
    return tuple(os.path.join(d, f"bootstrap_{n}.npz") for n in ("data", "search", "fit"))


def run_config_path(out_dir):
    return os.path.join(_ckpt_dir(out_dir), "run_config.json")


def check_resume(out_dir, resume: bool, run_cfg: dict) -> bool:
    """Whether ``out_dir`` holds checkpoints to resume from (True) or none (False); a ValueError
    when it holds some and ``resume`` is off, or their run configuration is not ``run_cfg``."""
    have = os.path.isdir(_ckpt_dir(out_dir)) and latest_step(out_dir) is not None
    if have and not resume:
        raise ValueError(
            f"{out_dir}: holds checkpoints of an earlier run; pass resume=True (--resume) to "
            f"continue it or choose another directory"
        )
    if not have:
        return False
    cfg_path = run_config_path(out_dir)
    with open(cfg_path) as f:
        old = json.load(f)
    # a run checkpointed before the stop rule existed ran under today's defaults
    for k, v in _SETTINGS_BEFORE_STOP_RULE.items():
        old.get("settings", {}).setdefault(k, v)
    if old != json.loads(json.dumps(run_cfg, default=io._json_default)):
        raise ValueError(
            f"{out_dir}: cannot resume: the run configuration (parameters, settings, "
            f"targets) differs from the checkpointed one in {cfg_path}"
        )
    return True


def checkpoint_manager(out_dir):
    import orbax.checkpoint as ocp

    opts = ocp.CheckpointManagerOptions(max_to_keep=2, create=True)
    return ocp.CheckpointManager(_ckpt_dir(out_dir), options=opts)


def to_host(tree):
    return jax.tree.map(np.asarray, tree)


def take_starts(state: TrainState, sel) -> TrainState:
    """``state`` restricted to the starts ``sel`` (the per-start rows; history's columns)."""
    sel = np.asarray(sel)
    return TrainState(
        state.u[sel], jax.tree.map(lambda a: a[sel], state.opt_state), state.step,
        state.history[:, sel],
    )  # fmt: skip


def latest_step(out_dir) -> int | None:
    """The last finished checkpoint's step in ``out_dir`` (orbax names them by step)."""
    steps = [int(e) for e in os.listdir(_ckpt_dir(out_dir)) if e.isdigit()]
    return max(steps, default=None)


def _ranked(losses) -> np.ndarray:
    """Indices of ``losses`` from lowest to highest (stable; NaN and inf last)."""
    return np.argsort(np.where(np.isfinite(losses), losses, np.inf), kind="stable")


def _or_none(values) -> list:
    """``values`` as JSON floats, None where not finite."""
    return [float(v) if np.isfinite(v) else None for v in values]


def _pruning_path(out_dir) -> str:
    return os.path.join(_ckpt_dir(out_dir), "pruning.json")


def choose_pruning(state: TrainState, n: int, out_dir) -> dict:
    """The ``n`` starts of lowest accepted loss (``LMState.L``; NaN/inf worst; stable; kept in
    their order, so start 0 stays first when kept), with every start's accepted loss and loss
    history so far. Saved to ``DIR/checkpoints/pruning.json`` before the checkpoint of that
    iteration, so a resumed run restores the pruned shapes."""
    L = np.asarray(state.opt_state.L, np.float64)
    k = int(state.step)
    hist = np.asarray(state.history, np.float64)[:k]
    out = dict(
        after=k,
        kept=sorted(int(i) for i in _ranked(L)[:n]),
        accepted_losses=_or_none(L),
        history=[_or_none(row) for row in hist],
    )
    if out_dir is not None:
        io.write_json(_pruning_path(out_dir), out)
    return out


def restored_pruning(out_dir, prune_to, step) -> dict | None:
    """The saved pruning if the checkpoint at ``step`` was written after it, else None."""
    path = _pruning_path(out_dir)
    if prune_to is None or step is None or not os.path.isfile(path):
        return None
    with open(path) as f:
        pruning = json.load(f)
    return pruning if step >= pruning["after"] else None


def dropped_history(pruning: dict, steps: int) -> np.ndarray:
    """(steps, dropped) losses of the starts the pruning dropped: theirs up to it, NaN after."""
    rows = [[np.nan if v is None else v for v in row] for row in pruning["history"]]
    h = np.asarray(rows, np.float64).reshape(pruning["after"], -1)
    drop = np.setdiff1d(np.arange(h.shape[1]), pruning["kept"])
    out = np.full((steps, drop.size), np.nan)
    out[: h.shape[0]] = h[:, drop]
    return out


def screen_starts(loss_only, u0, data, dtype, keep: int, out_dir, restored) -> dict:
    """Loss at every initial guess and the ``keep`` lowest (stable order, NaN last). Saved to
    (and on resume read from) ``DIR/checkpoints/screening.json``, so a resumed run optimises the
    same starts even where the device's float sums are not bit-reproducible."""
    path = os.path.join(_ckpt_dir(out_dir), "screening.json") if out_dir is not None else None
    if restored and path is not None and os.path.isfile(path):
        with open(path) as f:
            return json.load(f)
    losses = np.asarray(loss_only(jnp.asarray(u0, dtype), data), np.float64)
    out = dict(
        candidates=int(len(losses)),
        kept=[int(i) for i in _ranked(losses)[:keep]],
        candidate_losses=_or_none(losses),
    )
    if path is not None:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        io.write_json(path, out)
    return out

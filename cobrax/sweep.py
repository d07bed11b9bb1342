"""Parameter sweeps: many worlds per compiled program, chunked to device memory, sharded over
every device.

A sweep varies traced leaves of :class:`cobrax.rollout.SimParams`, named by dotted path
(``gait.amp_yaw``, ``gait.freq``, ``ground.mu_s``, ``ground.k``, SCM ``ground.soil.K_phi`` ...) or
by a friendly alias in user units (:data:`ALIASES`: ``amp_yaw_deg`` → ``gait.amp_yaw`` in
radians, ...). The variants are stacked on the varied leaves (:func:`cobrax.batch.make_batch`)
and run through one ``jax.jit(vmap(rollout))`` program in fixed-size chunks: the last chunk is
padded by repeating its last variant and the padded rows are dropped, so every chunk reuses the
same compiled program. Each world is summarised on the host (:func:`cobrax.summary.summarize`),
so a world that diverges (NaN/Inf, penetration or a link force past its bound, or a ground model's
``counters`` non-zero at the end: SCM footprints that left their window or the grid) is flagged in
its own row and cannot change another world's numbers.

Multi-device: the variant axis of each chunk is sharded over a ``Mesh`` of all devices
(``NamedSharding(mesh, P("batch"))``; unvaried leaves replicated) and the chunk size is rounded
up to a multiple of the device count. Multi-host: set ``COBRAX_DISTRIBUTED=1`` and the usual
``jax.distributed.initialize()`` environment (coordinator address, process count and id, or a
cluster JAX detects, e.g. SLURM); :func:`maybe_initialize_distributed` is called by the CLI before
JAX starts, every process runs the same sweep on its share of the mesh, the logs are gathered and
process 0 alone writes the outputs. (Multi-host is not tested here.)

Outputs of :func:`run_sweep` with ``out_dir``: ``sweep.csv`` (one row per variant: the swept
values in the names and units given, then :data:`METRICS`), ``sweep.png`` (a metric over the first
two swept parameters: heat map for a grid, scatter otherwise) and ``sweep.json`` (meta: config,
parameters, chunking, devices, wall time), written atomically; ``sweep.json`` last.
"""

from __future__ import annotations

import csv
import functools
import itertools
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from cobrax import io, reparam
from cobrax.batch import batched_rollout, get_leaf, make_batch, set_leaf
from cobrax.config import Config, ConfigError, to_dict
from cobrax.rollout import init, rollout
from cobrax.soil.params import NONPASSIVE_WARN, nonpassive_sinkage
from cobrax.summary import summarize

BATCH = "batch"
CPU_CHUNK = 64  # default chunk where the device's memory is unknown (CPU)
MAX_CHUNK = 8192
MEMORY_FRACTION = 0.4  # of the device's memory for one chunk (two may be in flight)
WORKSPACE_FACTOR = 3.0  # per-world bytes ≈ this × (state + log): scan carry in/out + output

# alias: (dotted path, factor from the alias's unit to the leaf's unit, unit)
ALIASES: dict[str, tuple[str, float, str]] = {
    "amp_yaw_deg": ("gait.amp_yaw", math.pi / 180.0, "deg"),
    "amp_pitch_deg": ("gait.amp_pitch", math.pi / 180.0, "deg"),
    "phase_step_deg": ("gait.phase_step", math.pi / 180.0, "deg"),
    "phase0_deg": ("gait.phase0", math.pi / 180.0, "deg"),
    "freq": ("gait.freq", 1.0, "Hz"),
}

# CSV metric columns, in order (see :func:`flatten_summary`)
METRICS = (
    "displacement_per_cycle",
    "mean_speed",
    "heading_deg",
    "net_displacement_xy",
    "net_dx",
    "net_dy",
    "net_dz",
    "com_dx",
    "com_dy",
    "com_dz",
    "gait_cycles",
    "total_mean_normal_force",
    "max_penetration",
    "max_peak_normal_force",
    "mean_duty_factor",
    "diverged",
    "divergence_reason",
)
NUMERIC_METRICS = METRICS[:-2]


# ----------------------------------------------------------------------------- names and values


def leaf_paths(params) -> dict[str, tuple[int, ...]]:
    """{dotted path: shape} of every array leaf of a SimParams (None fields skipped)."""
    out = {}

    def walk(node, prefix):
        if node is None:
            return
        if hasattr(node, "_fields"):
            for f in node._fields:
                walk(getattr(node, f), f"{prefix}.{f}" if prefix else f)
        else:
            out[prefix] = tuple(np.shape(node))

    walk(params, "")
    return out


def _registry_paths(params) -> dict[str, str]:
    """Calibration-registry name → leaf path for the names these params have
    (:mod:`cobrax.reparam`: ``kphi`` → ``ground.soil.K_phi``, ``mass`` → ``robot.mass``)."""
    if "ground" not in getattr(params, "_fields", ()):
        return {}
    names = reparam.available_names(params)
    if not names:
        return {}
    pset = reparam.resolve(names, params)
    return {n: ".".join(p) for n, p in zip(pset.names, pset.paths)}


def valid_names(params) -> list[str]:
    """Names a sweep accepts for these params: aliases whose target exists, the parameter
    registry's names (:mod:`cobrax.reparam`), then leaf paths (non-scalar leaves annotated with
    their shape)."""
    paths = leaf_paths(params)
    al = [f"{a} (= {p} in {u})" for a, (p, _, u) in ALIASES.items() if p in paths]
    reg = [f"{n} (= {p})" for n, p in _registry_paths(params).items() if n not in ALIASES]
    lp = [p if not s else f"{p} {s}" for p, s in paths.items()]
    return al + reg + lp


def resolve_name(params, name: str) -> tuple[str, float]:
    """(leaf path, factor to the leaf's unit) for a path, an alias or a registry name;
    ConfigError listing the valid names otherwise."""
    paths = leaf_paths(params)
    if name in ALIASES and ALIASES[name][0] in paths:
        return ALIASES[name][0], ALIASES[name][1]
    if name in paths:
        return name, 1.0
    reg = _registry_paths(params)
    if name in reg:
        return reg[name], 1.0
    raise ConfigError(
        f"sweep parameter {name!r}: unknown for this simulation; valid names: "
        + ", ".join(valid_names(params))
    )


def resolve(params, variations: dict[str, Any]) -> tuple[dict[str, np.ndarray], int]:
    """Map {name: values (B,) or (B, *leaf shape)} in user units to {leaf path: (B, *leaf shape)}
    in the leaf's units (a (B,) vector is broadcast over a non-scalar leaf). Returns (resolved,
    B). Raises ConfigError for unknown names, two names of one leaf, ragged or non-finite values.
    """
    if not variations:
        raise ConfigError("sweep: no parameters to vary")
    paths = leaf_paths(params)
    out: dict[str, np.ndarray] = {}
    sizes = {}
    for name, vals in variations.items():
        path, factor = resolve_name(params, name)
        if path in out:
            raise ConfigError(f"sweep parameter {name!r}: {path} is already varied")
        v = np.asarray(vals, dtype=np.float64)
        shape = paths[path]
        if v.ndim == 0:
            raise ConfigError(f"sweep parameter {name!r}: expected a vector of values")
        if v.ndim == 1 and shape:
            v = np.broadcast_to(v.reshape((-1,) + (1,) * len(shape)), (v.shape[0],) + shape)
        if v.shape[1:] != shape:
            raise ConfigError(
                f"sweep parameter {name!r}: expected values of shape (B,) or (B, "
                f"{', '.join(map(str, shape))}), got {v.shape}"
            )
        if not np.all(np.isfinite(v)):
            raise ConfigError(f"sweep parameter {name!r}: values must be finite")
        out[path] = v * factor
        sizes[name] = v.shape[0]
    if len(set(sizes.values())) > 1:
        raise ConfigError(f"sweep: parameters have different numbers of values: {sizes}")
    (n,) = set(sizes.values())
    if n < 1:
        raise ConfigError("sweep: no variants (empty value list)")
    return out, n


# ----------------------------------------------------------------------------- grid / random spec


@dataclass
class SweepSpec:
    """A grid (Cartesian product of value lists, first name slowest) times ``n`` uniform random
    draws in [lo, hi] per random name (seeded; the same draws at every grid point). Grid only: one
    variant per grid point; random only: ``n`` variants."""

    grid: dict[str, list[float]] = field(default_factory=dict)
    random: dict[str, tuple[float, float]] = field(default_factory=dict)
    n: int = 16
    seed: int = 0

    def validate(self) -> None:
        if not self.grid and not self.random:
            raise ConfigError("sweep: give at least one --grid or --random parameter")
        both = set(self.grid) & set(self.random)
        if both:
            raise ConfigError(f"sweep: {sorted(both)} given both as --grid and --random")
        for k, v in self.grid.items():
            if len(v) < 1 or not all(math.isfinite(x) for x in v):
                raise ConfigError(f"--grid {k}: need one or more finite values, got {v}")
        for k, (lo, hi) in self.random.items():
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ConfigError(f"--random {k}: bounds must be finite, got {lo}:{hi}")
            if not lo < hi:
                raise ConfigError(f"--random {k}: need lo < hi, got {lo:g}:{hi:g}")
        if self.random and not (isinstance(self.n, int) and self.n >= 1):
            raise ConfigError(f"--n: must be an integer >= 1, got {self.n!r}")

    @property
    def kind(self) -> str:
        return "grid" if not self.random else ("random" if not self.grid else "grid x random")

    def variations(self) -> dict[str, np.ndarray]:
        self.validate()
        names = list(self.grid) + list(self.random)
        pts = list(itertools.product(*self.grid.values())) if self.grid else [()]
        rng = np.random.default_rng(self.seed)
        draws = {k: rng.uniform(lo, hi, self.n) for k, (lo, hi) in self.random.items()}
        r = self.n if self.random else 1
        cols = {k: np.repeat([p[i] for p in pts], r) for i, k in enumerate(self.grid)}
        cols.update({k: np.tile(d, len(pts)) for k, d in draws.items()})
        return {k: np.asarray(cols[k], np.float64) for k in names}

    def to_dict(self) -> dict:
        return {
            "kind": self.kind,
            "grid": {k: list(v) for k, v in self.grid.items()},
            "random": {k: list(v) for k, v in self.random.items()},
            "n": self.n if self.random else None,
            "seed": self.seed if self.random else None,
        }


def _num(s: str, what: str) -> float:
    try:
        x = float(s)
    except ValueError:
        raise ConfigError(f"{what}: {s!r} is not a number") from None
    if not math.isfinite(x):
        raise ConfigError(f"{what}: {s!r} is not finite")
    return x


def _split(arg: str, flag: str) -> tuple[str, str]:
    if "=" not in arg:
        raise ConfigError(f"{flag} {arg!r}: expected name=values")
    name, vals = (s.strip() for s in arg.split("=", 1))
    if not name or not vals:
        raise ConfigError(f"{flag} {arg!r}: expected name=values")
    return name, vals


def parse_grid(arg: str) -> tuple[str, list[float]]:
    """``name=v1,v2,...`` or ``name=lo:hi:num`` (num points from lo to hi inclusive)."""
    name, vals = _split(arg, "--grid")
    what = f"--grid {arg!r}"
    if ":" in vals:
        parts = vals.split(":")
        if len(parts) != 3:
            raise ConfigError(f"{what}: expected v1,v2,... or lo:hi:num")
        lo, hi = _num(parts[0], what), _num(parts[1], what)
        try:
            num = int(parts[2])
        except ValueError:
            raise ConfigError(f"{what}: num {parts[2]!r} is not an integer") from None
        if num < 1:
            raise ConfigError(f"{what}: num must be >= 1")
        return name, np.linspace(lo, hi, num).tolist()
    return name, [_num(v, what) for v in vals.split(",")]


def parse_random(arg: str) -> tuple[str, tuple[float, float]]:
    """``name=lo:hi`` (uniform draws)."""
    name, vals = _split(arg, "--random")
    what = f"--random {arg!r}"
    parts = vals.split(":")
    if len(parts) != 2:
        raise ConfigError(f"{what}: expected name=lo:hi")
    lo, hi = _num(parts[0], what), _num(parts[1], what)
    if not lo < hi:
        raise ConfigError(f"{what}: need lo < hi")
    return name, (lo, hi)


def make_spec(grid: list[str], random: list[str], n: int | None, seed: int) -> SweepSpec:
    spec = SweepSpec(n=16 if n is None else n, seed=seed)
    for arg in grid or []:
        k, v = parse_grid(arg)
        if k in spec.grid:
            raise ConfigError(f"--grid {k}: given twice")
        spec.grid[k] = v
    for arg in random or []:
        k, v = parse_random(arg)
        if k in spec.random:
            raise ConfigError(f"--random {k}: given twice")
        spec.random[k] = v
    spec.validate()
    return spec


# ----------------------------------------------------------------------------- devices, chunking


def maybe_initialize_distributed() -> bool:
    """``jax.distributed.initialize()`` when env ``COBRAX_DISTRIBUTED=1``; call before any JAX
    computation. Returns whether it initialised."""
    if os.environ.get("COBRAX_DISTRIBUTED", "") not in ("1", "true", "yes"):
        return False
    jax.distributed.initialize()
    return True


def default_mesh() -> Mesh:
    return Mesh(np.asarray(jax.devices()), (BATCH,))


def device_memory() -> int | None:
    """Bytes of memory of one local device, if the backend reports it (GPU/TPU; not CPU)."""
    try:
        stats = jax.local_devices()[0].memory_stats()
    except Exception:  # noqa: BLE001  (backends without memory stats raise various errors)
        return None
    if not stats:
        return None
    return stats.get("bytes_limit") or stats.get("bytes_reservable_limit")


def per_world_bytes(model, params, qpos0) -> int:
    """Bytes of one world's final state + log (``jax.eval_shape``, nothing is run)."""
    out = jax.eval_shape(lambda p: rollout(model, p, init(model, p, qpos0)), params)
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(out)))


def choose_chunk(n: int, n_dev: int, chunk: int | None, world_bytes=None, mem=None):
    """(chunk, source): the requested chunk as given (so sweeps of any size reuse one program),
    else as many worlds per device as fit in MEMORY_FRACTION of one device's memory at
    WORKSPACE_FACTOR × the per-world bytes (at most MAX_CHUNK in all), else CPU_CHUNK; those two
    are capped at the number of variants. Always rounded up to a multiple of ``n_dev``."""
    if chunk is not None:
        if not (isinstance(chunk, (int, np.integer)) and chunk >= 1):
            raise ConfigError(f"--chunk: must be an integer >= 1, got {chunk!r}")
        return -(-int(chunk) // n_dev) * n_dev, "option"
    if mem and world_bytes:
        per_dev = max(1, int(MEMORY_FRACTION * mem / (WORKSPACE_FACTOR * world_bytes)))
        c, src = min(MAX_CHUNK, per_dev * n_dev), "memory estimate"
    else:
        c, src = CPU_CHUNK, "default"
    c = min(c, -(-n // n_dev) * n_dev)
    return -(-c // n_dev) * n_dev, src


# ----------------------------------------------------------------------------- the run

#: traces of :func:`_chunk` (a sweep reports how many it caused: 1 at most for all its chunks)
_TRACES = [0]


def _chunk(model, p, q0, axes):
    """``vmap(rollout) -> (Log, ground counters)`` of one chunk of worlds."""
    _TRACES[0] += 1
    final, log = batched_rollout(model, p, axes, q0)
    # per-world ground-model counters that must stay 0 (SCM: footprint left the window or the
    # grid); only these scalars leave the device, not the final ground state
    counters = getattr(model.ground, "counters", None)
    return log, (jax.vmap(counters)(final.ground) if counters is not None else {})


@functools.cache
def _runner(mesh: Mesh):
    """:func:`_chunk` jitted with its worlds sharded over ``mesh``; the model, values and qpos0
    are arguments (``axes`` static), so jit's cache serves every sweep of the same structure."""
    return jax.jit(_chunk, static_argnames="axes", out_shardings=NamedSharding(mesh, P(BATCH)))


def _put(x, sharding):
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def _gather(log):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(log, tiled=True)
    return jax.tree.map(np.asarray, log)


def flatten_summary(s: dict) -> dict:
    """The CSV metrics (:data:`METRICS`) from a :func:`summarize` dict: vectors split into
    components, per-link lists reduced (max peak normal force, mean duty factor)."""
    nd, cd = s["net_displacement"], s["com_displacement"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        peak = float(np.max(s["peak_normal_force"]))
        duty = float(np.mean(s["contact_duty_factor"]))
    return {
        "displacement_per_cycle": s["displacement_per_cycle"],
        "mean_speed": s["mean_speed"],
        "heading_deg": s["heading_deg"],
        "net_displacement_xy": s["net_displacement_xy"],
        "net_dx": nd[0],
        "net_dy": nd[1],
        "net_dz": nd[2],
        "com_dx": cd[0],
        "com_dy": cd[1],
        "com_dz": cd[2],
        "gait_cycles": s["gait_cycles"],
        "total_mean_normal_force": s["total_mean_normal_force"],
        "max_penetration": s["max_penetration"],
        "max_peak_normal_force": peak,
        "mean_duty_factor": duty,
        "diverged": bool(s["diverged"]),
        "divergence_reason": s["divergence_reason"] or "",
    }


def _timing(simulation, resolved: dict[str, np.ndarray], n: int):
    """Per-variant (t_start, freq) for summarize, from the (possibly varied) gait leaves, as
    :func:`cobrax.simulate.write_outputs` does for one run."""
    p = simulation.params
    if p.gait is None:
        return np.full(n, simulation.cfg.gait.t_settle), [None] * n

    def leaf(name):
        path = f"gait.{name}"
        if path in resolved:
            return resolved[path].astype(np.float64)
        return np.full(n, float(get_leaf(p, path)))

    return leaf("t_settle") + leaf("t_ramp"), list(leaf("freq"))


def _nonpassive(simulation, resolved: dict[str, np.ndarray], n: int):
    """Per-variant sinkage (m) below which Chrono's SCM node law is not passive
    (:func:`cobrax.soil.params.nonpassive_sinkage`, the largest over the grid for spatial soil),
    or None when the terrain is not SCM with ``node_law: chrono``."""
    t = simulation.cfg.terrain
    if t.model != "scm" or t.scm.node_law != "chrono":
        return None
    p = simulation.params

    def leaf(name):
        path = f"ground.soil.{name}"
        v = resolved[path] if path in resolved else np.asarray(get_leaf(p, path))[None]
        v = np.asarray(v, np.float64)
        return np.broadcast_to(v.reshape(v.shape[0], -1), (n, max(v[0].size, 1)))

    K_phi, K, nn = leaf("K_phi"), leaf("K"), leaf("n")
    w = max(K_phi.shape[1], K.shape[1], nn.shape[1])
    b = [np.broadcast_to(x, (n, w)) for x in (K_phi, K, nn)]
    return np.max(nonpassive_sinkage(*b), axis=1)


def run_sweep(
    cfg,
    variations: dict[str, Any],
    *,
    chunk: int | None = None,
    out_dir: str | None = None,
    progress: bool = True,
    mesh: Mesh | None = None,
    spec: SweepSpec | None = None,
    plot_metric: str = "displacement_per_cycle",
    penetration_bound: float = 0.2,
    return_meta: bool = False,
) -> list[dict] | tuple[list[dict], dict]:
    """Run every variant and return one dict per variant (in order): ``variant`` index, the swept
    values under the names given (user units), then :data:`METRICS`. With ``return_meta``:
    ``(rows, meta)``, meta being the dict written to ``sweep.json`` (for callers that write their
    own outputs with ``out_dir=None``).

    Args:
        cfg: a validated :class:`cobrax.config.Config`, or a :class:`cobrax.simulate.Simulation`
            (reused as is, so repeated sweeps over one simulation share the compiled program).
        variations: {path or alias: values (B,) (or (B, *leaf shape) for a path)}.
        chunk: worlds per compiled call (rounded up to a multiple of the device count; default:
            :func:`choose_chunk`). The last chunk is padded with copies of its last variant.
        out_dir: write ``sweep.csv`` (rewritten after every chunk), ``sweep.png`` and
            ``sweep.json`` (last) there; None: nothing written.
        progress: tqdm bar over chunks.  mesh: a ``Mesh`` with a ``"batch"`` axis (default: all
            devices).  spec: how the variations were made (meta and plot kind).
        plot_metric: one of :data:`NUMERIC_METRICS`, plotted in ``sweep.png``.
        penetration_bound: divergence threshold (m) for :func:`summarize`; the link-force bound
            is :data:`cobrax.summary.FORCE_BOUND_WEIGHTS` robot weights.

    Everything is validated before any work; errors are ConfigError (a ValueError).
    """
    from cobrax.simulate import Simulation, force_bound, make_simulation

    t_wall = time.perf_counter()
    if plot_metric not in NUMERIC_METRICS:
        raise ConfigError(
            f"--plot-metric {plot_metric!r}: expected one of {', '.join(NUMERIC_METRICS)}"
        )
    simulation = cfg if isinstance(cfg, Simulation) else make_simulation(cfg)
    cfg = simulation.cfg
    f_bound = force_bound(simulation)
    model, params, qpos0 = simulation.model, simulation.params, simulation.qpos0
    resolved, n = resolve(params, variations)
    names = list(variations)
    columns = {k: np.asarray(variations[k], np.float64) for k in names}
    for k, v in columns.items():
        if v.ndim != 1:  # a CSV column per scalar: non-scalar variations are listed by index
            columns[k] = np.arange(n, dtype=np.float64)
    mesh = mesh or default_mesh()
    if BATCH not in mesh.axis_names:
        raise ConfigError(f"mesh: needs a {BATCH!r} axis, has {mesh.axis_names}")
    n_dev = mesh.shape[BATCH]
    mem = world = None
    if chunk is None:
        mem = device_memory()
        world = per_world_bytes(model, params, qpos0) if mem else None
    chunk, source = choose_chunk(n, n_dev, chunk, world, mem)
    n_chunks = -(-n // chunk)
    paths = tuple(resolved)
    _, axes = make_batch(params, {p: v[:1] for p, v in resolved.items()})
    run_chunk = _runner(mesh)
    traces0 = _TRACES[0]
    rep, bat = NamedSharding(mesh, P()), NamedSharding(mesh, P(BATCH))
    model_rep = jax.device_put(model, rep)
    shard_tree = jax.tree.map(lambda _: rep, params)
    for p in paths:
        shard_tree = set_leaf(shard_tree, p, bat)
    q0 = _put(np.asarray(qpos0), rep)
    t_start, freq = _timing(simulation, resolved, n)
    s_np = _nonpassive(simulation, resolved, n)
    n_np = 0 if s_np is None else int(np.sum(s_np > NONPASSIVE_WARN))
    if n_np:
        i = int(np.argmax(s_np))
        warnings.warn(
            f"{n_np} of {n} variants have soil on which Chrono's SCM node law is not passive below "
            f"{NONPASSIVE_WARN * 1e3:.0f} mm of sinkage (worst: variant {i}, "
            f"{s_np[i]:.3g} m; K_phi s^n > K s, see cobrax.soil.params.nonpassive_sinkage): such "
            "worlds can chatter. Raise K with K_phi, or set terrain.scm.node_law: passive.",
            stacklevel=2,
        )  # fmt: skip
    writer = jax.process_index() == 0 and out_dir is not None

    def launch(k):
        lo, hi = k * chunk, min(n, (k + 1) * chunk)
        vals = {}
        for p, v in resolved.items():
            v = v[lo:hi]
            if hi - lo < chunk:
                v = np.concatenate([v, np.repeat(v[-1:], chunk - (hi - lo), axis=0)])
            vals[p] = v
        bp, _ = make_batch(params, vals)
        bp = jax.tree.map(_put, bp, shard_tree)
        return lo, hi, run_chunk(model_rep, bp, q0, axes=axes)

    rows: list[dict] = []

    def collect(lo, hi, out):
        log, counts = _gather(out)
        for i in range(lo, hi):
            one = jax.tree.map(lambda x, j=i - lo: x[j], log)
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore", RuntimeWarning)
                s = summarize(
                    one,
                    t_start=float(t_start[i]),
                    freq=None if freq[i] is None else float(freq[i]),
                    penetration_bound=penetration_bound,
                    force_bound=f_bound,
                )
            diag = {k: int(v[i - lo]) for k, v in counts.items()}
            if any(diag.values()) and not s["diverged"]:  # as simulate.write_outputs does
                s["diverged"] = True
                s["divergence_reason"] = f"ground model overflow: {diag}"
            if s["diverged"] and s_np is not None and s_np[i] > NONPASSIVE_WARN:
                s["divergence_reason"] += (
                    f"; Chrono's node law is not passive below {s_np[i]:.3g} m of sinkage on this "
                    "soil (terrain.scm.node_law: passive, or K >> K_phi)"
                )
            row = {"variant": i, **{k: float(columns[k][i]) for k in names}}
            row.update(flatten_summary(s))
            rows.append(row)

    bar = None
    if progress and jax.process_index() == 0:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_chunks, desc=f"sweep {n} variants", unit="chunk", dynamic_ncols=True)
    t_run = time.perf_counter()
    chunk_s: list[float] = []  # wall time per chunk as collected (the first includes compiling)
    t_first = None  # compilation + the first chunk, waited for before the next is dispatched
    pending = None
    for k in range(n_chunks + 1):
        nxt = launch(k) if k < n_chunks else None  # dispatch ahead: one chunk in flight
        if k == 0:
            jax.block_until_ready(nxt[2])
            t_first = time.perf_counter() - t_run
        if pending is not None:
            collect(*pending)
            chunk_s.append(time.perf_counter() - t_run - sum(chunk_s))
            if writer:
                write_csv(os.path.join(out_dir, "sweep.csv"), rows, names)
            if bar is not None:
                bar.update(1)
        pending = nxt
    if bar is not None:
        bar.close()
    run_s = time.perf_counter() - t_run
    meta = {
        "name": cfg.name,
        "terrain": cfg.terrain.model,
        "n_variants": n,
        "parameters": {
            k: {
                "path": resolve_name(params, k)[0],
                "factor_to_path_units": resolve_name(params, k)[1],
            }
            for k in names
        },
        "spec": spec.to_dict() if spec is not None else None,
        "chunking": {
            "chunk": chunk,
            "n_chunks": n_chunks,
            "padded_rows": n_chunks * chunk - n,
            "source": source,
            "per_world_bytes": world,
            "device_memory_bytes": mem,
        },
        "devices": [str(d) for d in mesh.devices.flat],
        "n_devices": n_dev,
        "process_count": jax.process_count(),
        "traces": _TRACES[0] - traces0,
        "steps_per_world": model.n_steps,
        "run_time_s": run_s,  # all chunks, compilation included
        "wall_time_s": time.perf_counter() - t_wall,
        # as collected: with a chunk in flight, a collection can wait for the next chunk too
        # (measured on an H100: its results come back behind the next chunk's work), so only
        # sums of these are meaningful
        "chunk_times_s": chunk_s,
        "first_chunk_s": t_first,  # compilation + the first chunk
        # throughput after compilation: chunks 2.. incl. host-side summaries (None with one chunk)
        "world_steps_per_s": (
            (n_chunks - 1) * chunk * model.n_steps / (run_s - t_first) if n_chunks > 1 else None
        ),
        "n_diverged": sum(r["diverged"] for r in rows),
        "n_nonpassive_soil": n_np,  # variants where Chrono's node law is an energy source > 1 mm
        "plot_metric": plot_metric,
        "best": _best(rows, plot_metric),
        "config": to_dict(cfg) if isinstance(cfg, Config) else None,
    }
    if writer:
        write_outputs(out_dir, rows, names, meta, plot_metric, spec)
    return (rows, meta) if return_meta else rows


def _best(rows, metric):
    ok = [r for r in rows if not r["diverged"] and _f(r[metric]) == _f(r[metric])]
    return max(ok, key=lambda r: _f(r[metric])) if ok else None


def _f(x) -> float:
    return float("nan") if x is None else float(x)


# ----------------------------------------------------------------------------- outputs


def write_csv(path: str, rows: list[dict], names: list[str]) -> None:
    header = ["variant", *names, *METRICS]
    with io.atomic_path(path, ".csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            w.writerow([_cell(r[h]) for h in header])


def _cell(x):
    if x is None:
        return ""
    if isinstance(x, bool):
        return int(x)
    if isinstance(x, float):
        return f"{x:.9g}"
    return x


def read_csv(path: str) -> list[dict]:
    """Rows of a ``sweep.csv`` with numbers as floats, ``diverged`` as bool, blanks as None."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        d = {}
        for k, v in r.items():
            if k == "divergence_reason":
                d[k] = v
            elif k == "diverged":
                d[k] = v == "1"
            elif k == "variant":
                d[k] = int(v)
            else:
                d[k] = None if v == "" else float(v)
        out.append(d)
    return out


def write_outputs(out_dir, rows, names, meta, plot_metric, spec=None) -> None:
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    write_csv(os.path.join(out_dir, "sweep.csv"), rows, names)
    fig = plot_sweep(rows, names, plot_metric, spec)
    io.save_figure(fig, os.path.join(out_dir, "sweep.png"))
    plt.close(fig)
    io.write_json(os.path.join(out_dir, "sweep.json"), meta)


def _is_product(a, b) -> bool:
    ua, ub = np.unique(a), np.unique(b)
    pairs = set(zip(a.tolist(), b.tolist(), strict=True))
    return len(pairs) == ua.size * ub.size


def plot_sweep(rows, names, metric="displacement_per_cycle", spec: SweepSpec | None = None):
    """``metric`` over the first two swept parameters: heat map (cell mean over any other
    parameters) when they form a grid, scatter coloured by the metric otherwise; one parameter: a
    line/scatter plot. Diverged variants are drawn as red crosses / left blank."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    y = np.array([np.nan if r["diverged"] else _f(r[metric]) for r in rows])
    bad = np.array([r["diverged"] for r in rows])
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    x0 = np.array([r[names[0]] for r in rows])
    if len(names) == 1:
        o = np.argsort(x0, kind="stable")
        ax.plot(x0[o], y[o], "o-", ms=4)
        if bad.any():
            ax.plot(x0[bad], np.zeros(bad.sum()), "rx", label="diverged")
            ax.legend(fontsize=8)
        ax.set_xlabel(names[0])
        ax.set_ylabel(metric)
    else:
        x1 = np.array([r[names[1]] for r in rows])
        grid = (spec is None or (names[0] in spec.grid and names[1] in spec.grid)) and _is_product(
            x0, x1
        )
        if grid:
            u0, u1 = np.unique(x0), np.unique(x1)
            s = np.zeros((u1.size, u0.size))
            c = np.zeros_like(s)
            i0, i1 = np.searchsorted(u0, x0), np.searchsorted(u1, x1)
            ok = np.isfinite(y)
            np.add.at(s, (i1[ok], i0[ok]), y[ok])
            np.add.at(c, (i1[ok], i0[ok]), 1)
            with np.errstate(invalid="ignore", divide="ignore"):
                m = np.where(c > 0, s / np.maximum(c, 1), np.nan)
            im = ax.imshow(m, origin="lower", aspect="auto", cmap="viridis")
            if bad.any():
                ax.plot(i0[bad], i1[bad], "rx", ms=10, label="diverged")
                ax.legend(fontsize=8)
            ax.set_xticks(range(u0.size), [f"{v:.3g}" for v in u0], rotation=45, fontsize=7)
            ax.set_yticks(range(u1.size), [f"{v:.3g}" for v in u1], fontsize=7)
        else:
            im = ax.scatter(x0[~bad], x1[~bad], c=y[~bad], cmap="viridis", s=30)
            if bad.any():
                ax.plot(x0[bad], x1[bad], "rx", label="diverged")
                ax.legend(fontsize=8)
        fig.colorbar(im, ax=ax, label=metric)
        ax.set_xlabel(names[0])
        ax.set_ylabel(names[1])
    ax.set_title(f"{metric} ({len(rows)} variants, {int(bad.sum())} diverged)")
    fig.tight_layout()
    return fig

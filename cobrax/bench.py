"""Benchmarks: throughput, gradient cost and memory, measured beside MJX's own contact.

``cobrax bench`` (and ``benchmarks/bench_rollout.py``) runs, in one process on one device:

* **throughput** — env-steps/s of a vmapped Gait-1 sidewinding rollout for each terrain
  (``rigid``, ``compliant``, ``scm``; ``none`` applies no ground force: the robot step alone) and
  batch, and the baseline ``native``: the same snake with MJX's own capsule–plane contact and
  constraint solver (Newton, 1 iteration, 4 line-search iterations, pyramidal cone), driven by
  the same gait commands. Every world gets its own parameter value (a ground parameter, for
  ``native`` and ``none`` the gait amplitude) so XLA really simulates B worlds. Each case is
  compiled, run once to warm up, then timed ``repeats`` times (median).
* **gradient** — forward vs forward+backward cost of a ``grad_duration`` rollout: loss = −(head
  displacement along x), gradient with respect to every ground parameter, for each checkpoint
  schedule of :func:`cobrax.rollout.rollout` (``GRAD_PARAMS``: the law's or soil's
  parameters, as a calibration would fit); reports the time ratio and XLA's compiled
  memory (arguments + outputs + temporaries) per variant.
* **memory vs horizon** — compiled memory per variant of the gradient program for several
  horizons and checkpoint schedules (compile only: no run), the check that checkpointing makes
  memory grow sub-linearly with the horizon.

Results are written after every case (atomically) to a JSON file with the card, versions,
dtype, batch and numbers, plus a steps/s-vs-batch plot; a case that fails (e.g. out of memory
at a large batch) is recorded with its error and the others go on.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cobrax import reparam
from cobrax import rollout as ro
from cobrax.batch import batched_rollout, get_leaf, make_batch, set_leaf
from cobrax.config import load_config
from cobrax.contact.base import TerrainOutput
from cobrax.io import save_figure, write_json
from cobrax.simulate import make_simulation

TERRAINS = ("none", "rigid", "compliant", "scm", "native")
DEFAULT_CONFIG = "configs/sidewinding_rigid.yaml"
# the varied parameter per terrain (one value per world) and its range
VARIED = {  # registry names (cobrax.reparam) and their range over the batch
    "none": ("amp_yaw", 0.2, 0.4),
    "native": ("amp_yaw", 0.2, 0.4),
    "rigid": ("mu_s", 0.3, 0.6),
    "compliant": ("mu", 0.3, 0.6),
    "scm": ("kphi", 0.04e6, 0.06e6),
}
SCM_TERRAIN = "terrain.scm={soil: seed_sand, bulldozing: {enabled: true}}"


@dataclasses.dataclass(frozen=True)
class NoGround:
    """Ground that applies nothing: isolates the cost of the robot step."""

    def init(self, params):
        return jnp.zeros(())

    def step(self, params, state, kin, shape, dt):
        z = jnp.zeros_like(shape.radius)
        return TerrainOutput(jnp.zeros((z.shape[0], 6), z.dtype), z, z, z), state


def time_call(fn: Callable, args: tuple, repeats: int, keep: bool = False):
    """(compile + first run seconds, median seconds of ``repeats`` further runs), and with
    ``keep`` the last run's output too."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return (first, float(np.median(ts))) + ((out,) if keep else ())


def simulation_for(
    terrain: str, duration: float, config: str = DEFAULT_CONFIG, log_rate=100, sets=()
):
    """The benchmark's Simulation: Gait 1 at 0.4 Hz from t = 0 (0.2 s ramp), float32; ``sets``:
    extra config overrides (``key=value``) applied last."""
    if terrain not in TERRAINS or terrain == "native":
        raise ValueError(f"terrain must be one of {TERRAINS[:-1]}, got {terrain!r}")
    base = [
        "gait.t_settle=0",
        "gait.t_ramp=0.2",
        f"sim.duration={duration}",
        f"sim.log_rate={log_rate}",
        "sim.dtype=float32",
        "output.plot=false",
    ]
    if terrain == "scm":
        base = [SCM_TERRAIN, "terrain.model=scm"] + base
    elif terrain != "none":
        base = [f"terrain.model={terrain}"] + base
    s = make_simulation(load_config(config, base + list(sets)))
    if terrain == "none":
        s = s._replace(model=s.model.replace(ground=NoGround()))
    return s


def variants(s, terrain: str, batch: int):
    name, lo, hi = VARIED[terrain]
    (path,) = reparam.resolve(name, s.params).paths
    return make_batch(s.params, {".".join(path): np.linspace(lo, hi, batch)})


def throughput(terrain, batch, steps, repeats=3, config=DEFAULT_CONFIG, sets=()):
    """env-steps/s of ``batch`` worlds for ``steps`` steps (dt = 1 ms)."""
    if terrain == "native":
        return native_throughput(batch, steps, repeats, config)
    s = simulation_for(terrain, steps * 1e-3, config, sets=sets)
    params, axes = variants(s, terrain, batch)
    ground = s.model.ground

    def run(p):
        final, log = batched_rollout(s.model, p, axes, s.qpos0)
        counts = ground.counters(final.ground) if hasattr(ground, "counters") else {}
        if getattr(ground, "tiled", False):
            counts = counts | {"tiles_used": final.ground.tiles_used}
        return log.xpos, counts

    first, dt, (_, counts) = time_call(jax.jit(run), (params,), repeats, keep=True)
    n = batch * s.model.n_steps
    out = {"steps_per_s": n / dt, "wall_s": dt, "compile_s": first - dt}
    if counts:  # the ground's validity counters, summed over the worlds (0 for valid results)
        out["ground_counters"] = {k: int(np.sum(v)) for k, v in counts.items() if k != "tiles_used"}
    if "tiles_used" in counts:
        out["tiles_used_max"] = int(np.max(counts["tiles_used"]))
        out["tile_capacity"] = ground.tile_capacity
    if hasattr(ground, "state_bytes"):
        out["ground_state_bytes_per_world"] = ground.state_bytes()
    return out


def native_model(cfg_robot):
    """The benchmark snake with MJX's own contact: capsule links vs a floor plane, μ = 0.5."""
    import mujoco

    from cobrax.robot import to_mjcf

    xml = to_mjcf(cfg_robot)
    for old, new in [
        ('<flag constraint="disable" contact="disable"/>', ""),
        (
            'integrator="Euler">',
            'integrator="Euler" iterations="1" ls_iterations="4" solver="Newton" cone="pyramidal">',
        ),
        (
            'contype="0" conaffinity="0"',
            'contype="1" conaffinity="0" friction="0.5 0.005 0.0001"',
        ),
        (
            "<worldbody>",
            '<worldbody>\n    <geom name="floor" type="plane" size="0 0 1" contype="0" '
            'conaffinity="1"/>',
        ),
    ]:
        if old not in xml:
            raise RuntimeError(f"native_model: MJCF no longer contains {old!r}")
        xml = xml.replace(old, new)
    return mujoco.MjModel.from_xml_string(xml)


def native_throughput(batch: int, steps: int, repeats: int = 3, config=DEFAULT_CONFIG):
    from mujoco import mjx

    from cobrax.gait import joint_targets

    s = simulation_for("rigid", steps * 1e-3, config)
    mx = mjx.put_model(native_model(s.robot.cfg))
    g = s.params.gait
    qpos0 = jnp.asarray(s.qpos0, jnp.float32)

    def one(amp_yaw):
        gw = g._replace(amp_yaw=amp_yaw)
        d = mjx.make_data(mx).replace(qpos=qpos0)

        def body(d, _):
            d = d.replace(ctrl=joint_targets(gw, d.time))
            return mjx.step(mx, d), None

        d, _ = jax.lax.scan(body, d, None, length=steps)
        return d.qpos

    _, lo, hi = VARIED["native"]
    fn = jax.jit(jax.vmap(one))
    amp = jnp.linspace(lo, hi, batch, dtype=jnp.float32)
    first, dt = time_call(fn, (amp,), repeats)
    return {"steps_per_s": batch * steps / dt, "wall_s": dt, "compile_s": first - dt}


# the parameters the gradient benchmark differentiates (those a calibration fits), registry names
GRAD_PARAMS = {
    "none": ("amp_yaw", "amp_pitch", "phase_step"),
    "rigid": ("k_rigid", "b", "mu_s", "mu_d", "v_crit"),
    "compliant": ("k_n", "d_n", "k_t", "d_t", "mu"),
    "scm": ("kphi", "kc", "n", "c", "phi", "k", "K", "R"),
}


def _loss_fn(s, checkpoint):
    """loss(theta, params) = −(head displacement along x), theta = {path: value}."""

    def loss(theta, p):
        for path, v in theta.items():
            p = set_leaf(p, path, v)
        _, log = ro.rollout(s.model, p, ro.init(s.model, p, s.qpos0), checkpoint)
        return -(log.xpos[-1, 0, 0] - log.xpos[0, 0, 0])

    return loss


def _memory(compiled, batch: int) -> dict:
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001  (not every backend reports it)
        return {}
    if m is None:
        return {}
    total = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
    return {
        "temp_bytes_per_variant": m.temp_size_in_bytes / batch,
        "total_bytes_per_variant": total / batch,
    }


def _grad_programs(s, terrain: str, batch: int, checkpoint):
    params, axes = variants(s, terrain, batch)
    loss = _loss_fn(s, checkpoint)
    paths = reparam.resolve(GRAD_PARAMS[terrain], s.params).paths
    theta = {k: get_leaf(params, k) for k in (".".join(p) for p in paths)}
    ax = ({k: get_leaf(axes, k) for k in theta}, axes)
    fwd = jax.jit(jax.vmap(loss, in_axes=ax))
    vg = jax.jit(jax.vmap(jax.value_and_grad(loss), in_axes=ax))
    return fwd, vg, (theta, params)


def gradient_cost(terrain, batch, duration=5.0, checkpoint=False, repeats=2, config=None, sets=()):
    """Forward vs value-and-gradient wall time of a ``duration`` rollout, and memory."""
    s = simulation_for(terrain, duration, config or DEFAULT_CONFIG, sets=sets)
    fwd, vg, args = _grad_programs(s, terrain, batch, checkpoint)
    t0 = time.perf_counter()
    vg_c = vg.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    _, f_dt = time_call(fwd, args, repeats)
    _, g_dt = time_call(vg_c, args, repeats)
    val, grads = vg_c(*args)
    finite = bool(
        np.all(np.isfinite(np.asarray(val)))
        and all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(grads))
    )
    r = {
        "duration_s": duration,
        "checkpoint": checkpoint,
        "forward_s": f_dt,
        "backward_s": g_dt,
        "backward_over_forward": g_dt / f_dt,
        "forward_steps_per_s": batch * s.model.n_steps / f_dt,
        "gradient_finite": finite,
        "compile_s": compile_s,
    }
    r.update(_memory(vg_c, batch))
    return r


def memory_vs_horizon(terrain, horizons, checkpoints, batch=1, config=None, sets=()):
    """Compiled memory per variant of the value-and-gradient program (compile only)."""
    rows = []
    for h in horizons:
        s = simulation_for(terrain, h, config or DEFAULT_CONFIG, sets=sets)
        for ck in checkpoints:
            _, vg, args = _grad_programs(s, terrain, batch, ck)
            t0 = time.perf_counter()
            c = vg.lower(*args).compile()
            rows.append(
                {
                    "terrain": terrain,
                    "duration_s": h,
                    "steps": s.model.n_steps,
                    "checkpoint": ck,
                    "batch": batch,
                    "compile_s": time.perf_counter() - t0,
                    **_memory(c, batch),
                }
            )
    return rows


def device_meta() -> dict:
    import mujoco

    dev = jax.devices()[0]
    try:
        from importlib.metadata import version

        mjx_version = version("mujoco-mjx")
    except Exception:  # noqa: BLE001
        mjx_version = None
    return {
        "device": getattr(dev, "device_kind", dev.platform),
        "platform": dev.platform,
        "n_devices": jax.device_count(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "mujoco_mjx": mjx_version,
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "matmul_precision": str(jax.config.jax_default_matmul_precision),
        "dtype": "float32",
        "date": time.strftime("%Y-%m-%d"),
    }


def plot_throughput(rows: Sequence[dict], path: str, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for terrain in TERRAINS:
        pts = sorted(
            (r["batch"], r["steps_per_s"])
            for r in rows
            if r.get("terrain") == terrain and "steps_per_s" in r
        )
        if pts:
            b, v = zip(*pts, strict=True)
            style = "--" if terrain == "native" else "-"
            label = "MJX native contact" if terrain == "native" else terrain
            ax.loglog(b, v, style, marker="o", label=label)
    ax.set_xlabel("batch (worlds)")
    ax.set_ylabel("env-steps/s")
    _finish(fig, ax, title, path)


def _finish(fig, ax, title: str, path: str) -> None:
    """Title, log grid and legend, then save (atomically) and close: the end of every bench plot."""
    import matplotlib.pyplot as plt

    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_memory(rows: Sequence[dict], path: str, title: str = "") -> None:
    """Compiled memory per variant of the gradient program vs horizon, per checkpoint schedule."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    names = {False: "flat scan (steps remat.)", True: "per log interval", "sqrt": "√ schedule"}
    for ck, label in names.items():
        pts = sorted(
            (r["duration_s"], r["total_bytes_per_variant"] / 2**20)
            for r in rows
            if r.get("checkpoint") == ck and "total_bytes_per_variant" in r
        )
        if pts:
            h, m = zip(*pts, strict=True)
            ax.loglog(h, m, marker="o", label=label)
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("MiB per variant (value and gradient)")
    _finish(fig, ax, title, path)


def run_bench(
    out: str,
    terrains: Sequence[str] = ("rigid", "compliant", "native"),
    batches: Sequence[int] = (1, 64),
    steps: int = 500,
    repeats: int = 3,
    scm_batches: Sequence[int] | None = None,
    scm_steps: int | None = None,
    grad_terrains: Sequence[str] = (),
    grad_batch: int = 64,
    grad_duration: float = 5.0,
    grad_checkpoints: Sequence = (False, True),
    horizons: Sequence[float] = (),
    horizon_checkpoints: Sequence = (False, True, "sqrt"),
    config: str = DEFAULT_CONFIG,
    sets: Sequence[str] = (),
    log: Callable[[str], None] = print,
) -> dict:
    """Run the suite; write ``out`` (JSON) after every case and ``out``'s .png plot."""
    import json

    for t in list(terrains) + list(grad_terrains):
        if t not in TERRAINS:
            raise ValueError(f"unknown terrain {t!r}; choose from {TERRAINS}")
    meta = device_meta()
    res = {**meta, "sets": list(sets), "throughput": [], "gradient": [], "memory_vs_horizon": []}

    def save():
        write_json(out, res)

    for terrain in terrains:
        bs = scm_batches if (terrain == "scm" and scm_batches) else batches
        n = scm_steps if (terrain == "scm" and scm_steps) else steps
        for b in bs:
            try:
                r = throughput(terrain, b, n, repeats, config, sets)
            except Exception as e:  # noqa: BLE001  (out of memory at a large batch: record it)
                r = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
            r = {"terrain": terrain, "batch": b, "steps": n, **r}
            res["throughput"].append(r)
            log(json.dumps(r))
            save()
    for terrain in grad_terrains:
        for ck in grad_checkpoints:
            try:
                r = gradient_cost(terrain, grad_batch, grad_duration, ck, config=config, sets=sets)
            except Exception as e:  # noqa: BLE001
                r = {"checkpoint": ck, "error": f"{type(e).__name__}: {str(e)[:300]}"}
            r = {"terrain": terrain, "batch": grad_batch, **r}
            res["gradient"].append(r)
            log(json.dumps(r))
            save()
    if horizons:
        t = grad_terrains[0] if grad_terrains else "rigid"
        try:
            rows = memory_vs_horizon(t, horizons, horizon_checkpoints, config=config, sets=sets)
        except Exception as e:  # noqa: BLE001
            rows = [{"error": f"{type(e).__name__}: {str(e)[:300]}"}]
        res["memory_vs_horizon"] = rows
        for r in rows:
            log(json.dumps(r))
        save()
    if res["memory_vs_horizon"]:
        plot_memory(
            res["memory_vs_horizon"],
            os.path.splitext(out)[0] + "_memory.png",
            f"{meta['device']} · float32 · gradient memory",
        )
    if len({r["batch"] for r in res["throughput"]}) > 1:
        plot_throughput(
            res["throughput"],
            os.path.splitext(out)[0] + ".png",
            f"{meta['device']} · float32 · Gait 1 sidewinding",
        )
    log(format_table(res))
    return res


def format_table(res: dict) -> str:
    lines = [f"{res['device']} ({res['platform']}), float32"]
    if res["throughput"]:
        lines.append(f"{'terrain':>10} {'batch':>7} {'env-steps/s':>12} {'compile s':>10}")
        for r in res["throughput"]:
            v = f"{r['steps_per_s']:.3g}" if "steps_per_s" in r else r["error"][:50]
            c = r.get("compile_s", 0)
            lines.append(f"{r['terrain']:>10} {r['batch']:>7} {v:>12} {c:>10.1f}")
    for r in res["gradient"]:
        if "error" in r:
            lines.append(f"grad {r['terrain']} checkpoint={r['checkpoint']}: {r['error'][:80]}")
            continue
        mb = r.get("total_bytes_per_variant", float("nan")) / 2**20
        lines.append(
            f"grad {r['terrain']} B={r['batch']} {r['duration_s']} s checkpoint={r['checkpoint']}:"
            f" fwd {r['forward_s']:.3g} s, fwd+bwd {r['backward_s']:.3g} s"
            f" (×{r['backward_over_forward']:.2f}), {mb:.1f} MiB/variant"
        )
    for r in res["memory_vs_horizon"]:
        if "error" in r:
            lines.append(f"memory vs horizon: {r['error'][:80]}")
            continue
        mb = r.get("total_bytes_per_variant", float("nan")) / 2**20
        lines.append(
            f"memory {r['terrain']} {r['duration_s']} s checkpoint={r['checkpoint']}: {mb:.2f} MiB"
        )
    return "\n".join(lines)


def default_out() -> str:
    dev = jax.devices()[0]
    card = getattr(dev, "device_kind", dev.platform).replace(" ", "_")
    return os.path.join("benchmarks", "results", f"bench_{card}.json")

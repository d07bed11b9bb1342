"""Soil sweep: displacement per gait cycle over K_phi x phi x gait amplitude on SCM seed sand.

    python experiments/soil_sweep.py --quick     # CPU, ~1 min: 2 x 2 x 2 variants, tiny grid, 4.5 s
    python experiments/soil_sweep.py             # GPU: 16 x 16 x 16 = 4096 variants, 9 x 8 m, 12 s

Every variant is one world of :func:`cobrax.sweep.run_sweep` (chunked ``vmap`` of the SCM rollout,
sharded over all devices); the swept leaves are ``ground.soil.K_phi`` (Bekker frictional
modulus, log-spaced), ``ground.soil.phi_deg`` (Mohr-Coulomb friction angle) and ``amp_yaw_deg``
(the yaw amplitude of Gait 1; pitch amplitude and frequency stay at the mode's values). All other
soil parameters are seed sand's (``configs/sidewinding_scm.yaml``).

The SCM node law is ``passive`` by default (``--node-law chrono`` for Chrono's): with seed sand's
elastic K = 2.5e6 the K_phi range reaches the region where Chrono's law sets the Bekker pressure
above the elastic trial (K s < K_phi s^n, n = 0.6: below 1.8 mm of sinkage at K_phi = 2e5 and
0.57 m at 2e6), which makes it an energy source: every K_phi = 2e6 world chattered with link
forces of 10-55 robot weights. The passive law caps the plastic branch at the elastic trial and
equals Chrono's law wherever K s > K_phi s^n (see :func:`cobrax.soil.scm.node_law`).

Modes:

* ``--quick``: seed sand on a 2.4 x 1.2 m grid at 4 cm (window 8, no bulldozing), Gait 1 at
  0.5 Hz: 0.2 s settle, 0.3 s ramp, 2 gait cycles (4.5 s); K_phi in {2e4, 2e5}, phi in {22, 34}
  deg, yaw amplitude in {15, 30} deg.
* full (meant for a GPU): the config as is (9 x 8 m at 2 cm, bulldozing, Gait 1 at 0.4 Hz, 2 s
  settle, 1 s ramp, 12 s), logged at 50 Hz; ``--n`` points per axis (default 16): K_phi
  log-spaced 1e4..2e6, phi 20..40 deg, yaw amplitude 10..40 deg.

Writes, under ``--out`` (default ``results/``), atomically: ``soil_sweep.csv`` (one row per
variant: the three swept values, then :data:`cobrax.sweep.METRICS`; ``max_penetration`` is the
deepest SCM sinkage under any link), ``soil_sweep.png`` (displacement per cycle, K_phi x phi heat
map per amplitude), ``soil_sweep_sinkage.png`` (the same for the peak sinkage) and, last,
``soil_sweep.json`` (grid, metric statistics, sweep meta, the command). A world whose footprint
left the SCM grid or its window, that blew up or sank past 0.2 m is flagged ``diverged`` in its
row and left blank in the maps.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402

import cobrax  # noqa: E402,F401
from cobrax import io  # noqa: E402
from cobrax.config import load_config  # noqa: E402
from cobrax.simulate import make_simulation  # noqa: E402
from cobrax.sweep import NUMERIC_METRICS, SweepSpec, run_sweep, write_csv  # noqa: E402

CONFIG = "configs/sidewinding_scm.yaml"
KPHI, PHI, AMP = "ground.soil.K_phi", "ground.soil.phi_deg", "amp_yaw_deg"
NAMES = (AMP, KPHI, PHI)  # grid order: amplitude slowest, then K_phi, then phi
QUICK_SETS = [
    "sim.duration=4.5", "sim.log_rate=50", "gait.freq=0.5", "gait.t_settle=0.2",
    "gait.t_ramp=0.3", "output.plot=false",
    "terrain.scm={soil: seed_sand, size: [2.4, 1.2], center: [0.8, 0.3], spacing: 0.04, "
    "window: 8, bulldozing: {enabled: false}}",
]  # fmt: skip
FULL_SETS = ["sim.log_rate=50", "output.plot=false"]
STATS = ("displacement_per_cycle", "max_penetration", "heading_deg", "mean_speed",
         "mean_duty_factor", "max_peak_normal_force")  # fmt: skip


def default_grid(quick: bool, n: int = 16) -> dict[str, list[float]]:
    """{name: values} of the mode's grid (``n`` points per axis in full mode)."""
    if quick:
        return {AMP: [15.0, 30.0], KPHI: [2e4, 2e5], PHI: [22.0, 34.0]}
    return {
        AMP: np.linspace(10.0, 40.0, n).tolist(),
        KPHI: np.geomspace(1e4, 2e6, n).tolist(),
        PHI: np.linspace(20.0, 40.0, n).tolist(),
    }


def stats(rows: list[dict], metric: str) -> dict:
    """min / max / mean / std / median of ``metric`` over the worlds that did not diverge."""
    v = np.array([r[metric] for r in rows if not r["diverged"] and r[metric] is not None], float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0}
    return {
        "n": int(v.size),
        "min": float(v.min()),
        "max": float(v.max()),
        "mean": float(v.mean()),
        "std": float(v.std()),
        "median": float(np.median(v)),
    }


def soil_sweep(
    quick: bool = True,
    out: str | None = "results",
    *,
    grid: dict[str, list[float]] | None = None,
    n: int = 16,
    sets: list[str] | None = None,
    chunk: int | None = None,
    progress: bool = True,
    command: str | None = None,
    node_law: str = "passive",
) -> dict:
    """Run the sweep; returns ``{"rows": [...], "summary": {...}}`` and, with ``out``, writes the
    CSV, the figures and the JSON summary there (the JSON last). node_law: the SCM per-node law
    (``terrain.scm.node_law``; see the module docstring for why the default is "passive")."""
    t0 = time.perf_counter()
    grid = grid or default_grid(quick, n)
    if set(grid) != set(NAMES):
        raise ValueError(f"grid: expected the names {NAMES}, got {sorted(grid)}")
    grid = {k: [float(x) for x in grid[k]] for k in NAMES}
    overrides = (QUICK_SETS if quick else FULL_SETS) + [f"terrain.scm.node_law={node_law}"]
    overrides += list(sets or [])
    simulation = make_simulation(load_config(CONFIG, overrides))
    spec = SweepSpec(grid=grid)
    rows, meta = run_sweep(
        simulation, spec.variations(), chunk=chunk, spec=spec, progress=progress,
        return_meta=True,
    )  # fmt: skip
    cfg = simulation.cfg
    summary = {
        "experiment": "soil_sweep",
        "quick": quick,
        "command": command,
        "config": CONFIG,
        "overrides": overrides,
        "grid": grid,
        "grid_shape": [len(grid[k]) for k in NAMES],
        "n_variants": len(rows),
        "n_diverged": int(sum(r["diverged"] for r in rows)),
        "divergence_reasons": sorted({r["divergence_reason"] for r in rows if r["diverged"]}),
        "gait": {
            "freq_hz": cfg.gait.resolved()[2],
            "amp_pitch_deg": cfg.gait.resolved()[0],
            "t_start_s": cfg.gait.t_settle + cfg.gait.t_ramp,
            "duration_s": cfg.sim.duration,
        },
        "metrics": {m: stats(rows, m) for m in STATS},
        "best": meta["best"],
        "sweep": {k: meta[k] for k in ("chunking", "devices", "n_devices", "steps_per_world",
                                       "run_time_s", "chunk_times_s", "world_steps_per_s")},
        "wall_time_s": time.perf_counter() - t0,
    }  # fmt: skip
    if out is not None:
        write_outputs(out, rows, summary)
    return {"rows": rows, "summary": summary}


def write_outputs(out: str, rows: list[dict], summary: dict) -> None:
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    write_csv(os.path.join(out, "soil_sweep.csv"), rows, list(NAMES))
    for metric, name, label in (
        ("displacement_per_cycle", "soil_sweep.png", "displacement per cycle (m)"),
        ("max_penetration", "soil_sweep_sinkage.png", "peak sinkage under a link (m)"),
    ):
        fig = plot_maps(rows, summary["grid"], metric, label)
        io.save_figure(fig, os.path.join(out, name))
        plt.close(fig)
    io.write_json(os.path.join(out, "soil_sweep.json"), summary)  # last: marks a complete run


def grid_array(rows: list[dict], grid: dict[str, list[float]], metric: str) -> np.ndarray:
    """(n_amp, n_kphi, n_phi) array of ``metric`` (NaN where diverged) from the rows."""
    shape = tuple(len(grid[k]) for k in NAMES)
    a = np.full(shape, np.nan)
    for r in rows:
        idx = tuple(int(np.argmin(np.abs(np.asarray(grid[k]) - r[k]))) for k in NAMES)
        if not r["diverged"] and r[metric] is not None:
            a[idx] = r[metric]
    return a


def plot_maps(rows, grid, metric, label):
    """One K_phi x phi heat map of ``metric`` per amplitude, shared colour scale; diverged worlds
    blank with a red cross."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if metric not in NUMERIC_METRICS:
        raise ValueError(f"metric {metric!r} is not one of {NUMERIC_METRICS}")
    a = grid_array(rows, grid, metric)
    amps, kphi, phi = (np.asarray(grid[k]) for k in NAMES)
    na = amps.size
    nc = int(np.ceil(np.sqrt(na)))
    nr = int(np.ceil(na / nc))
    fig, axes = plt.subplots(
        nr, nc, figsize=(3.6 * nc + 1.0, 3.0 * nr + 0.6), squeeze=False, layout="constrained"
    )
    ok = np.isfinite(a)
    vmin, vmax = (float(a[ok].min()), float(a[ok].max())) if ok.any() else (0.0, 1.0)
    im = None
    for i, ax in enumerate(axes.flat):
        if i >= na:
            ax.axis("off")
            continue
        im = ax.imshow(a[i].T, origin="lower", aspect="auto", cmap="viridis", vmin=vmin, vmax=vmax)
        bad = np.argwhere(~ok[i])
        if bad.size:
            ax.plot(bad[:, 0], bad[:, 1], "rx", ms=8)
        step_k = max(1, kphi.size // 4)
        step_p = max(1, phi.size // 4)
        ax.set_xticks(range(0, kphi.size, step_k), [f"{v:.2g}" for v in kphi[::step_k]], fontsize=7)
        ax.set_yticks(range(0, phi.size, step_p), [f"{v:.3g}" for v in phi[::step_p]], fontsize=7)
        ax.set_title(f"yaw amplitude {amps[i]:.3g}°", fontsize=9)
        if i % nc == 0:
            ax.set_ylabel("φ (deg)")
        if i // nc == nr - 1 or i + nc >= na:
            ax.set_xlabel("K_φ (N/m^(2+n))")
    fig.colorbar(im, ax=axes, label=label)
    n_bad = int(sum(r["diverged"] for r in rows))
    fig.suptitle(f"SCM seed sand: {label}, {len(rows)} variants, {n_bad} flagged", fontsize=10)
    return fig


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="CPU: 2x2x2 variants, tiny grid, 4.5 s")
    ap.add_argument("--out", default="results", help="output directory (default results/)")
    ap.add_argument("--n", type=int, default=16, help="points per axis in full mode (default 16)")
    ap.add_argument("--chunk", type=int, default=None, help="worlds per compiled call")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="extra config override (repeatable)")  # fmt: skip
    ap.add_argument("--node-law", choices=("passive", "chrono"), default="passive",
                    help="SCM per-node law (default passive; chrono is an energy source on "
                         "the stiff end of the K_phi range with seed sand's K)")  # fmt: skip
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if a.n < 1:
        ap.error("--n must be >= 1")
    argv = sys.argv[1:] if argv is None else list(argv)
    cmd = "python experiments/soil_sweep.py " + " ".join(shlex.quote(x) for x in argv)
    res = soil_sweep(
        a.quick, a.out, n=a.n, sets=a.set, chunk=a.chunk, progress=not a.no_progress,
        command=cmd.strip(), node_law=a.node_law,
    )  # fmt: skip
    s = res["summary"]
    d = s["metrics"]["displacement_per_cycle"]
    print(f"{s['n_variants']} variants ({s['n_diverged']} flagged) in {s['wall_time_s']:.1f} s")
    if d.get("n"):
        print(f"displacement per cycle: {d['min']:.3f} .. {d['max']:.3f} m (mean {d['mean']:.3f})")
    for r in res["rows"][:16]:
        print(
            f"  amp {r[AMP]:5.1f}°  K_phi {r[KPHI]:9.3g}  phi {r[PHI]:4.1f}°  "
            f"Δ/cycle {r['displacement_per_cycle'] or float('nan'):.3f} m  "
            f"heading {r['heading_deg']:5.1f}°  sinkage {r['max_penetration'] * 1e3:5.1f} mm"
            + ("  FLAGGED: " + r["divergence_reason"] if r["diverged"] else "")
        )
    print(f"wrote {a.out}/soil_sweep.csv, .json and figures")


if __name__ == "__main__":
    main()

"""Tumbling (docs/model.md §6, findings R6/R7): the seed's equivalent wheel (r 0.20 m, 6 kg,
prescribed ω = π/4 rad/s) down a 24° slope on (a) rigid ground with the seed's law (μ = 0.6 > tan
24°), (b) an over-damped compliant ground and (c) the DEM granular bed (``dem``; quick: the
~230-clump CPU bed of configs/tumble_dem_cpu.yaml, full: the seed's bed, configs/tumble_dem.yaml);
and COBRA's closed 12-link ring, the body the seed tumbled, on (d) the same rigid ground
(``ring_rigid``) and (e) the DEM bed (``ring_dem``; quick: the 38-clump CPU bed of
configs/tumble_ring_dem_cpu.yaml, full: the seed's bed, configs/tumble_ring_dem.yaml). Every run
is the one tumbler of cobrax/tumbling.py: the same body on every ground, with one config and one
summary (the wheel is a fine ring of 36 capsules with the wheel's perimeter).

    python experiments/tumbling_terrains.py --quick   # CPU, ~1 min: 4 s rigid/compliant, tiny bed
    python experiments/tumbling_terrains.py           # full (GPU for the DEM): 14 s, seed bed
    python experiments/tumbling_terrains.py --terrains dem --max-wall 500   # resumable pieces
    python experiments/tumbling_terrains.py --terrains ring_rigid,ring_dem --max-wall 480

Writes ``OUT/tumbling.json`` (per terrain: distance descended, mean down-slope speed, mean and
peak normal force, mean friction force, CoM-height oscillation amplitude, fraction of time with
lost support, parameters) and figures ``OUT/tumbling_distance.png``, ``tumbling_com_height.png``,
``tumbling_forces.png``. The runs' own outputs (CSV/NPZ logs, summaries) go under
``OUT/tumbling_runs/<terrain>/``.

Common footing for the force statistics: DEM forces are means over a frame (5 ms here: the DEM
configs log at 200 Hz), so the rigid and compliant forces, logged at 1 kHz, are block-averaged
over the same 5 ms windows before peaks and loss of support are taken. Statistics skip the start-up
transient (the first ``t_skip`` s of the drive). Loss of support: a window whose mean normal
force is below 1 % of m g cos θ.

Over-damped compliant ground (the seed gives no values): k_n = 300 N/m, d_n = 150 N·s/m per link
(36 links), k_t = 3e3 N/m, d_t = 300 N·s/m, μ = 0.6 (as rigid, so only compliance and damping
differ), law as written (implicit: false) at dt = 2.5e-4 s (explicit damping is stable there).
The script linearises the wheel's normal force about its static sinkage on this ground (≈ 3.7 cm)
and reports the damping ratio ζ = D/(2√(K m)) of the wheel's vertical mode (≈ 4.7: over-damped).
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402

import cobrax  # noqa: E402,F401
from cobrax import io  # noqa: E402
from cobrax.config import safe_load  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
SLOPE_DEG = 24.0
MASS = 6.0
WINDOW = 0.005  # s, common averaging window (the DEM frame)
TERRAINS = ("rigid", "compliant", "dem", "ring_rigid", "ring_dem")
RING = {"kind": "ring", "n_links": 12, "link_radius": 0.04, "length": 1.7, "mass": MASS}
LOST_FRACTION = 0.01  # lost support: window-mean normal force < 1 % of m g cos(slope)

COMPLIANT_OVERDAMPED = {"k_n": 300.0, "d_n": 150.0, "k_t": 3.0e3, "d_t": 300.0, "mu": 0.6,
                        "alpha": 20.0, "eps_v": 1.0e-3, "implicit": False}  # fmt: skip
COMPLIANT_DT = 2.5e-4


def settings(quick: bool) -> dict:
    return {
        "quick": quick,
        "duration": 4.0 if quick else 14.0,  # rigid / compliant
        "dem_duration": 0.8 if quick else 14.0,
        "t_skip": 0.2 if quick else 1.0,
    }


def _load(path):
    with open(os.path.join(ROOT, path)) as f:
        return safe_load(f)


def rigid_raw(duration: float) -> dict:
    raw = _load("configs/tumble_rigid.yaml")
    raw["sim"] = {"duration": duration, "dt": 1.0e-3, "log_rate": 1000}
    raw["output"] = {"plot": False}
    return raw


def compliant_raw(duration: float) -> dict:
    raw = rigid_raw(duration)
    raw["name"] = "tumble_compliant_overdamped"
    raw["terrain"] = {"model": "compliant", "compliant": dict(COMPLIANT_OVERDAMPED)}
    raw["sim"] = {"duration": duration, "dt": COMPLIANT_DT, "log_rate": 1000}
    return raw


def ring_rigid_raw(duration: float) -> dict:
    raw = rigid_raw(duration)
    raw.update(name="tumble_ring_rigid", body=dict(RING), motion={"lock_lateral": False})
    return raw


def dem_raw(body: str, quick: bool, duration: float, out: str) -> dict:
    """The DEM config of ``body`` (wheel | ring): quick, its small CPU bed; full, the seed's bed
    (one settled bed for both bodies, kept beside the runs so that the run directory alone
    resumes elsewhere)."""
    name = {"wheel": "tumble_dem", "ring": "tumble_ring_dem"}[body]
    raw = _load(f"configs/{name}_cpu.yaml" if quick else f"configs/{name}.yaml")
    bed = f"{body}_dem_quick_bed.npz" if quick else "dem_bed.npz"
    raw["terrain"]["dem"]["bed"]["cache"] = os.path.join(out, "tumbling_runs", bed)
    raw["sim"] = dict(raw["sim"], duration=duration)
    raw["output"] = {"plot": False}
    return raw


def vertical_damping_ratio(raw: dict) -> dict:
    """Static sinkage δ_s of the wheel (no spin) on the ground of ``raw`` under m g cos θ, and the
    linearised stiffness K = dF_n/dδ, damping D = dF_n/dδ̇ and ratio ζ = D / (2√(K m)) there."""
    import jax
    import jax.numpy as jnp

    from cobrax.config import from_dict
    from cobrax.tumbling import TumbleConfig, make_tumbler

    cfg = from_dict(TumbleConfig, raw, "")
    tum, params, st, frame = make_tumbler(cfg)
    n = jnp.asarray(frame["normal"], st.p.dtype)
    step = jax.jit(tum.step)

    def fn(delta, rate):
        s = st._replace(p=st.p - delta * n, v=-rate * n, omega=jnp.zeros_like(st.omega))
        return float(step(params, s)[1][1] @ n)

    weight = MASS * cfg.sim.gravity * np.cos(np.deg2rad(cfg.slope_deg))
    lo, hi = 0.0, 0.9 * cfg.body.radius
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if fn(mid, 0.0) < weight else (lo, mid)
    d, e, r = 0.5 * (lo + hi), 2e-4, 1e-2
    K = (fn(d + e, 0.0) - fn(d - e, 0.0)) / (2 * e)
    D = (fn(d, r) - fn(d, -r)) / (2 * r)
    return {"static_sinkage": d, "K": K, "D": D, "zeta": D / (2 * np.sqrt(K * MASS))}


def _blocks(x, n):
    m = len(x) // n
    return x[: m * n].reshape(m, n, *x.shape[1:]).mean(1)


def metrics(t, dist, height, fn, ft, t_skip, window_dt, contacts=None) -> dict:
    """Statistics of one drive (t ≥ 0 from the start of the prescribed spin): ``dist`` down-slope,
    ``height`` CoM height along the slope normal, ``fn``/``ft`` the ground force's normal and
    down-slope components, all sampled every ``window_dt`` (window means for forces)."""
    keep = t >= t_skip
    h = height[keep]
    w = max(1, int(round(0.25 / window_dt)))  # detrend with a 0.25 s centred moving average
    pad = np.pad(h, (w // 2, w - 1 - w // 2), mode="edge")
    resid = h - np.convolve(pad, np.ones(w) / w, mode="valid")
    weight = MASS * 9.81 * np.cos(np.deg2rad(SLOPE_DEG))
    duration = float(t[-1])
    out = {
        "duration": duration,
        "distance_descended": float(dist[-1]),
        "mean_downslope_speed": float(dist[-1] / duration),
        "mean_normal_force": float(np.mean(fn[keep])),
        "peak_normal_force": float(np.max(fn[keep])),
        "mean_friction_force": float(np.mean(ft[keep])),
        "com_height_oscillation": float(0.5 * np.subtract(*np.percentile(resid, [95, 5]))),
        "com_height_range": float(np.ptp(h)),
        "support_lost_fraction": float(np.mean(fn[keep] < LOST_FRACTION * weight)),
        "force_window_s": window_dt,
        "t_skip": t_skip,
    }
    if contacts is not None:
        out["no_grain_contact_fraction"] = float(np.mean(contacts[keep] == 0))
    return out


def run_ground(raw: dict, out_dir: str, t_skip: float) -> dict:
    """Rigid or compliant incline through cobrax.tumbling; forces block-averaged to WINDOW."""
    from cobrax.tumbling import run_rigid_tumble

    summary = run_rigid_tumble(raw, out_dir, progress=False)
    rec = io.load_npz(os.path.join(out_dir, "tumble.npz"))
    a = np.deg2rad(SLOPE_DEG)
    down, nrm = np.array([np.cos(a), 0, -np.sin(a)]), np.array([np.sin(a), 0, np.cos(a)])
    dt_log = float(rec["t"][1] - rec["t"][0])
    nb = max(1, int(round(WINDOW / dt_log)))
    p, F = rec["p"], rec["force"]
    t = rec["t"]  # state at t_k; force over the step that follows it
    dist = (p - p[0]) @ down
    tb = _blocks(t, nb)
    m = metrics(
        tb, _blocks(dist, nb), _blocks((p - p[0]) @ nrm, nb), _blocks(F @ nrm, nb),
        _blocks(F @ down, nb), t_skip, nb * dt_log,
    )  # fmt: skip
    m["distance_descended"] = summary["descent_distance"]  # exact end of the run
    m["mean_downslope_speed"] = summary["descent_distance"] / summary["duration"]
    m["duration"] = summary["duration"]
    m["peak_normal_force_1kHz"] = float(np.max((F @ nrm)[t >= t_skip]))
    m["no_slip_distance"] = summary["no_slip_distance"]
    m["diverged"] = summary["diverged"]
    series = {"t": t, "distance": dist, "height": (p - p[0]) @ nrm, "tb": tb,
              "fn": _blocks(F @ nrm, nb), "ft": _blocks(F @ down, nb)}  # fmt: skip
    return m, series


class Unfinished(Exception):
    """The DEM run stopped at its wall-clock budget; rerunning the same command resumes it."""


def run_dem(raw: dict, out_dir: str, t_skip: float, max_wall_s=None) -> dict:
    """A body on the DEM bed through cobrax.tumbling (flat bed, tilted gravity: down-slope +x,
    normal +z); its forces are already means over a log interval."""
    from cobrax.tumbling import run_tumble

    summary = run_tumble(raw, out_dir, progress=False, max_wall_s=max_wall_s)
    if not summary["complete"]:
        raise Unfinished(
            f"{raw['body']['kind']} DEM run stopped after {summary['frames']} frames "
            f"({summary['wall_time_total_s']:.0f} s of wall so far) by --max-wall; its checkpoint "
            f"is in {out_dir}: rerun the same command to resume"
        )
    rec = io.load_npz(os.path.join(out_dir, "tumble.npz"))
    drive = rec["t"] >= -1e-9
    t, p, F = rec["t"][drive], rec["p"][drive], rec["force"][drive]
    dt_log = float(t[1] - t[0]) if len(t) > 1 else 0.0
    m = metrics(t, p[:, 0] - p[0, 0], p[:, 2] - p[0, 2], F[:, 2], F[:, 0], t_skip, dt_log)
    m.update(
        distance_descended=summary["descent_distance"],
        mean_downslope_speed=summary["descent_distance"] / summary["duration"],
        duration=summary["duration"],
        no_slip_distance=summary["no_slip_distance"],
        lateral_drift=summary["lateral_drift"],
        max_penetration=summary["max_penetration"],
        diverged=summary["diverged"],
        ended=summary["ended"],
        n_clumps=summary["dem"]["n_clumps"],
        run={k: summary[k] for k in ("frames", "wall_time_total_s", "jax_backend")},
    )
    series = {"t": t, "distance": p[:, 0] - p[0, 0], "height": p[:, 2] - p[0, 2], "tb": t,
              "fn": F[:, 2], "ft": F[:, 0]}  # fmt: skip
    return m, series


def run_all(quick: bool, out: str, terrains=TERRAINS, max_wall_s=None, dem_duration=None):
    """Run ``terrains``; ``dem_duration`` (s of drive) overrides the DEM run's length of
    :func:`settings`."""
    s = settings(quick)
    if dem_duration is not None:
        s["dem_duration"] = float(dem_duration)
    runs = os.path.join(out, "tumbling_runs")
    results, series = {"settings": s}, {}
    omega_r = np.pi / 4 * 0.2
    if "rigid" in terrains:
        raw = rigid_raw(s["duration"])
        m, series["rigid"] = run_ground(raw, os.path.join(runs, "rigid"), s["t_skip"])
        m["parameters"] = {"law": "rigid (seed Simscape, docs/model.md §3)",
                           **raw["terrain"]["rigid"], "dt": raw["sim"]["dt"]}  # fmt: skip
        results["rigid"] = m
    if "compliant" in terrains:
        raw = compliant_raw(s["duration"])
        m, series["compliant"] = run_ground(raw, os.path.join(runs, "compliant"), s["t_skip"])
        m["parameters"] = {
            "law": "compliant (docs/model.md §4), over-damped",
            **COMPLIANT_OVERDAMPED,
            "dt": COMPLIANT_DT,
            "vertical_mode": vertical_damping_ratio(raw),
        }
        results["compliant"] = m
    if "dem" in terrains:
        raw = dem_raw("wheel", quick, s["dem_duration"], out)
        m, series["dem"] = run_dem(raw, os.path.join(runs, "dem"), s["t_skip"], max_wall_s)
        m["parameters"] = {"config": raw}
        results["dem"] = m
    if "ring_rigid" in terrains:
        raw = ring_rigid_raw(s["duration"])
        m, series["ring_rigid"] = run_ground(raw, os.path.join(runs, "ring_rigid"), s["t_skip"])
        m["parameters"] = {"law": "rigid (seed Simscape)", **raw["terrain"]["rigid"],
                           "body": RING}  # fmt: skip
        results["ring_rigid"] = m
    if "ring_dem" in terrains:
        raw = dem_raw("ring", quick, s["dem_duration"], out)
        m, series["ring_dem"] = run_dem(
            raw, os.path.join(runs, "ring_dem"), s["t_skip"], max_wall_s
        )
        m["parameters"] = {"config": raw}
        results["ring_dem"] = m
    for name in TERRAINS:
        if name in results:
            r = results[name]
            if name.startswith("ring") or name == "dem":  # against the body's no-slip ω r_roll t
                r["slip_vs_omega_r"] = 1 - r["distance_descended"] / r["no_slip_distance"]
            else:
                r["slip_vs_omega_r"] = 1 - r["mean_downslope_speed"] / omega_r
    results["orderings"] = orderings(results)
    return results, series


def orderings(r: dict) -> dict:
    """The seed's R6/R7 orderings, evaluated (not asserted) on these runs."""
    o = {}
    sp = {k: r[k]["mean_downslope_speed"] for k in TERRAINS if k in r}
    if "rigid" in sp:
        o["rigid_speed_over_omega_r"] = sp["rigid"] / (np.pi / 4 * 0.2)
    if {"rigid", "compliant"} <= set(sp):
        o["R6_rigid_faster_than_compliant"] = bool(sp["rigid"] > sp["compliant"])
    if {"rigid", "dem"} <= set(sp):
        o["R6_rigid_faster_than_dem"] = bool(sp["rigid"] > sp["dem"])
    if {"dem", "compliant"} <= set(sp):
        o["R6_dem_faster_than_compliant"] = bool(sp["dem"] > sp["compliant"])
    if {"rigid", "dem"} <= set(r):
        o["R7_dem_peak_normal_lower_than_rigid"] = bool(
            r["dem"]["peak_normal_force"] < r["rigid"]["peak_normal_force"]
        )
        o["R7_dem_com_oscillates_more_than_rigid"] = bool(
            r["dem"]["com_height_oscillation"] > r["rigid"]["com_height_oscillation"]
        )
        o["R7_dem_loses_support"] = bool(r["dem"]["support_lost_fraction"] > 0)
    if {"ring_rigid", "ring_dem"} <= set(r):
        o["ring_rigid_faster_than_ring_dem"] = bool(
            r["ring_rigid"]["mean_downslope_speed"] > r["ring_dem"]["mean_downslope_speed"]
        )
        o["ring_dem_peak_normal_lower_than_ring_rigid"] = bool(
            r["ring_dem"]["peak_normal_force"] < r["ring_rigid"]["peak_normal_force"]
        )
        o["ring_dem_com_oscillates_more_than_ring_rigid"] = bool(
            r["ring_dem"]["com_height_oscillation"] > r["ring_rigid"]["com_height_oscillation"]
        )
        o["ring_dem_loses_support"] = bool(r["ring_dem"]["support_lost_fraction"] > 0)
    return o


def plot(out: str, series: dict, results: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    omega_r = np.pi / 4 * 0.2
    fig, ax = plt.subplots(figsize=(7, 4.5))
    tmax = max(s["t"][-1] for s in series.values())
    ax.plot([0, tmax], [0, omega_r * tmax], "k--", lw=0.8, label="ω r t")
    for name, s in series.items():
        ax.plot(s["t"], s["distance"], label=name)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("down-slope distance (m)")
    ax.set_title(f"wheel and ring on a {SLOPE_DEG:g}° slope, ω = π/4 rad/s")
    ax.legend()
    fig.tight_layout()
    io.save_figure(fig, os.path.join(out, "tumbling_distance.png"))
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, s in series.items():
        ax.plot(s["t"], 1e3 * s["height"], label=name, lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("CoM height along the slope normal (mm, from start)")
    ax.legend()
    fig.tight_layout()
    io.save_figure(fig, os.path.join(out, "tumbling_com_height.png"))
    plt.close(fig)
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for name, s in series.items():
        ax[0].plot(s["tb"], s["fn"], label=name, lw=0.8)
        ax[1].plot(s["tb"], s["ft"], label=name, lw=0.8)
    ax[0].set_ylabel("normal force (N)")
    ax[1].set_ylabel("friction force, down-slope (N)")
    ax[1].set_xlabel("t (s)")
    ax[0].set_title(f"ground force on the wheel ({1e3 * WINDOW:g} ms means)")
    ax[0].legend()
    fig.tight_layout()
    io.save_figure(fig, os.path.join(out, "tumbling_forces.png"))
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="results")
    ap.add_argument("--terrains", default=",".join(TERRAINS))
    ap.add_argument("--max-wall", type=float, default=None, metavar="S",
                    help="stop the DEM run after S s of wall time with a checkpoint (exit code "
                         "3); rerun the same command to resume it")  # fmt: skip
    a = ap.parse_args()
    terrains = tuple(a.terrains.split(","))
    unknown = set(terrains) - set(TERRAINS)
    if unknown:
        ap.error(f"--terrains: unknown {sorted(unknown)} (allowed: {', '.join(TERRAINS)})")
    if a.max_wall is not None and not a.max_wall > 0:
        ap.error(f"--max-wall must be > 0 (got {a.max_wall})")
    os.makedirs(a.out, exist_ok=True)
    try:
        results, series = run_all(a.quick, a.out, terrains, a.max_wall)
    except Unfinished as e:
        print(e)
        sys.exit(3)
    io.write_json(os.path.join(a.out, "tumbling.json"), results)
    plot(a.out, series, results)
    for name in TERRAINS:
        if name in results:
            r = results[name]
            osc = 1e3 * r["com_height_oscillation"]
            print(
                f"{name:9s} {r['distance_descended']:.3f} m in {r['duration']:.1f} s "
                f"({r['mean_downslope_speed']:.4f} m/s), F_n mean {r['mean_normal_force']:.1f} "
                f"peak {r['peak_normal_force']:.1f} N, CoM osc {osc:.2f} mm, "
                f"lost {r['support_lost_fraction']:.3f}"
            )
    print(results["orderings"])
    print(f"wrote {a.out}/tumbling.json and figures")


if __name__ == "__main__":
    main()

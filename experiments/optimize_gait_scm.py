"""Gait optimisation on SCM seed sand by analytic gradients through the differentiable rollout.

    python experiments/optimize_gait_scm.py --mode quick    # smoke: 3 x 3 m, 1 cycle, 3 steps
    python experiments/optimize_gait_scm.py --mode medium   # CPU: 3 x 3 m, 2 cycles, 6 steps
    python experiments/optimize_gait_scm.py --mode full     # GPU: 9 x 8 m, 4 cycles, 40 steps

Loss = −(COM displacement along the heading per gait cycle) over the first ``train_cycles`` whole
cycles after the settle + ramp (end of the window from the gait's own frequency). The gradient is
by default that of the Gaussian-smoothed loss (``--gradient smoothed``: ``--pairs`` antithetic
perturbations of scale ``--sigma`` in z, forward rollouts in one vmapped batch), because the exact
reverse-mode gradient (``--gradient analytic``) of this SCM loss is dominated by its small-scale
roughness (README, "Exact is not the same as useful"; ``fd_check_gait_scm.py``). optax adam on
unbounded parameters z with gait = GaitBounds.to_gait(tanh(z)): amplitudes, frequency, phase step
and per-joint offsets inside :data:`BOUNDS`, whose amplitude and frequency ranges contain both
seed gaits (Gait 1 = 40°/20°/0.4 Hz, Gait 2 = 60°/30°/0.3 Hz) and go no higher than their maxima.
Starts from Gait 1. Analytic-gradient rollouts are rematerialised per log interval
(``jax.checkpoint``).

Gait 1, Gait 2 and the optimised gait are then evaluated by one vmapped forward rollout of the same
simulator (same grid, dt, settle and ramp) on a longer horizon of ``eval_cycles`` whole cycles of
each gait; the table reports the mean displacement per cycle over those cycles, over the training
window only, and every cycle's displacement (a transient lunge shows up as a first cycle unlike
the others).

Writes to ``--out``: ``ckpt/`` (orbax checkpoints after every step; a rerun resumes from the
latest unless ``--fresh``), ``learning_curve.png``, ``optimized_gait.yaml`` (a ``gait:``
section), ``optimized_scm.yaml`` (the full config at the training horizon: ``python -m cobrax
simulate OUT/optimized_scm.yaml`` replays it, and ``--check-replay`` runs exactly that command and
compares its displacement per cycle with the optimiser's), ``optimized_scm_eval.yaml`` (the same
at the evaluation horizon) and ``gait_opt.json`` (history, table, bounds, timings).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import cobrax  # noqa: E402,F401  (XLA CPU flags before JAX starts)

# isort: split
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402

from cobrax import io  # noqa: E402
from cobrax import rollout as ro  # noqa: E402
from cobrax.config import apply_overrides, load_config, safe_load  # noqa: E402
from cobrax.gait_opt import (  # noqa: E402
    GaitBounds,
    gait_to_yaml_dict,
    make_gait_optimizer,
)
from cobrax.simulate import make_simulation  # noqa: E402

CONFIG = "configs/sidewinding_scm.yaml"
# Amplitude and frequency ranges: the box spanned by zero-ish amplitudes up to the larger seed
# (Gait 2: 60°, 30°) and the two seed frequencies; Gait 1 and Gait 2 both lie inside.
BOUNDS = GaitBounds(
    amp_pitch_deg=(20.0, 60.0),
    amp_yaw_deg=(10.0, 30.0),
    phase_step_deg=(0.0, 90.0),
    freq=(0.3, 0.4),
    offsets_deg=(-15.0, 15.0),
)
SEEDS = {"gait1": (40.0, 20.0, 0.4), "gait2": (60.0, 30.0, 0.3)}  # pitch°, yaw°, Hz
SLIP_EPS = 0.01  # m/s; 0 = Chrono's exact shear direction, whose gradients explode after ~1 s
_SCM = (
    "terrain.scm={{soil: seed_sand, size: [{sx}, {sy}], center: [0.85, {cy}], spacing: 0.02, "
    "window: auto, bulldozing: {{enabled: true, erosion_angle: 25.0, flow_factor: 1.0, "
    "iterations: 2, rings: 3}}}}"
)
# Training grid 3 x 3 m (CPU cost). The evaluation runs longer, and a fast gait leaves that grid,
# so it uses 4 x 5 m with the same node positions (origin (-1.15, -0.6) vs (-0.65, -0.6), whole
# nodes apart): the same dynamics while the robot is on the smaller grid, up to float32 rounding
# (measured: the seed gaits' displacement per cycle agrees to 3e-4 m between the two grids).
SCM_SMALL = _SCM.format(sx=3.0, sy=3.0, cy=0.9)
SCM_SMALL_EVAL = _SCM.format(sx=4.0, sy=5.0, cy=1.9)
MODES = {
    "quick": dict(small=True, t_settle=0.25, t_ramp=0.25, train_cycles=1, eval_cycles=1, steps=3),
    "medium": dict(small=True, t_settle=0.25, t_ramp=0.25, train_cycles=2, eval_cycles=3, steps=6),
    "full": dict(small=False, t_settle=1.0, t_ramp=0.5, train_cycles=4, eval_cycles=6, steps=40),
}


def overrides(m: dict, cycles: int, evaluation: bool = False) -> list[str]:
    """Config overrides for a rollout long enough for ``cycles`` whole cycles of the slowest
    gait inside the bounds (plus two log samples)."""
    t_start = m["t_settle"] + m["t_ramp"]
    duration = round(t_start + cycles / BOUNDS.freq[0] + 0.02, 3)
    o = [
        f"sim.duration={duration}",
        "sim.log_rate=100",
        f"gait.t_settle={m['t_settle']}",
        f"gait.t_ramp={m['t_ramp']}",
        "gait.freq=0.4",
        "output.plot=false",
    ]
    # bounded rollout tangents over several seconds (cobrax.soil.scm: shear direction)
    grid = [SCM_SMALL_EVAL if evaluation else SCM_SMALL] if m["small"] else []
    return o + grid + [f"terrain.scm.slip_eps={SLIP_EPS}"]


def seed_gait(base, name: str):
    p, y, f = SEEDS[name]
    c = lambda x: jnp.asarray(x, base.freq.dtype)
    return base._replace(amp_pitch=c(np.deg2rad(p)), amp_yaw=c(np.deg2rad(y)), freq=c(f))


def cycle_positions(t, com, freq, heading_deg: float, t_start: float, dt_log: float, n: int):
    """COM position along the heading at the start of the window and after each of ``n`` whole
    cycles (n + 1,), and the cycles actually spanned by each boundary (n + 1,); the same index
    rule as :func:`cobrax.gait_opt.displacement_per_cycle` (works on jax or numpy arrays)."""
    xp = jnp if isinstance(com, jax.Array) else np
    n_log = com.shape[0]
    i0 = min(int(round(t_start / dt_log)), n_log - 2)
    k = xp.arange(n + 1)
    idx = i0 + xp.round(k / (freq * dt_log)).astype(xp.int32)
    idx = xp.clip(idx, i0, n_log - 1)
    h = np.deg2rad(heading_deg)
    pos = com[idx, 0] * np.cos(h) + com[idx, 1] * np.sin(h)
    return pos, freq * (t[idx] - t[i0])


def compare(s, gaits: dict, heading_deg: float, t_start: float, train_cycles: int, n: int):
    """One vmapped forward rollout of the same simulator for all gaits; per gait the displacement
    of each of ``n`` whole cycles after ``t_start``, means over all n and over the first
    ``train_cycles``, speed, mean mechanical power over the window, finiteness and whether the
    links stayed on the SCM grid."""
    names = list(gaits)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *gaits.values())
    dt_log = s.model.dt * s.model.log_every
    i0 = min(int(round(t_start / dt_log)), s.model.n_log - 2)

    def one(g):
        p = s.params._replace(gait=g, table=None)
        _, log = ro.rollout(s.model, p, ro.init(s.model, p, s.qpos0), False)
        pos, cyc = cycle_positions(log.t, log.com, g.freq, heading_deg, t_start, dt_log, n)
        power = jnp.mean(jnp.sum(jnp.abs(log.torque * log.qd), -1)[i0:])
        xy = log.xpos[..., :2]
        return pos, cyc, power, jnp.isfinite(log.com).all(), xy.min((0, 1)), xy.max((0, 1))

    pos, cyc, p, ok, lo, hi = jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(stacked))
    sc = s.cfg.terrain.scm
    margin = 0.5 * s.model.ground.window * sc.spacing  # a link's window must stay on the grid
    g_lo = np.asarray(sc.center) - 0.5 * np.asarray(sc.size) + margin
    g_hi = np.asarray(sc.center) + 0.5 * np.asarray(sc.size) - margin
    out = {}
    for i, name in enumerate(names):
        f = float(stacked.freq[i])
        per = np.diff(pos[i]) / np.diff(cyc[i])
        tr = (pos[i][train_cycles] - pos[i][0]) / cyc[i][train_cycles]
        d = (pos[i][-1] - pos[i][0]) / cyc[i][-1]
        out[name] = {
            "freq_hz": f,
            "disp_per_cycle_m": float(d),
            "disp_per_cycle_train_window_m": float(tr),
            "per_cycle_m": [float(x) for x in per],
            "speed_m_s": float(d * f),
            "power_W": float(p[i]),
            "finite": bool(ok[i]),
            "on_grid": bool(np.all(lo[i] >= g_lo) and np.all(hi[i] <= g_hi)),
        }
    return out


# ----------------------------------------------------------------------------- checkpoints


def _ckpt_manager(path: str):
    import orbax.checkpoint as ocp

    opts = ocp.CheckpointManagerOptions(max_to_keep=2, create=True)
    return ocp, ocp.CheckpointManager(os.path.abspath(path), options=opts)


def save_ckpt(ocp, mngr, step: int, state, best_z, best_loss: float, meta: dict):
    leaves = jax.tree.leaves(state)
    tree = {
        "leaves": {str(i): np.asarray(x) for i, x in enumerate(leaves)},
        "best_z": np.asarray(best_z),
        "best_loss": np.asarray(best_loss),
    }
    mngr.save(
        step,
        args=ocp.args.Composite(state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)),
    )
    mngr.wait_until_finished()


def restore_ckpt(ocp, mngr, state0):
    """(state, best_z, best_loss, meta) from the latest checkpoint, or None."""
    step = mngr.latest_step()
    if step is None:
        return None
    leaves, treedef = jax.tree.flatten(state0)
    abstract = {
        "leaves": {str(i): np.asarray(x) for i, x in enumerate(leaves)},
        "best_z": np.asarray(state0.z),
        "best_loss": np.asarray(0.0, np.float32),
    }
    r = mngr.restore(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
        ),
    )
    t = r["state"]
    state = jax.tree.unflatten(
        treedef, [jnp.asarray(t["leaves"][str(i)]) for i in range(len(leaves))]
    )
    return state, jnp.asarray(t["best_z"]), float(t["best_loss"]), r["meta"]


def plot_learning_curve(path: str, hist: list, table: dict, mode: str, n: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    k = [h["step"] for h in hist]
    ax.plot(k, [-h["loss"] for h in hist], "o-", label="optimiser (gait before each update)")
    for name, ls in (("gait1", "--"), ("gait2", ":")):
        if name in table:
            v = table[name]["disp_per_cycle_train_window_m"]
            ax.axhline(v, ls=ls, c="k", lw=1, label=f"{name} ({table[name]['freq_hz']:g} Hz)")
    ax.set_xlabel("adam step")
    ax.set_ylabel(f"COM displacement per cycle (m), first {n} cycle(s)")
    ax.set_title(f"gait optimisation on SCM seed sand ({mode})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def write_config(path: str, ov: list[str], gsec: dict, name: str, out_dir: str):
    with open(CONFIG) as f:
        raw = apply_overrides(safe_load(f), ov)
    raw["gait"] = gsec
    raw["name"] = name
    raw.setdefault("output", {})["dir"] = out_dir
    with open(path, "w") as f:
        yaml.safe_dump(raw, f, sort_keys=False)


def check_replay(cpath: str, out_dir: str, heading_deg: float, t_start: float, n: int, freq):
    """Run ``python -m cobrax simulate cpath`` and measure its displacement per cycle with the
    optimiser's rule from the written rollout.npz."""
    env = dict(os.environ)
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, "-m", "cobrax", "simulate", cpath, "--out", out_dir]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, cwd=root)
    wall = time.perf_counter() - t0
    z = io.load_npz(os.path.join(out_dir, "rollout.npz"))
    dt_log = float(z["t"][1] - z["t"][0])
    pos, cyc = cycle_positions(z["t"], z["com"], freq, heading_deg, t_start, dt_log, n)
    return float((pos[-1] - pos[0]) / cyc[-1]), wall, " ".join(["python", "-m"] + cmd[2:])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--mode", choices=list(MODES), default="full")
    ap.add_argument("--quick", action="store_true", help="same as --mode quick")
    ap.add_argument("--steps", type=int, default=None, help="total adam steps (mode default)")
    ap.add_argument("--lr", type=float, default=0.1)
    ap.add_argument(
        "--gradient",
        choices=["analytic", "smoothed"],
        default="smoothed",
        help="exact reverse mode, or the gradient of the Gaussian-smoothed loss (forward "
        "rollouts only; the SCM loss is jagged on small scales, see the module docstring)",
    )
    ap.add_argument("--sigma", type=float, default=0.1, help="smoothing scale in z space")
    ap.add_argument("--pairs", type=int, default=8, help="antithetic pairs per smoothed step")
    ap.add_argument("--heading-deg", type=float, default=90.0, help="degrees from +x")
    ap.add_argument("--out", default="runs/gait_opt_scm")
    ap.add_argument("--fresh", action="store_true", help="ignore existing checkpoints")
    ap.add_argument(
        "--extra-gait",
        action="append",
        default=[],
        metavar="NAME=YAML",
        help="also evaluate the gait: section of YAML (e.g. an earlier run's optimized_gait.yaml)",
    )
    ap.add_argument(
        "--jax-cache",
        default="runs/.jax_cache",
        help="persistent compilation cache ('' = off): a resumed run skips the minutes of compile",
    )
    ap.add_argument(
        "--check-replay",
        action="store_true",
        help="run `python -m cobrax simulate OUT/optimized_scm.yaml` and compare",
    )
    a = ap.parse_args()
    mode = "quick" if a.quick else a.mode
    if a.jax_cache:
        jax.config.update("jax_compilation_cache_dir", os.path.abspath(a.jax_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 5.0)
    m = MODES[mode]
    steps = a.steps or m["steps"]
    t_start = m["t_settle"] + m["t_ramp"]
    n_tr, n_ev = m["train_cycles"], m["eval_cycles"]
    ov = overrides(m, n_tr)
    s = make_simulation(load_config(CONFIG, ov))
    print(f"SCM seed sand ({mode}), {s.model.n_steps} steps/rollout, bounds {BOUNDS}", flush=True)
    os.makedirs(a.out, exist_ok=True)
    T0 = time.perf_counter()

    init, train_step, to_gait = make_gait_optimizer(
        s, BOUNDS, a.heading_deg, t_start, a.lr, n_cycles=n_tr,
        gradient=a.gradient, sigma=a.sigma, pairs=a.pairs,
    )  # fmt: skip
    state = init(seed_gait(s.params.gait, "gait1"))
    ts = jax.jit(train_step)
    meta = {
        "mode": mode,
        "lr": a.lr,
        "gradient": a.gradient,
        "sigma": a.sigma if a.gradient == "smoothed" else None,
        "pairs": a.pairs if a.gradient == "smoothed" else None,
        "heading_deg": a.heading_deg,
        "overrides": ov,
        "bounds": {k: list(v) for k, v in BOUNDS.__dict__.items()},
    }
    ocp, mngr = _ckpt_manager(os.path.join(a.out, "ckpt"))
    hist, best_z, best_loss, start = [], state.z, np.inf, 0
    r = None if a.fresh else restore_ckpt(ocp, mngr, state)
    if r is not None:
        if {k: r[3].get(k) for k in meta} != meta:
            raise SystemExit(f"checkpoint in {a.out}/ckpt is of another setup; use --fresh")
        state, best_z, best_loss, got = r
        hist, start = got["history"], int(state.step)
        print(f"resumed from step {start} (best so far {-best_loss:+.4f} m/cycle)", flush=True)
    from tqdm import tqdm

    bar = tqdm(range(start, steps), initial=start, total=steps, desc="adam", unit="step")
    t_train = time.perf_counter()
    wall0 = hist[-1]["wall_s"] if hist else 0.0  # training time of earlier (resumed) chunks
    for k in bar:
        z_before = state.z
        state, mt = ts(state)
        loss = float(mt["loss"])
        if loss < best_loss:  # the loss reported is that of the parameters before the update
            best_z, best_loss = z_before, loss
        hist.append(
            {
                "step": k,
                "loss": loss,
                "grad_norm": float(mt["grad_norm"]),
                **({"smoothed_loss": float(mt["smoothed_loss"])} if "smoothed_loss" in mt else {}),
                "wall_s": wall0 + time.perf_counter() - t_train,
            }
        )
        bar.set_postfix(disp=f"{-loss:+.4f} m/cyc", grad=f"{float(mt['grad_norm']):.3g}")
        save_ckpt(ocp, mngr, k + 1, state, best_z, best_loss, {**meta, "history": hist})
    bar.close()
    mngr.close()
    train_wall = hist[-1]["wall_s"] if hist else 0.0  # cumulative over resumed chunks
    best = to_gait(best_z)  # the best evaluated parameters
    gsec = gait_to_yaml_dict(best)

    # the same simulator, longer horizon, for all three gaits (each at its own frequency)
    t_ev = time.perf_counter()
    ov_ev = overrides(m, n_ev, evaluation=True)
    s_ev = make_simulation(load_config(CONFIG, ov_ev))
    base = s_ev.params.gait
    gaits = {
        "gait1": seed_gait(base, "gait1"),
        "gait2": seed_gait(base, "gait2"),
        "optimized": best,
    }
    extra = {}
    for spec in a.extra_gait:
        name, path = spec.split("=", 1)
        with open(path) as f:
            extra[name] = safe_load(f)["gait"]
        with open(CONFIG) as f:
            raw = apply_overrides(safe_load(f), ov_ev)
        raw["gait"] = extra[name]
        gaits[name] = make_simulation(load_config(None, raw=raw)).params.gait
    table = compare(s_ev, gaits, a.heading_deg, t_start, n_tr, n_ev)
    eval_wall = time.perf_counter() - t_ev

    gpath = os.path.join(a.out, "optimized_gait.yaml")
    with open(gpath, "w") as f:
        yaml.safe_dump({"gait": gsec}, f, sort_keys=False)
    cpath = os.path.join(a.out, "optimized_scm.yaml")
    write_config(cpath, ov, gsec, "sidewinding_scm_optimized", os.path.join(a.out, "replay"))
    write_config(
        os.path.join(a.out, "optimized_scm_eval.yaml"),
        ov_ev,
        gsec,
        "sidewinding_scm_optimized_eval",
        os.path.join(a.out, "replay_eval"),
    )
    # the written config rebuilds exactly the optimised gait
    replay_gait = make_simulation(load_config(cpath)).params.gait
    for x, y in zip(replay_gait, best):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    res = {
        "mode": mode,
        "command": " ".join(["python"] + sys.argv),
        "history": hist,
        "best_train_disp_per_cycle_m": -best_loss,
        "table": table,
        "gait": gsec,
        "extra_gaits": extra,
        "bounds": meta["bounds"],
        "seeds": SEEDS,
        "train": {"cycles": n_tr, "overrides": ov, "n_steps": s.model.n_steps},
        "eval": {"cycles": n_ev, "overrides": ov_ev, "n_steps": s_ev.model.n_steps},
        "t_start_s": t_start,
        "heading_deg": a.heading_deg,
        "lr": a.lr,
        "gradient": meta["gradient"],
        "sigma": meta["sigma"],
        "pairs": meta["pairs"],
        "train_wall_s": train_wall,
        "eval_wall_s": eval_wall,
    }
    if a.check_replay:
        d, wall, cmd = check_replay(
            cpath, os.path.join(a.out, "replay"), a.heading_deg, t_start, n_tr, float(best.freq)
        )
        res["replay"] = {
            "command": cmd,
            "disp_per_cycle_m": d,
            "optimizer_m": -best_loss,
            "abs_diff_m": abs(d + best_loss),
            "wall_s": wall,
        }
        print(f"replay ({cmd}): {d:+.5f} m/cycle vs optimiser {-best_loss:+.5f}", flush=True)
    res["wall_s"] = time.perf_counter() - T0
    io.write_json(os.path.join(a.out, "gait_opt.json"), res)
    plot_learning_curve(os.path.join(a.out, "learning_curve.png"), hist, table, mode, n_tr)

    print(f"\nmean over {n_ev} cycles after t = {t_start} s (training window: first {n_tr})")
    print(
        f"{'gait':<11}{'Hz':>5}{'disp/cyc':>10}{'train win':>11}{'speed':>8}{'power W':>9}"
        "  per cycle (m)"
    )
    for n, r in table.items():
        pc = " ".join(f"{x:+.3f}" for x in r["per_cycle_m"])
        print(
            f"{n:<11}{r['freq_hz']:>5.2f}{r['disp_per_cycle_m']:>10.4f}"
            f"{r['disp_per_cycle_train_window_m']:>11.4f}{r['speed_m_s']:>8.4f}"
            f"{r['power_W']:>9.2f}  {pc}{'' if r['on_grid'] else '  OFF GRID'}"
        )
    print(f"\noptimised gait: {yaml.safe_dump(gsec, default_flow_style=True, width=1000).strip()}")
    print(
        f"wrote {a.out}/: gait_opt.json learning_curve.png {os.path.basename(gpath)} "
        f"{os.path.basename(cpath)}; replay: python -m cobrax simulate {cpath}"
    )


if __name__ == "__main__":
    main()

"""Gait optimisation on SCM seed sand by analytic gradients through the differentiable rollout.

    python experiments/optimize_gait_scm.py --quick     # CPU: 3 m x 3 m grid, one cycle, 3 steps
    python experiments/optimize_gait_scm.py             # full: 9 x 8 m grid, 4 cycles, 40 steps

Loss = −(COM displacement along the heading per gait cycle) after the settle + ramp; optax adam
on unbounded parameters z with gait = GaitBounds.to_gait(tanh(z)): amplitudes, phase step and
per-joint offsets inside fixed bounds, frequency fixed (0.4 Hz; a per-cycle loss with a free
frequency would just lower it). Starts from Gait 1. Rollouts are rematerialised per log interval
(``jax.checkpoint``) so reverse-mode memory does not hold the soil grid at every step.

Writes to ``--out``: ``optimized_gait.yaml`` (a ``gait:`` section), ``optimized_scm.yaml`` (the
full config with that gait: ``cobrax simulate OUT/optimized_scm.yaml`` replays it),
``gait_opt.json`` (loss history, table) and prints a table comparing Gait 1, Gait 2 and the
optimised gait from the same simulator.
"""

from __future__ import annotations

import argparse
import os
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
from cobrax.brax_env import (  # noqa: E402
    GaitBounds,
    displacement_per_cycle,
    gait_to_yaml_dict,
    make_gait_optimizer,
)
from cobrax.config import apply_overrides, load_config, safe_load  # noqa: E402
from cobrax.simulate import make_simulation  # noqa: E402

CONFIG = "configs/sidewinding_scm.yaml"
BOUNDS = GaitBounds(
    amp_pitch_deg=(20.0, 60.0),
    amp_yaw_deg=(10.0, 30.0),
    phase_step_deg=(0.0, 90.0),
    freq=(0.4, 0.4),
    offsets_deg=(-15.0, 15.0),
)
SCM_SMALL = (
    "terrain.scm={soil: seed_sand, size: [3.0, 3.0], center: [0.85, 0.9], spacing: 0.02, "
    "window: 16, bulldozing: {enabled: true, erosion_angle: 25.0, flow_factor: 1.0, "
    "iterations: 2, rings: 3}}"
)


def overrides(quick: bool) -> tuple[list[str], float]:
    t_settle, t_ramp = (0.25, 0.25) if quick else (1.0, 0.5)
    duration = t_settle + t_ramp + (2.5 if quick else 10.0)  # 1 or 4 cycles at 0.4 Hz
    o = [f"sim.duration={duration}", "sim.log_rate=100", f"gait.t_settle={t_settle}",
         f"gait.t_ramp={t_ramp}", "gait.freq=0.4", "output.plot=false"]  # fmt: skip
    return o + ([SCM_SMALL] if quick else []), t_settle + t_ramp


def compare(s, gaits: dict, heading_deg: float, t_start: float) -> dict:
    """Displacement per cycle, speed along the heading and mean mechanical power for each gait,
    as one vmapped batch of the same simulator."""
    names = list(gaits)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *gaits.values())

    def one(g):
        d, log = displacement_per_cycle(
            s.sim, s.params._replace(gait=g), s.qpos0, heading_deg, t_start, checkpoint=False
        )
        i0 = min(int(round(t_start / (s.sim.dt * s.sim.log_every))), s.sim.n_log - 2)
        power = jnp.mean(jnp.sum(jnp.abs(log.torque * log.qd), -1)[i0:])
        return d, d * g.freq, power, jnp.isfinite(log.com).all()

    d, v, p, ok = jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(stacked))
    return {
        n: {
            "disp_per_cycle_m": float(d[i]),
            "speed_m_s": float(v[i]),
            "power_W": float(p[i]),
            "finite": bool(ok[i]),
        }  # fmt: skip
        for i, n in enumerate(names)
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps", type=int, default=None, help="adam steps (3 quick, 40 full)")
    ap.add_argument("--lr", type=float, default=0.1)
    ap.add_argument("--heading-deg", type=float, default=90.0, help="degrees from +x")
    ap.add_argument("--out", default="runs/gait_opt_scm")
    a = ap.parse_args()
    steps = a.steps or (3 if a.quick else 40)
    ov, t_start = overrides(a.quick)
    s = make_simulation(load_config(CONFIG, ov))
    print(f"SCM seed sand, {s.sim.n_steps} steps/rollout, bounds {BOUNDS}", flush=True)

    init, train_step, to_gait = make_gait_optimizer(s, BOUNDS, a.heading_deg, t_start, a.lr)
    state = init(s.params.gait)
    ts = jax.jit(train_step)
    hist, t0 = [], time.perf_counter()
    best_z, best_loss = state.z, np.inf
    for k in range(steps):
        z_before = state.z
        state, m = ts(state)
        loss = float(m["loss"])
        if loss < best_loss:  # the loss reported is that of the parameters before the update
            best_z, best_loss = z_before, loss
        hist.append({"step": k, "loss": loss, "grad_norm": float(m["grad_norm"])})
        print(f"  step {k:3d}  disp/cycle {-loss:+.4f} m  |grad| {float(m['grad_norm']):.3g}  "
              f"({time.perf_counter() - t0:6.1f} s)", flush=True)  # fmt: skip
    best = to_gait(best_z)  # the best evaluated parameters
    gsec = gait_to_yaml_dict(best)

    # the same simulator for all three gaits (Gait 2 at its own 0.3 Hz)
    base = s.params.gait
    c = lambda x: jnp.asarray(x, base.freq.dtype)
    g1 = base._replace(amp_pitch=c(np.deg2rad(40.0)), amp_yaw=c(np.deg2rad(20.0)), freq=c(0.4))
    g2 = base._replace(amp_pitch=c(np.deg2rad(60.0)), amp_yaw=c(np.deg2rad(30.0)), freq=c(0.3))
    table = compare(s, {"gait1_0.4Hz": g1, "gait2_0.3Hz": g2, "optimized": best}, a.heading_deg,
                    t_start)  # fmt: skip

    os.makedirs(a.out, exist_ok=True)
    gpath = os.path.join(a.out, "optimized_gait.yaml")
    with open(gpath, "w") as f:
        yaml.safe_dump({"gait": gsec}, f, sort_keys=False)
    with open(CONFIG) as f:
        raw = apply_overrides(safe_load(f), ov)
    raw["gait"] = gsec
    raw["name"] = "sidewinding_scm_optimized"
    raw.setdefault("output", {})["dir"] = os.path.join(a.out, "replay")
    cpath = os.path.join(a.out, "optimized_scm.yaml")
    with open(cpath, "w") as f:
        yaml.safe_dump(raw, f, sort_keys=False)
    # the written config rebuilds exactly the optimised gait
    replay = make_simulation(load_config(cpath)).params.gait
    for x, y in zip(replay, best):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    io.write_json(
        os.path.join(a.out, "gait_opt.json"),
        {
            "history": hist,
            "table": table,
            "gait": gsec,
            "bounds": BOUNDS.__dict__,
            "overrides": ov,
            "wall_s": time.perf_counter() - t0,
        },  # fmt: skip
    )
    print(f"\n{'gait':<14}{'disp/cycle (m)':>16}{'speed (m/s)':>14}{'power (W)':>12}")
    for n, r in table.items():
        print(f"{n:<14}{r['disp_per_cycle_m']:>16.4f}{r['speed_m_s']:>14.4f}{r['power_W']:>12.2f}")
    print(f"\noptimised gait: {yaml.safe_dump(gsec, default_flow_style=True, width=1000).strip()}")
    print(f"wrote {gpath} and {cpath}; replay: cobrax simulate {cpath}")


if __name__ == "__main__":
    main()

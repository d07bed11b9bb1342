"""What the smooth SCM options cost in fidelity against Chrono's exact law: the plate, the drag
and a short main job, each run with the exact law and with the smoothing, relative changes.

    PYTHONPATH=. python experiments/scm_smoothing_fidelity.py \\
        --smooth "contact_ramp: 1.0e-4, damping_ramp: 0.0" --out runs/scm_fidelity/ramp
    # only the plate and the drag (seconds)
    PYTHONPATH=. python experiments/scm_smoothing_fidelity.py --cases plate,drag --out ...

* plate: 0.2 m box plate, 10 kg, dropped from rest onto seed sand at 2 cm (the plate test of
  ``tests/test_scm_plate.py``): final sinkage after 2 s (no body damping: a drop) and the
  quasi-static sinkage (body damping 3000 N s/m, compared with Bekker-Wong there).
* drag: capsule r 0.03 m, segment 0.14 m, 0.5 kg dragged at 0.05 m/s with bulldozing
  (``experiments/scm_drag.py``'s set-up): settled sinkage, mean drag force, rut depth.
* main: ``configs/sidewinding_scm.yaml`` (Gait 1 at 0.4 Hz, 9 x 8 m at 2 cm, bulldozing),
  t_settle 0.5 s, t_ramp 0.5 s, 2 gait cycles: displacement per cycle, heading, peak sinkage
  (largest link penetration), trench depth (deepest level0 - level of the grid at the end).

``--smooth`` is the SCM keys (YAML flow mapping body; ``bulldozing.touch_ramp`` for the nested
one) of the smooth formulation. Writes a JSON.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import cobrax  # noqa: E402,F401  (XLA CPU flags before JAX starts)

# isort: split
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402

from cobrax import io  # noqa: E402
from cobrax import rollout as ro  # noqa: E402


def _nested(extra: dict) -> dict:
    """{"bulldozing.touch_ramp": w} -> {"bulldozing": {"touch_ramp": w}} (SCM section dict)."""
    out: dict = {}
    for k, v in extra.items():
        head, _, tail = k.partition(".")
        if tail:
            out.setdefault(head, {})[tail] = v
        else:
            out[k] = v
    return out


def plate(extra: dict) -> dict:
    from cobrax.soil import make_scm
    from cobrax.soil.driver import run_single_body

    jax.config.update("jax_enable_x64", True)
    d, half = 0.02, (0.1, 0.1, 0.025)
    model, params = make_scm({"size": [0.4, 0.4], "spacing": d, "window": 16, **_nested(extra)}, 1,
                             dtype=jnp.float64, kinds=("box",))  # fmt: skip
    out = {}
    for name, damping, n in (("drop", 0.0, 2000), ("quasi_static", 3000.0, 2500)):
        traj, _ = jax.jit(
            lambda p, damping=damping, n=n: run_single_body(
                model,
                p,
                half_extents=half,
                x0=d / 2,
                y0=d / 2,
                z0=half[2],
                mass=10.0,
                dt=1e-3,
                n_steps=n,
                damping=damping,
            )  # fmt: skip
        )(params)
        out[f"{name}_sinkage_m"] = float(half[2] - traj["z"][-1])
        out[f"{name}_peak_sinkage_m"] = float(half[2] - np.min(np.asarray(traj["z"])))
    return out


def drag(extra: dict) -> dict:
    from cobrax.soil import make_scm
    from cobrax.soil.driver import horizontal_capsule_rot, run_single_body

    jax.config.update("jax_enable_x64", True)
    r, length, mass, speed, settle, dur = 0.03, 0.14, 0.5, 0.05, 0.5, 2.0
    extent = length + 2 * r
    ex = _nested(extra)
    cfg = {"size": [max(1.0, 2 * speed * dur + 4 * extent), 1.0], "spacing": 0.02, **ex,
           "bulldozing": {"enabled": True, **ex.get("bulldozing", {})}}  # fmt: skip
    model, params = make_scm(cfg, 1, dtype=jnp.float64, kinds=("capsule",), extent=extent / 2)
    n = int(round((settle + dur) / 1e-3))
    traj, st = jax.jit(
        lambda p: run_single_body(
            model,
            p,
            radius=r,
            half_length=length / 2,
            rot=horizontal_capsule_rot(jnp.float64),
            x0=-speed * dur / 2,
            y0=0.01,
            z0=r,
            mass=mass,
            dt=1e-3,
            n_steps=n,
            speed=speed,
            settle_time=settle,
        )  # fmt: skip
    )(params)
    traj = jax.tree.map(np.asarray, traj)
    moving = traj["t"] >= settle + 0.2 * dur
    lev = np.asarray(st.level) - np.asarray(model.init(params).level)
    return {
        "settled_sinkage_m": float(r - traj["z"][int(settle / 1e-3) - 1]),
        "mean_drag_N": float(traj["fx"][moving].mean()),
        "rut_depth_m": float(-lev.min()),
        "berm_m": float(lev.max()),
    }


def main_job(extra: dict) -> dict:
    from cobrax.config import load_config
    from cobrax.simulate import make_simulation
    from cobrax.summary import summarize

    sets = [
        "gait.t_settle=0.5",
        "gait.t_ramp=0.5",
        "sim.duration=6.0",
        "sim.log_rate=100",
        "output.plot=false",
    ] + [f"terrain.scm.{k}={v}" for k, v in extra.items()]
    s = make_simulation(load_config("configs/sidewinding_scm.yaml", sets))
    final, log = _rollout(s)
    summ = summarize(log, t_start=1.0, freq=float(s.params.gait.freq))
    snap = s.model.ground.snapshot(s.params.ground, final.ground)
    return {
        "displacement_per_cycle_m": summ["displacement_per_cycle"],
        "heading_deg": summ["heading_deg"],
        "peak_sinkage_m": summ["max_penetration"],
        "trench_depth_m": float(np.max(snap["sinkage"])),
        "ground_diagnostics": s.model.ground.diagnostics(final.ground),
    }


def _rollout(s):
    """The one call into the rollout API."""
    return ro.rollout_jit(s.model, s.params, ro.init(s.model, s.params, s.qpos0))


CASES = {"plate": plate, "drag": drag, "main": main_job}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--smooth", default="contact_ramp: 1.0e-4")
    ap.add_argument("--cases", default="plate,drag,main")
    ap.add_argument("--out", default="runs/scm_fidelity/result")
    a = ap.parse_args(argv)
    smooth = yaml.safe_load("{" + a.smooth + "}") or {}
    out = {"smooth": smooth, "cases": {}}
    for case in [c.strip() for c in a.cases.split(",") if c.strip()]:
        t0 = time.perf_counter()
        ex = CASES[case]({})
        sm = CASES[case](dict(smooth))
        rel = {
            k: (sm[k] - ex[k]) / abs(ex[k]) if isinstance(ex[k], float) and ex[k] != 0 else None
            for k in ex
        }
        out["cases"][case] = {"exact": ex, "smooth": sm, "relative_change": rel,
                              "seconds": time.perf_counter() - t0}  # fmt: skip
        print(case, out["cases"][case], flush=True)
    io.write_json(a.out + ".json", out)
    print("wrote", a.out + ".json")


if __name__ == "__main__":
    main()

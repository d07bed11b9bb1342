"""Calibration demo: hide a truth, synthesise a noisy recording in a random start frame, fit it.

    python experiments/calibration_demo.py --case rigid [--quick] [--out runs/calibration_demo]
    python experiments/calibration_demo.py --case scm --quick

Uses only the public API (cobrax.calibrate, cobrax.recording). Cases:

* ``rigid`` — the seed's rigid law, Gait 1 at 1 Hz; fit mu_s, mu_d, v_crit (truth 0.6, 0.4,
  1e-3; nominal 0.5, 0.3, 1e-3). mu_d is identified; mu_s acts only through the stiction band
  of width v_crit, so the report flags the (mu_s, v_crit) direction.
* ``scm`` — SCM seed sand on a tiny 2.4 m × 1.0 m grid (4 cm nodes, window 8, no
  bulldozing); fit the friction angle phi (truth 33°, nominal 28°) from a 1 s recording.

``--quick`` shortens horizons and iterations so each case takes a minute or two on CPU (most of
it is compiling the Jacobian program).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

import cobrax  # noqa: F401
from cobrax.calibrate import calibrate, prepare_target, synthetic_recording
from cobrax.config import load_config
from cobrax.reparam import resolve
from cobrax.simulate import make_simulation

GAIT = ["gait.t_settle=0.2", "gait.t_ramp=0.2", "gait.freq=1.0", "sim.dtype=float64"]
CASES = {
    "rigid": dict(
        config="configs/sidewinding_rigid.yaml",
        params="mu_s,mu_d,v_crit",
        truth=[0.6, 0.4, 1e-3],
        base=GAIT + ["sim.dt=2e-3", "sim.log_rate=50"],
        duration=(1.2, 3.0),
        steps=(6, 10),
    ),
    "scm": dict(
        config="configs/sidewinding_scm.yaml",
        params="phi",
        truth=[33.0],
        base=GAIT
        + [
            "sim.dt=1e-3",
            "sim.log_rate=50",
            "terrain.scm.size=[2.4, 1.0]",
            "terrain.scm.center=[0.8, 0.3]",  # the robot spans x = -0.05 .. 1.6 m
            "terrain.scm.spacing=0.04",
            "terrain.scm.window=8",
            "terrain.scm.bulldozing.enabled=false",
        ],
        duration=(1.0, 2.0),
        steps=(4, 8),
    ),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", choices=sorted(CASES), default="rigid")
    ap.add_argument("--quick", action="store_true", help="short horizon, few iterations")
    ap.add_argument("--noise", type=float, default=0.002, help="position noise σ [m]")
    ap.add_argument("--starts", type=int, default=2)
    ap.add_argument("--out", default="runs/calibration_demo")
    a = ap.parse_args(argv)
    case = CASES[a.case]
    q = 0 if a.quick else 1
    jax.config.update("jax_enable_x64", True)
    over = case["base"] + [f"sim.duration={case['duration'][q]}"]
    sim = make_simulation(load_config(case["config"], over))
    pset = resolve(case["params"], sim.params)
    truth = np.asarray(case["truth"], np.float64)
    t0 = time.perf_counter()
    rec = synthetic_recording(sim, case["params"], truth, rate_hz=50.0, noise_sigma=a.noise, seed=1)
    t_truth = time.perf_counter() - t0
    out_dir = os.path.join(a.out, a.case + ("_quick" if a.quick else ""))
    if os.path.isdir(os.path.join(out_dir, "checkpoints")):
        import shutil

        shutil.rmtree(out_dir)  # a demo starts afresh
    res = calibrate(
        [prepare_target(sim, rec)], case["params"], starts=a.starts, steps=case["steps"][q],
        optimizer="lm", out_dir=out_dir,
    )  # fmt: skip
    rep = res.report
    out = dict(
        case=a.case,
        quick=a.quick,
        truth=dict(zip(pset.names, truth.tolist())),
        nominal=dict(zip(pset.names, pset.get(sim.params).tolist())),
        fit=res.as_dict(),
        interval_2sigma=dict(zip(pset.names, res.interval.tolist())),
        truth_inside_2sigma=dict(
            zip(pset.names, [bool(lo < v < hi) for v, (lo, hi) in zip(truth, res.interval)])
        ),
        identifiable=dict(zip(pset.names, res.identifiable.tolist())),
        unidentifiable_directions=[
            d["text"] for d in rep["identifiability"]["unidentifiable_directions"]
        ],
        best_rmse_m=rep["best_rmse_m"],
        noise_m=a.noise,
        head_net_displacement_m=float(np.linalg.norm(rec.pos[-1] - rec.pos[0])),
        truth_rollout_s=t_truth,
        calibrate_wall_s=res.wall_time_s,
        steps=case["steps"][q],
        out_dir=out_dir,
    )
    print(json.dumps(out, indent=2))
    with open(os.path.join(out_dir, "demo_summary.json"), "w") as f:
        json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()

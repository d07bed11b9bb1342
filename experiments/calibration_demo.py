"""Calibration demo: hide a truth, synthesise a noisy recording in a random start frame, fit it.

    python experiments/calibration_demo.py [--out runs/calibration_demo] [--noise 0.002]

Uses only the public API (cobrax.calibrate, cobrax.recording). The compliant ground is the
default model (it works today); pass ``--params`` / ``--truth`` for others.
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

import cobrax  # noqa: F401
from cobrax.calibrate import calibrate, prepare_target
from cobrax.config import load_config
from cobrax.recording import synthesize
from cobrax.reparam import resolve
from cobrax.simulate import make_simulation

BASE = ["sim.duration=1.4", "sim.dt=2e-3", "sim.log_rate=50", "gait.t_settle=0.2",
        "gait.t_ramp=0.2", "gait.freq=1.0", "sim.dtype=float64"]  # fmt: skip


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", default="configs/sidewinding_compliant.yaml")
    ap.add_argument("--params", default="mu,k_t,eps_v")
    ap.add_argument("--truth", default="0.6,3000,0.001", help="hidden values, same order")
    ap.add_argument("--noise", type=float, default=0.002)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--starts", type=int, default=2)
    ap.add_argument("--out", default="runs/calibration_demo")
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    sim = make_simulation(load_config(a.config, BASE))
    pset = resolve(a.params, sim.params.ground)
    truth = np.asarray([float(v) for v in a.truth.split(",")])
    p = sim.params._replace(ground=pset.apply(sim.params.ground, truth))
    _, log = jax.jit(sim.sim.rollout)(p, sim.sim.init(p, sim.qpos0))
    rec = synthesize(
        np.asarray(log.t), np.asarray(log.xpos[:, 0]), np.asarray(log.xquat[:, 0]),
        rate_hz=50.0, noise_sigma=a.noise, seed=1,
    )  # fmt: skip
    res = calibrate(
        [prepare_target(sim, rec)], a.params, starts=a.starts, steps=a.steps, optimizer="lm",
        out_dir=a.out,
    )  # fmt: skip
    out = dict(
        truth=dict(zip(pset.names, truth.tolist())),
        fit=res.as_dict(),
        interval=res.interval.tolist(),
        wall_s=res.wall_time_s,
    )
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()

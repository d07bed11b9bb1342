"""LM convergence on a small CPU analog of the GPU calibration case (issue #4).

    python experiments/lm_convergence.py [--duration 1.0] [--starts 6 --keep 3] [--steps 20]
        [--noise 0] [--out runs/lm_convergence] [--label after]

The headline case (``benchmarks/bench_calibrate.py``: 5 s sidewinding, 3 x 2.4 m grid at 2 cm,
256 starts screened to 32, K_phi, n, c, phi, k) shrunk to a CPU budget: 1 s of Gait 1 at 1 Hz on
the tiny SCM grid of ``experiments/calibration_demo.py --case scm`` (2.4 x 1.0 m at 4 cm, window
8, no bulldozing, ``slip_eps`` 0.01 as the bench), float64, a noise-free 50 Hz recording of the
bench's hidden truth, the same five parameters. Reports per iteration the best loss, how many
iterations the best loss needed to reach its plateau (within 1 % of its total decrease), the
estimate's error vs the truth, the per-iteration time and the stopping reason (if the
optimiser reports one), in ``OUT/lm_convergence_LABEL.json``.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import shutil
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))  # this checkout's cobrax

import jax  # noqa: E402
import numpy as np  # noqa: E402

import cobrax  # noqa: E402, F401
from cobrax.calibrate import calibrate, prepare_target, synthetic_recording  # noqa: E402
from cobrax.config import load_config  # noqa: E402
from cobrax.io import write_json  # noqa: E402
from cobrax.reparam import resolve  # noqa: E402
from cobrax.simulate import make_simulation  # noqa: E402

PARAMS = "kphi,n,c,phi,k"
TRUTH = [0.065e6, 0.7, 40.0, 31.0, 0.03]  # as benchmarks/bench_calibrate.py
BASE = [
    "gait.t_settle=0.2",
    "gait.t_ramp=0.2",
    "gait.freq=1.0",
    "sim.dtype=float64",
    "sim.dt=1e-3",
    "sim.log_rate=50",
    "terrain.scm.size=[2.4, 1.0]",
    "terrain.scm.center=[0.8, 0.3]",
    "terrain.scm.spacing=0.04",
    "terrain.scm.window=8",
    "terrain.scm.bulldozing.enabled=false",
    "terrain.scm.slip_eps=0.01",
]


def plateau_iteration(seq, frac=0.01):
    """First index k with seq[k] − seq[-1] ≤ frac · (seq[0] − seq[-1]) (seq: best loss before each
    iteration, then the final one)."""
    seq = np.asarray(seq, np.float64)
    total = seq[0] - seq[-1]
    if not total > 0:
        return 0
    return int(np.flatnonzero(seq - seq[-1] <= frac * total)[0])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--starts", type=int, default=6)
    ap.add_argument("--keep", type=int, default=3)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--tol", type=float, default=None, help="pass to calibrate if supported")
    ap.add_argument("--stop", default=None, help="run-level stop rule: all | best (LM)")
    ap.add_argument("--label", default="run")
    ap.add_argument("--out", default="runs/lm_convergence")
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    sim = make_simulation(
        load_config("configs/sidewinding_scm.yaml", BASE + [f"sim.duration={a.duration}"])
    )
    pset = resolve(PARAMS, sim.params)
    truth = np.asarray(TRUTH, np.float64)
    rec = synthetic_recording(sim, PARAMS, truth, rate_hz=50.0, noise_sigma=a.noise, seed=1)
    out_dir = os.path.join(a.out, a.label)
    shutil.rmtree(out_dir, ignore_errors=True)
    kw = dict(starts=a.starts, keep=a.keep, steps=a.steps, optimizer="lm", seed=0)
    if a.tol is not None and "tol" in inspect.signature(calibrate).parameters:
        kw["tol"] = a.tol
    if a.stop is not None:
        kw["stop"] = a.stop
    t0 = time.perf_counter()
    res = calibrate(
        [prepare_target(sim, rec)], PARAMS, out_dir=out_dir, progress=False, plot=False, **kw
    )
    wall = time.perf_counter() - t0
    rep = res.report
    h = np.asarray(res.history, np.float64)
    best_seq = np.append(np.nanmin(np.where(np.isfinite(h), h, np.inf), 1), res.final_losses.min())
    best_seq = best_seq[np.isfinite(best_seq)]
    rel = {n: float(v / tv - 1) for n, v, tv in zip(pset.names, res.theta, truth)}
    out = dict(
        label=a.label,
        settings=dict(vars(a)),
        truth=dict(zip(pset.names, truth.tolist())),
        fit=res.as_dict(),
        rel_error=rel,
        starts_rel_error=(res.theta_starts / truth - 1).tolist(),
        final_losses=res.final_losses.tolist(),
        best_loss_per_iteration=best_seq.tolist(),
        iterations_run=int(np.sum(np.isfinite(h).any(1))),
        plateau_iteration=plateau_iteration(best_seq),
        identifiable=dict(zip(pset.names, np.asarray(res.identifiable).tolist())),
        timing=rep["settings"].get("timing"),
        stop=rep.get("stop"),
        convergence=rep.get("convergence"),
        wall_s=wall,
    )
    os.makedirs(a.out, exist_ok=True)
    write_json(os.path.join(a.out, f"lm_convergence_{a.label}.json"), out)
    print(json.dumps({k: out[k] for k in ("rel_error", "iterations_run", "plateau_iteration",
                                          "timing", "stop", "wall_s")}, indent=1))  # fmt: skip
    print("best loss per iteration:", " ".join(f"{v:.3e}" for v in best_seq))


if __name__ == "__main__":
    main()

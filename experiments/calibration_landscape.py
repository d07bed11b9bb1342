"""The calibration loss around the hidden truth: along each soil parameter's raw axis and along the
line from the truth to a start (docs/calibration.md §12).

The problem is ``benchmarks/bench_calibrate.py``'s (Gait 1 on SCM seed sand, the hidden truth
K_φ 65k, n 0.70, c 40 Pa, φ 31°, k 0.03 m), fitted to the recordings of ``--observe``; the loss
is the calibration's own (mean squared whitened residual, the screening program), evaluated in
batches of forward rollouts. Writes ``OUT/landscape.json`` and ``OUT/landscape.png``.

    python experiments/calibration_landscape.py --duration 2 --observe servo \
        --toward docs/results/calibration_servo_cpu/start_near_truth.json \
        --out docs/results/calibration_servo_cpu/landscape
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))

import bench_calibrate as bc  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import cobrax.calibrate.programs as cprog  # noqa: E402
import cobrax.calibrate.targets as ctarg  # noqa: E402
from cobrax import io  # noqa: E402
from cobrax.reparam import resolve  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--observe", default="servo", help="as bench_calibrate.py's --observe")
    ap.add_argument("--noise-seed", type=int, default=1)
    ap.add_argument("--span", type=float, default=0.05, help="± raw units along each axis")
    ap.add_argument("--points", type=int, default=21, help="points per axis")
    ap.add_argument("--toward", help="a JSON with a 'fit' of the five parameters: also scan the "
                    "line from the truth to it (t from -0.25 to 1.25)")  # fmt: skip
    ap.add_argument("--batch", type=int, default=16, help="rollouts per evaluation")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    io.check_out_dir(a.out)
    sim = bc.headline_simulation(a.duration)
    pset = resolve(bc.PARAMS, sim.params)
    truth = np.asarray(bc.TRUTH, np.float64)
    kinds, _ = bc.observation_kinds(a.observe, a.duration, (3.0, 2.4), (0.85, 0.6), "float32", [])
    targets = bc.recorded_targets(sim, truth, kinds, 0.002, a.noise_seed)
    data = cprog.target_data(targets, jnp.float32, ctarg.check_sigmas(targets))
    _, _, loss_only = cprog.compiled_programs(
        targets, pset, "yaw", ctarg.COMPONENTS["xyz"], "forward", "secant"
    )

    def loss(U):
        out = []
        for i in range(0, len(U), a.batch):
            chunk = U[i : i + a.batch]
            pad = np.concatenate([chunk, np.repeat(chunk[-1:], a.batch - len(chunk), 0)])
            out.append(np.asarray(loss_only(jnp.asarray(pad, jnp.float32), data))[: len(chunk)])
        return np.concatenate(out).astype(np.float64)

    ut = pset.to_raw(truth[None])[0]
    d = np.linspace(-a.span, a.span, a.points)
    res = dict(observe=kinds, duration_s=a.duration, noise_seed=a.noise_seed,
               loss_at_truth=float(loss(ut[None])[0]), axis_offsets_raw=d.tolist(),
               axes={})  # fmt: skip
    for j, name in enumerate(pset.names):
        U = np.repeat(ut[None], len(d), 0)
        U[:, j] += d
        res["axes"][name] = loss(U).tolist()
        print(name, np.round(res["axes"][name], 3).tolist(), flush=True)
    if a.toward:
        with open(a.toward) as f:
            fit = json.load(f)["fit"]
        up = pset.to_raw(np.array([[fit[n] for n in pset.names]]))[0]
        ts = np.linspace(-0.25, 1.25, 31)
        res["line"] = dict(
            toward=fit, t=ts.tolist(), loss=loss(ut + ts[:, None] * (up - ut)).tolist()
        )
    io.write_json(os.path.join(a.out, "landscape.json"), res)
    import matplotlib.pyplot as plt

    n = len(pset.names) + (1 if a.toward else 0)
    fig, ax = plt.subplots(1, n, figsize=(3.2 * n, 3.2), sharey=False)
    for j, name in enumerate(pset.names):
        ax[j].plot(d, res["axes"][name], ".-")
        ax[j].axhline(res["loss_at_truth"], color="k", ls="--", lw=0.8)
        ax[j].set(xlabel=f"Δ raw {name} (log / logit units)", title=name)
    ax[0].set_ylabel("loss (mean squared whitened residual)")
    if a.toward:
        ax[-1].plot(res["line"]["t"], res["line"]["loss"], ".-")
        ax[-1].axhline(res["loss_at_truth"], color="k", ls="--", lw=0.8)
        ax[-1].set(xlabel="t (0: truth, 1: the start)", title="truth → start")
    fig.tight_layout()
    io.save_figure(fig, os.path.join(a.out, "landscape.png"))
    plt.close(fig)
    print(f"wrote {a.out}/landscape.json and landscape.png")


if __name__ == "__main__":
    main()

"""Sidewinding on rigid, compliant and SCM seed sand: Gait 1 (0.4 and 0.2 Hz) and Gait 2 (0.3 Hz).

    python experiments/sidewinding_terrains.py --quick      # CPU, ~2 min: 6 s of gait, small grid
    python experiments/sidewinding_terrains.py              # full: 12 s of gait, 9 x 8 m grid
                                                             # (CPU ~2 min; docs/figures/full/)

All gaits of one terrain run as one vmapped batch. Writes ``OUT/sidewinding.json`` (metrics per
terrain and gait) and figures: head paths (raw and per cycle), link × time contact maps,
normal-force traces, the SCM sinkage field and its cross-section (the permanent trench).
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import cobrax  # noqa: E402,F401
from cobrax import io  # noqa: E402
from cobrax.batch import batched_rollout, make_batch  # noqa: E402
from cobrax.config import load_config  # noqa: E402
from cobrax.simulate import make_simulation  # noqa: E402
from cobrax.summary import summarize  # noqa: E402

GAITS = [("gait1_0.4Hz", 40.0, 20.0, 0.4), ("gait1_0.2Hz", 40.0, 20.0, 0.2),
         ("gait2_0.3Hz", 60.0, 30.0, 0.3)]  # fmt: skip
TERRAINS = {
    "rigid": ("configs/sidewinding_rigid.yaml", []),
    "compliant_soft": ("configs/sidewinding_compliant_soft.yaml", []),
    "scm": ("configs/sidewinding_scm.yaml", []),
}


def run_terrain(config, extra):
    s = make_simulation(load_config(config, extra))
    var = {"gait.amp_pitch": np.deg2rad([g[1] for g in GAITS]),
           "gait.amp_yaw": np.deg2rad([g[2] for g in GAITS]),
           "gait.freq": np.array([g[3] for g in GAITS])}  # fmt: skip
    p, axes = make_batch(s.params, var)
    final, log = jax.jit(lambda p: batched_rollout(s.model, p, axes, s.qpos0))(p)
    return s, jax.tree.map(np.asarray, log), jax.tree.map(np.asarray, final.ground)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="results")
    a = ap.parse_args()
    t_settle, t_ramp = (0.5, 0.5) if a.quick else (2.0, 1.0)
    duration = 7.0 if a.quick else 15.0
    common = [f"sim.duration={duration}", "sim.log_rate=100", f"gait.t_settle={t_settle}",
              f"gait.t_ramp={t_ramp}", "output.plot=false"]  # fmt: skip
    scm_small = ["terrain.scm={soil: seed_sand, size: [3.0, 3.0], center: [0.85, 0.9], "
                 "spacing: 0.02, window: auto, bulldozing: {enabled: true, erosion_angle: 25.0, "
                 "flow_factor: 1.0, iterations: 2, rings: 3}}"]  # fmt: skip
    results, logs, fields = {}, {}, {}
    for name, (config, extra) in TERRAINS.items():
        extra = common + extra + (scm_small if (name == "scm" and a.quick) else [])
        s, log, ground = run_terrain(config, extra)
        logs[name] = log
        results[name] = {}
        for i, (gname, _, _, f) in enumerate(GAITS):
            li = jax.tree.map(lambda x, i=i: x[i], log)
            sm = summarize(li, t_start=t_settle + t_ramp, freq=f)
            sm["links_in_contact"] = float(li.in_contact[li.t >= t_settle + t_ramp].sum(1).mean())
            results[name][gname] = sm
        if name == "scm":
            fields = {"model": s.model.ground, "ground": ground}
        print(
            name, {g: round(results[name][g]["displacement_per_cycle"], 3) for g in results[name]}
        )
    os.makedirs(a.out, exist_ok=True)
    io.write_json(os.path.join(a.out, "sidewinding.json"), results)
    plot(a.out, logs, fields, t_settle + t_ramp)
    print(f"wrote {a.out}/sidewinding.json and figures")


def plot(out, logs, fields, t0):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, len(GAITS), figsize=(5 * len(GAITS), 4))
    for j, (g, *_rest) in enumerate(GAITS):
        for name, log in logs.items():
            h = log.xpos[j, :, 0, :2]
            ax[j].plot(h[:, 0] - h[0, 0], h[:, 1] - h[0, 1], label=name, lw=1)
        ax[j].set_title(f"head path, {g}")
        ax[j].set_aspect("equal", adjustable="datalim")
        ax[j].legend(fontsize=8)
    fig.tight_layout()
    io.save_figure(fig, os.path.join(out, "sidewinding_paths.png"))
    plt.close(fig)
    fig, ax = plt.subplots(len(logs), 1, figsize=(10, 2.6 * len(logs)), sharex=True)
    for a_, (name, log) in zip(ax, logs.items()):
        a_.imshow(log.in_contact[0].T, aspect="auto", origin="lower", cmap="Greys",
                  extent=[log.t[0, 0], log.t[0, -1], -0.5, 11.5])  # fmt: skip
        a_.set_ylabel(f"{name}\nlink")
    ax[-1].set_xlabel("t (s)")
    fig.suptitle("contact map, Gait 1 at 0.4 Hz")
    fig.tight_layout()
    io.save_figure(fig, os.path.join(out, "sidewinding_contact.png"))
    plt.close(fig)
    fig, ax = plt.subplots(1, 1, figsize=(10, 3.5))
    for name, log in logs.items():
        ax.plot(log.t[0], log.normal_force[0].max(axis=1), label=name, lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("largest link normal force (N)")
    ax.legend()
    fig.tight_layout()
    io.save_figure(fig, os.path.join(out, "sidewinding_forces.png"))
    plt.close(fig)
    if fields:
        m, g = fields["model"], fields["ground"]
        x0, x1, y0, y1 = m.extent()
        fig, ax = plt.subplots(1, 2, figsize=(13, 4.5))
        perm = (g.level0 - g.level)[0] * 1e3
        im = ax[0].imshow(perm, origin="lower", extent=(x0, x1, y0, y1), cmap="RdBu_r")
        fig.colorbar(im, ax=ax[0], label="permanent sinkage (mm)")
        ax[0].set_title("SCM trench, Gait 1 at 0.4 Hz")
        row = np.unravel_index(np.argmax(perm), perm.shape)[0]
        xs = x0 + m.spacing * np.arange(m.nx)
        ax[1].plot(xs, g.level[0][row] * 1e3, label="level")
        ax[1].plot(xs, g.level0[0][row] * 1e3, "--", label="initial (raised by bulldozing)")
        ax[1].set_xlabel("x (m)")
        ax[1].set_ylabel("height (mm)")
        ax[1].set_title(f"cross-section y = {y0 + row * m.spacing:.2f} m")
        ax[1].legend()
        fig.tight_layout()
        io.save_figure(fig, os.path.join(out, "sidewinding_trench.png"))
        plt.close(fig)


if __name__ == "__main__":
    main()

"""COBRA sidewinding on a DEM granular bed (cobrax/dem/ground.py).

Runs configs/sidewinding_dem.yaml (the GPU-sized bed) or, with ``--cpu``, the coarse soft bed of
that config's header, and writes the run's outputs (rollout.npz, head.csv, summary.json, ...) plus
``sidewinding_dem.png``: a top view of the final bed (grain centres coloured by height) with the
head's path and the robot's last pose, the ground's summed normal force against the robot's
weight, and the centre of mass's lateral position and height.

    python experiments/sidewinding_dem.py --cpu --duration 2 --out runs/sidewinding_dem_cpu
    python experiments/sidewinding_dem.py --duration 4 --out runs/sidewinding_dem
"""

from __future__ import annotations

import argparse
import os

import numpy as np

import cobrax  # noqa: F401  (JAX settings first)
from cobrax import io
from cobrax.config import load_config
from cobrax.console import say
from cobrax.simulate import make_simulation, robot_weight, run, write_outputs

CONFIG = os.path.join(os.path.dirname(__file__), "..", "configs", "sidewinding_dem.yaml")
#: the coarse, soft bed for a CPU (about 270 clumps of 8 cm; the config's header)
CPU = [
    "terrain.dem.grains.scale=0.04",
    "terrain.dem.size=[2.2,0.7]",
    "terrain.dem.depth=0.2",
    "terrain.dem.materials.terrain.E=1.0e7",
    "terrain.dem.dt=1.0e-4",
    "terrain.dem.bed.settle_dt=1.0e-4",
    "terrain.dem.bed.cache=beds/sidewinding_dem_cpu_bed.npz",
    "gait.t_settle=0.5",
    "gait.t_ramp=0.5",
]


def plot(log, final_pos, weight, summary, title):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
    sc = ax[0].scatter(final_pos[:, 0], final_pos[:, 1], c=final_pos[:, 2], s=2, cmap="viridis")
    fig.colorbar(sc, ax=ax[0], label="grain centre z (m)")
    ax[0].plot(log["xpos"][:, 0, 0], log["xpos"][:, 0, 1], "r-", lw=1, label="head path")
    ax[0].plot(log["xpos"][-1, :, 0], log["xpos"][-1, :, 1], "k.-", label="links, last")
    ax[0].set(xlabel="x (m)", ylabel="y (m)", title="final bed (top view)", aspect="equal")
    ax[0].legend(loc="upper right", fontsize=8)
    t = log["t"]
    ax[1].plot(t, log["normal_force"].sum(1) / weight, lw=0.8)
    ax[1].axhline(1.0, color="k", ls="--", lw=0.8)
    ax[1].set(xlabel="t (s)", ylabel="Σ normal force / weight", title="ground support")
    ax[2].plot(t, log["com"][:, 1] - log["com"][0, 1], label="com y − y0 (m)")
    ax[2].plot(t, log["com"][:, 2], label="com z (m)")
    ax[2].set(xlabel="t (s)", title="centre of mass")
    ax[2].legend(fontsize=8)
    fig.suptitle(f"{title}: {summary['displacement_per_cycle']:.3f} m/cycle, "
                 f"diverged {summary['diverged']}")  # fmt: skip
    fig.tight_layout()
    return fig


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpu", action="store_true", help="the coarse soft bed for a CPU")
    ap.add_argument("--duration", type=float, help="simulated seconds (default: sim.duration)")
    ap.add_argument("--out", default="runs/sidewinding_dem", help="output folder")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    overrides = (CPU if args.cpu else []) + list(args.set)
    if args.duration is not None:
        overrides.append(f"sim.duration={args.duration}")
    cfg = load_config(CONFIG, overrides)
    io.check_out_dir(args.out, clear=("summary.json",))
    say("building the bed and the robot...")
    simulation = make_simulation(cfg)
    g = simulation.model.ground
    say(f"bed: {g.dem.n_clumps} clumps ({g.dem.n_spheres} spheres), {g.n_sub} DEM sub-steps per "
        f"robot step, K {g.dem.K}")  # fmt: skip
    final, log, wall, _ = run(simulation, progress=say)
    summary = write_outputs(args.out, simulation, log, final, wall)
    pos = np.asarray(final.ground.dem.pos)
    io.write_npz(os.path.join(args.out, "final_grains.npz"), pos=pos)
    import matplotlib.pyplot as plt

    logd = {k: np.asarray(v) for k, v in log._asdict().items()}
    fig = plot(logd, pos, robot_weight(simulation), summary, cfg.name)
    io.save_figure(fig, os.path.join(args.out, "sidewinding_dem.png"))
    plt.close(fig)
    keys = ("diverged", "divergence_reason", "net_displacement", "displacement_per_cycle",
            "total_mean_normal_force", "max_penetration", "steps", "wall_time_s",
            "ground_diagnostics")  # fmt: skip
    for k in keys:
        say(f"{k}: {summary.get(k)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""DEM throughput benchmark: clump-steps/s of the full step (3-sphere triangular_flat clumps,
sphere–sphere + walls, neighbour rebuild every 40 steps, float32) at several bed sizes.

    python benchmarks/bench_dem.py [--sizes 25000 200000 1000000] [--steps 400] [--quick]

Beds are HCP lattices at 0.95 × the contact distance of the clump extent with random
orientations, settled for nothing (dense static contacts from step 0), seed material (E = 1e8,
h = 5e-6). Writes benchmarks/results/dem_<device>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

import cobrax  # noqa: F401
from cobrax.dem import bed as bedmod
from cobrax.dem import clumps, materials
from cobrax.dem import simulate as sim
from cobrax.dem.tumble import DEFAULTS
from cobrax.dem.wheel import wheel_params


def make_case(n_target: int, scale=0.02, spacing_factor=2.45, K=32, W=12):
    tmpl = clumps.get_template("triangular_flat", scale)
    s = spacing_factor * scale
    pts_per_m3 = np.sqrt(2) / s**3
    depth = 0.3
    area = n_target / (pts_per_m3 * depth)
    ly = float(np.sqrt(area / 5.0))
    lx = 5.0 * ly
    pos, quat = bedmod.fill_hcp(tmpl, (lx, ly, 1.0), depth, s, 0)
    model = bedmod.bed_model(tmpl, len(pos), (lx, ly), depth + 0.1, K=K, W=W, rebuild_every=40)
    mat = materials.make_materials(DEFAULTS["materials"], DEFAULTS["pairs"])
    params = sim.make_params(
        tmpl,
        mat,
        2600.0,
        5e-6,
        sim.tilted_gravity(9.8, 24.0),
        sim.box_planes(lx, ly),
        wheel_params(),
    )
    return model, params, sim.init_state(model, pos, quat)


def bench(n: int, steps: int):
    model, params, state = make_case(n)
    n_chunks = max(1, steps // model.rebuild_every)
    model, state, err = sim.run_frames(model, params, state, 1, n_chunks)  # compile + realloc
    f = sim.advance_jit(model, n_chunks)
    jax.block_until_ready(f(params, state))
    t = time.perf_counter()
    out = f(params, state)
    jax.block_until_ready(out)
    dt = time.perf_counter() - t
    nsteps = n_chunks * model.rebuild_every
    return {
        "clumps": model.n_clumps,
        "spheres": model.n_spheres,
        "K": model.K,
        "W": model.W,
        "steps": nsteps,
        "seconds": dt,
        "clump_steps_per_s": model.n_clumps * nsteps / dt,
        "error": err,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[25_000, 200_000, 1_000_000])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--quick", action="store_true", help="tiny CPU run (2k clumps, 80 steps)")
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.steps = [2000], 80
    dev = jax.devices()[0]
    name = getattr(dev, "device_kind", dev.platform).replace(" ", "_")
    rows = [bench(n, args.steps) for n in args.sizes]
    print(f"device {name}  jax {jax.__version__}  float32")
    print(f"{'clumps':>10} {'spheres':>10} {'K':>4} {'steps':>6} {'s':>8} {'clump-steps/s':>14}")
    for r in rows:
        print(
            f"{r['clumps']:>10} {r['spheres']:>10} {r['K']:>4} {r['steps']:>6} "
            f"{r['seconds']:>8.2f} {r['clump_steps_per_s']:>14.3e}"
        )
    out = {
        "device": name,
        "platform": dev.platform,
        "jax": jax.__version__,
        "dtype": "float32",
        "quick": args.quick,
        "results": rows,
    }
    d = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, f"dem_{name}.json"), "w") as fh:
        json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()

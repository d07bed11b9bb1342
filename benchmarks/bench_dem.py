"""DEM throughput benchmark: clump-steps/s of the full step (3-sphere triangular_flat clumps,
sphere–sphere + walls, neighbour rebuild every 40 steps, float32) at several bed sizes, and the
step rate of the seed tumbling case (configs/tumble_dem.yaml: default bed with the wheel).

    python benchmarks/bench_dem.py --quick                       # CPU smoke run (~1 min)
    python benchmarks/bench_dem.py --sizes 25000,200000,1000000  # GPU, each size well < 2 min
    python benchmarks/bench_dem.py --sizes 25000 --no-seed       # skip the seed-case timing

Beds are **lattice-only** (not settled): HCP lattices at pitch 2.45 × scale (just above the clump
extent 2.42 × scale, so clumps start almost touching) with random orientations, under 24°-tilted
gravity, seed material (E = 1e8, h = 5e-6). Such a lattice has almost no neighbours (measured:
at most 1 candidate per sphere), but the step evaluates the contact law on all K slots of every
sphere whether filled or not, so its cost per step is set by K, not by the occupancy: timing at
the K a settled bed needs (``--K``) measures the production step without settling 1M grains.
Timing: one frame to compile and reallocate capacities, then ``--steps`` steps timed.

The seed case builds the default config's domain (5 × 1 m) filled to the settled bed height
(``--seed-depth``, 0.3 m) on the same lattice, puts the wheel on it and times the driven step
(wheel contacts included); from the rate it estimates the wall time of the 14 s seed run
(drop + drive, and an upper bound for settling at ``bed.settle_time``).

Writes benchmarks/results/dem_<device>.json or --out (device, jax version, dtype, clump-steps/s
per size and K, sphere count, neighbour capacity K, cell window W, and the seed-case estimate).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np
import yaml

import cobrax  # noqa: F401
from cobrax.dem import bed as bedmod
from cobrax.dem import clumps, materials, tumble
from cobrax.dem import simulate as sim
from cobrax.dem.tumble import DEFAULTS
from cobrax.dem.wheel import wheel_params

HERE = os.path.dirname(os.path.abspath(__file__))
SEED_CFG = os.path.join(HERE, "..", "configs", "tumble_dem.yaml")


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


def _time(model, params, state, steps: int):
    """Compile + reallocate on one frame, then time ``steps`` steps. Returns (model, row)."""
    n_chunks = max(1, steps // model.rebuild_every)
    t0 = time.perf_counter()
    model, state, err = sim.run_frames(model, params, state, 1, n_chunks)
    t_first = time.perf_counter() - t0
    f = sim.advance_jit(model, n_chunks)
    jax.block_until_ready(f(params, state))  # reallocation may have changed the program
    t = time.perf_counter()
    out = f(params, state)
    jax.block_until_ready(out)
    dt = time.perf_counter() - t
    nsteps = n_chunks * model.rebuild_every
    return model, {
        "clumps": model.n_clumps,
        "spheres": model.n_spheres,
        "K": model.K,
        "W": model.W,
        "skin": model.skin,
        "steps": nsteps,
        "seconds": dt,
        "first_frame_seconds": t_first,
        "steps_per_s": nsteps / dt,
        "clump_steps_per_s": model.n_clumps * nsteps / dt,
        "sphere_steps_per_s": model.n_spheres * nsteps / dt,
        "error": err,
        "reduce": sim.reduce_form(model.reduce),
    }


def bench(n: int, steps: int, K: int = 32, reduce: str = "auto") -> dict:
    model, params, state = make_case(n, K=K)
    return _time(model.replace(reduce=reduce), params, state, steps)[1]


def bench_seed(
    steps: int, depth: float, cfg_path=SEED_CFG, spacing_factor=2.45, K=13, reduce="auto"
) -> dict:
    """Step rate of the seed case (default config, neighbour capacity ``K``) on a lattice bed
    filled to ``depth``."""
    with open(cfg_path) as fh:
        raw = yaml.safe_load(fh)
    raw["simulation"]["K"] = int(K)  # a lattice has no contacts: K=auto would size K to none
    cfg = tumble.validate_config(raw)
    g, d = cfg["grains"], cfg["domain"]
    tmpl = clumps.get_template(g["template"], g["scale"])
    pos, quat = bedmod.fill_hcp(
        tmpl, (d["length"], d["width"], d["height"]), depth, spacing_factor * g["scale"], 0
    )
    bed = bedmod.Bed(pos, quat, {"lattice_only": True})
    model, params, state, z_s = tumble.setup(cfg, bed)
    model, row = _time(model.replace(reduce=reduce), params, state, steps)
    sc, b = cfg["simulation"], cfg["bed"]
    run_steps = (sc["drop_time"] + sc["duration"]) / sc["dt"]
    settle_steps = b["settle_time"] / b["settle_dt"]
    row.update(
        {
            "config": os.path.relpath(cfg_path, os.path.join(HERE, "..")),
            "lattice_depth": depth,
            "dt": sc["dt"],
            "drop_plus_duration_s": sc["drop_time"] + sc["duration"],
            "est_run_wall_s": run_steps / row["steps_per_s"],
            "est_settle_wall_s_upper": settle_steps / row["steps_per_s"],
        }
    )
    return row


def _sizes(s: str) -> list[int]:
    return [int(float(x)) for x in s.replace(" ", ",").split(",") if x]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sizes", type=_sizes, default=[25_000, 200_000, 1_000_000])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seed-steps", type=int, default=400)
    ap.add_argument("--seed-depth", type=float, default=0.3)
    ap.add_argument("--no-seed", action="store_true", help="skip the seed-case timing")
    ap.add_argument("--quick", action="store_true", help="tiny CPU run (2k clumps, 80 steps)")
    ap.add_argument(
        "--K",
        default="13,32",
        help="neighbour capacities to time (each size, each K; the seed case uses the first). "
        "13 is what K=auto gives a settled seed-grain bed at the default skin (at most 7 "
        "candidates per sphere: ceil(1.5 * 7) + 2); 32 was the old fixed default",
    )
    ap.add_argument("--reduce", default="auto", help="DEMModel.reduce form of the force and "
                    "torque sums: auto, fused, rows or flat")  # fmt: skip
    ap.add_argument("--out", default=None, help="JSON path (default results/dem_<device>.json)")
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.steps, args.seed_steps = [2000], 80, 40
    dev = jax.devices()[0]
    name = getattr(dev, "device_kind", dev.platform).replace(" ", "_")
    print(f"device {name}  jax {jax.__version__}  float32  (lattice-only beds, not settled)")
    hdr = ("clumps", 10), ("spheres", 10), ("K", 4), ("W", 4), ("steps", 6), ("s", 8)
    print(" ".join(f"{h:>{w}}" for h, w in hdr), f"{'clump-steps/s':>14}")
    rows = []
    Ks = [int(k) for k in args.K.split(",")]
    for n in args.sizes:
        for K in Ks:
            r = bench(n, args.steps, K, args.reduce)
            rows.append(r)
            print(
                f"{r['clumps']:>10} {r['spheres']:>10} {r['K']:>4} {r['W']:>4} {r['steps']:>6} "
                f"{r['seconds']:>8.2f} {r['clump_steps_per_s']:>14.3e}",
                flush=True,
            )
    seed = None
    if not args.no_seed:
        seed = bench_seed(args.seed_steps, 0.1 if args.quick else args.seed_depth, K=Ks[0],
                          reduce=args.reduce)  # fmt: skip
        print(
            f"seed case ({seed['config']}, lattice depth {seed['lattice_depth']} m, wheel on): "
            f"{seed['clumps']} clumps, K={seed['K']}, {seed['steps_per_s']:.1f} steps/s = "
            f"{seed['clump_steps_per_s']:.3e} clump-steps/s -> est. "
            f"{seed['est_run_wall_s'] / 3600:.2f} h for {seed['drop_plus_duration_s']:.1f} s "
            f"simulated at dt={seed['dt']:g} (+ <= {seed['est_settle_wall_s_upper'] / 3600:.2f} h "
            "settling)"
        )
    out = {
        "device": name,
        "platform": dev.platform,
        "jax": jax.__version__,
        "dtype": "float32",
        "reduce": args.reduce,
        "quick": args.quick,
        "beds": "lattice-only (HCP pitch 2.45 x scale, random orientations, not settled)",
        "results": rows,
        "seed_case": seed,
    }
    path = args.out or os.path.join(HERE, "results", f"dem_{name}.json")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(out, fh, indent=2)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()

"""DEM throughput benchmark: clump-steps/s of the full step (3-sphere triangular_flat clumps,
sphere–sphere + walls, neighbour rebuild every 40 steps, float32) at several bed sizes, and the
step rate of the seed tumbling case (configs/tumble_ring_dem.yaml: COBRA's ring on the seed bed,
through the tumbler of cobrax/tumbling.py).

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

The seed case builds the seed config's bed (5 × 1 m) filled to the settled bed height
(``--seed-depth``, 0.3 m) on the same lattice, puts the ring on it and times the tumbler's
compiled frame (DEM sub-steps with the ring's capsule contacts included); from the rate it
estimates the wall time of the 14 s seed run (drop + drive, and an upper bound for settling at
``bed.settle_time``).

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

import cobrax  # noqa: F401
from cobrax.config import from_dict, safe_load
from cobrax.dem import bed as bedmod
from cobrax.dem import clumps, materials
from cobrax.dem import simulate as sim
from cobrax.dem.ground import DEMSection
from cobrax.tumbling import TumbleConfig, frame_jit, make_tumbler

HERE = os.path.dirname(os.path.abspath(__file__))
SEED_CFG = os.path.join(HERE, "..", "configs", "tumble_ring_dem.yaml")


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
    sec = DEMSection()
    mat = materials.make_materials(sec.merged_materials(), sec.merged_pairs())
    params = sim.make_params(
        tmpl,
        mat,
        2600.0,
        5e-6,
        sim.tilted_gravity(9.8, 24.0),
        sim.box_planes(lx, ly),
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


def bench_seed(frames: int, depth: float, cfg_path=SEED_CFG, spacing_factor=2.45, K=13) -> dict:
    """Step rate of the seed case (``cfg_path``, neighbour capacity ``K``) on a lattice bed
    filled to ``depth``: the tumbler's compiled frame, one call to compile, then ``frames``
    timed."""
    with open(cfg_path) as fh:
        raw = safe_load(fh)
    raw["terrain"]["dem"]["K"] = int(K)  # a lattice has no contacts: K=auto would size K to none
    cfg = from_dict(TumbleConfig, raw, "")
    sec = cfg.terrain.dem
    tmpl = clumps.get_template(sec.grains.template, sec.grains.scale)
    L, W = sec.size
    pitch = spacing_factor * sec.grains.scale
    pos, quat = bedmod.fill_hcp(tmpl, (L, W, 2 * depth), depth, pitch, 0)
    bed = bedmod.Bed(pos, quat, {"lattice_only": True})
    tum, params, st, _ = make_tumbler(cfg, bed=bed)
    t0 = time.perf_counter()
    st1, rec = frame_jit(tum, params, st)
    jax.block_until_ready(st1.p)
    t_first = time.perf_counter() - t0
    t = time.perf_counter()
    for _ in range(frames):
        st1, rec = frame_jit(tum, params, st1)
    jax.block_until_ready(st1.p)
    dt = time.perf_counter() - t
    g = tum.ground
    sub_steps = frames * tum.log_every * g.n_sub
    diag = g.diagnostics(st1.ground)
    run_steps = (cfg.motion.drop_time + cfg.sim.duration) / sec.dt
    settle_steps = sec.bed.settle_time / sec.bed.settle_dt
    rate = sub_steps / dt
    return {
        "config": os.path.relpath(cfg_path, os.path.join(HERE, "..")),
        "body": cfg.body.kind,
        "clumps": g.dem.n_clumps,
        "spheres": g.dem.n_spheres,
        "K": g.dem.K,
        "W": g.dem.W,
        "lattice_depth": depth,
        "frames": frames,
        "steps": sub_steps,
        "seconds": dt,
        "first_frame_seconds": t_first,
        "steps_per_s": rate,
        "clump_steps_per_s": g.dem.n_clumps * rate,
        "dt": sec.dt,
        "drop_plus_duration_s": cfg.motion.drop_time + cfg.sim.duration,
        "est_run_wall_s": run_steps / rate,
        "est_settle_wall_s_upper": settle_steps / rate,
        "flags": diag,
    }


def _sizes(s: str) -> list[int]:
    return [int(float(x)) for x in s.replace(" ", ",").split(",") if x]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sizes", type=_sizes, default=[25_000, 200_000, 1_000_000])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seed-frames", type=int, default=2, help="timed frames of the seed case")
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
        args.sizes, args.steps, args.seed_frames = [2000], 80, 1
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
        seed = bench_seed(args.seed_frames, 0.1 if args.quick else args.seed_depth, K=Ks[0])
        print(
            f"seed case ({seed['config']}, lattice depth {seed['lattice_depth']} m, "
            f"{seed['body']} on): "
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

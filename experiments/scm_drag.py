"""Horizontal capsule on SCM soil: settles, then is dragged sideways at constant speed (z free).

    python experiments/scm_drag.py --radius 0.03 --length 0.14 --mass 0.5 --speed 0.05 \
        --duration 2 [--bulldozing] --out drag.csv [--soil seed_sand] [--set c=100] [--settle 0.5]

The capsule axis is along y (its inner segment of length --length, plus the two caps), motion
along +x. CSV columns t,x,z,fx,fz (SI; f = soil force on the capsule, fx < 0 resists the drag).
"""

from __future__ import annotations

import argparse

import cobrax  # noqa: F401  (JAX flags)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--radius", type=float, default=0.03, help="capsule radius (m)")
    ap.add_argument("--length", type=float, default=0.14, help="inner segment length (m)")
    ap.add_argument("--mass", type=float, default=0.5, help="capsule mass (kg)")
    ap.add_argument("--speed", type=float, default=0.05, help="drag speed (m/s)")
    ap.add_argument("--duration", type=float, default=2.0, help="drag time after settling (s)")
    ap.add_argument("--settle", type=float, default=0.5, help="settling time before drag (s)")
    ap.add_argument("--bulldozing", action="store_true", help="enable bulldozing")
    ap.add_argument("--out", required=True, help="output CSV")
    from cobrax.soil.driver import (
        add_soil_args,
        config_from_args,
        horizontal_capsule_rot,
        run_single_body,
        write_csv,
    )

    add_soil_args(ap)
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cobrax.soil import make_scm

    dtype = jnp.float64 if args.x64 else jnp.float32
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    extent = args.length + 2 * args.radius  # the capsule's full length
    cfg = config_from_args(args, bulldozing=args.bulldozing)
    travel = args.speed * args.duration
    cfg["size"] = [max(args.grid, 2 * travel + 4 * extent), max(args.grid, 2 * extent)]
    model, params = make_scm(cfg, 1, dtype=dtype, kinds=("capsule",), extent=extent / 2)
    d = model.spacing
    x0 = -travel / 2
    n_steps = int(round((args.settle + args.duration) / args.dt))
    run = jax.jit(lambda p: run_single_body(
        model, p, radius=args.radius, half_length=args.length / 2,
        rot=horizontal_capsule_rot(dtype), x0=x0, y0=0.5 * d, z0=args.radius, mass=args.mass,
        dt=args.dt, n_steps=n_steps, speed=args.speed, settle_time=args.settle))  # fmt: skip
    traj, state = run(params)
    traj = jax.tree.map(np.asarray, traj)
    write_csv(args.out, traj)
    moving = traj["t"] >= args.settle + 0.2 * args.duration
    lev = np.asarray(state.level) - np.asarray(model.init(params).level)
    print(f"capsule r={args.radius} L={args.length} m={args.mass} kg on {args.soil}"
          f"{' +bulldozing' if args.bulldozing else ''}: settled sinkage "
          f"{(args.radius - traj['z'][int(args.settle / args.dt) - 1]) * 1000:.3f} mm, "
          f"mean drag fx {traj['fx'][moving].mean():.4f} N, "
          f"mean fz {traj['fz'][moving].mean():.3f} "
          f"N (weight {args.mass * 9.81:.3f}); rut depth {-lev.min() * 1000:.3f} mm, berm "
          f"{lev.max() * 1000:.3f} mm; overflow {int(state.overflow)}, off-grid "
          f"{int(state.off_grid)}; wrote {args.out}")  # fmt: skip


if __name__ == "__main__":
    main()

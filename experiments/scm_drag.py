"""One rigid body on SCM soil: settles, then is dragged at constant speed (z free).

    python experiments/scm_drag.py --radius 0.03 --length 0.14 --mass 0.5 --speed 0.05 \
        --duration 2 [--bulldozing] --out drag.csv [--soil seed_sand] [--set c=100] [--settle 0.5]

    # a plain cylinder dragged at a chosen position, writing the final height field
    python experiments/scm_drag.py --shape cylinder --radius 0.04 --length 0.2 --mass 1 \
        --pos 0.1,-0.15 --settle 0.5 --drag 1 --speed 0.1 --out cyl.csv --heightfield cyl.npz

    # a 10 x 10 x 5 cm box yawed 30 deg, dragged along y
    python experiments/scm_drag.py --shape box --size 0.1,0.1,0.05 --yaw 30 --mass 2 \
        --direction 90 --out box.csv

Default body: a capsule (radius --radius, inner segment --length plus the two caps) with its
axis along y (--axis across), started touching the surface at x = -travel/2, half a cell off the
y node line, and dragged along +x; the square grid (--grid) grows to hold the whole drag. --shape
cylinder (flat caps, full length --length) or box (--size LX,LY,LZ) replace it; --axis along /
vertical, --yaw/--pitch/--roll (deg, world z/y/x, applied after --axis) turn it; --pos X,Y[,Z]
places its centre (X,Y alone: lowest point on the surface z = 0), and the run stops with an error
if the body's path leaves the grid. Phases: --settle s under gravity (and --load N), then --drag
s at --speed m/s along --direction (deg from +x). CSV columns t,x,z,fx,fz (SI; f = soil force on
the body, fx < 0 resists a +x drag), with y and fy as well (t,x,y,z,fx,fy,fz) for a --direction
other than 0. --heightfield writes the final height field (.npz: level, level_init, sinkage,
x0, y0, spacing; see cobrax.soil.driver.write_heightfield).
"""

from __future__ import annotations

import argparse
import math

import cobrax  # noqa: F401  (JAX flags)


def main(argv=None):
    from cobrax.soil import driver

    ap = argparse.ArgumentParser(
        prog="scm_drag.py", description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )  # fmt: skip
    driver.add_body_args(ap, "capsule", radius=0.03, length=0.14, axis="across")
    ap.add_argument("--mass", type=driver.positive, default=0.5, help="body mass (kg)")
    ap.add_argument("--load", type=driver.nonnegative, default=0.0,
                    help="extra constant downward load (N)")  # fmt: skip
    ap.add_argument("--settle", type=driver.nonnegative, default=0.5,
                    help="settling time before the drag (s)")  # fmt: skip
    ap.add_argument("--drag", "--duration", dest="drag", type=driver.nonnegative, default=2.0,
                    help="drag time after settling (s)")  # fmt: skip
    ap.add_argument("--speed", type=driver.nonnegative, default=0.05, help="drag speed (m/s)")
    ap.add_argument("--direction", type=driver.finite, default=0.0,
                    help="drag direction in the x-y plane (deg from +x)")  # fmt: skip
    ap.add_argument("--bulldozing", action="store_true", help="enable bulldozing")
    ap.add_argument("--out", required=True, help="output CSV")
    ap.add_argument("--heightfield", default=None, metavar="FILE.npz",
                    help="write the final SCM height field here")  # fmt: skip
    driver.add_soil_args(ap)
    args = ap.parse_args(argv)
    body = driver.body_from_args(ap, args)
    n_steps = int(round((args.settle + args.drag) / args.dt))
    if n_steps < 1:
        ap.error("--drag: --settle plus --drag must last at least one --dt step")
    cfg = driver.config_from_args(args, bulldozing=args.bulldozing)
    a = math.radians(args.direction)
    u = tuple(0.0 if abs(c) < 1e-12 else c for c in (math.cos(a), math.sin(a)))
    travel = args.speed * args.drag
    # room for the travel plus four body lengths along the drag, two across it
    size = lambda t: max(args.grid, 2 * t + 8 * body.extent if t > 0 else 4 * body.extent)  # noqa: E731
    cfg["size"] = [size(travel * abs(u[0])), size(travel * abs(u[1]))]
    d = cfg["spacing"]
    if body.pos is None:
        x0, y0, z0 = -travel / 2 * u[0], 0.5 * d - travel / 2 * u[1], body.low
    else:
        x0, y0 = body.pos[:2]
        z0 = body.pos[2] if len(body.pos) == 3 else body.low
    driver.check_on_grid(ap, body, cfg, [(x0, y0), (x0 + travel * u[0], y0 + travel * u[1])])
    driver.check_outputs(ap, out=args.out, heightfield=args.heightfield)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from cobrax.soil import make_scm

    dtype = jnp.float64 if args.x64 else jnp.float32
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    try:
        model, params = make_scm(cfg, 1, dtype=dtype, kinds=(body.kind,), extent=body.extent)
    except ValueError as e:
        ap.error(f"--grid/--window: {e}")
    run = jax.jit(lambda p: driver.run_single_body(
        model, p, **driver.body_kwargs(body), x0=x0, y0=y0, z0=z0, mass=args.mass, dt=args.dt,
        n_steps=n_steps, speed=args.speed, settle_time=args.settle, direction=u,
        load=args.load))  # fmt: skip
    traj, state = run(params)
    traj = jax.tree.map(np.asarray, traj)
    cols = ("t", "x", "z", "fx", "fz") if u[1] == 0 else ("t", "x", "y", "z", "fx", "fy", "fz")
    driver.write_csv(args.out, traj, columns=cols)
    if args.heightfield:
        driver.write_heightfield(args.heightfield, model, params, state)
    moving = traj["t"] >= args.settle + 0.2 * args.drag
    if not moving.any():
        moving = traj["t"] >= traj["t"][-1]
    drag = traj["fx"] * u[0] + traj["fy"] * u[1]
    lev = np.asarray(state.level) - np.asarray(model.init(params).level)
    i_settled = int(args.settle / args.dt) - 1
    settled = (f"settled sinkage {(z0 - traj['z'][i_settled]) * 1000:.3f} mm, "
               if i_settled >= 0 else "")  # fmt: skip
    dims = (f"r={args.radius} L={2 * body.half_length}" if body.kind != "box" else
            "size " + "x".join(f"{2 * h:g}" for h in body.half_extents))  # fmt: skip
    print(f"{body.kind} {dims} m={args.mass} kg on {args.soil}"
          f"{' +bulldozing' if args.bulldozing else ''}: {settled}"
          f"mean drag f{'x' if u[1] == 0 else '.u'} {drag[moving].mean():.4f} N, "
          f"mean fz {traj['fz'][moving].mean():.3f} "
          f"N (weight {args.mass * 9.81:.3f}); rut depth {-lev.min() * 1000:.3f} mm, berm "
          f"{lev.max() * 1000:.3f} mm; overflow {int(state.overflow)}, off-grid "
          f"{int(state.off_grid)}; wrote {args.out}"
          f"{' and ' + args.heightfield if args.heightfield else ''}")  # fmt: skip


if __name__ == "__main__":
    main()

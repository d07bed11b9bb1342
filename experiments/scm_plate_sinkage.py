"""Rigid body (default: a box plate) dropped from rest onto flat SCM soil (only z free).

    python experiments/scm_plate_sinkage.py --mass 10 --size 0.2 --height 0.05 --duration 2 \
        --out plate.csv [--soil seed_sand] [--set K_phi=6e4] [--spacing 0.02] [--dt 1e-3]

    # quasi-static loading: a 400 N load ramped over 1.5 s on a damped plate, final height field
    python experiments/scm_plate_sinkage.py --mass 5 --load 400 --load-ramp 1.5 --damping 3000 \
        --duration 2.5 --out plate_qs.csv --heightfield plate_qs.npz

    # a disc (vertical cylinder, radius 0.1 m, 5 cm thick) at a chosen position
    python experiments/scm_plate_sinkage.py --shape cylinder --radius 0.1 --length 0.05 \
        --mass 10 --pos 0.05,0.05 --out disc.csv --heightfield disc.npz

The plate starts just touching the soil, centred half a cell off the node lines so that no ray
grazes an edge (docs/scm.md §4 item 6): a 0.2 m plate at 2 cm covers exactly 10 x 10 nodes. A drop
overshoots the quasi-static Bekker-Wong sinkage (plastic memory, docs/scm.md §6); the summary
prints both (for an upright box). --size LX,LY,LZ sets a non-square box; --shape cylinder or
capsule (--radius, --length; --axis vertical by default) replace the box; --yaw/--pitch/--roll
(deg) turn the body and --pos X,Y[,Z] places its centre (X,Y alone: lowest point on the surface).
Loading: gravity on --mass, plus --load N ramped linearly over --load-ramp s, against an optional
body damper --damping N s/m. CSV columns t,x,z,fx,fz (SI; z of the body centre, f the soil force
on it). --heightfield writes the final height field (.npz: level, level_init, sinkage, x0, y0,
spacing; see cobrax.soil.driver.write_heightfield).
"""

from __future__ import annotations

import argparse

import cobrax  # noqa: F401  (JAX flags)


def main(argv=None):
    from cobrax.soil import driver

    ap = argparse.ArgumentParser(
        prog="scm_plate_sinkage.py", description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )  # fmt: skip
    driver.add_body_args(ap, "box", size="0.2", height=0.05, axis="vertical")
    ap.add_argument("--mass", type=driver.positive, required=True, help="body mass (kg)")
    ap.add_argument("--load", type=driver.nonnegative, default=0.0,
                    help="extra downward load (N), reached after --load-ramp")  # fmt: skip
    ap.add_argument("--load-ramp", type=driver.nonnegative, default=0.0,
                    help="time over which --load ramps up from 0 (s; 0: at once)")  # fmt: skip
    ap.add_argument("--damping", type=driver.nonnegative, default=0.0,
                    help="body damper on the vertical velocity (N s/m)")  # fmt: skip
    ap.add_argument("--duration", type=driver.nonnegative, default=2.0, help="simulated time (s)")
    ap.add_argument("--out", required=True, help="output CSV")
    ap.add_argument("--heightfield", default=None, metavar="FILE.npz",
                    help="write the final SCM height field here")  # fmt: skip
    driver.add_soil_args(ap)
    args = ap.parse_args(argv)
    body = driver.body_from_args(ap, args)
    n_steps = int(round(args.duration / args.dt))
    if n_steps < 1:
        ap.error("--duration: must last at least one --dt step")
    cfg = driver.config_from_args(args)
    d = cfg["spacing"]
    if body.pos is None:
        # Half a cell off the node lines (nodes at x0 + i d); x0 is a multiple of d from 0.
        xc = yc = 0.5 * d
        z0 = body.low
    else:
        xc, yc = body.pos[:2]
        z0 = body.pos[2] if len(body.pos) == 3 else body.low
    driver.check_on_grid(ap, body, cfg, [(xc, yc)])
    driver.check_outputs(ap, out=args.out, heightfield=args.heightfield)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from cobrax.soil import make_scm
    from cobrax.soil.params import bekker_wong_sinkage

    dtype = jnp.float64 if args.x64 else jnp.float32
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    extent = body.extent
    if body.kind == "box":
        # a square plate's corners are side/sqrt(2) from its centre; 0.75 side keeps a margin
        extent = max(extent, 0.75 * 2 * max(body.half_extents[:2]))
    try:
        model, params = make_scm(cfg, 1, dtype=dtype, kinds=(body.kind,), extent=extent)
    except ValueError as e:
        ap.error(f"--grid/--window: {e}")
    run = jax.jit(lambda p: driver.run_single_body(
        model, p, **driver.body_kwargs(body), x0=xc, y0=yc, z0=z0, mass=args.mass, dt=args.dt,
        n_steps=n_steps, damping=args.damping, load=args.load,
        load_ramp=args.load_ramp))  # fmt: skip
    traj, state = run(params)
    traj = jax.tree.map(np.asarray, traj)
    driver.write_csv(args.out, traj)
    if args.heightfield:
        driver.write_heightfield(args.heightfield, model, params, state)
    sink = z0 - traj["z"][-1]
    weight = args.mass * 9.81 + args.load
    upright = body.kind == "box" and np.allclose(body.rot, np.eye(3))
    lx, ly = 2 * body.half_extents[0], 2 * body.half_extents[1]
    ref = ""
    if upright and lx == ly:
        # Node coverage of the plate: nodes strictly inside [xc - size/2, xc + size/2].
        nodes = np.arange(-model.nx, model.nx) * d
        m = int(np.sum(np.abs(nodes - xc) < lx / 2))
        my = int(np.sum(np.abs(nodes - yc) < ly / 2))
        if m > 1 and m == my:
            s = params.soil
            area, b = m * m * d * d, 2 * ((m - 1) * d) ** 2 / (4 * (m - 1) * d)
            z_bw = bekker_wong_sinkage(weight, area, b, float(s.K_c), float(s.K_phi), float(s.n))
            ref = (f"; quasi-static Bekker-Wong ({m}x{m} nodes, b={b:.4f} m) "
                   f"{z_bw * 1000:.3f} mm")  # fmt: skip
    name = f"plate {lx:g} m" if upright and lx == ly else body.kind
    print(f"{name}, {args.mass} kg on {args.soil}: final sinkage "
          f"{sink * 1000:.3f} mm, "
          f"max {(z0 - traj['z'].min()) * 1000:.3f} mm{ref}; final Fz {traj['fz'][-1]:.2f} N "
          f"(weight{' + load' if args.load else ''} {weight:.2f} N); overflow "
          f"{int(state.overflow)}, off-grid {int(state.off_grid)}; wrote {args.out}"
          f"{' and ' + args.heightfield if args.heightfield else ''}")  # fmt: skip


if __name__ == "__main__":
    main()

"""Rigid box plate dropped from rest onto flat SCM soil (only z free).

    python experiments/scm_plate_sinkage.py --mass 10 --size 0.2 --height 0.05 --duration 2 \
        --out plate.csv [--soil seed_sand] [--set K_phi=6e4] [--spacing 0.02] [--dt 1e-3]

The plate starts just touching the soil, centred half a cell off the node lines so that no ray
grazes an edge (docs/scm.md §4 item 6): a 0.2 m plate at 2 cm covers exactly 10 x 10 nodes. A drop
overshoots the quasi-static Bekker-Wong sinkage (plastic memory, docs/scm.md §6); the summary
prints both. CSV columns t,x,z,fx,fz (SI; z of the plate centre, f the soil force on the plate).
"""

from __future__ import annotations

import argparse

import cobrax  # noqa: F401  (JAX flags)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mass", type=float, required=True, help="plate mass (kg)")
    ap.add_argument("--size", type=float, default=0.2, help="plate side (m)")
    ap.add_argument("--height", type=float, default=0.05, help="plate thickness (m)")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated time (s)")
    ap.add_argument("--out", required=True, help="output CSV")
    from cobrax.soil.driver import add_soil_args, config_from_args, run_single_body, write_csv

    add_soil_args(ap)
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cobrax.soil import make_scm
    from cobrax.soil.params import bekker_wong_sinkage

    dtype = jnp.float64 if args.x64 else jnp.float32
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    cfg = config_from_args(args)
    # the plate's corners are size/sqrt(2) from its centre; 0.75 size keeps a margin for tilt
    model, params = make_scm(cfg, 1, dtype=dtype, kinds=("box",), extent=0.75 * args.size)
    d = model.spacing
    # Half a cell off the node lines (nodes at x0 + i d); x0 is a multiple of d from 0.
    xc = yc = 0.5 * d
    n_steps = int(round(args.duration / args.dt))
    run = jax.jit(lambda p: run_single_body(
        model, p, half_extents=(args.size / 2, args.size / 2, args.height / 2), x0=xc, y0=yc,
        z0=args.height / 2, mass=args.mass, dt=args.dt, n_steps=n_steps))  # fmt: skip
    traj, state = run(params)
    traj = jax.tree.map(np.asarray, traj)
    write_csv(args.out, traj)
    # Node coverage of the plate: nodes strictly inside [xc - size/2, xc + size/2].
    nodes = np.arange(-model.nx, model.nx) * d
    m = int(np.sum(np.abs(nodes - xc) < args.size / 2))
    s = params.soil
    area, b = m * m * d * d, 2 * ((m - 1) * d) ** 2 / (4 * (m - 1) * d)
    z_bw = bekker_wong_sinkage(args.mass * 9.81, area, b, float(s.K_c), float(s.K_phi), float(s.n))
    sink = args.height / 2 - traj["z"][-1]
    print(f"plate {args.size} m, {args.mass} kg on {args.soil}: final sinkage "
          f"{sink * 1000:.3f} mm, "
          f"max {(args.height / 2 - traj['z'].min()) * 1000:.3f} mm; quasi-static Bekker-Wong "
          f"({m}x{m} nodes, b={b:.4f} m) {z_bw * 1000:.3f} mm; final Fz {traj['fz'][-1]:.2f} N "
          f"(weight {args.mass * 9.81:.2f} N); overflow {int(state.overflow)}, off-grid "
          f"{int(state.off_grid)}; wrote {args.out}")  # fmt: skip


if __name__ == "__main__":
    main()

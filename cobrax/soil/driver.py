"""Single rigid body on SCM soil: the driver shared by the plate / drag experiments and tests.

The body moves in the x-z plane: z is free (semi-implicit Euler, gravity g), x is prescribed
(x0 for t < settle_time, then x0 + speed (t - settle_time)); orientation is fixed. The soil force
is computed from the state at t_n (explicit coupling) and then the body is advanced:

    v_z <- v_z + dt (F_z - c v_z - m g + F_ext(t)) / m ;  z <- z + dt v_z

``damping`` c (N s/m) is an optional body damper for quasi-static tests, ``load_ramp`` an
optional extra downward load ramping linearly from 0 to ``load`` N over ``load_ramp`` s.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from cobrax.contact.base import Kinematics, LinkShape


def run_single_body(model, params, *, radius=0.0, half_length=0.0, half_extents=(0.0, 0.0, 0.0),
                    rot=None, x0=0.0, y0=0.0, z0=0.0, mass=1.0, dt=1e-3, n_steps=1000,
                    speed=0.0, settle_time=0.0, damping=0.0, load=0.0, load_ramp=0.0,
                    gravity=9.81, state=None):  # fmt: skip
    """Roll one body over ``n_steps``. Returns (traj, final_state) with traj a dict of (n_steps,)
    arrays t, x, z, fx, fz (forces from the soil, world frame) and vz, sinkage.
    Traceable in every float argument except n_steps (static)."""
    dtype = params.surface.z0.dtype
    f = lambda v: jnp.asarray(v, dtype)
    rot = jnp.eye(3, dtype=dtype) if rot is None else f(rot)
    shape = LinkShape(radius=f(radius)[None], half_length=f(half_length)[None], mass=f(mass)[None])
    ext = f(half_extents)[None]
    if state is None:
        state = model.init(params)
    mass, dt, speed = f(mass), f(dt), f(speed)

    def body(carry, i):
        st, z, vz = carry
        t = i.astype(dtype) * dt
        moving = t >= settle_time
        x = x0 + speed * jnp.maximum(t - settle_time, 0.0)
        vx = jnp.where(moving, speed, 0.0)
        c = jnp.stack([x, f(y0) + 0.0 * x, z])[None]
        kin = Kinematics(center=c, rot=rot[None], com=c, vel=jnp.stack([vx, 0.0 * vx, vz])[None],
                         omega=jnp.zeros((1, 3), dtype))  # fmt: skip
        out, st = model.step(params, st, kin, shape, dt, ext)
        fx, fz = out.wrench[0, 0], out.wrench[0, 2]
        ramp = jnp.where(load_ramp > 0, jnp.clip(t / jnp.maximum(load_ramp, 1e-12), 0.0, 1.0), 1.0)
        az = (fz - damping * vz - load * ramp) / mass - gravity
        vz_new = vz + dt * az
        z_new = z + dt * vz_new
        rec = dict(t=t, x=x, z=z, fx=fx, fz=fz, vz=vz, sinkage=out.penetration[0])
        return (st, z_new, vz_new), rec

    (state, _, _), traj = lax.scan(body, (state, f(z0), f(0.0)), jnp.arange(n_steps))
    return traj, state


def write_csv(path, traj, columns=("t", "x", "z", "fx", "fz")):
    """Write the trajectory atomically (temp file in the same directory, then os.replace)."""
    import os
    import tempfile

    import numpy as np

    cols = np.stack([np.asarray(traj[c], dtype=float) for c in columns], axis=1)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp_", suffix=".csv")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(",".join(columns) + "\n")
            np.savetxt(fh, cols, delimiter=",", fmt="%.9g")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def horizontal_capsule_rot(dtype=jnp.float32):
    """Geom frame whose axis (third column) is along -y: a capsule lying across the x motion."""
    return jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype)


def add_soil_args(parser, grid=1.0):
    """argparse options shared by the SCM experiments."""
    parser.add_argument("--soil", default="seed_sand", help="soil preset name")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a soil parameter (Chrono names: K_phi, K_c, n, c, "
                             "phi_deg, k, K, R)")  # fmt: skip
    parser.add_argument("--spacing", type=float, default=0.02, help="grid spacing (m)")
    parser.add_argument("--dt", type=float, default=1e-3, help="time step (s)")
    parser.add_argument("--grid", type=float, default=grid, help="square soil patch side (m)")
    parser.add_argument("--window", type=int, default=None, help="window size (nodes)")
    parser.add_argument("--x64", action="store_true", help="run in float64")


def config_from_args(args, bulldozing=False):
    """SCM config dict from the shared options. The window is ``--window`` or ``"auto"``: pass
    the body's extent (largest distance of a body point from its centre, m) to ``make_scm``'s
    ``extent`` to size it (:func:`cobrax.soil.scm.fit_window`)."""
    overrides = {}
    for item in args.set:
        if "=" not in item:
            raise SystemExit(f"--set expects NAME=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        overrides[k.strip()] = float(v)
    window = args.window or "auto"
    return {
        "soil": args.soil, "overrides": overrides, "size": [args.grid, args.grid],
        "spacing": args.spacing, "window": window, "bulldozing": {"enabled": bool(bulldozing)},
    }  # fmt: skip

"""Single rigid body on SCM soil: the driver shared by the plate / drag experiments and tests.

z is free (semi-implicit Euler, gravity g), x-y is prescribed (x0, y0 for t < settle_time, then
moving at ``speed`` along the unit ``direction`` in the x-y plane, default +x); orientation is
fixed. The soil force
is computed from the state at t_n (explicit coupling) and then the body is advanced:

    v_z <- v_z + dt (F_z - c v_z - m g + F_ext(t)) / m ;  z <- z + dt v_z

``damping`` c (N s/m) is an optional body damper for quasi-static tests, ``load_ramp`` an
optional extra downward load ramping linearly from 0 to ``load`` N over ``load_ramp`` s.
"""

from __future__ import annotations

import argparse
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import lax

from cobrax.contact.base import Kinematics, LinkShape
from cobrax.soil.raycast import KINDS, footprint_aabb


def run_single_body(model, params, *, radius=0.0, half_length=0.0, half_extents=(0.0, 0.0, 0.0),
                    rot=None, x0=0.0, y0=0.0, z0=0.0, mass=1.0, dt=1e-3, n_steps=1000,
                    speed=0.0, settle_time=0.0, damping=0.0, load=0.0, load_ramp=0.0,
                    gravity=9.81, state=None, direction=(1.0, 0.0)):  # fmt: skip
    """Roll one body over ``n_steps``. Returns (traj, final_state) with traj a dict of (n_steps,)
    arrays t, x, y, z, fx, fy, fz (forces from the soil, world frame) and vz, sinkage.
    Traceable in every float argument except n_steps (static)."""
    dtype = params.surface.z0.dtype
    f = lambda v: jnp.asarray(v, dtype)
    rot = jnp.eye(3, dtype=dtype) if rot is None else f(rot)
    shape = LinkShape(radius=f(radius)[None], half_length=f(half_length)[None], mass=f(mass)[None])
    ext = f(half_extents)[None]
    if state is None:
        state = model.init(params)
    mass, dt, speed = f(mass), f(dt), f(speed)
    ux, uy = f(direction[0]), f(direction[1])

    def body(carry, i):
        st, z, vz = carry
        t = i.astype(dtype) * dt
        moving = t >= settle_time
        travel = speed * jnp.maximum(t - settle_time, 0.0)
        x = x0 + ux * travel
        y = f(y0) + uy * travel
        vx = jnp.where(moving, ux * speed, 0.0)
        vy = jnp.where(moving, uy * speed, 0.0)
        c = jnp.stack([x, y, z])[None]
        kin = Kinematics(center=c, rot=rot[None], com=c, vel=jnp.stack([vx, vy, vz])[None],
                         omega=jnp.zeros((1, 3), dtype))  # fmt: skip
        out, st = model.step(params, st, kin, shape, dt, ext)
        fx, fy, fz = out.wrench[0, 0], out.wrench[0, 1], out.wrench[0, 2]
        ramp = jnp.where(load_ramp > 0, jnp.clip(t / jnp.maximum(load_ramp, 1e-12), 0.0, 1.0), 1.0)
        az = (fz - damping * vz - load * ramp) / mass - gravity
        vz_new = vz + dt * az
        z_new = z + dt * vz_new
        rec = dict(t=t, x=x, y=y, z=z, fx=fx, fy=fy, fz=fz, vz=vz, sinkage=out.penetration[0])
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


# ------------------------------------------------------------------ body options of the CLIs
AXES = {
    # capsule/cylinder axis (the geom frame's third column) before yaw/pitch/roll; across is
    # horizontal_capsule_rot
    "across": ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),  # along -y
    "along": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0)),  # along +x
    "vertical": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),  # along +z
}


def _numbers(text, counts, form):
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(parts) not in counts or len(vals) != len(parts) or not all(map(math.isfinite, vals)):
        raise argparse.ArgumentTypeError(f"expected {form} (finite numbers), got {text!r}")
    return vals


def positive(text):
    """argparse type: a finite number > 0."""
    (v,) = _numbers(text, (1,), "a number")
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def nonnegative(text):
    """argparse type: a finite number >= 0."""
    (v,) = _numbers(text, (1,), "a number")
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


def finite(text):
    """argparse type: a finite number."""
    return _numbers(text, (1,), "a number")[0]


def position(text):
    """argparse type: X,Y,Z or X,Y (m)."""
    return _numbers(text, (2, 3), "X,Y,Z or X,Y")


def box_size(text):
    """argparse type: LX,LY,LZ or one side S (m), all > 0."""
    v = _numbers(text, (1, 3), "LX,LY,LZ or S")
    if not all(x > 0 for x in v):
        raise argparse.ArgumentTypeError(f"sides must be > 0, got {text!r}")
    return v


def add_body_args(parser, shape, radius=None, length=None, size=None, height=None, axis="across"):
    """argparse options for one rigid body on SCM: shape, dimensions and pose. The defaults are
    the calling script's (as strings where argparse should parse them, e.g. size="0.2"); a
    dimension left None must be given for the shapes that use it."""
    g = parser.add_argument_group("body")
    g.add_argument("--shape", choices=KINDS, default=shape, help="body shape")
    g.add_argument("--radius", type=positive, default=radius,
                   help="capsule / cylinder radius (m)")  # fmt: skip
    ln = g.add_mutually_exclusive_group()
    ln.add_argument("--length", type=positive, default=length,
                    help="capsule: inner segment length between the cap centres; cylinder: "
                         "full length between the flat caps (m)")  # fmt: skip
    ln.add_argument("--half-length", type=positive, default=None,
                    help="half of --length (m), instead of --length")  # fmt: skip
    g.add_argument("--size", type=box_size, default=size, metavar="LX,LY,LZ",
                   help="box sides in its own frame (m); one number S: an S x S box of "
                        "thickness --height")  # fmt: skip
    if height is not None:
        g.add_argument("--height", type=positive, default=height,
                       help="box thickness when --size is one number (m)")  # fmt: skip
    g.add_argument("--axis", choices=tuple(AXES), default=argparse.SUPPRESS,
                   help=f"capsule / cylinder axis before yaw/pitch/roll: across (y, across the "
                        f"x motion), along (x) or vertical (z) (default: {axis})")  # fmt: skip
    g.add_argument("--yaw", type=finite, default=0.0, help="rotation about world z (deg)")
    g.add_argument("--pitch", type=finite, default=0.0, help="rotation about world y (deg)")
    g.add_argument("--roll", type=finite, default=0.0, help="rotation about world x (deg)")
    g.add_argument("--pos", type=position, default=None, metavar="X,Y,Z",
                   help="initial centre (m); X,Y alone puts the lowest point on the surface "
                        "z = 0 (default: the script's start point, touching)")  # fmt: skip
    parser.set_defaults(_default_axis=axis)


class Body(NamedTuple):
    """A rigid body from :func:`add_body_args`' options: ``run_single_body`` arguments (kind,
    radius, half_length, half_extents, rot); ``extent``, which sizes the SCM window (it bounds
    the distance from the centre of every body point and of the footprint the step tests);
    ``low``, the centre's height above the body's lowest point; ``pos``, the --pos given (or
    None)."""

    kind: str
    radius: float
    half_length: float
    half_extents: tuple
    rot: np.ndarray
    extent: float
    low: float
    pos: tuple | None


def _rotation(axis_rot, yaw, pitch, roll):
    cz, sz = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    cy, sy = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))
    cx, sx = math.cos(math.radians(roll)), math.sin(math.radians(roll))
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    return rz @ ry @ rx @ np.array(axis_rot)


def body_from_args(ap, args):
    """The :class:`Body` of the parsed options; a missing or inconsistent one ends the program
    through ``ap.error`` (one line naming the option, exit status 2). The rotation is
    Rz(yaw) Ry(pitch) Rx(roll) applied to the --axis orientation (boxes: their own frame)."""
    kind = args.shape
    axis = getattr(args, "axis", None)
    if kind == "box":
        if axis is not None:
            ap.error("--axis: only for --shape cylinder or capsule (a box takes --yaw, --pitch, "
                     "--roll)")  # fmt: skip
        if args.size is None:
            ap.error("--size: required with --shape box")
        if len(args.size) == 1:
            if getattr(args, "height", None) is None:
                ap.error("--size: expected LX,LY,LZ for --shape box")
            lx = ly = args.size[0]
            lz = args.height
        else:
            lx, ly, lz = args.size
        h = (lx / 2, ly / 2, lz / 2)
        rot = _rotation(AXES["vertical"], args.yaw, args.pitch, args.roll)
        low = float(np.abs(rot[2]) @ np.array(h))
        return Body(kind, 0.0, 0.0, h, rot, float(np.linalg.norm(h)), low, args.pos)
    if args.radius is None:
        ap.error(f"--radius: required with --shape {kind}")
    hl = args.half_length if args.half_length is not None else None
    if hl is None:
        if args.length is None:
            ap.error(f"--length: required with --shape {kind}")
        hl = args.length / 2
    r = args.radius
    rot = _rotation(AXES[axis or args._default_axis], args.yaw, args.pitch, args.roll)
    az = abs(float(rot[2, 2]))
    if kind == "capsule":
        low = r + hl * az
    else:
        low = r * math.sqrt(max(1.0 - az * az, 0.0)) + hl * az
    # hl + r bounds the footprint the step tests (footprint_aabb, conservative for cylinders),
    # so the window it sizes never overflows
    return Body(kind, r, hl, (0.0, 0.0, 0.0), rot, hl + r, low, args.pos)


def body_kwargs(body):
    """``run_single_body`` shape arguments of a :class:`Body`."""
    return dict(radius=body.radius, half_length=body.half_length, half_extents=body.half_extents,
                rot=body.rot)  # fmt: skip


def check_on_grid(ap, body, cfg, points):
    """``ap.error`` naming --pos unless the body's footprint (the bounding box the SCM step tests,
    :func:`cobrax.soil.raycast.footprint_aabb`) at each (x, y) of ``points`` lies on the node
    grid of SCM config dict ``cfg``."""
    from cobrax.soil.config import SCMConfig

    c = SCMConfig.from_dict(cfg)
    (ny, nx), d = c.grid_shape, c.spacing
    gx0, gy0 = c.center[0] - (nx // 2) * d, c.center[1] - (ny // 2) * d
    for x, y in points:
        lo_x, hi_x, lo_y, hi_y, _ = (float(v) for v in footprint_aabb(
            body.kind, np.array([x, y, 0.0]), body.rot, body.radius, body.half_length,
            np.array(body.half_extents)))  # fmt: skip
        off_x = math.ceil((lo_x - gx0) / d) < 0 or math.floor((hi_x - gx0) / d) > nx - 1
        off_y = math.ceil((lo_y - gy0) / d) < 0 or math.floor((hi_y - gy0) / d) > ny - 1
        if off_x or off_y:
            ap.error(f"--pos: the body at x={x:.4g}, y={y:.4g} m reaches off the soil grid "
                     f"[{gx0:.4g}, {gx0 + (nx - 1) * d:.4g}] x [{gy0:.4g}, "
                     f"{gy0 + (ny - 1) * d:.4g}] m (footprint x {lo_x:.4g}..{hi_x:.4g}, y "
                     f"{lo_y:.4g}..{hi_y:.4g}); move it or raise --grid")  # fmt: skip


def check_outputs(ap, **paths):
    """``ap.error`` naming the option unless each given output file can be written."""
    from cobrax.io import OutputError, check_out_file

    for opt, path in paths.items():
        if path is None:
            continue
        try:
            check_out_file(path)
        except OutputError as e:
            ap.error(f"--{opt.replace('_', '-')}: {e}")


def write_heightfield(path, model, params, state):
    """Write the final SCM height field atomically (:func:`cobrax.io.write_npz`): ``level``
    (ny, nx) final surface height, ``level_init`` (ny, nx) the undeformed surface, ``sinkage`` =
    level_init - level (> 0 in a rut, < 0 on a berm), and the grid ``x0``, ``y0``, ``spacing``
    (node (ix, iy) at (x0 + ix spacing, y0 + iy spacing); arrays indexed [iy, ix]). Reads back
    with ``np.load(path, allow_pickle=False)``."""
    from cobrax import io

    level = np.asarray(model.heights(params, state))
    level_init = np.asarray(model.heights(params, model.init(params)))
    io.write_npz(path, level=level, level_init=level_init, sinkage=level_init - level,
                 x0=np.float64(model.x0), y0=np.float64(model.y0),
                 spacing=np.float64(model.spacing))  # fmt: skip

"""Exact analytic intersection of vertical (upward, +z) rays with capsules, cylinders and boxes.

Chrono's SCM casts, for each grid node at level h, a ray from h - 0.4 m up to h + 0.1 m and
takes the hit closest to the start, i.e. the **lowest surface crossing** in that window
(docs/scm.md §2.2). Chrono does this through Bullet, whose primitive ray tests are
approximate by millimetres; here every shape is intersected exactly and there is no collision
envelope (Chrono's ``ChSystemSMC`` default, envelope 0).

Each function takes ray positions ``xy`` (..., 2) and one body's pose, and returns the z of the
lowest point where the vertical line through ``xy`` enters the solid, or ``MISS`` (a large
finite sentinel, so masked arithmetic never meets inf) where it does not. Windowing to
[h - down, h + up] is done by :func:`in_window`. A ray starting *inside* a solid (entry below the
window start) reports no hit, like Bullet's ray test from inside a convex shape.

Gradients: square roots of the discriminants use the double-``where`` pattern so the derivative
is finite at grazing rays (where the exact derivative is infinite).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MISS = 1.0e6
_TINY = 1e-12


def _safe_sqrt(x):
    pos = x > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _sphere_low(xy, c, r):
    d2 = jnp.sum((xy - c[:2]) ** 2, axis=-1)
    disc = r * r - d2
    return jnp.where(disc >= 0.0, c[2] - _safe_sqrt(disc), MISS)


def _lateral_low(xy, c, a, r, h):
    """Lower crossing of the infinite cylinder (axis a through c, radius r) if its axial
    coordinate lies in [-h, h], else MISS. q(z') = q0 + z' e_z with q0 = (x - cx, y - cy, 0);
    |q - (q.a) a|^2 = r^2 is quadratic in z': A z'^2 + B z' + C = 0."""
    q0x, q0y = xy[..., 0] - c[0], xy[..., 1] - c[1]
    qa = q0x * a[0] + q0y * a[1]
    A = 1.0 - a[2] * a[2]
    B = -2.0 * qa * a[2]
    C = q0x * q0x + q0y * q0y - qa * qa - r * r
    disc = B * B - 4.0 * A * C
    ok = (A > 1e-9) & (disc >= 0.0)
    A_s = jnp.where(ok, A, 1.0)
    zl = (-B - _safe_sqrt(jnp.where(ok, disc, 0.0))) / (2.0 * A_s)
    t = qa + zl * a[2]
    ok = ok & (t >= -h) & (t <= h)
    return jnp.where(ok, c[2] + zl, MISS)


def ray_capsule(xy, center, axis, radius, half_length):
    """Lowest crossing with a capsule (segment center +- half_length*axis, radius). (...,)"""
    z = _lateral_low(xy, center, axis, radius, half_length)
    z = jnp.minimum(z, _sphere_low(xy, center + half_length * axis, radius))
    return jnp.minimum(z, _sphere_low(xy, center - half_length * axis, radius))


def ray_cylinder(xy, center, axis, radius, half_length):
    """Lowest crossing with a flat-capped cylinder (axis, half height half_length). (...,)"""
    z = _lateral_low(xy, center, axis, radius, half_length)
    q0x, q0y = xy[..., 0] - center[0], xy[..., 1] - center[1]
    qa = q0x * axis[0] + q0y * axis[1]
    az = axis[2]
    az_ok = jnp.abs(az) > 1e-9
    az_s = jnp.where(az_ok, az, 1.0)
    for sgn in (1.0, -1.0):
        zc = (sgn * half_length - qa) / az_s  # cap plane (q0 + z' e_z).a = +-h
        px, py, pz = q0x, q0y, zc
        along = px * axis[0] + py * axis[1] + pz * axis[2]
        perp2 = px * px + py * py + pz * pz - along * along
        ok = az_ok & (perp2 <= radius * radius)
        z = jnp.minimum(z, jnp.where(ok, center[2] + zc, MISS))
    return z


def ray_box(xy, center, rot, half_extents):
    """Lowest crossing with an oriented box (columns of rot = box axes). Slab test. (...,)"""
    # Ray p(z) = (x, y, 0) + z e_z; in the box frame o + z d with o = R^T (p0 - c), d = R^T e_z.
    p0 = jnp.stack([xy[..., 0] - center[0], xy[..., 1] - center[1], -center[2] * jnp.ones_like(
        xy[..., 0])], axis=-1)  # fmt: skip
    o = p0 @ rot  # (..., 3): (R^T p0)_i = sum_k p0_k R_ki
    d = rot[2, :]  # R^T e_z
    lo = jnp.full(xy.shape[:-1], -jnp.inf)
    hi = jnp.full(xy.shape[:-1], jnp.inf)
    for i in range(3):
        di = d[i]
        par = jnp.abs(di) < _TINY
        di_s = jnp.where(par, 1.0, di)
        t1 = (-half_extents[i] - o[..., i]) / di_s
        t2 = (half_extents[i] - o[..., i]) / di_s
        inside = jnp.abs(o[..., i]) <= half_extents[i]
        lo = jnp.where(par, jnp.where(inside, lo, jnp.inf), jnp.maximum(lo, jnp.minimum(t1, t2)))
        hi = jnp.where(par, jnp.where(inside, hi, -jnp.inf), jnp.minimum(hi, jnp.maximum(t1, t2)))
    hit = (lo <= hi) & jnp.isfinite(lo)
    return jnp.where(hit, jnp.where(hit, lo, 0.0), MISS)


KINDS = ("capsule", "cylinder", "box")


def ray_body(kind: str, xy, center, rot, radius, half_length, half_extents):
    """Dispatch on the static shape ``kind``; rot (3, 3) with the capsule/cylinder axis rot[:, 2];
    half_extents (3,) only used by boxes."""
    if kind == "capsule":
        return ray_capsule(xy, center, rot[:, 2], radius, half_length)
    if kind == "cylinder":
        return ray_cylinder(xy, center, rot[:, 2], radius, half_length)
    if kind == "box":
        return ray_box(xy, center, rot, half_extents)
    raise ValueError(f"unknown body shape kind {kind!r}; expected one of {KINDS}")


def body_extent(kind: str, rot, radius, half_length, half_extents):
    """(3,) half sizes of the body's world AABB about its centre (exact for boxes and capsules,
    conservative by at most the radius for cylinders)."""
    if kind == "box":
        return jnp.abs(rot) @ half_extents
    return jnp.abs(rot[:, 2]) * half_length + radius


def footprint_aabb(kind: str, center, rot, radius, half_length, half_extents):
    """(xmin, xmax, ymin, ymax, zmin) of the body's world AABB (:func:`body_extent`)."""
    ext = body_extent(kind, rot, radius, half_length, half_extents)
    return (
        center[0] - ext[0],
        center[0] + ext[0],
        center[1] - ext[1],
        center[1] + ext[1],
        center[2] - ext[2],
    )


def in_window(z_hit, level, down: float, up: float):
    """Hit mask for Chrono's ray window [level - down, level + up] (up = test height 0.1 m,
    down = 0.5 - 0.1 = 0.4 m below the surface)."""
    return (z_hit >= level - down) & (z_hit <= level + up)


def brute_force_lowest(inside_fn, xy, zmin, zmax, n=20001):
    """Reference: lowest z in [zmin, zmax] on a dense sampling where inside_fn(p) is True, or MISS.
    For tests only (NumPy-speed irrelevant). xy (2,)."""
    z = jnp.linspace(zmin, zmax, n)
    p = jnp.stack([jnp.full_like(z, xy[0]), jnp.full_like(z, xy[1]), z], axis=-1)
    ins = jax.vmap(inside_fn)(p)
    return jnp.where(jnp.any(ins), jnp.min(jnp.where(ins, z, jnp.inf)), MISS)

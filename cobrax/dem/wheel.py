"""The analytic cylinder wheel (docs/dem.md §3.1, docs/model.md §6), and two other shapes of the
rolling body: the solid prism of N straight faces (:func:`polygon_ring_sdf`) and the hollow hoop of
N capsule links (:func:`hoop_sdf`), the COBRA rolling configuration with open space inside the ring.

Geometry: a solid cylinder of radius R and width w, axle along world y (lateral translation and
all rotations but the prescribed spin are locked, so the axle never tilts). Motion: the spin
ω_y is prescribed (π/4 rad/s in the seed; positive ω_y rolls towards +x, the down-slope
direction), y is locked, x and z are free under gravity and contact forces.
Inertia (docs/model.md §6): I_yy = 0.75 m R², I_xx = I_zz = m(0.4R² + w²/12); with the spin
prescribed and the other rotations locked it does not enter the dynamics, but it is kept for
completeness and for the wheel mass m* used in the contact law.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cobrax.mathx import safe_norm, safe_normalize

AXLE = (0.0, 1.0, 0.0)


class WheelParams(NamedTuple):
    """radius (), width (), mass (), inertia (3,) principal (xx, yy, zz), omega () prescribed
    spin about +y (rad/s)."""

    radius: jax.Array
    width: jax.Array
    mass: jax.Array
    inertia: jax.Array
    omega: jax.Array


class WheelState(NamedTuple):
    """pos (3,) centre, vel (3,), angle () accumulated spin angle, xi (3,) and age () the
    tangential history of the wheel–floor contact; pos_lo (3,) the rounding remainder of pos
    (compensated integration, see ``cobrax.dem.simulate.kahan_add``)."""

    pos: jax.Array
    vel: jax.Array
    angle: jax.Array
    xi: jax.Array
    age: jax.Array
    pos_lo: jax.Array


def wheel_params(radius=0.20, width=0.12, mass=6.0, omega=jnp.pi / 4, dtype=jnp.float32):
    """docs/model.md §6 wheel with I_yy = 0.75 m R², I_xx = I_zz = m(0.4 R² + w²/12)."""
    ixx = mass * (0.4 * radius**2 + width**2 / 12.0)
    return WheelParams(
        jnp.asarray(radius, dtype),
        jnp.asarray(width, dtype),
        jnp.asarray(mass, dtype),
        jnp.asarray([ixx, 0.75 * mass * radius**2, ixx], dtype),
        jnp.asarray(omega, dtype),
    )


def wheel_state(pos, dtype=jnp.float32) -> WheelState:
    return WheelState(
        jnp.asarray(pos, dtype),
        jnp.zeros(3, dtype),
        jnp.zeros((), dtype),
        jnp.zeros(3, dtype),
        jnp.zeros((), dtype),
        jnp.zeros(3, dtype),
    )


def cylinder_sdf(p, center, radius, width):
    """Signed distance (...,) from points p (..., 3) to the surface of a solid cylinder (axle
    along y) and the outward unit normal (..., 3) of the nearest surface feature: rim
    (r − R), side face (|y'| − w/2) or edge (√(dr² + dy²) when both are positive). Inside,
    the shallower of rim and side depth is used."""
    a = jnp.asarray(AXLE, p.dtype)
    rel = p - center
    yl = rel[..., 1]
    rho = rel - yl[..., None] * a
    rr = jnp.sqrt(rho[..., 0] ** 2 + rho[..., 2] ** 2)
    e_r = safe_normalize(rho, fallback=jnp.asarray([1.0, 0.0, 0.0], p.dtype))
    return _with_side_faces(rr - radius, e_r, yl, width)


def _with_side_faces(dr, e_r, yl, width):
    """Combine the rim's signed distance ``dr`` (outward normal ``e_r``, (..., 3)) with the two
    side faces |y'| = w/2: the edge distance √(dr² + dy²) where both are positive, else the
    shallower of the two."""
    a = jnp.asarray(AXLE, e_r.dtype)
    sy = jnp.where(yl >= 0.0, 1.0, -1.0).astype(e_r.dtype)
    n_side = sy[..., None] * a
    dy = jnp.abs(yl) - 0.5 * width
    edge = (dr > 0.0) & (dy > 0.0)
    ev = dr[..., None] * e_r + dy[..., None] * n_side
    e_d = jnp.sqrt(jnp.where(edge, dr * dr + dy * dy, 1.0))
    rim = dr >= dy
    dist = jnp.where(edge, e_d, jnp.where(rim, dr, dy))
    normal = jnp.where(edge[..., None], ev / e_d[..., None], jnp.where(rim[..., None], e_r, n_side))
    return dist, normal


def polygon_ring_sdf(p, center, radius, width, sides: int, angle):
    """Signed distance and outward normal, as :func:`cylinder_sdf`, for a regular prism of
    ``sides`` faces (circumradius ``radius``, axle along y) turned by ``angle`` about +y: the
    closed ring of ``sides`` straight links rather than the smooth wheel. The 2D part is the exact
    regular-polygon distance (folded into one face's half-sector, nearest point on the face
    segment), combined with the side faces as the cylinder's rim is."""
    rel = p - center
    yl = rel[..., 1]
    x, z = rel[..., 0], rel[..., 2]
    an = jnp.pi / sides
    # body-frame polar angle: R_y(angle) maps body to world, a body direction at polar angle psi
    # (psi = atan2(z, x)) appears at psi - angle in the world
    psi = jnp.arctan2(z, x) + angle
    rho = jnp.sqrt(x * x + z * z)
    bn = jnp.mod(psi + an, 2.0 * an) - an  # in [-an, an): angle from the nearest face's normal
    c = psi - bn  # that face normal's body angle
    s = jnp.where(bn >= 0.0, 1.0, -1.0).astype(p.dtype)
    qx = rho * jnp.cos(bn) - radius * jnp.cos(an)
    qy = rho * jnp.abs(jnp.sin(bn)) - radius * jnp.sin(an)
    qy = qy - jnp.clip(qy, -radius * jnp.sin(an), 0.0)
    qn = jnp.sqrt(qx * qx + qy * qy)
    sgn = jnp.where(qx >= 0.0, 1.0, -1.0).astype(p.dtype)
    dr = qn * sgn
    safe = jnp.where(qn > 0.0, qn, 1.0)
    nfx = jnp.where(qn > 0.0, qx * sgn / safe, 1.0)
    nfy = jnp.where(qn > 0.0, s * qy * sgn / safe, 0.0)
    w = c - angle  # world angle of the face normal
    cw, sw = jnp.cos(w), jnp.sin(w)
    e_r = jnp.stack([cw * nfx - sw * nfy, jnp.zeros_like(nfx), sw * nfx + cw * nfy], -1)
    return _with_side_faces(dr, e_r, yl, width)


def hoop_sdf(p, center, radius, link_radius, sides: int, angle):
    """Signed distance and outward normal for a hollow ring of ``sides`` capsule links of radius
    ``link_radius`` in the x–z plane (axle along y), turned by ``angle`` about +y: the snake's
    links closed into a loop, with nothing inside it. The capsules' axes join at the vertices of a
    regular polygon of circumradius ``radius − link_radius`` (so the ring's outer envelope at the
    joints is ``radius``), placed as :func:`polygon_ring_sdf`'s corners. The distance is the
    nearest axis segment's distance minus ``link_radius``; the normal points from that segment's
    nearest point to p."""
    rel = p - center
    rho = radius - link_radius
    k = jnp.arange(sides + 1, dtype=p.dtype)
    # world polar angle of body corner k (body angle (2k + 1)π/n; see polygon_ring_sdf)
    th = (2.0 * k + 1.0) * jnp.pi / sides - angle
    verts = jnp.stack([rho * jnp.cos(th), jnp.zeros_like(th), rho * jnp.sin(th)], -1)
    a, b = verts[:-1], verts[1:]  # (n, 3) segment ends
    ab = b - a
    ap = rel[..., None, :] - a  # (..., n, 3)
    t = jnp.clip(jnp.sum(ap * ab, -1) / jnp.sum(ab * ab, -1), 0.0, 1.0)
    d_vec = ap - t[..., None] * ab  # from the nearest axis point to p
    d2 = jnp.sum(d_vec * d_vec, -1)
    i = jnp.argmin(d2, axis=-1)
    dv = jnp.take_along_axis(d_vec, i[..., None, None], axis=-2)[..., 0, :]
    dn = safe_norm(dv, axis=-1)
    fallback = jnp.asarray([1.0, 0.0, 0.0], p.dtype)
    normal = safe_normalize(dv, fallback=fallback)
    return dn - link_radius, normal

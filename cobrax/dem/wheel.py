"""The analytic cylinder wheel (DEM.md §3.1, SPEC §6).

Geometry: a solid cylinder of radius R and width w, axle along world y (lateral translation and
all rotations but the prescribed spin are locked, so the axle never tilts). Motion: the spin
ω_y is prescribed (π/4 rad/s in the seed; positive ω_y rolls towards +x, the down-slope
direction), y is locked, x and z are free under gravity and contact forces.
Inertia (SPEC §6): I_yy = 0.75 m R², I_xx = I_zz = m(0.4R² + w²/12); with the spin prescribed and
the other rotations locked it does not enter the dynamics, but it is kept for completeness and
for the wheel mass m* used in the contact law.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cobrax.mathx import safe_normalize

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
    """SPEC §6 wheel with I_yy = 0.75 m R², I_xx = I_zz = m(0.4 R² + w²/12)."""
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
    sy = jnp.where(yl >= 0.0, 1.0, -1.0).astype(p.dtype)
    n_side = sy[..., None] * a
    dr = rr - radius
    dy = jnp.abs(yl) - 0.5 * width
    edge = (dr > 0.0) & (dy > 0.0)
    ev = dr[..., None] * e_r + dy[..., None] * n_side
    e_sq = jnp.where(edge, dr * dr + dy * dy, 1.0)
    e_d = jnp.sqrt(e_sq)
    rim = dr >= dy
    dist = jnp.where(edge, e_d, jnp.where(rim, dr, dy))
    normal = jnp.where(edge[..., None], ev / e_d[..., None], jnp.where(rim[..., None], e_r, n_side))
    return dist, normal

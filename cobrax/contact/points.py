"""Contact spheres along each link capsule, for the point-contact laws (rigid, compliant).

A capsule of radius r and inner half-segment h is represented by ``n_points`` spheres of radius r
centred at evenly spaced points of its segment (the two segment ends and points between; one
point is the centre). On a plane this is exact for the capsule's lowest point whenever the capsule
is tilted (the lowest point is a segment end) and gives a line of support when it lies flat. The
per-link stiffness and damping of a law are split evenly over its spheres, so a flat link has the
law's per-link stiffness. Each contact point is the sphere's lowest point along the surface normal,
``p = c − r n``; its frame is ``[n, t1, t2]`` (:func:`cobrax.mathx.tangent_basis`), and its velocity
is the link's rigid velocity at p.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from cobrax.contact.base import Kinematics, LinkShape, TerrainOutput, point_wrench
from cobrax.contact.ground import Surface, SurfaceParams
from cobrax.mathx import tangent_basis


class ContactPoints(NamedTuple):
    """All (nlink, npt, ...): g signed distance, n normal, t1/t2 tangents, p contact point,
    u velocity of the link material point at p (world)."""

    g: jnp.ndarray
    n: jnp.ndarray
    t1: jnp.ndarray
    t2: jnp.ndarray
    p: jnp.ndarray
    u: jnp.ndarray


def sphere_centers(kin: Kinematics, shape: LinkShape, n_points: int):
    """(nlink, n_points, 3) sphere centres along each capsule segment."""
    if n_points == 1:
        s = jnp.zeros((1,), kin.center.dtype)
    else:
        s = jnp.linspace(-1.0, 1.0, n_points, dtype=kin.center.dtype)
    off = s[None, :, None] * shape.half_length[:, None, None] * kin.axis[:, None, :]
    return kin.center[:, None, :] + off


def contact_points(
    surface: Surface, sp: SurfaceParams, kin: Kinematics, shape: LinkShape, n_points: int
) -> ContactPoints:
    c = sphere_centers(kin, shape, n_points)
    r = jnp.broadcast_to(shape.radius[:, None], c.shape[:2])
    g, n, p = surface.signed_distance(sp, c, r)
    t1, t2 = tangent_basis(n)
    u = kin.vel[:, None, :] + jnp.cross(kin.omega[:, None, :], p - kin.com[:, None, :])
    return ContactPoints(g=g, n=n, t1=t1, t2=t2, p=p, u=u)


def link_output(cp: ContactPoints, f, f_n, com) -> TerrainOutput:
    """Sum per-sphere world forces f (nlink, npt, 3) with normal parts f_n (nlink, npt) into the
    per-link TerrainOutput (wrench about each link's centre of mass ``com`` (nlink, 3))."""
    pen = jnp.maximum(-cp.g, 0.0)
    return TerrainOutput(
        wrench=jnp.sum(point_wrench(f, cp.p, com[:, None, :]), axis=1),
        normal_force=jnp.sum(f_n, axis=1),
        in_contact=jnp.any(pen > 0, axis=1).astype(f.dtype),
        penetration=jnp.max(pen, axis=1),
    )

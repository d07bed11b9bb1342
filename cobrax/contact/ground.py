"""Ground surfaces shared by every ground model: a plane (flat or inclined) and a height map.

Height map: heights ``h[iy, ix]`` at nodes ``origin + (ix, iy) * spacing`` (x fastest along a row
of the array), bilinear height between nodes, and the normal of the bilinear patch,
``n ∝ (-∂h/∂x, -∂h/∂y, 1)``. Outside the map the edge values are extended (as Chrono does).

Signed distance of a sphere (centre c, radius r) to the surface, used for capsule contact points:
``g = (c_z - h(c_xy)) * n_z - r``. For a plane this is exact (``n_z (c_z - h)`` is the distance of
c to the plane along its normal); for a height map it is the distance to the local tangent plane
under the centre, exact for planar patches and accurate to O(r * curvature) elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class SurfaceParams(NamedTuple):
    """normal: (3,) unit plane normal; z0: () plane height at x = y = 0;
    hmap: (ny, nx) height-map heights; origin: (2,) xy of node (0, 0); spacing: () node pitch."""

    normal: jax.Array
    z0: jax.Array
    hmap: jax.Array
    origin: jax.Array
    spacing: jax.Array


@dataclass(frozen=True)
class Surface:
    """Static description: ``kind`` is "plane" (flat or inclined) or "heightmap"."""

    kind: str = "plane"

    def height_normal(self, sp: SurfaceParams, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Height (...,) and unit normal (..., 3) of the surface below points ``xy`` (..., 2)."""
        if self.kind == "plane":
            n = sp.normal
            h = sp.z0 - (n[0] * xy[..., 0] + n[1] * xy[..., 1]) / n[2]
            return h, jnp.broadcast_to(n, xy.shape[:-1] + (3,))
        return _bilinear(sp, xy)

    def signed_distance(self, sp: SurfaceParams, centers: jax.Array, radius: jax.Array):
        """Sphere signed distance g (...,), surface normal (..., 3) and contact point (..., 3)."""
        h, n = self.height_normal(sp, centers[..., :2])
        g = (centers[..., 2] - h) * n[..., 2] - radius
        point = centers - radius[..., None] * n
        return g, n, point


def _bilinear(sp: SurfaceParams, xy):
    ny, nx = sp.hmap.shape
    u = (xy - sp.origin) / sp.spacing
    ix = jnp.clip(jnp.floor(u[..., 0]), 0, nx - 2)
    iy = jnp.clip(jnp.floor(u[..., 1]), 0, ny - 2)
    fx = jnp.clip(u[..., 0] - ix, 0.0, 1.0)
    fy = jnp.clip(u[..., 1] - iy, 0.0, 1.0)
    ix = ix.astype(jnp.int32)
    iy = iy.astype(jnp.int32)
    h00 = sp.hmap[iy, ix]
    h10 = sp.hmap[iy, ix + 1]
    h01 = sp.hmap[iy + 1, ix]
    h11 = sp.hmap[iy + 1, ix + 1]
    h = (1 - fx) * (1 - fy) * h00 + fx * (1 - fy) * h10 + (1 - fx) * fy * h01 + fx * fy * h11
    # Outside the map the clipped fractions make the slope zero (edge values extended).
    inside_x = (u[..., 0] >= 0) & (u[..., 0] <= nx - 1)
    inside_y = (u[..., 1] >= 0) & (u[..., 1] <= ny - 1)
    dhdx = ((1 - fy) * (h10 - h00) + fy * (h11 - h01)) / sp.spacing * inside_x
    dhdy = ((1 - fx) * (h01 - h00) + fx * (h11 - h10)) / sp.spacing * inside_y
    n = jnp.stack([-dhdx, -dhdy, jnp.ones_like(h)], axis=-1)
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    return h, n


def make_surface(
    kind: str = "flat",
    *,
    incline_deg: float = 0.0,
    incline_dir_deg: float = 0.0,
    z0: float = 0.0,
    heightmap: np.ndarray | None = None,
    origin=(0.0, 0.0),
    spacing: float = 0.02,
    dtype=None,
):
    """Build a (Surface, SurfaceParams) pair on the host.

    kind: "flat", "incline" (plane tilted by ``incline_deg`` so that it descends along the
    horizontal direction ``incline_dir_deg`` measured from +x) or "heightmap".
    """
    dtype = dtype or jnp.zeros(()).dtype
    if kind in ("flat", "incline"):
        a = np.deg2rad(incline_deg if kind == "incline" else 0.0)
        d = np.deg2rad(incline_dir_deg)
        normal = np.array([np.sin(a) * np.cos(d), np.sin(a) * np.sin(d), np.cos(a)])
        hmap = np.zeros((2, 2))
        surf = Surface("plane")
    elif kind == "heightmap":
        if heightmap is None:
            raise ValueError("terrain.surface: kind 'heightmap' needs a height map array")
        hmap = np.asarray(heightmap, dtype=float)
        if hmap.ndim != 2 or min(hmap.shape) < 2:
            raise ValueError(
                f"terrain.heightmap: expected a 2-D array of at least 2x2, got shape {hmap.shape}"
            )
        if not np.all(np.isfinite(hmap)):
            raise ValueError("terrain.heightmap: contains NaN or Inf")
        if spacing <= 0:
            raise ValueError(f"terrain.spacing: must be > 0, got {spacing}")
        normal = np.array([0.0, 0.0, 1.0])
        surf = Surface("heightmap")
    else:
        raise ValueError(
            f"terrain.surface: unknown kind {kind!r}; expected flat, incline or heightmap"
        )
    sp = SurfaceParams(
        normal=jnp.asarray(normal, dtype),
        z0=jnp.asarray(z0, dtype),
        hmap=jnp.asarray(hmap, dtype),
        origin=jnp.asarray(origin, dtype),
        spacing=jnp.asarray(spacing, dtype),
    )
    return surf, sp

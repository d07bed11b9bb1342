"""Rigid multi-sphere clump templates (docs/dem.md §1.2) and quaternion helpers.

A template lists component-sphere centres (relative to the clump centre of mass, in its
principal frame) and radii, plus the template volume and principal MOI per unit density, as
DEM-Engine's ``LoadClumpType``; DEME does not integrate them from the geometry and neither do
we. ``scaled(s)`` multiplies radii and positions by s, volume (hence mass) by s³ and MOI by s⁵.

A single sphere is the one-component template :func:`sphere`. One bed uses one template, so
the sphere arrays are the clump arrays reshaped (n_clumps, S) → (n_clumps·S,), which makes the
clump force/torque reduction a reshape-and-sum (no scatter).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True)
class ClumpTemplate:
    """Static clump geometry.

    local:  (S, 3) component-sphere centres in the clump principal frame
    radius: (S,)   component radii
    volume: ()     template volume (mass = density × volume)
    moi:    (3,)   principal moments of inertia per unit density
    """

    name: str
    local: np.ndarray
    radius: np.ndarray
    volume: float
    moi: np.ndarray

    @property
    def n_spheres(self) -> int:
        return len(self.radius)

    @property
    def equivalent_diameter(self) -> float:
        """Diameter of the sphere of equal volume, (6V/π)^{1/3}."""
        return float((6.0 * self.volume / np.pi) ** (1.0 / 3.0))

    def scaled(self, s: float) -> ClumpTemplate:
        if s <= 0:
            raise ValueError(f"clump scale must be > 0 (got {s})")
        return ClumpTemplate(
            f"{self.name}*{s:g}",
            self.local * s,
            self.radius * s,
            self.volume * s**3,
            self.moi * s**5,
        )

    def mass(self, density: float) -> float:
        return float(density * self.volume)

    def inertia(self, density: float) -> np.ndarray:
        return density * self.moi


def triangular_flat() -> ClumpTemplate:
    """DEM-Engine ``data/clumps/triangular_flat.csv``: three r = 0.8 spheres in the z = 0 plane,
    volume 4.2520508, MOI/ρ = (1.6850426, 1.6375114, 2.1187753); about 1.6 tall, 2.2 long."""
    local = np.array([[0.00, -0.41, 0.0], [-0.33, 0.19, 0.0], [0.29, 0.19, 0.0]])
    return ClumpTemplate(
        "triangular_flat",
        local,
        np.full(3, 0.8),
        4.2520508,
        np.array([1.6850426, 1.6375114, 2.1187753]),
    )


def sphere(radius: float = 1.0) -> ClumpTemplate:
    """A single sphere: volume 4/3πr³, MOI/ρ = (2/5)V r² about every axis."""
    v = 4.0 / 3.0 * np.pi * radius**3
    return ClumpTemplate(
        "sphere", np.zeros((1, 3)), np.array([radius]), v, np.full(3, 0.4 * v * radius**2)
    )


TEMPLATES = {"triangular_flat": triangular_flat, "sphere": sphere}


def get_template(name: str, scale: float) -> ClumpTemplate:
    if name not in TEMPLATES:
        raise ValueError(f"grains.template: unknown template {name!r} (have {sorted(TEMPLATES)})")
    return TEMPLATES[name]().scaled(scale)


# --- quaternions (w, x, y, z), body → world -------------------------------------------------


def quat_to_mat(q):
    """Rotation matrices (..., 3, 3) of unit quaternions q (..., 4) = (w, x, y, z)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(row, axis=-1) for row in r], axis=-2)


def quat_mul(a, b):
    """Hamilton product a ⊗ b of quaternions (..., 4)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_expm1(rotvec):
    """exp(rotvec) − (1, 0, 0, 0) (..., 4), accurate for tiny rotations: the scalar part
    cos(θ/2) − 1 is −2 sin²(θ/4) (no cancellation), so ``q ⊗ quat_expm1(θ)`` is the small
    increment that a compensated sum can add to ``q`` (see ``simulate.step``)."""
    th2 = jnp.sum(rotvec * rotvec, axis=-1)
    small = th2 < 1e-12
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    s = jnp.where(small, 0.5 - th2 / 48.0, jnp.sin(0.5 * th) / th)
    c = jnp.where(small, -th2 / 8.0, -2.0 * jnp.sin(0.25 * th) ** 2)
    return jnp.concatenate([c[..., None], rotvec * s[..., None]], axis=-1)


def random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4) uniformly random unit quaternions (Shoemake)."""
    u1, u2, u3 = rng.random((3, n))
    a, b = np.sqrt(1 - u1), np.sqrt(u1)
    return np.stack(
        [
            a * np.sin(2 * np.pi * u2),
            a * np.cos(2 * np.pi * u2),
            b * np.sin(2 * np.pi * u3),
            b * np.cos(2 * np.pi * u3),
        ],
        axis=-1,
    )

"""Gradient-safe primitives.

Each function names the hazard it removes. ``jnp.where`` alone does not stop NaN gradients from
the untaken branch, so the "double where" pattern feeds a safe dummy value into the singular
expression first.
"""

from __future__ import annotations

import jax.numpy as jnp


def safe_norm(x, axis=-1, keepdims=False, eps=0.0):
    """Euclidean norm with a finite (zero) gradient at x = 0.

    Hazard: d|x|/dx = x/|x| is 0/0 at the origin.
    """
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
    nonzero = sq > eps * eps
    safe_sq = jnp.where(nonzero, sq, 1.0)
    n = jnp.where(nonzero, jnp.sqrt(safe_sq), 0.0)
    return n if keepdims else jnp.squeeze(n, axis=axis)


def safe_normalize(x, axis=-1, fallback=None):
    """x/|x|, returning ``fallback`` (default zeros) where |x| = 0, with finite gradients."""
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
    nonzero = sq > 0.0
    inv = jnp.where(nonzero, 1.0 / jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)
    out = x * inv
    if fallback is not None:
        out = jnp.where(nonzero, out, fallback)
    return out


def smoothstep(x, width):
    """Cubic smooth step: 0 for x <= 0, 1 for x >= width, 3u^2 - 2u^3 between (u = x/width).

    C1-continuous, so forces built on it have no jump at contact onset (the seed's s(d, w)).
    """
    u = jnp.clip(x / width, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def safe_pow(x, p):
    """x**p for x >= 0 with a finite gradient at x = 0 (x**p has an infinite slope there for
    p < 1). The gradient is taken as 0 at exactly x = 0; for x > 0 it is exact."""
    pos = x > 0.0
    xs = jnp.where(pos, x, 1.0)
    return jnp.where(pos, xs**p, 0.0)


def tangent_basis(n):
    """Two unit tangents (t1, t2) with [n, t1, t2] right-handed orthonormal, for unit normals n
    (..., 3). Uses the branch-free construction of Duff et al. (2017), so it is smooth except at
    n_z = -1 exactly (never the case for a ground normal, whose z component is positive)."""
    nx, ny, nz = n[..., 0], n[..., 1], n[..., 2]
    s = jnp.where(nz >= 0.0, 1.0, -1.0)
    a = -1.0 / (s + nz)
    b = nx * ny * a
    t1 = jnp.stack([1.0 + s * nx * nx * a, s * b, -s * nx], axis=-1)
    t2 = jnp.stack([b, s + ny * ny * a, -ny], axis=-1)
    return t1, t2

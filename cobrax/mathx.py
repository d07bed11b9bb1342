"""Gradient-safe primitives.

Each function names the hazard it removes (:func:`tie_to`: a tracing cost). ``jnp.where`` alone
does not stop NaN gradients from the untaken branch, so the "double where" pattern feeds a safe
dummy value into the singular expression first.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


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


def tie_to(tree, source):
    """``tree`` with every array leaf made to depend on the floating leaves of ``source`` by
    adding an exact zero (bools: or-ing False), so that under ``vmap``/``jvp`` every leaf is
    batched and (floats) tangent-carrying from the start.

    Why: the rollout's initial state depends on the fitted parameters only through later steps,
    so ``lax.scan``'s batching and JVP rules would discover, one fixpoint pass at a time, which
    carries become batched or carry tangents, re-transforming the whole step body (MJX + SCM) on
    every pass. Measured on the calibration's Jacobian program (SCM, 0.5 s, 2-core CPU): 6 top-level
    batching passes and 12.1 s of tracing untied, 2 passes and 5.1-6.3 s tied; the same residuals
    and Jacobian to 3e-12 in float64. (Tracing is most of a warm-cache run's first iteration.) The
    values are unchanged (x + 0); the carries end up batched and tangent-carrying after a step
    anyway."""
    leaves = [
        x for x in jax.tree.leaves(source) if jnp.issubdtype(jnp.result_type(x), jnp.floating)
    ]
    if not leaves:
        return tree
    zero = sum(jnp.sum(jnp.where(jnp.isfinite(x), x, 0.0)) for x in leaves) * 0.0  # inf bounds
    zint = jax.lax.stop_gradient(zero)

    def tie(a):
        if not isinstance(a, jax.Array | np.ndarray):
            return a
        a = jnp.asarray(a)
        if jnp.issubdtype(a.dtype, jnp.floating):
            return a + zero.astype(a.dtype)
        if jnp.issubdtype(a.dtype, jnp.integer):
            return a + zint.astype(a.dtype)
        if a.dtype == jnp.bool_:
            return a | (zint != 0)
        return a

    return jax.tree.map(tie, tree)

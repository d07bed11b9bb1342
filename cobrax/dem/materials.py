"""DEM materials and the pairwise contact coefficients of Chrono DEM-Engine (docs/dem.md §1.1).

Material ids are fixed: ``TERRAIN`` (grains), ``WHEEL`` (the analytic cylinder) and ``BOUNDARY``
(floor and walls). E and ν are per material; CoR, μ and C_rr are pairwise tables. A pair value
that is not set explicitly is the **average** of the two materials' values, as DEM-Engine's
``APIPrivate.cpp`` does when ``SetMaterialPropertyPair`` is not called.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

TERRAIN, WHEEL, BOUNDARY = 0, 1, 2
MATERIAL_NAMES = ("terrain", "wheel", "boundary")
MATERIAL_KEYS = ("E", "nu", "cor", "mu", "crr")
PAIR_KEYS = ("cor", "mu", "crr")
# DEM-Engine clamps CoR at DEME_TINY_FLOAT before taking its log.
TINY = 1e-20


class MaterialParams(NamedTuple):
    """Traced material data (all arrays, so ``jax.jvp``/``vmap`` can act on them).

    E:   (nmat,)       Young's modulus, Pa
    nu:  (nmat,)       Poisson ratio
    cor: (nmat, nmat)  pairwise coefficient of restitution (symmetric)
    mu:  (nmat, nmat)  pairwise sliding friction coefficient (symmetric)
    crr: (nmat, nmat)  pairwise rolling-resistance coefficient (symmetric)
    """

    E: jax.Array
    nu: jax.Array
    cor: jax.Array
    mu: jax.Array
    crr: jax.Array


def make_materials(materials: dict, pairs: dict | None = None, dtype=jnp.float32):
    """Build :class:`MaterialParams` from ``{"terrain": {...}, "wheel": {...}, "boundary": {...}}``
    (each with E, nu, cor, mu, crr) and optional explicit pairs ``{"wheel-terrain": {"cor": ..}}``.

    Raises ValueError naming the field for missing/unknown keys and non-physical values.
    """
    pairs = pairs or {}
    unknown = set(materials) - set(MATERIAL_NAMES)
    if unknown:
        raise ValueError(f"materials: unknown material(s) {sorted(unknown)}")
    vals = {}
    for name in MATERIAL_NAMES:
        if name not in materials:
            raise ValueError(f"materials.{name}: missing")
        m = materials[name]
        bad = set(m) - set(MATERIAL_KEYS)
        if bad:
            raise ValueError(f"materials.{name}: unknown key(s) {sorted(bad)}")
        for k in MATERIAL_KEYS:
            if k not in m:
                raise ValueError(f"materials.{name}.{k}: missing")
        v = {k: float(m[k]) for k in MATERIAL_KEYS}
        if v["E"] <= 0:
            raise ValueError(f"materials.{name}.E must be > 0 (got {v['E']})")
        if not -1.0 < v["nu"] < 0.5:
            raise ValueError(f"materials.{name}.nu must be in (-1, 0.5) (got {v['nu']})")
        if not 0.0 <= v["cor"] <= 1.0:
            raise ValueError(f"materials.{name}.cor must be in [0, 1] (got {v['cor']})")
        for k in ("mu", "crr"):
            if v[k] < 0:
                raise ValueError(f"materials.{name}.{k} must be >= 0 (got {v[k]})")
        vals[name] = v
    n = len(MATERIAL_NAMES)
    tables = {k: np.zeros((n, n)) for k in PAIR_KEYS}
    for a, na in enumerate(MATERIAL_NAMES):
        for b, nb in enumerate(MATERIAL_NAMES):
            for k in PAIR_KEYS:
                tables[k][a, b] = 0.5 * (vals[na][k] + vals[nb][k])
    for pname, pv in pairs.items():
        parts = pname.split("-")
        if len(parts) != 2 or any(p not in MATERIAL_NAMES for p in parts):
            raise ValueError(f"pairs.{pname}: expected 'a-b' with a, b in {MATERIAL_NAMES}")
        bad = set(pv) - set(PAIR_KEYS)
        if bad:
            raise ValueError(f"pairs.{pname}: unknown key(s) {sorted(bad)}")
        a, b = (MATERIAL_NAMES.index(p) for p in parts)
        for k, x in pv.items():
            x = float(x)
            if x < 0 or (k == "cor" and x > 1):
                raise ValueError(f"pairs.{pname}.{k}: out of range (got {x})")
            tables[k][a, b] = tables[k][b, a] = x
    return MaterialParams(
        E=jnp.asarray([vals[n_]["E"] for n_ in MATERIAL_NAMES], dtype),
        nu=jnp.asarray([vals[n_]["nu"] for n_ in MATERIAL_NAMES], dtype),
        cor=jnp.asarray(tables["cor"], dtype),
        mu=jnp.asarray(tables["mu"], dtype),
        crr=jnp.asarray(tables["crr"], dtype),
    )


def effective_moduli(E_a, nu_a, E_b, nu_b):
    """DEM-Engine ``matProxy2ContactParam`` (docs/dem.md §1.1): returns (E*, G*) with

    1/E* = (1-ν_A²)/E_A + (1-ν_B²)/E_B,   1/G* = 2(2-ν_A)(1+ν_A)/E_A + 2(2-ν_B)(1+ν_B)/E_B.
    """
    e_star = 1.0 / ((1.0 - nu_a**2) / E_a + (1.0 - nu_b**2) / E_b)
    g_star = 1.0 / (
        2.0 * (2.0 - nu_a) * (1.0 + nu_a) / E_a + 2.0 * (2.0 - nu_b) * (1.0 + nu_b) / E_b
    )
    return e_star, g_star


def beta_from_cor(cor):
    """β = ln(CoR)/√(ln²CoR + π²) (negative), with CoR clamped at a tiny value (docs/dem.md
    §1.1)."""
    loge = jnp.log(jnp.maximum(cor, TINY))
    return loge / jnp.sqrt(loge * loge + jnp.pi**2)


class PairCoeffs(NamedTuple):
    """Per-contact-kind material coefficients (scalars or broadcastable arrays)."""

    E: jax.Array
    G: jax.Array
    beta: jax.Array
    mu: jax.Array
    crr: jax.Array


def pair_coeffs(mat: MaterialParams, a: int, b: int) -> PairCoeffs:
    """Coefficients of the (a, b) material pair: E*, G*, β(CoR_ab), μ_ab, C_rr,ab."""
    e, g = effective_moduli(mat.E[a], mat.nu[a], mat.E[b], mat.nu[b])
    return PairCoeffs(e, g, beta_from_cor(mat.cor[a, b]), mat.mu[a, b], mat.crr[a, b])

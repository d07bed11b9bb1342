"""Soil parameters for the SCM terrain, in Chrono's argument order and units, and named presets.

``SoilParams`` is a pytree of arrays (traced: ``jax.grad`` and ``jax.vmap`` work on every field).
Field order and units follow ``SCMTerrain::SetSoilParameters`` followed by the two continuous
bulldozing parameters of ``SetBulldozingParameters``:

==============  =====================================================  ===============
field           meaning                                                unit
==============  =====================================================  ===============
K_phi           Bekker frictional modulus                              N/m^(2+n)
K_c             Bekker cohesive modulus (divided by the patch b)       N/m^(1+n)
n               Bekker sinkage exponent                                -
c               Mohr-Coulomb cohesion                                  Pa
phi_deg         Mohr-Coulomb friction angle                            degrees
k               Janosi-Hanamoto shear modulus                          m
K               elastic unloading / reloading stiffness per area      Pa/m
R               vertical damping per area                              Pa*s/m
erosion_angle   bulldozing angle of repose                             degrees
flow_factor     fraction of the plastically displaced volume moved     -
==============  =====================================================  ===============

The integer bulldozing parameters (erosion iterations, propagation rings) change the structure
of the computation and are static fields of the model (see :mod:`cobrax.soil.config`).

``K`` is clamped to ``max(K, K_phi)`` exactly as Chrono's ``SetSoilParameters`` does silently.
We do it twice: on the host in :func:`soil_params` (so printed parameters are the effective
ones) and inside the traced per-node law (so swept or differentiated parameters obey the same
rule; the gradient then flows to whichever of the two is larger).

Presets (``get_preset(name)``):

* ``seed_sand`` -- the seed thesis' simulation table (docs/model.md §5), ``seed_sand_c100`` the
  same with c = 100 Pa (the value its text gives).
* Wong, *Theory of Ground Vehicles*, Table 2.3 (docs/scm.md §5): n, K_c, K_phi, c, phi from the
table.
  The table has no Janosi k, elastic K or damping R; we use the modeller defaults
  ``k = 0.01 m`` for sands / snow / lunar and ``k = 0.025 m`` for loams and clays (Wong gives
  0.6-4 cm, cohesive soils at the high end), ``K = 4e7 Pa/m`` (low end of the 4e7-4e8 range of
  Chrono's demos; then clamped to K_phi where K_phi is larger) and ``R = 3e4 Pa*s/m``
  (Chrono's demos).
* Other published sets: ``hit_lss1`` (k 10 mm), ``marssim`` (k 15 mm), n for MarsSim is not
  given in docs/scm.md §5; we use 1.0 and say so here.
* Chrono demo sets: ``chrono_soft``, ``chrono_viper``, ``chrono_lete``, and ``chrono_default``
  (the constructor defaults).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

FIELDS = ("K_phi", "K_c", "n", "c", "phi_deg", "k", "K", "R", "erosion_angle", "flow_factor")
# Fields that must be strictly positive (moduli, exponent, lengths); the others must be >= 0.
_POSITIVE = ("K_phi", "n", "k", "K")
_NONNEG = ("K_c", "c", "phi_deg", "R", "erosion_angle", "flow_factor")


class SoilParams(NamedTuple):
    """SCM soil parameters, Chrono order and units (see module docstring). Each field is an array:
    a scalar () for uniform soil, or (ny, nx) per grid node for spatially varying soil, or with a
    leading batch axis when vmapped."""

    K_phi: jax.Array
    K_c: jax.Array
    n: jax.Array
    c: jax.Array
    phi_deg: jax.Array
    k: jax.Array
    K: jax.Array
    R: jax.Array
    erosion_angle: jax.Array
    flow_factor: jax.Array


_SEED = dict(K_phi=0.05e6, K_c=25.0, n=0.6, c=25.0, phi_deg=28.0, k=0.04, K=2.5e6, R=5e3)

# Wong Table 2.3: name -> (n, K_c, K_phi, c, phi, cohesive?)
_WONG = {
    "wong_dry_sand_lll": (1.1, 0.99e3, 1528.43e3, 1.04e3, 28.0, False),
    "wong_sandy_loam_lll_15": (0.7, 5.27e3, 1515.04e3, 1.72e3, 29.0, True),
    "wong_sandy_loam_lll_22": (0.2, 2.56e3, 43.12e3, 1.38e3, 38.0, True),
    "wong_sandy_loam_michigan_11": (0.9, 52.53e3, 1127.97e3, 4.83e3, 20.0, True),
    "wong_sandy_loam_michigan_23": (0.4, 11.42e3, 808.96e3, 9.65e3, 35.0, True),
    "wong_sandy_loam_hanamoto_26": (0.3, 2.79e3, 141.11e3, 13.79e3, 22.0, True),
    "wong_sandy_loam_hanamoto_32": (0.5, 0.77e3, 51.91e3, 5.17e3, 11.0, True),
    "wong_clayey_soil_thailand_38": (0.5, 13.19e3, 692.15e3, 4.14e3, 13.0, True),
    "wong_clayey_soil_thailand_55": (0.7, 16.03e3, 1262.53e3, 2.07e3, 10.0, True),
    "wong_heavy_clay_wes_25": (0.13, 12.70e3, 1555.95e3, 68.95e3, 34.0, True),
    "wong_heavy_clay_wes_40": (0.11, 1.84e3, 103.27e3, 20.69e3, 6.0, True),
    "wong_lean_clay_wes_22": (0.2, 16.43e3, 1724.69e3, 68.95e3, 20.0, True),
    "wong_lean_clay_wes_32": (0.15, 1.52e3, 119.61e3, 13.79e3, 11.0, True),
    "wong_lete_sand": (0.79, 102e3, 5301e3, 1.3e3, 31.1, False),
    "wong_upland_sandy_loam_51": (1.10, 74.6e3, 2080e3, 3.3e3, 33.7, True),
    "wong_rubicon_sandy_loam_43": (0.66, 6.9e3, 752e3, 3.7e3, 29.8, True),
    "wong_north_gower_clayey_loam_46": (0.73, 41.6e3, 2471e3, 6.1e3, 26.6, True),
    "wong_grenville_loam_24": (1.01, 0.06e3, 5880e3, 3.1e3, 29.8, True),
    "wong_snow_us": (1.6, 4.37e3, 196.72e3, 1.03e3, 19.7, False),
    "wong_snow_us_harrison": (1.6, 2.49e3, 245.90e3, 0.62e3, 23.2, False),
    "wong_snow_sweden": (1.44, 10.55e3, 66.08e3, 6e3, 20.7, False),
    "wong_dlr_mars_simulant": (0.8, 5.79e3, 180e3, 0.3e3, 17.8, False),
    "wong_lunar_nominal": (1.0, 1.4e3, 820e3, 0.17e3, 35.0, False),
}
_WONG_K_SAND, _WONG_K_COHESIVE, _DEFAULT_K, _DEFAULT_R = 0.01, 0.025, 4e7, 3e4

PRESETS: dict[str, dict[str, float]] = {
    "seed_sand": dict(_SEED),
    "seed_sand_c100": dict(_SEED, c=100.0),
    "chrono_default": dict(K_phi=2e6, K_c=0.0, n=1.1, c=50.0, phi_deg=20.0, k=0.01, K=5e7, R=0.0),
    "chrono_soft": dict(K_phi=0.2e6, K_c=0.0, n=1.1, c=0.0, phi_deg=30.0, k=0.01, K=4e7, R=3e4),
    "chrono_viper": dict(K_phi=2e6, K_c=0.0, n=1.1, c=0.0, phi_deg=30.0, k=0.01, K=2e8, R=3e4),
    "chrono_lete": dict(
        K_phi=5301e3, K_c=102e3, n=0.793, c=1.3e3, phi_deg=31.1, k=1.2e-2, K=4e8, R=3e4
    ),
    "hit_lss1": dict(
        K_phi=2407.4e3,
        K_c=15.6e3,
        n=1.10,
        c=250.0,
        phi_deg=31.9,
        k=0.010,
        K=_DEFAULT_K,
        R=_DEFAULT_R,
    ),
    "marssim": dict(
        K_phi=2259.1e3,
        K_c=13.6e3,
        n=1.0,
        c=462.3,
        phi_deg=35.0,
        k=0.015,
        K=_DEFAULT_K,
        R=_DEFAULT_R,
    ),
}
for _name, (_n, _kc, _kphi, _c, _phi, _coh) in _WONG.items():
    PRESETS[_name] = dict(
        K_phi=_kphi, K_c=_kc, n=_n, c=_c, phi_deg=_phi,
        k=_WONG_K_COHESIVE if _coh else _WONG_K_SAND, K=_DEFAULT_K, R=_DEFAULT_R,
    )  # fmt: skip
# docs/model.md §5 bulldozing values are the defaults for every preset.
for _p in PRESETS.values():
    _p.setdefault("erosion_angle", 25.0)
    _p.setdefault("flow_factor", 1.0)


def preset_names() -> list[str]:
    return sorted(PRESETS)


def get_preset(name: str) -> dict[str, float]:
    """Plain-float parameter dict of a named preset (a copy)."""
    if name not in PRESETS:
        raise ValueError(f"unknown soil preset {name!r}; valid names: {', '.join(preset_names())}")
    return dict(PRESETS[name])


def check_soil_values(values: dict, path: str = "soil") -> dict[str, float]:
    """Validate a full parameter dict on the host; returns it with K clamped to max(K, K_phi)."""
    out = {}
    for key, val in values.items():
        if key not in FIELDS:
            raise ValueError(
                f"{path}.{key}: unknown soil parameter; valid names: {', '.join(FIELDS)}"
            )
        arr = np.asarray(val, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{path}.{key}: must be finite, got {val!r}")
        if key in _POSITIVE and not np.all(arr > 0):
            raise ValueError(f"{path}.{key}: must be > 0, got {val!r}")
        if key in _NONNEG and not np.all(arr >= 0):
            raise ValueError(f"{path}.{key}: must be >= 0, got {val!r}")
        out[key] = arr if arr.ndim else float(arr)
    missing = [f for f in FIELDS if f not in out]
    if missing:
        raise ValueError(f"{path}: missing soil parameters {missing}")
    if not np.all(np.asarray(out["phi_deg"]) < 90.0):
        raise ValueError(f"{path}.phi_deg: must be < 90 degrees")
    # Chrono's SetSoilParameters: elastic_K = max(elastic_K, Bekker_Kphi), silently.
    out["K"] = np.maximum(out["K"], out["K_phi"])
    if np.ndim(out["K"]) == 0:
        out["K"] = float(out["K"])
    return out


def soil_params(preset: str = "seed_sand", dtype=None, path: str = "soil", **overrides):
    """Build a :class:`SoilParams` from a preset name plus overrides by field name.

    Unknown names and non-positive moduli raise ``ValueError`` naming ``path.field``.
    """
    values = get_preset(preset)
    values.update(overrides)
    values = check_soil_values(values, path)
    dtype = dtype or jnp.zeros(()).dtype
    return SoilParams(**{f: jnp.asarray(values[f], dtype) for f in FIELDS})


NONPASSIVE_WARN = 1e-3  # m: warn when Chrono's law is non-passive below this much sinkage


def nonpassive_sinkage(K_phi, K, n):
    """Sinkage (m) below which Chrono's node law is not passive: s* = (K_phi/K)^(1/(1-n)) for
    n < 1 (there K_phi s^n > K s, the first loading sets s_p < 0 and an unload/reload cycle
    returns more work than it took; docs/scm.md §2.4 step 8), 0 for n >= 1. K is clamped to
    max(K, K_phi) as Chrono does. K_c/b adds to K_phi, so this is a lower bound. Elementwise."""
    K_phi, K, n = (np.asarray(x, dtype=float) for x in (K_phi, K, n))
    K = np.maximum(K, K_phi)
    with np.errstate(divide="ignore", over="ignore"):
        s = (K_phi / K) ** (1.0 / np.where(n < 1.0, 1.0 - n, 1.0))
    return np.where(n < 1.0, s, 0.0)


def nonpassive_message(K_phi, K, n, path: str = "terrain.scm") -> str | None:
    """A warning text when :func:`nonpassive_sinkage` exceeds :data:`NONPASSIVE_WARN` for any
    element of the (broadcast) parameters, else None."""
    s = nonpassive_sinkage(K_phi, K, n)
    if not np.any(s > NONPASSIVE_WARN):
        return None
    i = np.unravel_index(np.argmax(s), s.shape) if s.ndim else ()
    kp, kk, nn = (float(np.broadcast_to(np.asarray(x, float), s.shape)[i]) for x in (K_phi, K, n))
    return (f"{path}: with K_phi = {kp:.3g}, K = {max(kk, kp):.3g}, n = {nn:.3g} Chrono's node law "
            f"is not passive below {float(s[i]):.3g} m of sinkage (Bekker K_phi s^n exceeds the "
            f"elastic line K s, so every load/unload cycle returns more work than it took and a "
            f"resting robot can chatter); raise K well above K_phi "
            f"(terrain.scm.overrides.K) or set terrain.scm.node_law: passive")  # fmt: skip


def stack_soil(params: list[SoilParams]) -> SoilParams:
    """Stack several SoilParams along a new leading axis (for ``jax.vmap`` over variants)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params)


def bekker_wong_sinkage(weight, area, b, K_c, K_phi, n):
    """Static plate sinkage z = (W / (A (K_c/b + K_phi)))^(1/n) (Bekker; Wong eq. 2.49)."""
    return (weight / (area * (K_c / b + K_phi))) ** (1.0 / n)


def tan_deg(x):
    return jnp.tan(x * (math.pi / 180.0))

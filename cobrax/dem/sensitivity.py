"""Forward-mode sensitivities of the wheel's descent to material parameters (docs/dem.md §3.6).

``descent_jvp`` pushes one tangent through a short-horizon rollout (``jax.jvp`` of
:func:`cobrax.dem.simulate.advance`): O(1) extra memory, ≈ 2–3× the primal cost. It holds
the neighbour list and capacities fixed over the horizon (integers carry no tangent; the force is
zero at the list boundary, docs/dem.md §2.3 item 8(e)) and reports the overflow flags so a caller
can reject a horizon whose list overflowed. Granular flow is chaotic and the Coulomb cap is
piecewise, so use short horizons (≲ 10³ steps) or ensemble averages; derivatives are of the
time-discrete simulation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cobrax.dem import simulate as sim
from cobrax.dem.materials import MATERIAL_NAMES

PARAMS = ("E", "mu", "crr", "cor")


def with_material(params: sim.DEMParams, name: str, a: str, b: str, value) -> sim.DEMParams:
    """Params with material quantity ``name`` set to ``value``: for E (``a`` only) the modulus of
    material ``a``; for the pair tables (mu, crr, cor) the symmetric (a, b) entry."""
    if name not in PARAMS:
        raise ValueError(f"parameter must be one of {PARAMS} (got {name!r})")
    ia, ib = MATERIAL_NAMES.index(a), MATERIAL_NAMES.index(b)
    mat = params.mat
    if name == "E":
        mat = mat._replace(E=mat.E.at[ia].set(value))
    else:
        t = getattr(mat, name).at[ia, ib].set(value).at[ib, ia].set(value)
        mat = mat._replace(**{name: t})
    return params._replace(mat=mat)


def descent_jvp(model, params, state, n_chunks: int, name="mu", a="wheel", b="terrain"):
    """Down-slope descent D = x_wheel(T) − x_wheel(0) over ``n_chunks × rebuild_every`` steps and
    its derivative dD/dθ w.r.t. one material parameter θ (see :func:`with_material`).

    Returns (D, dD/dθ, flags) with flags the :class:`~cobrax.dem.simulate.Flags` of the horizon.
    """
    ia, ib = MATERIAL_NAMES.index(a), MATERIAL_NAMES.index(b)
    theta0 = params.mat.E[ia] if name == "E" else getattr(params.mat, name)[ia, ib]

    key = (sim.model_key(model), n_chunks, name, a, b)
    if key not in _JVP_CACHE:

        def g(p, s, t, v):
            def f(theta):
                st, _ = sim.advance(model, with_material(p, name, a, b, theta), s, n_chunks)
                return st.wheel.pos[0] - s.wheel.pos[0], st.flags

            return jax.jvp(f, (t,), (v,))

        _JVP_CACHE[key] = (model, jax.jit(g))
    (d, flags), (dd, _) = _JVP_CACHE[key][1](params, state, theta0, jnp.ones_like(theta0))
    return d, dd, flags


_JVP_CACHE: dict = {}

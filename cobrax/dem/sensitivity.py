"""Forward-mode sensitivities of a tumbling body's descent on the DEM bed to the bed's material
parameters (docs/dem.md §3.6).

:func:`descent_jvp` pushes one tangent through a short-horizon run of the tumbler
(:class:`cobrax.tumbling.Tumbler` on ``terrain.model: dem``, the ``tilted_gravity`` frame, so
down-slope is +x): ``jax.jvp`` of ``n_frames`` log intervals, O(1) extra memory, ≈ 2–3× the
primal cost. The neighbour lists and capacities are integers and carry no tangent (the force is
zero at the list boundary, docs/dem.md §2.3 item 8(e)); the overflow flags come back so a caller
can reject a horizon whose list overflowed. Granular flow is chaotic and the Coulomb cap is
piecewise, so use short horizons (≲ 10³ DEM sub-steps) or ensemble averages; derivatives are of
the time-discrete simulation.
"""

from __future__ import annotations

from functools import partial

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


def material_value(params: sim.DEMParams, name: str, a: str, b: str):
    """The current value of the quantity :func:`with_material` sets."""
    ia, ib = MATERIAL_NAMES.index(a), MATERIAL_NAMES.index(b)
    return params.mat.E[ia] if name == "E" else getattr(params.mat, name)[ia, ib]


def descent_jvp(tum, params, state, n_frames: int, name="mu", a="wheel", b="terrain"):
    """Down-slope descent D = x(T) − x(0) of the tumbler ``tum``'s body over ``n_frames`` log
    intervals from ``state`` (``params``: the DEM ground's :class:`DEMGroundParams`, from
    :func:`cobrax.tumbling.make_tumbler`) and its derivative dD/dθ with respect to one material
    parameter θ of the bed (see :func:`with_material`; ``wheel`` is the body's material).

    Returns (D, dD/dθ, flags) with flags the DEM's :class:`~cobrax.dem.simulate.Flags` over the
    horizon. One compiled program per (tumbler, horizon, parameter): ``jax.jit`` caches by
    their values."""
    if name not in PARAMS:
        raise ValueError(f"parameter must be one of {PARAMS} (got {name!r})")
    return _descent_jvp(tum, int(n_frames), name, a, b, params, state)


@partial(jax.jit, static_argnums=(0, 1, 2, 3, 4))
def _descent_jvp(tum, n_frames, name, a, b, params, state):
    theta0 = material_value(params.dem, name, a, b)

    def descent(theta):
        p = params._replace(dem=with_material(params.dem, name, a, b, theta))
        st, _ = jax.lax.scan(lambda s, _: (tum.frame(p, s)[0], None), state, None,
                             length=n_frames)  # fmt: skip
        return st.p[0] - state.p[0], st.ground.dem.flags

    (d, flags), (dd, _) = jax.jvp(descent, (theta0,), (jnp.ones_like(theta0),))
    return d, dd, flags

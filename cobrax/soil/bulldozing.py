"""Vectorised, volume-conserving bulldozing for the SCM grid (docs/scm.md §2.5).

Per step, after the per-node law, in a dilated window of ``W + 2 (rings + 2)`` nodes around each
body (so the work stays proportional to the bodies, never to the grid):

1. **Boundary raise, per body.** T = touched nodes (pressure > 0, damping included, as Chrono).
   For body b, V_b = sum of this step's plastic sinkage increments over its touched nodes
   (a height sum; volume V_b d^2). Boundary_b = 4-neighbours of b's touched nodes that are not
   touched. Each is raised by flow_factor * V_b / |Boundary_b| (level and initial level together,
   as Chrono's "add material"). Chrono does this per patch; our patches are per body (see
   :mod:`cobrax.soil.scm`).
2. **Erosion domain** D = (union of all boundaries) dilated ``rings`` times by 4-neighbours,
   minus touched nodes (Chrono adds existing nodes only if their pressure is <= 0).
3. **Erosion, ``iterations`` Jacobi sweeps.** For each 4-neighbour edge (p, q) with p or q in D
   and neither touched: dy = h_p - h_q, a flux max(|dy| - d tan(erosion_angle), 0) / 8 moves from
   the higher to the lower node. All fluxes of a sweep come from the same levels (Jacobi; Chrono
   updates in place in hash-set order, Gauss-Seidel, so its results are order dependent).

Volume conservation (deviation from Chrono, whose remainder bookkeeping loses or creates
material): every transfer is antisymmetric (what leaves p arrives at q) and applied once per edge
(an edge lying in several overlapping windows is applied only by the lowest-index window), and
the boundary raise adds exactly flow_factor * V_b. So the bulldozing stage changes the total soil
height sum by exactly flow_factor * sum_b V_b (zero for the erosion sweeps), to float rounding.
There is no clamping at the hit level and no mass remainder: material raised under a body
(hit but unloaded boundary nodes) is simply there at the next step and is then loaded by the body.
The erosion-neighbour test uses "not touched" (pressure <= 0) for both ends where Chrono requires
the neighbour's pressure to be exactly 0.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from cobrax.mathx import smoothstep
from cobrax.soil import windows
from cobrax.soil.tiles import DenseStore


def dilate4(m):
    """4-neighbour dilation of boolean masks (..., R, C) (nodes outside count as False)."""
    p = jnp.pad(m, [(0, 0)] * (m.ndim - 2) + [(1, 1), (1, 1)])
    return m | p[..., :-2, 1:-1] | p[..., 2:, 1:-1] | p[..., 1:-1, :-2] | p[..., 1:-1, 2:]


def edge_ownership(dor, size):
    """Masks (nb, size, size-1) horizontal and (nb, size-1, size) vertical: True where the edge
    of window b is not fully inside any lower-index window a < b (so each edge is applied once).
    dor: (nb, 2) unclipped window origins (ix, iy)."""
    nb = dor.shape[0]
    r = dor[:, 1, None] + jnp.arange(size)  # (nb, size) global rows of window b
    c = dor[:, 0, None] + jnp.arange(size)
    in_r = (r[None] >= dor[:, 1, None, None]) & (r[None] < dor[:, 1, None, None] + size)
    in_c = (c[None] >= dor[:, 0, None, None]) & (c[None] < dor[:, 0, None, None] + size)
    lower = (jnp.arange(nb)[:, None] < jnp.arange(nb)[None, :])[:, :, None, None]  # a < b
    hh = in_r[:, :, :, None] & (in_c[:, :, None, :-1] & in_c[:, :, None, 1:])
    vv = (in_r[:, :, :-1, None] & in_r[:, :, 1:, None]) & in_c[:, :, None, :]
    return ~jnp.any(lower & hh, axis=0), ~jnp.any(lower & vv, axis=0)


def soft_dilate4(m):
    """4-neighbour dilation of weights (..., R, C) in [0, 1]: the max over the node and its
    4-neighbours (outside: 0). Equals :func:`dilate4` on 0/1 weights; continuous in m."""
    p = jnp.pad(m, [(0, 0)] * (m.ndim - 2) + [(1, 1), (1, 1)])
    return jnp.maximum(
        jnp.maximum(m, jnp.maximum(p[..., :-2, 1:-1], p[..., 2:, 1:-1])),
        jnp.maximum(p[..., 1:-1, :-2], p[..., 1:-1, 2:]),
    )


def bulldoze(level, level0, sigma, origin, touched_core, dsp_sum, erosion_angle, flow_factor, *,
             nx, ny, window, spacing, iterations, rings, index=False, touch_ramp=0.0,
             stiffness=None, store=None):  # fmt: skip
    """Apply boundary raise and erosion; returns new (level, level0), grid arrays (ny, nx)
    (or the pooled fields of a :class:`cobrax.soil.tiles.TileStore` ``store``).

    sigma: (ny, nx) this step's pressure; origin: (nb, 2) core window origins (ix, iy);
    touched_core: (nb, W, W) nodes touched by each body in its core window; dsp_sum: (nb,)
    sum of this step's plastic sinkage increments over them. index: move windows by per-node
    indices instead of slices (:func:`cobrax.soil.windows.use_index`); store: how windows move
    between the fields and the sweeps (default the dense grid, :class:`DenseStore` (index)).

    touch_ramp > 0 (m, config ``bulldozing.touch_ramp``; needs ``stiffness`` K, Pa/m): the smooth
    formulation. "Touched" becomes a weight t = smoothstep(sigma / K, touch_ramp) (pressure as an
    elastic penetration; touched_core then holds these weights and dsp_sum their weighted sum),
    boundary and erosion-domain masks become weights through :func:`soft_dilate4` and products
    with 1 - t, the boundary raise is shared in proportion to the boundary weights (exactly
    conservative as before) and each erosion edge's flux is scaled by its weight. With 0/1
    weights every step is the exact one, so touch_ramp -> 0 recovers the exact bulldozing.
    """
    store = store or DenseStore(index)
    if touch_ramp > 0.0:
        return _bulldoze_smooth(level, level0, sigma, origin, touched_core, dsp_sum,
                                erosion_angle, flow_factor, nx=nx, ny=ny, window=window,
                                spacing=spacing, iterations=iterations, rings=rings, store=store,
                                touch_ramp=touch_ramp, stiffness=stiffness)  # fmt: skip
    P = rings + 2
    Q = rings + 1
    Wd = window + 2 * P
    dor = origin - P
    ve = windows.inside(dor - Q, Wd + 2 * Q, (ny, nx))
    T_e = (store.gather(sigma, dor - Q, Wd + 2 * Q) > 0) & ve
    B_e = dilate4(T_e) & ~T_e & ve
    D_e = B_e
    for _ in range(rings):
        D_e = dilate4(D_e)
    D_e = D_e & ~T_e & ve
    crop = (slice(None), slice(Q, Q + Wd), slice(Q, Q + Wd))
    D, T, valid = D_e[crop], T_e[crop], ve[crop]

    Tb = jnp.zeros(T.shape, bool).at[:, P : P + window, P : P + window].set(touched_core)
    Bb = dilate4(Tb) & ~T & valid
    nB = jnp.sum(Bb, axis=(1, 2))
    rise = flow_factor * dsp_sum / jnp.maximum(nB, 1).astype(level.dtype)
    dh = jnp.where(Bb, rise[:, None, None], 0.0)
    level = store.add(level, dor, dh)
    level0 = store.add(level0, dor, dh)

    own_h, own_v = edge_ownership(dor, Wd)
    free = valid & ~T
    act_h = own_h & free[:, :, :-1] & free[:, :, 1:] & (D[:, :, :-1] | D[:, :, 1:])
    act_v = own_v & free[:, :-1, :] & free[:, 1:, :] & (D[:, :-1, :] | D[:, 1:, :])
    dylim = spacing * jnp.tan(erosion_angle * (math.pi / 180.0))
    return _erode(level, level0, dor, Wd, store, act_h, act_v, dylim, iterations, _masked)


def _bulldoze_smooth(level, level0, sigma, origin, t_core, dsp_sum, erosion_angle, flow_factor, *,
                     nx, ny, window, spacing, iterations, rings, store, touch_ramp,
                     stiffness):  # fmt: skip
    """:func:`bulldoze` with touched / boundary / domain weights instead of masks."""
    P = rings + 2
    Q = rings + 1
    Wd = window + 2 * P
    dor = origin - P
    ve = windows.inside(dor - Q, Wd + 2 * Q, (ny, nx)).astype(level.dtype)
    sig_e = store.gather(sigma, dor - Q, Wd + 2 * Q)
    T_e = smoothstep(sig_e / stiffness, touch_ramp) * ve
    B_e = soft_dilate4(T_e) * (1.0 - T_e) * ve
    D_e = B_e
    for _ in range(rings):
        D_e = soft_dilate4(D_e)
    D_e = D_e * (1.0 - T_e) * ve
    crop = (slice(None), slice(Q, Q + Wd), slice(Q, Q + Wd))
    D, T, valid = D_e[crop], T_e[crop], ve[crop]

    Tb = jnp.zeros(T.shape, level.dtype).at[:, P : P + window, P : P + window].set(t_core)
    Bb = soft_dilate4(Tb) * (1.0 - T) * valid
    nB = jnp.sum(Bb, axis=(1, 2))
    share = jnp.where(nB[:, None, None] > 0, Bb / jnp.where(nB > 0, nB, 1.0)[:, None, None], 0.0)
    dh = flow_factor * dsp_sum[:, None, None] * share
    level = store.add(level, dor, dh)
    level0 = store.add(level0, dor, dh)

    own_h, own_v = edge_ownership(dor, Wd)
    free = valid * (1.0 - T)
    act_h = own_h * free[:, :, :-1] * free[:, :, 1:] * jnp.maximum(D[:, :, :-1], D[:, :, 1:])
    act_v = own_v * free[:, :-1, :] * free[:, 1:, :] * jnp.maximum(D[:, :-1, :], D[:, 1:, :])
    dylim = spacing * jnp.tan(erosion_angle * (math.pi / 180.0))
    return _erode(level, level0, dor, Wd, store, act_h, act_v, dylim, iterations, _weighted)


def _masked(act, f):
    return jnp.where(act, f, 0.0)


def _weighted(act, f):
    return act * f


def _erode(level, level0, dor, Wd, store, act_h, act_v, dylim, iterations, gate):
    """``iterations`` Jacobi erosion sweeps of the windows at ``dor``: between neighbours whose
    pair is active (``gate(act, flux)``: a mask, or a weight of the smooth bulldozing), a flux
    max(|dy| - dylim, 0) / 8 moves downhill; level and initial level move together."""
    for _ in range(iterations):
        h = store.gather_level(level, dor, Wd)
        dyh = h[:, :, :-1] - h[:, :, 1:]
        fh = gate(act_h, jnp.sign(dyh) * jnp.maximum(jnp.abs(dyh) - dylim, 0.0) / 8.0)
        dyv = h[:, :-1, :] - h[:, 1:, :]
        fv = gate(act_v, jnp.sign(dyv) * jnp.maximum(jnp.abs(dyv) - dylim, 0.0) / 8.0)
        delta = jnp.zeros_like(h)
        delta = delta.at[:, :, :-1].add(-fh).at[:, :, 1:].add(fh)
        delta = delta.at[:, :-1, :].add(-fv).at[:, 1:, :].add(fv)
        level = store.add(level, dor, delta)
        level0 = store.add(level0, dor, delta)
    return level, level0

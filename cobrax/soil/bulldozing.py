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

import jax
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
             stiffness=None, store=None, packed=None):  # fmt: skip
    """Apply boundary raise and erosion; returns new (level, level0), grid arrays (ny, nx)
    (or the pooled fields of a :class:`cobrax.soil.tiles.TileStore` ``store``).

    sigma: (ny, nx) this step's pressure; origin: (nb, 2) core window origins (ix, iy);
    touched_core: (nb, W, W) nodes touched by each body in its core window; dsp_sum: (nb,)
    sum of this step's plastic sinkage increments over them. index: move windows by per-node
    indices instead of slices (:func:`cobrax.soil.windows.use_index`); store: how windows move
    between the fields and the sweeps (default the dense grid, :class:`DenseStore` (index));
    packed: compute the boundary and erosion-edge masks on row bit masks (:func:`_masks_packed`)
    or on booleans (:func:`_masks`), the same masks; None: packed where the grown window's rows
    fit (at most :data:`MAX_PACKED` nodes: 27 for COBRA's window of 9).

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
    if packed is None:
        packed = Wd + 2 * Q <= MAX_PACKED
    masks = _masks_packed if packed else _masks
    Bb, act_h, act_v = masks(T_e, ve, touched_core, dor, window, rings)
    nB = jnp.sum(Bb, axis=(1, 2))
    rise = flow_factor * dsp_sum / jnp.maximum(nB, 1).astype(level.dtype)
    dh = jnp.where(Bb, rise[:, None, None], 0.0)
    level = store.add(level, dor, dh)
    level0 = store.add(level0, dor, dh)
    dylim = spacing * jnp.tan(erosion_angle * (math.pi / 180.0))
    return _erode(level, level0, dor, Wd, store, act_h, act_v, dylim, iterations, _masked)


def _masks(T_e, ve, touched_core, dor, window, rings):
    """The boundary of each body's touched nodes and the active erosion edges of its dilated
    window, as boolean arrays: (Bb (nb, Wd, Wd), act_h (nb, Wd, Wd-1), act_v (nb, Wd-1, Wd)).
    T_e, ve (nb, E, E): touched and in-grid nodes of the windows grown by Q = rings + 1."""
    P, Q = rings + 2, rings + 1
    Wd = window + 2 * P
    B_e = dilate4(T_e) & ~T_e & ve
    D_e = B_e
    for _ in range(rings):
        D_e = dilate4(D_e)
    D_e = D_e & ~T_e & ve
    crop = (slice(None), slice(Q, Q + Wd), slice(Q, Q + Wd))
    D, T, valid = D_e[crop], T_e[crop], ve[crop]
    Tb = jnp.zeros(T.shape, bool).at[:, P : P + window, P : P + window].set(touched_core)
    Bb = dilate4(Tb) & ~T & valid
    own_h, own_v = edge_ownership(dor, Wd)
    free = valid & ~T
    act_h = own_h & free[:, :, :-1] & free[:, :, 1:] & (D[:, :, :-1] | D[:, :, 1:])
    act_v = own_v & free[:, :-1, :] & free[:, 1:, :] & (D[:, :-1, :] | D[:, 1:, :])
    return Bb, act_h, act_v


MAX_PACKED = 31  # widest grown window (nodes) whose rows :func:`_masks_packed` packs in uint32


def pack_rows(m):
    """Boolean masks (..., R, C), C <= 31, as row bit masks (..., R) uint32 (bit j: column j)."""
    bit = jnp.left_shift(jnp.uint32(1), jnp.arange(m.shape[-1], dtype=jnp.uint32))
    return jnp.sum(jnp.where(m, bit, jnp.uint32(0)), axis=-1, dtype=jnp.uint32)


def unpack_rows(b, C: int):
    """Row bit masks (..., R) uint32 as boolean masks (..., R, C)."""
    return (jnp.right_shift(b[..., None], jnp.arange(C, dtype=jnp.uint32)) & 1).astype(bool)


def dilate4_rows(b, C: int):
    """:func:`dilate4` of row bit masks (..., R) of C columns (nodes outside count as False)."""
    full = jnp.uint32((1 << C) - 1)
    pad = [(0, 0)] * (b.ndim - 1)
    above = jnp.pad(b[..., :-1], pad + [(1, 0)])  # row i-1
    below = jnp.pad(b[..., 1:], pad + [(0, 1)])  # row i+1
    return b | (jnp.left_shift(b, 1) & full) | jnp.right_shift(b, 1) | above | below


def _interval_bits(lo, hi):
    """uint32 masks with bits lo .. hi-1 set (0 <= lo, hi <= 31; none where hi <= lo)."""
    one = jnp.uint32(1)
    lo = lo.astype(jnp.uint32)
    hi = jnp.maximum(hi, lo).astype(jnp.uint32)
    return (jnp.left_shift(one, hi) - one) ^ (jnp.left_shift(one, lo) - one)


def edge_ownership_rows(dor, size):
    """:func:`edge_ownership` as row bit masks: (nb, size) over the size-1 horizontal edges of
    each row, (nb, size-1) over the size columns of each vertical edge row. An edge of window
    b is in window a < b iff its rows and columns are: both are intervals of b's local
    indices, so each (a, b) contributes one column mask to the rows it covers."""
    nb = dor.shape[0]
    dr = dor[:, None, 1] - dor[None, :, 1]  # [a, b]: a's first row in b's local rows
    dc = dor[:, None, 0] - dor[None, :, 0]
    lo_r, hi_r = jnp.clip(dr, 0, size), jnp.clip(dr + size, 0, size)
    lo_c, hi_c = jnp.clip(dc, 0, size), jnp.clip(dc + size, 0, size)
    cols = _interval_bits(lo_c, hi_c)  # [a, b]: columns of b inside a
    pairs = _interval_bits(lo_c, hi_c - 1)  # [a, b]: horizontal edges (j, j+1) of b inside a
    lower = (jnp.arange(nb)[:, None] < jnp.arange(nb)[None, :])[..., None]  # a < b
    i = jnp.arange(size)
    row_in = lower & (i >= lo_r[..., None]) & (i < hi_r[..., None])  # (a, b, size)
    pair_in = lower & (i[:-1] >= lo_r[..., None]) & (i[1:] < hi_r[..., None])
    zero = jnp.uint32(0)
    h = jax.lax.reduce(jnp.where(row_in, pairs[..., None], zero), zero, jax.lax.bitwise_or, (0,))
    v = jax.lax.reduce(jnp.where(pair_in, cols[..., None], zero), zero, jax.lax.bitwise_or, (0,))
    return ~h & jnp.uint32((1 << (size - 1)) - 1), ~v & jnp.uint32((1 << size) - 1)


def _masks_packed(T_e, ve, touched_core, dor, window, rings):
    """:func:`_masks` computed on row bit masks (the same booleans, 20-30x fewer operations:
    a dilation is five operations per row instead of per node)."""
    P, Q = rings + 2, rings + 1
    Wd = window + 2 * P
    E = Wd + 2 * Q
    t_e, v_e = pack_rows(T_e), pack_rows(ve)
    b_e = dilate4_rows(t_e, E) & ~t_e & v_e
    d_e = b_e
    for _ in range(rings):
        d_e = dilate4_rows(d_e, E)
    d_e = d_e & ~t_e & v_e
    keep = jnp.uint32((1 << Wd) - 1)
    crop = lambda b: jnp.right_shift(b[:, Q : Q + Wd], Q) & keep  # noqa: E731
    D, T, valid = crop(d_e), crop(t_e), crop(v_e)
    tb = jnp.left_shift(pack_rows(touched_core), P)
    tb = jnp.pad(tb, [(0, 0), (P, P)])
    Bb = dilate4_rows(tb, Wd) & ~T & valid
    own_h, own_v = edge_ownership_rows(dor, Wd)
    free = valid & ~T
    act_h = own_h & free & jnp.right_shift(free, 1) & (D | jnp.right_shift(D, 1))
    act_v = own_v & free[:, :-1] & free[:, 1:] & (D[:, :-1] | D[:, 1:])
    return unpack_rows(Bb, Wd), unpack_rows(act_h, Wd - 1), unpack_rows(act_v, Wd)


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

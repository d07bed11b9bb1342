"""Fixed-capacity cell list → dense, both-sided neighbour list (docs/dem.md §2.3, §3.5 step 2–3).

Layout: ``nbr`` (N, K) int32, the ids of the spheres within r_i + r_j + skin of sphere i that
belong to another owner, in increasing id order, padded with N. Every pair appears twice (once
per side), so forces are a row sum and need no scatter.

Build (all static shapes, chunked over spheres to bound memory):

1. cell = floor((x − origin)/cell_size), clipped into the grid (clipping is monotone and
   non-expanding, so spheres outside the grid stay adjacent to their true neighbours); hash,
   ``argsort``; ``searchsorted`` gives each cell's start and count.
2. For each sphere read a fixed window of W entries from each of the 27 stencil cells
   (27·W candidates), mask by count, owner and distance, and keep the K smallest ids with
   ``lax.top_k``.
3. Flags, returned as data: ``cell_overflow`` (a cell holds more than W spheres) and
   ``nbr_overflow`` (a sphere has more than K candidates). The host reallocates and replays.

Tangential history survives a rebuild by matching pair ids (:func:`remap_history`, K_old×K_new
compare per sphere, as JaxDEM's ``_remap_history_array``).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

_OFFSETS = np.array(
    [[i, j, k] for k in (-1, 0, 1) for j in (-1, 0, 1) for i in (-1, 0, 1)], np.int32
)


@dataclass(frozen=True)
class Grid:
    """Static cell grid: ``origin`` (3,), ``cell_size`` (≥ 2 r_max + skin), ``dims``
    (nx, ny, nz)."""

    origin: tuple[float, float, float]
    cell_size: float
    dims: tuple[int, int, int]

    @staticmethod
    def covering(lo, hi, cell_size: float) -> Grid:
        lo = np.asarray(lo, float)
        hi = np.asarray(hi, float)
        dims = np.maximum(np.ceil((hi - lo) / cell_size).astype(int), 1)
        return Grid(tuple(lo.tolist()), float(cell_size), tuple(int(d) for d in dims))

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.dims))


def cell_coords(grid: Grid, x):
    """(N, 3) int32 cell coordinates, clipped into the grid."""
    dims = jnp.asarray(grid.dims, jnp.int32)
    c = jnp.floor((x - jnp.asarray(grid.origin, x.dtype)) / grid.cell_size).astype(jnp.int32)
    return jnp.clip(c, 0, dims - 1)


def cell_hash(grid: Grid, c):
    nx, ny, _ = grid.dims
    return (c[..., 2] * ny + c[..., 1]) * nx + c[..., 0]


def build_neighbors(grid: Grid, x, radius, owner, skin, K: int, W: int, chunk: int = 32768):
    """Dense neighbour list of spheres x (N, 3), radius (N,), owner (N,) int32.

    Returns ``(nbr (N, K) int32, nbr_overflow bool, cell_overflow bool, max_count int32)``
    where ``max_count`` is the largest number of candidates of any sphere (for reallocation).
    """
    n = x.shape[0]
    x = jax.lax.stop_gradient(x)
    c = cell_coords(grid, x)
    h = cell_hash(grid, c)
    order = jnp.argsort(h).astype(jnp.int32)
    hs = h[order]
    cells = jnp.arange(grid.n_cells, dtype=jnp.int32)
    start = jnp.searchsorted(hs, cells, side="left").astype(jnp.int32)
    count = jnp.searchsorted(hs, cells, side="right").astype(jnp.int32) - start
    cell_overflow = jnp.max(count) > W
    dims = jnp.asarray(grid.dims, jnp.int32)
    offs = jnp.asarray(_OFFSETS)
    win = jnp.arange(W, dtype=jnp.int32)

    def one(i):
        ci = c[i]
        nc = ci[None, :] + offs  # (27, 3)
        inside = jnp.all((nc >= 0) & (nc < dims), axis=-1)
        cid = jnp.where(inside, cell_hash(grid, jnp.clip(nc, 0, dims - 1)), 0)
        st, ct = start[cid], jnp.where(inside, count[cid], 0)
        slot = st[:, None] + win[None, :]
        ok = win[None, :] < ct[:, None]
        j = order[jnp.clip(slot, 0, n - 1)].reshape(-1)
        ok = ok.reshape(-1)
        d = x[i] - x[j]
        r2 = jnp.sum(d * d, axis=-1)
        cut = radius[i] + radius[j] + skin
        ok = ok & (owner[j] != owner[i]) & (r2 < cut * cut)
        key = jnp.where(ok, -j.astype(jnp.float32), -jnp.inf)
        kk = min(K, key.shape[0])
        val, idx = jax.lax.top_k(key, kk)
        sel = jnp.where(val > -jnp.inf, j[idx], n)
        if kk < K:
            sel = jnp.concatenate([sel, jnp.full((K - kk,), n, jnp.int32)])
        return sel.astype(jnp.int32), jnp.sum(ok).astype(jnp.int32)

    ids = jnp.arange(n, dtype=jnp.int32)
    nbr, cnt = jax.lax.map(one, ids, batch_size=min(chunk, max(n, 1)))
    max_count = jnp.max(cnt) if n > 0 else jnp.int32(0)
    return nbr, max_count > K, cell_overflow, max_count


def remap_history(old_nbr, new_nbr, n_pad: int, *hist):
    """Carry per-slot history arrays (N, K_old, ...) to the new list (N, K_new, ...) by matching
    neighbour ids; slots without a match (and padding slots, id ``n_pad``) start from zero.

    Rows are sorted ascending with padding ``n_pad`` (> every id) at the end, as
    :func:`build_neighbors` emits them, so each new id is looked up by a per-row binary search:
    O(N K log K) work and O(N K) memory (a dense K_old × K_new match would be 12 GB at 3 M
    spheres, K = 32)."""
    idx = jax.vmap(lambda o, q: jnp.searchsorted(o, q, side="left"))(old_nbr, new_nbr)
    idx = jnp.minimum(idx, old_nbr.shape[1] - 1).astype(jnp.int32)
    found = (jnp.take_along_axis(old_nbr, idx, axis=1) == new_nbr) & (new_nbr != n_pad)
    out = []
    for a in hist:
        if a.ndim == 2:
            g = jnp.take_along_axis(a, idx, axis=1)
            out.append(jnp.where(found, g, jnp.zeros((), a.dtype)))
        else:
            g = jnp.take_along_axis(a, idx[:, :, None], axis=1)
            out.append(jnp.where(found[:, :, None], g, jnp.zeros((), a.dtype)))
    return tuple(out)


def brute_force_neighbors(x: np.ndarray, radius: np.ndarray, owner: np.ndarray, skin: float):
    """Reference O(N²) NumPy version: list of sorted neighbour-id lists (for tests)."""
    out = []
    for i in range(len(x)):
        d = np.linalg.norm(x - x[i], axis=1)
        ok = (d < radius + radius[i] + skin) & (owner != owner[i])
        out.append(sorted(np.nonzero(ok)[0].tolist()))
    return out

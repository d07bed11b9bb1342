"""Sparse storage of the SCM grid: fixed-size tiles allocated where the soil is worked.

The dense grid holds every node of every world: 7 float32 fields x 180,000 nodes = 5 MB a world
on the default 9 x 8 m grid at 2 cm, 83 GB at 16,384 worlds, although a robot works a few
square metres of it. Chrono's SCM keeps only the nodes it has modified, in a hash map. Here the
grid is cut into ``size x size``-node tiles; a world holds

* ``table`` (nty, ntx) int32: the pool slot of each tile, -1 for a tile never worked;
* a pool of ``capacity`` tiles per field, stored flat: node (r, c) of slot s is element
  ``s size² + (r mod size) size + (c mod size)``;
* ``used`` () int32: the slots handed out so far (slots are never freed).

A node outside every allocated tile is undisturbed: its level and initial level are the
undeformed surface h0 and every other field is 0. So the pool stores the levels **relative to
h0** (``level - h0``, ``level0 - h0``): a fresh tile is all zeros, and allocating it writes only
the table. The step's results are the dense grid's to float rounding (``tests/test_scm_tiles.py``:
float64, 1e-11 relative).

Each step allocates, before any write, every tile that the windows of the bodies that hit the
soil this step write to (their core window, or with bulldozing the dilated window, which holds
every node the boundary raise and the erosion sweeps can change: ``cobrax.soil.scm``). A tile
that finds the pool full is counted (``full``) and its writes are dropped, so the counter must
stay 0 for valid results, like the SCM's ``overflow``. Reads of unallocated nodes return the
undisturbed values; writes to them are dropped (they are exactly zero by construction).

:class:`DenseStore` and :class:`TileStore` give the SCM step one interface to both layouts:
``gather`` / ``gather_level`` (the latter adds h0 for tiles), ``add`` and ``set_zero`` of
``(nb, size, size)`` windows at origins ``(ix, iy)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from cobrax.soil import windows


def tile_grid(shape: tuple[int, int], size: int) -> tuple[int, int]:
    """(nty, ntx): tiles per axis covering a grid of ``shape`` (ny, nx) nodes."""
    return -(-shape[0] // size), -(-shape[1] // size)


def tiles_spanned(window: int, size: int) -> int:
    """The most tiles per axis that a window of ``window`` nodes can overlap."""
    return (window + size - 2) // size + 1


def _rows_cols(origin, size, shape, clip):
    ny, nx = shape
    r = origin[:, 1, None] + jnp.arange(size)
    c = origin[:, 0, None] + jnp.arange(size)
    if clip:
        return jnp.clip(r, 0, ny - 1), jnp.clip(c, 0, nx - 1)
    return r, c


def _pool_index(table, r, c, size: int, capacity: int):
    """Flat pool indices of the in-grid nodes at rows ``r`` and columns ``c`` (broadcastable):
    ``slot size² + (r mod size) size + (c mod size)``, or ``capacity size²`` (out of bounds) in
    an unallocated tile."""
    slot = table[r // size, c // size]
    return jnp.where(slot >= 0, slot * (size * size) + (r % size) * size + c % size,
                     capacity * size * size)  # fmt: skip


def node_index(table, origin, win: int, size: int, capacity: int, shape, clip: bool = True):
    """(nb, win, win) flat pool indices of the window nodes; ``capacity size²`` (out of bounds:
    reads give 0, writes are dropped) for unallocated tiles and, with ``clip=False``, for nodes
    outside the grid (``clip=True`` reads the nearest edge node, as :func:`windows.gather`)."""
    ny, nx = shape
    r, c = _rows_cols(origin, win, shape, clip)
    ok = ((r >= 0) & (r < ny))[:, :, None] & ((c >= 0) & (c < nx))[:, None, :]
    rc, cc = jnp.clip(r, 0, ny - 1), jnp.clip(c, 0, nx - 1)
    idx = _pool_index(table, rc[:, :, None], cc[:, None, :], size, capacity)
    return jnp.where(ok, idx, capacity * size * size)


def allocate(table, used, origin, win: int, active, size: int, capacity: int, shape):
    """Allocate the tiles that the windows ``(origin, win)`` of the ``active`` (nb,) bodies
    overlap and that hold no slot yet. Returns (table, used, full): ``full`` () int32 the tiles
    that found the pool full (left unallocated).

    Each wanted tile gets exactly one new slot, however many windows want it: the candidates
    mark their tile in the table with a scatter-min of their own (negative) tag, the first
    (lowest tag) takes the slot, numbered by a prefix sum over those winners: the tiles take
    slots in the order body, row, column in which the windows first overlap them."""
    ny, nx = shape
    nty, ntx = table.shape
    m = tiles_spanned(win, size)
    lo_r = jnp.clip(origin[:, 1], 0, ny - 1) // size
    hi_r = jnp.clip(origin[:, 1] + win - 1, 0, ny - 1) // size
    lo_c = jnp.clip(origin[:, 0], 0, nx - 1) // size
    hi_c = jnp.clip(origin[:, 0] + win - 1, 0, nx - 1) // size
    tr = lo_r[:, None] + jnp.arange(m)
    tc = lo_c[:, None] + jnp.arange(m)
    valid = (tr <= hi_r[:, None])[:, :, None] & (tc <= hi_c[:, None])[:, None, :]
    valid = (valid & active[:, None, None]).reshape(-1)
    tid = jnp.clip(tr, 0, nty - 1)[:, :, None] * ntx + jnp.clip(tc, 0, ntx - 1)[:, None, :]
    tid = tid.reshape(-1)
    flat = table.reshape(-1)
    need = valid & (flat[tid] < 0)
    n_all = nty * ntx
    tag = jnp.arange(tid.shape[0], dtype=flat.dtype) - (tid.shape[0] + 1)  # < -1, first lowest
    marked = flat.at[jnp.where(need, tid, n_all)].min(tag, mode="drop")
    first = need & (marked[tid] == tag)
    slot = used + jnp.cumsum(first.astype(used.dtype)) - 1
    ok = first & (slot < capacity)
    flat = marked.at[jnp.where(first, tid, n_all)].set(jnp.where(ok, slot, -1), mode="drop")
    n_ok = jnp.sum(ok).astype(used.dtype)
    return flat.reshape(nty, ntx), used + n_ok, jnp.sum(first & ~ok).astype(jnp.int32)


def dense_field(pool, table, size: int, capacity: int, shape):
    """(ny, nx) grid of a pooled field (0 at unallocated nodes)."""
    ny, nx = shape
    idx = _pool_index(table, jnp.arange(ny)[:, None], jnp.arange(nx)[None, :], size, capacity)
    return pool.at[idx].get(mode="fill", fill_value=0)


@dataclass(frozen=True)
class DenseStore:
    """Windows of the dense (ny, nx) grid (:mod:`cobrax.soil.windows`)."""

    index: bool  # per-node indices instead of slices (windows.use_index)

    def gather(self, a, origin, size, in_grid=False):
        return windows.gather(a, origin, size, in_grid=in_grid, index=self.index)

    gather_level = gather

    def add(self, a, origin, updates, in_grid=False):
        return windows.add(a, origin, updates, in_grid=in_grid, index=self.index)

    def set_zero(self, a, origin, size):
        return windows.set_zero(a, origin, size, index=self.index)


@dataclass(frozen=True)
class TileStore:
    """Windows of pooled fields through a world's tile ``table`` (this module's docstring).
    ``base(r, c)`` gives the undeformed level h0 at node rows r and columns c (broadcastable
    int arrays); :meth:`gather_level` adds it to the stored relative level."""

    table: jax.Array
    size: int
    capacity: int
    shape: tuple[int, int]
    base: Callable

    def _index(self, origin, win, clip):
        return node_index(self.table, origin, win, self.size, self.capacity, self.shape, clip)

    def gather(self, a, origin, size, in_grid=False):
        return a.at[self._index(origin, size, True)].get(mode="fill", fill_value=0)

    def gather_level(self, a, origin, size, in_grid=False):
        r, c = _rows_cols(origin, size, self.shape, clip=True)
        return self.gather(a, origin, size) + self.base(r[:, :, None], c[:, None, :])

    def add(self, a, origin, updates, in_grid=False):
        idx = self._index(origin, updates.shape[-1], False)
        return a.at[idx].add(updates.astype(a.dtype), mode="drop")

    def set_zero(self, a, origin, size):
        return a.at[self._index(origin, size, False)].set(jnp.zeros((), a.dtype), mode="drop")

"""Square windows of a grid, gathered and scattered as whole slices.

A window is ``size x size`` nodes with its lower corner at ``origin = (ix, iy)``; ``nb`` windows
at once (one per body). Each is moved as one slice (XLA gather / scatter with window dims), so
the index work is one start index per window instead of one (row, col) pair per node: the
per-node index form ``grid[R, C]`` / ``grid.at[R, C].add`` costs ``size²`` indices per window
and, under ``vmap``, as many scattered elements per world (the SCM step moves ~15 such windows
per body per step).

Windows may hang over the grid edge (the bulldozing windows around a body near the edge):

* :func:`gather` returns what the per-node form with clipped indices returns
  (``grid[clip(r), clip(c)]``: edge nodes repeated), by gathering the window at the origin
  clipped into the grid and shifting it locally with edge padding;
* :func:`add` drops the updates of nodes outside the grid (callers give them zero weight).

``in_grid=True`` declares that every window lies inside the grid (the SCM core windows, whose
origins are clipped): the local shift is skipped. ``index=True`` uses the per-node index form
instead of slices, with the same results; so does a window larger than the grid (tiny test
grids).

Which form is faster depends on the backend, measured on the SCM sidewinding benchmark (batch
4096 on an H100, batch 8 on a 2-core CPU; BENCHMARKS.md): slices are 2.4x faster than per-node
indices on XLA:CPU, and 1.7x slower on the H100. :func:`use_index` resolves the SCM config's
``window_transfer`` ("auto": index on accelerators, slices on CPU).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

_GATHER = lax.GatherDimensionNumbers(
    offset_dims=(1, 2), collapsed_slice_dims=(), start_index_map=(0, 1)
)
_SCATTER = lax.ScatterDimensionNumbers(
    update_window_dims=(1, 2), inserted_window_dims=(), scatter_dims_to_operand_dims=(0, 1)
)


def _clipped(origin, size, shape):
    """(nb, 2) start indices (row, col) clipped so the window fits, and the shift (dr, dc) of
    the requested window relative to the clipped one."""
    ny, nx = shape
    oc = jnp.stack(
        [jnp.clip(origin[:, 1], 0, ny - size), jnp.clip(origin[:, 0], 0, nx - size)], axis=-1
    )
    return oc, jnp.stack([origin[:, 1], origin[:, 0]], axis=-1) - oc


def inside(origin, size, shape):
    """(nb, size, size) True where window node origin + (row, col) lies inside the grid."""
    ny, nx = shape
    r = origin[:, 1, None] + jnp.arange(size)
    c = origin[:, 0, None] + jnp.arange(size)
    return ((r >= 0) & (r < ny))[:, :, None] & ((c >= 0) & (c < nx))[:, None, :]


def _node_index(origin, size, shape):
    """Per-node (row, col) indices (nb, size, size) of the windows, clipped to the grid."""
    ny, nx = shape
    r = jnp.clip(origin[:, 1, None] + jnp.arange(size), 0, ny - 1)
    c = jnp.clip(origin[:, 0, None] + jnp.arange(size), 0, nx - 1)
    n = origin.shape[0]
    return (
        jnp.broadcast_to(r[:, :, None], (n, size, size)),
        jnp.broadcast_to(c[:, None, :], (n, size, size)),
    )


TRANSFERS = ("auto", "slice", "index")


def use_index(transfer: str) -> bool:
    """Whether the window transfer ``transfer`` ("auto" | "slice" | "index") moves windows by
    per-node indices; "auto" does on any backend but CPU (resolved when the step is traced)."""
    if transfer not in TRANSFERS:
        raise ValueError(f"window transfer {transfer!r}: expected one of {', '.join(TRANSFERS)}")
    if transfer == "auto":
        return jax.default_backend() != "cpu"
    return transfer == "index"


def gather(grid, origin, size: int, in_grid: bool = False, index: bool = False):
    """(nb, size, size) windows of ``grid`` (ny, nx); window b covers rows
    origin[b, 1] + [0, size) and columns origin[b, 0] + [0, size), clipped to the edge."""
    if index or size > min(grid.shape):
        r, c = _node_index(origin, size, grid.shape)
        return grid[r, c]
    start, shift = _clipped(origin, size, grid.shape)
    win = lax.gather(
        grid, start, _GATHER, slice_sizes=(size, size), mode=lax.GatherScatterMode.CLIP
    )
    if in_grid:
        return win

    def one(w, s):
        p = jnp.pad(w, size, mode="edge")
        return lax.dynamic_slice(p, (size + s[0], size + s[1]), (size, size))

    return jax.vmap(one)(win, shift)


def add(grid, origin, updates, in_grid: bool = False, index: bool = False):
    """``grid`` with ``updates`` (nb, size, size) added at the windows (overlaps add up);
    updates at nodes outside the grid are dropped."""
    size = updates.shape[-1]
    if index or size > min(grid.shape):
        ok = inside(origin, size, grid.shape)
        rr, cc = _node_index(origin, size, grid.shape)
        return grid.at[rr, cc].add(jnp.where(ok, updates, 0).astype(grid.dtype))
    start, shift = _clipped(origin, size, grid.shape)
    if not in_grid:

        def one(u, s):
            p = jnp.pad(u, size)
            return lax.dynamic_slice(p, (size - s[0], size - s[1]), (size, size))

        updates = jax.vmap(one)(updates, shift)
    return lax.scatter_add(
        grid, start, updates.astype(grid.dtype), _SCATTER, mode=lax.GatherScatterMode.CLIP
    )


def set_zero(grid, origin, size: int, index: bool = False):
    """``grid`` with the (in-grid) windows set to 0."""
    if index or size > min(grid.shape):
        rr, cc = _node_index(origin, size, grid.shape)
        return grid.at[rr, cc].set(jnp.zeros((), grid.dtype))
    start, _ = _clipped(origin, size, grid.shape)
    z = jnp.zeros((origin.shape[0], size, size), grid.dtype)
    return lax.scatter(grid, start, z, _SCATTER, mode=lax.GatherScatterMode.CLIP)

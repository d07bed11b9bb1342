"""Window gather/scatter (cobrax.soil.windows) vs the obvious per-node index form: windows
inside the grid, hanging over every edge, overlapping (overlaps add up), under jit and vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax.soil import windows

NY, NX, S = 11, 13, 5
ORIGINS = np.array([[0, 0], [8, 6], [3, 2], [4, 3], [-2, 1], [10, -3], [-4, -4], [11, 9]])


def _reference_gather(grid, origin, size):
    out = np.zeros((len(origin), size, size), grid.dtype)
    for b, (ox, oy) in enumerate(origin):
        for i in range(size):
            for k in range(size):
                out[b, i, k] = grid[np.clip(oy + i, 0, NY - 1), np.clip(ox + k, 0, NX - 1)]
    return out


def _reference_add(grid, origin, upd):
    out = grid.copy()
    for b, (ox, oy) in enumerate(origin):
        for i in range(upd.shape[1]):
            for k in range(upd.shape[2]):
                r, c = oy + i, ox + k
                if 0 <= r < NY and 0 <= c < NX:
                    out[r, c] += upd[b, i, k]
    return out


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    g = rng.normal(size=(NY, NX)).astype(np.float32)
    return g, rng.normal(size=(len(ORIGINS), S, S)).astype(np.float32)


def test_gather_matches_clipped_index_form(data):
    grid, _ = data
    got = jax.jit(windows.gather, static_argnums=2)(jnp.asarray(grid), jnp.asarray(ORIGINS), S)
    np.testing.assert_array_equal(np.asarray(got), _reference_gather(grid, ORIGINS, S))


def test_in_grid_fast_path_equals_general_path(data):
    grid, upd = data
    inside = ORIGINS[:4]
    g, o = jnp.asarray(grid), jnp.asarray(inside)
    np.testing.assert_array_equal(
        np.asarray(windows.gather(g, o, S, in_grid=True)), np.asarray(windows.gather(g, o, S))
    )
    u = jnp.asarray(upd[:4])
    np.testing.assert_allclose(
        np.asarray(windows.add(g, o, u, in_grid=True)), np.asarray(windows.add(g, o, u)), 1e-6
    )


def test_add_overlapping_and_over_the_edge(data):
    grid, upd = data
    got = jax.jit(windows.add)(jnp.asarray(grid), jnp.asarray(ORIGINS), jnp.asarray(upd))
    np.testing.assert_allclose(np.asarray(got), _reference_add(grid, ORIGINS, upd), atol=1e-6)


def test_window_larger_than_grid_falls_back_to_node_form(data):
    grid, _ = data
    big = NY + 3
    rng = np.random.default_rng(1)
    upd = rng.normal(size=(len(ORIGINS), big, big)).astype(np.float32)
    g, o = jnp.asarray(grid), jnp.asarray(ORIGINS)
    np.testing.assert_array_equal(
        np.asarray(windows.gather(g, o, big)), _reference_gather(grid, ORIGINS, big)
    )
    np.testing.assert_allclose(
        np.asarray(windows.add(g, o, jnp.asarray(upd))),
        _reference_add(grid, ORIGINS, upd),
        atol=1e-5,
    )


def test_set_zero_and_vmap_equals_loop(data):
    grid, upd = data
    o = jnp.asarray(ORIGINS[:4])
    z = np.asarray(windows.set_zero(jnp.asarray(grid), o, S))
    ref = grid.copy()
    for ox, oy in ORIGINS[:4]:
        ref[oy : oy + S, ox : ox + S] = 0.0
    np.testing.assert_array_equal(z, ref)
    grids = jnp.stack([jnp.asarray(grid), 2 * jnp.asarray(grid)])
    origins = jnp.stack([jnp.asarray(ORIGINS), jnp.asarray(ORIGINS[::-1])])
    batched = jax.vmap(windows.add)(grids, origins, jnp.stack([upd, -upd]))
    for i in range(2):
        np.testing.assert_allclose(
            np.asarray(batched[i]),
            np.asarray(windows.add(grids[i], origins[i], jnp.asarray([upd, -upd][i]))),
            atol=1e-6,
        )

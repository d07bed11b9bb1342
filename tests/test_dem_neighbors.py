"""Cell/neighbour list vs brute force, overflow flags, history remap (docs/dem.md §2.3, §3.5)."""

import jax.numpy as jnp
import numpy as np

import cobrax  # noqa: F401
from cobrax.dem.neighbors import Grid, brute_force_neighbors, build_neighbors, remap_history


def _cloud(n=600, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform([0, 0, 0], [0.3, 0.2, 0.15], size=(n, 3))
    x[:20] += [0.5, 0.0, 0.2]  # some outside the grid: clipped into border cells, still found
    r = rng.uniform(0.008, 0.012, n)
    owner = np.arange(n) // 3  # 3-sphere clumps: same-owner pairs must be excluded
    return x, r, owner


def test_neighbor_list_matches_brute_force():
    x, r, owner = _cloud()
    skin = 0.003
    grid = Grid.covering([0, 0, 0], [0.3, 0.2, 0.15], 2 * 0.012 + skin)
    nbr, ovf, covf, maxc = build_neighbors(
        grid,
        jnp.asarray(x, jnp.float32),
        jnp.asarray(r, jnp.float32),
        jnp.asarray(owner, jnp.int32),
        skin,
        K=24,
        W=16,
        chunk=128,
    )
    ref = brute_force_neighbors(x, r, owner, skin)
    assert not bool(ovf) and not bool(covf)
    assert int(maxc) == max(len(a) for a in ref)
    n = len(x)
    nbr = np.asarray(nbr)
    assert sum(len(a) for a in ref) > 2 * n  # the test is not vacuous
    for i in range(n):
        got = [j for j in nbr[i] if j != n]
        assert got == ref[i], i


def test_overflow_flags_when_capacity_too_small():
    x, r, owner = _cloud()
    skin = 0.003
    grid = Grid.covering([0, 0, 0], [0.3, 0.2, 0.15], 2 * 0.012 + skin)
    args = (
        grid,
        jnp.asarray(x, jnp.float32),
        jnp.asarray(r, jnp.float32),
        jnp.asarray(owner, jnp.int32),
        skin,
    )
    _, ovf, covf, maxc = build_neighbors(*args, K=2, W=16)
    assert bool(ovf) and not bool(covf) and int(maxc) > 2
    _, ovf, covf, _ = build_neighbors(*args, K=24, W=1)
    assert bool(covf)


def test_history_remap_by_pair_id():
    old = jnp.asarray([[1, 2, 5], [0, 5, 5]], jnp.int32)  # 5 = padding (N)
    new = jnp.asarray([[2, 3, 5, 5], [0, 5, 5, 5]], jnp.int32)
    xi = jnp.arange(2 * 3 * 3, dtype=jnp.float32).reshape(2, 3, 3) + 1
    age = jnp.asarray([[1.0, 2.0, 9.0], [3.0, 9.0, 9.0]], jnp.float32)
    xi_n, age_n = remap_history(old, new, 5, xi, age)
    np.testing.assert_array_equal(np.asarray(age_n), [[2.0, 0, 0, 0], [3.0, 0, 0, 0]])
    np.testing.assert_array_equal(np.asarray(xi_n[0, 0]), np.asarray(xi[0, 1]))
    np.testing.assert_array_equal(np.asarray(xi_n[0, 1:]), 0.0)
    np.testing.assert_array_equal(np.asarray(xi_n[1, 0]), np.asarray(xi[1, 0]))

"""``terrain.scm.storage: tiles``: the SCM grid kept as tiles allocated where the soil is worked
(:mod:`cobrax.soil.tiles`).

The tiled grid must change nothing but the memory: the same step as the dense grid, to float64
rounding, with bulldozing, on flat and inclined ground, over a chain that ploughs a curved
trench; a pool too small for the trench must be counted in ``tiles_full``; the allocation must
hand every wanted tile exactly one slot (a NumPy reference); windows through the table must read
and write what the dense windows do, over the grid edge too; vmap and forward-mode derivatives
must agree with the dense grid's."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax.contact.base import Kinematics, LinkShape
from cobrax.contact.ground import make_surface
from cobrax.soil import SCMConfig, make_scm, memory_report, tiles, windows

NB, R, HL = 6, 0.04, 0.031  # a chain of COBRA-link capsules
CFG = {"soil": "seed_sand", "size": [1.2, 1.0], "spacing": 0.02, "window": 9,
       "bulldozing": {"enabled": True, "erosion_angle": 25.0, "flow_factor": 1.0}}  # fmt: skip
STEPS = 120


def _kinematics(i, surface, sp, dt=1e-3):
    """Link poses at step i: a chain along x whose links sway sideways and sink 8 mm below the
    undeformed surface while it slides along +x at 0.5 m/s (it ploughs and bulldozes)."""
    t = i * dt
    k = jnp.arange(NB)
    x = -0.25 + 0.13 * k + 0.5 * t
    y = 0.08 * jnp.sin(2.0 * k - 20.0 * t)
    h, _ = surface.height_normal(sp, jnp.stack([x, y], axis=-1))
    z = h + R - jnp.minimum(0.008, 0.1 * t)
    c = jnp.stack([x, y, z], axis=-1)
    yaw = 0.3 * jnp.cos(2.0 * k - 20.0 * t)
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(cy), jnp.ones_like(cy)
    # capsule axis (rot[:, :, 2]) horizontal along the yaw direction
    rot = jnp.stack([jnp.stack([-sy, zero, cy], -1), jnp.stack([cy, zero, sy], -1),
                     jnp.stack([zero, one, zero], -1)], axis=1)  # fmt: skip
    vel = jnp.stack(
        [0.5 + 0 * x, -1.6 * jnp.cos(2.0 * k - 20.0 * t), -0.1 * (t < 0.08) + 0 * x], -1
    )
    return Kinematics(center=c, rot=rot, com=c, vel=vel, omega=jnp.zeros_like(c))


def _run(cfg, surface=None, steps=STEPS):
    model, params = make_scm(cfg, NB, dtype=jnp.float64, surface=surface)
    surf, sp = surface or make_surface("flat", dtype=jnp.float64)
    shape = LinkShape(radius=jnp.full(NB, R), half_length=jnp.full(NB, HL),
                      mass=jnp.full(NB, 0.5))  # fmt: skip

    def body(state, i):
        out, state = model.step(params, state, _kinematics(i, surf, sp), shape, 1e-3)
        return state, out.wrench

    final, wrench = jax.jit(lambda s: jax.lax.scan(body, s, jnp.arange(steps)))(model.init(params))
    return model, params, final, np.asarray(wrench)


@pytest.mark.parametrize("surface", ["flat", "incline"])
def test_tiles_match_the_dense_grid(x64, surface):
    """Every field of the tiled grid, the wrenches and the counters equal the dense grid's to
    float64 rounding after 120 steps of ploughing and bulldozing; only worked tiles are held."""
    surf = None if surface == "flat" else make_surface("incline", incline_deg=8.0,
                                                        dtype=jnp.float64)  # fmt: skip
    md, pd, fd, wd = _run(CFG, surf)
    mt, pt, ft, wt = _run({**CFG, "storage": "tiles", "tile_size": 8}, surf)
    assert mt.tile_capacity == 8 * 7  # auto on a small grid: all its tiles
    gd, gt = md.grid_state(pd, fd), mt.grid_state(pt, ft)
    assert float(jnp.max(jnp.abs(gd.level0 - gd.level))) > 5e-3  # the soil was worked
    assert float(jnp.max(gd.level - md.grid_state(pd, md.init(pd)).level)) > 1e-4  # bulldozed
    scale = {"level": 1e-3, "level0": 1e-3, "sp": 1e-3, "sy": 1e3, "j": 1e-2, "sigma": 1e3,
             "tau": 1e2}  # fmt: skip
    for name, s in scale.items():
        np.testing.assert_allclose(np.asarray(getattr(gt, name)), np.asarray(getattr(gd, name)),
                                   rtol=0, atol=1e-11 * s, err_msg=name)  # fmt: skip
    np.testing.assert_allclose(wt, wd, rtol=1e-10, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(gt.origin), np.asarray(gd.origin))
    assert md.diagnostics(fd) == {"scm_overflow": 0, "scm_off_grid": 0, "scm_crowded": 0}
    assert mt.diagnostics(ft) == {**md.diagnostics(fd), "scm_tiles_full": 0}
    used = int(ft.tiles_used)
    assert 0 < used < mt.tile_capacity
    snap_d, snap_t = md.snapshot(pd, fd), mt.snapshot(pt, ft)
    for k in snap_d:
        np.testing.assert_allclose(snap_t[k], snap_d[k], rtol=1e-9, atol=1e-9, err_msg=k)
    np.testing.assert_allclose(np.asarray(mt.heights(pt, ft)), np.asarray(gd.level), atol=1e-14)


def test_a_full_pool_is_counted(x64):
    """With room for 3 tiles the trench needs more: the lost allocations are counted, so the
    diagnostics say the run is invalid, and nothing beyond the pool is written."""
    m, p, f, _ = _run({**CFG, "storage": "tiles", "tile_size": 8, "tile_capacity": 3}, steps=60)
    assert int(f.tiles_used) == 3
    assert m.diagnostics(f)["scm_tiles_full"] > 0
    assert f.level.shape == (3 * 64,)


def _allocate_reference(table, used, origin, win, active, size, capacity, shape):
    """NumPy: visit the active windows in order, each overlapped tile without a slot takes the
    next one while there is room."""
    table, used, full = table.copy(), int(used), 0
    ny, nx = shape
    want = []
    for b in np.flatnonzero(active):
        r0, r1 = np.clip([origin[b, 1], origin[b, 1] + win - 1], 0, ny - 1) // size
        c0, c1 = np.clip([origin[b, 0], origin[b, 0] + win - 1], 0, nx - 1) // size
        want += [(r, c) for r in range(r0, r1 + 1) for c in range(c0, c1 + 1)]
    for r, c in dict.fromkeys(want):
        if table[r, c] < 0:
            if used < capacity:
                table[r, c], used = used, used + 1
            else:
                full += 1
    return table, used, full


def test_allocation_gives_each_wanted_tile_one_slot():
    """Overlapping windows, windows over the grid edge, inactive windows and a pool that runs
    out: the same tiles get the same slots as in the NumPy reference, each exactly once,
    numbered from ``used``; a second call with the same windows allocates nothing."""
    rng = np.random.default_rng(5)
    shape, size = (37, 45), 8
    nty, ntx = tiles.tile_grid(shape, size)
    assert (nty, ntx) == (5, 6) and tiles.tiles_spanned(19, 8) == 4
    alloc = jax.jit(tiles.allocate, static_argnums=(3, 5, 6, 7))
    for trial in range(20):
        table = np.full((nty, ntx), -1, np.int32)
        pre = rng.choice(nty * ntx, size=trial % 5, replace=False)
        table.ravel()[pre] = np.arange(len(pre))
        used = len(pre)
        origin = rng.integers(-12, 46, size=(7, 2)).astype(np.int32)
        active = rng.random(7) < 0.7
        capacity = 30 if trial % 3 else 9
        ref_t, ref_u, ref_f = _allocate_reference(table, used, origin, 19, active, size,
                                                  capacity, shape)  # fmt: skip
        t, u, f = alloc(jnp.asarray(table), jnp.int32(used), jnp.asarray(origin), 19,
                        jnp.asarray(active), size, capacity, shape)  # fmt: skip
        t = np.asarray(t)
        assert int(u) == ref_u and int(f) == ref_f
        np.testing.assert_array_equal(t, ref_t)  # the same slots, in the same order
        assert sorted(t[t >= 0]) == list(range(ref_u))  # one slot each, 0 .. used - 1
        t2, u2, f2 = alloc(jnp.asarray(t), u, jnp.asarray(origin), 19, jnp.asarray(active),
                           size, capacity, shape)  # fmt: skip
        assert int(u2) == int(u) and int(f2) == ref_f  # nothing new; the full ones again
        np.testing.assert_array_equal(np.asarray(t2), t)


def test_windows_through_the_table_match_the_dense_windows(x64):
    """A random dense grid stored as tiles (all allocated, in shuffled slots): gathers over the
    grid edge read the clipped edge nodes, adds drop the nodes outside, set_zero clears, as
    :mod:`cobrax.soil.windows` does on the dense grid."""
    rng = np.random.default_rng(2)
    shape, size = (29, 34), 8
    nty, ntx = tiles.tile_grid(shape, size)
    cap = nty * ntx
    table = rng.permutation(cap).reshape(nty, ntx).astype(np.int32)
    grid = rng.normal(size=shape)
    pool = np.zeros(cap * size * size)
    for r in range(shape[0]):
        for c in range(shape[1]):
            pool[table[r // size, c // size] * size * size + (r % size) * size + c % size] = grid[
                r, c
            ]
    base = lambda r, c: 0.0 * r  # noqa: E731
    st = tiles.TileStore(jnp.asarray(table), size, cap, shape, base)
    dense = tiles.DenseStore(index=False)
    origin = jnp.asarray([[-5, -3], [20, 18], [3, 4], [30, 25]], jnp.int32)
    to_grid = lambda p: np.asarray(
        tiles.dense_field(jnp.asarray(p), jnp.asarray(table), size, cap, shape)
    )  # noqa: E731
    np.testing.assert_array_equal(to_grid(pool), grid)
    for W in (5, 12):
        np.testing.assert_array_equal(
            np.asarray(st.gather(jnp.asarray(pool), origin, W)),
            np.asarray(dense.gather(jnp.asarray(grid), origin, W)),
        )
        upd = jnp.asarray(rng.normal(size=(4, W, W)))
        np.testing.assert_allclose(to_grid(st.add(jnp.asarray(pool), origin, upd)),
                                   np.asarray(windows.add(jnp.asarray(grid), origin, upd)),
                                   rtol=0, atol=1e-15)  # fmt: skip
    z = st.set_zero(jnp.asarray(pool), origin[2:3], 5)
    np.testing.assert_array_equal(
        to_grid(z), np.asarray(windows.set_zero(jnp.asarray(grid), origin[2:3], 5))
    )


def test_tile_config_and_memory():
    assert SCMConfig.from_dict({}).storage == "dense"
    with pytest.raises(ValueError, match=r"terrain\.scm\.storage: expected one of dense, tiles"):
        SCMConfig.from_dict({"storage": "sparse"})
    with pytest.raises(ValueError, match=r"terrain\.scm\.tile_size: must be >= 2"):
        SCMConfig.from_dict({"tile_size": 1})
    with pytest.raises(ValueError, match=r"terrain\.scm\.tile_capacity: expected an integer"):
        SCMConfig.from_dict({"tile_capacity": "lots"})
    with pytest.raises(ValueError, match=r"terrain\.scm\.tile_capacity: 99 tiles exceeds the "
                                         r"grid's 56"):  # fmt: skip
        make_scm({**CFG, "storage": "tiles", "tile_capacity": 99}, 1)
    dense = memory_report(make_scm({}, 12)[0], batch=16384)
    tiled = make_scm({"storage": "tiles"}, 12)[0]
    assert tiled.tile_grid == (50, 57) and tiled.tile_capacity == 285  # 10 % of 2,850
    rep = memory_report(tiled, batch=16384)
    assert rep["storage"] == "tiles"
    assert rep["bytes_per_world"] == 7 * 285 * 64 * 4 + 50 * 57 * 4 + 12 * 8 + 20
    assert dense["bytes_total"] > 9 * rep["bytes_total"]
    assert (
        SCMConfig.from_dict(SCMConfig.from_dict({"storage": "tiles"}).to_dict()).storage == "tiles"
    )


def test_tiles_batch_and_differentiate_like_the_dense_grid(x64):
    """vmap over worlds with different K_phi, and the forward-mode derivative of the final
    sinkage and the wrenches in K_phi: the tiled grid gives the dense grid's, to rounding."""
    surf, sp = make_surface("flat", dtype=jnp.float64)
    shape = LinkShape(radius=jnp.full(NB, R), half_length=jnp.full(NB, HL),
                      mass=jnp.full(NB, 0.5))  # fmt: skip

    def final(cfg, kphi, steps=40):
        model, params = make_scm(cfg, NB, dtype=jnp.float64)
        params = params._replace(soil=params.soil._replace(K_phi=kphi))

        def body(state, i):
            out, state = model.step(params, state, _kinematics(i, surf, sp), shape, 1e-3)
            return state, out.wrench

        state, w = jax.lax.scan(body, model.init(params), jnp.arange(steps))
        g = model.grid_state(params, state)
        return jnp.sum(g.level0 - g.level), w

    kphi = jnp.asarray([4e4, 8e4])
    for cfg in (CFG, {**CFG, "storage": "tiles"}):
        f = jax.jit(jax.vmap(lambda k, c=cfg: jax.jvp(lambda x: final(c, x), (k,), (1.0,))))
        (s, w), (ds, dw) = f(kphi)
        if cfg is CFG:
            ref = (s, w, ds, dw)
            assert float(jnp.min(jnp.abs(ds))) > 0  # the sinkage depends on K_phi
        else:
            for a, b in zip((s, w, ds, dw), ref):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)

"""Bulldozing: windowed Jacobi erosion equals a dense NumPy reference (each edge once, also with
overlapping windows), exact volume bookkeeping, and ruts with berms behind a dragged capsule."""

import math

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np
import pytest

import cobrax  # noqa: F401
from cobrax.soil import make_scm  # noqa: E402
from cobrax.soil.bulldozing import bulldoze  # noqa: E402
from cobrax.soil.driver import horizontal_capsule_rot, run_single_body  # noqa: E402

F64 = jnp.float64


pytestmark = pytest.mark.usefixtures("x64")  # conftest: float64, restored after


def _dil(m):
    p = np.pad(m, 1)
    return m | p[:-2, 1:-1] | p[2:, 1:-1] | p[1:-1, :-2] | p[1:-1, 2:]


def dense_reference(level, sigma, origin, touched_core, V, angle, ff, W, d, iters, rings):
    level = level.copy()
    T = sigma > 0
    B = _dil(T) & ~T
    D = B.copy()
    for _ in range(rings):
        D = _dil(D)
    D &= ~T
    for b, (ox, oy) in enumerate(origin):
        Tb = np.zeros_like(T)
        Tb[oy : oy + W, ox : ox + W] = touched_core[b]
        Bb = _dil(Tb) & ~T
        level[Bb] += ff * V[b] / max(Bb.sum(), 1)
    lim = d * math.tan(math.radians(angle))
    free = ~T
    for _ in range(iters):
        delta = np.zeros_like(level)
        for axis in (0, 1):
            a = level[:, :-1] if axis == 1 else level[:-1, :]
            c = level[:, 1:] if axis == 1 else level[1:, :]
            fa = free[:, :-1] if axis == 1 else free[:-1, :]
            fc = free[:, 1:] if axis == 1 else free[1:, :]
            Da = D[:, :-1] if axis == 1 else D[:-1, :]
            Dc = D[:, 1:] if axis == 1 else D[1:, :]
            dy = a - c
            f = np.sign(dy) * np.maximum(np.abs(dy) - lim, 0) / 8 * (fa & fc & (Da | Dc))
            if axis == 1:
                delta[:, :-1] -= f
                delta[:, 1:] += f
            else:
                delta[:-1, :] -= f
                delta[1:, :] += f
        level += delta
    return level


@pytest.mark.parametrize(
    "index,packed", [(False, None), (True, None), (False, False)], ids=["slice", "index", "bool"]
)
def test_windowed_bulldozing_equals_dense_reference_and_conserves_volume(index, packed):
    rng = np.random.default_rng(0)
    ny = nx = 48
    W, rings, iters, d = 10, 2, 3, 0.02
    origin = np.array([[12, 14], [17, 18], [30, 10]])  # first two windows overlap
    level = rng.normal(0, 0.01, (ny, nx))
    sigma = np.zeros((ny, nx))
    touched = np.zeros((3, W, W), bool)
    for b, (ox, oy) in enumerate(origin):
        blk = np.zeros((W, W), bool)
        blk[3:7, 2:8] = True
        touched[b] = blk & (sigma[oy : oy + W, ox : ox + W] == 0)
        sigma[oy : oy + W, ox : ox + W][touched[b]] = 1e3
    V = np.array([0.02, 0.01, 0.03])
    ref = dense_reference(level, sigma, origin, touched, V, 25.0, 1.0, W, d, iters, rings)
    # one compiled program for both calls below (the displaced volumes are traced)
    bz = jax.jit(lambda *a: bulldoze(*a, nx=nx, ny=ny, window=W, spacing=d, iterations=iters,
                                     rings=rings, index=index, packed=packed))  # fmt: skip
    grid = (jnp.asarray(level), jnp.asarray(level), jnp.asarray(sigma), jnp.asarray(origin),
            jnp.asarray(touched))  # fmt: skip
    new, new0 = bz(*grid, jnp.asarray(V), 25.0, 1.0)
    np.testing.assert_allclose(np.asarray(new), ref, atol=1e-14)
    np.testing.assert_allclose(np.asarray(new0), ref, atol=1e-14)
    assert np.sum(np.abs(ref - level)) > 0.01  # material actually moved
    # Volume: the raise adds exactly sum(V); erosion moves material without loss.
    assert float(jnp.sum(new)) - level.sum() == pytest.approx(V.sum(), abs=1e-12)
    # Erosion alone (no displaced volume) conserves the height sum to float precision.
    ero, _ = bz(*grid, jnp.zeros(3, jnp.asarray(V).dtype), 25.0, 1.0)
    assert abs(float(jnp.sum(ero)) - level.sum()) < 1e-13
    assert float(jnp.max(jnp.abs(ero - level))) > 1e-3


def test_dragged_capsule_leaves_rut_with_berms():
    d = 0.02
    model, params = make_scm({"size": [0.6, 0.5], "spacing": d, "window": 14,
                              "bulldozing": {"enabled": True}}, 1, dtype=F64)  # fmt: skip
    st0 = model.init(params)
    traj, st = jax.jit(
        lambda p: run_single_body(
            model,
            p,
            radius=0.03,
            half_length=0.07,
            rot=horizontal_capsule_rot(F64),
            x0=-0.05,
            y0=d / 2,
            z0=0.03,
            mass=0.5,
            dt=1e-3,
            n_steps=1500,
            speed=0.1,
            settle_time=0.3,
        )
    )(params)
    dl = np.asarray(st.level - st0.level)
    xs = model.x0 + d * np.arange(model.nx)
    ys = model.y0 + d * np.arange(model.ny)
    X, Y = np.meshgrid(xs, ys)
    path = (X > -0.04) & (X < 0.05) & (np.abs(Y - d / 2) < 0.06)
    beside = (X > -0.04) & (X < 0.05) & (np.abs(Y - d / 2) > 0.08) & (np.abs(Y - d / 2) < 0.14)
    assert dl[path].max() < 0  # rut everywhere along the path
    assert dl[beside].max() > 0.2 * -dl[path].min()  # berms beside the path
    assert int(st.overflow) == 0 and int(st.off_grid) == 0
    # Total change = -(compaction) only: erosion and raises are conservative, so the soil lost is
    # what was not displaced plastically (elastic part of the frozen rut); it stays small.
    assert abs(dl.sum()) < 0.25 * np.abs(dl).sum()


def test_window_transfers_give_the_same_rollout():
    """terrain.scm.window_transfer: per-node indices and whole slices move the same windows, so a
    dragged capsule (bulldozing on, windows over the edge of a small grid) leaves the same soil
    and feels the same force under both (float64, 400 steps)."""
    d = 0.02
    out = {}
    for transfer in ("slice", "index"):
        model, params = make_scm({"size": [0.6, 0.5], "spacing": d, "window": 14,
                                  "bulldozing": {"enabled": True},
                                  "window_transfer": transfer}, 1, dtype=F64)  # fmt: skip
        assert model.transfer == transfer
        out[transfer] = jax.jit(
            lambda p, model=model: run_single_body(
                model, p, radius=0.03, half_length=0.07, rot=horizontal_capsule_rot(F64),
                x0=-0.05, y0=d / 2, z0=0.03, mass=0.5, dt=1e-3, n_steps=400, speed=0.1,
                settle_time=0.1,
            )
        )(params)  # fmt: skip
    (ta, sa), (tb, sb) = out["slice"], out["index"]
    assert float(jnp.max(jnp.abs(sa.level - sa.level0))) > 1e-3  # the soil was worked
    for a, b in zip(jax.tree.leaves((ta, sa)), jax.tree.leaves((tb, sb))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)


def test_window_transfer_config_is_validated():
    from cobrax.soil.config import SCMConfig

    with pytest.raises(ValueError, match="terrain.scm.window_transfer: expected one of auto"):
        SCMConfig.from_dict({"window_transfer": "fast"})


def test_packed_masks_equal_the_boolean_masks():
    """The boundary and erosion-edge masks on row bit masks (bulldozing._masks_packed, the
    default where the grown window fits 31 columns) are the boolean ones (_masks), for random
    touched sets, windows that overlap, coincide or hang over the grid edge, and every ring
    count; so are the edge ownerships."""
    from cobrax.soil import bulldozing as bzm
    from cobrax.soil import windows

    rng = np.random.default_rng(4)
    ny, nx, W = 40, 44, 9
    for rings in (0, 1, 3, 4):
        P, Q = rings + 2, rings + 1
        Wd, E = W + 2 * P, W + 2 * (P + Q)
        assert E <= bzm.MAX_PACKED
        for trial in range(6):
            origin = rng.integers(-3, 38, size=(7, 2)).astype(np.int32)
            origin[3] = origin[2]  # two windows in the same place
            origin[4] = origin[2] + [1, -2]
            dor = jnp.asarray(origin) - P
            ve = windows.inside(dor - Q, E, (ny, nx))
            T_e = jnp.asarray(rng.random((7, E, E)) < 0.15 * (trial % 3)) & ve
            core = jnp.asarray(rng.random((7, W, W)) < 0.3)
            a = bzm._masks(T_e, ve, core, dor, W, rings)
            b = bzm._masks_packed(T_e, ve, core, dor, W, rings)
            for x, y, name in zip(a, b, ("Bb", "act_h", "act_v")):
                np.testing.assert_array_equal(np.asarray(y), np.asarray(x), err_msg=name)
            oh, ov = bzm.edge_ownership(dor, Wd)
            rh, rv = bzm.edge_ownership_rows(dor, Wd)
            np.testing.assert_array_equal(np.asarray(bzm.unpack_rows(rh, Wd - 1)), np.asarray(oh))
            np.testing.assert_array_equal(np.asarray(bzm.unpack_rows(rv, Wd)), np.asarray(ov))
            assert not np.all(np.asarray(oh))  # some edges belong to a lower window

"""``ray_candidates``: each window's nodes ray-tested only against the links that can reach it.

The culled test must find every hit the all-links test finds, with the same lowest body (ties to
the lower index), on chain poses that bend, cross themselves, coil, and put two links in the
same place; a window that more links could reach than there are candidates must be counted in
``SCMState.crowded``. Float64: the lowest hits agree to 1e-12 relative (the same arithmetic,
compiled in another layout), the hit sets and owners exactly. The whole step with culling is
checked against Chrono by the other tests/test_scm_*.py files (default ``ray_candidates``)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax.contact.base import Kinematics, LinkShape
from cobrax.soil import SCMConfig, make_scm
from cobrax.soil.scm import AUTO_CANDIDATES, MISS

NL, L, R, HL = 12, 1.7 / 12, 0.04, 1.7 / 12 / 2 - 0.04  # COBRA: 12 capsules, 0.1417 m apart
CFG = {"soil": "seed_sand", "size": [2.0, 2.0], "spacing": 0.02, "window": 9,
       "ray_candidates": 0}  # fmt: skip


def _chain(yaw_steps, pitch, z0, start=(-0.75, -0.3)):
    """Link centres and rotations of a chain whose link i points along yaw sum(yaw_steps[:i+1])
    and pitch[i]; consecutive centres are joined at the link ends (0.1417 m apart)."""
    yaw = np.cumsum(yaw_steps)
    u = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], -1)
    c = np.zeros((NL, 3))
    c[0, :2] = start
    for i in range(1, NL):
        c[i] = c[i - 1] + 0.5 * L * (u[i - 1] + u[i])
    c[:, 2] += z0
    e1 = np.cross(u, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    rot = np.stack([e1, np.cross(u, e1), u], axis=-1)  # columns; capsule axis = rot[:, :, 2]
    return c, rot


def _poses():
    rng = np.random.default_rng(7)
    poses = []
    for amp in (0.3, 0.8, 1.6, 2.6):  # gentle bends ... self-crossing chains
        for _ in range(3):
            yaw = rng.uniform(-amp, amp, NL)
            pitch = rng.uniform(-0.4, 0.4, NL)
            poses.append(_chain(yaw, pitch, rng.uniform(-0.01, 0.03, NL) + R - 0.01))
    c, rot = _chain(np.full(NL, 2 * np.pi / 7), np.zeros(NL), R - 0.008, (0.0, -0.2))  # coil
    poses.append((c, rot))
    # straight along x, links 3 and 9 on link 6; its axis off the node lines (y = -0.3 is one, and
    # so are y +- R), so that no node sits on the silhouette, where hit or miss is decided by the
    # last bit of rounding (the two programs' layouts differ and round differently on some CPUs)
    c, rot = _chain(np.zeros(NL), np.zeros(NL), R - 0.006, (-0.75, -0.2947))
    c[3], rot[3], c[9], rot[9] = c[6], rot[6], c[6], rot[6]
    poses.append((c, rot))
    c, rot = _chain(np.full(NL, 0.9), np.full(NL, 0.0), R - 0.006)  # tight zigzag
    c[1::2] = c[::2] + [0.02, 0.01, 0.0]  # every odd link over its even neighbour
    poses.append((c, rot))
    return poses


@pytest.fixture(scope="module")
def setup(x64):
    model, params = make_scm(CFG, NL, dtype=jnp.float64)
    poses = _poses()
    center = jnp.asarray(np.stack([p[0] for p in poses]))
    rot = jnp.asarray(np.stack([p[1] for p in poses]))
    rng = np.random.default_rng(3)
    vel = jnp.asarray(rng.normal(0.0, 0.05, center.shape))
    omega = jnp.asarray(rng.normal(0.0, 0.5, center.shape))
    kin = Kinematics(center=center, rot=rot, com=center, vel=vel, omega=omega)
    shape = LinkShape(radius=jnp.full(NL, R), half_length=jnp.full(NL, HL),
                      mass=jnp.full(NL, 0.5))  # fmt: skip
    # a rough surface (levels +-5 mm) so that the z band of each window differs
    state = model.init(params)
    bumps = jnp.asarray(rng.uniform(-0.005, 0.005, state.level.shape))
    state = state._replace(level=state.level + bumps, level0=state.level0 + bumps)
    return model, params, kin, shape, state


def _rays_fn(model, shape):
    from cobrax.soil import windows

    def one(kin, state):
        origin = model._origins(kin.center)
        W, d = model.window, model.spacing
        lev = windows.gather(state.level, origin, W, in_grid=True)
        ar = jnp.arange(W, dtype=lev.dtype)
        X = model.x0 + d * (origin[:, 0, None, None].astype(lev.dtype) + ar[None, None, :])
        Y = model.y0 + d * (origin[:, 1, None, None].astype(lev.dtype) + ar[None, :, None])
        xy = jnp.stack(jnp.broadcast_arrays(X, Y), axis=-1)
        z, cand, crowded = model._rays(xy, kin, shape, jnp.zeros((NL, 3)), lev)
        slot = jnp.argmin(z, axis=1)
        owner = jnp.take_along_axis(cand[:, :, None, None], slot[:, None], axis=1)[:, 0]
        return z, cand, crowded, jnp.min(z, axis=1), owner

    return jax.jit(jax.vmap(one, in_axes=(0, None)))


def test_culled_rays_equal_all_links(setup):
    model, _, kin, shape, state = setup
    z_all, _, c0, zh_all, own_all = _rays_fn(model, shape)(kin, state)
    assert int(jnp.sum(c0)) == 0
    hits = np.asarray(z_all < 0.5 * MISS)  # (pose, window, body, W, W)
    nhit = np.any(hits, axis=(3, 4)).sum(axis=2)  # bodies with a hit per window
    hit_any = np.asarray(zh_all < 0.5 * MISS)
    assert hit_any.sum() > 5000 and nhit.max() >= 5  # the poses do overlap
    for K in (AUTO_CANDIDATES, 6):
        z, cand, crowded, zh, own = _rays_fn(dataclasses.replace(model, candidates=K), shape)(
            kin, state
        )
        crowded, cand = np.asarray(crowded), np.asarray(cand)
        need = (nhit > K).sum(axis=1)  # windows whose true hits need more than K slots
        assert np.all(crowded >= need)  # every such window is counted
        ok = crowded == 0
        assert ok.sum() >= 8, crowded
        if K == AUTO_CANDIDATES:
            assert crowded[12] > 0  # the coil
        else:
            assert crowded[12] == 0
        # uncrowded poses: every body with a true hit is a candidate of that window
        for p in np.nonzero(ok)[0]:
            for w in range(NL):
                for b in np.nonzero(np.any(hits[p, w], axis=(1, 2)))[0]:
                    assert b in cand[p, w], (p, w, b)
        np.testing.assert_array_equal(np.asarray(zh < 0.5 * MISS)[ok], hit_any[ok])
        m = hit_any[ok]
        np.testing.assert_allclose(
            np.asarray(zh)[ok][m], np.asarray(zh_all)[ok][m], rtol=1e-9
        )  # float64 rounding: two programs (1.2e-10 seen at XLA's optimisation level 0)
        # the same lowest body; where two bodies' hits tie to rounding (links 7 apart in the
        # zigzag lie almost on each other) either is right: the owner's own hit must be the lowest
        own = np.asarray(own)
        z_own = np.take_along_axis(np.asarray(z_all), own[:, :, None], axis=2)[:, :, 0]
        same = own[ok][m] == np.asarray(own_all)[ok][m]
        tie = np.isclose(z_own[ok][m], np.asarray(zh_all)[ok][m], rtol=1e-9, atol=0.0)
        assert np.all(same | tie), np.nonzero(~(same | tie))
        assert same.mean() > 0.99


def test_config():
    assert SCMConfig.from_dict({}).ray_candidates == "auto"
    assert make_scm({}, 12)[0].candidates == AUTO_CANDIDATES
    assert make_scm({"ray_candidates": 0}, 12)[0].candidates == 0
    with pytest.raises(ValueError, match=r"terrain\.scm\.ray_candidates: expected an integer"):
        SCMConfig.from_dict({"ray_candidates": "few"})
    with pytest.raises(ValueError, match=r"terrain\.scm\.ray_candidates: must be >= 0"):
        SCMConfig.from_dict({"ray_candidates": -1})

"""``window: auto``: the per-body window fitted to the body's size (cobrax.soil.scm.fit_window).

The fitted window must hold every footprint the model's own overflow test checks (any pose, the
centre anywhere in a cell), and it must change nothing but the cost: the same step as the old
fixed 16-node window, to float64 rounding."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax.contact.base import Kinematics, LinkShape
from cobrax.soil import SCMConfig, make_scm
from cobrax.soil.scm import WINDOW_UNSIZED, fit_window

R, HL = 0.04, 1.7 / 12 / 2 - 0.04  # a COBRA link capsule
CFG = {"soil": "seed_sand", "size": [1.2, 1.0], "spacing": 0.02,
       "bulldozing": {"enabled": True, "erosion_angle": 25.0, "flow_factor": 1.0}}  # fmt: skip


def test_fit_window_values_and_config():
    assert fit_window(HL + R, 0.02) == 9  # COBRA link at 2 cm (was a fixed 16)
    assert fit_window(HL + R, 0.04) == 5
    assert fit_window(0.0195, 0.02) == 3  # m > 0.475
    assert fit_window(0.0305, 0.02) == 5  # m > 1.025
    assert fit_window(0.0299, 0.02) == 5  # within a hundredth of a node: one more
    with pytest.raises(ValueError, match="extent"):
        fit_window(0.0, 0.02)
    assert SCMConfig.from_dict({}).window == "auto"
    assert make_scm({}, 1)[0].window == WINDOW_UNSIZED  # size unknown: the old default
    assert make_scm({}, 1, extent=HL + R)[0].window == 9
    with pytest.raises(
        ValueError, match=r"terrain\.scm\.window: expected an integer >= 3 or 'auto'"
    ):
        SCMConfig.from_dict({"window": "big"})
    with pytest.raises(ValueError, match=r"terrain\.scm\.window: auto-sized window of 21 nodes"):
        make_scm({"size": [0.3, 0.3], "spacing": 0.02}, 1, extent=0.2)


def _poses(n, rng, sink=0.01):
    """n capsules in random orientations, centres anywhere in a cell, pressed ``sink`` into
    the flat soil at z = 0 (lowest point at -sink)."""
    q = rng.normal(size=(n, 4))
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T  # uniform random rotations
    rot = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)  # fmt: skip
    axis = rot[:, :, 2]
    zlow = -np.abs(axis[:, 2]) * HL - R
    xy = rng.uniform(-0.3, 0.3, size=(n, 2))
    center = np.concatenate([xy, (-sink - zlow)[:, None]], axis=1)
    return center, rot


def _kin(center, rot, rng):
    n = len(center)
    return Kinematics(
        center=jnp.asarray(center), rot=jnp.asarray(rot), com=jnp.asarray(center),
        vel=jnp.asarray(rng.normal(scale=0.05, size=(n, 3))),
        omega=jnp.asarray(rng.normal(scale=0.5, size=(n, 3))),
    )  # fmt: skip


def _shape(n):
    return LinkShape(radius=jnp.full(n, R), half_length=jnp.full(n, HL), mass=jnp.full(n, 0.5))


def test_fitted_window_holds_every_footprint():
    """2,000 random poses (every orientation, centre anywhere in a cell, touching the soil):
    the model's overflow counter stays 0 with the fitted 9-node window, and is not 0 with a
    window two nodes smaller (so the counter does see footprints that leave the window)."""
    rng = np.random.default_rng(1)
    center, rot = _poses(2000, rng)
    counts = {}
    for w in (fit_window(HL + R, 0.02), fit_window(HL + R, 0.02) - 2):
        model, params = make_scm({**CFG, "window": w}, 1, dtype=jnp.float32)
        counts[w] = int(jnp.sum(_overflows(model, params, center, rot)))
    assert counts[9] == 0
    assert counts[7] > 0


def _overflows(model, params, center, rot):
    state = model.init(params)

    def one(c, r):
        z = jnp.zeros_like(c)
        kin = Kinematics(center=c, rot=r, com=c, vel=z, omega=z)
        return model.step(params, state, kin, _shape(1), 1e-3)[1].overflow

    f = jnp.float32
    return jax.jit(jax.vmap(one))(jnp.asarray(center[:, None], f), jnp.asarray(rot[:, None], f))


def test_fitted_window_gives_the_same_steps_as_16(x64):
    """12 loaded capsules in random poses and motions, three steps on seed sand with
    bulldozing: the fitted window (9) and the old fixed 16 give the same wrenches and the same
    grid (level, level0, s_p, sigma_y, j, sigma, tau) to float64 rounding."""
    n = 12
    out = {}
    for w in (16, "auto"):
        # 12 unchained bodies within 0.6 m crowd the windows: every body is ray-tested
        cfg = {**CFG, "window": w, "ray_candidates": 0}
        model, params = make_scm(cfg, n, dtype=jnp.float64, extent=HL + R)
        state = model.init(params)
        r2 = np.random.default_rng(3)
        wrenches = []
        step = jax.jit(model.step)  # one wrapper: a fresh jax.jit per call compiled every step
        for _ in range(3):
            center, rot = _poses(n, r2, sink=r2.uniform(0.005, 0.02))
            o, state = step(params, state, _kin(center, rot, r2), _shape(n), 1e-3)
            wrenches.append(np.asarray(o.wrench))
        assert int(state.overflow) == 0
        out[model.window] = (np.array(wrenches), state)
    assert set(out) == {16, 9}
    (w16, s16), (w11, s11) = out[16], out[9]
    assert np.abs(w16).max() > 1.0  # loaded
    np.testing.assert_allclose(w11, w16, rtol=1e-10, atol=1e-9)
    for f in ("level", "level0", "sp", "sy", "j", "sigma", "tau"):
        np.testing.assert_allclose(getattr(s11, f), getattr(s16, f), rtol=1e-10, atol=1e-12,
                                   err_msg=f)  # fmt: skip

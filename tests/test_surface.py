import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax.contact.ground import make_surface


def test_incline_height_and_normal():
    surf, sp = make_surface("incline", incline_deg=24.0, incline_dir_deg=0.0, z0=0.1)
    h, n = surf.height_normal(sp, jnp.array([[1.0, 3.0]]))
    np.testing.assert_allclose(h, 0.1 - np.tan(np.deg2rad(24.0)), rtol=1e-5)
    np.testing.assert_allclose(n[0], [np.sin(np.deg2rad(24)), 0, np.cos(np.deg2rad(24))], rtol=1e-5)
    # signed distance of a sphere resting on the plane is zero
    c = jnp.array([1.0, 3.0, float(h[0])]) + 0.04 * n[0]
    g, _, p = surf.signed_distance(sp, c, jnp.asarray(0.04))
    assert abs(float(g)) < 1e-6


def test_heightmap_bilinear_vs_numpy():
    rng = np.random.default_rng(0)
    hm = rng.normal(0, 0.02, (7, 9))
    surf, sp = make_surface("heightmap", heightmap=hm, origin=(-0.1, 0.2), spacing=0.05)
    xy = rng.uniform([-0.1, 0.2], [-0.1 + 8 * 0.05, 0.2 + 6 * 0.05], (50, 2))
    h, n = surf.height_normal(sp, jnp.asarray(xy))
    for i, (x, y) in enumerate(xy):
        u, v = (x + 0.1) / 0.05, (y - 0.2) / 0.05
        ix, iy = min(int(u), 7), min(int(v), 5)
        fx, fy = u - ix, v - iy
        ref = (
            (1 - fx) * (1 - fy) * hm[iy, ix]
            + fx * (1 - fy) * hm[iy, ix + 1]
            + (1 - fx) * fy * hm[iy + 1, ix]
            + fx * fy * hm[iy + 1, ix + 1]
        )
        assert abs(float(h[i]) - ref) < 1e-6
    # normal is the (normalised) negative gradient of the bilinear height
    grad = jax.vmap(jax.grad(lambda p: surf.height_normal(sp, p)[0]))(jnp.asarray(xy))
    ref_n = np.concatenate([-np.asarray(grad), np.ones((50, 1))], 1)
    ref_n /= np.linalg.norm(ref_n, axis=1, keepdims=True)
    np.testing.assert_allclose(n, ref_n, atol=1e-5)


def test_bad_surfaces():
    with pytest.raises(ValueError, match="heightmap"):
        make_surface("heightmap")
    with pytest.raises(ValueError, match="NaN"):
        make_surface("heightmap", heightmap=np.array([[0.0, np.nan], [0, 0]]))
    with pytest.raises(ValueError, match="unknown kind"):
        make_surface("sphere")

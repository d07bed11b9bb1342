"""Exact vertical-ray intersections vs brute-force dense sampling with point-in-shape tests."""

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np
import pytest

import cobrax  # noqa: F401
from cobrax.soil import raycast as rc  # noqa: E402

F64 = jnp.float64


pytestmark = pytest.mark.usefixtures("x64")  # conftest: float64, restored after


def _rot(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _inside(kind, c, R, r, h, e):
    a = R[:, 2]

    def f(p):
        q = p - c
        if kind == "box":
            return jnp.all(jnp.abs(q @ R) <= e)
        t = q @ a
        if kind == "capsule":
            tc = jnp.clip(t, -h, h)
            return jnp.sum((q - tc * a) ** 2) <= r * r
        return (jnp.abs(t) <= h) & (jnp.sum((q - t * a) ** 2) <= r * r)

    return f


@pytest.mark.parametrize("kind", ["capsule", "cylinder", "box"])
def test_ray_matches_brute_force(kind):
    rng = np.random.default_rng({"capsule": 1, "cylinder": 2, "box": 3}[kind])
    n_rays = 0
    n_hits = 0
    for _ in range(6):
        R = jnp.asarray(_rot(rng), F64)
        c = jnp.asarray([0.0, 0.0, 0.05], F64)
        r, h = 0.03, 0.06
        e = jnp.asarray([0.05, 0.03, 0.02], F64)
        xy = jnp.asarray(rng.uniform(-0.1, 0.1, (60, 2)), F64)
        z = rc.ray_body(kind, xy, c, R, r, h, e)
        inside = _inside(kind, c, R, r, h, e)
        ref = jax.jit(jax.vmap(lambda p, f=inside: rc.brute_force_lowest(f, p, -0.1, 0.2, 30001)))(
            xy
        )
        z, ref = np.asarray(z), np.asarray(ref)
        hit = ref < 0.5 * rc.MISS
        # Brute force resolves 1e-5 m; a ray exactly grazing may be missed by the sampling.
        grazing = np.abs(np.where(hit, z, 0) - np.where(hit, ref, 0)) > 2e-5
        assert np.mean(grazing) < 0.02
        np.testing.assert_allclose(z[hit & ~grazing], ref[hit & ~grazing], atol=2e-5)
        assert np.all((z < 0.5 * rc.MISS) == hit | grazing)
        n_rays += len(xy)
        n_hits += hit.sum()
    assert 0.1 * n_rays < n_hits < 0.9 * n_rays


def test_horizontal_capsule_lowest_point_and_window():
    R = jnp.asarray([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]], F64)
    c = jnp.asarray([0.0, 0.0, 0.03], F64)
    xy = jnp.asarray([[0.0, 0.0], [0.02, 0.05], [0.0, 0.09], [0.0, 0.11]], F64)
    z = rc.ray_capsule(xy, c, R[:, 2], 0.03, 0.07)
    np.testing.assert_allclose(z[:3], [0.0, 0.03 - np.sqrt(0.03**2 - 0.02**2),
                                       0.03 - np.sqrt(0.03**2 - 0.02**2)], atol=1e-12)  # fmt: skip
    assert z[3] == rc.MISS
    ok = rc.in_window(z, jnp.zeros(4, F64), 0.4, 0.1)
    assert list(np.asarray(ok)) == [True, True, True, False]
    assert not bool(rc.in_window(jnp.asarray(0.2, F64), 0.0, 0.4, 0.1))


def test_ray_gradient_finite_at_grazing():
    g = jax.grad(
        lambda x: rc.ray_capsule(
            jnp.stack([x, 0.0])[None],
            jnp.zeros(3, F64),
            jnp.asarray([0.0, 1.0, 0.0], F64),
            0.03,
            0.05,
        )[0]
    )
    assert np.isfinite(float(g(jnp.asarray(0.03, F64))))

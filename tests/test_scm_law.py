"""Per-node SCM law (docs/scm.md §2.4) against a plain NumPy loop, and its invariants."""

import math

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np
import pytest

import cobrax  # noqa: F401
from cobrax.soil.params import soil_params  # noqa: E402
from cobrax.soil.scm import node_law  # noqa: E402

F64 = jnp.float64


pytestmark = pytest.mark.usefixtures("x64")  # conftest: float64, restored after


def reference(soil, hit, z_hit, level, level0, sp, sy, j, ca, vn, vt, oob, dt, passive=False):
    """Chrono's loop, written out node by node with if statements (passive: the plastic pressure
    is capped at the elastic trial)."""
    Kphi, Kc, n, c, phi, k, K, R = (
        float(getattr(soil, f)) for f in ("K_phi", "K_c", "n", "c", "phi_deg", "k", "K", "R")
    )
    K = max(K, Kphi)
    out = {f: np.array(a, dtype=float) for f, a in dict(level=level, sp=sp, sy=sy, j=j).items()}
    sigma = np.zeros_like(level)
    tau = np.zeros_like(level)
    for i in range(level.size):
        if not hit.flat[i]:
            continue
        s = ca.flat[i] * (level0.flat[i] - z_hit.flat[i])
        sig = K * (s - sp.flat[i])
        if sig < 0:
            continue
        out["level"].flat[i] = z_hit.flat[i]
        jn = j.flat[i] + vt.flat[i] * dt
        out["j"].flat[i] = jn
        if sig > sy.flat[i]:
            bek = (Kc * oob.flat[i] + Kphi) * s**n if s > 0 else 0.0
            sig = min(bek, sig) if passive else bek
            out["sy"].flat[i] = sig
            out["sp"].flat[i] = s - sig / K
        sig += R * (-vn.flat[i])
        sigma.flat[i] = sig
        tau.flat[i] = (c + sig * math.tan(math.radians(phi))) * (1 - math.exp(-jn / k))
    return out, sigma, tau


def random_state(rng, shape):
    level0 = rng.uniform(-0.01, 0.01, shape)
    sp = rng.uniform(0.0, 0.02, shape)
    level = level0 - sp - rng.uniform(0, 0.002, shape)
    z_hit = level0 - rng.uniform(-0.01, 0.04, shape)
    sy = rng.uniform(0, 2e4, shape)
    return dict(
        hit=rng.uniform(size=shape) < 0.8, z_hit=z_hit, level=level, level0=level0, sp=sp,
        sy=sy, j=rng.uniform(0, 0.05, shape), ca=rng.uniform(0.9, 1.0, shape),
        vn=rng.normal(0, 0.05, shape), vt=np.abs(rng.normal(0, 0.05, shape)),
        oob=rng.uniform(0, 30, shape),
    )  # fmt: skip


@pytest.mark.parametrize(
    "preset,passive",
    [("seed_sand", False), ("chrono_lete", False), ("wong_heavy_clay_wes_25", False),
     ("wong_heavy_clay_wes_25", True), ("seed_sand", True)],
)  # fmt: skip
def test_node_law_matches_numpy_loop(preset, passive):
    rng = np.random.default_rng(0)
    soil = soil_params(preset, dtype=F64)
    st = random_state(rng, (40, 50))
    dt = 1e-3
    fn = jax.jit(lambda a: node_law(soil, a["hit"], a["z_hit"], a["level"], a["level0"],
                                    a["sp"], a["sy"], a["j"], a["ca"], a["vn"], a["vt"],
                                    a["oob"], dt, passive=passive))  # fmt: skip
    res = fn({k: jnp.asarray(v) for k, v in st.items()})
    ref, sigma, tau = reference(soil, dt=dt, passive=passive, **st)
    # Both branches are hit (plastic, elastic reload, skipped): guard against a vacuous test.
    loaded = np.asarray(res.weight) > 0
    assert 0.2 < loaded.mean() < 0.8
    for f in ("level", "sp", "sy", "j"):
        np.testing.assert_allclose(np.asarray(getattr(res, f)), ref[f], rtol=1e-12, atol=1e-15)
    # Pressures reach ~1e6 Pa: relative float64 tolerance.
    np.testing.assert_allclose(np.asarray(res.sigma), sigma, rtol=1e-11, atol=1e-8)
    np.testing.assert_allclose(np.asarray(res.tau), tau, rtol=1e-11, atol=1e-8)


def _one(soil, s, sp, sy, j=0.0, vn=0.0, vt=0.0, oob=0.0, dt=1e-3, passive=False):
    a = lambda x: jnp.asarray(x, F64)
    return node_law(soil, jnp.asarray(True), a(-s), a(0.0), a(0.0), a(sp), a(sy), a(j),
                    a(1.0), a(vn), a(vt), a(oob), dt, passive=passive)  # fmt: skip


def _cycle_work(soil, s1, passive, n=400):
    """Net work per unit area (J/m^2) done on one node driven 0 -> s1 -> -s1 (R = 0), by the
    trapezoid rule over the node law's pressure, all steps in one vmapped-free scan."""
    path = jnp.concatenate([jnp.linspace(0.0, s1, n), jnp.linspace(s1, -s1, 2 * n)[1:]])

    def step(c, s):
        sp, sy = c
        r = _one(soil, s, sp, sy, passive=passive)
        return (r.sp, r.sy), r.sigma

    _, sig = jax.lax.scan(step, (jnp.zeros((), F64), jnp.zeros((), F64)), path)
    return float(jnp.sum(0.5 * (sig[1:] + sig[:-1]) * jnp.diff(path)))


@pytest.mark.parametrize("K_phi,K", [(2e6, 2.5e6), (5e4, 2.5e6), (1.56e6, 4e7)])
def test_passive_law_never_returns_more_work_than_it_took(K_phi, K):
    """Diagnosis of the K_phi = 2e6 chatter (docs/scm.md §8): where K s < K_phi s^n (n < 1) Chrono's
    law sets sigma = Bekker above the elastic trial, s_p < 0, and a load/unload cycle gives back
    more work than it took; :func:`nonpassive_sinkage` predicts where. The passive law never does
    (up to the trapezoid rule's error at the contact kink, ~K ds^2)."""
    from cobrax.soil.params import nonpassive_sinkage

    soil = soil_params("seed_sand", dtype=F64, R=0.0, K_phi=K_phi, K=K, n=0.6)
    s_star = float(nonpassive_sinkage(K_phi, K, 0.6))
    for s1 in (0.02 * s_star, 0.5 * s_star, 2.0 * s_star, 1e-3, 2e-2):
        w_passive = _cycle_work(soil, s1, passive=True)
        w_chrono = _cycle_work(soil, s1, passive=False)
        assert w_passive >= -1e-5 * K * s1**2, (s1, w_passive)  # trapezoid error at the kink
        if s1 <= 0.5 * s_star:  # the whole cycle inside the non-passive range: an energy source
            assert w_chrono < 0.0, (s1, w_chrono)
        if s1 >= 20 * s_star:  # far outside it the two laws give (almost) the same work
            assert w_chrono == pytest.approx(w_passive, rel=0.05)


def test_passive_law_equals_chrono_outside_the_nonpassive_range():
    soil = soil_params("seed_sand", dtype=F64)  # s* = 57 um
    for s, sp, sy in ((0.01, 0.0, 0.0), (0.02, 0.005, 3e3), (0.015, 0.012, 4e4)):
        a, b = _one(soil, s, sp, sy), _one(soil, s, sp, sy, passive=True)
        for f in ("sigma", "sp", "sy", "tau"):
            assert float(getattr(a, f)) == float(getattr(b, f))
    # Inside it the passive law stays on the elastic line and s_p stays put.
    r = _one(soil, 2e-5, 0.0, 0.0, passive=True)
    assert float(r.sigma) == pytest.approx(float(soil.K) * 2e-5, rel=1e-12)
    assert float(r.sp) == 0.0
    assert float(_one(soil, 2e-5, 0.0, 0.0).sp) < 0.0  # Chrono's quirk: negative plastic sinkage


def test_unload_reload_follows_K_then_rejoins_bekker():
    soil = soil_params("seed_sand", dtype=F64, R=0.0)
    K = float(soil.K)
    # Load monotonically to s = 2 cm along Bekker.
    sp, sy = 0.0, 0.0
    for s in np.linspace(1e-4, 0.02, 50):
        r = _one(soil, s, sp, sy)
        sp, sy = float(r.sp), float(r.sy)
    bek = float(soil.K_phi) * 0.02 ** float(soil.n)
    assert sy == pytest.approx(bek, rel=1e-12)
    assert sp == pytest.approx(0.02 - bek / K, rel=1e-12)
    # Unload: pressure along slope K, state (sp, sy) unchanged.
    for s in (0.0199, 0.0195, sp + 1e-5):
        r = _one(soil, s, sp, sy)
        assert float(r.sigma) == pytest.approx(K * (s - sp), rel=1e-12)
        assert float(r.sp) == sp and float(r.sy) == sy
    # Below s_p: no contact at all.
    r = _one(soil, sp - 1e-4, sp, sy)
    assert float(r.weight) == 0.0 and float(r.sigma) == 0.0
    # Reload past the old maximum: back on Bekker.
    r = _one(soil, 0.021, sp, sy)
    assert float(r.sigma) == pytest.approx(float(soil.K_phi) * 0.021 ** float(soil.n), rel=1e-12)


def test_shear_displacement_accumulates_and_saturates_at_mohr_coulomb():
    soil = soil_params("seed_sand", dtype=F64, R=0.0)
    j, dt, vt = 0.0, 1e-3, 0.2
    s = 0.01
    sp = s - float(soil.K_phi) * s ** float(soil.n) / float(soil.K)
    sy = float(soil.K_phi) * s ** float(soil.n)

    def slide(j):  # 3000 steps (0.6 m of slip = 15 Janosi lengths), each feeding back j
        one = lambda j: _one(soil, s, sp, sy, j=j, vt=vt, dt=dt)  # noqa: E731
        return one(jax.lax.fori_loop(0, 2999, lambda _, j: one(j).j, j))

    r = jax.jit(slide)(jnp.asarray(j, F64))
    j = float(r.j)
    assert j == pytest.approx(3000 * vt * dt, rel=1e-12)
    p = float(r.sigma)
    tmax = float(soil.c) + p * math.tan(math.radians(float(soil.phi_deg)))
    assert float(r.tau) == pytest.approx(tmax, rel=1e-6)
    assert float(r.tau) <= tmax
    # Part way: Janosi curve.
    r = _one(soil, s, sp, sy, j=0.04, vt=0.0)
    assert float(r.tau) == pytest.approx(tmax * (1 - math.exp(-1.0)), rel=1e-12)


def test_damping_after_yield_unclamped():
    soil = soil_params("seed_sand", dtype=F64)
    r0 = _one(soil, 0.01, 0.0, 0.0, vn=0.0)
    r1 = _one(soil, 0.01, 0.0, 0.0, vn=+1.0)  # separating fast
    assert float(r1.sy) == float(r0.sy) and float(r1.sp) == float(r0.sp)
    assert float(r1.sigma) == pytest.approx(float(r0.sigma) - float(soil.R) * 1.0, rel=1e-12)
    assert float(r1.sigma) < 0


def test_k_clamped_to_kphi():
    soil = soil_params("seed_sand", dtype=F64, K=10.0)
    assert float(soil.K) == float(soil.K_phi)


def test_smoothed_law_converges_to_exact():
    rng = np.random.default_rng(1)
    soil = soil_params("seed_sand", dtype=F64)
    st = {k: jnp.asarray(v) for k, v in random_state(rng, (200,)).items()}
    # keep away from the switch points so the sigmoid limit is reached
    args = [st[k] for k in ("hit", "z_hit", "level", "level0", "sp", "sy", "j", "ca", "vn",
                            "vt", "oob")]  # fmt: skip
    exact = node_law(soil, *args, 1e-3)
    errs = [float(jnp.max(jnp.abs(node_law(soil, *args, 1e-3, b).sigma - exact.sigma)))
            for b in (1e4, 1e6, 1e8)]  # fmt: skip
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-3 * float(jnp.max(jnp.abs(exact.sigma)))

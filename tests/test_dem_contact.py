"""Single-contact checks of the DEM-Engine Hertz–Mindlin law (docs/dem.md §1.1, §3.7 step 1),
float64."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cobrax  # noqa: F401  (sets JAX flags before any computation)
from cobrax.dem import clumps, contact, materials
from cobrax.dem import simulate as sim

F64 = jnp.float64


@pytest.fixture(scope="module", autouse=True)
def x64():
    prev = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", prev)


def _mats(E=1e8, cor=0.4, mu=0.5, crr=0.0):
    m = {k: dict(E=E, nu=0.3, cor=cor, mu=mu, crr=crr) for k in materials.MATERIAL_NAMES}
    return materials.make_materials(m, dtype=F64)


def test_effective_moduli_match_dem_md_numbers():
    # docs/dem.md §1.1: grain-grain E = 1e8, nu = 0.3 -> E* = 5.49e7, G* = 1.13e7; CoR 0.1 -> beta
    # -0.591
    e, g = materials.effective_moduli(1e8, 0.3, 1e8, 0.3)
    assert e == pytest.approx(5.4945e7, rel=1e-4)
    assert g == pytest.approx(1.13e7, rel=2e-3)
    assert float(materials.beta_from_cor(0.1)) == pytest.approx(-0.5912, abs=1e-4)
    mat = materials.make_materials(
        {
            "terrain": dict(E=1e8, nu=0.3, cor=0.1, mu=0.67, crr=0.05),
            "wheel": dict(E=1e9, nu=0.3, cor=0.4, mu=0.6, crr=0.02),
            "boundary": dict(E=1e9, nu=0.3, cor=0.4, mu=0.6, crr=0.02),
        },
        {"wheel-terrain": {"cor": 0.2, "mu": 0.67}},
        dtype=F64,
    )
    # unset pair values are the average (DEME APIPrivate.cpp): Crr wheel-terrain = 0.035
    assert float(mat.crr[0, 1]) == pytest.approx(0.035)
    assert float(mat.cor[0, 1]) == pytest.approx(0.2) and float(mat.cor[1, 0]) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="materials.terrain.E"):
        materials.make_materials(
            {
                **{
                    k: dict(E=1.0, nu=0.3, cor=0.1, mu=0.1, crr=0.0)
                    for k in materials.MATERIAL_NAMES
                },
                "terrain": dict(E=-1.0, nu=0.3, cor=0.1, mu=0.1, crr=0.0),
            }
        )


def test_force_overlap_curve_is_hertz():
    """Static contact (v = 0, ξ = 0): |F| = (4/3)E*√R* δ^{3/2} to 1e-12 (pure formula, f64)."""
    delta = jnp.logspace(-7, -3, 25, dtype=F64)
    n = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], F64), (25, 3))
    z3 = jnp.zeros((25, 3), F64)
    E, G = materials.effective_moduli(1e8, 0.3, 1e8, 0.3)
    out = contact.hertz_mindlin(
        delta,
        n,
        z3,
        z3,
        z3,
        z3,
        jnp.zeros(25, F64),
        0.008,
        0.05,
        E,
        G,
        materials.beta_from_cor(0.1),
        0.5,
        0.05,
        1e-6,
    )
    ref = (4.0 / 3.0) * E * np.sqrt(0.008) * np.asarray(delta) ** 1.5
    np.testing.assert_allclose(np.asarray(out.force[:, 2]), ref, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(out.force[:, :2]), 0.0, atol=1e-30)


def _ref_contact(delta, n, v, ra, rb, xi, age, R, m, E, G, beta, mu, crr, h):
    """Plain per-contact NumPy transcription of FullHertzianForceModel.cu (docs/dem.md §1.1)."""
    force = np.zeros(3)
    roll = np.zeros(3)
    if delta <= 0:
        return force, roll, np.zeros(3), 0.0
    vn = v @ n
    vt = v - vn * n
    xi = xi + h * vt
    xi = xi - (xi @ n) * n
    age = age + h
    a = math.sqrt(delta * R)
    sn = 2 * E * a
    kn = 2 / 3 * sn
    gn = 2 * math.sqrt(5 / 6) * beta * math.sqrt(sn * m)
    force = (kn * delta + gn * vn) * n
    if crr > 0:
        add = True
        kns = 4 / 3 * E * math.sqrt(R)
        gns = -2 * math.sqrt(5 / 3 * m * E) * beta * R**0.25
        d = gns / (2 * math.sqrt(kns * m))
        if d < 1:
            tc = math.pi * math.sqrt(m / (kns * (1 - d * d)))
            if age <= tc:
                add = False
        if add:
            vr = rb - ra
            if np.linalg.norm(vr) > 1e-20:
                roll = vr / np.linalg.norm(vr) * crr * np.linalg.norm(force)
    if mu > 0:
        kt = 8 * G * a
        gt = -2 * math.sqrt(5 / 6) * beta * math.sqrt(m * kt)
        ft = -kt * xi - gt * vt
        fm = np.linalg.norm(ft)
        if fm > 1e-20:
            fmax = np.linalg.norm(force) * mu
            if fm > fmax:
                ft = fmax / fm * ft
                xi = (ft + gt * vt) / (-kt)
        else:
            ft = np.zeros(3)
        force = force + ft
    return force, roll, xi, age


def test_kernel_matches_numpy_loop_on_random_pairs():
    """Jitted kernel vs the loop above on 400 random contacts (stick, slip/cap, rolling on/off by
    t_col, out of contact), float64: rtol 1e-10 (rounding only)."""
    rng = np.random.default_rng(3)
    M = 400
    delta = rng.uniform(-2e-4, 1e-3, M)
    n = rng.normal(size=(M, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    v = rng.normal(scale=0.3, size=(M, 3))
    ra, rb = rng.normal(scale=0.1, size=(2, M, 3))
    xi = rng.normal(scale=rng.choice([1e-7, 1e-4], M)[:, None], size=(M, 3))
    age = rng.uniform(0, 2e-3, M)
    R = rng.uniform(2e-3, 2e-2, M)
    m = rng.uniform(1e-3, 0.2, M)
    E, G = materials.effective_moduli(1e8, 0.3, 1e9, 0.25)
    beta = float(materials.beta_from_cor(0.2))
    mu, crr, h = 0.6, 0.05, 1e-5
    f = jax.jit(contact.hertz_mindlin)
    out = f(
        *(jnp.asarray(a, F64) for a in (delta, n, v, ra, rb, xi, age, R, m)), E, G, beta, mu, crr, h
    )
    capped = rolled = 0
    for i in range(M):
        fr, rr, xr, ar = _ref_contact(
            delta[i], n[i], v[i], ra[i], rb[i], xi[i], age[i], R[i], m[i], E, G, beta, mu, crr, h
        )
        np.testing.assert_allclose(np.asarray(out.force[i]), fr, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(np.asarray(out.roll[i]), rr, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(np.asarray(out.xi[i]), xr, rtol=1e-10, atol=1e-18)
        assert float(out.age[i]) == pytest.approx(ar, rel=1e-12, abs=1e-18)
        rolled += np.linalg.norm(rr) > 0
        capped += delta[i] > 0 and not np.allclose(
            xr, xi[i] + h * (v[i] - (v[i] @ n[i]) * n[i]), rtol=1e-6
        )
    assert capped > 20 and rolled > 20  # both branches exercised


def _drop(cor, v0, h, n_steps):
    """One sphere (r = 1 cm, ρ = 2600) hitting the floor at v0 without gravity."""
    tmpl = clumps.sphere(0.01)
    grid = sim.Grid.covering([0, 0, 0], [0.1, 0.1, 0.1], 0.025)
    model = sim.DEMModel(1, tmpl, grid, K=2, W=2, skin=0.005, rebuild_every=10, n_planes=1)
    p = sim.make_params(
        tmpl,
        _mats(cor=cor),
        2600.0,
        h,
        [0, 0, 0],
        sim.box_planes(0.1, 0.1, walls=False, dtype=F64),
        dtype=F64,
    )
    s = sim.init_state(model, [[0.05, 0.05, 0.01]], [[1, 0, 0, 0]], vel=[[0, 0, -v0]], dtype=F64)
    return model, p, s


@jax.jit
def _trajectory(p, s):
    model = _MODEL[0]
    return jax.lax.scan(lambda st, _: (sim.step(model, p, st)[0],) * 2, s, None, length=2500)[1]


_MODEL = []


def _run(cor, v0):
    model, p, s = _drop(cor, v0, 1e-6, 2500)
    if not _MODEL:
        _MODEL.append(model)
    st = _trajectory(p, s)
    z, vz = np.asarray(st.pos[:, 0, 2]), np.asarray(st.vel[:, 0, 2])
    idx = np.nonzero(z < 0.01)[0]
    return vz[idx[-1] + 1] / v0, (idx[-1] + 1) * 1e-6, float(p.clump_mass)


@pytest.mark.parametrize("cor", [0.1, 0.2, 0.4])
def test_sphere_plane_restitution_equals_cor(cor):
    """The Tsuji-form damping 2√(5/6)β√(S_n m*) gives a velocity-independent restitution equal to
    CoR up to the O(h) integration error: measured 0.1001/0.2004/0.4008 at h = t_c/1000, so the
    tolerance is 1 % (relative)."""
    for v0 in (0.2, 1.0):
        e, _, _ = _run(cor, v0)
        assert e == pytest.approx(cor, rel=0.01)


def test_hertz_collision_time():
    """CoR = 1 (β = 0): contact duration vs 2.87 (m*²/(R*E*²v))^{1/5}; within 1 % (step
    h = 1e-6 ≈ t_c/1000, and the 2.87 prefactor itself is rounded to 3 digits)."""
    E, _ = materials.effective_moduli(1e8, 0.3, 1e8, 0.3)
    for v0 in (0.2, 1.0):
        e, tc, m = _run(1.0, v0)
        ref = float(contact.hertz_collision_time(m, 0.01, E, v0))
        assert tc == pytest.approx(ref, rel=0.01)
        assert e == pytest.approx(1.0, rel=0.005)  # elastic: energy kept to O(h)


def test_reduce_forms_give_the_same_step():
    """``DEMModel.reduce``: the three forms of the slot/sphere force and torque sums (options for
    the GPU kernels, BENCHMARKS.md) give the same trajectory to rounding, on overlapping,
    spinning clumps on a floor, and the same forward-mode tangent."""
    tmpl = clumps.get_template("triangular_flat", 0.02)
    rng = np.random.default_rng(3)
    pos = np.array([[x, y, z] for x in (0, 0.03) for y in (0, 0.03) for z in (0.02, 0.045)])
    pos = pos + rng.normal(0, 0.002, pos.shape)
    quat = rng.normal(size=(8, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    omega = rng.normal(0, 5, (8, 3))
    grid = sim.Grid.covering([-0.2, -0.2, 0], [0.3, 0.3, 0.2], 0.04)
    p = sim.make_params(tmpl, _mats(E=1e7, crr=0.05), 2600.0, 1e-5,
                        sim.tilted_gravity(9.8, 10.0, dtype=F64),
                        sim.box_planes(0.5, 0.5, dtype=F64), dtype=F64)  # fmt: skip
    out = {}
    for how in ("fused", "rows", "flat"):  # "auto" is one of them ("fused" on the CPU)
        model = sim.DEMModel(8, tmpl, grid, K=16, W=4, skin=0.003, rebuild_every=20, reduce=how)
        s = sim.init_state(model, pos, quat, omega=omega, dtype=F64)
        run = sim.advance_jit(model, 3)

        # the final state and its tangent w.r.t. Young's modulus (the DEM sensitivity path) from
        # one compiled jvp program: its primal is the plain run
        def final(E, run=run, s=s):
            return run(p._replace(mat=p.mat._replace(E=E)), s)[0]

        s1, ds = jax.jvp(final, (p.mat.E,), (jnp.ones_like(p.mat.E),))
        out[how] = s1, ds.pos[:, 2]
    a, da = out["fused"]
    assert float(jnp.max(jnp.abs(a.pos[:, 2] - pos[:, 2]))) > 1e-4  # it moved
    assert float(jnp.max(jnp.abs(a.omega - omega))) > 1e-3  # torques acted
    assert float(jnp.max(jnp.abs(da))) > 0
    for how in ("rows", "flat"):
        b, db = out[how]
        for f in ("pos", "vel", "quat", "omega"):
            np.testing.assert_allclose(np.asarray(getattr(b, f)), np.asarray(getattr(a, f)),
                                       rtol=1e-9, atol=1e-12, err_msg=f"{how} {f}")  # fmt: skip
        np.testing.assert_allclose(np.asarray(db), np.asarray(da), rtol=1e-7, atol=1e-20)
    with pytest.raises(ValueError, match="reduce 'matmul'"):
        sim._clump_sums([(jnp.ones((3, 3, 1)),) * 3], 1, 3, "matmul")  # (3, Ns, M)

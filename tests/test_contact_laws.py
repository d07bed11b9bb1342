"""Rigid and compliant laws vs plain NumPy loops; passivity; gradient safety."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax.contact.compliant import CompliantParams, compliant_point_forces
from cobrax.contact.ground import make_surface
from cobrax.contact.rigid import RigidParams, rigid_point_forces
from cobrax.mathx import safe_norm, safe_pow, smoothstep, tangent_basis

N = 400


def _rigid_params(dtype=jnp.float64):
    _, sp = make_surface("flat", dtype=dtype)
    a = lambda x: jnp.asarray(x, dtype)
    return RigidParams(
        k=a(1e4), b=a(1e3), w=a(1e-3), mu_s=a(0.5), mu_d=a(0.3), v_crit=a(1e-3), surface=sp
    )


def _compliant_params(dtype=jnp.float64):
    _, sp = make_surface("flat", dtype=dtype)
    a = lambda x: jnp.asarray(x, dtype)
    return CompliantParams(
        k_n=a(1e4),
        d_n=a(100.0),
        k_t=a(5e3),
        d_t=a(50.0),
        mu=a(0.45),
        alpha=a(20.0),
        eps_v=a(1e-3),
        surface=sp,
    )


def _states(rng):
    g = rng.uniform(-4e-3, 2e-3, N)
    u_n = rng.normal(0, 0.05, N)
    u_t = rng.normal(0, 0.02, (N, 3)) * rng.choice([1e-3, 1.0, 10.0], (N, 1))
    u_t[:, 2] = 0.0
    sigma = rng.normal(0, 2e-3, (N, 2))
    m_e = rng.uniform(0.05, 1.0, N)
    return g, u_n, u_t, sigma, m_e


def rigid_reference(p, g, u_n, u_t, m_e, dt, npt, implicit):
    fn = np.zeros(N)
    ft = np.zeros((N, 3))
    k, b = float(p.k) / npt, float(p.b) / npt
    ms, md, vc, w = float(p.mu_s), float(p.mu_d), float(p.v_crit), float(p.w)
    for i in range(N):
        d = max(0.0, -g[i])
        x = min(max(d / w, 0.0), 1.0)
        s = x * x * (3 - 2 * x)
        den = 1 + s * b * dt / m_e[i] if implicit else 1.0
        fn[i] = max(0.0, s * (k * d + b * (-u_n[i])) / den)
        sp = np.linalg.norm(u_t[i])
        if sp < vc:
            gs = ms / vc
        else:
            gs = (md + (ms - md) * np.exp(-(sp - vc) / vc)) / sp
        den = 1 + gs * fn[i] * dt / m_e[i] if implicit else 1.0
        ft[i] = -gs * fn[i] / den * u_t[i]
    return fn, ft


def compliant_reference(p, g, u_n, u_T, sigma, m_e, dt, npt, implicit):
    kn, dn = float(p.k_n) / npt, float(p.d_n) / npt
    kt, dtn = float(p.k_t) / npt, float(p.d_t) / npt
    mu, al, ev = float(p.mu), float(p.alpha), float(p.eps_v)
    fN = np.zeros(N)
    fT = np.zeros((N, 2))
    sn = np.zeros((N, 2))
    for i in range(N):
        delta = max(0.0, -g[i])
        dn_e = dn / (1 + dn * dt / m_e[i]) if implicit else dn
        dt_e = dtn / (1 + dtn * dt / m_e[i]) if implicit else dtn
        if delta > 0:
            fN[i] = max(0.0, kn * delta + dn_e * (-u_n[i]))
            prop = -kt * sigma[i] - dt_e * u_T[i]
            if np.linalg.norm(prop) <= mu * fN[i]:
                fT[i] = prop
                sn[i] = sigma[i] + dt * u_T[i]
                continue
            floor = max(np.linalg.norm(u_T[i]), ev)
            if implicit:
                floor += mu * fN[i] * dt / m_e[i]
            fT[i] = -mu * fN[i] * u_T[i] / floor
        sn[i] = (1 - dt * al) * sigma[i]
    return fN, fT, sn


@pytest.mark.parametrize("implicit", [True, False])
def test_rigid_law_vs_numpy(x64, implicit):
    rng = np.random.default_rng(0)
    g, u_n, u_t, _, m_e = _states(rng)
    p = _rigid_params()
    f = jax.jit(rigid_point_forces, static_argnums=(6, 7))
    fn, ft = f(p, g, u_n, u_t, m_e, 1e-3, 3, implicit)
    rfn, rft = rigid_reference(p, g, u_n, u_t, m_e, 1e-3, 3, implicit)
    np.testing.assert_allclose(fn, rfn, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ft, rft, rtol=1e-12, atol=1e-12)
    assert np.count_nonzero(rfn) > N // 4  # the sample exercises contact


@pytest.mark.parametrize("implicit", [True, False])
def test_compliant_law_vs_numpy(x64, implicit):
    rng = np.random.default_rng(1)
    g, u_n, u_t, sigma, m_e = _states(rng)
    u_T = u_t[:, :2]
    p = _compliant_params()
    f = jax.jit(compliant_point_forces, static_argnums=(7, 8))
    fN, fT, sn, stick = f(p, g, u_n, u_T, sigma, m_e, 1e-3, 3, implicit)
    rfN, rfT, rsn = compliant_reference(p, g, u_n, u_T, sigma, m_e, 1e-3, 3, implicit)
    np.testing.assert_allclose(fN, rfN, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fT, rfT, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sn, rsn, rtol=1e-12, atol=1e-14)
    s = np.asarray(stick)
    assert 0 < s.sum() < N  # both regimes occur


def test_rigid_passivity(x64):
    """Tangential power ≤ 0 and the normal force's dissipative part opposes ḋ."""
    rng = np.random.default_rng(2)
    g, u_n, u_t, _, m_e = _states(rng)
    p = _rigid_params()
    fn, ft = rigid_point_forces(p, g, u_n, u_t, m_e, 1e-3, 3, True)
    fn0, _ = rigid_point_forces(p, g, jnp.zeros_like(u_n), u_t, m_e, 1e-3, 3, True)
    assert np.all(np.sum(np.asarray(ft) * u_t, axis=1) <= 1e-15)
    diss = (np.asarray(fn) - np.asarray(fn0)) * u_n  # power of the non-elastic part (u_n = −ḋ)
    assert np.all(diss <= 1e-15)


def test_compliant_passivity(x64):
    """f·u + d/dt(½ k_n δ² + ½ k_t |σ|²) ≤ 0 per contact (docs/model.md §4), in continuous time: the
    spring's storage rate uses σ̇ = (σ_next − σ)/dt."""
    rng = np.random.default_rng(3)
    g, u_n, u_t, sigma, m_e = _states(rng)
    u_T = u_t[:, :2]
    p = _compliant_params()
    for implicit in (False, True):
        fN, fT, sn, _ = compliant_point_forces(p, g, u_n, u_T, sigma, m_e, 1e-3, 3, implicit)
        kn, kt = 1e4 / 3, 5e3 / 3
        delta = np.maximum(-g, 0)
        power = np.asarray(fN) * u_n + np.sum(np.asarray(fT) * u_T, axis=1)
        storage = kn * delta * (-u_n) * (delta > 0) + kt * np.sum(
            sigma * (np.asarray(sn) - sigma) / 1e-3, axis=1
        )
        assert np.all(power + storage <= 1e-9), (power + storage).max()


def test_safe_primitives_have_finite_gradients():
    z = jnp.zeros(3)
    assert np.all(np.isfinite(jax.grad(lambda x: safe_norm(x))(z)))
    assert np.isfinite(jax.grad(lambda x: safe_pow(x, 0.6))(0.0))
    assert np.isfinite(jax.grad(lambda x: smoothstep(x, 1e-3))(0.0))
    n = jnp.array([0.1, -0.2, 0.97])
    n = n / jnp.linalg.norm(n)
    t1, t2 = tangent_basis(n)
    R = np.stack([n, t1, t2])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(R) > 0


def test_rigid_friction_slope_gradient_finite_at_zero_slip():
    from cobrax.contact.rigid import friction_slope

    gr = jax.grad(lambda s: friction_slope(0.5, 0.3, 1e-3, s))(0.0)
    assert np.isfinite(gr)

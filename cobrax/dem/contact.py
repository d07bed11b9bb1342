"""Chrono DEM-Engine's default Hertz–Mindlin contact law (``FullHertzianForceModel.cu``),
elementwise over any batch of contacts (docs/dem.md §1.1).

Notation (per contact, A the body the force acts on, B the other one):

* δ overlap (> 0 in contact), n unit normal from B to A, v_rel = velocity of A minus that of B at
  the contact point (rotation included), v_n = v_rel·n, v_t = v_rel − v_n n.
* R* = R_A R_B/(R_A+R_B) of the *component spheres* (R* = r_sphere against analytic boundaries),
  m* = m_A m_B/(m_A+m_B) of the *owners* (whole clump, moving body).
* S_n = 2E*√(R*δ), k_n = (2/3)S_n, γ_n = 2√(5/6)·β·√(S_n m*)  (β < 0, so γ_n < 0);
  **F_n = (k_n δ + γ_n v_n) n**, not clamped at zero (a damped contact may pull at separation).
* History: ξ ← ξ + h v_t, ξ ← ξ − (ξ·n)n (re-projected, not rescaled); age ← age + h.
* k_t = 8G*√(R*δ), γ_t = −2√(5/6)·β·√(m* k_t); F_t = −k_t ξ − γ_t v_t; if |F_t| > μ|F_n|:
  F_t ← F_t μ|F_n|/|F_t| and ξ ← −(F_t + γ_t v_t)/k_t (reverse-engineered history).
  Skipped when μ = 0; F_t = 0 when |F_t| ≤ tiny.
* Rolling resistance (Schwartz): a torque-only force f_r = C_rr|F_n| along
  (ω_B×r_B − ω_A×r_A)/|…|, skipped while age ≤ t_col, where (as in the source, see below)
  k′ = (4/3)E*√R*, γ′ = −2√(5/3 m*E*)·β·R*^{1/4}, d = γ′/(2√(k′m*)) and, if d < 1,
  t_col = π√(m*/(k′(1−d²))).
* Out of contact (δ ≤ 0) the force is zero and ξ, age are zeroed.

Note on t_col: Some descriptions of DEM-Engine give k′ = (4/3)E*·R*^{1/4} and γ′ ∝ √(5/3)·R*^{1/8};
the version of ``FullHertzianForceModel.cu`` read for this implementation (projectchrono/DEM-Engine,
commit 0499318) takes k′ = (4/3)E*·√R* and γ′ ∝ R*^{1/4}. This module follows that source.

All square roots are gradient safe (double ``where``) so ``jax.jvp``/``grad`` stay finite at δ = 0.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cobrax.mathx import safe_norm

TINY = 1e-20  # DEME_TINY_FLOAT


class ContactOut(NamedTuple):
    """force: (..., 3) normal + tangential force on A; roll: (..., 3) torque-only force on A
    (apply as r_A × roll); fn: (...,) signed normal force magnitude k_nδ + γ_n v_n;
    xi: (..., 3) new tangential history; age: (...,) new contact age."""

    force: jax.Array
    roll: jax.Array
    fn: jax.Array
    xi: jax.Array
    age: jax.Array


def _dot0(a, b):
    return jnp.sum(a * b, axis=0)


def _sqrt_pos(x, mask):
    """√x where mask, 0 elsewhere, with finite derivatives (x clamped to 1 off the mask)."""
    return jnp.where(mask, jnp.sqrt(jnp.where(mask, x, 1.0)), 0.0)


def collision_time(E, beta, R, m):
    """DEM-Engine's t_col heuristic (see module docstring); +inf where d ≥ 1 never happens
    for β ≤ 0 damping below critical, and where d ≥ 1 DEME applies rolling resistance at once
    (returned as -1 so that ``age <= t_col`` is false)."""
    kn = (4.0 / 3.0) * E * jnp.sqrt(R)
    gn = -2.0 * jnp.sqrt(5.0 / 3.0 * m * E) * beta * R**0.25
    d = gn / (2.0 * jnp.sqrt(kn * m))
    under = d < 1.0
    one_m = jnp.where(under, 1.0 - d * d, 1.0)
    return jnp.where(under, jnp.pi * jnp.sqrt(m / (kn * one_m)), -1.0)


def hertz_mindlin(
    delta, n, v_rel, rot_a, rot_b, xi, age, R, m, E, G, beta, mu, crr, h, active=True
):
    """One step of the DEM-Engine Hertz–Mindlin law for a batch of contacts (docs/dem.md §1.1).

    delta: (...,) overlap; n: (..., 3) unit normal B→A; v_rel: (..., 3) contact-point velocity of
    A minus B; rot_a, rot_b: (..., 3) rotational parts ω_A×r_A, ω_B×r_B (for rolling resistance);
    xi: (..., 3) tangential history; age: (...,) contact age; R: (...,) R*; m: (...,) m*;
    E, G, beta, mu, crr: pair coefficients (broadcastable); h: time step; active: (...,) bool
    mask of real contact slots (padding slots give zero). Returns :class:`ContactOut`.

    The same law as :func:`hertz_mindlin_soa`, with the vector components last.
    """
    cf = lambda v: jnp.moveaxis(v, -1, 0)  # noqa: E731
    cl = lambda v: jnp.moveaxis(v, 0, -1)  # noqa: E731
    o = hertz_mindlin_soa(delta, cf(n), cf(v_rel), cf(rot_a), cf(rot_b), cf(xi), age, R, m, E,
                          G, beta, mu, crr, h, active)  # fmt: skip
    return ContactOut(cl(o.force), cl(o.roll), o.fn, cl(o.xi), o.age)


def hertz_mindlin_soa(
    delta, n, v_rel, rot_a, rot_b, xi, age, R, m, E, G, beta, mu, crr, h, active=True
):
    """:func:`hertz_mindlin` with the vector components *first*: n, v_rel, rot_a, rot_b, xi are
    (3, ...) against (...,) scalars, and so are the force, roll and xi returned. This is the form
    the DEM step uses: each component is then a contiguous (...) array, and per-component work
    needs no transposes (on the H100 the component-last step spent ~20 % of its time
    transposing slot arrays between the two layouts)."""
    contact = (delta > 0.0) & active
    vn = _dot0(v_rel, n)
    vt = v_rel - vn * n
    xi = xi + h * vt
    xi = xi - _dot0(xi, n) * n
    age = age + h

    a = _sqrt_pos(R * delta, contact)  # contact radius √(R*δ)
    sn = 2.0 * E * a
    kn = (2.0 / 3.0) * sn
    gn = 2.0 * jnp.sqrt(5.0 / 6.0) * beta * _sqrt_pos(sn * m, contact)
    fn = kn * delta + gn * vn
    f_normal = fn * n
    fn_abs = jnp.abs(fn)

    tcol = collision_time(E, beta, R, m)
    v_rot = rot_b - rot_a
    vr = safe_norm(v_rot, axis=0)
    use_roll = (crr > 0.0) & (age > tcol) & (vr > TINY) & contact
    inv_vr = jnp.where(use_roll, 1.0 / jnp.where(use_roll, vr, 1.0), 0.0)
    roll = v_rot * (inv_vr * crr * fn_abs)

    kt = 8.0 * G * a
    gt = -2.0 * jnp.sqrt(5.0 / 6.0) * beta * _sqrt_pos(m * kt, contact)
    ft_vec = -kt * xi - gt * vt
    ft = safe_norm(ft_vec, axis=0)
    ft_max = fn_abs * mu
    capped = (ft > ft_max) & (ft > TINY)
    scale = jnp.where(capped, ft_max / jnp.where(capped, ft, 1.0), 1.0)
    ft_vec = ft_vec * scale
    kt_safe = jnp.where(contact, kt, 1.0)
    xi_rev = -(ft_vec + gt * vt) / kt_safe
    use_t = (mu > 0.0) & contact
    xi = jnp.where(capped & use_t, xi_rev, xi)
    ft_vec = jnp.where(use_t & (ft > TINY), ft_vec, 0.0)

    force = jnp.where(contact, f_normal + ft_vec, 0.0)
    return ContactOut(
        force=force,
        roll=jnp.where(contact, roll, 0.0),
        fn=jnp.where(contact, fn, 0.0),
        xi=jnp.where(contact, xi, 0.0),
        age=jnp.where(contact, age, 0.0),
    )


def hertz_elastic_force(delta, R, E):
    """Undamped Hertz normal force (4/3)E*√R* δ^{3/2} (the elastic part of F_n)."""
    return (4.0 / 3.0) * E * jnp.sqrt(R) * jnp.maximum(delta, 0.0) ** 1.5


def hertz_collision_time(m, R, E, v):
    """Analytic duration of an elastic Hertz impact, 2.87 (m*²/(R*E*²v))^{1/5} (docs/dem.md
    §3.7)."""
    return 2.87 * (m * m / (R * E * E * v)) ** 0.2

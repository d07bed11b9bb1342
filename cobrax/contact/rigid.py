"""The seed's rigid-ground law (Simscape Multibody spatial contact force, docs/model.md §3).

Per contact sphere, penetration d = max(0, −g) and rate ḋ = −u·n::

    f_n = [ s(d, w) · (k d + b ḋ) ]_+                     (s: C1 smooth step over width w)
    |f_t| = μ_eff(|u_t|) · f_n,   f_t ∥ −u_t

μ_eff rises linearly from 0 to μ_s at the critical slip speed v_c (the regularised "stick" band,
a viscous slope μ_s f_n / v_c) and then relaxes smoothly to μ_d:
``μ_eff(s) = μ_d + (μ_s − μ_d) exp(−(s − v_c)/v_c)`` for s ≥ v_c. The normal force is clamped at
zero (no adhesion while the damper pulls during separation), as Simscape does.

Time discretisation (``implicit=True``, default): cobrax steps the robot with explicit ground
forces (semi-implicit Euler, forces from the state at t_n). The seed's values (b = 1e3 N·s/m on a
0.5 kg link, a friction slope μ_s f_n / v_c ≈ 1e3 N·s/m) are far beyond the explicit stability
limit c·dt/m < 2 at dt = 1e-3. The dissipative terms are therefore made linearly implicit with a
per-contact effective mass m_e = m_link / n_points (the diagonal of the contact's inverse inertia,
articulation ignored)::

    f_n = [ s (k d + b ḋ) / (1 + s b dt / m_e) ]_+
    f_t = − g(s) f_n u_t / (1 + g(s) f_n dt / m_e),   g(s) = μ_eff(s)/s

which is the backward-Euler force of a point mass m_e; as dt → 0 (or m_e → ∞) it is exactly the
law above, and ``implicit=False`` uses the law as written. The law's k and b are per link and split
evenly over the link's contact spheres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp

from cobrax.contact.base import Kinematics, LinkShape
from cobrax.contact.ground import Surface, SurfaceParams
from cobrax.contact.points import contact_points, link_output
from cobrax.mathx import safe_norm, smoothstep


class RigidParams(NamedTuple):
    """k (N/m), b (N·s/m): per-link normal stiffness and damping; w (m): smoothing width;
    mu_s, mu_d: static and dynamic friction; v_crit (m/s): critical slip speed; surface."""

    k: jnp.ndarray
    b: jnp.ndarray
    w: jnp.ndarray
    mu_s: jnp.ndarray
    mu_d: jnp.ndarray
    v_crit: jnp.ndarray
    surface: SurfaceParams


def friction_slope(mu_s, mu_d, v_c, s):
    """g(s) = μ_eff(s)/s (1/(m/s)), finite at s = 0 (double-where on the s ≥ v_c branch)."""
    slip = s >= v_c
    s_safe = jnp.where(slip, s, v_c)
    mu_slip = mu_d + (mu_s - mu_d) * jnp.exp(-(s_safe - v_c) / v_c)
    return jnp.where(slip, mu_slip / s_safe, mu_s / v_c)


def rigid_point_forces(
    params: RigidParams, g, u_n, u_t, m_e, dt, n_points: int, implicit: bool = True
):
    """Force law on contact spheres. g, u_n: (...,); u_t: (..., 3) tangential velocity (world);
    m_e: (...,) effective mass. Returns f_n (...,) >= 0 and f_t (..., 3)."""
    k = params.k / n_points
    b = params.b / n_points
    d = jnp.maximum(-g, 0.0)
    ddot = -u_n
    s = smoothstep(d, params.w)
    denom_n = 1.0 + s * b * dt / m_e if implicit else 1.0
    f_n = jnp.maximum(s * (k * d + b * ddot) / denom_n, 0.0)
    speed = safe_norm(u_t)  # plain sqrt: NaN gradient at exact rest (t = 0)
    gs = friction_slope(params.mu_s, params.mu_d, params.v_crit, speed)
    denom_t = 1.0 + gs * f_n * dt / m_e if implicit else 1.0
    f_t = -(gs * f_n / denom_t)[..., None] * u_t
    return f_n, f_t


@dataclass(frozen=True)
class RigidGround:
    """Static: the surface kind, contact spheres per link, implicit dissipation on/off."""

    surface: Surface = Surface("plane")
    n_points: int = 3
    implicit: bool = True

    def init(self, params: RigidParams):
        return jnp.zeros((), params.k.dtype)

    def step(self, params: RigidParams, state, kin: Kinematics, shape: LinkShape, dt):
        cp = contact_points(self.surface, params.surface, kin, shape, self.n_points)
        u_n = jnp.sum(cp.u * cp.n, axis=-1)
        u_t = cp.u - u_n[..., None] * cp.n
        m_e = jnp.broadcast_to((shape.mass / self.n_points)[:, None], cp.g.shape)
        f_n, f_t = rigid_point_forces(params, cp.g, u_n, u_t, m_e, dt, self.n_points, self.implicit)
        f = f_n[..., None] * cp.n + f_t
        out = link_output(cp, f, f_n, kin.com)
        return out, state

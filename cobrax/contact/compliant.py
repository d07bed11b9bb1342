"""Compliant contact-implicit law (the seed's RA-L formulation, docs/model.md §4).

Per contact sphere i with signed distance g, frame [n, t1, t2] and velocity u (u_N = n·u,
u_T = (t1·u, t2·u)), tangential spring state σ ∈ R² (carried in the simulation state)::

    δ = max(0, −g),  δ̇ = −u_N
    f_N = [k_n δ + d_n δ̇]_+  if δ > 0 else 0
    f_prop = −k_t σ − d_t u_T
    stick (|f_prop| ≤ μ f_N):  f_T = f_prop,                       σ̇ = u_T
    slip:                      f_T = −μ f_N u_T / max(|u_T|, ε_v),  σ̇ = −α σ
    no contact:                f_T = 0,                             σ̇ = −α σ
    f = n f_N + t1 f_T1 + t2 f_T2

σ is integrated with forward Euler (σ ← σ + dt σ̇) from the state at t_n, the forces are held over
the step (explicit coupling). Passivity: f·u + d/dt(½k_n δ² + ½k_t|σ|²) = −d_n δ̇² − d_t|u_T|²
(stick) or −μ f_N |u_T|²/max(|u_T|, ε_v) − α k_t |σ|² (slip) ≤ 0; tests check it.

``implicit=True`` (default) makes the damping and slip terms linearly implicit with the
per-contact effective mass m_e = m_link / n_points, exactly as :mod:`cobrax.contact.rigid`
explains (``d → d/(1 + d dt/m_e)``, ``ε_v → max(|u_T|, ε_v) + μ f_N dt/m_e``); the stick/slip test
uses the same corrected proposal. ``implicit=False`` is the law as written. Stiffness and damping
values are per link, split evenly over its contact spheres; μ, α and ε_v are per sphere.
The seed gives no values: configs/*compliant*.yaml document a stiff ("rigid-like") and a soft
("sand-like") set.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp

from cobrax.contact.base import Kinematics, LinkShape
from cobrax.contact.ground import Surface, SurfaceParams
from cobrax.contact.points import contact_points, link_output
from cobrax.mathx import safe_norm


class CompliantParams(NamedTuple):
    """k_n (N/m), d_n (N·s/m), k_t (N/m), d_t (N·s/m): per link; mu; alpha (1/s): spring decay
    during slip / out of contact; eps_v (m/s): slip velocity floor; surface."""

    k_n: jnp.ndarray
    d_n: jnp.ndarray
    k_t: jnp.ndarray
    d_t: jnp.ndarray
    mu: jnp.ndarray
    alpha: jnp.ndarray
    eps_v: jnp.ndarray
    surface: SurfaceParams


def compliant_point_forces(
    params: CompliantParams, g, u_n, u_T, sigma, m_e, dt, n_points: int, implicit: bool = True
):
    """Law on contact spheres in the contact frame. g, u_n: (...,); u_T, sigma: (..., 2).
    Returns f_N (...,), f_T (..., 2), sigma_next (..., 2), stick (...,) bool."""
    k_n, d_n = params.k_n / n_points, params.d_n / n_points
    k_t, d_t = params.k_t / n_points, params.d_t / n_points
    delta = jnp.maximum(-g, 0.0)
    touching = delta > 0.0
    dn_eff = d_n / (1.0 + d_n * dt / m_e) if implicit else d_n
    dt_eff = d_t / (1.0 + d_t * dt / m_e) if implicit else jnp.broadcast_to(d_t, g.shape)
    f_N = jnp.where(touching, jnp.maximum(k_n * delta + dn_eff * (-u_n), 0.0), 0.0)
    f_prop = -k_t * sigma - dt_eff[..., None] * u_T
    cap = params.mu * f_N
    prop_sq = jnp.sum(f_prop * f_prop, axis=-1)
    stick = touching & (prop_sq <= cap * cap)
    speed = safe_norm(u_T)  # plain sqrt: NaN gradient at exact rest (t = 0)
    floor = jnp.maximum(speed, params.eps_v)
    if implicit:
        floor = floor + cap * dt / m_e
    f_slip = -(cap / floor)[..., None] * u_T
    f_T = jnp.where(stick[..., None], f_prop, jnp.where(touching[..., None], f_slip, 0.0))
    sigma_next = jnp.where(stick[..., None], sigma + dt * u_T, (1.0 - dt * params.alpha) * sigma)
    return f_N, f_T, sigma_next, stick


@dataclass(frozen=True)
class CompliantGround:
    """Static: the surface kind, contact spheres per link, implicit dissipation on/off.
    State: σ, (nlink, n_points, 2)."""

    surface: Surface = Surface("plane")
    n_points: int = 3
    n_links: int = 12
    implicit: bool = True

    def init(self, params: CompliantParams):
        return jnp.zeros((self.n_links, self.n_points, 2), params.k_n.dtype)

    def step(self, params: CompliantParams, sigma, kin: Kinematics, shape: LinkShape, dt):
        cp = contact_points(self.surface, params.surface, kin, shape, self.n_points)
        u_n = jnp.sum(cp.u * cp.n, axis=-1)
        u_T = jnp.stack([jnp.sum(cp.u * cp.t1, -1), jnp.sum(cp.u * cp.t2, -1)], axis=-1)
        m_e = jnp.broadcast_to((shape.mass / self.n_points)[:, None], cp.g.shape)
        f_N, f_T, sigma_next, _ = compliant_point_forces(
            params, cp.g, u_n, u_T, sigma, m_e, dt, self.n_points, self.implicit
        )
        f = f_N[..., None] * cp.n + f_T[..., :1] * cp.t1 + f_T[..., 1:] * cp.t2
        out = link_output(cp, f, f_N, kin.com)
        return out, sigma_next

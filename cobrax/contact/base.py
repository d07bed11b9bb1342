"""The one interface every ground model implements (rigid, compliant, SCM, DEM).

A ground model is a frozen dataclass holding only *static* structure (surface kind, grid shape,
window sizes: changing them recompiles) and exposing two pure functions::

    state = model.init(params)                                   # ground state at t = 0
    out, state = model.step(params, state, kin, shape, dt)       # forces from the state at t_n

``params`` is a pytree of arrays (stiffness, friction, soil moduli...): traced, so ``jax.grad``
and ``jax.vmap`` work on it. ``kin`` (:class:`Kinematics`) is the robot's per-link state in the
world frame, ``shape`` (:class:`LinkShape`) the link collision capsules. Forces are computed
from the state at the start of the step and held over the step (explicit coupling, as Chrono's
SCM loader does); the robot integrator then advances one step with them.

The output wrench is per link, in the world frame, force then torque about the link's centre of
mass: exactly what ``mjx.Data.xfrc_applied`` expects.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp


class Kinematics(NamedTuple):
    """Per-link kinematic state of one robot, world frame.

    center: (nlink, 3)    capsule centre (geom frame origin)
    rot:    (nlink, 3, 3) geom frame; columns are the local axes, the capsule axis is rot[..., 2]
    com:    (nlink, 3)    link centre of mass
    vel:    (nlink, 3)    linear velocity of the centre of mass
    omega:  (nlink, 3)    angular velocity
    """

    center: jax.Array
    rot: jax.Array
    com: jax.Array
    vel: jax.Array
    omega: jax.Array

    @property
    def axis(self) -> jax.Array:
        """(nlink, 3) unit capsule axes."""
        return self.rot[..., 2]

    def point_velocity(self, link: jax.Array | int, p: jax.Array) -> jax.Array:
        """Velocity of a material point ``p`` (..., 3) fixed to ``link`` (broadcastable)."""
        return self.vel[link] + jnp.cross(self.omega[link], p - self.com[link])


class LinkShape(NamedTuple):
    """Link collision capsules and masses; arrays, so they can be traced.

    radius:      (nlink,) capsule radius
    half_length: (nlink,) half length of the capsule's inner segment (caps excluded)
    mass:        (nlink,) link mass (used for the per-contact effective mass)
    """

    radius: jax.Array
    half_length: jax.Array
    mass: jax.Array


class TerrainOutput(NamedTuple):
    """What a ground model returns each step.

    wrench:       (nlink, 6) world-frame force and torque about each link's centre of mass
    normal_force: (nlink,)   magnitude of the summed ground-normal force on each link
    in_contact:   (nlink,)   1.0 where the link touches the ground this step, else 0.0
    penetration:  (nlink,)   deepest penetration / sinkage below the link (m), for divergence checks
    """

    wrench: jax.Array
    normal_force: jax.Array
    in_contact: jax.Array
    penetration: jax.Array


class GroundModel(Protocol):
    def init(self, params): ...

    def step(self, params, state, kin: Kinematics, shape: LinkShape, dt): ...


def point_wrench(force: jax.Array, point: jax.Array, com: jax.Array) -> jax.Array:
    """(..., 6) wrench about ``com`` of a force (..., 3) applied at ``point`` (..., 3)."""
    return jnp.concatenate([force, jnp.cross(point - com, force)], axis=-1)

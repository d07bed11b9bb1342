"""Batches of worlds: vary any parameter leaf, vmap one-world rollouts at the edge.

Parameters are addressed by dotted paths into :class:`cobrax.rollout.SimParams`, e.g.
``gait.amp_yaw``, ``gait.freq``, ``ground.mu_s``, ``ground.k``, (SCM) ``ground.soil.K_phi`` or
``robot.mass``, ``robot.kp``, ``robot.joint_damping``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cobrax.rollout import init, rollout


def get_leaf(tree: Any, path: str):
    node = tree
    for part in path.split("."):
        if not hasattr(node, "_fields") or part not in node._fields:
            valid = ", ".join(getattr(node, "_fields", ()))
            raise ValueError(f"parameter {path!r}: no field {part!r} here (valid: {valid})")
        node = getattr(node, part)
    return node


def set_leaf(tree: Any, path: str, value):
    head, _, rest = path.partition(".")
    if not hasattr(tree, "_fields") or head not in tree._fields:
        valid = ", ".join(getattr(tree, "_fields", ()))
        raise ValueError(f"parameter {path!r}: no field {head!r} here (valid: {valid})")
    child = getattr(tree, head)
    return tree._replace(**{head: set_leaf(child, rest, value) if rest else value})


def make_batch(params, variations: dict[str, Any]):
    """Return (batched params, in_axes) with ``variations[path]`` (B,) or (B, ...) stacked on the
    leaves named; every varied leaf must have the same leading size B. Other leaves are shared
    (in_axes None)."""
    sizes = {k: np.shape(v)[0] for k, v in variations.items()}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"variations have different batch sizes: {sizes}")
    axes = jax.tree.map(lambda _: None, params)
    for path, values in variations.items():
        old = get_leaf(params, path)
        if old is None:
            raise ValueError(f"parameter {path!r} is not set in this simulation")
        values = jnp.asarray(values, jnp.asarray(old).dtype)
        if values.shape[1:] != jnp.shape(old):
            raise ValueError(
                f"parameter {path!r}: expected values of shape (B, "
                f"{', '.join(map(str, jnp.shape(old)))}), got {values.shape}"
            )
        params = set_leaf(params, path, values)
        axes = set_leaf(axes, path, 0)
    return params, axes


def batched_rollout(model, params, in_axes, qpos0, checkpoint: bool = False):
    """vmap of :func:`cobrax.rollout.rollout` over the batched leaves; returns (final states,
    Log) with a leading batch axis. Not jitted here: wrap in ``jax.jit`` (the CLI and sweeps
    do)."""

    def one(p):
        return rollout(model, p, init(model, p, qpos0), checkpoint)

    return jax.vmap(one, in_axes=(in_axes,))(params)

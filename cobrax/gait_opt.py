"""Gait-parameter optimisation through the differentiable rollout (no Brax needed).

:func:`make_gait_optimizer` runs optax on bounded gait parameters (:class:`GaitBounds`) with
gradients through :func:`cobrax.rollout.rollout` (exact reverse mode) or of the Gaussian-smoothed
loss (antithetic perturbations, forward rollouts only), for losses that are jagged on small
scales, as on SCM ground. The loss is minus :func:`displacement_per_cycle`, the centre of mass's
displacement along a heading per gait cycle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cobrax import reparam
from cobrax import rollout as ro
from cobrax.gait import GaitParams
from cobrax.rollout import Model, SimParams
from cobrax.simulate import Simulation


@dataclass(frozen=True)
class GaitBounds:
    """Ranges (lo, hi) of the bounded gait parameters, degrees / Hz. A range with lo == hi fixes
    that parameter. Vector layout ``[amp_pitch, amp_yaw, phase_step, freq, offsets (n_j)]``: the
    parameter registry's gait names (:data:`NAMES`, :mod:`cobrax.reparam`), then the offsets."""

    #: registry names (scope ``gait``) of the vector's first four entries
    NAMES = ("amp_pitch", "amp_yaw", "phase_step", "freq")

    amp_pitch_deg: tuple[float, float] = (0.0, 60.0)
    amp_yaw_deg: tuple[float, float] = (0.0, 45.0)
    phase_step_deg: tuple[float, float] = (0.0, 90.0)
    freq: tuple[float, float] = (0.2, 0.6)
    offsets_deg: tuple[float, float] = (-20.0, 20.0)

    def arrays(self, n_joints: int, dtype=jnp.float32):
        """(lo, hi): (4 + n_joints,) each, in rad / Hz."""
        r = np.deg2rad
        lo = [r(self.amp_pitch_deg[0]), r(self.amp_yaw_deg[0]), r(self.phase_step_deg[0])]
        hi = [r(self.amp_pitch_deg[1]), r(self.amp_yaw_deg[1]), r(self.phase_step_deg[1])]
        lo += [self.freq[0]] + [r(self.offsets_deg[0])] * n_joints
        hi += [self.freq[1]] + [r(self.offsets_deg[1])] * n_joints
        return jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)

    def to_gait(self, base: GaitParams, a) -> GaitParams:
        """Gait with the bounded fields set from ``a`` ∈ [-1, 1]^(4+n_j) (clipped); signs, phase0,
        t_settle, t_ramp come from ``base``."""
        nj = base.signs.shape[0]
        lo, hi = self.arrays(nj, base.freq.dtype)
        x = lo + 0.5 * (jnp.clip(a, -1.0, 1.0).astype(lo.dtype) + 1.0) * (hi - lo)
        fields = {reparam.PARAMS[n].field: x[i] for i, n in enumerate(self.NAMES)}
        return base._replace(**fields, offsets=x[4:])

    def from_gait(self, g: GaitParams) -> jax.Array:
        """Inverse of :meth:`to_gait` (clipped into [-1, 1]; fixed fields map to 0)."""
        nj = g.signs.shape[0]
        lo, hi = self.arrays(nj, g.freq.dtype)
        head = jnp.stack([getattr(g, reparam.PARAMS[n].field) for n in self.NAMES])
        x = jnp.concatenate([head, g.offsets]).astype(lo.dtype)
        span = hi - lo
        a = jnp.where(span > 0, 2.0 * (x - lo) / jnp.where(span > 0, span, 1.0) - 1.0, 0.0)
        return jnp.clip(a, -1.0, 1.0)


def gait_to_yaml_dict(g: GaitParams) -> dict:
    """The ``gait:`` section (plain floats) that reproduces ``g`` with ``cobrax simulate``."""
    f = lambda x: round(float(np.asarray(x)), 6)
    return {
        "preset": None,
        "amp_pitch_deg": f(np.rad2deg(g.amp_pitch)),
        "amp_yaw_deg": f(np.rad2deg(g.amp_yaw)),
        "freq": f(g.freq),
        "phase_step_deg": f(np.rad2deg(g.phase_step)),
        "phase0_deg": f(np.rad2deg(g.phase0)),
        "signs": [f(s) for s in np.asarray(g.signs)],
        "offsets_deg": [f(o) for o in np.rad2deg(np.asarray(g.offsets))],
        "t_settle": f(g.t_settle),
        "t_ramp": f(g.t_ramp),
    }


def heading_vector(deg: float, dtype):
    """(2,) unit vector in the ground plane at ``deg`` degrees from +x."""
    h = np.deg2rad(deg)
    return jnp.asarray([np.cos(h), np.sin(h)], dtype)


class GaitOptState(NamedTuple):
    z: jax.Array  # (4 + n_j,) unbounded parameters; gait = bounds.to_gait(base, tanh(z))
    opt_state: Any
    step: jax.Array


def displacement_per_cycle(
    model: Model,
    params: SimParams,
    qpos0,
    heading_deg: float,
    t_start: float,
    checkpoint=True,
    n_cycles: float | None = None,
):
    """COM displacement (m) along the heading per gait cycle of one rollout of ``params.gait``
    (formula gait), measured from the log sample at ``t_start`` to the last log sample, or, with
    ``n_cycles``, over the first ``n_cycles`` gait cycles after ``t_start`` (end index from the
    gait frequency, clipped to the log: the rollout must be long enough for the lowest frequency).
    Dividing by the cycles actually spanned keeps gaits of different frequency comparable over
    whole cycles. Returns (value, Log)."""
    params = params._replace(table=None)
    _, log = ro.rollout(model, params, ro.init(model, params, qpos0), checkpoint)
    dt_log = model.dt * model.log_every
    i0 = min(int(round(t_start / dt_log)), model.n_log - 2)
    if n_cycles is None:
        i1 = model.n_log - 1
    else:
        i1 = i0 + jnp.round(n_cycles / (params.gait.freq * dt_log)).astype(jnp.int32)
        i1 = jnp.clip(i1, i0 + 1, model.n_log - 1)
    h = heading_vector(heading_deg, log.com.dtype)
    d = jnp.dot(log.com[i1, :2] - log.com[i0, :2], h)
    cycles = params.gait.freq * (log.t[i1] - log.t[i0])
    return d / cycles, log


def make_gait_optimizer(
    simulation: Simulation,
    bounds: GaitBounds,
    heading_deg: float,
    t_start: float,
    learning_rate: float = 0.05,
    checkpoint: bool = True,
    n_cycles: float | None = None,
    gradient: str = "analytic",
    sigma: float = 0.05,
    pairs: int = 8,
    seed: int = 0,
):
    """Pure optax loop on bounded gait parameters (docs/code-style.md §12).

    Returns ``(init, train_step, to_gait)``: ``init(gait) -> GaitOptState`` starts from a gait
    (clipped into the bounds), ``train_step(state) -> (state, metrics)`` is one adam step on
    ``loss = −displacement per cycle along the heading`` (jit it), ``to_gait(z)`` maps parameters
    back to a GaitParams; ``n_cycles`` as in :func:`displacement_per_cycle`.

    ``gradient`` picks the estimator:

    * ``"analytic"``: reverse mode through the whole rollout (``checkpoint`` rematerialises each
      log interval to bound memory). Exact for the simulated loss, but on SCM ground that loss is
      jagged on small scales (nodes entering and leaving footprints, bulldozing): forward mode
      equals central differences at step 1e-7 while differences at 1e-5 and 1e-3 give other
      values and even other signs (README, gait optimisation), so over seconds of rollout the
      exact gradient says little about the trend.
    * ``"smoothed"``: the gradient of the Gaussian-smoothed loss E[L(z + σε)], estimated with
      ``pairs`` antithetic pairs, Σ (L(z+σε) − L(z−σε)) ε / (2σ·pairs): 2·pairs + 1 forward
      rollouts in one vmapped batch, no reverse pass. σ (in the unbounded z space) sets the
      scale below which the loss's roughness is averaged out. The perturbations come from
      ``fold_in(PRNGKey(seed), step)``, so a resumed run draws the same ones. ``loss`` is
      L(z) (the centre), ``smoothed_loss`` the mean over the perturbed rollouts.
    """
    if gradient not in ("analytic", "smoothed"):
        raise ValueError(f"gradient must be 'analytic' or 'smoothed', got {gradient!r}")
    if gradient == "smoothed" and (sigma <= 0 or pairs < 1):
        raise ValueError(f"smoothed gradient needs sigma > 0 and pairs >= 1 (got {sigma}, {pairs})")
    model, params, qpos0 = simulation.model, simulation.params, simulation.qpos0
    base = params.gait
    opt = optax.adam(learning_rate)

    def to_gait(z):
        return bounds.to_gait(base, jnp.tanh(z))

    def loss_fn(z, ckpt=checkpoint):
        d, _ = displacement_per_cycle(
            model, params._replace(gait=to_gait(z)), qpos0, heading_deg, t_start, ckpt, n_cycles
        )
        return -d

    def init(gait: GaitParams) -> GaitOptState:
        z = jnp.arctanh(jnp.clip(bounds.from_gait(gait), -0.995, 0.995))
        return GaitOptState(z=z, opt_state=opt.init(z), step=jnp.zeros((), jnp.int32))

    def smoothed_value_and_grad(z, step):
        key = jax.random.fold_in(jax.random.PRNGKey(seed), step)
        eps = jax.random.normal(key, (pairs, z.shape[0]), z.dtype)
        zs = jnp.concatenate([z[None], z + sigma * eps, z - sigma * eps])
        losses = jax.vmap(lambda zz: loss_fn(zz, False))(zs)
        lp, lm = losses[1 : pairs + 1], losses[pairs + 1 :]
        diff = jnp.where(jnp.isfinite(lp - lm), lp - lm, 0.0)
        g = jnp.einsum("k,ki->i", diff, eps) / (2.0 * sigma * pairs)
        return losses[0], g, jnp.mean(losses[1:])

    def train_step(state: GaitOptState):
        if gradient == "analytic":
            loss, g = jax.value_and_grad(loss_fn)(state.z)
            extra = {}
        else:
            loss, g, sm = smoothed_value_and_grad(state.z, state.step)
            extra = {"smoothed_loss": sm}
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        updates, opt_state = opt.update(g, state.opt_state, state.z)
        z = optax.apply_updates(state.z, updates)
        metrics = {"loss": loss, "grad": g, "grad_norm": jnp.linalg.norm(g), **extra}
        return GaitOptState(z=z, opt_state=opt_state, step=state.step + 1), metrics

    return init, train_step, to_gait

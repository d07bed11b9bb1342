"""Levenberg–Marquardt on all starts at once (pure state updates), the run-level stop rules, and
the optax alternative."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cobrax.calibrate.uncertainty import confirm_band


class TrainState(NamedTuple):
    """u: (S, P) raw parameters per start; opt_state: optax state (leading axis S); step: ()
    int32 iterations done; history: (steps, S) loss before each iteration (NaN = not yet)."""

    u: jax.Array
    opt_state: Any
    step: jax.Array
    history: jax.Array


class LMState(NamedTuple):
    """Levenberg–Marquardt state per start (leading axis S in :class:`TrainState`): the last
    accepted point's raw parameters ``u`` (P,), normal matrix ``A = JᵀJ`` (P, P), ``b = Jᵀr``
    (P,) and loss ``L`` (); the damping ``lam`` () and Nielsen's rejection factor ``nu`` (); the
    step ``du`` (P,) proposed from ``u`` and its predicted loss reduction ``pred`` (); ``conv``
    () int32 1 once the start met the tolerance (it then stays at ``u``); ``reason`` () int32
    (:data:`LM_REASONS`); ``iters`` () int32 iterations the start was live; ``radius`` () the
    trust-region box half-width (≤ ``_MAX_STEP``)."""

    u: jax.Array
    A: jax.Array
    b: jax.Array
    L: jax.Array
    lam: jax.Array
    nu: jax.Array
    du: jax.Array
    pred: jax.Array
    conv: jax.Array
    reason: jax.Array
    iters: jax.Array
    radius: jax.Array


#: per-start stopping reasons of :func:`lm_update` (``LMState.reason``)
LM_REASONS = {
    0: None,
    1: "ftol: an accepted step changed the loss by <= tol (relative), actual and predicted",
    2: "gtol: the residual is orthogonal to every Jacobian column (|cos| <= tol)",
    3: "xtol: the next step is <= tol in every raw parameter (relative change of theta)",
    4: "stall: the trust region shrank 32-fold (5 net halvings by rejected or poorly "
    "predicted steps: a noise or non-smooth plateau)",
}
_LAM0 = 1e-3  # initial damping, relative to the Marquardt-scaled (unit-diagonal) normal matrix
_LAM_MAX = 1e20
_MAX_STEP = 0.5  # trust-region bound on |du_j| in raw units (a factor e^0.5 for log parameters)
# stall test: a start whose box has shrunk to this (5 net halvings by rejected steps or by accepted
# ones the model predicted badly, rho < 1/4) stops. Measured on the CPU analog of the headline fit
# with 2 mm noise: the best start reached its plateau (2.785e-6) at iteration 7 and then spent 12
# more halving the box from 0.5 down to xtol's 1e-4, every trial rejected.
_STALL_RADIUS = _MAX_STEP / 32


def lm_init(u):
    p = u.shape[-1]
    z = jnp.zeros_like(u[..., 0])
    i = jnp.zeros(u.shape[:-1], jnp.int32)
    return LMState(
        u, jnp.zeros(u.shape + (p,), u.dtype), jnp.zeros_like(u), z + jnp.inf, z + _LAM0,
        z + 2.0, jnp.zeros_like(u), z, i, i, i, z + _MAX_STEP,
    )  # fmt: skip


def lm_step(A, b, lam, max_step=_MAX_STEP):
    """The damped Gauss–Newton step in a box trust region |du_j| ≤ ``max_step`` (raw units).

    Minimises the damped model q(du) = bᵀdu + ½ duᵀ H du, H = A + λ D, D = diag A
    (+ 1e-6 tr A / P; Marquardt scaling) over the box by an active-set pass: solve without the
    box, fix every component beyond it at the bound (its sign), re-solve the free components
    with the fixed ones moved to the right-hand side, and repeat (at most P rounds; a last
    violation is clipped). Fixing a component changes the best values of the others through
    H's off-diagonal terms, which plain clipping ignores, while scaling the whole step back
    (or raising λ until it fits) shrinks the identified directions with an uninformed one:
    measured on the rigid-law test fit, where μ_s and v_crit see 10⁻⁷ of μ_d's curvature,
    λ-raising crawled (μ_d 0.0012 per step vs the 0.32 the box step takes). Safeguard: if the
    result does not decrease q (possible for an active set guessed wrong), the unboxed step
    scaled into the box is used, which always does. So the predicted reduction of the step
    taken is positive and a direction without information (A's row ≈ 0) cannot throw a
    parameter to its bound. Returns du (P,)."""
    p = b.shape[0]
    d = jnp.diag(A) + 1e-6 * jnp.trace(A) / p + jnp.finfo(A.dtype).tiny
    H = A + lam * jnp.diag(d)
    eye = jnp.eye(p, dtype=A.dtype)
    free = jnp.ones(p, bool)
    fixed = jnp.zeros_like(b)
    du = du0 = jnp.linalg.solve(H, -b)
    for _ in range(p):  # P is small and static: unrolled
        over = free & (jnp.abs(du) > max_step)
        fixed = jnp.where(over, jnp.sign(du) * max_step, fixed)
        free = free & ~over
        ff = free[:, None] & free[None, :]
        rhs = jnp.where(free, -b - H @ jnp.where(free, 0.0, fixed), 0.0)
        x = jnp.linalg.solve(jnp.where(ff, H, eye), rhs)
        du = jnp.where(free, x, fixed)
    du = jnp.clip(du, -max_step, max_step)
    scaled = du0 * jnp.minimum(1.0, max_step / jnp.maximum(jnp.max(jnp.abs(du0)), 1e-30))
    descent = b @ du + 0.5 * (du @ (H @ du)) < 0
    return jnp.where(descent, du, scaled)


@jax.jit
def lm_update(state: TrainState, r, J, tol=1e-4):
    """One pure Levenberg–Marquardt iteration for all starts from the residual r (S, N) and
    Jacobian J (S, N, P) evaluated at ``state.u`` (the points proposed last iteration).

    Per start (``jax.vmap``): the gain ratio ρ = (L_acc − L) / pred compares the actual loss
    reduction with the one the Gauss–Newton model predicted for the step taken. ρ > 0 accepts
    the point, and Nielsen's rule (1999) updates the damping, λ ← λ·max(1/3, 1 − (2ρ − 1)³),
    ν ← 2; otherwise the start returns to its accepted point with λ ← λ·ν, ν ← 2ν and the box
    radius is halved. On acceptance the radius doubles (up to 0.5) for ρ > 3/4, halves for
    ρ < 1/4 and stays otherwise (Nocedal & Wright, Alg. 4.1). The next
    step is :func:`lm_step` (Marquardt scaling, box trust region).
    Convergence (any of, with
    ``tol``): an accepted step whose actual and predicted relative loss reductions are both
    ≤ tol (ftol); every |cos| between the residual and a Jacobian column ≤ tol (gtol, MINPACK's
    scaled gradient); the next step ≤ tol in every raw parameter (xtol); the box radius, halved
    on each rejection and each poorly predicted acceptance, has fallen to 1/32 of its maximum
    (stall: the loss is at a noise or
    non-smooth plateau the Gauss–Newton model cannot see; off with tol = 0). A converged start
    stays at its accepted point (later evaluations repeat it) and its state is frozen; the
    caller's stop rule (:func:`run_should_stop`) reads ``conv`` and ``L``."""

    def one(u, lm, r, J):
        n = r.shape[0]
        tiny = jnp.finfo(r.dtype).tiny
        L = jnp.sum(r * r) / n
        live = lm.conv == 0
        first = ~jnp.isfinite(lm.L)
        rho = (lm.L - L) / jnp.where(lm.pred > 0, lm.pred, 1.0)
        rho = jnp.where(lm.pred > 0, rho, -jnp.inf)
        ok = jnp.isfinite(L) & (first | ((L < lm.L) & (rho > 0)))
        A = jnp.where(ok, J.T @ J, lm.A)
        b = jnp.where(ok, J.T @ r, lm.b)
        ua = jnp.where(ok, u, lm.u)
        La = jnp.where(ok, L, lm.L)
        shrink = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        lam = jnp.where(ok, jnp.where(first, lm.lam, lm.lam * shrink), lm.lam * lm.nu)
        lam = jnp.clip(lam, 1e-12, _LAM_MAX)
        nu = jnp.where(ok, 2.0, jnp.minimum(2.0 * lm.nu, 2.0**30))
        # trust-region radius: halved on a rejection (a step pinned at the box's corner does
        # not shrink with λ, measured: six identical rejected trials on SCM). On an acceptance
        # Nocedal & Wright's rule 4.1: a poor model fit (ρ < 1/4) halves it too, a good one
        # (ρ > 3/4) doubles it towards _MAX_STEP; a noise plateau's tiny gains (ρ ~ 0.01) then
        # shrink it towards the stall test instead of resetting it
        grow = jnp.where(rho > 0.75, 2.0, jnp.where(rho < 0.25, 0.5, 1.0))
        grow = jnp.where(first, 1.0, grow)
        radius = jnp.where(ok, jnp.minimum(grow * lm.radius, _MAX_STEP), 0.5 * lm.radius)
        du = lm_step(A, b, lam, radius)
        pred = -(2.0 * (b @ du) + du @ (A @ du)) / n
        # convergence tests
        scale = jnp.maximum(lm.L, tiny)
        ftol = ok & ~first & (lm.L - L <= tol * scale) & (lm.pred <= tol * scale)
        rr = n * La
        colsq = jnp.diag(A)
        cos = jnp.where(colsq > 0, jnp.abs(b) / jnp.sqrt(colsq * rr + tiny), 0.0)
        gtol = jnp.isfinite(La) & (jnp.max(cos) <= tol)
        xtol = jnp.isfinite(La) & (jnp.max(jnp.abs(du)) <= tol)
        stall = jnp.isfinite(La) & (radius <= _STALL_RADIUS) & (tol > 0)
        done = ftol | gtol | xtol | stall
        reason = jnp.where(
            ftol, 1, jnp.where(gtol, 2, jnp.where(xtol, 3, jnp.where(stall, 4, 0)))
        ).astype(jnp.int32)
        du = jnp.where(done, 0.0, du)
        new = LMState(
            ua, A, b, La, lam, nu, du, jnp.where(done, 0.0, pred), done.astype(jnp.int32),
            reason, lm.iters + 1, radius,
        )  # fmt: skip
        new = jax.tree.map(lambda a, o: jnp.where(live, a, o), new, lm)
        return new.u + new.du, new, L

    u, lm, L = jax.vmap(one)(state.u, state.opt_state, r, J)
    history = state.history.at[state.step].set(L)
    return TrainState(u, lm, state.step + 1, history)


#: run-level stop rules of :func:`calibrate` (``stop=``)
STOP_RULES = ("all", "best", "settled")
#: ``stop="settled"``: the run stops once the lowest loss found has improved by less than
#: SETTLE_CHI2 units of χ² over the last SETTLE_WINDOW iterations
SETTLE_WINDOW = 3
SETTLE_CHI2 = 1.0


def run_should_stop(
    conv, L, rule: str = "all", basin_ratio: float = 2.0, confirm: float = 0.1,
    dof: int | None = None,
) -> str | None:  # fmt: skip
    """The run-level stop decision of the LM loop from the per-start convergence flags ``conv``
    (S,) (``LMState.conv``, non-zero = converged and frozen) and accepted-point losses ``L`` (S,)
    (``LMState.L``; NaN/±inf count as the worst loss, +inf).

    ``"converged"`` when every start has converged (either rule). With ``rule="best"`` also
    ``"best_converged"`` when the lowest loss L_b is finite, a start with that loss has
    converged, and no start still moving has (1 + ``confirm``)·L_b ≤ L < ``basin_ratio``·L_b.
    A moving start in that band could still overtake the best, so the run waits for it (or for
    its convergence). One at or beyond ``basin_ratio``·L_b is in a worse basin and not worth
    more iterations. One within ``confirm`` of L_b has reached the best's loss, within the
    tolerance that :func:`convergence` counts as confirming it: given the residual ``dof``, also
    within Δχ² = dof·ΔL/L_b ≤ 4 (``DELTA_CHI2_2SIGMA``; 10 % alone is 44 units at the headline's
    441 dof, a statistically different point). Measured on the CPU analog of the headline fit
    with 2 mm noise: the best start stalled at iteration 12, and the second crept on at +2 % of
    its loss until the budget ran out. Otherwise None (go on). Pure, host-side (numpy)."""
    conv = np.asarray(conv) != 0
    if conv.size and bool(np.all(conv)):
        return "converged"
    if rule != "best" or not conv.any():
        return None
    L = np.asarray(L, np.float64)
    L = np.where(np.isfinite(L), L, np.inf)
    lb = float(np.min(L))
    if not math.isfinite(lb) or not bool(np.any(conv & (L == lb))):
        return None
    Lm = L[~conv]
    confirm = confirm_band(confirm, dof)
    if bool(np.any((Lm >= (1.0 + confirm) * lb) & (Lm < basin_ratio * lb))):
        return None
    return "best_converged"


def is_settled(history, n_done: int, dof: int, pred_best: float | None = None,
             window: int = SETTLE_WINDOW, chi2: float = SETTLE_CHI2) -> str | None:  # fmt: skip
    """The ``stop="settled"`` test: ``"settled"`` when the lowest loss evaluated so far has
    fallen by less than ``chi2`` units of χ² over the last ``window`` iterations and the
    Gauss–Newton model no longer promises that much either (``pred_best``: the predicted loss
    reduction of the best start's pending step, ``LMState.pred``; None skips that test), else
    None. Without the second test a run of rejected trials looks settled: measured on the
    float64 CPU analog, three rejections after iteration 1 stopped it 29 χ² units above the
    truth's loss.

    ``history`` (steps, S): the loss of every start at each evaluation (NaN = not yet); with LM
    an accepted point is the lowest loss its start has seen, so the running minimum over
    ``history[:n_done]`` is the best accepted loss L_b. With σ² ≈ N L_b / dof (the residual
    variance the report estimates) a fall ΔL is Δχ² = N ΔL / σ² = dof ΔL / L_b: less than one
    unit means the best fit moved by less than 1σ of any one parameter combination's profile
    (the data cannot tell the points apart), so more iterations spend time on changes inside
    the reported intervals. Measured on the headline fit (H100, 32 starts, 743
    residuals of the 30 Hz recording then resampled onto the 50 Hz log, 2 mm noise; now 450
    fitted as recorded): the best loss fell 2.63 → 2.48e-6 m² and then by Δχ² < 1 over
    iterations 5-8 (run A) and 2-11 (run B). Noise-free fits (L_b → rounding) keep falling by
    many units per iteration and do not stop by it. Pure, host-side (numpy)."""
    if n_done <= window:
        return None
    h = np.asarray(history, np.float64)[:n_done]
    h = np.where(np.isfinite(h), h, np.inf)
    run = np.minimum.accumulate(h.min(1))
    lb, old = float(run[-1]), float(run[-1 - window])
    if not (math.isfinite(lb) and lb > 0 and math.isfinite(old)):
        return None
    if pred_best is not None and not (float(pred_best) * dof / lb < chi2):
        return None
    return "settled" if (old - lb) * dof / lb < chi2 else None


def make_optimizer(name: str, lr: float) -> optax.GradientTransformation | None:
    if name in ("lm", "gauss-newton"):
        return None
    makers = {"adam": optax.adam, "sgd": optax.sgd, "adamw": optax.adamw, "lion": optax.lion}
    if name not in makers:
        raise ValueError(f"unknown optimizer {name!r}; expected one of {sorted(makers)}")
    return makers[name](lr)


def make_update(opt):
    @jax.jit
    def update(state: TrainState, loss, grads):
        """One pure optax step for all starts: (state, loss (S,), grads (S, P)) → state."""
        upd, opt_state = jax.vmap(opt.update)(grads, state.opt_state, state.u)
        u = jax.vmap(optax.apply_updates)(state.u, upd)
        history = state.history.at[state.step].set(loss)
        return TrainState(u, opt_state, state.step + 1, history)

    return update

"""Calibrate ground / soil parameters by gradient against recorded head trajectories (docs/model.md
§8).

Problem. For targets i = 1..T (one simulation config + one recording each, e.g. several gaits or
frequencies fitted jointly) and parameters θ (P,) (:mod:`cobrax.reparam` names), the residual is

    r_i(θ) = √w_i · (A_i(θ) s_i(θ) − y_i)[:, comps]          (M_i, |comps|)

with y_i (M_i, 3) the recorded head positions inside the fitted window, as recorded, s_i(θ)
(M_i, 3) the simulated ones at the same times (the simulation's log interpolated linearly, so the
residuals' noise stays independent: :class:`Target`) and A_i(θ) the best rigid transform
of the simulation into the recording's unknown start frame (:func:`cobrax.align.align_jax`, yaw
by default), recomputed inside the loss so gradients see it. The loss is the pooled mean square
L(θ) = Σ_i ‖r_i‖² / N, N = Σ_i M_i·|comps|.

Optimisation. θ = g(u) by a bounded reparameterisation (log for moduli, sigmoid for n, φ, μ);
Levenberg–Marquardt (``optimizer="lm"``, default) or optax (adam, ...) runs on u for S starts at
once (``jax.vmap`` over the starts axis). LM (:func:`lm_update`) accepts a point by the gain
ratio ρ = actual / predicted loss reduction and updates its damping by Nielsen's rule, bounds
each step by a box trust region (|Δu_j| ≤ 0.5, active-set solution, :func:`lm_step`),
stops a start once it meets ``tol`` (relative loss change, scaled gradient or step); the run ends
when every optimised start has converged (``stop="all"``), or with ``stop="best"`` as soon as the
lowest-loss start has converged and every start still moving is either at least ``basin_ratio``
times worse or within 10 % and Δχ² ≤ 4 of its loss (:func:`run_should_stop`), or after
``steps`` iterations (``stop_reason`` and ``iterations`` in the report); ``stop="settled"`` adds
a noise-level test: stop once the lowest loss has fallen by less than one unit of χ²
(N ΔL / σ²) over the last 3 iterations and the best start's next step predicts less than that
too (:func:`is_settled`).
All starts run in one vmapped program, so an iteration costs the same however many are still
moving: the ``"best"`` rule stops paying for starts in worse basins.
The loop is pure: ``state = TrainState(u, opt_state, step)``, one jitted evaluation of all starts
and one jitted optax update per iteration. Gradients:

* ``grad="forward"`` (default; cheapest for P ≲ 10): the residual Jacobian ∂r/∂u (N, P) by
  forward mode through a single ``lax.scan`` over integrator steps; memory is independent of the
  horizon, and ∇L = 2 Jᵀr / N. The same compiled function gives the Gauss–Newton matrix at the end.
* ``grad="reverse"``: ``jax.value_and_grad`` through
  ``cobrax.rollout.rollout(checkpoint=True)``, which rematerialises each log interval
  (``jax.checkpoint``), so memory grows with the number of log samples, not steps: the choice
  for many parameters or long horizons. The final Jacobian is then one forward-mode evaluation.
* ``jacobian="secant"``: the LM's J (and ``grad="forward"``'s gradient) by central differences
  instead of tangents; see the caveat below for when.

Uncertainty (Laplace / Gauss–Newton). At the best start, J = ∂r/∂log θ (N, P) and
σ² = ‖r‖² / (N − P − T·n_align) (n_align = 4 for yaw, 6 for se3: the alignment is profiled out,
and by variable projection the Jacobian of the profiled residual gives θ's marginal covariance).
Cov(log θ) = σ² (JᵀJ)⁻¹. The reported 2σ interval is this Laplace one (``interval="laplace"``)
or the profile-likelihood one (``interval="profile"``, :func:`profile_intervals`: Δχ² = 4 with the
other parameters re-optimised, following a curved valley) or the parametric bootstrap's
(``interval="bootstrap"``, :mod:`cobrax.calibrate.bootstrap`: the fit repeated on recordings
synthesised at the estimate, for losses too rough at the interval's scale for either), widened to
every start whose loss is
within Δχ² = N ΔL / σ² ≤ 4 of the best (:func:`multistart_interval`). A parameter is identifiable
iff that interval is finite and ``ident_factor`` (10) times narrower than its prior range (a logit
parameter's bounds; a log one's initial-guess range, in log θ) and it loads on no numerically
degenerate Fisher direction (eigenvalue of JᵀJ below ``rel_threshold · λ_max``). The Fisher
eigen-directions that are degenerate or have √(σ²/λ_k) > ``max_sigma_log`` are reported with
their parameter combinations (docs/calibration.md §6–7).

Caveat (measured): the tangent is exact on the current branch of every discrete event, and a
long contact-rich rollout has many. The compliant law's stick/slip switch makes its loss
piecewise smooth with many small jumps (a central FD of ∂r/∂log k_t with step 1e-4 is 60× the
AD value at k_t = 4000). SCM over seconds does the same: on the headline problem (Gait 1 on
seed sand, float64, along the line from a fit to the truth) the tangent matches a central FD at
step 1e-6 to 2e-7, but steps of 1e-4 already jump (47× the tangent at 2 s), and at the scale
of the fit (0.1 raw units) the slope is 2.8× the tangent at 2 s and 1/13 of it, with the
opposite sign of dL/dt, at 5 s. Gauss–Newton on tangents then stalls far from the minimum and
its σ's come out too small (the H200 headline: 21 χ² units above the truth's loss,
the truth outside the 2σ intervals of φ and k). ``jacobian="secant"`` takes the Jacobian by
central differences at ``secant_step`` (0.05 raw units: 5 % in a log parameter) from 2P + 1
forward rollouts per start instead: the slope at the scale the fit moves on. On the rigid law
(C1 along trajectories) and short horizons the two agree (measured on the 1.2 s test problem
at h = 1e-3: within 1e-4 of each column's norm); the difference formula is tested on analytic
residuals.
``jacobian="onesided"`` takes the LM's slope from one-sided differences (P + 1 rollouts per
start, 6 against 11 for the five soil parameters: O(h) bias in each column) and the reported
covariance from central differences at the best start (the backward difference at the end, one
more evaluation of the kept starts, averaged with the forward one). Measured on the 2 s CPU
analog of the headline: half the iteration (21 s against 38 s), but two of four starts
stalled and the fit settled 1.1 χ² units above the truth's loss, where ``secant`` reached the
minimum; so ``auto`` keeps ``secant``.

Global search (``search="cmaes"``, :mod:`cobrax.calibrate.search`, docs/calibration.md §12). On
SCM ground a precise recording (servo telemetry, mocap) makes the loss a narrow V dented at
every scale the Jacobians see, and the LM stops in the first dent whatever its start (the 5 s
servo headline: about 2,000 χ² units above the truth's loss from 256 starts). CMA-ES over the
raw parameters, its population the ``starts`` evaluated as one batch of forward rollouts a
generation, goes past the dents; the LM then polishes the ``keep`` lowest points it found
(measured: below the truth's loss, K_φ / n / φ / k within 0.35 %, c 9.2 %). With
``interval="bootstrap"`` each replicate repeats the search.

Checkpoints. With ``out_dir``, ``DIR/checkpoints/`` holds orbax checkpoints of the training state
(u, optax state, step, loss history) every ``checkpoint_every`` iterations and
``DIR/checkpoints/run_config.json`` beside them (everything needed to rebuild the run: parameter
names, settings, per-target config and recording). ``resume=True`` restores the last checkpoint,
checks that the run config is the same, and continues; because every iteration is a
deterministic function of the state, the answer equals that of an uninterrupted run.

Other observations (docs/calibration.md §10): poses of several links (:class:`LinkTarget`), servo
telemetry (:class:`ServoTarget`: joint angle and torque k_t·I) and a post-run terrain scan on SCM
(:class:`ScanTarget`: the final height field) are targets too, each a residual block beside the
head's (:func:`cobrax.calibrate.programs.block_residual`); the targets of one simulation share
one rollout, and with a noise σ per source every block is whitened (√w/σ).
"""

from cobrax.calibrate.bootstrap import bootstrap_interval, refit, replicate_ys
from cobrax.calibrate.fit import calibrate
from cobrax.calibrate.lm import LM_REASONS, STOP_RULES, TrainState
from cobrax.calibrate.programs import (
    JACOBIANS,
    SECANT_STEP,
    head_positions,
    secant_jacobian,
    synthetic_recording,
)
from cobrax.calibrate.report import CalibrationResult
from cobrax.calibrate.search import SEARCH_METHODS, cmaes_search
from cobrax.calibrate.targets import (
    LinkTarget,
    ScanTarget,
    ServoTarget,
    Target,
    prepare,
    prepare_link_target,
    prepare_scan_target,
    prepare_servo_target,
    prepare_target,
    sample_times,
)
from cobrax.calibrate.uncertainty import (
    IDENT_FACTOR,
    INTERVAL_METHODS,
    convergence,
    identifiability,
    interval_identifiable,
    multistart_interval,
    prior_range,
    profile_intervals,
    residual_dof,
)

__all__ = [
    "Target",
    "LinkTarget",
    "ServoTarget",
    "ScanTarget",
    "prepare",
    "prepare_link_target",
    "prepare_servo_target",
    "prepare_scan_target",
    "TrainState",
    "CalibrationResult",
    "prepare_target",
    "calibrate",
    "head_positions",
    "sample_times",
    "identifiability",
    "secant_jacobian",
    "synthetic_recording",
    "convergence",
    "multistart_interval",
    "residual_dof",
    "profile_intervals",
    "bootstrap_interval",
    "refit",
    "replicate_ys",
    "interval_identifiable",
    "prior_range",
    "INTERVAL_METHODS",
    "IDENT_FACTOR",
    "JACOBIANS",
    "SECANT_STEP",
    "SEARCH_METHODS",
    "cmaes_search",
    "STOP_RULES",
    "LM_REASONS",
]

"""``calibrate``: the whole fit, from targets to a :class:`CalibrationResult`."""

from __future__ import annotations

import math
import numbers
import os
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cobrax import io
from cobrax.calibrate.bootstrap import (
    bootstrap_interval,
    compile_replicates,
    refit,
    replicate_data,
    replicate_ys,
)
from cobrax.calibrate.lm import (
    STOP_RULES,
    TrainState,
    is_settled,
    lm_init,
    lm_update,
    make_optimizer,
    make_update,
    run_should_stop,
)
from cobrax.calibrate.programs import (
    COMPILE_AHEAD,
    JACOBIANS,
    SECANT_STEP,
    compiled_for,
    compiled_programs,
    target_data,
)
from cobrax.calibrate.report import (
    PRUNING_NOTE,
    SCREENING_NOTE,
    SEARCH_NOTE,
    CalibrationResult,
    build_report,
    check_estimate,
    fitted_positions,
    noise_check,
    plot_fit,
    position_rmse,
    source_report,
    stop_report,
    timing_report,
)
from cobrax.calibrate.search import SEARCH_METHODS, cmaes_search, cmaes_search_rows, run_digest
from cobrax.calibrate.state import (
    bootstrap_paths,
    check_resume,
    checkpoint_manager,
    choose_pruning,
    dropped_history,
    latest_step,
    make_run_config,
    restored_pruning,
    run_config_path,
    screen_starts,
    search_log_path,
    take_rows,
    take_starts,
    to_host,
)
from cobrax.calibrate.targets import COMPONENTS, N_ALIGN, as_targets, check_sigmas
from cobrax.calibrate.uncertainty import (
    IDENT_FACTOR,
    convergence,
    estimate,
    interval_for,
    interval_method_check,
    prior_range,
    residual_dof,
)
from cobrax.reparam import resolve

#: the report's note on SCM ground when the interval is not the bootstrap's
ROUGH_LOSS_NOTE = (
    "SCM ground: the loss over seconds of contact is rough at the scale of the 2-sigma "
    "interval, and the Laplace and profile intervals undercover there (measured: 30-40 % "
    "instead of 95 % on the CPU coverage problem, docs/calibration.md 'Coverage of the "
    "intervals'), so 'identifiable' may be wrong; --interval bootstrap "
    "(interval='bootstrap', what the default 'auto' runs on SCM) repeats the fit on "
    "synthesised replicates and held the truth at its nominal rate"
)


def calibrate(
    targets,
    param_names,
    *,
    starts: int = 4,
    keep: int | None = None,
    prune_to: int | None = None,
    prune_after: int = 3,
    steps: int = 100,
    tol: float = 1e-4,
    stop: str = "all",
    basin_ratio: float = 2.0,
    lr: float = 0.05,
    seed: int = 0,
    optimizer: str = "lm",
    align_mode: str = "yaw",
    components: str = "xyz",
    grad: str = "forward",
    jacobian: str = "auto",
    secant_step: float = SECANT_STEP,
    search: str = "none",
    search_generations: int = 40,
    search_sigma: float = 0.25,
    search_patience: int = 15,
    init: np.ndarray | None = None,
    init_ranges: dict[str, tuple[float, float]] | None = None,
    init_spread: float = 3.0,
    include_nominal: bool = True,
    rel_threshold: float = 1e-4,
    max_sigma_log: float = 1.0,
    interval: str = "auto",
    ident_factor: float = IDENT_FACTOR,
    profile_steps: int = 20,
    bootstrap: int = 32,
    bootstrap_starts: str = "fit",
    out_dir: str | None = None,
    resume: bool = False,
    checkpoint_every: int = 10,
    max_steps_this_run: int | None = None,
    progress: bool = True,
    plot: bool = True,
) -> CalibrationResult | None:
    """Fit ``param_names`` to the targets; see the module docstring for the maths.

    Args:
        targets: list of :class:`Target` (or :class:`LinkTarget`, :class:`ServoTarget`,
            :class:`ScanTarget`: docs/calibration.md §10; reordered so that the targets of one
            simulation are together, and evaluated by one rollout), or of
            ``(Simulation, recording[, prepare_kwargs])`` (prepared with :func:`prepare_target`).
            With a noise σ on any target every one needs it, and each block is whitened. All
            must use the same terrain model; each target's base parameters (gait, other ground
            params) come from its own config.
        param_names: list or comma-separated string of :mod:`cobrax.reparam` names.
        starts: multi-start size: initial guesses drawn (vmapped).
        keep: screen the starts first: evaluate the loss at every initial guess (forward
            rollouts only, no tangents: ~1/(P+1) of an LM iteration) and optimise only the
            ``keep`` lowest (None: all ``starts``). The screening is saved beside the
            checkpoints, so a resumed run keeps the same starts. With ``search``: how many of
            the search's lowest points the local fit starts from (None: min(starts, 4)).
        search: ``"none"`` (default) or ``"cmaes"``: a global search before the local fit
            (:mod:`cobrax.calibrate.search`): CMA-ES in the raw coordinates with a population of
            ``starts``, its mean at the first initial guess (the nominal values by default), its
            per-coordinate spread ``search_sigma`` × the width of the initial-guess range, for
            at most ``search_generations`` generations (each one batch of forward rollouts; it
            ends earlier when the lowest loss has fallen by less than one χ² unit over
            ``search_patience`` generations); the ``keep`` lowest points it evaluated are the
            local fit's starts. For a loss dented at every scale a Jacobian sees (SCM ground
            with precise data, docs/calibration.md §12), where multi-start LM stops in the first
            dent. Saved generation by generation: ``resume`` replays it.
        prune_to, prune_after: LM only: after ``prune_after`` iterations go on with only the
            ``prune_to`` optimised starts of lowest accepted loss (None: no pruning; must be
            fewer than the optimised starts). Their Jacobian program is compiled in the
            background during the first iterations; the choice is saved beside the checkpoints
            (``pruning.json``), so a resumed run keeps the same starts. The report's
            per-start arrays then refer to the pruned starts, and ``report["pruning"]`` lists
            every optimised start's losses up to the pruning.
        steps: most optimiser iterations.  lr: step (optax optimizers).
        tol: Levenberg–Marquardt convergence tolerance (:func:`lm_update`: relative loss
            change of an accepted step, |cos| of the residual with each Jacobian column, largest
            raw step). A start that meets it stops moving; the run stops early by ``stop``,
            else after ``steps`` (``report["stop_reason"] == "max_steps"``). 0 disables the
            test. The optax optimizers ignore it.
        stop: the run-level stop rule (LM only; :func:`run_should_stop`). ``"all"``: stop when
            every optimised start has converged (``stop_reason == "converged"``). ``"best"``:
            also stop as soon as the start with the lowest accepted loss (NaN/inf worst) has
            converged and every start still moving has a loss ≥ ``basin_ratio`` × the best's
            or within 10 % and Δχ² ≤ 4 of it (it then confirms the best) (``"best_converged"``;
            ``"converged"`` when all have): a moving start between the two could still overtake
            the best, so the run waits for it. The still-moving
            starts are then reported at their last accepted points (their pending proposals
            are not evaluated). Every start costs the same per iteration (one vmapped program),
            so ``"best"`` stops paying for starts in worse basins; the best estimate is the same
            as with ``"all"`` unless a worse start would later have overtaken it. The optax
            optimizers have no per-start convergence: ``"best"`` is a ValueError there.
            ``"settled"``: ``"best"``'s rules, and also stop when the lowest loss has fallen by
            less than one unit of χ² (N ΔL / σ²) over the last 3 iterations and the best start's
            next step predicts less than that too (:func:`is_settled`;
            ``"settled"``): the fit is converged at the noise level, its remaining moves inside
            the reported intervals. Starts then end at their accepted points.
        basin_ratio: the factor of ``stop="best"`` (a finite number > 1; on the mean-square
            loss, so 2 is √2 in RMSE).
        seed: draws the initial guesses (start 0 is the configs' nominal values when
            ``include_nominal``).  init: (S, P) explicit physical initial guesses instead.
        init_ranges, init_spread: see :meth:`cobrax.reparam.ParamSet.sample`.
        optimizer: optax ``adam`` | ``adamw`` | ``sgd`` | ``lion``, or ``lm`` (Levenberg–Marquardt
            on the residual Jacobian, :func:`lm_update`; ``lr`` unused; converges in far fewer
            iterations for small P).  align_mode: ``yaw`` | ``se3``.
        components: ``xyz`` or ``xy`` (head coordinates in the residual).
        grad: ``forward`` | ``reverse`` (module docstring).
        jacobian: how the LM (and ``grad="forward"``) gets ∂r/∂u: ``tangent`` (forward-mode
            AD, exact on the current contact branch) or ``secant`` (central differences at
            ``secant_step`` raw units, 2P + 1 forward rollouts per start: the slope over that
            scale, for long horizons where the tangent describes small-scale roughness, not
            the loss; module docstring) or ``onesided`` (the LM on one-sided differences,
            P + 1 rollouts per start; the reported covariance still from central differences,
            at the cost of one more evaluation). ``auto`` (default): ``secant`` on SCM ground,
            ``tangent`` on rigid and compliant ground (the report's ``settings.jacobian``
            says which ran).  secant_step: that step (> 0; 0.05 is 5 % in a log parameter).
        rel_threshold, max_sigma_log: the Fisher analysis' thresholds (:func:`identifiability`).
        interval: the reported 2σ interval, ``"laplace"`` (σ² (JᵀJ)⁻¹ at the best start) or
            ``"profile"`` (profile likelihood, Δχ² = 4, at most ``profile_steps`` rounds of
            batched Jacobian evaluations with the LM's compiled program; follows a curved
            valley), or ``"bootstrap"`` (the parametric bootstrap, :mod:`cobrax.calibrate.
            bootstrap`: the fit repeated by the same LM and Jacobian on ``bootstrap``
            recordings synthesised at the estimate with noise of the fitted size, from
            ``bootstrap_starts``, at most ``steps`` iterations, all in one batch; for a loss too
            rough at the interval's scale for the other two, docs/calibration.md §6), each widened
            by the starts within Δχ² ≤ 4 (:func:`estimate`). ``"auto"`` (default): the
            bootstrap on SCM ground with the LM (where the other two undercover), the Laplace
            interval otherwise (:func:`~cobrax.calibrate.uncertainty.interval_for`; the report's
            ``uncertainty.interval_method`` says which ran).
        bootstrap: replicates of ``interval="bootstrap"`` (an integer >= 3; drawn from
            ``seed``).
        bootstrap_starts: each replicate's initial guess: ``"fit"`` (replicate b from the fit's
            optimised start b mod their number: the procedure's own start distribution, one
            start per replicate; with ``search``, replicate b first repeats the search on its own
            data, seed ``seed + 1 + b``, all replicates' populations in one batch, and starts
            from its lowest point) or ``"best"`` (every replicate from the best start's guess:
            cheaper to converge, but on a rough loss the replicates then stop in the same dents
            and undercover, docs/calibration.md "Coverage of the intervals").
        ident_factor: a parameter is identifiable iff its interval is finite and this many
            times narrower than its prior range (:func:`~cobrax.calibrate.uncertainty.prior_range`:
            a logit parameter's bounds; a log one's initial-guess range, in log θ).
        out_dir: where checkpoints, ``calibration.json`` and ``fit.png`` go (None: nothing written).
        resume: continue from ``out_dir``'s last checkpoint (must have the same run config).
        checkpoint_every: iterations between checkpoints.
        max_steps_this_run: stop after this many iterations in this call (a checkpoint is saved;
            returns None unless all ``steps`` are done or the ``stop`` rule is met) — for
            time-limited jobs and tests.
        progress: tqdm bar with the best loss.  plot: write ``fit.png``.

    Returns:
        :class:`CalibrationResult`, or None when stopped by ``max_steps_this_run`` before the
        run finished (all ``steps`` done or the ``stop`` rule met).

    Everything is validated before any work and before anything is written: ValueError for
    bad names/arguments, RecordingError for bad recordings or quality rejections.
    """
    t_wall = time.perf_counter()
    if keep is None:
        keep = min(starts, 4) if search != "none" else starts
    interval_method_check(interval, allow_auto=True)
    if not (isinstance(ident_factor, numbers.Real) and ident_factor > 0):
        raise ValueError(f"ident_factor must be a number > 0, got {ident_factor!r}")
    if not (isinstance(profile_steps, (int, np.integer)) and profile_steps >= 1):
        raise ValueError(f"profile_steps must be an integer >= 1, got {profile_steps!r}")
    if not (isinstance(bootstrap, (int, np.integer)) and bootstrap >= 3):
        raise ValueError(f"bootstrap must be an integer >= 3, got {bootstrap!r}")
    if bootstrap_starts not in ("fit", "best"):
        raise ValueError(f"bootstrap_starts must be 'fit' or 'best', got {bootstrap_starts!r}")
    if interval == "bootstrap" and optimizer != "lm":
        raise ValueError("interval='bootstrap' refits by Levenberg–Marquardt: use optimizer='lm'")
    opt = _check_arguments(
        starts=starts, keep=keep, steps=steps, checkpoint_every=checkpoint_every,
        prune_to=prune_to, prune_after=prune_after, stop=stop, basin_ratio=basin_ratio,
        optimizer=optimizer, lr=lr, tol=tol, align_mode=align_mode, components=components,
        grad=grad, jacobian=jacobian, secant_step=secant_step,
        max_steps_this_run=max_steps_this_run, search=search,
        search_generations=search_generations, search_sigma=search_sigma,
        search_patience=search_patience,
    )  # fmt: skip
    targets = as_targets(targets)
    whiten = check_sigmas(targets)
    model, pset = _parameters(targets, param_names)
    interval = interval_for(interval, model, optimizer)
    if jacobian == "auto":
        jacobian = "secant" if model == "scm" else "tangent"
    theta0 = _initial_guesses(
        pset, pset.get(targets[0].simulation.params), starts, init, seed, init_ranges,
        init_spread, include_nominal,
    )  # fmt: skip
    u0 = pset.to_raw(theta0)
    settings = dict(
        starts=int(starts), keep=int(keep), steps=int(steps), tol=float(tol), stop=stop,
        prune_to=None if prune_to is None else int(prune_to),
        prune_after=None if prune_to is None else int(prune_after),
        basin_ratio=float(basin_ratio), lr=float(lr), seed=int(seed),
        optimizer=optimizer,
        align_mode=align_mode, components=components, grad=grad, jacobian=jacobian,
        secant_step=float(secant_step), init_spread=float(init_spread),
        **(
            dict(search=search, search_generations=int(search_generations),
                 search_sigma=float(search_sigma), search_patience=int(search_patience))
            if search != "none" else {}
        ),
        include_nominal=bool(include_nominal), init_ranges=init_ranges,
        theta0=theta0.tolist(),
    )  # fmt: skip
    run_cfg = make_run_config(targets, pset, settings)
    restored = out_dir is not None and check_resume(out_dir, resume, run_cfg)
    # the saved choice of the pruned starts: restored here if the last checkpoint came after it
    # (the run then needs no program for the unpruned starts), else made at the pruning
    pruning = restored_pruning(out_dir, prune_to, latest_step(out_dir)) if restored else None

    n_resid = sum(t.n_resid(len(COMPONENTS[components])) for t in targets)
    n_nuisance = sum(t.n_nuisance(align_mode) for t in targets)
    dof = residual_dof(n_resid, len(pset.names), n_nuisance)

    # ---- programs, screening or search, the initial (or restored) state
    dtype = targets[0].simulation.model.link_mass.dtype  # the simulation's float type
    data = target_data(targets, dtype, whiten)
    loss_grad, jac, loss_only = compiled_programs(
        targets, pset, align_mode, COMPONENTS[components], grad, jacobian
    )
    h = jnp.asarray(secant_step, dtype)
    update = make_update(opt) if opt is not None else None
    screening = None
    jac_run = jac
    t_screen = t_wait = None
    compiled_ahead = False
    search_report = search_box = None
    narrowed = search != "none" or keep < starts  # the LM starts from fewer points
    ahead = None
    if narrowed and update is None and pruning is None:
        # the LM's program compiles while the search or the screening runs
        ahead = COMPILE_AHEAD.submit(compiled_for, jac, (keep, u0.shape[1]), dtype, data)

    boot_search = search != "none" and bootstrap_starts == "fit"  # replicates repeat the search

    def submit_boot():  # the bootstrap's replicate programs, compiled in the background
        return COMPILE_AHEAD.submit(compile_replicates, jac, loss_only if boot_search else None,
                                    data, bootstrap, u0.shape[1], starts, dtype)  # fmt: skip

    # ... after the LM's: they compile while the fit runs (not in a run cut into pieces, which
    # may end before its bootstrap)
    boot_ahead = submit_boot() if interval == "bootstrap" and max_steps_this_run is None else None
    t0 = time.perf_counter()
    if search != "none":  # from the first initial guess; the bootstrap's searches start alike
        search_box = _search_box(pset, theta0[0], init_ranges, init_spread, search_sigma)
        u0, search_report = _search(
            loss_only, data, dtype, search_box, starts, search_generations, keep, dof,
            search_patience, seed, out_dir, resume, run_cfg, progress,
        )  # fmt: skip
        theta0 = pset.physical_host(u0)
    elif narrowed:
        if progress:
            from cobrax.console import say

            say(f"compiling the loss and screening {starts} starts for the {keep} best...")
        screening = screen_starts(loss_only, u0, data, dtype, keep, out_dir, restored)
        kept = np.asarray(screening["kept"])
        theta0, u0 = theta0[kept], u0[kept]
    if narrowed:
        t_screen = time.perf_counter() - t0
        if ahead is not None:
            jac_run = ahead.result()
            compiled_ahead = True
        t_wait = time.perf_counter() - t0 - t_screen
    u = jnp.asarray(u0, dtype)
    state = TrainState(
        u,
        jax.vmap(opt.init)(u) if opt is not None else lm_init(u),
        jnp.asarray(0, jnp.int32),
        jnp.full((steps, keep), jnp.nan, dtype),
    )
    mngr = None
    if out_dir is not None:
        import orbax.checkpoint as ocp

        mngr = checkpoint_manager(out_dir)
        io.write_json(run_config_path(out_dir), run_cfg)
        if restored:
            if pruning is not None:  # checkpointed after the pruning: the pruned shapes
                state = take_starts(state, pruning["kept"])
                theta0 = theta0[np.asarray(pruning["kept"])]
                jac_run = jac
            abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, to_host(state))
            state = mngr.restore(mngr.latest_step(), args=ocp.args.StandardRestore(abstract))
            state = TrainState(*jax.tree.map(jnp.asarray, tuple(state)))

    # ---- the iterations
    done0 = int(state.step)
    end = steps if max_steps_this_run is None else min(steps, done0 + max_steps_this_run)
    bar = None
    if progress and end > done0:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, initial=done0, desc="calibrate", unit="it", dynamic_ncols=True)
        if not compiled_ahead:  # the first iteration compiles the program: say so, not 0 %
            bar.set_postfix_str("compiling the first iteration...", refresh=True)
    t_iter = []
    last = None  # (u, r, J, flags) of the last LM evaluation
    # (r, J, flags) at each start's accepted point and whether this process evaluated it there:
    # the final report then needs no second evaluation of points it has already seen
    acc, known = None, np.zeros(state.u.shape[0], bool)

    def run_stop(st):  # the stop rule's reason, or None to go on (optax: never early)
        if update is not None:
            return None
        rule = "best" if stop == "settled" else stop
        why = run_should_stop(st.opt_state.conv, st.opt_state.L, rule, basin_ratio, dof=dof)
        if why is None and stop == "settled":
            L = np.asarray(st.opt_state.L, np.float64)
            b = int(np.argmin(np.where(np.isfinite(L), L, np.inf)))
            hist = np.asarray(st.history, np.float64)
            if pruning is not None:  # the pruned starts' losses count for the running best
                hist = np.concatenate([hist, dropped_history(pruning, hist.shape[0])], 1)
            why = is_settled(hist, int(st.step), dof, np.asarray(st.opt_state.pred)[b])
        return why

    # n_full: the iterations run at the unpruned size (0: resumed after the pruning)
    ahead_prune, t_prune_wait, n_full = None, None, (None if pruning is None else 0)
    if prune_to is not None and pruning is None:  # compile the pruned starts' Jacobian now
        ahead_prune = COMPILE_AHEAD.submit(compiled_for, jac, (prune_to, u0.shape[1]), dtype, data)

    it = done0
    stop_reason = run_stop(state)
    stop_now = stop_reason is not None
    while it < end and not stop_now:
        t_it = time.perf_counter()
        if update is None:
            u_eval = state.u
            r, J, fl = jac_run(u_eval, data, h)
            state = lm_update(state, r, J, tol)
            last = (u_eval, r, J, fl)
            took = np.all(np.asarray(state.opt_state.u) == np.asarray(u_eval), axis=1)
            acc = last[1:] if acc is None else take_rows(took, last[1:], acc)
            known |= took
        else:
            loss, g = loss_grad(state.u, data, h)
            state = update(state, loss, g)
        jax.block_until_ready(state.u)
        t_iter.append(time.perf_counter() - t_it)
        it += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(jnp.nanmin(state.history[it - 1])):.4e}")
        stop_reason = run_stop(state)
        stop_now = stop_reason is not None
        if ahead_prune is not None and it == prune_after and not stop_now:
            t0 = time.perf_counter()
            jac_run = ahead_prune.result()
            t_prune_wait, n_full = time.perf_counter() - t0, len(t_iter)
            pruning = choose_pruning(state, prune_to, out_dir)
            sel = np.asarray(pruning["kept"])
            state, theta0, known = take_starts(state, sel), theta0[sel], known[sel]
            acc = tuple(a[sel] for a in acc)
            last = tuple(a[sel] for a in last)
        if mngr is not None and (it % checkpoint_every == 0 or it == end or stop_now):
            mngr.save(it, args=ocp.args.StandardSave(to_host(state)))
    if bar is not None:
        bar.close()
    if mngr is not None:
        mngr.wait_until_finished()
        mngr.close()
    if int(state.step) < steps and not stop_now:
        return None
    n_done = int(state.step)

    # ---- the estimate, its uncertainty and the report
    u_fin, r_all, Ju_all, flags_all = _final_evaluation(
        state, last, acc, known, stop_reason, update is None, jac_run, data, h
    )
    t_central = None
    if jacobian == "onesided":
        # the reported covariance from central differences, as with "secant": the backward
        # difference at the same points (the same program at -h: one more evaluation of the
        # kept starts) averaged with the forward one the LM used
        t0 = time.perf_counter()
        Ju_all = 0.5 * (Ju_all + np.asarray(jac_run(u_fin, data, -h)[1], np.float64))
        t_central = time.perf_counter() - t0

    def jac_host(U):  # the profile's evaluations: the compiled program, its batch shape
        r, J, _ = jac_run(jnp.asarray(U, dtype), data, h)
        return np.asarray(r, np.float64), np.asarray(J, np.float64)

    def boot(u_best, r_best, sigma2, best):  # the parametric bootstrap's replicate fits
        # saved as it goes (checkpoints/bootstrap_*.npz): a resumed run repeats none of it
        p_data, p_search, p_fit = bootstrap_paths(out_dir)
        key = run_digest(dict(run=run_cfg, bootstrap=dict(
            replicates=bootstrap, starts=bootstrap_starts, seed=seed + 1, steps=steps, tol=tol,
        )))  # fmt: skip
        ys, bdig = replicate_data(
            p_data, key, u_best, lambda: replicate_ys(data, r_best, sigma2,
            COMPONENTS[components], bootstrap, seed + 1), restored,
        )  # fmt: skip
        ys = [jnp.asarray(y, dtype) for y in ys]
        rows_aot, losses_aot = (boot_ahead or submit_boot()).result()  # compiled meanwhile
        pick = (
            np.arange(bootstrap) % theta0.shape[0]
            if bootstrap_starts == "fit"
            else np.full(bootstrap, best)
        )
        u_start = np.asarray(pset.to_raw(theta0[pick]), np.float64)
        searched = None
        if boot_search:  # each replicate repeats the search
            sbar = None
            if progress:
                from tqdm.auto import tqdm

                sbar = tqdm(total=search_generations, desc="bootstrap search", unit="gen",
                            dynamic_ncols=True)  # fmt: skip
                sbar.set_postfix_str(f"compiling {bootstrap} replicate searches...", refresh=True)

            def stick(g, n_done, n):
                if sbar is not None:
                    sbar.update(g - sbar.n)
                    sbar.set_postfix_str(f"{n_done}/{n} done", refresh=True)

            u_start, _, srep = cmaes_search_rows(
                lambda X: np.asarray(losses_aot(jnp.asarray(X, dtype), ys, data), np.float64),
                *search_box, rows=bootstrap, population=starts,
                generations=search_generations, dof=dof, patience=search_patience,
                seed=seed + 1, log_path=p_search, digest=bdig, resume=restored, progress=stick,
            )  # fmt: skip
            if sbar is not None:
                sbar.close()
            searched = dict(
                generations=[r["generations"] for r in srep],
                stop_reasons=sorted({r["stop_reason"] for r in srep}),
                replayed_generations=srep[0]["replayed_generations"] if srep else 0,
                wall_s=srep[0]["wall_s"] if srep else None,
            )
        rbar = None
        if progress:
            from tqdm.auto import tqdm

            rbar = tqdm(total=steps, desc="bootstrap", unit="it", dynamic_ncols=True)
            rbar.set_postfix_str(f"compiling {bootstrap} replicate fits...", refresh=True)

        def tick(it, n_conv, n_settled, n):
            if rbar is not None:
                rbar.update(1)
                rbar.set_postfix_str(f"{n_conv + n_settled}/{n} done", refresh=True)

        u_rep, L_rep, flagged, iters = refit(
            lambda U: rows_aot(U, ys, data, h), jnp.asarray(u_start, dtype), steps, tol, dof,
            tick, state_path=p_fit, digest=bdig, resume=restored,
        )  # fmt: skip
        if rbar is not None:
            rbar.close()
        finite = np.isfinite(L_rep) & np.isfinite(u_rep).all(1)
        ok = finite & ~flagged
        res = bootstrap_interval(pset, u_best, u_rep, ok)
        return dict(
            res, replicates=bootstrap, not_finite=int((~finite).sum()),
            flagged=int((finite & flagged).sum()), iterations=iters, seed=seed + 1,
            starts=bootstrap_starts, search=searched,
            theta_replicates=np.asarray(pset.to_physical(jnp.asarray(u_rep)), np.float64),
        )  # fmt: skip

    est = estimate(
        pset, u_fin, r_all, Ju_all, n_nuisance, rel_threshold,
        max_sigma_log, interval=interval, jac=jac_host, batch=int(np.shape(u_fin)[0]),
        prior=prior_range(pset, pset.get(targets[0].simulation.params), init_ranges, init_spread),
        ident_factor=ident_factor, profile_steps=profile_steps, boot=boot,
    )  # fmt: skip
    history = np.asarray(state.history, np.float64)[:n_done]
    wall = time.perf_counter() - t_wall
    settings = dict(
        settings, timing=timing_report(t_screen, t_wait, t_iter, n_full, t_prune_wait, t_central)
    )
    report = build_report(
        pset, est.theta, est.sigma, est.sigma_log, est.interval, est.analysis, theta0,
        est.theta_starts, est.final, est.best, history, targets, settings,
        wall, float(est.final[est.best]),
    )  # fmt: skip
    report["best_rmse_m"] = position_rmse(r_all[est.best], targets, components, whiten)
    report["sources"] = source_report(r_all[est.best], targets, components, whiten)
    report["noise_check"] = noise_check(
        est.analysis["sigma2"], est.analysis["dof"], whiten, report["sources"], search != "none"
    )
    check_estimate(report, targets, pset, est.theta, np.asarray(flags_all)[est.best])
    if screening is not None:
        report["screening"] = dict(screening, note=SCREENING_NOTE)
    if search_report is not None:
        report["search"] = dict(search_report, note=SEARCH_NOTE)
    if pruning is not None:
        report["pruning"] = dict(pruning, note=PRUNING_NOTE)
    lm = state.opt_state if update is None else None
    best_conv = bool(np.asarray(lm.conv)[est.best] != 0) if lm is not None else None
    if stop_reason == "settled":
        best_conv = True  # no longer falling by the run's own (χ²) test
    report["convergence"] = conv = convergence(
        history, est.final, est.best, best_converged=best_conv, dof=int(est.analysis["dof"])
    )
    if model == "scm" and interval != "bootstrap":
        report["uncertainty"]["coverage_note"] = ROUGH_LOSS_NOTE
    report["iterations"] = n_done
    report["stop_reason"] = stop_reason or "max_steps"
    report["stop"] = stop_report(report["stop_reason"], n_done, steps, tol, stop, basin_ratio, lm)
    if not conv["confirmed"]:
        warnings.warn(f"calibration: {conv['note']}", stacklevel=2)
    if report["noise_check"].get("at_noise_level") is False:
        warnings.warn(f"calibration: {report['noise_check']['note']}", stacklevel=2)
    res = CalibrationResult(
        pset.names, est.theta, est.sigma, est.sigma_log, est.interval,
        est.analysis["identifiable"], est.theta_starts, est.final, est.best, history, theta0,
        est.analysis, r_all[est.best],
        fitted_positions(r_all[est.best], targets, components, whiten), wall, report,
    )  # fmt: skip
    if out_dir is not None:
        if plot:
            plot_fit(os.path.join(out_dir, "fit.png"), res, targets)
        io.write_json(os.path.join(out_dir, "calibration.json"), report)
    return res


def _check_arguments(
    *, starts, keep, steps, checkpoint_every, prune_to, prune_after, stop, basin_ratio, optimizer,
    lr, tol, align_mode, components, grad, jacobian, secant_step, max_steps_this_run,
    search="none", search_generations=40, search_sigma=0.25, search_patience=15,
) -> optax.GradientTransformation | None:  # fmt: skip
    """Every check of :func:`calibrate`'s arguments that needs no target (ValueError naming the
    argument); returns the optax optimiser (None: Levenberg–Marquardt)."""
    if not isinstance(stop, str) or stop not in STOP_RULES:
        raise ValueError(f"stop must be one of {list(STOP_RULES)}, got {stop!r}")
    ok_ratio = isinstance(basin_ratio, numbers.Real) and not isinstance(basin_ratio, bool)
    if not (ok_ratio and math.isfinite(basin_ratio) and basin_ratio > 1):
        raise ValueError(f"basin_ratio must be a finite number > 1, got {basin_ratio!r}")
    counts = dict(starts=starts, keep=keep, steps=steps, checkpoint_every=checkpoint_every)
    for nm, v in counts.items():
        if not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{nm} must be an integer >= 1, got {v!r}")
    if keep > starts:
        raise ValueError(f"keep must be <= starts ({starts}), got {keep}")
    if prune_to is not None:
        for nm, v in dict(prune_to=prune_to, prune_after=prune_after).items():
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{nm} must be an integer >= 1, got {v!r}")
        if prune_to >= keep:
            raise ValueError(f"prune_to must be < the optimised starts ({keep}), got {prune_to}")
        if prune_after >= steps:
            raise ValueError(f"prune_after must be < steps ({steps}), got {prune_after}")
        if optimizer not in ("lm", "gauss-newton"):
            raise ValueError(f"prune_to needs optimizer 'lm' (accepted losses), got {optimizer!r}")
    if not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"lr must be > 0, got {lr}")
    if not (tol >= 0 and math.isfinite(tol)):
        raise ValueError(f"tol must be a number >= 0, got {tol}")
    if align_mode not in N_ALIGN:
        raise ValueError(f"align_mode must be one of {sorted(N_ALIGN)}, got {align_mode!r}")
    if components not in COMPONENTS:
        raise ValueError(f"components must be one of {sorted(COMPONENTS)}, got {components!r}")
    if grad not in ("forward", "reverse"):
        raise ValueError(f"grad must be 'forward' or 'reverse', got {grad!r}")
    if jacobian not in JACOBIANS:
        raise ValueError(f"jacobian must be one of {list(JACOBIANS)}, got {jacobian!r}")
    ok_step = isinstance(secant_step, numbers.Real) and not isinstance(secant_step, bool)
    if not (ok_step and math.isfinite(secant_step) and secant_step > 0):
        raise ValueError(f"secant_step must be a finite number > 0, got {secant_step!r}")
    if max_steps_this_run is not None and max_steps_this_run < 1:
        raise ValueError(f"max_steps_this_run must be >= 1, got {max_steps_this_run}")
    if search not in SEARCH_METHODS:
        raise ValueError(f"search must be one of {list(SEARCH_METHODS)}, got {search!r}")
    if search != "none":
        for nm, v in dict(search_generations=search_generations,
                          search_patience=search_patience).items():  # fmt: skip
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{nm} must be an integer >= 1, got {v!r}")
        ok_sig = isinstance(search_sigma, numbers.Real) and not isinstance(search_sigma, bool)
        if not (ok_sig and math.isfinite(search_sigma) and search_sigma > 0):
            raise ValueError(f"search_sigma must be a finite number > 0, got {search_sigma!r}")
        if starts < 2:
            raise ValueError(f"search {search!r} needs starts >= 2 (its population), got {starts}")
    opt = make_optimizer(optimizer, lr)
    if opt is None and grad != "forward":
        raise ValueError(f"optimizer {optimizer!r} needs grad='forward' (it uses the Jacobian)")
    if opt is not None and stop != "all":
        raise ValueError(
            f"stop={stop!r} needs optimizer 'lm' (per-start convergence); optimizer {optimizer!r} "
            f"has none: use stop='all'"
        )
    return opt


def _parameters(targets, param_names):
    """(terrain model, :class:`cobrax.reparam.ParamSet`): one model and one parameter structure
    for every target."""
    models = {t.simulation.cfg.terrain.model for t in targets}
    if len(models) != 1:
        raise ValueError(f"all targets must use one terrain model, got {sorted(models)}")
    model = models.pop()
    where = f"terrain model {model!r}"
    psets = [resolve(param_names, t.simulation.params, where) for t in targets]
    pset = psets[0]
    if any(p.paths != pset.paths for p in psets):
        raise ValueError("the targets' ground params differ in structure")
    return model, pset


def _initial_guesses(
    pset, nominal, starts, init, seed, init_ranges, init_spread, include_nominal
) -> np.ndarray:
    """(starts, P) physical initial guesses: ``init``, or drawn around the nominal values (start
    0 the nominal itself, nudged inside a logit parameter's bounds, when ``include_nominal``)."""
    P = len(pset)
    if init is not None:
        theta0 = np.asarray(init, np.float64)
        if theta0.shape != (starts, P):
            raise ValueError(f"init must be (starts, P) = ({starts}, {P}), got {theta0.shape}")
    else:
        rng = np.random.default_rng(seed)
        theta0 = pset.sample(rng, starts, nominal, ranges=init_ranges, spread=init_spread)
        if include_nominal:
            eps = 1e-6
            theta0[0] = [
                min(max(v, s.lo + eps * (s.hi - s.lo)), s.hi - eps * (s.hi - s.lo))
                if s.transform == "logit"
                else v
                for v, s in zip(nominal, pset.specs)
            ]
    pset.check_inside(theta0)
    return theta0


def _search_box(pset, center, init_ranges, init_spread, sigma):
    """The search's raw mean (the physical ``center``'s) and per-coordinate spread (``sigma`` ×
    the width of the initial-guess range, :meth:`cobrax.reparam.ParamSet.raw_box`)."""
    lo_u, hi_u = pset.raw_box(center, ranges=init_ranges, spread=init_spread)
    return pset.to_raw(np.asarray(center, np.float64)[None])[0], sigma * (hi_u - lo_u)


def _search(
    loss_only, data, dtype, search_box, population, generations, keep, dof, patience, seed,
    out_dir, resume, run_cfg, progress,
):  # fmt: skip
    """The CMA-ES search (:func:`cobrax.calibrate.search.cmaes_search`) from ``search_box``
    (raw mean and spread, :func:`_search_box`) on the screening program; ``(U (keep, P) raw,
    report)``."""
    center_u, scale_u = search_box
    log_path = search_log_path(out_dir) if out_dir is not None else None
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=generations, desc="search", unit="gen", dynamic_ncols=True)
        bar.set_postfix_str("compiling the loss...", refresh=True)

    def tick(g, best, step):
        if bar is not None:
            bar.update(g - bar.n)
            bar.set_postfix(loss=f"{best:.4e}", step=f"{step:.3g}")

    def loss_batch(U):
        return np.asarray(loss_only(jnp.asarray(U, dtype), data), np.float64)

    U, rep = cmaes_search(
        loss_batch, center_u, scale_u, population=population,
        generations=generations, keep=keep, dof=dof, patience=patience, seed=seed,
        log_path=log_path, digest=run_digest(run_cfg), resume=resume, progress=tick,
    )  # fmt: skip
    if bar is not None:
        bar.close()
    return U, rep


def _final_evaluation(state, last, acc, known, stop_reason, is_lm, jac_run, data, h):
    """(u, r, ∂r/∂u, flags) of every start where it ends, float64 for r and ∂r/∂u.

    One call of the compiled Jacobian function, none where every final point was evaluated
    already (by the last iteration ``last``, or where each start accepted it: ``acc``, rows
    ``known``), which saves one Jacobian's time (4.5 s of the GPU headline)."""
    u_fin = state.u
    if stop_reason in ("best_converged", "settled"):
        # the still-moving starts end at their accepted points, on which the rule judged them:
        # their pending proposals are not evaluated (none at all where each accepted its last)
        u_fin = state.opt_state.u
    if last is not None and np.array_equal(np.asarray(last[0]), np.asarray(u_fin)):
        r_all, Ju_all, flags_all = last[1:]
    elif known.all() and np.array_equal(np.asarray(state.opt_state.u), np.asarray(u_fin)):
        r_all, Ju_all, flags_all = acc
    else:
        r_all, Ju_all, flags_all = jac_run(u_fin, data, h)
    if is_lm and stop_reason not in ("best_converged", "settled"):
        # LM: a start still moving ends at its last proposal only if that improved on its last
        # accepted point; otherwise it reports (and is evaluated at) the accepted point
        lm = state.opt_state
        Lf = np.sum(np.asarray(r_all, np.float64) ** 2, 1) / r_all.shape[1]
        back = ~(Lf < np.asarray(lm.L, np.float64)) & (np.asarray(lm.conv) == 0)
        if back.any():
            u_fin = jnp.where(jnp.asarray(back)[:, None], lm.u, u_fin)
            if known[back].all():  # evaluated there already: take those rows
                r_all, Ju_all, flags_all = take_rows(back, acc, (r_all, Ju_all, flags_all))
            else:
                r_all, Ju_all, flags_all = jac_run(u_fin, data, h)
    return u_fin, np.asarray(r_all, np.float64), np.asarray(Ju_all, np.float64), flags_all

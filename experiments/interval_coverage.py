"""Coverage of the calibration's 2σ intervals over noise seeds (issue #30): how often the
reported interval holds the hidden truth, per parameter and interval method.

    python experiments/interval_coverage.py [--seeds 20] [--noise 0.002] [--duration 2.0]
        [--starts 1] [--steps 10] [--profile-steps 5] [--out runs/interval_coverage]
        [--emulator [--grid 11]] [--quick]

Problem: SCM seed sand on the small CPU grid of ``experiments/lm_convergence.py`` (2.4 × 1.0 m
at 4 cm, window 8, no bulldozing), Gait 1 at 1 Hz over ``--duration`` s at dt 2 ms, float32,
a 30 Hz recording of the bench's hidden truth K_φ 65k, n 0.70 (c, φ, k held at the truth) with
``--noise`` white noise per seed and a random start frame (:func:`cobrax.recording.synthesize`,
seed 1000 + k); the fitted parameters are the two of the curved K_φ–n valley.

Direct (default): each seed's residual is the real rollout's head trajectory against that
seed's recording, built by the library's own pieces: one :class:`~cobrax.calibrate.Target` per
seed (:func:`~cobrax.calibrate.prepare_target`), its device data
(:func:`cobrax.calibrate.programs.target_data`) and the secant-Jacobian program that
``calibrate(jacobian="auto")`` runs on SCM (:func:`cobrax.calibrate.programs.compiled_programs`,
central differences at 0.05 raw units), vmapped over the seeds' recordings: one batch of
seeds × starts × (2P + 1) rollouts per LM iteration (:func:`cobrax.calibrate.lm.lm_update`).
The truth's rollout, the same for every seed, is run once to make the recordings. The estimate
and the Laplace interval come from :func:`cobrax.calibrate.uncertainty.estimate`, the profile
interval from :func:`cobrax.calibrate.profile_intervals` on the same program (the call of
``calibrate(interval="profile")``, every seed's problems in one batch, ``--profile-steps``
rounds). Starts are drawn uniform within ±log(``--init-spread``) raw units of the truth (log
K_φ, logit n), so the fits
measure the interval at the minimum the LM reaches from nearby, not the multi-start search.

Emulator (``--emulator``): the rollouts are made once on a ``--grid`` × ``--grid`` lattice in
(log K_φ, logit n) around the truth and each seed's residual uses the Catmull–Rom
interpolation of the head trajectory on it. The interpolation error at cell centres is measured
first; above 0.25 × the noise the script reports no coverage (the JSON says why) and exits 2.

Writes ``OUT/interval_coverage.json`` (atomically) and ``OUT/interval_coverage.png``; prints
the coverage table.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))  # this checkout's cobrax

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import cobrax  # noqa: E402, F401
from cobrax import io  # noqa: E402
from cobrax import rollout as ro  # noqa: E402
from cobrax.align import align_jax  # noqa: E402
from cobrax.calibrate import prepare_target, secant_jacobian  # noqa: E402
from cobrax.calibrate.bootstrap import (  # noqa: E402
    bootstrap_interval,
    refit,
    replicate_ys,
    with_ys,
)
from cobrax.calibrate.lm import (  # noqa: E402
    LM_REASONS,
    TrainState,
    is_settled,
    lm_init,
    lm_update,
)
from cobrax.calibrate.programs import (  # noqa: E402
    SECANT_STEP,
    block_residual,
    compiled_programs,
    model_head_positions,
    target_data,
)
from cobrax.calibrate.state import take_rows  # noqa: E402
from cobrax.calibrate.targets import COMPONENTS, N_ALIGN  # noqa: E402
from cobrax.calibrate.uncertainty import (  # noqa: E402
    estimate,
    interval_identifiable,
    prior_range,
    profile_intervals,
    profile_to_physical,
    residual_dof,
)
from cobrax.config import load_config  # noqa: E402
from cobrax.recording import synthesize  # noqa: E402
from cobrax.reparam import resolve  # noqa: E402
from cobrax.simulate import make_simulation  # noqa: E402

PARAMS = "kphi,n"
TRUTH = np.array([0.065e6, 0.70])
HELD = dict(c=40.0, phi=31.0, k=0.03)  # the bench's truth, not fitted
BASE = [
    "gait.t_settle=0.2",
    "gait.t_ramp=0.2",
    "gait.freq=1.0",
    "sim.dtype=float32",
    "sim.dt=2e-3",
    "sim.log_rate=50",
    "terrain.scm.size=[2.4, 1.0]",
    "terrain.scm.center=[0.8, 0.3]",
    "terrain.scm.spacing=0.04",
    "terrain.scm.window=8",
    "terrain.scm.bulldozing.enabled=false",
    "terrain.scm.slip_eps=0.01",
]
RATE_HZ = 30.0
ALIGN = "yaw"
HALF = np.array([0.7, 0.5])  # emulator lattice half-widths in raw units (log K_φ; logit n)
MAX_INTERP_ERR = 0.25  # the emulator's largest accepted interpolation error, × the noise


def catmull_rom(x):
    """(4,) weights of the Catmull–Rom cubic at fraction x ∈ [0, 1) of its cell (nodes −1..2)."""
    x2, x3 = x * x, x * x * x
    return 0.5 * jnp.stack([-x3 + 2 * x2 - x, 3 * x3 - 5 * x2 + 2, -3 * x3 + 4 * x2 + x, x3 - x2])


def make_surrogate(grid_s, lo, step):
    """s(u): (M, 3) head positions at raw u (2,) interpolated on the lattice ``grid_s``
    (G, G, M, 3) with node k at lo + k·step; the index is clamped to the lattice."""
    G = grid_s.shape[0]

    def s(u):
        x = (u - lo) / step
        i = jnp.clip(jnp.floor(x), 1, G - 3)
        f = x - i
        i = i.astype(jnp.int32)
        w0, w1 = catmull_rom(f[0]), catmull_rom(f[1])
        z = jnp.zeros((), jnp.int32)
        blk = jax.lax.dynamic_slice(grid_s, (i[0] - 1, i[1] - 1, z, z), (4, 4) + grid_s.shape[2:])
        return jnp.einsum("a,b,abmc->mc", w0, w1, blk)

    return s


def build_problem(a):
    """(simulation with c, φ, k at the truth, pset, nominal θ, u_true, targets (one per seed),
    the truth's logged head positions (n_log, 1, 3))."""
    sets = list(getattr(a, "set", None) or [])
    cfg = load_config("configs/sidewinding_scm.yaml", BASE + [f"sim.duration={a.duration}"] + sets)
    sim = make_simulation(cfg)
    nominal = resolve(PARAMS, sim.params).get(sim.params)  # seed sand: the prior's centre
    held = resolve(",".join(HELD), sim.params)
    sim = sim._replace(params=held.apply(sim.params, np.asarray(list(HELD.values()))))
    pset = resolve(PARAMS, sim.params)
    u_true = pset.to_raw(TRUTH)
    # the truth's rollout (deterministic, the same for every seed), then one recording per seed
    params = pset.apply(sim.params, TRUTH)
    _, log = ro.rollout_jit(sim.model, params, ro.init(sim.model, params, sim.qpos0))
    t, pos = np.asarray(log.t, np.float64), np.asarray(log.xpos[:, 0], np.float64)
    quat = np.asarray(log.xquat[:, 0], np.float64)
    targets = [
        prepare_target(
            sim,
            synthesize(t, pos, quat, rate_hz=RATE_HZ, noise_sigma=a.noise, seed=1000 + k,
                       source=f"seed {1000 + k}"),
        )
        for k in range(a.seeds)
    ]  # fmt: skip
    for tg in targets[1:]:
        if not (
            np.array_equal(tg.index, targets[0].index) and np.allclose(tg.frac, targets[0].frac)
        ):
            raise RuntimeError("the seeds' recordings have different sample times")
    return sim, pset, nominal, u_true, targets, log.xpos[:, :1]


def truth_residuals(sim, targets, xs_true):
    """(F, N) each seed's residual at the truth (:func:`cobrax.calibrate.programs.block_residual`
    on the truth's one rollout ``xs_true`` (n_log, 1, 3): the simulation is the same for every
    seed)."""
    (group,) = target_data(targets, sim.model.link_mass.dtype)  # one simulation: one group
    return np.stack([
        np.asarray(block_residual(b, xs_true, None, None, None, ALIGN, COMPONENTS["xyz"]),
                   np.float64)
        for b in group.blocks
    ])  # fmt: skip


def direct_jacobian(sim, pset, targets):
    """(jac_rows, describe): ``jac_rows(U (B, P), Y (B, M, 3)) -> (r, J, flags)`` host float64,
    the calibrate program's secant (r, ∂r/∂u) of each row against recording Y[b]."""
    dtype = sim.model.link_mass.dtype
    data = target_data(targets[:1], dtype)
    _, jac, _ = compiled_programs(targets[:1], pset, ALIGN, COMPONENTS["xyz"], "forward", "secant")
    h = jnp.asarray(SECANT_STEP, dtype)

    def with_y(data, y):  # the same group with another recording's positions
        g = data[0]
        return [dataclasses.replace(g, blocks=(dataclasses.replace(g.blocks[0], y=y),))]

    @jax.jit
    def rows(U, Y, data, h):
        def one(u, y):
            r, J, fl = jac(u[None], with_y(data, y), h)
            return r[0], J[0], fl[0]

        return jax.vmap(one)(U, Y)

    def jac_rows(U, Y):
        r, J, fl = rows(jnp.asarray(U, dtype), jnp.asarray(Y, dtype), data, h)
        return np.asarray(r, np.float64), np.asarray(J, np.float64), np.asarray(fl)

    return jac_rows


def emulator_jacobian(a, sim, pset, u_true, targets):
    """(jac_rows, lattice report) on the Catmull–Rom emulator; the report's ``valid`` is False
    when the interpolation error at cell centres exceeds MAX_INTERP_ERR × the noise."""
    dtype = sim.model.link_mass.dtype
    tg = targets[0]
    idx, frac = jnp.asarray(tg.index), jnp.asarray(tg.frac, dtype)
    G = a.grid
    step = 2.0 * HALF / (G - 1)
    lo = u_true - HALF
    nodes = (
        lo[None, :]
        + np.stack(np.meshgrid(np.arange(G), np.arange(G), indexing="ij"), -1).reshape(-1, 2) * step
    )
    mids = nodes[
        (nodes[:, 0] < lo[0] + 2 * HALF[0] - 1e-9) & (nodes[:, 1] < lo[1] + 2 * HALF[1] - 1e-9)
    ]
    mids = mids[:: max(1, len(mids) // 6)][:6] + 0.5 * step  # a few cell centres: the check

    def heads(u):
        params = pset.apply(sim.params, pset.to_physical(u))
        xs = model_head_positions(sim.model, params, sim.qpos0)
        f = frac[:, None]
        return xs[idx] * (1.0 - f) + xs[idx + 1] * f

    t0 = time.perf_counter()
    pts = jnp.asarray(np.concatenate([nodes, mids]), dtype)
    out = np.asarray(jax.jit(jax.vmap(heads))(pts), np.float64)
    t_grid = time.perf_counter() - t0
    grid_s = jnp.asarray(out[: G * G].reshape(G, G, -1, 3))
    sur = make_surrogate(grid_s, jnp.asarray(lo), jnp.asarray(step))
    err = float(np.max(np.abs(np.asarray(jax.vmap(sur)(jnp.asarray(mids))) - out[G * G :])))
    valid = err <= MAX_INTERP_ERR * a.noise
    print(
        f"lattice: {G}x{G} + {len(mids)} check rollouts of {a.duration} s in {t_grid:.0f} s; "
        f"interpolation error at cell centres {err * 1e3:.3f} mm (noise {a.noise * 1e3:g} mm, "
        f"limit {MAX_INTERP_ERR:g} x noise)"
    )

    def residual(u, y):
        _, _, aligned, _ = align_jax(sur(u), y, None, ALIGN)
        return (aligned - y).ravel()

    @jax.jit
    def rows(U, Y):
        def one(u, y):
            aux = lambda v: (residual(v, y), jnp.zeros(1, jnp.int32))  # noqa: E731
            r, J, fl = secant_jacobian(aux, u[None], SECANT_STEP)
            return r[0], J[0], fl[0]

        return jax.vmap(one)(U, Y)

    def jac_rows(U, Y):
        r, J, fl = rows(jnp.asarray(U, jnp.float32), jnp.asarray(Y, jnp.float32))
        return np.asarray(r, np.float64), np.asarray(J, np.float64), np.asarray(fl)

    report = dict(
        lattice=G, lattice_half_raw=HALF.tolist(), interpolation_error_m=err,
        limit_m=MAX_INTERP_ERR * a.noise, valid=bool(valid), lattice_s=t_grid,
        lo=lo.tolist(), step=step.tolist(),
    )  # fmt: skip
    return jac_rows, report


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--noise", type=float, default=0.002, help="position noise σ [m]")
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--starts", type=int, default=1, help="LM starts per seed")
    ap.add_argument(
        "--init-spread",
        type=float,
        default=1.5,
        help="starts drawn uniform within ±log(s) raw units of the truth",
    )
    ap.add_argument("--steps", type=int, default=10, help="LM iterations")
    ap.add_argument(
        "--profile-steps", type=int, default=5, help="profile rounds (0: no profile intervals)"
    )
    ap.add_argument(
        "--bootstrap",
        type=int,
        default=0,
        metavar="B",
        help="parametric-bootstrap replicates per seed (0: none; cobrax.calibrate.bootstrap)",
    )
    ap.add_argument(
        "--bootstrap-starts",
        choices=["drawn", "fit"],
        default="drawn",
        help="each replicate's start: drawn as the seeds' starts are, within ±log(--init-spread) "
        "of the bootstrap's truth (the estimate), or the seed's own start",
    )
    ap.add_argument(
        "--bootstrap-steps", type=int, default=None, help="LM iterations per replicate (--steps)"
    )
    ap.add_argument("--emulator", action="store_true", help="fit the lattice emulator instead")
    ap.add_argument("--grid", type=int, default=11, help="emulator nodes per coordinate (odd)")
    ap.add_argument("--out", default="runs/interval_coverage")
    ap.add_argument("--quick", action="store_true", help="1 s, 3 seeds, 3 LM steps, 2 rounds")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="config override after the problem's own (repeatable), e.g. "
        "terrain.scm.contact_ramp=2e-4 or sim.dtype=float64",
    )
    a = ap.parse_args(argv)
    if a.quick:
        a.duration, a.seeds, a.steps, a.profile_steps, a.grid = 1.0, 3, 3, 2, 7
    if a.grid < 5 or a.grid % 2 == 0:
        raise ValueError(f"--grid must be odd and >= 5, got {a.grid}")
    for nm in ("seeds", "starts", "steps"):
        if getattr(a, nm) < 1:
            raise ValueError(f"--{nm.replace('_', '-')} must be >= 1, got {getattr(a, nm)}")
    if a.profile_steps < 0 or a.bootstrap < 0 or 0 < a.bootstrap < 3:
        raise ValueError("--profile-steps must be >= 0 and --bootstrap 0 or >= 3")
    a.bootstrap_steps = a.steps if a.bootstrap_steps is None else a.bootstrap_steps
    if a.bootstrap_steps < 1:
        raise ValueError(f"--bootstrap-steps must be >= 1, got {a.bootstrap_steps}")
    if not (a.noise > 0 and a.init_spread > 1):
        raise ValueError("--noise must be > 0 and --init-spread > 1")
    os.makedirs(a.out, exist_ok=True)
    out_json = os.path.join(a.out, "interval_coverage.json")
    command = "python experiments/interval_coverage.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    t_all = time.perf_counter()
    sim, pset, nominal, u_true, targets, xs_true = build_problem(a)
    Y_seed = np.stack([t.rec_xyz for t in targets])  # (F, M, 3)
    problem = dict(
        params=PARAMS, truth=TRUTH.tolist(), held=HELD, base=BASE + a.set, duration=a.duration,
        noise=a.noise, rate_hz=RATE_HZ, samples=int(Y_seed.shape[1]), seeds=a.seeds,
        starts=a.starts, init_spread=a.init_spread, lm_steps=a.steps,
        profile_steps=a.profile_steps, bootstrap=a.bootstrap,
        bootstrap_steps=a.bootstrap_steps, bootstrap_starts=a.bootstrap_starts,
        secant_step=SECANT_STEP, align=ALIGN,
        mode="emulator" if a.emulator else "direct",
    )  # fmt: skip
    lattice = None
    if a.emulator:
        jac_rows, lattice = emulator_jacobian(a, sim, pset, u_true, targets)
        if not lattice["valid"]:
            msg = (
                f"emulator rejected: interpolation error {lattice['interpolation_error_m']:.4g} m "
                f"> {MAX_INTERP_ERR:g} x noise ({lattice['limit_m']:.4g} m); no coverage "
                f"reported (run without --emulator, or a finer --grid)"
            )
            print("ERROR: " + msg)
            io.write_json(out_json, dict(problem=problem, lattice=lattice, coverage=None,
                                         refused=msg, command=command))  # fmt: skip
            sys.exit(2)
    else:
        jac_rows = direct_jacobian(sim, pset, targets)

    # ---- LM for every seed and start, one batch
    F, S = a.seeds, a.starts
    rng = np.random.default_rng(7)
    w = np.log(a.init_spread)
    u0 = u_true + rng.uniform(-w, w, (F * S, len(pset)))
    theta0 = np.asarray(pset.to_physical(u0), np.float64)
    if lattice is not None:  # inside the lattice, one cell from its edge
        lo, step = np.asarray(lattice["lo"]), np.asarray(lattice["step"])
        u0 = np.clip(u0, lo + step, lo + 2 * HALF - step)
    seed_of = np.repeat(np.arange(F), S)
    Y = Y_seed[seed_of]
    U = jnp.asarray(u0, jnp.float32)
    st = TrainState(U, lm_init(U), jnp.asarray(0, jnp.int32), jnp.full((a.steps, F * S), jnp.nan))
    dof = residual_dof(Y.shape[1] * 3, len(pset), N_ALIGN[ALIGN])
    t0 = time.perf_counter()
    t_iter, flag_sum, acc, settled = [], 0, None, np.zeros(F * S, bool)
    for it in range(a.steps):
        ti = time.perf_counter()
        u_eval = np.asarray(st.u)
        r, J, fl = jac_rows(u_eval, Y)
        flag_sum += int(np.sum(fl))
        st = lm_update(st, jnp.asarray(r, jnp.float32), jnp.asarray(J, jnp.float32), 1e-4)
        # (r, J) at each start's accepted point: no second evaluation at the end
        took = np.all(np.asarray(st.opt_state.u) == u_eval, axis=1)
        acc = (
            (r, J)
            if acc is None
            else tuple(np.asarray(x, np.float64) for x in take_rows(took, (r, J), acc))
        )
        t_iter.append(time.perf_counter() - ti)
        conv = np.asarray(st.opt_state.conv) != 0
        hist, pred = np.asarray(st.history, np.float64), np.asarray(st.opt_state.pred)
        settled = np.array(
            [is_settled(hist[:, [k]], it + 1, dof, pred[k]) is not None for k in range(F * S)]
        )
        best = np.nanmin(np.asarray(st.opt_state.L, np.float64))
        print(f"LM {it + 1}/{a.steps}: {t_iter[-1]:.0f} s, converged {conv.sum()}, settled "
              f"{(settled & ~conv).sum()} of {conv.size}, lowest loss {best:.4g}",
              flush=True)  # fmt: skip
        if (conv | settled).all():
            break
    # every start at its accepted point (the pending proposals are not evaluated)
    u_fin = np.asarray(st.opt_state.u, np.float64)
    r_fin, J_fin = acc
    t_lm = time.perf_counter() - t0
    lm = st.opt_state
    conv_rows = np.asarray(lm.conv) != 0
    reasons = [LM_REASONS[int(k)] for k in np.asarray(lm.reason)]

    # ---- intervals per seed: Laplace via estimate(); profile batched over every seed
    prior = prior_range(pset, nominal, init_spread=3.0)
    tr = [s.transform for s in pset.specs]
    est = []
    for k in range(F):
        rows = slice(k * S, (k + 1) * S)
        est.append(
            estimate(pset, u_fin[rows], r_fin[rows], J_fin[rows], N_ALIGN[ALIGN], 1e-4, 1.0,
                     prior=prior)
        )  # fmt: skip
    best_rows = np.array([k * S + e.best for k, e in enumerate(est)])
    sigma2 = np.array([e.analysis["sigma2"] for e in est])
    t0 = time.perf_counter()
    prof = None
    if a.profile_steps:
        prof = profile_intervals(
            lambda Ub, fit: jac_rows(Ub, Y_seed[np.asarray(fit)])[:2],
            u_fin[best_rows], r_fin[best_rows], J_fin[best_rows], sigma2,
            steps=a.profile_steps, batch=F * S,
        )  # fmt: skip
    t_prof = time.perf_counter() - t0

    # ---- the parametric bootstrap (cobrax.calibrate.bootstrap), every seed's replicates in
    # one batch, each from that seed's own start
    t0 = time.perf_counter()
    boot = None
    if a.bootstrap:
        boot = bootstrap_coverage(a, sim, pset, targets, jac_rows, Y_seed, u_fin, r_fin,
                                  best_rows, sigma2, u0, dof)  # fmt: skip
    t_boot = time.perf_counter() - t0

    # ---- the truth's own χ² against each recording (a diagnostic: Δχ² of the truth)
    r_true = truth_residuals(sim, targets, xs_true)
    n_resid = r_fin.shape[1]
    loss_fit = np.sum(r_fin[best_rows] ** 2, 1)
    dchi2_truth = (np.sum(r_true**2, 1) - loss_fit) / sigma2

    methods = {"laplace": [], "laplace+starts": []}
    if prof is not None:
        methods["profile"] = []
    if boot is not None:
        methods["bootstrap"] = []
    rows_out = []
    nan2 = np.full((len(pset), 2), np.nan)
    for k, e in enumerate(est):
        lap = e.analysis["laplace_interval"]
        pro = nan2 if prof is None else profile_to_physical(pset, prof.bound_u[k], prof.open[k])
        methods["laplace"].append(lap)
        methods["laplace+starts"].append(e.interval)
        if prof is not None:
            methods["profile"].append(pro)
        if boot is not None:
            methods["bootstrap"].append(boot[k]["interval"])
        b = best_rows[k]
        rows_out.append(dict(
            seed=1000 + k, theta=e.theta.tolist(), theta0=theta0[b].tolist(),
            laplace=lap.tolist(), profile=pro.tolist(),
            sigma_log=np.asarray(e.sigma_log).tolist(),
            lm_converged=bool(conv_rows[b]), lm_reason=reasons[b], lm_iters=int(lm.iters[b]),
            **(dict(
                profile_converged=prof.converged[k].tolist(),
                profile_open=prof.open[k].tolist(),
                profile_delta_chi2=prof.delta_chi2[k].tolist(),
                profile_min_delta_chi2=float(prof.min_delta_chi2[k]),
            ) if prof is not None else {}),
            **(dict(bootstrap={kk: (v.tolist() if isinstance(v, np.ndarray) else v)
                               for kk, v in boot[k].items()}) if boot is not None else {}),
            sigma2=float(sigma2[k]), rmse_m=float(np.sqrt(loss_fit[k] / n_resid)),
            delta_chi2_truth=float(dchi2_truth[k]),
            identifiable_laplace=interval_identifiable(lap, prior, tr)[0].tolist(),
            identifiable_profile=interval_identifiable(pro, prior, tr)[0].tolist(),
            identifiable_bootstrap=(
                interval_identifiable(boot[k]["interval"], prior, tr)[0].tolist()
                if boot is not None else None
            ),
        ))  # fmt: skip
    cov = {}
    for m, ivs in methods.items():
        ivs = np.stack(ivs)
        inside = (ivs[:, :, 0] <= TRUTH) & (ivs[:, :, 1] >= TRUTH)
        cov[m] = dict(zip(pset.names, inside.mean(0).tolist()))
    # the fitted values' spread over seeds against the intervals' widths (log θ for K_φ, θ for n)
    th = np.stack([e.theta for e in est])
    spread = {}
    for j, nm in enumerate(pset.names):
        f = np.log if tr[j] == "log" else (lambda x: x)
        lap_w = np.array([f(iv[j, 1]) - f(iv[j, 0]) for iv in methods["laplace"]])
        pro_w = np.array([f(iv[j, 1]) - f(iv[j, 0]) for iv in methods.get("profile", [nan2])])
        bst_w = np.array([f(iv[j, 1]) - f(iv[j, 0]) for iv in methods.get("bootstrap", [nan2])])
        spread[nm] = dict(
            scale="log" if tr[j] == "log" else "linear",
            fit_mean=float(np.mean(f(th[:, j]))), truth=float(f(TRUTH[j])),
            fit_sd=float(np.std(f(th[:, j]), ddof=1)) if F > 1 else None,
            laplace_half_width_median=float(np.median(lap_w) / 2),
            profile_half_width_median=float(np.median(pro_w[np.isfinite(pro_w)]) / 2)
            if np.isfinite(pro_w).any() else None,
            bootstrap_half_width_median=float(np.median(bst_w[np.isfinite(bst_w)]) / 2)
            if np.isfinite(bst_w).any() else None,
        )  # fmt: skip
    wall = time.perf_counter() - t_all
    print(
        f"\ncoverage of the truth by the 2σ interval over {F} seeds "
        f"(nominal 95.4 %; {a.duration} s, noise {a.noise * 1e3:g} mm, {problem['mode']}):"
    )
    print(f"{'method':16s}" + "".join(f"{n:>10s}" for n in pset.names))
    for m, c in cov.items():
        print(f"{m:16s}" + "".join(f"{100 * c[n]:9.0f}%" for n in pset.names))
    for nm, s in spread.items():
        print(
            f"{nm} ({s['scale']}): fits {s['fit_mean']:.4g} ± {s['fit_sd'] or 0:.3g} (sd over "
            f"seeds), truth {s['truth']:.4g}; median 2σ half-width Laplace "
            f"{s['laplace_half_width_median']:.3g}, profile {s['profile_half_width_median']}, "
            f"bootstrap {s['bootstrap_half_width_median']}"
        )
    print(
        f"LM converged {conv_rows[best_rows].sum()}/{F} (best starts); ground flags {flag_sum}; "
        f"Δχ² of the truth: median {np.median(dchi2_truth):.2f}, "
        f"> 4 in {int(np.sum(dchi2_truth > 4))}/{F}"
        + (
            f"; profile sides converged {prof.converged.mean():.0%}, lower minimum found in "
            f"{int(np.sum(prof.min_delta_chi2 < -0.5))}/{F}"
            if prof is not None
            else ""
        )
    )
    print(
        f"wall {wall:.0f} s (LM {t_lm:.0f} s, {len(t_iter)} iterations of {F * S * 5} rollouts, "
        + (
            f"profile {t_prof:.0f} s, {prof.iterations} rounds, {prof.evaluations} rows, "
            if prof is not None
            else ""
        )
        + f"bootstrap {t_boot:.0f} s)"
    )
    result = dict(
        problem=problem, coverage=cov, spread=spread, fits=rows_out, lattice=lattice,
        lm=dict(converged=int(conv_rows[best_rows].sum()), iterations=len(t_iter),
                ground_flags=flag_sum),
        truth_delta_chi2=dict(median=float(np.median(dchi2_truth)),
                              above_4=int(np.sum(dchi2_truth > 4))),
        profile=dict(converged=float(prof.converged.mean()), rounds=prof.iterations,
                     rows=prof.evaluations,
                     lower_minimum=int(np.sum(prof.min_delta_chi2 < -0.5)))
        if prof is not None else None,
        timing=dict(wall_s=wall, lm_s=t_lm, lm_iter_s=t_iter, profile_s=t_prof,
                    bootstrap_s=t_boot,
                    device=str(jax.devices()[0])),
        command=command,
    )  # fmt: skip
    io.write_json(out_json, result)
    plot(os.path.join(a.out, "interval_coverage.png"), pset.names, methods, TRUTH, cov)
    return result


def bootstrap_coverage(a, sim, pset, targets, jac_rows, Y_seed, u_fin, r_fin, best_rows,
                       sigma2, u0, dof):  # fmt: skip
    """Per seed, the parametric bootstrap's interval (:mod:`cobrax.calibrate.bootstrap`): its
    ``--bootstrap`` replicate recordings (:func:`replicate_ys` on that seed's data, residual and
    σ̂², drawn from seed 5000 + k) refitted by the same LM and secant program, all seeds'
    replicates in one batch (:func:`refit`), each from a start drawn as the seeds' starts are
    but around the bootstrap world's truth û (``--bootstrap-starts drawn``: the procedure
    repeated) or from the seed's own start (``fit``), then
    :func:`bootstrap_interval`. Returns one dict per seed."""
    F, B = len(targets), a.bootstrap
    dtype = sim.model.link_mass.dtype
    data = target_data(targets[:1], dtype)
    ys, starts = [], []
    for k in range(F):
        d_k = with_ys(data, [jnp.asarray(Y_seed[k], dtype)])
        (yk,) = replicate_ys(d_k, r_fin[best_rows[k]], float(sigma2[k]), COMPONENTS["xyz"], B,
                             5000 + k)  # fmt: skip
        ys.append(yk)
        if (
            a.bootstrap_starts == "drawn"
        ):  # as the fit drew its starts, around the bootstrap's truth û
            w = np.log(a.init_spread)
            rng = np.random.default_rng(6000 + k)
            starts.append(u_fin[best_rows[k]] + rng.uniform(-w, w, (B, u_fin.shape[1])))
        else:  # the seed's own start
            starts.append(np.repeat(u0[best_rows[k]][None], B, 0))
    Y = np.concatenate(ys)  # (F·B, M, 3)

    def tick(it, n_conv, n_settled, n):
        print(f"bootstrap LM {it}/{a.bootstrap_steps}: converged {n_conv}, settled {n_settled} "
              f"of {n}", flush=True)  # fmt: skip

    u_rep, L_rep, flagged, iters = refit(
        lambda U: jac_rows(np.asarray(U), Y), jnp.asarray(np.concatenate(starts), jnp.float32),
        a.bootstrap_steps, 1e-4, dof, tick,
    )  # fmt: skip
    out = []
    for k in range(F):
        rows = slice(k * B, (k + 1) * B)
        ok = np.isfinite(L_rep[rows]) & ~flagged[rows]
        res = bootstrap_interval(pset, u_fin[best_rows[k]], u_rep[rows], ok)
        out.append(
            dict(
                res,
                replicates=B,
                iterations=iters,
                theta_replicates=np.asarray(pset.to_physical(jnp.asarray(u_rep[rows]))),
            )
        )
    return out


def plot(path, names, methods, truth, cov):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(names), figsize=(5.5 * len(names), 4.0))
    for j, ax in enumerate(np.atleast_1d(axes)):
        for m_i, (m, ivs) in enumerate(methods.items()):
            ivs = np.stack(ivs)[:, j]
            y = np.arange(len(ivs)) + 0.25 * (m_i - 1)
            ax.hlines(y, ivs[:, 0], ivs[:, 1], color=f"C{m_i}", lw=1.5,
                      label=f"{m} ({100 * cov[m][names[j]]:.0f} %)")  # fmt: skip
        ax.axvline(truth[j], color="k", lw=1)
        ax.set_xlabel(names[j])
        ax.set_ylabel("noise seed")
        ax.legend(fontsize=8)
    fig.suptitle("2σ intervals per seed and the truth (coverage in the legend)", fontsize=10)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


if __name__ == "__main__":
    main()

"""Wall time and accuracy of a soil calibration from synthetic recordings (issue: calibration).

    python benchmarks/bench_calibrate.py --starts 256 --duration 5 --out DIR      # GPU case
    python benchmarks/bench_calibrate.py --starts 2 --duration 1 --steps 2 --out DIR  # smoke
    python benchmarks/bench_calibrate.py --observe design --out DIR   # the data design picks

A synthetic 30 Hz VIO-like recording (2 mm noise, random start frame) of Gait 1 on SCM seed
sand with hidden soil parameters, then ``cobrax.calibrate.calibrate`` of (K_φ, n, c, φ, k) with
``--starts`` multi-starts (vmapped), Levenberg–Marquardt, float32; ``--jacobian`` as
``calibrate``'s (default auto: central differences on this SCM problem, ``tangent`` for the
forward-mode Jacobian).
The grid covers the trajectory (``--size``, 2 cm nodes, bulldozing on); the shear direction is
regularised (``slip_eps`` 0.01 m/s) so the 5 s Jacobian stays bounded. Reports the compile
time (first iteration) and the wall time of the whole fit, and the estimate vs the truth, in
``DIR/bench_calibrate.json`` (written atomically) beside the calibration report.

``--observe`` picks the recordings fitted (docs/calibration.md §10–11): ``head`` (default: the
head trajectory alone, residual in metres), a comma list of ``head,links,servo,scan`` (each at
``cobrax.design``'s default rate and noise: head --noise at 30 Hz, mocap of all 12 links 1 mm at
30 Hz, servo angle and current at the XH540's register resolution at 50 Hz, the final height
field on the grid's nodes with 2 mm noise; each block whitened by its σ), or ``design``: the
smallest set :func:`cobrax.design.design` recommends for the five parameters at the prior guess
(the config's seed-sand values, not the truth), from one candidate per kind. Every recording is
synthesised from one rollout at the hidden truth with its own noise seed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import cobrax.calibrate as cal  # noqa: E402
import cobrax.calibrate.programs as cprog  # noqa: E402
import cobrax.calibrate.targets as ctarg  # noqa: E402
from cobrax import rollout as ro  # noqa: E402
from cobrax.bench import device_meta  # noqa: E402
from cobrax.calibrate import calibrate, prepare_target, synthetic_recording  # noqa: E402
from cobrax.config import load_config  # noqa: E402
from cobrax.io import write_json  # noqa: E402
from cobrax.reparam import resolve  # noqa: E402
from cobrax.simulate import make_simulation  # noqa: E402

PARAMS = "kphi,n,c,phi,k"
TRUTH = [0.065e6, 0.7, 40.0, 31.0, 0.03]  # seed sand nominal: 0.05e6, 0.6, 25, 28, 0.04


def headline_overrides(
    duration: float, size=(3.0, 2.4), center=(0.85, 0.6), dtype: str = "float32"
) -> list[str]:
    """The config overrides of the headline problem over ``configs/sidewinding_scm.yaml``."""
    return [
        f"terrain.scm.size=[{size[0]}, {size[1]}]",
        f"terrain.scm.center=[{center[0]}, {center[1]}]",
        "terrain.scm.slip_eps=0.01",  # bounded tangents over 5 s (cobrax.soil.scm docstring)
        "gait.t_settle=0.0",
        "gait.t_ramp=0.5",
        f"sim.duration={duration}",
        "sim.log_rate=50",
        f"sim.dtype={dtype}",
        "output.plot=false",
    ]


def headline_simulation(
    duration: float, size=(3.0, 2.4), center=(0.85, 0.6), dtype="float32", sets=()
):
    """The headline problem's Simulation (Gait 1 on SCM seed sand, float32 by default); ``sets``:
    further config overrides (e.g. the smooth SCM options), applied last."""
    over = headline_overrides(duration, size, center, dtype) + list(sets)
    return make_simulation(load_config("configs/sidewinding_scm.yaml", over))


def observation_kinds(spec: str, duration, size, center, dtype, sets, log=print):
    """The observation kinds of ``--observe`` (and the design report when ``spec`` is
    ``design``)."""
    from cobrax.design import KINDS, design

    if spec.strip() == "design":
        over = headline_overrides(duration, size, center, dtype) + list(sets)
        rep = design("configs/sidewinding_scm.yaml", PARAMS, sets=over, progress=log)
        kinds = [s["add"] for s in rep["selection"]]
        log(f"design: record {kinds} (complete: {rep['complete']})")
        return kinds, rep
    kinds = [k.strip() for k in spec.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds or len(set(kinds)) != len(kinds):
        raise SystemExit(
            f"--observe: expected 'design' or distinct kinds from {KINDS}, got {spec!r}"
        )
    return kinds, None


def recorded_targets(sim, truth, kinds, noise, seed, fit_sim=None):
    """Calibration targets of ``kinds`` synthesised from one rollout of ``sim`` at ``truth`` and
    fitted with ``fit_sim`` (default ``sim``; another model of the same grid, e.g. a smoothed law):
    ``head`` alone as the head headline (residual in metres); several kinds each with white noise
    of its σ and whitened by it (:func:`cobrax.design.observation_targets`; the head's σ is
    ``noise``, the others :data:`cobrax.design.DEFAULT_NOISE`)."""
    from cobrax.design import Observe, observation_targets

    fit_sim = sim if fit_sim is None else fit_sim
    if kinds == ["head"]:
        rec = synthetic_recording(sim, PARAMS, truth, rate_hz=30.0, noise_sigma=noise, seed=seed)
        return [prepare_target(fit_sim, rec)]
    pset = resolve(PARAMS, sim.params)
    params = pset.apply(sim.params, np.asarray(truth, np.float64))
    m = sim.model
    final, log = ro.rollout_jit(m, params, ro.init(m, params, sim.qpos0))
    out = []
    for i, k in enumerate(kinds):  # the i-th kind's noise drawn with seed + 1000 i
        o = Observe(k, sigma=noise if k == "head" else None)
        out += observation_targets(fit_sim, log, final, [o], seed=seed + 1000 * i, noisy=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--starts", type=int, default=256)
    ap.add_argument("--duration", type=float, default=5.0, help="seconds of sidewinding")
    ap.add_argument("--steps", type=int, default=10, help="most LM iterations")
    ap.add_argument("--tol", type=float, default=1e-4, help="LM convergence tolerance (0: all)")
    ap.add_argument(
        "--stop",
        choices=["all", "best", "settled"],
        default="all",
        help="run-level stop rule: all starts converged, or the best one (worse basins left)",
    )
    ap.add_argument(
        "--keep", type=int, default=None, help="screen the starts by loss, optimise the KEEP best"
    )
    ap.add_argument("--prune-to", type=int, help="LM: go on with the N lowest starts after")
    ap.add_argument("--prune-after", type=int, default=3, help="this many iterations")
    ap.add_argument("--size", default="3.0,2.4", help="grid size x,y [m]")
    ap.add_argument("--center", default="0.85,0.6")
    ap.add_argument("--noise", type=float, default=0.002)
    ap.add_argument("--noise-seed", type=int, default=1, help="seed of the recording's noise")
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--jacobian", choices=list(cal.JACOBIANS), default="auto")
    ap.add_argument("--secant-step", type=float, default=cal.SECANT_STEP)
    ap.add_argument("--search", choices=["none", "cmaes"], default="none",
                    help="global search before the LM (calibrate's search=): the population is "
                         "--starts, the LM polishes the --keep lowest points")  # fmt: skip
    ap.add_argument("--search-generations", type=int, default=40)
    ap.add_argument("--search-sigma", type=float, default=0.25)
    ap.add_argument("--search-patience", type=int, default=15)
    ap.add_argument(
        "--init-from",
        help="a bench_calibrate.json: start one LM run at its fit (--starts 1) instead of drawing",
    )
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override on top of the headline problem (repeatable)")  # fmt: skip
    ap.add_argument("--fit-set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override of the fitted model only (the recordings keep the "
                         "headline's model): e.g. a smoothing width (repeatable)")  # fmt: skip
    ap.add_argument("--interval", choices=list(cal.INTERVAL_METHODS), default="laplace")
    ap.add_argument("--bootstrap", type=int, default=32, help="replicates of --interval bootstrap")
    ap.add_argument("--observe", default="head",
                    help="recordings fitted: head (default), a comma list of head,links,servo,"
                         "scan, or design (the set cobrax design recommends)")  # fmt: skip
    ap.add_argument("--out", default="runs/bench_calibrate")
    a = ap.parse_args(argv)
    sx, sy = (float(v) for v in a.size.split(","))
    cx, cy = (float(v) for v in a.center.split(","))
    t0 = time.perf_counter()
    kinds, design_report = observation_kinds(
        a.observe, a.duration, (sx, sy), (cx, cy), a.dtype, a.set
    )
    t_design = time.perf_counter() - t0 if design_report else None
    sim = headline_simulation(a.duration, (sx, sy), (cx, cy), a.dtype, a.set)
    fit_sim = None
    if a.fit_set:  # the recordings from the truth's model, the fit with another
        fit_sim = headline_simulation(a.duration, (sx, sy), (cx, cy), a.dtype, a.set + a.fit_set)
    pset = resolve(PARAMS, sim.params)
    truth = np.asarray(TRUTH, np.float64)
    t0 = time.perf_counter()
    targets = recorded_targets(sim, truth, kinds, a.noise, a.noise_seed, fit_sim)
    t_truth = time.perf_counter() - t0
    t0 = time.perf_counter()
    init = None
    if a.init_from:
        with open(a.init_from) as f:
            fit0 = json.load(f)["fit"]
        init = np.array([[fit0[n] for n in pset.names]] * a.starts)
    res = calibrate(
        targets, PARAMS, starts=a.starts, keep=a.keep, steps=a.steps, init=init,
        prune_to=a.prune_to, prune_after=a.prune_after,
        tol=a.tol, stop=a.stop, optimizer="lm", jacobian=a.jacobian, secant_step=a.secant_step,
        search=a.search, search_generations=a.search_generations, search_sigma=a.search_sigma,
        search_patience=a.search_patience, out_dir=a.out, checkpoint_every=max(a.steps, 1),
        progress=True, interval=a.interval, bootstrap=a.bootstrap,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    # the loss at the hidden truth, by the screening program (same shapes: no new compile):
    # below the fit's, the optimiser missed it; above, the data prefer the fit
    jac_mode = res.report["settings"]["jacobian"]
    _, _, loss_only = cprog.compiled_programs(
        targets, pset, "yaw", ctarg.COMPONENTS["xyz"], "forward", jac_mode
    )
    dtype = jnp.float64 if a.dtype == "float64" else jnp.float32
    u_truth = jnp.asarray(np.tile(pset.to_raw(truth[None]), (a.starts, 1)), dtype)
    whiten = ctarg.check_sigmas(targets)
    data = cprog.target_data(targets, dtype, whiten)
    loss_truth = float(np.asarray(loss_only(u_truth, data))[0])
    dof = res.report["uncertainty"]["dof"]
    best_loss = float(res.report["best_loss"])
    out = {
        **device_meta(),
        "case": "SCM seed sand, Gait 1 0.4 Hz, forward-mode LM",
        "observe": kinds,
        "residuals_per_source": {t.kind: int(t.n_resid(3)) for t in targets},
        "design": design_report,
        "design_wall_s": t_design,
        "chi2_share": res.report.get("sources"),
        "sim_dtype": a.dtype,
        "sets": a.set,
        "fit_sets": a.fit_set,
        "params": pset.names,
        "truth": dict(zip(pset.names, truth.tolist())),
        "fit": res.as_dict(),
        "rel_error": {n: float(abs(v / tv - 1)) for n, v, tv in zip(pset.names, res.theta, truth)},
        "identifiable": dict(zip(pset.names, np.asarray(res.identifiable).tolist())),
        "starts": a.starts,
        "keep": a.keep,
        "prune_to": a.prune_to,
        "prune_after": a.prune_after if a.prune_to else None,
        "pruning": res.report.get("pruning", {}).get("kept"),
        "search": res.report.get("search"),
        "lm_steps_max": a.steps,
        "lm_tol": a.tol,
        "stop_rule": a.stop,
        "init_from": a.init_from,
        "jacobian": jac_mode,
        "secant_step": a.secant_step,
        "lm_iterations": res.report["iterations"],
        "stop_reason": res.report["stop_reason"],
        "duration_s": a.duration,
        "grid_size_m": [sx, sy],
        "recording_rate_hz": 30.0,
        "noise_m": a.noise,
        "noise_seed": a.noise_seed,
        "truth_rollout_s": t_truth,
        "calibrate_wall_s": wall,
        "calibrate_reported_wall_s": res.wall_time_s,
        "best_rmse_m": res.report.get("best_rmse_m"),
        "loss_at_truth": loss_truth,
        "delta_chi2_truth_minus_fit": (loss_truth - best_loss) * dof / best_loss,
        "interval_method": a.interval,
        "bootstrap": res.report["uncertainty"].get("bootstrap"),
        "interval_2sigma": {
            n: [float(lo), float(hi)] for n, (lo, hi) in zip(pset.names, res.interval)
        },
        "truth_inside_2sigma": {
            n: bool(lo <= tv <= hi) for n, tv, (lo, hi) in zip(pset.names, truth, res.interval)
        },
        "loss_first_last": [float(np.min(res.history[0])), float(np.min(res.history[-1]))],
        "convergence": res.report.get("convergence"),
        "timing": res.report["settings"].get("timing"),
    }
    write_json(os.path.join(a.out, "bench_calibrate.json"), out)
    print({k: out[k] for k in ("device", "starts", "keep", "calibrate_wall_s", "fit", "rel_error")})
    print("convergence:", out["convergence"], "timing:", out["timing"])
    print("truth:", {k: out[k] for k in ("delta_chi2_truth_minus_fit", "truth_inside_2sigma")})


if __name__ == "__main__":
    main()

"""CLI subcommands ``cobrax make-recording`` and ``cobrax calibrate`` (docs/model.md §8).

Register them from :mod:`cobrax.cli`'s ``build_parser`` with one line after the other
subcommands::

    from cobrax.calibrate_cli import add_parsers; add_parsers(sub)

Errors (ConfigError, RecordingError, ValueError) propagate to ``cobrax.cli.main``, which prints
one message and exits with status 2; nothing is written before validation has passed.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from cobrax import io
from cobrax.config import load_config, to_dict
from cobrax.console import say, warn_config


def _make_recording(args):
    from cobrax.recording import synthesize, write_trajectory_csv, write_tum
    from cobrax.simulate import make_simulation, run

    cfg = load_config(args.config, args.set)
    if args.rate <= 0:
        raise ValueError(f"--rate must be > 0, got {args.rate}")
    if args.noise < 0 or args.drift < 0:
        raise ValueError("--noise and --drift must be >= 0")
    fmt = args.format or ("csv" if args.out.lower().endswith(".csv") else "tum")
    warn_config(cfg, metrics=False)  # no summary metrics here
    io.check_out_file(args.out)
    t0 = time.perf_counter()
    say(f"building the simulation ({cfg.terrain.model} ground, {cfg.robot.n_links} links)...")
    simulation = make_simulation(cfg)
    _, log, _, _ = run(simulation, progress=say)
    t = np.asarray(log.t, np.float64)
    rec, (R, tr) = synthesize(
        t,
        np.asarray(log.xpos[:, 0], np.float64),
        np.asarray(log.xquat[:, 0], np.float64),
        rate_hz=args.rate,
        noise_sigma=args.noise,
        drift_rate=args.drift,
        seed=args.seed,
        source=args.out,
        return_frame=True,
    )
    (write_trajectory_csv if fmt == "csv" else write_tum)(args.out, rec)
    g = cfg.terrain
    truth = {"model": g.model}
    from cobrax.reparam import available_names, resolve

    params = simulation.params
    names = available_names(params)
    truth["parameters"] = dict(zip(names, resolve(names, params).get(params).tolist()))
    side = dict(
        recording=os.path.abspath(args.out),
        format=fmt,
        overrides=list(args.set or []),
        truth=truth,
        start_frame=dict(R=R.tolist(), t=tr.tolist()),
        rate_hz=args.rate,
        noise_sigma=args.noise,
        drift_rate=args.drift,
        seed=args.seed,
        config=to_dict(cfg),
    )
    io.write_json(args.out + ".truth.json", side)
    say(f"done in {time.perf_counter() - t0:.1f} s")
    print(f"wrote {len(rec)} samples to {args.out} and the hidden truth to {args.out}.truth.json")
    return 0


def _calibrate(args):
    from cobrax.calibrate import calibrate, prepare_target
    from cobrax.simulate import make_simulation

    recs = list(args.recorded)
    sets = list(args.recorded_set or [])
    if sets and len(sets) != len(recs):
        raise ValueError(
            f"--recorded-set given {len(sets)} times for {len(recs)} recordings; give it once per "
            f"recording (use '' for none), in the same order"
        )
    targets = []
    for i, path in enumerate(recs):
        extra = [s for s in (sets[i].split(",") if sets else []) if s.strip()]
        cfg = load_config(args.config, list(args.set or []) + extra)
        targets.append((cfg, path))
    init_ranges = {}
    for s in args.init_range or []:
        name, _, rng = s.partition("=")
        lo, _, hi = rng.partition(":")
        try:
            init_ranges[name.strip()] = (float(lo), float(hi))
        except ValueError:
            raise ValueError(f"--init-range {s!r}: expected name=lo:hi") from None
    warn_config(*(cfg for cfg, _ in targets), metrics=False)  # fits the whole trajectory
    io.check_out_dir(args.out)  # not cleared: it may hold the checkpoints --resume continues
    # validate every recording before any simulation is built or anything written
    say(f"reading {len(targets)} recording(s) and building their simulations...")
    prepared = []
    for cfg, path in targets:
        simulation = make_simulation(cfg)
        prepared.append(prepare_target(simulation, path, time_offset=args.time_offset))
    res = calibrate(
        prepared,
        args.params,
        starts=args.starts,
        keep=args.keep,
        prune_to=args.prune_to,
        prune_after=args.prune_after,
        steps=args.steps,
        tol=args.tol,
        stop=args.stop,
        basin_ratio=args.basin_ratio,
        lr=args.lr,
        seed=args.seed,
        optimizer=args.optimizer,
        align_mode=args.align,
        components=args.components,
        grad=args.grad,
        jacobian=args.jacobian,
        secant_step=args.secant_step,
        init_ranges=init_ranges or None,
        out_dir=args.out,
        resume=args.resume,
        checkpoint_every=args.checkpoint_every,
        max_steps_this_run=args.max_steps_this_run,
        interval=args.interval,
        ident_factor=args.ident_factor,
    )
    if res is None:
        say(f"stopped early; resume with --resume (checkpoints in {args.out}/checkpoints)")
        return 0
    rep = res.report
    bad = rep["identifiability"]["unidentifiable_parameters"]
    # stdout: JSON only; the same in words on stderr
    result = dict(parameters=rep["parameters"], best_loss=rep["best_loss"])
    result.update(iterations=rep["iterations"], stop_reason=rep["stop_reason"])
    print(json.dumps(dict(result, unidentifiable_parameters=bad), indent=2))
    say(f"stopped after {rep['iterations']} iterations: {rep['stop_reason']}")
    if bad:
        say(f"unidentifiable from these data: {', '.join(bad)}")
    say(f"report in {args.out}/calibration.json, plot in {args.out}/fit.png")
    return 0


def add_parsers(subparsers) -> None:
    """Register ``make-recording`` and ``calibrate`` on an argparse subparsers object."""
    from cobrax.cli import SET_HELP, add_command

    m = add_command(
        subparsers,
        "make-recording",
        "simulate a hidden truth and write a synthetic recording",
        "Simulate the config (the hidden truth), sample the head pose at --rate in a random "
        "start frame with optional noise and drift, and write it as a TUM or CSV recording, with "
        "the truth (parameters, start frame, config) beside it in FILE.truth.json.",
    )
    m.add_argument("config", help="YAML config of the hidden truth")
    m.add_argument("--out", required=True, metavar="FILE", help="recording file (.tum or .csv)")
    m.add_argument(
        "--format", choices=["tum", "csv"], help="file format (default: from the extension)"
    )
    m.add_argument("--rate", type=float, default=30.0, help="recording rate [Hz]")
    m.add_argument("--noise", type=float, default=0.0, help="position noise σ [m]")
    m.add_argument("--drift", type=float, default=0.0, help="linear drift rate [m/s]")
    m.add_argument("--seed", type=int, default=0, help="seed of the start frame and the noise")
    m.add_argument(
        "--set", action="append", metavar="KEY=VALUE", help="hidden-truth override; " + SET_HELP
    )
    m.set_defaults(fn=_make_recording)

    c = add_command(
        subparsers,
        "calibrate",
        "fit ground/soil parameters to recordings",
        "Fit ground or soil parameters of the config so the simulated head trajectory matches "
        "the recorded ones (TUM or CSV), by Levenberg-Marquardt (or an optax optimiser) from "
        "several starts, with uncertainties and identifiability. Writes calibration.json and "
        "fit.png to --out; checkpoints in OUT/checkpoints let --resume continue an interrupted "
        "run.",
    )
    c.add_argument("config", help="YAML config of the simulation to fit")
    c.add_argument(
        "--recorded", nargs="+", required=True, metavar="FILE", help="recordings (.tum or .csv)"
    )
    c.add_argument(
        "--recorded-set",
        action="append",
        metavar="K=V[,K=V]",
        help="per-recording config overrides, once per --recorded file, in order",
    )
    c.add_argument("--params", required=True, help="comma-separated names, e.g. kphi,n,c,phi,k")
    c.add_argument("--starts", type=int, default=4, help="initial guesses (multi-start)")
    c.add_argument(
        "--keep",
        type=int,
        help="evaluate the loss at all --starts initial guesses (forward only) and optimise "
        "the KEEP best (default: all)",
    )
    c.add_argument(
        "--prune-to",
        type=int,
        metavar="N",
        help="LM: after --prune-after iterations go on with only the N starts of lowest loss "
        "(fewer than the kept starts; their program compiles meanwhile). Recorded for --resume",
    )
    c.add_argument("--prune-after", type=int, default=3, metavar="K", help="see --prune-to")
    c.add_argument("--steps", type=int, default=100, help="most LM/optimizer iterations")
    c.add_argument(
        "--tol",
        type=float,
        default=1e-4,
        help="LM convergence tolerance: a start stops when an accepted step changes the loss by "
        "<= TOL (relative), the residual's |cos| with every Jacobian column is <= TOL, or the "
        "next step is <= TOL in every raw parameter; the run stops when all kept starts have "
        "(0: run all --steps; see also --stop)",
    )
    c.add_argument(
        "--stop",
        choices=["all", "best", "settled"],
        default="all",
        help="run-level stop rule (LM only). all: stop when every kept start has converged. "
        "best: also stop as soon as the start with the lowest loss has converged and every "
        "start still moving has a loss >= --basin-ratio times the best's (taken to be in worse "
        "basins; every start costs the same per iteration) or within 10%% and 4 chi2 units of "
        "it (confirming it), so a moving start in between is waited for; a slow start that "
        "would have ended lower is missed. settled: best's rules, and also stop when the "
        "lowest loss has fallen by less than 1 unit of chi2 (N dL / sigma2) over the last 3 "
        "iterations and the best start's next step predicts less (a fit converged at the noise "
        "level). Recorded "
        "for --resume",
    )
    c.add_argument(
        "--basin-ratio",
        type=float,
        default=2.0,
        metavar="R",
        help="--stop best: a still-moving start whose (mean-square) loss is >= R times the best "
        "converged start's no longer keeps the run going (R > 1; default 2)",
    )
    c.add_argument("--lr", type=float, default=0.05, help="learning rate of the optax optimisers")
    c.add_argument("--seed", type=int, default=0, help="seed of the initial guesses")
    c.add_argument(
        "--optimizer", default="lm", help="lm (Levenberg–Marquardt) | adam | adamw | sgd | lion"
    )
    c.add_argument(
        "--align",
        choices=["yaw", "se3"],
        default="yaw",
        help="unknown start frame of the recordings: yaw and translation, or a full rigid motion",
    )
    c.add_argument(
        "--components",
        choices=["xyz", "xy"],
        default="xyz",
        help="head position components fitted",
    )
    c.add_argument(
        "--grad",
        choices=["forward", "reverse"],
        default="forward",
        help="forward-mode Jacobian, or reverse mode through a checkpointed rollout",
    )
    c.add_argument(
        "--jacobian",
        choices=["auto", "tangent", "secant", "onesided"],
        default="auto",
        help="LM Jacobian: forward-mode tangents, or central differences at --secant-step "
        "(2P+1 rollouts per start; for long horizons, see cobrax.calibrate), or one-sided ones "
        "(P+1; the covariance still central); auto: secant on SCM, tangent otherwise",
    )
    c.add_argument("--secant-step", type=float, default=0.05, help="raw (log/logit) units")
    c.add_argument(
        "--interval",
        choices=["laplace", "profile"],
        default="laplace",
        help="2-sigma intervals: laplace (local curvature, no extra rollouts) or profile "
        "(profile likelihood, delta chi2 = 4 with the other parameters re-optimised; follows a "
        "curved valley; costs rounds of Jacobian evaluations of the kept starts' batch)",
    )
    c.add_argument(
        "--ident-factor",
        type=float,
        default=10.0,
        metavar="F",
        help="identifiable iff the 2-sigma interval is finite and F times narrower than the "
        "prior range (logit: bounds; log: the initial-guess range, in log units)",
    )
    c.add_argument("--time-offset", type=float, default=0.0, help="recording − sim time [s]")
    c.add_argument(
        "--init-range",
        action="append",
        metavar="NAME=LO:HI",
        help="draw the initial guesses of parameter NAME from [LO, HI] (repeatable)",
    )
    c.add_argument(
        "--set", action="append", metavar="KEY=VALUE", help="for every recording: " + SET_HELP
    )
    c.add_argument("--out", required=True, metavar="DIR", help="output folder")
    c.add_argument(
        "--resume",
        action="store_true",
        help="continue from the last checkpoint in OUT/checkpoints (same settings)",
    )
    c.add_argument(
        "--checkpoint-every", type=int, default=10, help="iterations between checkpoints"
    )
    c.add_argument(
        "--max-steps-this-run",
        type=int,
        metavar="K",
        help="stop after K iterations of this run, leaving a checkpoint for --resume",
    )
    c.set_defaults(fn=_calibrate)

"""CLI subcommands ``cobrax make-recording``, ``cobrax calibrate`` and ``cobrax design``
(docs/model.md §8, docs/calibration.md).

Register them from :mod:`cobrax.cli`'s ``build_parser`` with one line after the other
subcommands::

    from cobrax.calibrate_cli import add_parsers; add_parsers(sub)

Errors (ConfigError, RecordingError, ValueError) propagate to ``cobrax.cli.main``, which prints
one message and exits with status 2; nothing is written before validation has passed.
"""

from __future__ import annotations

import dataclasses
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
    extra = _check_extra_outputs(args, cfg)
    t0 = time.perf_counter()
    say(f"building the simulation ({cfg.terrain.model} ground, {cfg.robot.n_links} links)...")
    simulation = make_simulation(cfg)
    final, log, _, _ = run(simulation, progress=say)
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
    if args.noise > 0 and args.drift == 0:  # white noise alone: the file states its sigma
        rec = dataclasses.replace(rec, sigma=float(args.noise))
    for path in [args.out, *(extra[k] for k in ("links", "servo", "scan") if k in extra)]:
        io.make_parent(path)  # checked writable before the simulation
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
    side.update(_write_extra_outputs(args, cfg, extra, simulation, log, final))
    io.write_json(args.out + ".truth.json", side)
    say(f"done in {time.perf_counter() - t0:.1f} s")
    print(f"wrote {len(rec)} samples to {args.out} and the hidden truth to {args.out}.truth.json")
    return 0


def _check_extra_outputs(args, cfg) -> dict:
    """The extra observation files of ``make-recording`` (kind -> path), validated before the
    simulation runs: a scan only on SCM ground, link names known."""
    from cobrax.observations import link_names

    out = {}
    for kind, path in (("links", args.links_out), ("servo", args.servo_out),
                       ("scan", args.scan_out)):  # fmt: skip
        if path is not None:
            io.check_out_file(path)
            out[kind] = path
    if "scan" in out and cfg.terrain.model != "scm":
        raise ValueError(
            f"--scan-out: a terrain scan needs SCM ground (terrain.model: scm), the config is "
            f"on {cfg.terrain.model!r} ground, which does not deform"
        )
    known = link_names(cfg.robot.n_links)
    names = [n.strip() for n in (args.links or ",".join(known)).split(",") if n.strip()]
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise ValueError(f"--links: unknown link name(s) {bad}; expected names among {known}")
    out["link_ids"] = [known.index(n) for n in names]
    for nm in ("link_noise", "scan_noise"):
        v = getattr(args, nm)
        if v is not None and v < 0:
            raise ValueError(f"--{nm.replace('_', '-')} must be >= 0, got {v}")
    if args.servo_rate is not None and args.servo_rate <= 0:
        raise ValueError(f"--servo-rate must be > 0, got {args.servo_rate}")
    return out


def _write_extra_outputs(args, cfg, extra, simulation, log, final) -> dict:
    """Write the link-pose, servo and scan files asked for; their entries of FILE.truth.json."""
    from cobrax import observations as ob

    side = {}
    t = np.asarray(log.t, np.float64)
    seed = args.seed + 1  # the head recording's start frame and noise stay those of --seed
    if "links" in extra:
        noise = args.noise if args.link_noise is None else args.link_noise
        rec, (R, tr) = ob.synthesize_link_poses(
            t, log.xpos, log.xquat, extra["link_ids"], rate_hz=args.rate, noise_sigma=noise,
            seed=seed, source=extra["links"], return_frame=True,
        )  # fmt: skip
        ob.write_link_poses(extra["links"], rec)
        side["links"] = dict(path=os.path.abspath(extra["links"]), noise_sigma=noise,
                             start_frame=dict(R=R.tolist(), t=tr.tolist()))  # fmt: skip
        print(f"wrote {len(rec)} link-pose rows to {extra['links']}")
    if "servo" in extra:
        rate = args.rate if args.servo_rate is None else args.servo_rate
        kt = cfg.robot.torque_constant
        rec = ob.synthesize_servo_log(
            t, log.q, log.torque, rate_hz=rate, torque_constant=kt, seed=seed + 1,
            source=extra["servo"],
        )  # fmt: skip
        ob.write_servo_log(extra["servo"], rec)
        side["servo"] = dict(path=os.path.abspath(extra["servo"]), rate_hz=rate,
                             torque_constant=kt)  # fmt: skip
        print(f"wrote {len(rec)} servo rows to {extra['servo']}")
    if "scan" in extra:
        g = simulation.model.ground
        noise = args.scan_noise or 0.0
        level = g.heights(simulation.params.ground, final.ground)
        scan = ob.synthesize_scan(
            *g.node_axes(), np.asarray(level, np.float64),
            noise_sigma=noise, seed=seed + 2, source=extra["scan"],
        )  # fmt: skip
        ob.write_scan(extra["scan"], scan)
        side["scan"] = dict(path=os.path.abspath(extra["scan"]), noise_sigma=noise)
        print(f"wrote a {g.ny} x {g.nx} terrain scan to {extra['scan']}")
    return side


#: keys of a ``--recorded KEY=VALUE,...`` spec
RECORDED_KEYS = (
    "kind", "path", "sigma", "weight", "time_offset", "sigma_q", "sigma_current",
    "torque_constant",
)  # fmt: skip


def parse_recorded(spec: str) -> dict:
    """One ``--recorded`` item: a plain path (a head trajectory, .tum/.txt/.csv) or
    ``kind=K,path=P[,sigma=S][,weight=W][,time_offset=T]`` (servo: ``sigma_q``,
    ``sigma_current``, ``torque_constant`` instead of ``sigma``). ValueError naming the item."""
    from cobrax.observations import KINDS

    if "=" not in spec:
        return dict(kind="head", path=spec)
    out: dict = {}
    for tok in spec.split(","):
        key, eq, val = tok.partition("=")
        key = key.strip()
        if not eq or key not in RECORDED_KEYS:
            raise ValueError(
                f"--recorded {spec!r}: {tok!r} is not KEY=VALUE with KEY one of {RECORDED_KEYS}"
            )
        if key in out:
            raise ValueError(f"--recorded {spec!r}: {key} given twice")
        if key in ("kind", "path"):
            out[key] = val.strip()
        else:
            try:
                out[key] = float(val)
            except ValueError:
                raise ValueError(f"--recorded {spec!r}: {key}={val!r} is not a number") from None
    if "path" not in out:
        raise ValueError(f"--recorded {spec!r}: path=... is missing")
    kind = out.setdefault("kind", "head")
    if kind not in KINDS:
        raise ValueError(f"--recorded {spec!r}: kind {kind!r} is not one of {list(KINDS)}")
    servo_only = {"sigma_q", "sigma_current", "torque_constant"} & set(out)
    if servo_only and kind != "servo":
        raise ValueError(f"--recorded {spec!r}: {sorted(servo_only)} apply to kind=servo only")
    if kind == "servo" and "sigma" in out:
        raise ValueError(f"--recorded {spec!r}: kind=servo takes sigma_q= and sigma_current=")
    if kind == "scan" and "time_offset" in out:
        raise ValueError(f"--recorded {spec!r}: a scan has no time (time_offset)")
    return out


def _prepare_kwargs(item: dict, time_offset: float) -> dict:
    kw = {k: v for k, v in item.items() if k not in ("kind", "path")}
    if item["kind"] != "scan":
        kw.setdefault("time_offset", time_offset)
    return kw


def _calibrate(args):
    from cobrax.calibrate import calibrate
    from cobrax.calibrate.targets import prepare
    from cobrax.simulate import make_simulation

    recs = [parse_recorded(s) for s in args.recorded]
    sets = list(args.recorded_set or [])
    if sets and len(sets) != len(recs):
        raise ValueError(
            f"--recorded-set given {len(sets)} times for {len(recs)} recordings; give it once per "
            f"recording (use '' for none), in the same order"
        )
    targets = []
    for i, item in enumerate(recs):
        extra = [s for s in (sets[i].split(",") if sets else []) if s.strip()]
        cfg = load_config(args.config, list(args.set or []) + extra)
        targets.append((cfg, item, tuple(extra)))
    init_ranges = {}
    for s in args.init_range or []:
        name, _, rng = s.partition("=")
        lo, _, hi = rng.partition(":")
        try:
            init_ranges[name.strip()] = (float(lo), float(hi))
        except ValueError:
            raise ValueError(f"--init-range {s!r}: expected name=lo:hi") from None
    warn_config(*(cfg for cfg, _, _ in targets), metrics=False)  # fits the whole trajectory
    io.check_out_dir(args.out)  # not cleared: it may hold the checkpoints --resume continues
    # validate every recording before any simulation is built or anything written
    say(f"reading {len(targets)} recording(s) and building their simulations...")
    prepared, sims = [], {}
    for cfg, item, extra in targets:
        if item["kind"] == "scan" and cfg.terrain.model != "scm":
            raise ValueError(
                f"--recorded {item['path']}: a terrain scan needs SCM ground (terrain.model: "
                f"scm), the config is on {cfg.terrain.model!r} ground, which does not deform"
            )
        if extra not in sims:  # the recordings of one config share one simulation (one rollout)
            sims[extra] = make_simulation(cfg)
        kw = _prepare_kwargs(item, args.time_offset)
        prepared.append(prepare(item["kind"], sims[extra], item["path"], **kw))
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
        search=args.search,
        search_generations=args.search_generations,
        search_sigma=args.search_sigma,
        search_patience=args.search_patience,
        init_ranges=init_ranges or None,
        out_dir=args.out,
        resume=args.resume,
        checkpoint_every=args.checkpoint_every,
        max_steps_this_run=args.max_steps_this_run,
        interval=args.interval,
        bootstrap=args.bootstrap,
        bootstrap_starts=args.bootstrap_starts,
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
    # True / False against the recordings' stated σ; None without σ (nothing to compare with)
    at_noise = rep.get("noise_check", {}).get("at_noise_level")
    result.update(unidentifiable_parameters=bad, at_noise_level=at_noise)
    print(json.dumps(result, indent=2))
    say(f"stopped after {rep['iterations']} iterations: {rep['stop_reason']}")
    if bad:
        say(f"unidentifiable from these data: {', '.join(bad)}")
    note = rep["uncertainty"].get("coverage_note")
    if note:
        say(f"note: {note}")
    if at_noise is False:
        say(f"note: {rep['noise_check']['note']}")
    say(f"report in {args.out}/calibration.json, plot in {args.out}/fit.png")
    return 0


def _parse_at(spec: str | None) -> dict[str, float]:
    out = {}
    for tok in (spec or "").split(","):
        if not tok.strip():
            continue
        key, eq, val = tok.partition("=")
        try:
            out[key.strip()] = float(val)
        except ValueError:
            eq = ""
        if not eq:
            raise ValueError(f"--at: {tok!r} is not NAME=VALUE with a number")
    return out


def _design(args):
    from cobrax.design import design, load_candidates

    cfg = load_config(args.config, args.set)
    at = _parse_at(args.at)
    cands = load_candidates(args.candidates, cfg.robot.n_links) if args.candidates else None
    out = None
    if args.out:
        io.check_out_dir(args.out)
        out = os.path.join(args.out, "design.json")
    t0 = time.perf_counter()
    rep = design(
        args.config, args.params, cands, sets=args.set or (), at=at, jacobian=args.jacobian,
        secant_step=args.secant_step, ident_factor=args.ident_factor, seed=args.seed,
        progress=say,
    )  # fmt: skip
    rep["wall_s"] = time.perf_counter() - t0
    names = rep["parameters"]
    w = max(len(c["name"]) for c in rep["candidates"]) + 2
    print("expected 2-sigma width ratio (prior range / interval; identifiable at >= "
          f"{rep['ident_factor']:g}), each candidate alone:")  # fmt: skip
    print(" " * w + "".join(f"{n:>10}" for n in names))
    for c in sorted(rep["candidates"], key=lambda c: rep["ranking"].index(c["name"])):
        cells = [f"{r:10.3g}" if r is not None else f"{'-':>10}" for r in c["width_ratio"]]
        print(f"{c['name']:<{w}}" + "".join(cells))
    print("smallest set, added greedily:")
    for s in rep["selection"]:
        ok = [n for n, o in zip(names, s["identifiable"]) if o]
        print(f"  + {s['add']:<{w}} identifiable: {', '.join(ok) or 'none'}")
    last = rep["selection"][-1]
    if rep["complete"]:
        print(f"all {len(names)} parameters identifiable with {len(rep['selection'])} of "
              f"{len(rep['candidates'])} candidates")  # fmt: skip
    else:
        miss = [n for n, o in zip(names, last["identifiable"]) if not o]
        print(f"not identifiable even with every candidate: {', '.join(miss)}")
    if rep.get("note"):
        say(f"note: {rep['note']}")
    if rep.get("step_check", {}).get("note"):
        say(f"note: {rep['step_check']['note']}")
    if out:
        io.write_json(out, rep)
        print(f"wrote {out}")
    return 0


def add_parsers(subparsers) -> None:
    """Register ``make-recording``, ``calibrate`` and ``design`` on an argparse subparsers
    object."""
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
    m.add_argument("--links-out", metavar="FILE", help="also write motion capture of --links (CSV)")
    m.add_argument(
        "--links", metavar="NAMES", help="tracked links for --links-out, e.g. link0,link5 (all)"
    )
    m.add_argument("--link-noise", type=float, help="link position noise σ [m] (default --noise)")
    m.add_argument(
        "--servo-out", metavar="FILE", help="also write servo telemetry (position, current; CSV)"
    )
    m.add_argument("--servo-rate", type=float, help="servo log rate [Hz] (default --rate)")
    m.add_argument(
        "--scan-out", metavar="FILE", help="also write the final SCM height field as a scan (.npz)"
    )
    m.add_argument("--scan-noise", type=float, help="scan height noise σ [m] (default 0)")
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
        "--recorded",
        nargs="+",
        action="extend",
        required=True,
        metavar="FILE|SPEC",
        help="recordings (repeatable): a head trajectory FILE (.tum or .csv), or "
        "kind=head|links|servo|scan,path=FILE[,sigma=S][,weight=W][,time_offset=T] "
        "(servo: sigma_q=RAD,sigma_current=A[,torque_constant=NM_PER_A]); the noise sigma "
        "defaults to the file header's; combining kinds needs a sigma for each. Recordings "
        "with the same --recorded-set share one simulation",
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
        "the KEEP best (default: all; with --search, the KEEP lowest points it found, default "
        "4)",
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
        "--search",
        choices=["none", "cmaes"],
        default="none",
        help="a global search before the local fit: cmaes runs CMA-ES with a population of "
        "--starts (each generation one batch of forward rollouts) and starts the LM from the "
        "--keep lowest points it found (default 4); for SCM ground with precise data, where "
        "the loss is dented at every scale and multi-start LM stops in the first dent. "
        "Recorded for --resume",
    )
    c.add_argument(
        "--search-generations",
        type=int,
        default=40,
        metavar="G",
        help="--search: most generations (default 40)",
    )
    c.add_argument(
        "--search-sigma",
        type=float,
        default=0.25,
        metavar="S",
        help="--search: the initial spread, as a fraction of each parameter's initial-guess "
        "range in raw units (default 0.25)",
    )
    c.add_argument(
        "--search-patience",
        type=int,
        default=15,
        metavar="K",
        help="--search: end once the lowest loss has fallen by less than one chi2 unit over "
        "K generations (default 15)",
    )
    c.add_argument(
        "--interval",
        choices=["auto", "laplace", "profile", "bootstrap"],
        default="auto",
        help="2-sigma intervals: auto (default: bootstrap on SCM ground, where the loss is "
        "rough at the interval's scale, laplace elsewhere), laplace (local curvature, no extra "
        "rollouts), profile "
        "(profile likelihood, delta chi2 = 4 with the other parameters re-optimised; follows a "
        "curved valley; costs rounds of Jacobian evaluations of the kept starts' batch) or "
        "bootstrap (the fit repeated on --bootstrap recordings synthesised at the estimate; "
        "held the truth at its nominal rate on SCM, where the other two undercover; costs "
        "--bootstrap more one-start fits)",
    )
    c.add_argument(
        "--bootstrap",
        type=int,
        default=32,
        metavar="B",
        help="replicates of --interval bootstrap (>= 3)",
    )
    c.add_argument(
        "--bootstrap-starts",
        choices=["fit", "best"],
        default="fit",
        help="each bootstrap replicate's start: the fit's optimised starts in turn (the "
        "procedure repeated; with --search, each replicate repeats the search first) or the "
        "best start's initial guess (cheaper; undercovers on a rough loss)",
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

    d = add_command(
        subparsers,
        "design",
        "rank candidate experiments by the parameter uncertainty they would give",
        "At a prior guess of the parameters, compute each candidate experiment's Fisher "
        "information (the calibration's own residual and Jacobian: noise-free synthetic "
        "recordings of the observations it records, weighted by their noise sigma), rank the "
        "candidates by the expected 2-sigma intervals, and print the smallest set (added "
        "greedily) that makes every parameter identifiable. Without --candidates: one candidate "
        "per observation kind (head, links, servo, and scan on SCM) of the config's experiment.",
    )
    d.add_argument("config", help="YAML config of the experiment (and the prior guess)")
    d.add_argument("--params", required=True, help="comma-separated names, e.g. kphi,n,c,phi,k")
    d.add_argument(
        "--candidates",
        metavar="FILE",
        help="YAML list of candidates: name, set (config overrides), observe (kinds with "
        "rate_hz, sigma; see docs/calibration.md)",
    )
    d.add_argument(
        "--at", metavar="NAME=V,...", help="prior guess of some parameters (default: the config's)"
    )
    d.add_argument(
        "--jacobian",
        choices=["auto", "tangent", "secant"],
        default="auto",
        help="forward-mode tangents or central differences at --secant-step (auto: secant on "
        "SCM, tangent otherwise)",
    )
    d.add_argument("--secant-step", type=float, default=0.05, help="raw (log/logit) units")
    d.add_argument(
        "--ident-factor",
        type=float,
        default=10.0,
        metavar="F",
        help="identifiable iff the expected 2-sigma interval is F times narrower than the prior "
        "range",
    )
    d.add_argument("--seed", type=int, default=0, help="seed of the synthetic start frames")
    d.add_argument(
        "--set", action="append", metavar="KEY=VALUE", help="for every candidate: " + SET_HELP
    )
    d.add_argument("--out", metavar="DIR", help="also write DIR/design.json")
    d.set_defaults(fn=_design)

"""Command line: ``cobrax COMMAND`` (simulate, export-model, render, make-recording, calibrate,
tumble, sweep, bench).

Errors in input (the config, an option, an unwritable output location) exit with status 2 and
one message naming the field or file, before any work and with nothing written; warnings and
progress go to stderr, so stdout holds only the result. Ctrl-C exits with status 130."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import cobrax  # noqa: F401  (JAX/XLA settings before any JAX work)
from cobrax import io
from cobrax.config import ConfigError, load_config
from cobrax.console import say, warn_config


def _simulate(args):
    overrides = list(args.set or [])
    if args.duration is not None:
        overrides.append(f"sim.duration={args.duration}")
    cfg = load_config(args.config, overrides)
    out = args.out or cfg.output.dir
    warn_config(cfg)
    io.check_out_dir(out, clear=("summary.json",))
    t0 = time.perf_counter()
    from cobrax.simulate import simulate

    say(f"building the simulation ({cfg.terrain.model} ground, {cfg.robot.n_links} links)...")
    s = simulate(cfg, out, progress=say)
    say(f"done in {time.perf_counter() - t0:.1f} s")
    keys = [
        "name",
        "terrain",
        "diverged",
        "divergence_reason",
        "net_displacement",
        "displacement_per_cycle",
        "mean_speed",
        "heading_deg",
        "total_mean_normal_force",
        "max_penetration",
        "steps",
        "wall_time_s",
    ]
    print(json.dumps({k: s[k] for k in keys}, indent=2))
    files = ["rollout.npz", "head.csv", "config.json"]
    if cfg.output.plot:
        files += ["summary.png"] + (["sinkage.png"] if cfg.terrain.model == "scm" else [])
    say(f"outputs in {out}/ ({', '.join([*files, 'summary.json'])})")
    return 1 if s["diverged"] else 0


def _export(args):
    cfg = load_config(args.config, args.set) if args.config else load_config(None, args.set, raw={})
    io.check_out_file(args.out)
    from cobrax.robot import to_mjcf, to_urdf

    rcfg = cfg.robot.to_robot_config(cfg.sim.dt, cfg.sim.gravity)
    io.write_text(args.out, (to_mjcf if args.format == "mjcf" else to_urdf)(rcfg))
    print(f"wrote {args.format} model to {args.out}")
    return 0


def _tumble(args):
    from cobrax.config import safe_load

    try:
        with open(args.config) as f:
            raw = safe_load(f)
    except OSError as e:
        raise ConfigError(f"{args.config}: cannot read config: {e.strerror}") from None
    if raw is None:
        raise ConfigError(f"{args.config}: the config is empty; start from configs/tumble_*.yaml")
    if not isinstance(raw, dict):
        raise ConfigError(f"{args.config}: top level must be a mapping")
    from cobrax.config import apply_overrides

    raw = apply_overrides(raw, args.set or [])
    from cobrax.tumbling import run_tumble

    out = args.out or raw.get("output", {}).get("dir", "runs/tumble_rigid")
    io.check_out_dir(out, clear=("summary.json",))  # a DEM run's checkpoint stays
    t0 = time.perf_counter()
    summary = run_tumble(
        raw, out, duration=args.duration, progress=not args.quiet, max_wall_s=args.max_wall
    )
    if not summary.get("complete", True):
        say("stopped early with a checkpoint; rerun the same command to resume")
    elif summary.get("ended") == "edge_of_bed":
        say(
            f"the body reached the edge of the bed after {summary['duration']:.2f} s of drive; "
            f"the run ends there"
        )
    if not args.quiet:
        say(f"done in {time.perf_counter() - t0:.1f} s")
    # stdout: the summary as JSON, whole (the config it echoes is in OUT/summary.json)
    print(json.dumps({k: v for k, v in summary.items() if k != "config"}, indent=2, default=str))
    say(f"outputs in {out}/")
    return 0


def _sweep(args):
    from cobrax import sweep as sw

    spec = sw.make_spec(args.grid, args.random, args.n, args.seed)
    if args.plot_metric not in sw.NUMERIC_METRICS:
        raise ConfigError(
            f"--plot-metric {args.plot_metric!r}: expected one of {', '.join(sw.NUMERIC_METRICS)}"
        )
    if args.chunk is not None and args.chunk < 1:
        raise ConfigError(f"--chunk: must be >= 1, got {args.chunk}")
    sw.maybe_initialize_distributed()  # COBRAX_DISTRIBUTED=1: before any JAX computation
    cfg = load_config(args.config, args.set or [])
    warn_config(cfg)
    io.check_out_dir(args.out)
    from cobrax.simulate import make_simulation

    simulation = make_simulation(cfg)
    variations = spec.variations()
    sw.resolve(simulation.params, variations)  # unknown names fail here, before any work
    rows = sw.run_sweep(
        simulation,
        variations,
        chunk=args.chunk,
        out_dir=args.out,
        progress=not args.quiet,
        spec=spec,
        plot_metric=args.plot_metric,
    )
    n_bad = sum(r["diverged"] for r in rows)
    print(
        f"{len(rows)} variants, {n_bad} diverged; outputs in {args.out}/ "
        "(sweep.csv, sweep.json, sweep.png)"
    )
    return 0


def _render(args):
    from cobrax.render import GLUnavailable, render_run

    io.check_out_file(args.out)
    try:
        r = render_run(
            args.run_dir,
            args.out,
            fps=args.fps,
            width=args.width,
            height=args.height,
            start=args.start,
            end=args.end,
        )
    except GLUnavailable as e:
        print(f"cobrax: error: {e}", file=sys.stderr)
        return 2
    print(
        f"wrote {r['frames']} frames ({r['t_range'][0]:g}-{r['t_range'][1]:g} s, {r['fps']:g} fps, "
        f"{r['size'][0]}x{r['size'][1]}) to {r['path']} ({r['bytes'] / 1e6:.2f} MB)"
    )
    return 0


def _params(args):
    """The parameter registry; with a config, the leaf each name addresses in its simulation."""
    from cobrax.reparam import registry

    params = None
    if args.config:
        from cobrax.simulate import make_simulation

        params = make_simulation(load_config(args.config, args.set)).params
    rows = registry(params)
    if params is not None:
        rows = [r for r in rows if r["path"] is not None]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    where = "path" if params is not None else "scope"
    w = max(len(r["name"]) for r in rows)
    wp = max(len(str(r[where])) for r in rows)
    for r in rows:
        lo, hi = r["bounds"]
        bounds = f"({lo:g}, {'inf' if hi is None else f'{hi:g}'})"
        print(f"{r['name']:<{w}}  {r[where]:<{wp}}  {r['transform']:<5}  {bounds:<11}  "
              f"{r['unit']:<10}  {r['doc']}")  # fmt: skip
    return 0


def _csv(kind):
    def parse(text):
        try:
            return [kind(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {kind.__name__}s") from None

    return parse


def _checkpoints(text):
    table = {"none": False, "false": False, "interval": True, "true": True, "sqrt": "sqrt"}
    out = []
    for x in text.split(","):
        if x.strip().lower() not in table:
            raise argparse.ArgumentTypeError(f"checkpoint {x!r}: choose from none, interval, sqrt")
        out.append(table[x.strip().lower()])
    return out


def _bench(args):
    from cobrax import bench

    out = args.out or bench.default_out()
    io.check_out_file(out)
    bench.run_bench(
        out,
        terrains=args.terrains,
        batches=args.batches,
        steps=args.steps,
        repeats=args.repeats,
        scm_batches=args.scm_batches,
        scm_steps=args.scm_steps,
        grad_terrains=args.grad,
        grad_batch=args.grad_batch,
        grad_duration=args.grad_duration,
        grad_checkpoints=args.grad_checkpoints,
        horizons=args.horizons,
        horizon_checkpoints=args.horizon_checkpoints,
        config=args.config,
        sets=args.set or [],
    )

    plots = [
        p for p in (out.rsplit(".", 1)[0] + x for x in (".png", "_memory.png")) if os.path.exists(p)
    ]
    print(f"results in {out}" + (f" (plots: {', '.join(plots)})" if plots else ""))
    return 0


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default where it has one worth showing (not None or a store_true's
    False) and its help text does not state it already."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if "default" in text.lower() or d is None or d is False or d is argparse.SUPPRESS:
            return text
        if not action.option_strings and action.nargs not in ("?", "*"):
            return text
        if isinstance(d, list):
            return text + f" (default: {','.join(map(str, d)) or 'none'})"
        return text + " (default: %(default)s)"


def add_command(sub, name, help, description=None):
    """A subcommand with its one-line ``help`` (in ``cobrax --help``) and a ``description``
    (its own --help; default: the help line)."""
    return sub.add_parser(
        name, help=help, description=description or help, formatter_class=HelpFormatter
    )


SET_HELP = "override a config field (repeatable), e.g. gait.freq=0.3 or terrain.model=scm"


def build_parser():
    p = argparse.ArgumentParser(
        prog="cobrax",
        description="Simulate the COBRA snake robot on rigid, compliant and deformable (SCM) "
        "ground with MuJoCo MJX, calibrate ground parameters to recordings, sweep and benchmark. "
        "Input errors exit with status 2 and one message, before any work; progress and "
        "warnings go to stderr, results to stdout. 'cobrax COMMAND --help' for each command.",
        formatter_class=HelpFormatter,
    )
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND", help="what to run")
    s = add_command(
        sub,
        "simulate",
        "run one rollout from a YAML config",
        "Run one rollout of the robot on the config's terrain (rigid, compliant, SCM or DEM) and "
        "write rollout.npz, head.csv, config.json, summary.png (and sinkage.png on SCM) and, last, "
        "summary.json to the output folder; an old summary.json there is removed first. The "
        "summary's main numbers are printed on stdout as JSON; progress goes to stderr. Exit "
        "status 1 if the rollout diverged.",
    )
    s.add_argument("config", help="YAML config (see configs/*.yaml)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    s.add_argument(
        "--duration", type=float, metavar="S", help="simulated seconds (default: sim.duration)"
    )
    s.add_argument("--out", metavar="DIR", help="output folder (default: output.dir)")
    s.set_defaults(fn=_simulate)
    e = add_command(
        sub,
        "export-model",
        "write the robot as MJCF or URDF",
        "Write the robot model (links, joints, actuators) built from a config's robot section as "
        "a MuJoCo MJCF or a URDF file.",
    )
    e.add_argument("--format", choices=["mjcf", "urdf"], required=True, help="file format")
    e.add_argument("--out", required=True, metavar="FILE", help="file to write")
    e.add_argument(
        "--config", help="config whose robot section to use (default: docs/model.md §1's robot)"
    )
    e.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    e.set_defaults(fn=_export)
    r = add_command(
        sub,
        "render",
        "render a run directory (robot + terrain) to .gif or .mp4 (MuJoCo offscreen GL)",
        "Render RUN_DIR (written by cobrax simulate --out RUN_DIR) with MuJoCo's "
        "offscreen renderer: the robot from rollout.npz, the ground as a plane or, for SCM, a "
        "height field that follows the terrain snapshots. MUJOCO_GL selects the GL backend "
        "(default egl). .mp4 needs imageio or ffmpeg; .gif needs only Pillow.",
    )
    r.add_argument("run_dir", help="output folder of cobrax simulate")
    r.add_argument("--out", required=True, help="output file, .gif or .mp4")
    r.add_argument("--fps", type=float, default=15.0, help="frames per second of the video")
    r.add_argument("--width", type=int, default=480, help="frame width in pixels")
    r.add_argument("--height", type=int, default=320, help="frame height in pixels")
    r.add_argument("--start", type=float, help="first frame time in s (default: log start)")
    r.add_argument("--end", type=float, help="last frame time in s (default: log end)")
    r.set_defaults(fn=_render)
    from cobrax.calibrate_cli import add_parsers

    add_parsers(sub)
    t = add_command(
        sub,
        "tumble",
        "tumbling ring or wheel on rigid, compliant, SCM or DEM ground",
        "The tumbling case: COBRA's closed ring or the equivalent wheel rolling down a slope "
        "(model: body) on terrain.model rigid, compliant, SCM or dem (the DEM bed: "
        "checkpointed, a rerun resumes), or the analytic wheel of the DEM driver (model: dem). "
        "Writes CSV, plots and summary.json (last) to the output folder.",
    )
    t.add_argument("config", help="YAML config (see configs/tumble_*.yaml)")
    t.add_argument(
        "--duration", type=float, metavar="S", help="simulated seconds (default: the config's)"
    )
    t.add_argument("--out", metavar="DIR", help="output folder (default: output.dir)")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    t.add_argument("--quiet", action="store_true", help="no progress bar or phase lines")
    t.add_argument(
        "--max-wall",
        type=float,
        metavar="S",
        help="DEM bed: stop after the frame that ends S seconds in, leaving a checkpoint; rerun "
        "the same command to resume",
    )
    t.set_defaults(fn=_tumble)
    w = add_command(
        sub,
        "sweep",
        "run a grid / random sweep of parameters as batched, sharded rollouts",
        "Sweep SimParams leaves (dotted paths such as gait.amp_yaw, ground.mu_s, "
        "ground.k, ground.soil.K_phi, or aliases amp_yaw_deg, amp_pitch_deg, phase_step_deg, "
        "phase0_deg in degrees and freq in Hz). Grid: Cartesian product; random: uniform draws; "
        "both: every grid point x the same --n draws. Writes sweep.csv, sweep.json, sweep.png. "
        "Multi-host: COBRAX_DISTRIBUTED=1 calls jax.distributed.initialize().",
    )
    w.add_argument("config", help="YAML config of the base simulation")
    w.add_argument(
        "--grid",
        action="append",
        metavar="NAME=V1,V2,...|LO:HI:NUM",
        help="a grid axis: listed values or NUM evenly spaced from LO to HI (repeatable)",
    )
    w.add_argument(
        "--random",
        action="append",
        metavar="NAME=LO:HI",
        help="a parameter drawn uniformly from [LO, HI] (repeatable)",
    )
    w.add_argument("--n", type=int, help="random draws (default 16)")
    w.add_argument("--seed", type=int, default=0, help="seed of the random draws")
    w.add_argument("--chunk", type=int, help="worlds per compiled call (default: from memory)")
    w.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    w.add_argument(
        "--plot-metric", default="displacement_per_cycle", help="summary metric for sweep.png"
    )
    w.add_argument("--out", required=True, metavar="DIR", help="output folder")
    w.add_argument("--quiet", action="store_true", help="no progress bar")
    w.set_defaults(fn=_sweep)
    b = add_command(
        sub,
        "bench",
        "env-steps/s, gradient cost and memory per variant, beside MJX's own contact",
        "Throughput of vmapped Gait-1 rollouts per terrain and batch (float32) with "
        "MJX's native contact as the baseline in the same process; optionally forward vs "
        "backward cost and memory (cobrax.bench). Writes JSON (after every case) and a plot.",
    )
    b.add_argument(
        "--terrains",
        type=_csv(str),
        default=["rigid", "compliant", "native"],
        help="comma-separated terrains: rigid, compliant, scm, native (MJX's contact)",
    )
    b.add_argument("--batches", type=_csv(int), default=[1, 64], help="comma-separated batches")
    b.add_argument("--steps", type=int, default=500, help="steps per timed rollout (dt 1 ms)")
    b.add_argument("--repeats", type=int, default=3, help="timed repeats (median)")
    b.add_argument("--scm-batches", type=_csv(int), help="batches for scm (default --batches)")
    b.add_argument("--scm-steps", type=int, help="steps for scm (default --steps)")
    b.add_argument("--grad", type=_csv(str), default=[], help="terrains for the gradient cost")
    b.add_argument("--grad-batch", type=int, default=64, help="batch of the gradient cases")
    b.add_argument("--grad-duration", type=float, default=5.0, help="seconds of rollout")
    b.add_argument(
        "--grad-checkpoints",
        type=_checkpoints,
        default=[False, True],
        help="rematerialisation of the gradient cases, comma-separated: none, interval, sqrt "
        "(default: none,interval)",
    )
    b.add_argument("--horizons", type=_csv(float), default=[], help="memory-vs-horizon seconds")
    b.add_argument(
        "--horizon-checkpoints",
        type=_checkpoints,
        default=[False, True, "sqrt"],
        help="rematerialisation of the horizon cases, as --grad-checkpoints "
        "(default: none,interval,sqrt)",
    )
    b.add_argument(
        "--config", default="configs/sidewinding_rigid.yaml", help="config of the benchmark robot"
    )
    b.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    b.add_argument("--out", help="JSON path (default benchmarks/results/bench_<card>.json)")
    b.set_defaults(fn=_bench)
    q = add_command(
        sub,
        "params",
        "list the parameter registry (names for --params, --grid and sweeps)",
        "List every named parameter that calibrate (--params), design and sweep (--grid, "
        "--random) accept: its section (ground or robot), raw-coordinate transform (log, or "
        "logit between bounds), bounds, unit and meaning. With a config, only the names its "
        "simulation has, each with the parameter leaf it sets (e.g. kphi -> ground.soil.K_phi).",
    )
    q.add_argument("config", nargs="?", help="YAML config: show the names it has and their leaves")
    q.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    q.add_argument("--json", action="store_true", help="print the rows as JSON")
    q.set_defaults(fn=_params)
    return p


def _interrupted(args) -> str:
    if args.cmd == "calibrate":
        return (
            f"cobrax: interrupted; rerun the same command with --resume to continue from the "
            f"last checkpoint in {args.out}/checkpoints"
        )
    return "cobrax: interrupted"


def _exit_now(status: int) -> None:
    """Exit without the interpreter's shutdown. After Ctrl-C in the middle of a JAX trace or
    compile that shutdown can take minutes and then crash (measured: calibrate interrupted while
    compiling its first iteration exited with status 139 three minutes later); nothing is lost
    by skipping it: outputs are written atomically and an unfinished orbax checkpoint is not
    committed, so --resume ignores it."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except ConfigError as e:
        print(f"cobrax: config error: {e}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as e:
        print(f"cobrax: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file that cannot be read or written (after the checks up front)
        where = f"{e.filename}: " if e.filename else ""
        print(f"cobrax: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\n{_interrupted(args)}", file=sys.stderr)
        if argv is None:  # run as the program, not called in-process: leave at once
            _exit_now(130)
        return 130


if __name__ == "__main__":
    sys.exit(main())

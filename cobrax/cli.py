"""Command line: ``cobrax simulate|export-model ...``. Errors in input exit with status 2 and one
message naming the field; nothing is written."""

from __future__ import annotations

import argparse
import json
import sys

import cobrax  # noqa: F401  (JAX/XLA settings before any JAX work)
from cobrax.config import ConfigError, load_config


def _simulate(args):
    overrides = list(args.set or [])
    if args.duration is not None:
        overrides.append(f"sim.duration={args.duration}")
    cfg = load_config(args.config, overrides)
    out = args.out or cfg.output.dir
    from cobrax.simulate import simulate

    s = simulate(cfg, out)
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
    print(f"outputs in {out}/ (rollout.npz, head.csv, summary.json, summary.png)")
    return 1 if s["diverged"] else 0


def _export(args):
    cfg = load_config(args.config, args.set) if args.config else load_config(None, args.set, raw={})
    from cobrax.robot import export_model

    export_model(cfg.robot.to_robot_config(cfg.sim.dt, cfg.sim.gravity), args.format, args.out)
    print(f"wrote {args.format} model to {args.out}")
    return 0


def build_parser():
    p = argparse.ArgumentParser(prog="cobrax", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("simulate", help="run one rollout from a YAML config")
    s.add_argument("config")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config field")
    s.add_argument("--duration", type=float)
    s.add_argument("--out")
    s.set_defaults(fn=_simulate)
    e = sub.add_parser("export-model", help="write the robot as MJCF or URDF")
    e.add_argument("--format", choices=["mjcf", "urdf"], required=True)
    e.add_argument("--out", required=True)
    e.add_argument("--config", help="config whose robot section to use (default: SPEC values)")
    e.add_argument("--set", action="append", metavar="KEY=VALUE")
    e.set_defaults(fn=_export)
    return p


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


if __name__ == "__main__":
    sys.exit(main())

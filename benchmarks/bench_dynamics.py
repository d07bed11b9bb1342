"""Trace, XLA compile and run cost of a rigid-ground rollout with each multibody dynamics
(``robot.dynamics``: MJX's tree passes or cobrax.chain's serial-chain passes)::

    python benchmarks/bench_dynamics.py --links 12 --batches 1,64 --dynamics chain,mjx \\
        --duration 2 --repeats 5 --out runs/bench_dynamics_12.json

For each dynamics in the given order and each batch: the vmapped Gait-1 rollout of
:func:`cobrax.bench.simulation_for` (configs/sidewinding_rigid.yaml, gait from t = 0, float32,
``--duration`` s at dt = 1 ms) is traced, lowered and compiled, each stage timed in process CPU
time and wall time (a shared machine makes wall time noisy; XLA may compile on several threads,
so CPU time can exceed wall time). The programs of one process share the traces of the jitted
step pieces, so the first program traced pays for them. Then every compiled program runs once to
warm up and ``--repeats`` times, interleaved across programs, and the median wall and CPU time
per step is reported. Results go to ``--out`` (JSON, written atomically after every stage).
Run with ``COBRAX_COMPILE_CACHE=off`` so that compilation is measured, not a cache load.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from cobrax.batch import batched_rollout
from cobrax.bench import device_meta, simulation_for, variants
from cobrax.io import write_json


def _timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--links", type=int, default=12)
    ap.add_argument("--batches", default="1,64")
    ap.add_argument("--dynamics", default="chain,mjx")
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    batches = [int(b) for b in a.batches.split(",")]
    dyns = a.dynamics.split(",")
    for dyn in dyns:
        if dyn not in ("mjx", "chain"):
            ap.error(f"--dynamics: expected mjx or chain, got {dyn!r}")
    res = {**device_meta(), "links": a.links, "duration_s": a.duration, "rows": []}
    progs = []
    for dyn in dyns:
        sets = [f"robot.n_links={a.links}", f"robot.dynamics={dyn}"]
        s = simulation_for("rigid", a.duration, sets=sets)
        for b in batches:
            params, axes = variants(s, "rigid", b)
            fn = jax.jit(
                lambda p, s=s, axes=axes: batched_rollout(s.model, p, axes, s.qpos0)[1].xpos
            )
            tr, tc, tw = _timed(lambda fn=fn, params=params: fn.trace(params))
            lo, lc, lw = _timed(tr.lower)
            comp, cc, cw = _timed(lo.compile)
            row = {
                "dynamics": dyn,
                "batch": b,
                "steps": s.model.n_steps,
                "trace_cpu_s": tc,
                "trace_wall_s": tw,
                "lower_cpu_s": lc,
                "compile_cpu_s": cc,
                "compile_wall_s": cw,
            }
            res["rows"].append(row)
            progs.append((row, comp, params))
            print(row, flush=True)
            write_json(a.out, res)
    for _, comp, params in progs:
        jax.block_until_ready(comp(params))
    times = {id(r): ([], []) for r, _, _ in progs}
    for _ in range(a.repeats):
        for row, comp, params in progs:
            _, c, w = _timed(lambda comp=comp, params=params: jax.block_until_ready(comp(params)))
            times[id(row)][0].append(c)
            times[id(row)][1].append(w)
    for row, _, _ in progs:
        c, w = times[id(row)]
        n = row["steps"]
        row["run_ms_per_step"] = 1e3 * float(np.median(w)) / n
        row["run_cpu_ms_per_step"] = 1e3 * float(np.median(c)) / n
        row["run_wall_s_all"] = w
        print(
            f"{row['dynamics']:>5} links {a.links} batch {row['batch']:>3}: trace "
            f"{row['trace_cpu_s']:.2f} CPU-s, compile {row['compile_cpu_s']:.2f} CPU-s, run "
            f"{row['run_ms_per_step']:.4f} ms/step ({row['run_cpu_ms_per_step']:.4f} CPU-ms)",
            flush=True,
        )
    write_json(a.out, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Where does a compiled step spend its device time? Kernel-level profile of the DEM step and the
SCM rollout from a ``jax.profiler`` trace (perfetto JSON), summed per kernel name.

    python benchmarks/profile_kernels.py --what dem,scm --out DIR

* ``dem``: 40 steps (one rebuild period, no rebuild) of a lattice bed of ``--dem-clumps`` seed
  clumps at neighbour capacity ``--K`` (benchmarks/bench_dem.py's case).
* ``scm``: ``--scm-steps`` steps of the SCM sidewinding rollout at batch ``--scm-batch`` on the
  9 x 8 m grid (cobrax bench's case), with the config overrides ``--scm-set`` (e.g.
  ``terrain.scm.storage=tiles``).

Writes ``DIR/kernels_<what>.json`` (total traced device time, the top kernels with their time,
call count and share) and prints the top of each table. The kernel names are XLA fusion names;
``DIR/hlo_<what>.txt.gz`` is the optimised HLO that names what each fusion computes.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, ".."))

import jax  # noqa: E402

from cobrax.io import write_json  # noqa: E402


def kernel_table(trace_dir: str, top: int = 30) -> dict:
    """Sum the duration of every complete event on a device (GPU) process of the perfetto trace
    under ``trace_dir``, per event name."""
    files = glob.glob(os.path.join(trace_dir, "**", "*.json.gz"), recursive=True)
    if not files:
        return {"error": f"no perfetto trace under {trace_dir}"}
    files.sort(key=lambda f: ("perfetto_trace" not in f, -os.path.getmtime(f)))
    with gzip.open(files[0], "rt") as fh:
        d = json.load(fh)
    ev = d["traceEvents"] if isinstance(d, dict) else d
    pname = {
        e["pid"]: e.get("args", {}).get("name", "")
        for e in ev
        if e.get("ph") == "M" and e.get("name") == "process_name"
    }
    dev = {p for p, n in pname.items() if "gpu" in n.lower() or "/device:" in n.lower()}
    dev = dev or set(pname)  # CPU: the host threads are the device
    tot, cnt = collections.Counter(), collections.Counter()
    for e in ev:
        if e.get("ph") == "X" and e.get("pid") in dev:
            tot[e["name"]] += float(e.get("dur", 0.0))
            cnt[e["name"]] += 1
    total = sum(tot.values())
    rows = [
        {"kernel": k, "us": v, "calls": cnt[k], "share": v / total if total else 0.0}
        for k, v in tot.most_common(top)
    ]
    return {"device_processes": sorted(pname[p] for p in dev), "total_us": total, "top": rows}


def profile(fn, args, out: str, name: str) -> dict:
    jax.block_until_ready(fn(*args))  # compile + warm
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    wall = time.perf_counter() - t0
    tdir = os.path.join(out, f"trace_{name}")
    with jax.profiler.trace(tdir, create_perfetto_trace=True):
        jax.block_until_ready(fn(*args))
    tab = kernel_table(tdir)
    tab["wall_s_untraced"] = wall
    try:
        hlo = fn.lower(*args).compile().as_text()
        with gzip.open(os.path.join(out, f"hlo_{name}.txt.gz"), "wt") as fh:
            fh.write(hlo)
    except Exception as e:  # noqa: BLE001 — the table is the result; the HLO is a bonus
        tab["hlo_error"] = repr(e)
    print(f"== {name}: {wall * 1e3:.1f} ms untraced, {tab.get('total_us', 0) / 1e3:.1f} ms traced")
    for r in tab.get("top", [])[:20]:
        print(f"  {r['share']:6.1%} {r['us'] / 1e3:9.2f} ms {r['calls']:7d}x  {r['kernel'][:90]}")
    write_json(os.path.join(out, f"kernels_{name}.json"), tab)
    return tab


def dem_case(n: int, K: int, reduce: str = "auto"):
    import bench_dem as bd

    from cobrax.dem import simulate as sim

    model, params, state = bd.make_case(n, K=K)
    model, state, _ = sim.run_frames(model, params, state, 1, 1)
    model = model.replace(reduce=reduce)
    fn = jax.jit(
        lambda p, s: jax.lax.scan(lambda x, _: sim.step(model, p, x), s, None, length=40)[0]
    )
    return fn, (params, state)


def scm_case(batch: int, steps: int, sets=()):
    from cobrax import bench
    from cobrax.batch import batched_rollout

    s = bench.simulation_for("scm", steps * 1e-3, sets=sets)
    params, axes = bench.variants(s, "scm", batch)
    fn = jax.jit(lambda p: batched_rollout(s.model, p, axes, s.qpos0)[1].xpos)
    return fn, (params,)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--what", default="dem,scm")
    ap.add_argument("--dem-clumps", type=int, default=200_000)
    ap.add_argument("--K", type=int, default=13)
    ap.add_argument("--reduce", default="auto", help="DEM force/torque reduction forms "
                    "(auto, fused, rows, flat; comma-separated: one profile each, "
                    "kernels_dem_<form>.json)")  # fmt: skip
    ap.add_argument("--scm-batch", type=int, default=4096)
    ap.add_argument("--scm-steps", type=int, default=200)
    ap.add_argument(
        "--scm-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="SCM config override, e.g. terrain.scm.storage=tiles (repeatable)",
    )
    ap.add_argument("--name", default=None, help="file name stem (default: the case, dem / scm)")
    ap.add_argument("--out", default="runs/profile_kernels")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    for what in a.what.split(","):
        if what == "dem":
            forms = a.reduce.split(",")
            for how in forms:
                name = "dem" if forms == ["auto"] else f"dem_{how}"
                profile(*dem_case(a.dem_clumps, a.K, how), a.out, name)
        elif what == "scm":
            profile(*scm_case(a.scm_batch, a.scm_steps, a.scm_set), a.out, a.name or "scm")
        else:
            raise SystemExit(f"--what: unknown case {what!r} (dem, scm)")


if __name__ == "__main__":
    main()

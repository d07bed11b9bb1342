"""Coverage of the bootstrap intervals of a calibration with the global search (issue #30), over
noise seeds, on the calibration headline's problem (docs/calibration.md §12).

For each noise seed: the recordings of ``--observe`` synthesised from the one truth rollout of
``benchmarks/bench_calibrate.py`` (Gait 1 on SCM seed sand, hidden K_φ 65k, n 0.70, c 40 Pa,
φ 31°, k 0.03 m), then ``cobrax.calibrate.calibrate(search="cmaes", interval="bootstrap")``
(each bootstrap replicate repeats the search and the LM), and whether each parameter's reported
2σ interval holds the truth. Every seed runs in this one process, so the programs compile once.
After every seed the seeds done so far go to ``OUT/seeds.json`` and the summary (coverage per
parameter, every seed's fit and intervals) to ``OUT/search_coverage.json``, both atomically;
rerunning the same command skips the seeds in ``seeds.json``, so a run cut off by its machine
continues.

    python experiments/search_coverage.py --seeds 1-8 --out runs/search_coverage     # GPU
    python experiments/search_coverage.py --quick --out runs/search_coverage_quick   # smoke
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))

import bench_calibrate as bc  # noqa: E402

from cobrax import io  # noqa: E402
from cobrax.calibrate import calibrate  # noqa: E402
from cobrax.reparam import resolve  # noqa: E402


def _seeds(spec: str) -> list[int]:
    lo, _, hi = spec.partition("-")
    try:
        out = list(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise SystemExit(f"--seeds: expected N or N-M, got {spec!r}") from None
    if not out:
        raise SystemExit(f"--seeds: empty range {spec!r}")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default=None, help="noise seeds N-M (default 1-8; --quick: 1-2)")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--size", default="3.0,2.4", help="grid size x,y [m]")
    ap.add_argument("--observe", default="servo", help="as bench_calibrate.py's --observe")
    ap.add_argument("--starts", type=int, default=32, help="the search's population")
    ap.add_argument("--generations", type=int, default=40, help="the search's generations")
    ap.add_argument("--keep", type=int, default=2)
    ap.add_argument("--steps", type=int, default=4, help="LM iterations after the search")
    ap.add_argument("--bootstrap", type=int, default=8, help="replicates per seed")
    ap.add_argument("--quick", action="store_true", help="CPU smoke: 1 s, 4 points x 2 generations")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    if a.quick:
        a.duration, a.starts, a.generations = 1.0, 4, 2
        a.keep, a.steps, a.bootstrap = 1, 1, 3
    seeds = _seeds(a.seeds or ("1-2" if a.quick else "1-8"))
    io.check_out_dir(a.out)
    path = os.path.join(a.out, "search_coverage.json")
    progress = os.path.join(a.out, "seeds.json")
    keys = ("duration", "size", "observe", "starts", "generations", "keep", "steps", "bootstrap")
    settings = {k: getattr(a, k) for k in keys}
    rec = None
    if os.path.isfile(progress):
        with open(progress) as f:
            rec = json.load(f)
    if rec is None or rec.get("settings") != settings:
        rec = dict(settings=settings, truth=dict(zip(bc.PARAMS.split(","), bc.TRUTH)), seeds={})
    sx, sy = (float(v) for v in a.size.split(","))
    sim = bc.headline_simulation(a.duration, (sx, sy))
    pset = resolve(bc.PARAMS, sim.params)
    truth = np.asarray(bc.TRUTH, np.float64)
    kinds, _ = bc.observation_kinds(a.observe, a.duration, (sx, sy), (0.85, 0.6), "float32", [])
    for seed in seeds:
        if str(seed) in rec["seeds"]:
            print(f"seed {seed}: done earlier, skipped", flush=True)
            continue
        t0 = time.perf_counter()
        targets = bc.recorded_targets(sim, truth, kinds, 0.002, seed)
        res = calibrate(
            targets, bc.PARAMS, starts=a.starts, keep=a.keep, steps=a.steps, stop="settled",
            jacobian="secant", search="cmaes", search_generations=a.generations,
            interval="bootstrap", bootstrap=a.bootstrap, progress=False,
        )  # fmt: skip
        ivs = {n: [float(lo), float(hi)] for n, (lo, hi) in zip(pset.names, res.interval)}
        inside = {n: bool(lo <= tv <= hi) for (n, (lo, hi)), tv in zip(ivs.items(), truth)}
        rec["seeds"][str(seed)] = dict(
            fit=res.as_dict(),
            rel_error={n: float(abs(v / tv - 1)) for n, v, tv in zip(pset.names, res.theta, truth)},
            interval_2sigma={
                n: [float(lo), float(hi)] for n, (lo, hi) in zip(pset.names, res.interval)
            },  # fmt: skip
            inside_2sigma=inside,
            identifiable=dict(zip(pset.names, np.asarray(res.identifiable).tolist())),
            best_loss=float(res.report["best_loss"]),
            search_generations=res.report["search"]["generations"],
            wall_s=time.perf_counter() - t0,
        )
        done = rec["seeds"].values()
        rec["coverage"] = {n: float(np.mean([s["inside_2sigma"][n] for s in done]))
                           for n in pset.names}  # fmt: skip
        rec["seeds_done"] = len(rec["seeds"])
        io.write_json(progress, rec)
        io.write_json(path, rec)
        print(f"seed {seed}: inside {inside}, {time.perf_counter() - t0:.0f} s", flush=True)
    print("coverage:", rec.get("coverage"), "over", rec.get("seeds_done"), "seeds")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

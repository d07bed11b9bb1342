"""The benchmark runner: named suites, one JSON per suite and device, resumable.

    python benchmarks/run.py --list
    python benchmarks/run.py --suite throughput,calibration          # on a GPU
    python benchmarks/run.py --suite throughput --quick              # CPU smoke run, tiny sizes
    python benchmarks/run.py --suite calibration --budget 540        # stop before 540 s of wall

Each suite is a list of cases; each case runs one of the project's benchmark programs
(``cobrax bench``, ``benchmarks/bench_*.py``, ``experiments/*.py``) in its own process, with its
own timeout, and its JSON result is stored under the case's name in
``benchmarks/results/<suite>/<device>.json`` (``--results`` for another folder), written
atomically after every case together with the device, versions, the command line, the exit
code and the wall time. A rerun skips the cases already in that file with the same command
(``--force`` reruns them), so a suite cut off by a device's time limit resumes where it
stopped. A failing or timed-out case is recorded with its exit code and the tail of its output,
and the suite goes on. Every GPU case sets ``JAX_DEFAULT_MATMUL_PRECISION=highest``.

Suites (``--list`` prints each case's command):

* ``throughput``: env-steps/s of rigid, compliant and SCM sidewinding beside MJX's own contact
  on the same robot, in one process per batch size (the baseline is in the same run); SCM at
  batches 4096 and 1024 (16384 SCM worlds of the 9 × 8 m grid need ~94 GB: the ``scm`` suite);
  the robot step alone and on rigid ground with ``robot.dynamics`` mjx and chain.
* ``scm``: the SCM step on the 9 × 8 m grid at 2 cm with bulldozing, batches 4096 and 16384;
  at 4096 also with every link ray-tested in every window (``ray_candidates=0``, the cost before
  culling); the per-stage profile and the culled-vs-all rollouts at batches 1 and 1024
  (``benchmarks/profile_scm_stages.py``); a kernel-level profile (``benchmarks/profile_scm.py``).
* ``gradient``: value-and-gradient / forward over 1 and 5 s of rigid rollout, and gradient
  memory against the horizon per checkpoint schedule.
* ``calibration``: the headline calibration (Gait 1 on SCM seed sand, 5 s, 256 starts screened
  to 32, head pose at 30 Hz with 2 mm noise) with the secant and the tangent Jacobian, and with
  bootstrap intervals (32 replicates) for noise seeds 1–8 (``headline_bootstrap_seedK``: the
  coverage of the 2σ intervals over seeds); the same fit to the observations ``cobrax design``
  recommends (``headline_designed``) and to all four kinds (``headline_all_kinds``: head, link
  mocap, servo telemetry, the terrain scan), bootstrap intervals; the servo recording fitted with
  the global search (``headline_search``: CMA-ES, 64 points × 60 generations, then the LM; and
  ``headline_search_all_kinds``, the four kinds), and
  the coverage of the search's bootstrap intervals over noise seeds 1–8
  (``search_coverage``: ``experiments/search_coverage.py``, resumable seed by seed with
  ``--state``).
* ``dem``: DEM throughput (``benchmarks/bench_dem.py``) at three bed sizes and the seed bed.
* ``sweep``: the 4096-variant soil sweep (``experiments/soil_sweep.py``), with the dense grid and
  with tiles (``terrain.scm.storage=tiles``).
* ``tumble-full``: the seed's DEM tumbling case end to end (``experiments/tumbling_terrains.py``
  full mode; resumes from its own checkpoint in ``runs/tumble_full``, so several calls finish it),
  and COBRA's ring on the seed's DEM bed beside the rigid ring (``ring_dem_seed``,
  ``configs/tumble_ring_dem.yaml``; resumes from ``runs/tumble_ring_full``). On machines that
  start bare, ``--state DIR`` carries each case's settled bed and checkpoint (and
  ``search_coverage``'s results so far): restored from ``DIR/<case>/`` before the case and copied
  back after it (atomically).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PY = sys.executable
SCM = "configs/sidewinding_scm.yaml"


def _bench(out, *args):
    return [PY, "-m", "cobrax", "bench", *args, "--out", out]


def suites(quick: bool, tmp: str) -> dict[str, list[dict]]:
    """name → cases ``{"name", "argv", "json" (the file the case writes), "timeout"}``; with
    ``quick`` every case is shrunk to a CPU-sized smoke run."""

    def case(name, argv, out, timeout, fresh=None, state=()):
        c = {"name": name, "argv": argv, "json": out, "timeout": timeout}
        if fresh:
            c["fresh"] = fresh  # the case's own working folder, emptied before each attempt
        if state:
            c["state"] = list(state)  # files a resumable case continues from (--state)
        return c

    j = lambda name: os.path.join(tmp, f"{name}.json")  # noqa: E731
    if quick:
        b = ["--batches", "1,4", "--steps", "20", "--repeats", "1"]
        return {
            "throughput": [
                case("b4", _bench(j("b4"), "--terrains", "native,rigid", *b), j("b4"), 600)
            ],
            "scm": [
                case(
                    "scm_small",
                    _bench(j("scm_small"), "--terrains", "scm", *b),
                    j("scm_small"),
                    600,
                )
            ],
            "gradient": [
                case(
                    "grad",
                    _bench(
                        j("grad"),
                        "--terrains",
                        "rigid",
                        "--batches",
                        "1",
                        "--steps",
                        "10",
                        "--grad",
                        "rigid",
                        "--grad-batch",
                        "2",
                        "--grad-duration",
                        "0.05",
                    ),
                    j("grad"),
                    600,
                )
            ],
            "calibration": [],
            "dem": [],
            "sweep": [],
            "tumble-full": [],
        }
    thr = [
        case(
            f"b{n}",
            _bench(
                j(f"b{n}"),
                "--terrains",
                terr,
                "--batches",
                str(n),
                "--steps",
                "500",
                "--scm-steps",
                "200",
            ),
            j(f"b{n}"),
            540,
        )
        for n, terr in (
            (4096, "native,rigid,compliant,scm"),
            (16384, "native,rigid,compliant"),
            (1024, "native,rigid,compliant,scm"),
        )
    ] + [
        # the robot step alone (terrain none) and on rigid ground, with MJX's tree passes and
        # with cobrax.chain's serial-chain passes (robot.dynamics), batches 4096 and 16384
        case(
            f"dynamics_{dyn}",
            _bench(
                j(f"dynamics_{dyn}"),
                "--terrains",
                "none,rigid",
                "--batches",
                "4096,16384",
                "--steps",
                "500",
                "--set",
                f"robot.dynamics={dyn}",
            ),
            j(f"dynamics_{dyn}"),
            540,
        )
        for dyn in ("mjx", "chain")
    ]

    def script_case(name, script, json_name, *args):
        """A benchmark script writing ``json_name`` into its own folder ``tmp/name``."""
        out = os.path.join(tmp, name)
        return case(name, [PY, script, *args, "--out", out], os.path.join(out, json_name), 540)

    def scm_case(name, terrains, n, *sets):
        """SCM sidewinding at batch n for 200 steps, with config overrides ``sets``."""
        extra = [a for kv in sets for a in ("--set", kv)]
        argv = _bench(
            j(name), "--terrains", terrains, "--batches", str(n), "--steps", "200", *extra
        )
        return case(name, argv, j(name), 540)

    scm = [
        scm_case("scm4096", "native,scm", 4096),
        scm_case("scm16384", "native,scm", 16384),
        # the grid as tiles allocated where worked (terrain.scm.storage=tiles): 16384 worlds fit
        scm_case("scm16384_tiles", "native,scm", 16384, "terrain.scm.storage=tiles"),
        scm_case("scm4096_tiles", "scm", 4096, "terrain.scm.storage=tiles"),
        # every link ray-tested in every window (the cost without culling)
        scm_case("scm4096_all", "scm", 4096, "terrain.scm.ray_candidates=0"),
        # the per-stage profile with culled-vs-all rollouts, then the kernel profile
        script_case(
            "stages", "benchmarks/profile_scm_stages.py", "profile_scm_stages.json",
            "--batches", "1,1024", "--dtypes", "float32",
        ),
        script_case("profile", "benchmarks/profile_scm.py", "profile_scm.json", "--batch", "4096"),
    ]  # fmt: skip
    # kernel times of the SCM rollout (a jax.profiler trace): dense at 4096, tiles at 16384
    kdir = os.path.join(tmp, "kernels")
    scm += [
        case(
            f"kernels{n}_{st}",
            [PY, "benchmarks/profile_kernels.py", "--what", "scm", "--scm-batch", str(n)]
            + ["--scm-set", f"terrain.scm.storage={st}", "--name", f"scm{n}_{st}", "--out", kdir],
            os.path.join(kdir, f"kernels_scm{n}_{st}.json"),
            540,
        )
        for n, st in ((4096, "dense"), (16384, "tiles"))
    ]
    grad = [
        case(
            f"grad{d:g}s",
            _bench(
                j(f"grad{d:g}s"),
                "--terrains",
                "native,rigid",
                "--batches",
                "256",
                "--grad",
                "rigid",
                "--grad-batch",
                "256",
                "--grad-duration",
                str(d),
            ),
            j(f"grad{d:g}s"),
            540,
        )
        for d in (1.0, 5.0)
    ] + [
        case(
            "memory",
            _bench(j("memory"), "--terrains", "rigid", "--batches", "1", "--horizons", "1,2,4"),
            j("memory"),
            540,
        )
    ]
    # the headline calibration (README "Current results"), with each case's own options
    headline_problem = [PY, "benchmarks/bench_calibrate.py", "--duration", "5", "--tol", "1e-4",
                        "--stop", "settled"]  # fmt: skip
    multistart = ["--starts", "256", "--keep", "32", "--steps", "12"]

    def calibration(name, args, folder, starts=multistart):
        """A headline case writing into its own ``folder`` (emptied before each attempt)."""
        out = os.path.join(tmp, folder)
        return case(name, [*headline_problem, *starts, *args, "--out", out],
                    os.path.join(out, "bench_calibrate.json"), 540, fresh=out)  # fmt: skip

    cal = [
        calibration(f"headline_{jac}", ["--jacobian", jac], f"cal_{jac}")
        for jac in ("secant", "tangent")
    ]
    # the headline with bootstrap intervals, one case per noise seed (coverage over seeds)
    cal += [
        calibration(
            f"headline_bootstrap_seed{seed}",
            [
                "--jacobian",
                "secant",
                "--interval",
                "bootstrap",
                "--bootstrap",
                "32",
                "--noise-seed",
                str(seed),
            ],
            f"cal_boot{seed}",
        )  # fmt: skip
        for seed in range(1, 9)
    ]
    # the headline fitted to the observations `cobrax design` recommends (and to every kind),
    # realistic noise, bootstrap intervals: all five parameters identified?
    cal += [
        calibration(
            name,
            [
                "--jacobian",
                "secant",
                "--observe",
                observe,
                "--interval",
                "bootstrap",
                "--bootstrap",
                "32",
                "--noise-seed",
                "1",
            ],
            folder,
        )  # fmt: skip
        for name, observe, folder in (
            ("headline_designed", "design", "cal_designed"),
            ("headline_all_kinds", "head,links,servo,scan", "cal_all_kinds"),
        )
    ]
    # the servo recording (what `cobrax design` picks for this headline) fitted by the CMA-ES
    # search from 64 points a generation, the LM polishing the 2 lowest it found
    cal += [
        calibration(
            name,
            [
                "--jacobian", "secant", "--observe", observe, "--noise-seed", "1",
                "--search", "cmaes", "--search-generations", "60",
            ],
            folder,
            starts=["--starts", "64", "--keep", "2", "--steps", "4"],
        )
        for name, observe, folder in (
            ("headline_search", "servo", "cal_search"),
            ("headline_search_all_kinds", "head,links,servo,scan", "cal_search_all"),
        )
    ]  # fmt: skip
    # ... a 4x larger population for half the generations: at 64 worlds a generation is
    # latency-bound on the GPU, so more points a generation may cost little more wall
    cal += [
        calibration(
            "headline_search_p256",
            [
                "--jacobian", "secant", "--observe", "servo", "--noise-seed", "1",
                "--search", "cmaes", "--search-generations", "30",
            ],
            "cal_search_p256",
            starts=["--starts", "256", "--keep", "2", "--steps", "4"],
        )
    ]  # fmt: skip
    # ... coverage of its bootstrap intervals (each replicate repeats the search) over noise
    # seeds 1-8, all in one process, resumable seed by seed
    cov = os.path.join(tmp, "search_coverage")
    cal += [
        case(
            "search_coverage",
            [PY, "experiments/search_coverage.py", "--seeds", "1-8", "--out", cov],
            os.path.join(cov, "search_coverage.json"),
            560,
            state=(os.path.join(cov, "seeds.json"),),
        )
    ]
    dem = [case("dem", [PY, "benchmarks/bench_dem.py", "--out", j("dem")], j("dem"), 540)]
    sweep = [
        case(
            "soil_sweep",
            [PY, "experiments/soil_sweep.py", "--out", os.path.join(tmp, "sweep"), "--no-progress"],
            os.path.join(tmp, "sweep", "soil_sweep.json"),
            540,
        ),
        # the same with the grid as tiles (terrain.scm.storage=tiles): larger chunks fit
        case(
            "soil_sweep_tiles",
            [
                PY,
                "experiments/soil_sweep.py",
                "--out",
                os.path.join(tmp, "sweep_tiles"),
                "--no-progress",
                "--set",
                "terrain.scm.storage=tiles",
            ],
            os.path.join(tmp, "sweep_tiles", "soil_sweep.json"),
            540,
        ),
    ]
    tumble = [
        case(
            "seed_case",
            [
                PY,
                "experiments/tumbling_terrains.py",
                "--terrains",
                "dem",
                "--out",
                "runs/tumble_full",
                "--max-wall",
                "480",
            ],
            "runs/tumble_full/tumbling_runs/dem/summary.json",
            560,
            state=(
                "runs/tumble_full/tumbling_runs/dem_bed.npz",
                "runs/tumble_full/tumbling_runs/dem/checkpoint.npz",
            ),
        ),
        case(
            "ring_dem_seed",
            [
                PY,
                "experiments/tumbling_terrains.py",
                "--terrains",
                "ring_rigid,ring_dem",
                "--out",
                "runs/tumble_ring_full",
                "--max-wall",
                "480",
            ],
            "runs/tumble_ring_full/tumbling_runs/ring_dem/summary.json",
            560,
            state=(
                "runs/tumble_ring_full/tumbling_runs/dem_bed.npz",
                "runs/tumble_ring_full/tumbling_runs/ring_dem/checkpoint.npz",
            ),
        ),
    ]
    return {
        "throughput": thr,
        "scm": scm,
        "gradient": grad,
        "calibration": cal,
        "dem": dem,
        "sweep": sweep,
        "tumble-full": tumble,
    }


def device_name() -> str:
    """A file-name-safe name of the first device (``h100-80gb-hbm3``, ``cpu``)."""
    import jax

    d = jax.devices()[0]
    name = getattr(d, "device_kind", d.platform) if d.platform != "cpu" else "cpu"
    return "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-")


def _meta() -> dict:
    import jax

    d = jax.devices()[0]
    return {
        "device": getattr(d, "device_kind", d.platform),
        "platform": d.platform,
        "n_devices": jax.device_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "host": platform.node(),
    }


def portable(argv) -> list[str]:
    """The command as recorded: the interpreter as ``python`` and paths relative to the
    repository, so a results file carried to another machine still matches its cases."""
    out = []
    for a in argv:
        if a == PY:
            a = "python"
        elif os.path.isabs(a) and a.startswith(ROOT + os.sep):
            a = os.path.relpath(a, ROOT)
        out.append(a)
    return out


def _load(path: str) -> dict:
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return json.load(f)


def _copy_state(case, state_dir, back: bool, log) -> None:
    """A resumable case's ``state`` files between their places and ``state_dir/<case>/``: into
    place before the attempt (``back`` False, where the folder has them), into the folder after
    it (``back`` True), so a bare machine continues where the last one stopped."""
    if not state_dir or not case.get("state"):
        return
    from cobrax.io import atomic_path

    folder = os.path.join(state_dir, case["name"])
    for rel in case["state"]:
        here = os.path.join(ROOT, rel)
        kept = os.path.join(folder, os.path.basename(rel))
        src, dst = (here, kept) if back else (kept, here)
        if os.path.isfile(src):
            with atomic_path(dst) as tmp:  # a copy cut off mid-way never looks complete
                shutil.copyfile(src, tmp)
            log(f"[state] {case['name']}: {'kept' if back else 'restored'} {rel}")


def run_suite(name, cases, path, *, force=False, budget=None, log=print, state_dir=None) -> dict:
    """Run ``cases`` into the suite file ``path`` (resuming); returns the suite record.
    ``state_dir``: where resumable cases keep their ``state`` files between machines."""
    from cobrax.io import write_json

    rec = _load(path) or {"suite": name, **_meta(), "cases": {}}
    t0 = time.perf_counter()
    env = dict(os.environ, JAX_DEFAULT_MATMUL_PRECISION="highest", PYTHONUNBUFFERED="1")
    for c in cases:
        done = rec["cases"].get(c["name"])
        cmd = portable(c["argv"])
        if done and done.get("command") == cmd and done.get("rc") == 0 and not force:
            log(f"[{name}] {c['name']}: done earlier, skipped")
            continue
        left = None if budget is None else budget - (time.perf_counter() - t0)
        if left is not None and left < 30:
            log(f"[{name}] {c['name']}: not started, {left:.0f} s of the budget left")
            break
        timeout = c["timeout"] if left is None else min(c["timeout"], int(left))
        log(f"[{name}] {c['name']}: {' '.join(cmd)}")
        if os.path.exists(c["json"]):
            os.remove(c["json"])  # a result left by an earlier, cut-off attempt is not this one
        if c.get("fresh") and os.path.isdir(c["fresh"]):
            # a benchmark starts clean: checkpoints of a cut-off attempt would be resumed (or
            # refused) and its timing would not be this attempt's
            shutil.rmtree(c["fresh"])
        _copy_state(c, state_dir, False, log)
        ts = time.perf_counter()
        try:
            p = subprocess.run(
                c["argv"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
            )
            rc, tail = p.returncode, (p.stdout + p.stderr)[-2000:]
        except subprocess.TimeoutExpired as e:
            out = (e.stdout or b"") + (e.stderr or b"")
            rc, tail = "timeout", out.decode(errors="replace")[-2000:]
        _copy_state(c, state_dir, True, log)
        entry = {"command": cmd, "rc": rc, "wall_s": round(time.perf_counter() - ts, 1)}
        if os.path.exists(c["json"]):
            entry["result"] = _load(c["json"])
        if rc != 0 or "result" not in entry:
            entry["output_tail"] = tail
        rec["cases"][c["name"]] = entry
        write_json(path, rec)
        log(f"[{name}] {c['name']}: rc {rc}, {entry['wall_s']} s")
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--suite", default="", help="comma-separated suite names (see --list)")
    ap.add_argument("--list", action="store_true", help="print the suites and their commands")
    ap.add_argument("--quick", action="store_true", help="CPU-sized smoke cases")
    ap.add_argument("--force", action="store_true", help="rerun cases already recorded")
    ap.add_argument(
        "--cases", default="", help="comma-separated case names: run only these (default: all)"
    )
    ap.add_argument(
        "--budget",
        type=float,
        default=None,
        help="wall seconds for all suites; a case not started in time is left",
    )
    ap.add_argument(
        "--results",
        default=os.path.join(ROOT, "benchmarks", "results"),
        help="folder of the suite files (<results>/<suite>/<device>.json)",
    )
    ap.add_argument(
        "--state",
        default=None,
        help="folder where resumable cases (tumble-full) keep their checkpoints between "
        "machines: restored from it before a case, copied back after",
    )
    ap.add_argument(
        "--tmp",
        default=os.path.join(ROOT, "runs", "bench_cases"),
        help="folder of the cases' own outputs",
    )
    a = ap.parse_args(argv)
    table = suites(a.quick, a.tmp)
    if a.list:
        for name, cases in table.items():
            print(name)
            for c in cases:
                print(f"  {c['name']}: {' '.join(portable(c['argv']))}  (timeout {c['timeout']} s)")
        return 0
    names = [s for s in a.suite.split(",") if s]
    unknown = [s for s in names if s not in table]
    if not names or unknown:
        print(
            f"run.py: --suite: expected names from {', '.join(table)}; got {a.suite!r}",
            file=sys.stderr,
        )
        return 2
    only = [c for c in a.cases.split(",") if c]
    known = {c["name"] for s in names for c in table[s]}
    if set(only) - known:
        print(f"run.py: --cases: {sorted(set(only) - known)} not in {', '.join(names)}",
              file=sys.stderr)  # fmt: skip
        return 2
    os.makedirs(a.tmp, exist_ok=True)
    dev = device_name() + ("-quick" if a.quick else "")
    t0 = time.perf_counter()
    for s in names:
        left = None if a.budget is None else a.budget - (time.perf_counter() - t0)
        path = os.path.join(a.results, s, f"{dev}.json")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        cases = [c for c in table[s] if not only or c["name"] in only]
        if not cases:
            continue
        run_suite(s, cases, path, force=a.force, budget=left, state_dir=a.state,
                  log=lambda m: print(m, flush=True))  # fmt: skip
        print(f"[{s}] -> {path}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

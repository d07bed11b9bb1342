"""Where the first call's wait goes: tracing, lowering and XLA-compiling each program a user
waits on, in process CPU seconds and wall seconds, each program in its own fresh process with the
persistent compilation cache off (so nothing is shared or cached between programs).

    python benchmarks/compile_times.py --out FILE.json              # every program
    python benchmarks/compile_times.py --programs rollout_rigid,jac_secant --duration 1

Programs (float32, 12 links; ``robot.dynamics`` auto: the serial chain):

* ``rollout_rigid``: ``jax.jit(cobrax.rollout.rollout)`` of configs/sidewinding_rigid.yaml;
* ``grad_rigid``: value and reverse-mode gradient of the final head position's x with respect
  to the rigid law (μ_s, μ_d) over the same rollout;
* ``rollout_scm``: the calibration headline's SCM rollout (Gait 1 on seed sand, 3 × 2.4 m grid
  at 2 cm, bulldozing; benchmarks/bench_calibrate.py);
* ``jac_tangent`` / ``jac_secant``: the calibration's Jacobian program of that problem for
  (K_φ, n, c, φ, k) and 2 starts, forward-mode tangents or central differences
  (``cobrax.calibrate.programs.compiled_programs``);
* ``loss_scm``: its screening loss (forward rollouts only);
* ``jac_tangent_rigid`` / ``loss_rigid``: the same two programs for the rigid law's calibration
  (k, b, μ_s, μ_d, v_crit of configs/sidewinding_rigid.yaml with the README worked example's
  short gait start, 2 starts), where the tangent is
  the default Jacobian: ``--runs N`` gives each program's run time, so the tangent's cost per
  direction is (jac − loss) / (5 · loss).

Stages: trace (``jax.jit(f).trace``: Python to jaxpr), lower (jaxpr to StableHLO), compile (XLA);
``XLA_FLAGS`` applies as set by the caller (the test suite compiles at
``--xla_backend_optimization_level=0``). Writes the rows as JSON (``--out``) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
PROGRAMS = (
    "rollout_rigid", "grad_rigid", "rollout_scm", "jac_tangent", "jac_secant", "loss_scm",
    "jac_tangent_rigid", "loss_rigid",
)  # fmt: skip
SOIL = "kphi,n,c,phi,k"
#: the rigid law's parameters of ``jac_tangent_rigid`` / ``loss_rigid``, their truth and guess
RIGID = "k_rigid,b,mu_s,mu_d,v_crit"


def _build(name: str, duration: float):
    """(jitted function, its arguments) of program ``name``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cobrax import rollout as ro
    from cobrax.config import load_config
    from cobrax.reparam import resolve
    from cobrax.simulate import make_simulation

    if name in ("rollout_rigid", "grad_rigid"):
        cfg = load_config(os.path.join(ROOT, "configs/sidewinding_rigid.yaml"),
                          [f"sim.duration={duration}"])  # fmt: skip
        sim = make_simulation(cfg)
        st = ro.init(sim.model, sim.params, sim.qpos0)
        if name == "rollout_rigid":
            return jax.jit(ro.rollout), (sim.model, sim.params, st)
        pset = resolve("mu_s,mu_d", sim.params)

        def head_x(u):
            _, log = ro.rollout(sim.model, pset.apply(sim.params, u), st)
            return log.xpos[-1, 0, 0]

        return jax.jit(jax.value_and_grad(head_x)), (jnp.asarray([0.6, 0.4], jnp.float32),)
    sys.path.insert(0, HERE)
    from bench_calibrate import headline_simulation

    import cobrax.calibrate as cal
    import cobrax.calibrate.programs as cprog
    import cobrax.calibrate.targets as ctarg

    if name.endswith("_rigid"):  # the rigid law's calibration: tangents are its default
        short = ["gait.t_settle=0.2", "gait.t_ramp=0.2", "gait.freq=1.0"]  # README's example
        cfg = load_config(os.path.join(ROOT, "configs/sidewinding_rigid.yaml"),
                          [f"sim.duration={duration}", *short])  # fmt: skip
        sim = make_simulation(cfg)
        names = RIGID
        pset = resolve(names, sim.params)
        nominal = np.asarray(pset.get(sim.params), np.float64)
        truth, guess = nominal * 1.2, nominal
    else:
        sim = headline_simulation(duration)
        if name == "rollout_scm":
            st = ro.init(sim.model, sim.params, sim.qpos0)
            return jax.jit(ro.rollout), (sim.model, sim.params, st)
        names = SOIL
        pset = resolve(names, sim.params)
        truth = np.array([65000.0, 0.7, 40.0, 31.0, 0.03])
        guess = np.array([50000.0, 0.6, 25.0, 28.0, 0.04])
    rec = cal.synthetic_recording(sim, names, truth, rate_hz=30.0, noise_sigma=0.002, seed=1)
    targets = ctarg.as_targets([cal.prepare_target(sim, rec)])
    data = cprog.target_data(targets, jnp.float32)
    u = jnp.asarray(pset.to_raw(np.array([guess] * 2)), jnp.float32)
    h = jnp.asarray(cal.SECANT_STEP, jnp.float32)
    jacobian = "secant" if name == "jac_secant" else "tangent"
    _, jac, loss_only = cprog.compiled_programs(
        targets, pset, "yaw", ctarg.COMPONENTS["xyz"], "forward", jacobian
    )
    return (loss_only, (u, data)) if name.startswith("loss_") else (jac, (u, data, h))


def measure(name: str, duration: float, runs: int = 0) -> dict:
    """Time the three stages of one program (in this process: call it in a fresh one)."""
    import jax

    t_setup = time.perf_counter()
    fn, args = _build(name, duration)
    row = {"program": name, "duration_s": duration, "setup_wall_s": time.perf_counter() - t_setup}

    def clocked(do):
        c0, w0 = time.process_time(), time.perf_counter()
        out = do()
        return out, time.process_time() - c0, time.perf_counter() - w0

    def timed(stage, do):
        out, row[f"{stage}_cpu_s"], row[f"{stage}_wall_s"] = clocked(do)
        return out

    traced = timed("trace", lambda: fn.trace(*args))
    lowered = timed("lower", traced.lower)
    row["hlo_chars"] = len(lowered.as_text())
    compiled = timed("compile", lowered.compile)
    if runs:  # run time of the compiled program: the first call, then the median of ``runs``

        def call():
            jax.block_until_ready(compiled(*args))

        timed("first_run", call)
        _, cpus, walls = zip(*(clocked(call) for _ in range(runs)))
        row["run_wall_s"] = statistics.median(walls)
        row["run_cpu_s"] = statistics.median(cpus)
    row.update(backend=jax.default_backend(), jax=jax.__version__,
               xla_flags=os.environ.get("XLA_FLAGS", ""))  # fmt: skip
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--programs", default=",".join(PROGRAMS))
    ap.add_argument("--duration", type=float, default=2.0, help="seconds simulated (default 2)")
    ap.add_argument("--out", default=None, help="JSON file for the rows")
    ap.add_argument(
        "--runs",
        type=int,
        default=0,
        help="also run each compiled program this many times (median; default 0)",
    )
    ap.add_argument(
        "--flags",
        default="",
        help="code-generation variants NAME=XLA_FLAGS separated by ';', each "
        "appended to XLA_FLAGS for every program (default: XLA_FLAGS as set)",
    )
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)  # the child process
    a = ap.parse_args(argv)
    if a.one:
        print(json.dumps(measure(a.one, a.duration, a.runs)))
        return 0
    variants = [("as set", "")]
    if a.flags:
        variants = []
        for item in a.flags.split(";"):
            label, sep, flags = item.partition("=")
            if not sep or not label.strip():
                ap.error(f"--flags: expected NAME=XLA_FLAGS, got {item!r}")
            variants.append((label.strip(), flags.strip()))
    names = [n for n in a.programs.split(",") if n]
    bad = sorted(set(names) - set(PROGRAMS))
    if bad:
        ap.error(f"--programs: unknown {bad} (have {', '.join(PROGRAMS)})")
    rows = []
    print(f"{'program':14s} {'variant':12s} {'trace':>7s} {'lower':>7s} {'compile':>8s} "
          f"{'run':>8s}  (CPU s; run: wall s; wall of each stage in the JSON)")  # fmt: skip
    for n in names:
        for label, flags in variants:
            env = dict(os.environ, COBRAX_COMPILE_CACHE="off")
            env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flags}".strip()
            p = subprocess.run([sys.executable, __file__, "--one", n, "--duration",
                                str(a.duration), "--runs", str(a.runs)],
                               capture_output=True, text=True, env=env, cwd=ROOT)  # fmt: skip
            if p.returncode:
                print(f"{n} ({label}): failed\n{p.stderr[-2000:]}", file=sys.stderr)
                return 1
            r = json.loads(p.stdout.strip().splitlines()[-1])
            r["variant"] = label
            rows.append(r)
            run = f"{r['run_wall_s']:8.3f}" if "run_wall_s" in r else f"{'-':>8s}"
            print(f"{n:14s} {label:12s} {r['trace_cpu_s']:7.1f} {r['lower_cpu_s']:7.1f} "
                  f"{r['compile_cpu_s']:8.1f} {run}", flush=True)  # fmt: skip
    if a.out:
        sys.path.insert(0, ROOT)
        from cobrax import io

        io.write_json(a.out, {"rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Time of one calibration Jacobian (the LM's per-iteration cost) against batch, scan unroll and
XLA flags: what bounds the headline calibration's 4.5 s per iteration on the GPU.

    XLA_FLAGS=... python benchmarks/bench_jacobian.py --starts 32 --unroll 1 --out FILE.json

Builds the headline problem (``bench_calibrate.headline_simulation``: Gait 1 on SCM seed sand,
float32, 5 parameters; ``--jacobian tangent``: one primal and 5 tangents per start, ``secant``:
11 forward rollouts, ``onesided``: 6), compiles
the Jacobian program for ``--starts`` starts (and the screening loss for ``--screen`` starts) and
times ``--repeats`` calls after the first. ``--unroll`` sets ``lax.scan``'s unroll for the
rollout's step loop only (a benchmark-side patch: the product has no such knob yet). Writes the
compile and run seconds, the per-step time and the device metadata (with ``XLA_FLAGS``) to
``--out`` atomically.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from bench_calibrate import PARAMS, TRUTH, headline_simulation  # noqa: E402

import cobrax.calibrate as cal  # noqa: E402
import cobrax.calibrate.programs as cprog  # noqa: E402
import cobrax.calibrate.targets as ctarg  # noqa: E402
from cobrax.bench import device_meta, time_call  # noqa: E402
from cobrax.io import write_json  # noqa: E402
from cobrax.reparam import resolve  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--starts", default="32", help="comma list of Jacobian batch sizes")
    ap.add_argument("--screen", type=int, default=0, help="screening-loss batch (0: skip)")
    modes = [m for m in cal.JACOBIANS if m != "auto"]  # auto needs the terrain: SCM -> secant
    ap.add_argument("--jacobian", choices=modes, default="tangent")
    ap.add_argument("--unroll", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    sim = headline_simulation(a.duration, dtype=a.dtype)
    dt = jnp.float64 if a.dtype == "float64" else jnp.float32
    n_steps = sim.model.n_steps
    if a.unroll != 1:
        scan0 = jax.lax.scan

        def scan(f, init, xs=None, length=None, **kw):
            if length == n_steps:
                kw.setdefault("unroll", a.unroll)
            return scan0(f, init, xs, length=length, **kw)

        jax.lax.scan = scan
    pset = resolve(PARAMS, sim.params)
    rec = cal.synthetic_recording(
        sim, PARAMS, np.asarray(TRUTH), rate_hz=30.0, noise_sigma=0.002, seed=1
    )
    targets = ctarg.as_targets([cal.prepare_target(sim, rec)])
    data = cprog.target_data(targets, dt)
    _, jac, loss_only = cprog.compiled_programs(
        targets, pset, "yaw", ctarg.COMPONENTS["xyz"], "forward", a.jacobian
    )
    h = jnp.asarray(cal.SECANT_STEP, dt)
    rng = np.random.default_rng(0)
    rows = []

    def starts_u(s):
        th = np.asarray(TRUTH) * np.exp(rng.normal(0.0, 0.2, (s, len(TRUTH))))
        th[:, 1] = np.clip(th[:, 1], 0.2, 1.8)
        th[:, 3] = np.clip(th[:, 3], 10.0, 45.0)
        return jnp.asarray(pset.to_raw(th), dt)

    jobs = [("jacobian", jac, int(s), (h,)) for s in a.starts.split(",") if s]
    if a.screen:
        jobs.append(("screen_loss", loss_only, a.screen, ()))
    for name, fn, s, extra in jobs:
        u = starts_u(s)
        t0 = time.perf_counter()
        compiled = fn.lower(u, data, *extra).compile()
        t_compile = time.perf_counter() - t0
        first, med = time_call(compiled, (u, data, *extra), a.repeats)
        row = dict(
            program=name, jacobian=a.jacobian, starts=s, unroll=a.unroll, dtype=a.dtype,
            compile_s=t_compile, run_s=med, first_call_s=first, step_us=1e6 * med / n_steps,
        )  # fmt: skip
        print(row, flush=True)
        rows.append(row)
    write_json(
        a.out,
        {
            **device_meta(),
            "case": f"headline calibration Jacobian (SCM, Gait 1, 5 params, {a.jacobian})",
            "duration_s": a.duration,
            "n_steps": n_steps,
            "xla_flags_env": os.environ.get("XLA_FLAGS", ""),
            "rows": rows,
        },
    )


if __name__ == "__main__":
    main()

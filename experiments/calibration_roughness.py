"""Does the forward-mode Jacobian describe the headline calibration loss?

    python experiments/calibration_roughness.py \
        --fit benchmarks/results/calibrate_h200/tangent_cold/bench_calibrate.json --duration 5
    python experiments/calibration_roughness.py \
        --fit benchmarks/results/calibrate_cpu_tangent.json \
        --duration 2 --steps 1e-6,1e-4,1e-3,1e-2,1e-1 --line 0 --out runs/roughness_2s.json

The headline problem of ``benchmarks/bench_calibrate.py`` (Gait 1 on SCM seed sand, 30 Hz
recording with 2 mm noise of the hidden truth, seed 1), rebuilt here in ``--dtype`` (float64 by
default). With d = u_truth − u_fit in raw (log / logit) coordinates, from the fit in ``--fit``
(a ``bench_calibrate.json``):

* the tangent J·d at the fit (one ``jax.jvp``) against central differences of the residual along
  d at each ``--steps`` h: rms of each, their relative difference and cosine, and dL/dt by both;
* with ``--line N`` (default 15), the loss at N points of the segment t ∈ [−0.2, 1.2] (t = 0 the
  fit, 1 the truth) in units of χ² relative to the fit (dof · ΔL / L), against the Gauss–Newton
  model built from the tangent at the fit.

Measured (H200, float64): the tangent equals the FD at 1e-6 at 2 s, but the response
jumps between 1e-6 and 1e-4, and at 0.1 raw units its slope is 2.8× the tangent (2 s) or 1/13 of
it with the opposite sign of dL/dt (5 s): hence ``calibrate(jacobian="secant")``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks"))

import cobrax  # noqa: E402,F401  (XLA CPU flags before JAX starts)

# isort: split
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from bench_calibrate import PARAMS, TRUTH, headline_simulation  # noqa: E402

import cobrax.calibrate as cal  # noqa: E402
import cobrax.calibrate.programs as cprog  # noqa: E402
import cobrax.calibrate.targets as ctarg  # noqa: E402
from cobrax.io import write_json  # noqa: E402
from cobrax.reparam import resolve  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--fit", required=True, help="a bench_calibrate.json (its 'fit' entry)")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float64")
    ap.add_argument("--steps", default="1e-6,1e-4,1e-2,1e-1", help="FD steps along d")
    ap.add_argument("--line", type=int, default=15, help="points on the segment (0: none)")
    ap.add_argument("--out", default="runs/calibration_roughness.json")
    a = ap.parse_args(argv)
    if a.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if a.dtype == "float64" else jnp.float32
    with open(a.fit) as f:
        fit = json.load(f)["fit"]
    sim = headline_simulation(a.duration, dtype=a.dtype)
    pset = resolve(PARAMS, sim.params)
    truth = np.asarray(TRUTH, np.float64)
    rec = cal.synthetic_recording(sim, PARAMS, truth, rate_hz=30.0, noise_sigma=0.002, seed=1)
    target = cal.prepare_target(sim, rec)
    data = cprog.target_data([target], dtype)
    statics = (pset, "yaw", ctarg.COMPONENTS["xyz"], None)

    def residual(u):
        return cprog.residual_vector(u, data, statics)

    u0 = pset.to_raw(np.array([[fit[n] for n in pset.names]]))[0]
    u1 = pset.to_raw(truth[None])[0]
    d = jnp.asarray(u1 - u0, dtype)
    u0 = jnp.asarray(u0, dtype)
    t0 = time.perf_counter()
    r0, jd = jax.jit(lambda u, t: jax.jvp(residual, (u,), (t,)))(u0, d)
    r0, jd = np.asarray(r0, np.float64), np.asarray(jd, np.float64)
    n = r0.size
    dof = cal.residual_dof(n, len(pset.names), ctarg.N_ALIGN["yaw"])
    L0 = float(r0 @ r0 / n)
    out = dict(
        fit=fit, truth=dict(zip(pset.names, truth.tolist())), duration_s=a.duration,
        dtype=a.dtype, n_resid=n, dof=dof, loss_fit=L0, raw_distance=float(np.linalg.norm(d)),
        tangent=dict(rms=float(np.sqrt(np.mean(jd**2))), dLdt=float(2 * r0 @ jd / n)),
        jvp_s=time.perf_counter() - t0,
    )  # fmt: skip
    print(f"fit loss {L0:.6e}, dof {dof}, |d| {out['raw_distance']:.3f}; tangent", out["tangent"])
    hs = [float(h) for h in a.steps.split(",")]
    batch = jax.jit(jax.vmap(residual))
    R = np.asarray(batch(jnp.stack([u0 + s * h * d for h in hs for s in (1.0, -1.0)])), np.float64)
    rows = []
    for i, h in enumerate(hs):
        rp, rm = R[2 * i], R[2 * i + 1]
        fd = (rp - rm) / (2 * h)
        row = dict(
            step=h, rms=float(np.sqrt(np.mean(fd**2))),
            rel_diff=float(np.linalg.norm(fd - jd) / np.linalg.norm(jd)),
            cos=float(fd @ jd / (np.linalg.norm(fd) * np.linalg.norm(jd))),
            dLdt=float((rp @ rp - rm @ rm) / n / (2 * h)),
        )  # fmt: skip
        rows.append(row)
        print(row)
    out["central_differences"] = rows
    if a.line > 0:
        ts = np.linspace(-0.2, 1.2, a.line)
        Rl = np.asarray(batch(u0[None] + jnp.asarray(ts, dtype)[:, None] * d[None]), np.float64)
        chi2 = (np.sum(Rl**2, 1) / n - L0) * dof / L0
        g, H = 2 * r0 @ jd / n, 2 * jd @ jd / n
        model = (g * ts + 0.5 * H * ts**2) * dof / L0  # Gauss–Newton model from the tangent
        out["line"] = dict(t=ts.tolist(), chi2=chi2.tolist(), gauss_newton_chi2=model.tolist())
        for t, c, m in zip(ts, chi2, model):
            print(f"t {t:+.2f}  Δχ² {c:+8.2f}  tangent GN model {m:+10.2f}")
    write_json(a.out, out)


if __name__ == "__main__":
    main()

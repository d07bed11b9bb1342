"""Tracing time of the calibration programs (Jacobian, screening loss) with and without
cobrax.mathx.tie_to, and the number of scan batching passes (measured: 12.1 s / 6 passes untied,
5.1-6.3 s / 2 passes tied, SCM 0.5 s on the 2-core CPU).

Usage: python benchmarks/trace_calibration.py [DURATION]"""

import os
import sys
import time

import jax.numpy as jnp
import numpy as np
from jax._src.interpreters import batching

import cobrax.calibrate as cal
import cobrax.calibrate.programs as cprog
import cobrax.calibrate.targets as ctarg
from cobrax.reparam import resolve

sys.path.insert(0, os.path.dirname(__file__))
from bench_calibrate import headline_simulation  # noqa: E402

PARAMS = "kphi,n,c,phi,k"
dur = sys.argv[1] if len(sys.argv) > 1 else "0.5"
sim = headline_simulation(float(dur), size=(2.0, 1.6), center=(0.85, 0.6))
pset = resolve(PARAMS, sim.params)
rec = cal.synthetic_recording(
    sim, PARAMS, np.array([65000.0, 0.7, 40.0, 31.0, 0.03]), rate_hz=30.0, noise_sigma=0.002, seed=1
)
targets = ctarg.as_targets([cal.prepare_target(sim, rec)])
data = cprog.target_data(targets, jnp.float32)
u = jnp.asarray(pset.to_raw(np.array([[50000.0, 0.6, 25.0, 28.0, 0.04]] * 2)), jnp.float32)
orig = cprog.tie_to
n = {"c": 0}
f0 = batching._batch_jaxpr_axes


def counted(*a, **k):
    n["c"] += 1
    return f0(*a, **k)


batching._batch_jaxpr_axes = counted
for _rep in range(2):
    for name in ("tie", "plain"):
        cprog.clear_cache()
        n["c"] = 0
        cprog.tie_to = orig if name == "tie" else (lambda t, s: t)
        _, jac, loss_only = cprog.compiled_programs(
            targets, pset, "yaw", ctarg.COMPONENTS["xyz"], "forward"
        )
        t0 = time.perf_counter()
        jac.trace(u, data, jnp.asarray(cal.SECANT_STEP, jnp.float32))
        tj = time.perf_counter() - t0
        nj = n["c"]
        n["c"] = 0
        t0 = time.perf_counter()
        loss_only.trace(u, data)
        tl = time.perf_counter() - t0
        print(
            f"{name}: trace jac {tj:.2f} s ({nj} batching passes), loss {tl:.2f} s ({n['c']})",
            flush=True,
        )

"""Finite-difference check of the gait-optimiser gradient on SCM seed sand (``--mode medium``).

    python experiments/fd_check_gait_scm.py --out docs/results/gait_opt_scm/fd_check.json

Takes one adam step from Gait 1 exactly as ``optimize_gait_scm.py --mode medium --lr 0.03``
(its compile is reused from ``runs/.jax_cache`` when that run has filled it). Adam's first update
is ``-lr * sign(grad)``, so ``d = Δz / lr`` is the descent direction by the gradient's signs.
The autodiff slope of the loss along ``d`` is ``-Σ|g_i|``, i.e. between ``-|g|√n`` and
``-|g|``. The script compares it with central differences of the loss along ``d`` (forward
rollouts, one vmapped batch) at steps 1e-3 and 1e-2 in tanh-space.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import cobrax  # noqa: E402,F401  (XLA CPU flags before JAX starts)

# isort: split
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from optimize_gait_scm import BOUNDS, CONFIG, MODES, overrides, seed_gait  # noqa: E402

from cobrax.brax_env import displacement_per_cycle, make_gait_optimizer  # noqa: E402
from cobrax.config import load_config  # noqa: E402
from cobrax.simulate import make_simulation  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--lr", type=float, default=0.03)
    ap.add_argument("--jax-cache", default="runs/.jax_cache")
    ap.add_argument("--out", default="runs/gait_opt_scm/fd_check.json")
    a = ap.parse_args()
    if a.jax_cache:
        jax.config.update("jax_compilation_cache_dir", os.path.abspath(a.jax_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 5.0)
    m = MODES["medium"]
    t_start, n = m["t_settle"] + m["t_ramp"], m["train_cycles"]
    s = make_simulation(load_config(CONFIG, overrides(m, n)))
    init, train_step, to_gait = make_gait_optimizer(s, BOUNDS, 90.0, t_start, a.lr, n_cycles=n)
    st0 = init(seed_gait(s.params.gait, "gait1"))
    t0 = time.perf_counter()
    st1, mt = jax.jit(train_step)(st0)
    grad_s = time.perf_counter() - t0
    d = (st1.z - st0.z) / a.lr  # = -sign(grad) after adam's first step

    def loss(z):
        p = s.params._replace(gait=to_gait(z))
        return -displacement_per_cycle(s.sim, p, s.qpos0, 90.0, t_start, False, n)[0]

    eps = jnp.asarray([-1e-2, -1e-3, 1e-3, 1e-2], st0.z.dtype)
    t0 = time.perf_counter()
    L = np.asarray(jax.jit(jax.vmap(lambda e: loss(st0.z + e * d)))(eps))
    fwd_s = time.perf_counter() - t0
    g = float(mt["grad_norm"])
    out = {
        "eps": np.asarray(eps).tolist(),
        "loss": L.tolist(),
        "loss0": float(mt["loss"]),
        "grad_norm": g,
        "d": np.round(np.asarray(d), 4).tolist(),
        "fd_slope_eps1e-3": float((L[2] - L[1]) / 2e-3),
        "fd_slope_eps1e-2": float((L[3] - L[0]) / 2e-2),
        "autodiff_slope_range": [-g * float(np.sqrt(d.size)), -g],
        "grad_step_s": grad_s,
        "fd_forward_s": fwd_s,
    }
    print(json.dumps(out, indent=1))
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()

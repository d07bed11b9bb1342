"""Finite-difference check of the gait-optimiser gradient on SCM seed sand (``--mode medium``).

    python experiments/fd_check_gait_scm.py --gradient analytic --out DIR/fd_check_analytic.json
    python experiments/fd_check_gait_scm.py --gradient smoothed --out DIR/fd_check_smoothed.json

Computes the optimiser's gradient estimate g at Gait 1 (the first ``train_step`` of
``optimize_gait_scm.py --mode medium``; its compile is reused from ``runs/.jax_cache``), takes
the unit descent direction d = −g/|g|, whose predicted slope is −|g|, and compares it with
central differences of the (unsmoothed) loss along d at several steps (forward rollouts, one
vmapped batch). A gradient that helps an optimiser gives negative slopes at the steps the
optimiser takes (adam moves each z by about lr = 0.1).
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

from cobrax.config import load_config  # noqa: E402
from cobrax.gait_opt import displacement_per_cycle, make_gait_optimizer  # noqa: E402
from cobrax.simulate import make_simulation  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--lr", type=float, default=0.1)
    ap.add_argument("--gradient", choices=["analytic", "smoothed"], default="smoothed")
    ap.add_argument("--sigma", type=float, default=0.1)
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--jax-cache", default="runs/.jax_cache")
    ap.add_argument("--out", default="runs/gait_opt_scm/fd_check.json")
    a = ap.parse_args()
    if a.jax_cache:
        jax.config.update("jax_compilation_cache_dir", os.path.abspath(a.jax_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 5.0)
    m = MODES["medium"]
    t_start, n = m["t_settle"] + m["t_ramp"], m["train_cycles"]
    s = make_simulation(load_config(CONFIG, overrides(m, n)))
    init, train_step, to_gait = make_gait_optimizer(
        s, BOUNDS, 90.0, t_start, a.lr, n_cycles=n, gradient=a.gradient, sigma=a.sigma,
        pairs=a.pairs,
    )  # fmt: skip
    st0 = init(seed_gait(s.params.gait, "gait1"))
    t0 = time.perf_counter()
    st1, mt = jax.jit(train_step)(st0)
    grad_s = time.perf_counter() - t0
    g = np.asarray(mt["grad"], np.float64)
    gn = float(np.linalg.norm(g))
    d = jnp.asarray(-g / gn, st0.z.dtype)

    def loss(z):
        p = s.params._replace(gait=to_gait(z))
        return -displacement_per_cycle(s.model, p, s.qpos0, 90.0, t_start, False, n)[0]

    steps = [1e-3, 1e-2, 3e-2, 1e-1]
    eps = jnp.asarray([e * sgn for e in steps for sgn in (-1.0, 1.0)], st0.z.dtype)
    t0 = time.perf_counter()
    L = np.asarray(jax.jit(jax.vmap(lambda e: loss(st0.z + e * d)))(eps))
    fwd_s = time.perf_counter() - t0
    out = {
        "gradient": a.gradient,
        "sigma": a.sigma if a.gradient == "smoothed" else None,
        "pairs": a.pairs if a.gradient == "smoothed" else None,
        "eps": np.asarray(eps).tolist(),
        "loss": L.tolist(),
        "loss0": float(mt["loss"]),
        "grad": g.tolist(),
        "grad_norm": gn,
        "predicted_slope": -gn,
        "fd_slope": {
            f"{e:g}": float((L[2 * i + 1] - L[2 * i]) / (2 * e)) for i, e in enumerate(steps)
        },
        "grad_step_s": grad_s,
        "fd_forward_s": fwd_s,
    }
    print(json.dumps(out, indent=1))
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()

"""χ² along fine lines through the truth on the problem of ``experiments/interval_coverage.py``:
how rough the loss is at the scale of its 2σ intervals (Δχ² = 4).

    python experiments/interval_coverage_scan.py [--seed-index 0] [--half 0.1] [--n 21]
        [--out runs/interval_coverage]

For one noise seed's recording (seed 1000 + ``--seed-index``), the loss of calibrate's own
residual (:func:`cobrax.calibrate.programs.compiled_programs`' forward-only program, one vmapped
batch of 2 ``--n`` rollouts) at u_true + t·e_j for t in [−``--half``, ``--half``] raw units, j =
log K_φ, logit n, in χ² units N·L/σ² with σ² = ‖r(truth)‖²/(N − 6) (yaw alignment, 2
parameters). Writes ``OUT/interval_coverage_scan.json`` (atomically) and prints χ² relative to
the truth's and its second differences.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))  # this checkout's cobrax
sys.path.insert(0, os.path.dirname(__file__))

import interval_coverage as ic  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from cobrax import io  # noqa: E402
from cobrax.calibrate.programs import compiled_programs, target_data  # noqa: E402
from cobrax.calibrate.targets import COMPONENTS, N_ALIGN  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed-index", type=int, default=0)
    ap.add_argument("--half", type=float, default=0.1, help="half-width in raw units")
    ap.add_argument("--n", type=int, default=21, help="points per line (odd: the truth is one)")
    ap.add_argument("--noise", type=float, default=0.002)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--out", default="runs/interval_coverage")
    ap.add_argument("--label", default="", help="suffix of the JSON's name")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="config override after the problem's own (repeatable)",
    )
    a = ap.parse_args(argv)
    if a.seed_index < 0 or a.n < 3 or a.n % 2 == 0 or not a.half > 0:
        raise ValueError("--seed-index must be >= 0, --n odd and >= 3, --half > 0")
    os.makedirs(a.out, exist_ok=True)
    p = argparse.Namespace(duration=a.duration, noise=a.noise, seeds=a.seed_index + 1, set=a.set)
    sim, pset, _, u_true, targets, xs_true = ic.build_problem(p)
    tg = targets[a.seed_index]
    dtype = sim.model.link_mass.dtype
    _, _, loss_only = compiled_programs([tg], pset, ic.ALIGN, COMPONENTS["xyz"], "forward")
    off = np.linspace(-a.half, a.half, a.n)
    U = np.repeat(u_true[None], 2 * a.n, 0)
    U[: a.n, 0] += off
    U[a.n :, 1] += off
    t0 = time.perf_counter()
    L = np.asarray(loss_only(jnp.asarray(U, dtype), target_data([tg], dtype)), np.float64)
    wall = time.perf_counter() - t0
    N = tg.rec_xyz.size
    r_true = ic.truth_residuals(sim, [tg], xs_true)[0]
    s2 = float(r_true @ r_true) / (N - len(pset) - N_ALIGN[ic.ALIGN])
    chi = (L * N / s2).reshape(2, a.n)
    chi = chi - chi[:, a.n // 2 : a.n // 2 + 1]
    d2 = chi[:, 2:] - 2 * chi[:, 1:-1] + chi[:, :-2]
    # roughness: the RMS of Δχ² about its least-squares quadratic along each line
    quad_rms = [
        float(np.std(chi[j] - np.polyval(np.polyfit(off, chi[j], 2), off))) for j in range(2)
    ]
    out = dict(
        seed=1000 + a.seed_index, offsets_raw=off.tolist(), sigma2=s2, n_resid=int(N),
        delta_chi2={nm: chi[j].tolist() for j, nm in enumerate(pset.names)},
        second_difference_abs_max={
            nm: float(np.abs(d2[j]).max()) for j, nm in enumerate(pset.names)
        },
        quadratic_fit_rms={nm: quad_rms[j] for j, nm in enumerate(pset.names)},
        overrides=a.set, wall_s=wall, command="python experiments/interval_coverage_scan.py "
        + " ".join(sys.argv[1:] if argv is None else argv),
    )  # fmt: skip
    name = f"interval_coverage_scan{'_' + a.label if a.label else ''}.json"
    io.write_json(os.path.join(a.out, name), out)
    for j, nm in enumerate(pset.names):
        print(f"{nm}: Δχ² vs the truth at raw offsets {off[0]:+g}..{off[-1]:+g}:")
        print("  " + " ".join(f"{x:+.1f}" for x in chi[j]))
        print("  second differences: " + " ".join(f"{x:+.1f}" for x in d2[j]))
        print(f"  RMS about the best quadratic: {quad_rms[j]:.2f} χ² units")
    print(f"{2 * a.n} rollouts in {wall:.0f} s")
    return out


if __name__ == "__main__":
    main()

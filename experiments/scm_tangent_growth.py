"""Why the tangent of an SCM rollout stops describing its trend: does a perturbation of the
parameters grow along the trajectory (sensitive dependence: no smoothing of the contact law
helps), or does the tangent alone grow while finite perturbations stay small (a jagged but
stable function)?

For one direction v in the raw parameters of :func:`cobrax.gradcheck.soil_and_gait` (``kphi``:
log K_phi; ``amp_yaw``: the gait optimiser's z of the yaw amplitude), along the head track
x(t) (horizontal position, log rate) it compares

* the tangent |dx/du . v|(t) (forward mode through the whole rollout), and
* finite perturbations |x(u + h v) - x(u - h v)| / (2 h) at steps h (raw units),

fits the growth rate of the tangent, d log|tangent| / dt over the second half of the horizon
(an e-folding rate in 1/s; about 0 for a stable system), and reports the column error
||tangent - differences|| / ||differences|| over every sample and both components: how far the
tangent is from the finite-difference column of a head-track residual's Jacobian. Set-ups are
the variants of ``experiments/scm_gradient_usefulness.py`` (same grid, gait and float64).
Writes ``<out>.json`` and ``<out>.png`` atomically.

    PYTHONPATH=. python experiments/scm_tangent_growth.py --horizon 2 \\
        --variants exact,smooth_no_bz,ramp0p5mm_touch2mm --out runs/gu/growth
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import scm_gradient_usefulness as gu  # noqa: E402  (imports cobrax: XLA flags before JAX)

# isort: split
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from cobrax import io  # noqa: E402

DIRECTIONS = ("kphi", "amp_yaw")


def growth_rate(t, y, t0):
    """Least-squares slope of log y against t for t >= t0 (1/s); NaN if y has zeros there."""
    m = t >= t0
    if not np.all(y[m] > 0):
        return float("nan")
    return float(np.polyfit(t[m], np.log(y[m]), 1)[0])


def run_variant(a, variant):
    t0 = time.perf_counter()
    prog, base, x0 = gu.build(a, variant)
    ns = prog["ns"]

    def track(x):  # the head's horizontal track, by the variant's compiled head-track program
        return prog["track"](x, base)[0][:, :2]

    tangent = jax.jit(lambda x, v: jax.jvp(track, (x,), (v,))[1])
    n = int(np.asarray(track(x0)).shape[0])
    t = np.arange(n) / a.log_rate
    out = dict(variant=variant, what=gu.VARIANTS[variant][2], t=t.tolist(), directions={})
    for name in DIRECTIONS:
        v = np.zeros(x0.shape[0])
        v[0 if name == "kphi" else ns + 1] = 1.0
        v = jnp.asarray(v, x0.dtype)
        tvec = np.asarray(tangent(x0, v))
        tan = np.linalg.norm(tvec, axis=-1)
        fd, err = {}, {}
        for h in a.steps:
            d = (np.asarray(track(x0 + h * v)) - np.asarray(track(x0 - h * v))) / (2 * h)
            fd[f"{h:g}"] = np.linalg.norm(d, axis=-1).tolist()
            # the Jacobian column of a head-track residual: tangent against the differences
            # over every sample and both components
            err[f"{h:g}"] = float(np.linalg.norm(tvec - d) / np.linalg.norm(d))
        rate = growth_rate(t, tan, 0.5 * t[-1])
        out["directions"][name] = dict(tangent=tan.tolist(), fd=fd, column_error=err,
                                       tangent_growth_per_s=rate)  # fmt: skip
        print(f"{variant:22s} {name:8s} |tangent|(H)={tan[-1]:.3g} growth={rate:+.2f}/s "
              + " ".join(f"fd[{h}]={fd[h][-1]:.3g}" for h in fd)
              + "  column error " + " ".join(f"[{h}]={e:.3g}" for h, e in err.items()),
              flush=True)  # fmt: skip
    out["seconds"] = time.perf_counter() - t0
    return out


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), len(DIRECTIONS), figsize=(10, 3.2 * len(results)),
                             squeeze=False)  # fmt: skip
    for i, res in enumerate(results):
        t = np.asarray(res["t"])
        for j, name in enumerate(DIRECTIONS):
            d = res["directions"][name]
            ax = axes[i, j]
            ax.semilogy(t, np.maximum(d["tangent"], 1e-12), "k-", lw=1.5, label="tangent")
            for h, y in d["fd"].items():
                ax.semilogy(t, np.maximum(y, 1e-12), lw=0.9, label=f"finite, h = {h}")
            ax.set_title(f"{res['variant']}: {name} (growth {d['tangent_growth_per_s']:+.2f}/s)",
                         fontsize=9)  # fmt: skip
            ax.set_xlabel("t (s)")
            ax.set_ylabel("|d head xy / d u| (m per raw unit)")
    axes[0, -1].legend(fontsize=7)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--horizon", type=float, default=2.0, help="seconds simulated (default 2)")
    ap.add_argument("--variants", default="exact", help="of scm_gradient_usefulness.py")
    ap.add_argument("--steps", type=float, nargs="+", default=[1e-6, 1e-4, 1e-2])
    ap.add_argument("--size", type=float, nargs=2, default=[2.0, 1.0])
    ap.add_argument("--center", type=float, nargs=2, default=[0.8, 0.3])
    ap.add_argument("--spacing", type=float, default=0.04)
    ap.add_argument("--slip-eps", type=float, default=0.01)
    ap.add_argument("--t-settle", type=float, default=0.1)
    ap.add_argument("--t-ramp", type=float, default=0.2)
    ap.add_argument("--log-rate", type=float, default=50.0)
    ap.add_argument("--out", default="runs/scm_tangent_growth/result")
    a = ap.parse_args(argv)
    names = [v.strip() for v in a.variants.split(",") if v.strip()]
    bad = sorted(set(names) - set(gu.VARIANTS))
    if bad:
        ap.error(f"--variants: unknown {bad}")
    # the fields scm_gradient_usefulness.build reads
    a.horizons, a.no_bulldozing, a.scm_extra = [a.horizon], False, ""
    results = [run_variant(a, v) for v in names]
    io.write_json(a.out + ".json", dict(args=vars(a), results=results))
    plot(results, a.out + ".png")
    print("wrote", a.out + ".json", a.out + ".png")


if __name__ == "__main__":
    main()

"""How useful is the forward-mode derivative of an SCM rollout? Tangent against central
differences over a ladder of steps (:mod:`cobrax.gradcheck`), at several horizons, for a few
random unit directions in the soil's raw calibration coordinates (log K_phi, logit n, log c,
logit phi, log k) and in the gait optimiser's unbounded z (amp_pitch, amp_yaw, phase_step,
freq), and for three scalars of the rollout at each horizon H:

* ``head_y``: lateral head displacement y(H) - y(0) (m);
* ``residual``: RMS distance (m) of the head track over [0, H] from a reference track (the same
  rollout with K_phi x 1.3, c x 0.7: a calibration residual norm, without the rigid alignment);
* ``gait``: head displacement along +y per gait cycle from t_settle + t_ramp to H (the gait
  objective, head instead of COM).

Variants switch one non-smooth element of SCM off or smooth it (attribution, ``--variants``).
Writes ``<out>.json`` and ``<out>.png`` atomically (:mod:`cobrax.io`).

    # CPU, small grid (2.0 x 1.0 m), horizons 0.5 and 1 s, one soil and one gait direction
    # (about 5 minutes on a free core, most of it compiling)
    PYTHONPATH=. python experiments/scm_gradient_usefulness.py --quick --out runs/gu/quick
    # the issue's set-up: 2.4 x 1.4 m at 4 cm, bulldozing, slip_eps 0.01, float64, 1/2/5/10 s,
    # two directions per block (hours on CPU; ``ground_flags_max`` in the JSON must be 0)
    PYTHONPATH=. python experiments/scm_gradient_usefulness.py --out runs/gu/full
    # attribution (the README table: --quick, 0.5 and 1 s, one soil and one gait direction)
    PYTHONPATH=. python experiments/scm_gradient_usefulness.py --quick --horizons 0.5 1.0 \
        --dirs 1 --variants exact,no_damping,no_patch_b,no_cohesion,linear_n,contact_ramp,\
no_bulldozing,damping_ramp,owner_ramp,smooth,smooth_no_b,smooth_no_bz,smooth_no_b_bz \
        --out runs/gu/attrib
    # wider contact ramps (README "Gradients through SCM"; docs/results/scm_ramps/), 1 and 2 s
    PYTHONPATH=. python experiments/scm_gradient_usefulness.py --quick --horizons 1.0 2.0 \
        --dirs 1 --variants exact,smooth_no_bz,ramp0p3mm_no_bz,ramp0p5mm_no_bz,ramp1mm_no_bz,\
ramp3mm_no_bz,ramp0p5mm_bz,ramp1mm_bz,ramp3mm_bz,ramp3mm_damp3mm_no_bz --out runs/gu/ramps

Variants that change only soil values (R, K_c, c, n) share the compiled programs of their SCM
set-up; each other set-up compiles two (head track; jvp), minutes each on CPU.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import cobrax  # noqa: E402,F401  (XLA CPU flags before JAX starts)

# isort: split
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from cobrax import gradcheck, io  # noqa: E402
from cobrax.config import load_config  # noqa: E402
from cobrax.simulate import make_simulation  # noqa: E402

CONFIG = "configs/sidewinding_scm.yaml"
SCALARS = ("head_y", "residual", "gait")


def scm_section(size, spacing, center, bulldozing=True, slip_eps=0.01, extra="", touch_ramp=0.0):
    bz = f"{{enabled: true, touch_ramp: {touch_ramp}}}" if bulldozing else "{enabled: false}"
    return (
        f"terrain.scm={{soil: seed_sand, size: [{size[0]}, {size[1]}], center: [{center[0]}, "
        f"{center[1]}], spacing: {spacing}, window: auto, slip_eps: {slip_eps}, "
        f"bulldozing: {bz}{extra}}}"
    )


SMOOTH = {"extra": ", contact_ramp: 2.0e-4", "touch_ramp": 2.0e-4}
SMOOTH_OWNER = {"extra": ", contact_ramp: 2.0e-4, owner_ramp: 2.0e-3", "touch_ramp": 2.0e-4}
#: name: (SCM section changes, soil parameter overrides (traced: no recompile), what it removes)
VARIANTS = {
    "exact": ({}, {}, "the exact law (slip_eps 0.01 as the baseline, bulldozing on)"),
    "no_damping": ({}, {"R": 0.0}, "damping jump R|v_n| at contact onset and release (R = 0)"),
    "no_patch_b": ({}, {"K_c": 0.0}, "patch b = 2A/L (K_c = 0: the K_c/b term off)"),
    "no_cohesion": ({}, {"c": 1e-6}, "cohesion jump c(1 - exp(-j/k)) at onset (c = 1e-6 Pa)"),
    "linear_n": ({}, {"n": 1.0, "K_phi": 3.0e5}, "s^n at s = 0 (n = 1, K_phi 3e5: same sinkage)"),
    "no_bulldozing": ({"bulldozing": False}, {}, "bulldozing thresholds (bulldozing off)"),
    "slip_exact": ({"slip_eps": 0.0}, {}, "shear direction at low slip (slip_eps 0: exact)"),
    "sharpness": ({"extra": ", sharpness: 2.0e4"}, {}, "onset + yield gates as sigmoids"),
    "contact_ramp": ({"extra": ", contact_ramp: 1.0e-4"}, {}, "node force ramps in over 0.1 mm"),
    "damping_ramp": ({"extra": ", damping_ramp: 1.0e-4"}, {}, "damping ramps in over 0.1 mm"),
    "touch_ramp": ({"touch_ramp": 2.0e-4}, {}, "bulldozing touched set ramps in over 0.2 mm"),
    "smooth": (SMOOTH, {}, "contact_ramp and bulldozing.touch_ramp 0.2 mm"),
    "smooth_no_b": (SMOOTH, {"K_c": 0.0}, "smooth, and K_c = 0 (b off)"),
    "owner_ramp": ({"extra": ", owner_ramp: 2.0e-3"}, {}, "shared nodes' force split over 2 mm"),
    "smooth_owner": (SMOOTH_OWNER, {}, "smooth and owner_ramp 2 mm"),
    "smooth_owner_no_b": (SMOOTH_OWNER, {"K_c": 0.0}, "smooth, owner_ramp 2 mm, K_c = 0"),
    "smooth_no_bz": ({**SMOOTH, "bulldozing": False}, {}, "smooth, bulldozing off"),
    "smooth_no_b_bz": ({**SMOOTH, "bulldozing": False}, {"K_c": 0.0}, "smooth, no b, no bz"),
    **{
        f"ramp{mm.replace('.', 'p')}mm_{tag}": (
            {"extra": f", contact_ramp: {float(mm) * 1e-3:.1e}", "bulldozing": bz},
            {},
            f"node force ramps in over {mm} mm, bulldozing {'on' if bz else 'off'}",
        )
        for mm in ("0.3", "0.5", "1", "3", "10")
        for tag, bz in (("no_bz", False), ("bz", True))
    },
    **{  # bulldozing on, its touched set ramped in over a width well above the node ramp's
        f"ramp0p5mm_touch{mm.replace('.', 'p')}mm": (
            {"extra": ", contact_ramp: 5.0e-4", "touch_ramp": float(mm) * 1e-3},
            {},
            f"node force over 0.5 mm, bulldozing's touched set over {mm} mm",
        )
        for mm in ("1", "2", "5")
    },
    **{
        f"ramp3mm_damp3mm_{tag}": (
            {"extra": ", contact_ramp: 3.0e-3, damping_ramp: 3.0e-3", "bulldozing": bz},
            {},
            f"contact_ramp and damping_ramp 3 mm, bulldozing {'on' if bz else 'off'}",
        )
        for tag, bz in (("no_bz", False), ("bz", True))
    },
}


def build(a, variant):
    """(programs of the variant's SCM section, its SimParams with the soil overrides, the raw
    point x0 of those parameters)."""
    changes, soil_over, _ = VARIANTS[variant]
    kw = dict(bulldozing=not a.no_bulldozing, slip_eps=a.slip_eps, extra=a.scm_extra)
    kw.update(changes)
    if "extra" in changes:
        kw["extra"] = a.scm_extra + changes["extra"]
    sets = [
        scm_section(a.size, a.spacing, a.center, **kw),
        f"gait.t_settle={a.t_settle}",
        f"gait.t_ramp={a.t_ramp}",
        f"sim.duration={max(a.horizons) + 0.02}",
        f"sim.log_rate={a.log_rate}",
        "sim.dtype=float64",
        "output.plot=false",
    ]
    key = tuple(sets)
    if key not in _PROGRAMS:
        _PROGRAMS[key] = programs(make_simulation(load_config(CONFIG, sets)), a)
    prog = _PROGRAMS[key]
    g = prog["params"].ground
    if soil_over:
        dt = jnp.asarray(g.soil.K_phi).dtype
        soil = g.soil._replace(**{k: jnp.asarray(v, dt) for k, v in soil_over.items()})
        base = prog["params"]._replace(ground=g._replace(soil=soil))
        # the raw point of the overridden soil (its calibrated fields are set from x)
        x0, _, _ = gradcheck.soil_and_gait(prog["simulation"]._replace(params=base))
        return prog, base, x0
    return prog, prog["params"], prog["x0"]


_PROGRAMS: dict = {}


def programs(s, a):
    """The compiled programs of one SCM set-up, shared by the variants that differ only in soil
    values: ``track(x, base)`` (head track, ground flags, gait frequency) and
    ``jvp(x, v, base, ref)`` (scalars and their tangent). This is the one place that runs the
    rollout (:func:`cobrax.gradcheck.head_track`)."""
    x0, apply, ns = gradcheck.soil_and_gait(s)
    dt_log = 1.0 / a.log_rate
    idx = [int(round(h / dt_log)) for h in a.horizons]
    i0 = int(round((a.t_settle + a.t_ramp) / dt_log))

    def track(x, base):
        p = apply(x, base)
        return gradcheck.head_track(s, p) + (p.gait.freq,)

    def scalars(xs, freq, ref):
        out = []
        for i, h in zip(idx, a.horizons):
            out.append(xs[i, 1] - xs[0, 1])
            out.append(jnp.sqrt(jnp.mean(jnp.sum((xs[: i + 1] - ref[: i + 1]) ** 2, -1))))
            out.append((xs[i, 1] - xs[i0, 1]) / (freq * (h - (a.t_settle + a.t_ramp))))
        return jnp.stack(out)

    def f(x, base, ref):
        xs, _, freq = track(x, base)
        return scalars(xs, freq, ref)

    return dict(
        x0=x0,
        ns=ns,
        params=s.params,
        simulation=s,
        track=jax.jit(track),
        scalars=scalars,
        jvp=jax.jit(lambda x, v, base, ref: jax.jvp(lambda y: f(y, base, ref), (x,), (v,))),
    )


def directions(rng, n_dirs, ns, nx):
    """n_dirs random unit directions in the soil block and n_dirs in the gait block."""
    out = []
    for block, (lo, hi) in (("soil", (0, ns)), ("gait", (ns, nx))):
        for i in range(n_dirs):
            v = np.zeros(nx)
            r = rng.standard_normal(hi - lo)
            v[lo:hi] = r / np.linalg.norm(r)
            out.append((f"{block}{i}", v))
    return out


def run_variant(a, variant, steps):
    t0 = time.perf_counter()
    prog, base, x0 = build(a, variant)
    ns = prog["ns"]
    ref_shift = np.zeros(x0.shape[0])
    ref_shift[0], ref_shift[2] = np.log(1.3), np.log(0.7)  # K_phi x 1.3, c x 0.7
    ref, ref_flags, _ = prog["track"](x0 + jnp.asarray(ref_shift, x0.dtype), base)
    flags = [int(ref_flags)]

    def primal(x):
        xs, fl, freq = prog["track"](x, base)
        flags.append(int(fl))
        return prog["scalars"](xs, freq, ref)

    jvp = lambda x, v: prog["jvp"](x, v, base, ref)
    rows = []
    rng = np.random.default_rng(a.seed)
    for name, v in directions(rng, a.dirs, ns, x0.shape[0]):
        r = gradcheck.ladder(jvp, x0, v, steps, primal=primal)
        ag = gradcheck.agreement(r["tangent"], r["cd"], steps, rtol=a.rtol)
        rough = gradcheck.roughness(r["tangent"], r["cd"], steps)
        for k, res in enumerate(ag):
            h = a.horizons[k // len(SCALARS)]
            rows.append(
                dict(
                    direction=name,
                    v=v.tolist(),
                    scalar=SCALARS[k % len(SCALARS)],
                    horizon=h,
                    f0=float(r["f0"][k]),
                    tangent=float(r["tangent"][k]),
                    cd=r["cd"][:, k].tolist(),
                    roughness=float(rough[k]),
                    goal_met=gradcheck.agrees_on(steps, res, 1e-4, 0.05),
                    **res,
                )
            )
            print(f"{variant:14s} {name:6s} {rows[-1]['scalar']:8s} H={h:<5g} "
                  f"t={rows[-1]['tangent']:+.4g} trend={res['trend']:+.4g} "
                  f"range={res['range']} rough={rough[k]:.3g}", flush=True)  # fmt: skip
    return dict(
        variant=variant,
        what=VARIANTS[variant][2],
        x0=np.asarray(x0).tolist(),
        ground_flags_max=max(flags),
        seconds=time.perf_counter() - t0,
        rows=rows,
    )


def summary(results):
    """Median roughness per variant, scalar and horizon (attribution table)."""
    out = {}
    for res in results:
        for r in res["rows"]:
            key = f"{res['variant']}/{r['scalar']}/{r['horizon']:g}"
            out.setdefault(key, []).append(r["roughness"])
    return {k: dict(median=float(np.median(v)), max=float(np.max(v))) for k, v in out.items()}


def plot(results, steps, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = results[0]
    horizons = sorted({r["horizon"] for r in base["rows"]})
    fig, axes = plt.subplots(
        len(SCALARS), len(horizons), figsize=(4 * len(horizons), 3 * len(SCALARS)), squeeze=False
    )
    for res in results:
        for r in res["rows"]:
            ax = axes[SCALARS.index(r["scalar"]), horizons.index(r["horizon"])]
            t = r["tangent"]
            rel = np.abs(np.asarray(r["cd"]) - t) / max(abs(t), 1e-300)
            ls = "-" if res is base else ":"
            ax.loglog(steps, np.maximum(rel, 1e-12), ls, marker=".",
                      label=f"{res['variant']}:{r['direction']}")  # fmt: skip
    for i, sc in enumerate(SCALARS):
        for j, h in enumerate(horizons):
            ax = axes[i, j]
            ax.axhline(0.1, color="k", lw=0.8)
            ax.axvspan(1e-4, 0.05, color="0.9", zorder=-1)
            ax.set_title(f"{sc}, H = {h:g} s", fontsize=9)
            ax.set_xlabel("step h (raw units)")
            ax.set_ylabel("|CD(h) - tangent| / |tangent|")
    axes[0, -1].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small grid, horizons 0.5 and 1 s")
    ap.add_argument("--horizons", type=float, nargs="+", default=None)
    ap.add_argument("--dirs", type=int, default=None, help="directions per block (soil, gait)")
    ap.add_argument("--variants", default="exact")
    ap.add_argument("--size", type=float, nargs=2, default=None)
    ap.add_argument("--center", type=float, nargs=2, default=None)
    ap.add_argument("--spacing", type=float, default=0.04)
    ap.add_argument("--slip-eps", type=float, default=0.01)
    ap.add_argument("--no-bulldozing", action="store_true")
    ap.add_argument("--scm-extra", default="", help="extra SCM keys, e.g. ', contact_ramp: 1e-4'")
    ap.add_argument("--t-settle", type=float, default=0.1)
    ap.add_argument("--t-ramp", type=float, default=0.2)
    ap.add_argument("--log-rate", type=float, default=50.0)
    ap.add_argument("--rtol", type=float, default=0.1)
    ap.add_argument("--steps", type=float, nargs="+", default=list(gradcheck.LADDER))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/scm_gradient_usefulness/result")
    a = ap.parse_args(argv)
    if a.quick:
        a.horizons = a.horizons or [0.5, 1.0]
        a.dirs = a.dirs or 1
        a.size = a.size or [2.0, 1.0]
        a.center = a.center or [0.8, 0.3]
    a.horizons = a.horizons or [1.0, 2.0, 5.0, 10.0]
    a.dirs = a.dirs or 2
    a.size = a.size or [2.4, 1.4]
    a.center = a.center or [0.8, 0.4]
    steps = tuple(sorted(a.steps))
    results = []
    for v in [v.strip() for v in a.variants.split(",") if v.strip()]:
        results.append(run_variant(a, v, steps))
        r = results[-1]
        print(f"{v}: {r['seconds']:.0f} s, ground flags {r['ground_flags_max']}", flush=True)
    out = dict(
        args=vars(a),
        steps=steps,
        scalars=SCALARS,
        rtol=a.rtol,
        goal="agree within rtol at every step in [1e-4, 0.05]",
        roughness=summary(results),
        results=results,
    )
    io.write_json(a.out + ".json", out)
    plot(results, steps, a.out + ".png")
    print("wrote", a.out + ".json", a.out + ".png")


if __name__ == "__main__":
    main()

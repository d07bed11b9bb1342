"""Coverage of the calibration's 2σ intervals over noise seeds (issue #30): how often the
reported interval holds the hidden truth, per parameter and interval method.

    python experiments/interval_coverage.py [--seeds 20] [--noise 0.002] [--grid 11]
        [--duration 2.0] [--out runs/interval_coverage] [--quick]

Problem: SCM seed sand on the small CPU grid of ``experiments/lm_convergence.py`` (2.4 × 1.0 m
at 4 cm, window 8, no bulldozing), Gait 1 at 1 Hz over ``--duration`` s at dt 2 ms, float32,
a 30 Hz recording of the bench's hidden truth K_φ 65k, n 0.70 (c, φ, k held at the truth) with
``--noise`` white noise per seed and a random start frame; the fitted parameters are the two of
the curved K_φ–n valley.

Cost: the simulation does not depend on the noise seed, so the rollouts are made once, as one
vmapped batch, on a ``--grid`` × ``--grid`` lattice in the raw coordinates (log K_φ, logit n)
around the truth (the truth is a node), and each seed's residual uses the head trajectory
interpolated on that lattice (Catmull–Rom in each coordinate, exact at the nodes, C1 between).
Every seed is then fitted by the library's own pieces, all seeds in one batch: the LM
(:func:`cobrax.calibrate.lm.lm_update`, secant Jacobian as ``jacobian="auto"`` on SCM,
:func:`cobrax.calibrate.secant_jacobian`), the estimate and Laplace interval
(:func:`cobrax.calibrate.uncertainty.estimate`) and the profile interval
(:func:`cobrax.calibrate.profile_intervals`, the same call as ``calibrate(interval="profile")``).
A fit or profile that leaves the lattice is counted and reported (the interpolant extrapolates
there). The interpolation error at the lattice's cell centres is measured and reported against
the noise.

Writes ``OUT/interval_coverage.json`` (atomically) and ``OUT/interval_coverage.png``; prints
the coverage table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))  # this checkout's cobrax

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import cobrax  # noqa: E402, F401
from cobrax import io  # noqa: E402
from cobrax.align import align_jax  # noqa: E402
from cobrax.calibrate import prepare_target, secant_jacobian, synthetic_recording  # noqa: E402
from cobrax.calibrate.lm import TrainState, lm_init, lm_update  # noqa: E402
from cobrax.calibrate.programs import model_head_positions  # noqa: E402
from cobrax.calibrate.uncertainty import (  # noqa: E402
    estimate,
    interval_identifiable,
    prior_range,
    profile_intervals,
    profile_to_physical,
)
from cobrax.config import load_config  # noqa: E402
from cobrax.recording import random_start_frame  # noqa: E402
from cobrax.reparam import resolve  # noqa: E402
from cobrax.simulate import make_simulation  # noqa: E402

PARAMS = "kphi,n"
TRUTH = np.array([0.065e6, 0.70])
HELD = dict(c=40.0, phi=31.0, k=0.03)  # the bench's truth, not fitted
BASE = [
    "gait.t_settle=0.2",
    "gait.t_ramp=0.2",
    "gait.freq=1.0",
    "sim.dtype=float32",
    "sim.dt=2e-3",
    "sim.log_rate=50",
    "terrain.scm.size=[2.4, 1.0]",
    "terrain.scm.center=[0.8, 0.3]",
    "terrain.scm.spacing=0.04",
    "terrain.scm.window=8",
    "terrain.scm.bulldozing.enabled=false",
    "terrain.scm.slip_eps=0.01",
]
HALF = np.array([0.7, 0.5])  # lattice half-widths in raw units (log K_φ; logit n)


def catmull_rom(x):
    """(4,) weights of the Catmull–Rom cubic at fraction x ∈ [0, 1) of its cell (nodes −1..2)."""
    x2, x3 = x * x, x * x * x
    return 0.5 * jnp.stack([-x3 + 2 * x2 - x, 3 * x3 - 5 * x2 + 2, -3 * x3 + 4 * x2 + x, x3 - x2])


def make_surrogate(grid_s, lo, step):
    """s(u): (M, 3) head positions at raw u (2,) interpolated on the lattice ``grid_s``
    (G, G, M, 3) with node k at lo + k·step; the index is clamped to the lattice."""
    G = grid_s.shape[0]

    def s(u):
        x = (u - lo) / step
        i = jnp.clip(jnp.floor(x), 1, G - 3)
        f = x - i
        i = i.astype(jnp.int32)
        w0, w1 = catmull_rom(f[0]), catmull_rom(f[1])
        z = jnp.zeros((), jnp.int32)
        blk = jax.lax.dynamic_slice(grid_s, (i[0] - 1, i[1] - 1, z, z), (4, 4) + grid_s.shape[2:])
        return jnp.einsum("a,b,abmc->mc", w0, w1, blk)

    return s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--noise", type=float, default=0.002, help="position noise σ [m]")
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--grid", type=int, default=11, help="lattice nodes per coordinate (odd)")
    ap.add_argument("--starts", type=int, default=2, help="LM starts per seed")
    ap.add_argument("--steps", type=int, default=20, help="LM iterations")
    ap.add_argument("--out", default="runs/interval_coverage")
    ap.add_argument("--quick", action="store_true", help="1 s, 5×5 lattice, 4 seeds")
    a = ap.parse_args(argv)
    if a.quick:
        a.duration, a.grid, a.seeds = 1.0, 7, 4
    if a.grid < 5 or a.grid % 2 == 0:
        raise ValueError(f"--grid must be odd and >= 5, got {a.grid}")
    if a.seeds < 1 or a.starts < 1 or a.steps < 1 or a.noise <= 0:
        raise ValueError("--seeds, --starts, --steps must be >= 1 and --noise > 0")
    os.makedirs(a.out, exist_ok=True)
    jax.config.update("jax_enable_x64", True)  # the fits in float64; the rollouts float32
    t_all = time.perf_counter()
    cfg = load_config("configs/sidewinding_scm.yaml", BASE + [f"sim.duration={a.duration}"])
    sim = make_simulation(cfg)
    nominal = resolve(PARAMS, sim.params).get(sim.params)  # seed sand: the starts' centre
    held = resolve(",".join(HELD), sim.params)
    base = held.apply(sim.params, np.asarray(list(HELD.values())))
    pset = resolve(PARAMS, base)
    u_true = pset.to_raw(TRUTH)
    dtype = sim.model.link_mass.dtype
    # the recorded sample times, from one recording (every seed has the same times)
    rec0 = synthetic_recording(sim, PARAMS, TRUTH, rate_hz=30.0, noise_sigma=0.0, seed=0)
    tg = prepare_target(sim, rec0)
    idx, frac = jnp.asarray(tg.index), jnp.asarray(tg.frac, dtype)

    # ---- the lattice of rollouts, one vmapped batch
    G = a.grid
    step = 2.0 * HALF / (G - 1)
    lo = u_true - HALF
    nodes = (
        lo[None, :]
        + np.stack(np.meshgrid(np.arange(G), np.arange(G), indexing="ij"), -1).reshape(-1, 2) * step
    )
    mids = nodes[
        (nodes[:, 0] < lo[0] + 2 * HALF[0] - 1e-9) & (nodes[:, 1] < lo[1] + 2 * HALF[1] - 1e-9)
    ]
    mids = mids[:: max(1, len(mids) // 6)][:6] + 0.5 * step  # a few cell centres: the check

    def heads(u):
        params = pset.apply(base, pset.to_physical(u))
        xs = model_head_positions(sim.model, params, sim.qpos0)
        f = frac[:, None]
        return xs[idx] * (1.0 - f) + xs[idx + 1] * f

    batch_heads = jax.jit(jax.vmap(heads))
    t0 = time.perf_counter()
    pts = jnp.asarray(np.concatenate([nodes, mids]), dtype)
    out = np.asarray(batch_heads(pts), np.float64)
    t_grid = time.perf_counter() - t0
    grid_s = jnp.asarray(out[: G * G].reshape(G, G, -1, 3))
    sur = make_surrogate(grid_s, jnp.asarray(lo), jnp.asarray(step))
    interp_err = float(np.max(np.abs(np.asarray(jax.vmap(sur)(jnp.asarray(mids))) - out[G * G :])))
    print(
        f"lattice: {G}x{G} + {len(mids)} check rollouts of {a.duration} s in {t_grid:.0f} s; "
        f"interpolation error at cell centres {interp_err * 1e3:.3f} mm "
        f"(noise {a.noise * 1e3:g} mm)"
    )

    # ---- the recordings: truth (a node) + noise, random start frame, per seed
    s_true = np.asarray(sur(jnp.asarray(u_true)), np.float64)
    Y = []
    for seed in range(a.seeds):  # as cobrax.recording.synthesize: noise, then the frame
        rng = np.random.default_rng(1000 + seed)
        noisy = s_true + a.noise * rng.normal(size=s_true.shape)
        R, t = random_start_frame(rng)
        Y.append(noisy @ R.T + t)
    Y = jnp.asarray(np.stack(Y))

    def residual(u, y):
        s = sur(u)
        _, _, aligned, _ = align_jax(s, y, None, "yaw")
        return (aligned - y).ravel()

    h = 0.05  # the secant step of calibrate's SCM default

    @jax.jit
    def jac_rows(U, Yr):
        def one(u, y):
            r, J, _ = secant_jacobian(
                lambda v: (residual(v, y), jnp.zeros(1, jnp.int32)), u[None], h
            )
            return r[0], J[0]

        return jax.vmap(one)(U, Yr)

    # ---- LM for every seed and start, one batch
    rng = np.random.default_rng(7)
    S = a.starts
    theta0 = pset.sample(rng, a.seeds * S, nominal, spread=3.0)
    u0 = np.clip(pset.to_raw(theta0), lo + step, lo + 2 * HALF - step)
    seed_of = np.repeat(np.arange(a.seeds), S)
    U = jnp.asarray(u0, jnp.float64)
    st = TrainState(U, lm_init(U), jnp.asarray(0, jnp.int32), jnp.full((a.steps, len(U)), jnp.nan))
    t0 = time.perf_counter()
    for _ in range(a.steps):
        r, J = jac_rows(st.u, Y[seed_of])
        st = lm_update(st, r, J, 1e-4)
        if bool(np.all(np.asarray(st.opt_state.conv) != 0)):
            break
    u_fin = np.asarray(st.opt_state.u)
    r_fin, J_fin = (np.asarray(x, np.float64) for x in jac_rows(jnp.asarray(u_fin), Y[seed_of]))
    t_lm = time.perf_counter() - t0

    # ---- intervals per seed: Laplace via estimate(); profile batched over every seed
    prior = prior_range(pset, nominal, init_spread=3.0)
    tr = [s.transform for s in pset.specs]
    est = []
    for k in range(a.seeds):
        rows = slice(k * S, (k + 1) * S)
        est.append(estimate(pset, u_fin[rows], r_fin[rows], J_fin[rows], 4, 1e-4, 1.0, prior=prior))
    best_rows = np.array([k * S + e.best for k, e in enumerate(est)])
    t0 = time.perf_counter()
    prof = profile_intervals(
        lambda Ub, fit: jac_rows(jnp.asarray(Ub), Y[np.asarray(fit)]),
        u_fin[best_rows], r_fin[best_rows], J_fin[best_rows],
        np.array([e.analysis["sigma2"] for e in est]),
    )  # fmt: skip
    t_prof = time.perf_counter() - t0

    methods = {"laplace": [], "laplace+starts": [], "profile": []}
    off_lattice = 0
    rows_out = []
    for k, e in enumerate(est):
        lap = e.analysis["laplace_interval"]
        pro = profile_to_physical(pset, prof.bound_u[k], prof.open[k])
        methods["laplace"].append(lap)
        methods["laplace+starts"].append(e.interval)
        methods["profile"].append(pro)
        reach = np.concatenate(
            [
                prof.bound_u[k].ravel() - np.repeat(lo, 2),
                np.repeat(lo + 2 * HALF, 2) - prof.bound_u[k].ravel(),
            ]
        )
        off_lattice += int(np.any(reach < step.min()))
        rows_out.append(dict(
            seed=1000 + k, theta=e.theta.tolist(), laplace=lap.tolist(), profile=pro.tolist(),
            profile_converged=prof.converged[k].tolist(), sigma2=e.analysis["sigma2"],
            identifiable_laplace=interval_identifiable(lap, prior, tr)[0].tolist(),
            identifiable_profile=interval_identifiable(pro, prior, tr)[0].tolist(),
        ))  # fmt: skip
    cov = {}
    for m, ivs in methods.items():
        ivs = np.stack(ivs)
        inside = (ivs[:, :, 0] <= TRUTH) & (ivs[:, :, 1] >= TRUTH)
        cov[m] = dict(zip(pset.names, inside.mean(0).tolist()))
    wall = time.perf_counter() - t_all
    print(
        f"\ncoverage of the truth by the 2σ interval over {a.seeds} seeds "
        f"(nominal 95.4 %; {a.duration} s, noise {a.noise * 1e3:g} mm):"
    )
    print(f"{'method':16s}" + "".join(f"{n:>10s}" for n in pset.names))
    for m, c in cov.items():
        print(f"{m:16s}" + "".join(f"{100 * c[n]:9.0f}%" for n in pset.names))
    print(
        f"wall {wall:.0f} s (lattice {t_grid:.0f} s, LM {t_lm:.0f} s, profile {t_prof:.0f} s, "
        f"{prof.iterations} rounds); profiles leaving the lattice: {off_lattice}; "
        f"profile sides converged: {prof.converged.mean():.0%}"
    )
    result = dict(
        problem=dict(params=PARAMS, truth=TRUTH.tolist(), held=HELD, base=BASE,
                     duration=a.duration, noise=a.noise, rate_hz=30.0, seeds=a.seeds,
                     starts=a.starts, lm_steps=a.steps, lattice=G, lattice_half_raw=HALF.tolist()),
        coverage=cov, fits=rows_out, interpolation_error_m=interp_err,
        profiles_off_lattice=off_lattice, profile_converged=float(prof.converged.mean()),
        timing=dict(wall_s=wall, lattice_s=t_grid, lm_s=t_lm, profile_s=t_prof,
                    profile_rounds=prof.iterations, device=str(jax.devices()[0])),
        command="python experiments/interval_coverage.py " + " ".join(argv or sys.argv[1:]),
    )  # fmt: skip
    io.write_json(os.path.join(a.out, "interval_coverage.json"), result)
    plot(os.path.join(a.out, "interval_coverage.png"), pset.names, methods, TRUTH, cov)
    return result


def plot(path, names, methods, truth, cov):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(names), figsize=(5.5 * len(names), 4.0))
    for j, ax in enumerate(np.atleast_1d(axes)):
        for m_i, (m, ivs) in enumerate(methods.items()):
            ivs = np.stack(ivs)[:, j]
            y = np.arange(len(ivs)) + 0.25 * (m_i - 1)
            ax.hlines(y, ivs[:, 0], ivs[:, 1], color=f"C{m_i}", lw=1.5,
                      label=f"{m} ({100 * cov[m][names[j]]:.0f} %)")  # fmt: skip
        ax.axvline(truth[j], color="k", lw=1)
        ax.set_xlabel(names[j])
        ax.set_ylabel("noise seed")
        ax.legend(fontsize=8)
    fig.suptitle("2σ intervals per seed and the truth (coverage in the legend)", fontsize=10)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


if __name__ == "__main__":
    main()

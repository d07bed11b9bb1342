"""Where does the SCM step's time go? Time, flops and bytes of each stage of
:meth:`cobrax.soil.scm.SCMModel.step`, with every window tested against all 12 links
(``ray_candidates: 0``) and against the links that can reach it (``ray_candidates: K``), and the
env-steps/s of the SCM step alone and of the whole COBRA rollout for both, interleaved in one
process.

    python benchmarks/profile_scm_stages.py --batches 1,64 --dtypes float32,float64 --out DIR

Case: COBRA's 12 links (capsules, radius 0.04 m, half length 0.0308 m, 0.1417 m apart) along a
travelling sinusoid pressed 5 mm into seed sand, the 9 x 8 m grid at 2 cm, window 9 (``window:
auto`` for a COBRA link), bulldozing on. The stages are what ``step`` does, in its order, each
jitted alone (vmapped over the batch) on the outputs of the previous one:

* ``gather``: window origins and the five state windows (level, level0, s_p, sigma_y, j), node xy;
* ``rays``: the ray tests and the owner of every node (:meth:`SCMModel._rays`);
* ``patch``: the span-polygon patch of each body (1/b);
* ``law``: normals, velocities, the node law, wrench, normal force;
* ``scatter``: the updates added back to the grid (level, s_p, sigma_y, j, sigma, tau);
* ``bulldozing``: :func:`cobrax.soil.bulldozing.bulldoze`;
* ``step``: the whole step (its time is below the sum: XLA fuses across stages).

flops and bytes are XLA's cost analysis of each compiled stage (per batch, per step); ms is the
median of ``--repeats`` calls, the two settings interleaved call by call. ``empty`` is the cost of
a call that does nothing (dispatch), included in every stage's ms. Rollouts: env-steps/s of
``--steps`` steps of the SCM step alone (lax.scan, fixed poses) and of the COBRA sidewinding
rollout (``cobrax bench``'s SCM case) for each setting, medians of ``--repeats`` interleaved runs.
Writes ``DIR/profile_scm_stages.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

NLINK, SPACING, RADIUS, HALF = 12, 1.7 / 12, 0.04, 0.0308


def pose(t, phase, dtype):
    """Kinematics of COBRA-sized links along y = A sin(k x - w t + phase), 5 mm in the soil."""
    from cobrax.contact.base import Kinematics

    s = jnp.arange(NLINK, dtype=dtype) * SPACING
    A, k, w = 0.15, 2 * np.pi / 0.9, 2 * np.pi * 0.4
    x = -0.8 + s + 0.1 * t
    y = A * jnp.sin(k * x - w * t + phase)
    yaw = jnp.arctan(A * k * jnp.cos(k * x - w * t + phase))
    z = RADIUS - 0.005 + 0.003 * jnp.sin(3.0 * t + s)
    a = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), 0.0 * yaw], -1)
    e2 = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], dtype), a.shape)
    rot = jnp.stack([jnp.cross(a, e2), e2, a], axis=-1)
    c = jnp.stack([x, y, z], -1)
    vel = jnp.stack([0.1 + 0 * x, -A * w * jnp.cos(k * x - w * t + phase), 0 * x], -1)
    return Kinematics(center=c, rot=rot, com=c, vel=vel, omega=jnp.zeros_like(c))


def stages(model, params, shape, dt):
    """Per-world stage functions of ``model.step`` (same calls, same order)."""
    from cobrax.mathx import safe_norm
    from cobrax.soil import bulldozing as bz
    from cobrax.soil import windows
    from cobrax.soil.scm import MISS, node_law, soil_scalar, span_patch

    nb, W, d = model.n_bodies, model.window, model.spacing
    ix = windows.use_index(model.transfer)
    he = jnp.zeros((nb, 3), params.surface.z0.dtype)

    def gather(state, kin):
        origin = model._origins(kin.center)
        win = [windows.gather(a, origin, W, in_grid=True, index=ix)
               for a in (state.level, state.level0, state.sp, state.sy, state.j)]  # fmt: skip
        dtype = state.level.dtype
        ar = jnp.arange(W, dtype=dtype)
        X = model.x0 + d * (origin[:, 0, None, None].astype(dtype) + ar[None, None, :])
        Y = model.y0 + d * (origin[:, 1, None, None].astype(dtype) + ar[None, :, None])
        return origin, win, jnp.stack(jnp.broadcast_arrays(X, Y), axis=-1)

    def rays(xy, kin, lev):
        z_c, cand, crowded = model._rays(xy, kin, shape, he, lev)
        z_hit = jnp.min(z_c, axis=1)
        slot = jnp.argmin(z_c, axis=1)
        owner = jnp.take_along_axis(cand[:, :, None, None], slot[:, None], axis=1)[:, 0]
        hit = (z_hit < 0.5 * MISS) & (owner == jnp.arange(nb)[:, None, None])
        return z_hit, hit, crowded

    def patch(hit):
        return span_patch(hit, d).oob

    def law(xy, win, z_hit, hit, oob, kin):
        lev, lev0, sp_w, sy_w, j_w = win
        _, N = model.surface.height_normal(params.surface, xy)
        p = jnp.concatenate([xy, lev[..., None]], axis=-1)
        r = p - kin.com[:, None, None, :]
        v = kin.vel[:, None, None, :] + jnp.cross(kin.omega[:, None, None, :], r)
        vn = jnp.sum(v * N, axis=-1)
        vt_vec = v - vn[..., None] * N
        vt = safe_norm(vt_vec)
        T = -vt_vec / jnp.where(vt > 0, vt, 1.0)[..., None]
        res = node_law(params.soil, hit, jnp.where(hit, z_hit, lev), lev, lev0, sp_w, sy_w, j_w,
                       N[..., 2], vn, vt, oob[:, None, None], dt)  # fmt: skip
        F = d * d * (res.sigma[..., None] * N + res.tau[..., None] * T)
        wrench = jnp.concatenate(
            [jnp.sum(F, axis=(1, 2)), jnp.sum(jnp.cross(r, F), axis=(1, 2))], -1
        )
        return res, wrench, safe_norm(jnp.sum(d * d * res.sigma[..., None] * N, axis=(1, 2)))

    def scatter(state, origin, win, res):
        lev, _, sp_w, sy_w, j_w = win
        add = lambda a, new, old: windows.add(a, origin, new - old, in_grid=True, index=ix)
        sigma = windows.set_zero(state.sigma, state.origin, W, index=ix)
        tau = windows.set_zero(state.tau, state.origin, W, index=ix)
        return (
            add(state.level, res.level, lev), add(state.sp, res.sp, sp_w),
            add(state.sy, res.sy, sy_w), add(state.j, res.j, j_w),
            windows.add(sigma, origin, res.sigma, in_grid=True, index=ix),
            windows.add(tau, origin, res.tau, in_grid=True, index=ix),
        )  # fmt: skip

    def bulldoze(level, level0, sigma, origin, res, sp_w):
        touched = res.sigma > 0
        dsp = jnp.where(touched, res.sp - sp_w, 0.0)
        return bz.bulldoze(
            level, level0, sigma, origin, touched, jnp.sum(dsp, axis=(1, 2)),
            soil_scalar(params.soil.erosion_angle), soil_scalar(params.soil.flow_factor),
            nx=model.nx, ny=model.ny, window=W, spacing=d, iterations=model.iterations,
            rings=model.rings, index=ix,
        )  # fmt: skip

    def step(state, kin):
        out, new = model.step(params, state, kin, shape, dt)
        return out.wrench, new

    return dict(gather=gather, rays=rays, patch=patch, law=law, scatter=scatter,
                bulldozing=bulldoze, step=step)  # fmt: skip


def cost(compiled) -> dict:
    c = compiled.cost_analysis()
    c = c[0] if isinstance(c, list | tuple) else c
    return {"flops": float(c.get("flops", 0.0)), "bytes": float(c.get("bytes accessed", 0.0))}


def median_ms(calls, repeats):
    """Interleaved medians (ms) of the zero-argument callables ``calls`` (name -> fn)."""
    ts = {k: [] for k in calls}
    for _ in range(repeats):
        for k, f in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            ts[k].append(1e3 * (time.perf_counter() - t0))
    return {k: statistics.median(v) for k, v in ts.items()}


def profile_stages(models, params, batch, dtype, repeats):
    """Per-stage flops, bytes and ms for each model (name -> SCMModel), interleaved."""
    from cobrax.contact.base import LinkShape

    shape = LinkShape(radius=jnp.full(NLINK, RADIUS, dtype), half_length=jnp.full(NLINK, HALF,
                      dtype), mass=jnp.full(NLINK, 0.5, dtype))  # fmt: skip
    phase = jnp.linspace(0.0, 2 * np.pi, batch, dtype=dtype)
    kin = jax.vmap(lambda p: pose(jnp.asarray(0.5, dtype), p, dtype))(phase)
    V = lambda f: jax.jit(jax.vmap(f))  # noqa: E731
    rows, calls = {}, {}
    for name, model in models.items():
        st = stages(model, params, shape, 1e-3)
        state = jax.vmap(lambda _, m=model: m.init(params))(jnp.arange(batch))
        # settle: a few steps so that sinkage, sigma_y and the touched set are not trivial
        stepf = V(st["step"])
        for _ in range(5):
            _, state = stepf(state, kin)
        args = {"gather": (state, kin)}
        origin, win, xy = V(st["gather"])(*args["gather"])
        args["rays"] = (xy, kin, win[0])
        z_hit, hit, _ = V(st["rays"])(*args["rays"])
        args["patch"] = (hit,)
        oob = V(st["patch"])(hit)
        args["law"] = (xy, win, z_hit, hit, oob, kin)
        res, _, _ = V(st["law"])(*args["law"])
        args["scatter"] = (state, origin, win, res)
        level, _, _, _, sigma, _ = V(st["scatter"])(*args["scatter"])
        args["bulldozing"] = (level, state.level0, sigma, origin, res, win[2])
        args["step"] = (state, kin)
        r = {}
        for stage, f in st.items():
            comp = V(f).lower(*args[stage]).compile()
            r[stage] = cost(comp)
            calls[(name, stage)] = lambda c=comp, a=args[stage]: c(*a)
        rows[name] = r
    empty = jax.jit(lambda x: x).lower(jnp.zeros(())).compile()
    calls[("-", "empty")] = lambda: empty(jnp.zeros(()))
    ms = median_ms(calls, repeats)
    for (name, stage), v in ms.items():
        if name == "-":
            continue
        rows[name][stage]["ms"] = v
    return {"batch": batch, "dtype": str(jnp.dtype(dtype)), "empty_ms": ms[("-", "empty")],
            "stages": rows}  # fmt: skip


def scm_rollouts(models, params, batch, dtype, steps, repeats):
    """env-steps/s of ``steps`` SCM steps alone (fixed poses; state donated and carried)."""
    from cobrax.contact.base import LinkShape

    shape = LinkShape(radius=jnp.full(NLINK, RADIUS, dtype), half_length=jnp.full(NLINK, HALF,
                      dtype), mass=jnp.full(NLINK, 0.5, dtype))  # fmt: skip
    phase = jnp.linspace(0.0, 2 * np.pi, batch, dtype=dtype)
    runs, states, out = {}, {}, {}
    for name, model in models.items():

        def roll(state, ph, model=model):
            def body(s, t):
                o, s = model.step(params, s, pose(t, ph, dtype), shape, 1e-3)
                return s, o.wrench[:, 2]

            return jax.lax.scan(body, state, jnp.arange(steps, dtype=dtype) * 1e-3)

        runs[name] = jax.jit(jax.vmap(roll))
        states[name] = jax.vmap(lambda _, m=model: m.init(params))(jnp.arange(batch))
        t0 = time.perf_counter()
        _, fz = runs[name](states[name], phase)
        jax.block_until_ready(fz)
        out[name] = {"compile_s": time.perf_counter() - t0}
    calls = {k: (lambda k=k: runs[k](states[k], phase)[1]) for k in runs}
    ms = median_ms(calls, repeats)
    fz = {k: np.asarray(runs[k](states[k], phase)[1]) for k in runs}
    names = list(models)
    for k in names:
        out[k]["env_steps_per_s"] = batch * steps / (ms[k] * 1e-3)
    out["max_abs_fz_diff"] = float(np.max(np.abs(fz[names[0]] - fz[names[-1]])))
    return out


def cobra_rollouts(cands, batch, dtype, steps, repeats):
    """env-steps/s of the COBRA SCM rollout (``cobrax bench``'s case) per ray_candidates."""
    from cobrax import bench
    from cobrax.batch import batched_rollout

    runs, out = {}, {}
    for k in cands:
        sets = [f"terrain.scm.ray_candidates={k}", f"sim.dtype={dtype}"]
        s = bench.simulation_for("scm", steps * 1e-3, sets=sets)
        params, axes = bench.variants(s, "scm", batch)
        fn = jax.jit(lambda p, s=s, axes=axes: batched_rollout(s.model, p, axes, s.qpos0))
        t0 = time.perf_counter()
        lowered = fn.lower(params)
        t1 = time.perf_counter()
        comp = lowered.compile()
        t2 = time.perf_counter()
        final, log = comp(params)
        jax.block_until_ready(log.xpos)
        runs[k] = (comp, params)
        out[k] = {"trace_lower_s": t1 - t0, "compile_s": t2 - t1,
                  "counters": {n: int(np.max(v)) for n, v in
                               s.model.ground.counters(final.ground).items()}}  # fmt: skip
    calls = {k: (lambda k=k: runs[k][0](runs[k][1])[1].xpos) for k in runs}
    ms = median_ms(calls, repeats)
    xs = {k: np.asarray(runs[k][0](runs[k][1])[1].xpos) for k in runs}
    for k in cands:
        out[k]["env_steps_per_s"] = batch * steps / (ms[k] * 1e-3)
    out["max_abs_xpos_diff"] = float(np.max(np.abs(xs[cands[0]] - xs[cands[-1]])))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", default="1,64")
    ap.add_argument("--dtypes", default="float32,float64")
    ap.add_argument("--candidates", type=int, default=3, help="K of the culled setting")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--steps", type=int, default=200, help="steps of the SCM-alone rollouts")
    ap.add_argument("--cobra-steps", type=int, default=200, help="steps of the COBRA rollouts")
    ap.add_argument("--what", default="stages,scm,cobra")
    ap.add_argument("--out", default="runs/profile_scm_stages")
    a = ap.parse_args(argv)
    from cobrax.bench import device_meta
    from cobrax.io import write_json
    from cobrax.soil import make_scm

    batches = [int(b) for b in a.batches.split(",")]
    what = a.what.split(",")
    rec = {**device_meta(), "candidates": a.candidates, "stages": [], "scm": [], "cobra": []}
    path = os.path.join(a.out, "profile_scm_stages.json")
    os.makedirs(a.out, exist_ok=True)
    for dt_name in a.dtypes.split(","):
        x64 = dt_name == "float64"
        jax.config.update("jax_enable_x64", x64)
        dtype = jnp.float64 if x64 else jnp.float32
        cfg = {"soil": "seed_sand", "size": [9.0, 8.0], "spacing": 0.02, "window": 9,
               "bulldozing": {"enabled": True}, "ray_candidates": 0}  # fmt: skip
        m0, params = make_scm(cfg, NLINK, dtype=dtype)
        models = {"all": m0, f"K{a.candidates}": dataclasses.replace(m0, candidates=a.candidates)}
        for b in batches:
            if "stages" in what:
                r = profile_stages(models, params, b, dtype, a.repeats)
                rec["stages"].append(r)
                for name, st in r["stages"].items():
                    print(f"{dt_name} b{b} {name}: " + ", ".join(
                        f"{k} {v['ms']:.3f} ms {v['flops'] / 1e6:.2f} MF {v['bytes'] / 1e6:.2f} MB"
                        for k, v in st.items()), flush=True)  # fmt: skip
            if "scm" in what:
                r = {"batch": b, "dtype": dt_name,
                     **scm_rollouts(models, params, b, dtype, a.steps, a.repeats)}  # fmt: skip
                rec["scm"].append(r)
                print("scm alone", r, flush=True)
            if "cobra" in what:
                r = {
                    "batch": b,
                    "dtype": dt_name,
                    **cobra_rollouts([0, a.candidates], b, dt_name, a.cobra_steps, a.repeats),
                }
                rec["cobra"].append(r)
                print("cobra", r, flush=True)
            write_json(path, rec)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()

"""SCM throughput: (a) the single-body plate / drag rollouts, (b) a synthetic 12-capsule snake
moving along a sinusoid over the 9 x 8 m, 2 cm grid, vmapped over a batch of worlds.

    python benchmarks/bench_scm.py            # full: grid 9x8 m, batch 1024 and 4096
    python benchmarks/bench_scm.py --quick    # CPU smoke: grid 2x2 m, batch 4 and 16

Prints a table and writes benchmarks/results/scm_<device>.json. Env-steps/s = batch * steps / s
(after compilation, timed with block_until_ready)."""

from __future__ import annotations

import argparse
import json
import os
import time

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

import cobrax  # noqa: F401
from cobrax.contact.base import Kinematics, LinkShape  # noqa: E402
from cobrax.soil import make_scm, memory_report  # noqa: E402
from cobrax.soil.driver import horizontal_capsule_rot, run_single_body  # noqa: E402

NLINK, LINK_LEN, RADIUS = 12, 1.7 / 12, 0.04


def snake_kinematics(t, phase):
    """12 horizontal capsules along a travelling sinusoid y = A sin(k x - w t + phase)."""
    s = jnp.arange(NLINK) * LINK_LEN
    x = -0.8 + s + 0.1 * t
    A, k, w = 0.15, 2 * jnp.pi / 0.9, 2 * jnp.pi * 0.4
    y = A * jnp.sin(k * x - w * t + phase)
    yaw = jnp.arctan(A * k * jnp.cos(k * x - w * t + phase))
    z = RADIUS - 0.005 + 0.003 * jnp.sin(3.0 * t + s)
    a = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), 0.0 * yaw], -1)
    e2 = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), a.shape)
    e1 = jnp.cross(a, e2)
    rot = jnp.stack([e1, e2, a], axis=-1)  # columns; axis = rot[..., 2]
    c = jnp.stack([x, y, z], -1)
    vel = jnp.stack([0.1 + 0 * x, -A * w * jnp.cos(k * x - w * t + phase), 0.009 * jnp.cos(
        3.0 * t + s)], -1)  # fmt: skip
    return Kinematics(center=c, rot=rot, com=c, vel=vel, omega=jnp.zeros_like(c))


def bench_snake(cfg, batch, n_steps, dt=1e-3):
    model, params = make_scm(cfg, NLINK, dtype=jnp.float32)
    shape = LinkShape(radius=jnp.full(NLINK, RADIUS), half_length=jnp.full(NLINK, LINK_LEN / 2),
                      mass=jnp.full(NLINK, 0.5))  # fmt: skip

    def rollout(state, phase, t0):
        def body(st, i):
            kin = snake_kinematics(t0 + i * dt, phase)
            out, st = model.step(params, st, kin, shape, dt)
            return st, jnp.sum(out.wrench[:, 2])

        return lax.scan(body, state, jnp.arange(n_steps, dtype=jnp.float32))

    run = jax.jit(jax.vmap(rollout, in_axes=(0, 0, None)), donate_argnums=0)
    st = jax.vmap(lambda _: model.init(params))(jnp.arange(batch))
    phase = jnp.linspace(0, 2 * np.pi, batch)
    t = time.perf_counter()
    st, fz = run(st, phase, 0.0)
    jax.block_until_ready(fz)
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    st, fz = run(st, phase, n_steps * dt)
    jax.block_until_ready(fz)
    el = time.perf_counter() - t
    rep = memory_report(model, batch)
    return dict(case="snake12", batch=batch, steps=n_steps, seconds=el, compile_s=compile_s,
                env_steps_per_s=batch * n_steps / el, bytes_per_world=rep["bytes_per_world"],
                grid=list(rep["grid"]), overflow=int(jnp.max(st.overflow)),
                mean_fz=float(jnp.mean(fz)), bulldozing=cfg["bulldozing"]["enabled"])  # fmt: skip


def bench_single(kind, n_steps, bulldozing=False):
    d = 0.02
    cfg = {"size": [1.0, 1.0], "spacing": d, "window": 16, "bulldozing": {"enabled": bulldozing}}
    if kind == "plate":
        model, params = make_scm(cfg, 1, kinds=("box",))
        f = lambda p: run_single_body(
            model,
            p,
            half_extents=(0.1, 0.1, 0.025),
            x0=d / 2,
            y0=d / 2,
            z0=0.025,
            mass=10.0,
            n_steps=n_steps,
        )[0]["z"]
    else:
        model, params = make_scm(cfg, 1)
        f = lambda p: run_single_body(model, p, radius=0.03, half_length=0.07,
                                      rot=horizontal_capsule_rot(), x0=-0.05, y0=d / 2, z0=0.03,
                                      mass=0.5, n_steps=n_steps, speed=0.05,
                                      settle_time=0.5)[0]["z"]  # fmt: skip
    run = jax.jit(f)
    t = time.perf_counter()
    jax.block_until_ready(run(params))
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(run(params))
    el = time.perf_counter() - t
    return dict(case=kind + ("+bulldozing" if bulldozing else ""), batch=1, steps=n_steps,
                seconds=el, compile_s=compile_s, env_steps_per_s=n_steps / el,
                bytes_per_world=memory_report(model)["bytes_per_world"],
                grid=[model.ny, model.nx])  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny CPU smoke run")
    ap.add_argument("--batches", type=int, nargs="*", default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    device = jax.devices()[0].platform
    size = [2.0, 2.0] if args.quick else [9.0, 8.0]
    batches = args.batches or ([4, 16] if args.quick else [1024, 4096])
    steps = args.steps or (50 if args.quick else 200)
    rows = [bench_single("plate", 2000), bench_single("drag", 2500),
            bench_single("drag", 2500, bulldozing=True)]  # fmt: skip
    for bd in (False, True):
        cfg = {"size": size, "spacing": 0.02, "window": 16, "bulldozing": {"enabled": bd}}
        for b in batches:
            rows.append(bench_snake(cfg, b, steps))
    print(f"{'case':<20}{'batch':>7}{'steps':>7}{'s':>9}{'compile s':>11}{'env-steps/s':>14}"
          f"{'MB/world':>10}")  # fmt: skip
    for r in rows:
        print(f"{r['case'] + (' +bd' if r.get('bulldozing') else ''):<20}{r['batch']:>7}"
              f"{r['steps']:>7}{r['seconds']:>9.3f}{r['compile_s']:>11.2f}"
              f"{r['env_steps_per_s']:>14.0f}{r['bytes_per_world'] / 1e6:>10.2f}")  # fmt: skip
    out = args.out or os.path.join(os.path.dirname(__file__), "results", f"scm_{device}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    tmp = out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(dict(device=str(jax.devices()[0]), quick=args.quick, rows=rows), fh, indent=1)
    os.replace(tmp, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

"""Env-steps/s of the COBRA rollout on rigid / compliant (/ SCM) ground vs MJX's own contact.

    python benchmarks/bench_rollout.py --batches 1,64 --steps 500            # CPU
    python benchmarks/bench_rollout.py --batches 1024,4096,16384 --steps 1000 # GPU

For each terrain and batch: jit-compile a vmapped rollout of ``--steps`` steps (Gait 1, 0.4 Hz,
gait running from t = 0, float32), run it once to warm up, then time ``--repeats`` runs and keep
the median. The baseline is the same snake with MJX's native capsule–plane contact and its
constraint solver (Newton, 1 iteration, 4 line-search iterations), driven by the same gait
commands, timed the same way on the same device in the same process. Writes
``benchmarks/results/rollout_<device>.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

import cobrax  # noqa: E402,F401
from cobrax.batch import batched_rollout, make_batch  # noqa: E402
from cobrax.config import load_config  # noqa: E402
from cobrax.gait import joint_targets  # noqa: E402
from cobrax.robot import to_mjcf  # noqa: E402
from cobrax.simulate import make_simulation  # noqa: E402


def _time(fn, args, repeats):
    out = fn(*args)
    jax.block_until_ready(out)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


class NoGround:
    """Ground that applies nothing: isolates the cost of the robot step (profiling aid)."""

    def init(self, params):
        return jnp.zeros(())

    def step(self, params, state, kin, shape, dt):
        from cobrax.contact.base import TerrainOutput

        z = jnp.zeros_like(shape.radius)
        return TerrainOutput(jnp.zeros((z.shape[0], 6), z.dtype), z, z, z), state


def bench_cobrax(config, terrain, batch, steps, repeats):
    if terrain == "none":
        import dataclasses

        s = make_simulation(
            load_config(
                config,
                [
                    "gait.t_settle=0",
                    "gait.t_ramp=0.2",
                    f"sim.duration={steps * 1e-3}",
                    "sim.log_rate=100",
                    "output.plot=false",
                ],
            )
        )
        sim = dataclasses.replace(s.sim, ground=NoGround())
        params, axes = make_batch(s.params, {"gait.amp_yaw": np.linspace(0.2, 0.4, batch)})
        fn = jax.jit(lambda p: batched_rollout(sim, p, axes, s.qpos0)[1].xpos)
        t0 = time.perf_counter()
        fn(params).block_until_ready()
        compile_s = time.perf_counter() - t0
        dt = _time(fn, (params,), repeats)
        return {"steps_per_s": batch * sim.n_steps / dt, "wall_s": dt, "compile_s": compile_s}
    sets = (
        [] if terrain != "scm" else ["terrain.scm={soil: seed_sand, bulldozing: {enabled: true}}"]
    ) + [
        f"terrain.model={terrain}",
        "gait.t_settle=0",
        "gait.t_ramp=0.2",
        f"sim.duration={steps * 1e-3}",
        "sim.log_rate=100",
        "output.plot=false",
    ]
    s = make_simulation(load_config(config, sets))
    mu = np.linspace(0.3, 0.6, batch)
    name = {"rigid": "ground.mu_s", "compliant": "ground.mu", "scm": "ground.soil.K_phi"}[terrain]
    if terrain == "scm":
        mu = np.linspace(0.04e6, 0.06e6, batch)
    params, axes = make_batch(s.params, {name: mu})
    t0 = time.perf_counter()
    fn = jax.jit(lambda p: batched_rollout(s.sim, p, axes, s.qpos0)[1].xpos)
    fn(params).block_until_ready()
    compile_s = time.perf_counter() - t0
    dt = _time(fn, (params,), repeats)
    return {"steps_per_s": batch * s.sim.n_steps / dt, "wall_s": dt, "compile_s": compile_s}


def native_model(cfg_robot):
    xml = to_mjcf(cfg_robot)
    xml = xml.replace('<flag constraint="disable" contact="disable"/>', "")
    xml = xml.replace(
        'integrator="Euler">',
        'integrator="Euler" iterations="1" ls_iterations="4" solver="Newton" cone="pyramidal">',
    )
    xml = xml.replace(
        'contype="0" conaffinity="0"', 'contype="1" conaffinity="0" friction="0.5 0.005 0.0001"'
    )
    xml = xml.replace(
        "<worldbody>",
        '<worldbody>\n    <geom name="floor" type="plane" '
        'size="0 0 1" contype="0" conaffinity="1"/>',
    )
    return mujoco.MjModel.from_xml_string(xml)


def bench_native(sim_template, batch, steps, repeats):
    s = sim_template
    m = native_model(s.sim.robot.cfg)
    mx = mjx.put_model(m)
    g = s.params.gait

    def one(amp_yaw):
        # each world has its own gait amplitude, so vmap really batches the dynamics (a
        # parameter that never enters the step would let XLA simulate one world and broadcast)
        gw = g._replace(amp_yaw=amp_yaw)
        d = mjx.make_data(mx).replace(qpos=jnp.asarray(s.qpos0, jnp.float32))

        def body(d, _):
            d = d.replace(ctrl=joint_targets(gw, d.time))
            return mjx.step(mx, d), None

        d, _ = jax.lax.scan(body, d, None, length=steps)
        return d.qpos

    fn = jax.jit(jax.vmap(one))
    mu = jnp.linspace(0.2, 0.4, batch)
    t0 = time.perf_counter()
    fn(mu).block_until_ready()
    compile_s = time.perf_counter() - t0
    dt = _time(fn, (mu,), repeats)
    return {"steps_per_s": batch * steps / dt, "wall_s": dt, "compile_s": compile_s}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", default="1,64")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--terrains", default="rigid,compliant,native")
    ap.add_argument("--config", default="configs/sidewinding_rigid.yaml")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    dev = jax.devices()[0]
    card = getattr(dev, "device_kind", dev.platform)
    results = []
    template = make_simulation(
        load_config(a.config, ["gait.t_settle=0", "gait.t_ramp=0.2", "output.plot=false"])
    )
    for b in [int(x) for x in a.batches.split(",")]:
        for terrain in a.terrains.split(","):
            try:
                if terrain == "native":
                    r = bench_native(template, b, a.steps, a.repeats)
                else:
                    r = bench_cobrax(a.config, terrain, b, a.steps, a.repeats)
            except Exception as e:  # noqa: BLE001  (out of memory at large batch: record it)
                r = {"error": f"{type(e).__name__}: {str(e)[:200]}"}
            r.update(terrain=terrain, batch=b, steps=a.steps, dtype="float32")
            results.append(r)
            print(json.dumps(r), flush=True)
    meta = {
        "device": card,
        "platform": dev.platform,
        "n_devices": jax.device_count(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "matmul_precision": str(jax.config.jax_default_matmul_precision),
        "results": results,
    }
    out = a.out or os.path.join(
        os.path.dirname(__file__), "results", f"rollout_{card.replace(' ', '_')}.json"
    )
    os.makedirs(os.path.dirname(out), exist_ok=True)
    tmp = out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(meta, f, indent=2)
    os.replace(tmp, out)
    print(f"\n{card}: env-steps/s (float32, {a.steps} steps)")
    print(f"{'terrain':>10} {'batch':>7} {'steps/s':>12} {'compile s':>10}")
    for r in results:
        sps = f"{r['steps_per_s']:.3g}" if "steps_per_s" in r else r["error"][:40]
        print(f"{r['terrain']:>10} {r['batch']:>7} {sps:>12} {r.get('compile_s', 0):>10.1f}")


if __name__ == "__main__":
    main()

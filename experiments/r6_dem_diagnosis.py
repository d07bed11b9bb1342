"""Why the small CPU DEM bed does not reproduce R6 (docs/model.md §7): the wheel (r 0.20 m, 6 kg) on
a 24° granular slope, dropped with its spin locked (ω = 0), then driven at ω = π/4.

    python experiments/r6_dem_diagnosis.py --list
    python experiments/r6_dem_diagnosis.py small small_pinned small_spin_locked --out OUT
    python experiments/r6_dem_diagnosis.py all --out OUT          # every case, ~25 min on 2 cores

Each case starts from the small bed of tests/test_dem_physics.py (seed grains, terrain E softened
to 1e7, h = 2.5e-4 s, ``DEM_QUICK`` of tumbling_terrains.py) with overrides: domain, fill height
(bed depth), grain scale (with h ∝ r), E, the slope (gravity tilt), wheel x0 (the runs are
chaotic: a rounding-level change gives a different trajectory, so x0 is varied to sample the
spread), a pre-tilt (the bed alone under tilted gravity before the wheel is placed), the shape of
the rolling body (``sides``: a solid prism of N straight faces; with ``link_radius``: the hollow
hoop of N capsule links, COBRA's links closed into a loop), and three
ways of holding grains, applied after every step of the ordinary
:func:`cobrax.dem.simulate.step`:

* ``pin``: "all" or a height (clump centres below it): the clumps are put back to their settled
  poses at rest (a rigid bumpy floor of grains; with a height: a rough base under free grains);
* ``lock_spin``: the clumps keep translating but never rotate.

Frames of 0.05 s; neighbour overflow and skin violations reallocate and replay the frame as
:func:`cobrax.dem.simulate.run_frames` does. Per case ``OUT/<case>.json`` (summary) and
``OUT/<case>.npz`` (per-frame log). Sinkage is against the settled surface near x0 (95th
percentile of sphere tops, as run_tumble), so it drifts as the wheel moves away from x0.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from tumbling_terrains import DEM_QUICK  # noqa: E402

import cobrax  # noqa: E402,F401
from cobrax.dem import bed as bedmod  # noqa: E402
from cobrax.dem import simulate as sim  # noqa: E402
from cobrax.dem import tumble  # noqa: E402
from cobrax.dem.wheel import wheel_state  # noqa: E402

FRAME = 0.05  # s
OMEGA_R = math.pi / 4 * 0.2
_DEEP = {"length": 1.2, "settle_time": 3.0, "drop": 0.5, "drive": 2.0}
_FINE = {"scale": 0.01, "dt": 1.25e-4, "settle_dt": 1.25e-4, "skin": 0.004, "settle_skin": 0.006,
         "length": 0.8, "width": 0.22, "fill_height": 0.115, "drop": 0.5, "drive": 1.0}  # fmt: skip
_FINER = {"scale": 0.005, "dt": 6.25e-5, "settle_dt": 6.25e-5, "skin": 0.002, "settle_skin": 0.003,
          "length": 0.7, "width": 0.2, "fill_height": 0.07, "drop": 0.3, "drive": 0.5}  # fmt: skip
_LONG = {"length": 1.2, "drive": 2.0}
CASES = {
    # the test bed (0.8 x 0.24 m, 2.35 grains deep, 233 clumps): x0 varied, drop 0.3 s, drive 1 s
    "small": {"x0": 0.25},
    "small_x20": {"x0": 0.20},
    "small_x30": {"x0": 0.30},
    "small_pinned": {"pin": "all"},
    "small_spin_locked": {"lock_spin": True},
    "small_spin_locked_x20": {"lock_spin": True, "x0": 0.20},
    "small_pretilt_x20": {"x0": 0.20, "pre_tilt": 0.5},
    "small_pretilt_x25": {"x0": 0.25, "pre_tilt": 0.5},
    "small_pretilt_x30": {"x0": 0.30, "pre_tilt": 0.5},
    "small_rough_base_x20": {"x0": 0.20, "pin": 0.035},
    "small_rough_base_x25": {"x0": 0.25, "pin": 0.035},
    "small_rough_base_x30": {"x0": 0.30, "pin": 0.035},
    "small_dt5e-5": {"dt": 5e-5, "rebuild_every": 100},
    "small_crr0.2": {"crr": 0.2},
    "small_crr0.5": {"crr": 0.5},
    "small_E1e8": {"E": 1e8, "dt": 8e-5, "settle_dt": 8e-5, "rebuild_every": 25},
    # deeper beds, 1.2 m long; drop 0.5 s, drive 2 s
    "deep4.8_x30": {**_DEEP, "fill_height": 0.28, "x0": 0.30},
    "deep6.5_x30_1s": {**_DEEP, "fill_height": 0.42, "x0": 0.30, "drive": 1.0},
    "deep6.5_x25": {**_DEEP, "fill_height": 0.42, "x0": 0.25},
    "deep6.5_x35": {**_DEEP, "fill_height": 0.42, "x0": 0.35},
    "deep6.5_pretilt1_x30": {**_DEEP, "fill_height": 0.42, "x0": 0.30, "pre_tilt": 1.0},
    # half-size grains (wheel R / grain d = 10), h halved (h ∝ r), 4.4 grains deep
    "fine_x22": {**_FINE, "x0": 0.22},
    "fine_x28": {**_FINE, "x0": 0.28},
    # the closed ring of 12 straight links (circumradius 0.20 m) instead of the smooth wheel
    "ring12": {"sides": 12},
    "ring12_x20": {"sides": 12, "x0": 0.20},
    "ring12_x30": {"sides": 12, "x0": 0.30},
    "ring12_pinned": {"sides": 12, "pin": "all"},
    "ring12_deep6.5_x30_1s": {**_DEEP, "fill_height": 0.42, "x0": 0.30, "drive": 1.0, "sides": 12},
    "ring12_fine_x22": {**_FINE, "x0": 0.22, "sides": 12},
    # the hollow hoop of 12 capsule links (COBRA's 4 cm links closed into a loop, outer radius
    # 0.20 m at the joints): grains can pass under and into the ring
    "hoop12": {"sides": 12, "link_radius": 0.04},
    "hoop12_x20": {"sides": 12, "link_radius": 0.04, "x0": 0.20},
    "hoop12_x30": {"sides": 12, "link_radius": 0.04, "x0": 0.30},
    "hoop12_pinned": {"sides": 12, "link_radius": 0.04, "pin": "all"},
    "hoop12_spin_locked": {"sides": 12, "link_radius": 0.04, "lock_spin": True},
    "hoop12_fine_x22": {**_FINE, "x0": 0.22, "sides": 12, "link_radius": 0.04},
    # the same on a 1.2 m bed for a 2 s drive: does the hoop settle at or below ωR?
    "hoop12_fine_long_x22": {**_FINE, "x0": 0.22, "sides": 12, "link_radius": 0.04, **_LONG},
    # a denser bed: poured with grain friction 0 (or 0.1) while settling, run at the real 0.67
    "dense": {"settle_mu": 0.0},
    "dense_x20": {"settle_mu": 0.0, "x0": 0.20},
    "dense_mu0.1": {"settle_mu": 0.1},
    # slip against slope (docs/dem.md §3.7 step 9): the same bed and wheel under gravity tilted by
    # 0-20° instead of 24° (the bed is settled flat either way); where does slip change sign?
    "slope0": {"slope": 0.0},
    "slope8": {"slope": 8.0},
    "slope12": {"slope": 12.0},
    "slope16": {"slope": 16.0},
    "slope20": {"slope": 20.0},
    "slope16_x20": {"slope": 16.0, "x0": 0.20},
    "slope16_x30": {"slope": 16.0, "x0": 0.30},
    "fine_slope12_x22": {**_FINE, "x0": 0.22, "slope": 12.0},
    "fine_slope18_x22": {**_FINE, "x0": 0.22, "slope": 18.0},
    # quarter-size grains (R / d = 20, 1 cm clumps, h ∝ r), a shorter, narrower bed
    # (0.7 x 0.2 m, ~5 grains deep) and a 0.5 s drive: ~40 min on 2 cores
    "finer_x22": {**_FINER, "x0": 0.22},
}


def case_config(over: dict, cache: str) -> dict:
    cfg = copy.deepcopy(DEM_QUICK)
    cfg["domain"].update(length=over.get("length", 0.8), width=over.get("width", 0.24))
    b, s = cfg["bed"], cfg["simulation"]
    b.update(fill_height=over.get("fill_height", 0.13), settle_time=over.get("settle_time", 1.5))
    b["settle_dt"] = over.get("settle_dt", b["settle_dt"])
    b["settle_skin"] = over.get("settle_skin", b["settle_skin"])
    b["cache"] = cache
    b["settle_mu"] = over.get("settle_mu")
    s.update(dt=over.get("dt", 2.5e-4), rebuild_every=over.get("rebuild_every", 20))
    s["skin"] = over.get("skin", s["skin"])
    cfg["wheel"]["x0"] = over.get("x0", 0.25)
    cfg["wheel"]["sides"] = over.get("sides", 0)
    cfg["wheel"]["link_radius"] = over.get("link_radius")
    if "slope" in over:
        s["slope_deg"] = over["slope"]
    cfg["grains"] = {"scale": over.get("scale", 0.02)}
    if "E" in over:
        cfg["materials"]["terrain"]["E"] = over["E"]
    return tumble.validate_config(cfg)


_JIT: dict = {}


def _advance(model, n_chunks, lock_spin):
    """Compiled frame: n_chunks × (rebuild, rebuild_every steps), the held clumps reset after
    every step (``pinned`` (Nc,) bool: pose and zero velocity; ``lock_spin``: no rotation)."""
    key = (sim.model_key(model), n_chunks, lock_spin)
    if key in _JIT:
        return _JIT[key]

    def frame(p, s, pinned, pos0, q0):
        z = jnp.zeros_like(s.vel)
        pin = pinned[:, None]

        def one(s, _):
            s, aux = sim.step(model, p, s)
            s = s._replace(
                pos=jnp.where(pin, pos0, s.pos),
                quat=q0 if lock_spin else jnp.where(pin, q0, s.quat),
                vel=jnp.where(pin, z, s.vel),
                omega=z if lock_spin else jnp.where(pin, z, s.omega),
            )
            return s, aux

        def chunk(s, _):
            s = sim.rebuild(model, p, s)
            s, aux = jax.lax.scan(one, s, None, length=model.rebuild_every)
            xs, *_ = sim.sphere_kinematics(model, p, s)
            moved = jnp.max(jnp.linalg.norm(xs - s.ref_x, axis=-1))
            f = s.flags
            viol = f.skin_violation | (moved > 0.5 * model.skin)
            s = s._replace(flags=f._replace(skin_violation=viol))
            return s, jax.tree_util.tree_map(lambda a: jnp.mean(a, 0), aux)

        s = s._replace(flags=sim.no_flags())
        s, aux = jax.lax.scan(chunk, s, None, length=n_chunks)
        return s, jax.tree_util.tree_map(lambda a: jnp.mean(a, 0), aux)

    _JIT[key] = jax.jit(frame)
    return _JIT[key]


def run_frames(model, p, s, n_frames, held, on_frame, log=print):
    pinned, pos0, q0, lock_spin = held
    r_max = float(np.max(model.template.radius))
    steps = int(round(FRAME / float(p.dt)))
    i = retries = 0
    while i < n_frames:
        s1, aux = _advance(model, steps // model.rebuild_every, lock_spin)(p, s, pinned, pos0, q0)
        f = jax.device_get(s1.flags)
        if bool(f.nbr_overflow) or bool(f.cell_overflow) or bool(f.skin_violation):
            retries += 1
            if retries > 8:
                raise RuntimeError(f"reallocation failed ({f})")
            model, s = sim.reallocate(model, s, f, r_max)
            log(f"  reallocated K={model.K} W={model.W} skin={model.skin:.3g} "
                f"rebuild_every={model.rebuild_every}")  # fmt: skip
            continue
        if bool(f.vel_error):
            raise RuntimeError("velocity above v_err")
        retries, s = 0, s1
        on_frame(s, aux)
        i += 1
    return model, s


def run_case(name: str, over: dict, out: str, log=print) -> dict:
    keys = ("length", "width", "fill_height", "scale", "E", "settle_mu")
    bed_name = {k: over[k] for k in keys if k in over}
    tag = "_".join(f"{k}{v}" for k, v in bed_name.items()) or "small"
    cache = os.path.join(out, "beds", f"bed_{tag}.npz")
    cfg = case_config(over, cache)
    t0 = time.time()
    bed, cached = tumble.load_or_prepare_bed(cfg, progress=False)
    t_bed = time.time() - t0
    r = 0.8 * cfg["grains"]["scale"]
    for k in ("crr", "mu"):  # run-only material changes (the bed is settled with the defaults)
        if k in over:
            cfg["materials"]["terrain"][k] = over[k]
    t0 = time.time()
    model, params, state, z_s = tumble.setup(cfg, bed)
    pin = over.get("pin")
    pinned = np.zeros(bed.n_clumps, bool) if pin is None else (
        np.ones(bed.n_clumps, bool) if pin == "all" else bed.pos[:, 2] < pin)  # fmt: skip
    held = (jnp.asarray(pinned), state.pos, state.quat, bool(over.get("lock_spin", False)))
    drop_p = params._replace(wheel=params.wheel._replace(omega=jnp.zeros_like(params.wheel.omega)))
    x0, width = cfg["wheel"]["x0"], cfg["domain"]["width"]
    pre = float(over.get("pre_tilt", 0.0))
    pre_speed = None
    if pre > 0:  # the bed alone under tilted gravity (wheel parked 1 km up), then place the wheel
        park = state.wheel._replace(pos=state.wheel.pos.at[2].set(1e3))
        sp = []

        def speed(s, a):
            sp.append(float(np.mean(np.linalg.norm(np.asarray(s.vel), axis=1))))

        state = state._replace(wheel=park)
        model, state = run_frames(model, drop_p, state, round(pre / FRAME), held, speed, log)
        pre_speed = sp[-1]
        b2 = bedmod.Bed(np.asarray(state.pos, np.float64), np.asarray(state.quat, np.float64))
        z_s = b2.surface_height(r, (max(0.0, x0 - 0.4), x0 + 0.4))
        zc = tumble.wheel_clear_height(model.template, b2, x0, 0.5 * width, 0.2, 0.12)
        state = state._replace(wheel=wheel_state([x0, 0.5 * width, max(zc, z_s + 0.2)]))
    rows = []

    def on_frame(phase):
        def f(s, a):
            wp, wv, v = np.asarray(s.wheel.pos), np.asarray(s.wheel.vel), np.asarray(s.vel)
            near = np.abs(np.asarray(s.pos[:, 0]) - wp[0]) < 0.2
            fg = np.asarray(a.wheel_grain_force)
            speed = float(np.mean(np.linalg.norm(v, axis=1)))
            rows.append([phase, wp[0], wp[2], wv[0], wv[2], fg[0], fg[2], float(a.wheel_contacts),
                         z_s - (wp[2] - 0.2), speed, float(np.mean(v[near, 0]))])  # fmt: skip

        return f

    drop, drive = over.get("drop", 0.3), over.get("drive", 1.0)
    model, state = run_frames(model, drop_p, state, round(drop / FRAME), held, on_frame(0), log)
    model, state = run_frames(model, params, state, round(drive / FRAME), held, on_frame(1), log)
    t_run = time.time() - t0
    R = np.asarray(rows)
    dr, dv = R[R[:, 0] == 0], R[R[:, 0] == 1]
    xd = dr[-1, 1]
    nd = len(dv)
    res = {
        "case": name,
        "overrides": over,
        "clumps": bed.n_clumps,
        "pinned_clumps": int(pinned.sum()),
        "bed_depth_m": bed.surface_height(r),
        "bed_depth_grains": bed.surface_height(r) / (2 * cfg["grains"]["scale"]),
        "solid_fraction": bed.meta.get("solid_fraction"),
        "bed_settled": bed.meta.get("settled"),
        "bed_prep_wall_s": t_bed,
        "bed_from_cache": cached,
        "run_wall_s": t_run,
        "pre_tilt_bed_mean_speed_end": pre_speed,
        "drop_time": drop,
        "drop_slide_m": float(dr[-1, 1] - x0),
        "drop_mean_vx_second_half": float(np.mean(dr[len(dr) // 2 :, 3])),
        "drop_end_sinkage_m": float(dr[-1, 8]),
        "drive_time": drive,
        "drive_distance_m": float(dv[-1, 1] - xd),
        "omega_r_t_m": OMEGA_R * drive,
        "drive_speed_second_half": float(
            (dv[-1, 1] - dv[nd // 2 - 1, 1]) / (FRAME * (nd - nd // 2))
        ),
        "drive_mean_sinkage_m": float(np.mean(dv[:, 8])),
        "drive_mean_Fz": float(np.mean(dv[:, 6])),
        "drive_mean_Fx": float(np.mean(dv[:, 5])),
        "bed_mean_speed_drop": float(np.mean(dr[:, 9])),
        "bed_mean_speed_drive": float(np.mean(dv[:, 9])),
        "x_end": float(dv[-1, 1]),
        "wheel_clear_of_end_wall": bool(dv[-1, 1] < cfg["domain"]["length"] - 0.15),
    }
    res["slip"] = 1.0 - res["drive_distance_m"] / res["omega_r_t_m"]
    res["slope_deg"] = cfg["simulation"]["slope_deg"]
    # grain force on the wheel along the slope over its normal load (-tan(slope) when steady)
    res["drive_force_ratio"] = res["drive_mean_Fx"] / res["drive_mean_Fz"]
    os.makedirs(out, exist_ok=True)
    cols = "phase x z vx vz f_grain_x f_grain_z contacts sinkage bed_mean_speed near_grain_vx"
    np.savez(os.path.join(out, f"{name}.npz"), log=R, columns=np.asarray(cols.split()))
    with open(os.path.join(out, f"{name}.json"), "w") as fh:
        json.dump(res, fh, indent=1)
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cases", nargs="*", default=["small", "small_pinned", "small_spin_locked"])
    ap.add_argument("--out", default="out/r6_dem_diagnosis")
    ap.add_argument("--list", action="store_true")
    a = ap.parse_args()
    if a.list:
        for k, v in CASES.items():
            print(f"{k:24s} {v}")
        return
    names = list(CASES) if a.cases == ["all"] else a.cases
    for n in names:
        r = run_case(n, CASES[n], a.out)
        print(
            f"{n}: {r['clumps']} clumps, {r['bed_depth_grains']:.2f} grains deep; drop (ω=0) "
            f"{r['drop_slide_m']:.3f} m, {r['drop_mean_vx_second_half']:.3f} m/s; drive "
            f"{r['drive_distance_m']:.3f} m vs ωRt {r['omega_r_t_m']:.3f} m "
            f"(slip {r['slip']:+.2f}), {r['drive_speed_second_half']:.3f} m/s, "
            f"sinkage {r['drive_mean_sinkage_m']:+.4f} m, F_x/F_z {r['drive_force_ratio']:+.3f}; "
            f"wall {r['bed_prep_wall_s']:.0f} + {r['run_wall_s']:.0f} s",
            flush=True,
        )


if __name__ == "__main__":
    main()

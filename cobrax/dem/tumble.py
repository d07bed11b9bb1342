"""Run driver for the DEM tumbling case (docs/model.md §6): the analytic wheel rolling down a 24°
granular slope (gravity tilted over a flat settled bed, docs/dem.md §3.1).

``run_tumble(cfg, out_dir, duration=None, progress=True)`` validates the config, loads (or
prepares and caches) the settled bed, drops the wheel onto it (spin locked at 0 for
``drop_time``), then drives it with the prescribed spin for ``duration`` s (default 14 s),
logging at ``output.fps`` (10 FPS): wheel position, velocity, frame-mean contact force, number
of grain contacts and sinkage, to ``log.csv``/``log.npz``, particle snapshots
(``snapshots/snap_XXXX.npz``), plots and ``summary.json``. The loop runs frame by frame (one
compiled ``advance`` of nested ``lax.scan``s per frame), so memory stays flat; a checkpoint is
written atomically every ``output.checkpoint_every`` s and a rerun with the same config and
out_dir resumes from it; ``stop_after=k`` stops after k frames and leaves a checkpoint (for
wall-clock-limited jobs). Checkpoints store the model grid and capacities, so a resumed run is the
same compiled program as an uninterrupted one. The last checkpoint is kept when the run ends, so
rerunning a finished run returns its summary without simulating again.

The bed is finite: ``simulation.stop_before_end`` (m, null = never) ends the run once the axle is
that close to the down-slope end wall, where the grains the wheel pushed pile up (the wheel has no
contact with the walls); the summary's ``ended`` says ``"end_of_bed"`` (else ``"duration"``).

The drop phase (default 0.5 s, spin 0) also lets the flat bed re-consolidate under the tilted
gravity: a loose pour shifts ~1 cm down-slope during the first ~0.45 s after the tilt and is then
at rest at 24° (tests/test_dem_physics.py), so the drive should start after it.

Sinkage is measured against the settled bed's surface height z_s (95th percentile of sphere
tops over the run-in strip): sinkage = z_s − (z_wheel − R).
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from cobrax import io
from cobrax.dem import bed as bedmod
from cobrax.dem import simulate as sim
from cobrax.dem.clumps import get_template
from cobrax.dem.materials import MATERIAL_KEYS, MATERIAL_NAMES, make_materials
from cobrax.dem.wheel import wheel_params, wheel_state

DEFAULTS: dict = {
    "domain": {"length": 5.0, "width": 1.0, "height": 3.0},
    "grains": {"template": "triangular_flat", "scale": 0.02, "density": 2600.0},
    "materials": {
        "terrain": {"E": 1.0e8, "nu": 0.3, "cor": 0.1, "mu": 0.67, "crr": 0.05},
        "wheel": {"E": 1.0e9, "nu": 0.3, "cor": 0.4, "mu": 0.6, "crr": 0.02},
        "boundary": {"E": 1.0e9, "nu": 0.3, "cor": 0.4, "mu": 0.6, "crr": 0.02},
    },
    "pairs": {"wheel-terrain": {"cor": 0.2, "mu": 0.67}},
    "wheel": {
        "radius": 0.20,
        "width": 0.12,
        "mass": 6.0,
        "omega": float(np.pi / 4),
        "x0": 0.6,
        "drop_height": 0.005,
        "sides": 0,
        "link_radius": None,
    },
    "bed": {
        "fill_height": 0.55,
        "spacing_factor": 2.7,
        "settle_time": 2.0,
        "settle_dt": 5.0e-6,
        "settle_v_tol": 0.01,
        "settle_min_time": 0.3,
        "settle_rebuild_every": 40,
        "settle_skin": None,
        "settle_mu": None,
        "seed": 0,
        "cache": "beds/tumble_dem_bed.npz",
    },
    "simulation": {
        "slope_deg": 24.0,
        "g": 9.8,
        "dt": 5.0e-6,
        "duration": 14.0,
        "drop_time": 0.5,
        "rebuild_every": 40,
        "v_cap": 20.0,
        "v_err": 35.0,
        "K": "auto",
        "W": 12,
        "skin": None,
        "stop_before_end": None,
    },
    "output": {"fps": 10.0, "snapshot_every": 1.0, "checkpoint_every": 1.0},
}
_POSITIVE = {
    "domain": ("length", "width", "height"),
    "grains": ("scale", "density"),
    "wheel": ("radius", "width", "mass"),
    "bed": ("fill_height", "spacing_factor", "settle_time", "settle_dt", "settle_rebuild_every"),
    "simulation": ("g", "dt", "duration", "rebuild_every", "v_cap", "v_err", "W"),
    "output": ("fps", "snapshot_every", "checkpoint_every"),
}


def _merge(base: dict, over: dict, path: str) -> dict:
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        if k not in base:
            raise ValueError(f"{path}{k}: unknown key (allowed: {sorted(base)})")
        if isinstance(base[k], dict) and path.rstrip(".") not in ("materials", "pairs"):
            if not isinstance(v, dict):
                raise ValueError(f"{path}{k}: expected a mapping")
            out[k] = _merge(base[k], v, f"{path}{k}.")
        else:
            out[k] = copy.deepcopy(v)
    return out


def validate_config(cfg: dict) -> dict:
    """Merge ``cfg`` over :data:`DEFAULTS` and check it; raise ValueError naming the field."""
    if not isinstance(cfg, dict):
        raise ValueError("config: expected a mapping")
    cfg = dict(cfg)
    pairs = cfg.pop("pairs", None)
    mats = cfg.pop("materials", None)
    out = _merge({k: v for k, v in DEFAULTS.items() if k not in ("pairs", "materials")}, cfg, "")
    out["materials"] = copy.deepcopy(DEFAULTS["materials"])
    for name, m in (mats or {}).items():
        if name not in MATERIAL_NAMES:
            raise ValueError(
                f"materials.{name}: unknown material (allowed: {list(MATERIAL_NAMES)})"
            )
        for k, v in m.items():
            if k not in MATERIAL_KEYS:
                raise ValueError(f"materials.{name}.{k}: unknown key")
            out["materials"][name][k] = v
    out["pairs"] = copy.deepcopy(DEFAULTS["pairs"]) if pairs is None else copy.deepcopy(pairs)
    for sec, keys in _POSITIVE.items():
        for k in keys:
            v = out[sec][k]
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not v > 0:
                raise ValueError(f"{sec}.{k} must be a positive number (got {v!r})")
    if out["wheel"]["omega"] < 0:
        raise ValueError("wheel.omega must be >= 0")
    n = out["wheel"]["sides"]
    if not (isinstance(n, int) and not isinstance(n, bool) and (n == 0 or n >= 3)):
        raise ValueError(f"wheel.sides must be 0 (smooth cylinder) or an integer >= 3 (got {n!r})")
    lr = out["wheel"]["link_radius"]
    if lr is not None:
        if not (isinstance(lr, (int, float)) and not isinstance(lr, bool) and lr > 0):
            raise ValueError(f"wheel.link_radius must be null or > 0 (got {lr!r})")
        if n < 3:
            raise ValueError("wheel.link_radius: a hoop of links needs wheel.sides >= 3")
        if not lr < 0.5 * out["wheel"]["radius"]:
            raise ValueError(
                f"wheel.link_radius must be below half of wheel.radius (got {lr} against "
                f"{out['wheel']['radius']}): the links would fill the ring"
            )
    for sec, key, zero_ok in (  # optional numbers: null, or > 0 (>= 0 where zero_ok)
        ("simulation", "skin", False),
        ("bed", "settle_skin", False),
        ("bed", "settle_v_tol", False),
        ("simulation", "stop_before_end", False),
        ("bed", "settle_mu", True),
    ):
        sk = out[sec][key]
        if sk is not None and not (
            isinstance(sk, (int, float))
            and not isinstance(sk, bool)
            and (sk > 0 or zero_ok and sk == 0)
        ):
            raise ValueError(
                f"{sec}.{key} must be null or {'>=' if zero_ok else '>'} 0 (got {sk!r})"
            )
    k = out["simulation"]["K"]
    if k != "auto" and not (isinstance(k, int) and not isinstance(k, bool) and k > 0):
        raise ValueError(f"simulation.K must be 'auto' or a positive integer (got {k!r})")
    if out["bed"]["settle_min_time"] < 0:
        raise ValueError("bed.settle_min_time must be >= 0")
    if not 0 <= out["simulation"]["slope_deg"] < 90:
        raise ValueError("simulation.slope_deg must be in [0, 90)")
    if out["simulation"]["drop_time"] < 0:
        raise ValueError("simulation.drop_time must be >= 0")
    if out["simulation"]["v_err"] < out["simulation"]["v_cap"]:
        raise ValueError("simulation.v_err must be >= simulation.v_cap")
    d = out["domain"]
    if out["bed"]["fill_height"] > d["height"]:
        raise ValueError("bed.fill_height must be <= domain.height")
    if not 0 < out["wheel"]["x0"] < d["length"]:
        raise ValueError("wheel.x0 must lie inside the domain length")
    end = out["simulation"]["stop_before_end"]
    if end is not None and not out["wheel"]["x0"] < d["length"] - end:
        raise ValueError(
            f"simulation.stop_before_end: the wheel starts at x0 = {out['wheel']['x0']} m, "
            f"already within {end} m of the end wall at domain.length = {d['length']} m"
        )
    make_materials(out["materials"], out["pairs"])  # value checks with field names
    get_template(out["grains"]["template"], out["grains"]["scale"])
    return out


# Starting capacity while settling a lattice (grown on overflow as the bed compacts).
_K_SETTLE = 16


def _bed_request(cfg) -> dict:
    g, b, d, t = cfg["grains"], cfg["bed"], cfg["domain"], cfg["materials"]["terrain"]
    return {
        "template_name": g["template"],
        "scale": g["scale"],
        "density": g["density"],
        "domain_lw": [d["length"], d["width"]],
        "fill_height": b["fill_height"],
        "spacing_factor": b["spacing_factor"],
        "settle_time_req": b["settle_time"],
        "settle_dt": b["settle_dt"],
        "settle_v_tol": b["settle_v_tol"],
        "settle_min_time": b["settle_min_time"],
        "seed": b["seed"],
        "terrain": t,
        "boundary": cfg["materials"]["boundary"],
        "settle_mu": b["settle_mu"],  # a bed saved before the option existed reads as None
    }


def settling_materials(mat, settle_mu):
    """``mat`` with the grains' friction (grain–grain and grain–wall) replaced by ``settle_mu``
    for bed preparation: a pour with little friction packs denser (0: close to random close
    packing), and the run then uses the configured friction on that denser bed."""
    if settle_mu is None:
        return mat
    t, w = MATERIAL_NAMES.index("terrain"), MATERIAL_NAMES.index("boundary")
    mu = mat.mu.at[t, t].set(settle_mu).at[t, w].set(settle_mu).at[w, t].set(settle_mu)
    return mat._replace(mu=mu)


def load_or_prepare_bed(cfg: dict, progress: bool = True) -> tuple[bedmod.Bed, bool]:
    """The settled flat bed for ``cfg`` (validated), from ``bed.cache`` if its metadata match."""
    tmpl = get_template(cfg["grains"]["template"], cfg["grains"]["scale"])
    mat = make_materials(cfg["materials"], cfg["pairs"])
    d, b = cfg["domain"], cfg["bed"]

    def make():
        return bedmod.prepare_bed(
            tmpl,
            settling_materials(mat, b["settle_mu"]),
            (d["length"], d["width"], d["height"]),
            b["fill_height"],
            cfg["grains"]["density"],
            b["settle_dt"],
            b["settle_time"],
            spacing=b["spacing_factor"] * cfg["grains"]["scale"],
            seed=b["seed"],
            progress=progress,
            v_tol=b["settle_v_tol"],
            min_time=b["settle_min_time"],
            rebuild_every=int(b["settle_rebuild_every"]),
            skin=b["settle_skin"],
            K=_K_SETTLE if cfg["simulation"]["K"] == "auto" else int(cfg["simulation"]["K"]),
            W=int(cfg["simulation"]["W"]),
        )

    bed, cached = bedmod.get_bed(b["cache"], _bed_request(cfg), make)
    if bed.meta.get("settled") is False:
        warnings.warn(
            f"bed.settle_time: the bed did not settle within {bed.meta.get('settle_time')} s "
            f"(fastest clump {bed.meta.get('final_max_speed', float('nan')):.3g} m/s, "
            f"bed.settle_v_tol {b['settle_v_tol']} m/s); the run starts from a moving bed. "
            f"Raise bed.settle_time (and change bed.cache) to settle it further",
            stacklevel=2,
        )
    return bed, cached


def setup(cfg: dict, bed: bedmod.Bed, dtype=jnp.float32):
    """Model, params (drive spin) and initial state for the wheel on the tilted bed."""
    tmpl = get_template(cfg["grains"]["template"], cfg["grains"]["scale"])
    sc, w, d = cfg["simulation"], cfg["wheel"], cfg["domain"]
    r_max = float(np.max(tmpl.radius))
    dt, N = sc["dt"], int(sc["rebuild_every"])
    skin = sc["skin"] if sc["skin"] is not None else max(0.1 * r_max, 2 * 3.0 * N * dt)
    x0 = w["x0"]
    strip = (max(0.0, x0 - 2 * w["radius"]), x0 + 2 * w["radius"])
    z_s = bed.surface_height(r_max, strip)
    grid_h = min(d["height"], z_s + 2.5 * w["radius"])
    model = bedmod.bed_model(
        tmpl,
        bed.n_clumps,
        (d["length"], d["width"]),
        grid_h,
        K=_K_SETTLE if sc["K"] == "auto" else max(int(sc["K"]), int(bed.meta.get("K", 0))),
        W=max(int(sc["W"]), int(bed.meta.get("W", 0))),
        skin=skin,
        rebuild_every=N,
        wheel=True,
    ).replace(wheel_sides=int(w["sides"]), wheel_link_radius=float(w["link_radius"] or 0.0))
    mat = make_materials(cfg["materials"], cfg["pairs"], dtype)
    params = sim.make_params(
        tmpl,
        mat,
        cfg["grains"]["density"],
        dt,
        sim.tilted_gravity(sc["g"], sc["slope_deg"], dtype),
        sim.box_planes(d["length"], d["width"], dtype=dtype),
        wheel_params(w["radius"], w["width"], w["mass"], w["omega"], dtype),
        sc["v_cap"],
        sc["v_err"],
        dtype,
    )
    z_c = wheel_clear_height(tmpl, bed, x0, 0.5 * d["width"], w["radius"], w["width"])
    wpos = [x0, 0.5 * d["width"], max(z_c, z_s + w["radius"]) + w["drop_height"]]
    state = sim.init_state(model, bed.pos, bed.quat, wheel=wheel_state(wpos, dtype), dtype=dtype)
    if sc["K"] == "auto":
        model, state = sim.fit_capacity(model, params, state)
    return model, params, state, z_s


def wheel_clear_height(tmpl, bed: bedmod.Bed, x0, y0, radius, width) -> float:
    """Lowest axle height at which the wheel's rim touches no grain sphere: max over spheres in
    the wheel's width band of z + √((R + r)² − Δx²). Placing the wheel at the surface height
    z_s + R instead (z_s = 95th percentile of sphere tops) makes the rim start *inside* the top
    grains (overlaps up to a grain size → kN forces on 0.09 kg clumps → grains launched at the
    velocity cap, the neighbour skin grown ~8×, the bed disturbed under the wheel)."""
    from cobrax.dem.clumps import quat_to_mat

    rot = np.asarray(quat_to_mat(np.asarray(bed.quat, np.float64)))
    xs = (bed.pos[:, None, :] + np.einsum("cij,sj->csi", rot, tmpl.local)).reshape(-1, 3)
    r = np.broadcast_to(tmpl.radius, (bed.n_clumps, tmpl.n_spheres)).reshape(-1)
    dx, dy = xs[:, 0] - x0, xs[:, 1] - y0
    band = (np.abs(dy) < 0.5 * width + r) & (np.abs(dx) < radius + r)
    if not np.any(band):
        return 0.0
    return float(np.max(xs[band, 2] + np.sqrt((radius + r[band]) ** 2 - dx[band] ** 2)))


LOG_COLUMNS = (
    "t",
    "x",
    "y",
    "z",
    "vx",
    "vz",
    "fx",
    "fy",
    "fz",
    "f_grain_x",
    "f_grain_z",
    "contacts",
    "sinkage",
    "distance",
    "slip",
)


def run_tumble(
    cfg: dict,
    out_dir,
    duration=None,
    progress=True,
    resume=True,
    *,
    stop_after=None,
    max_wall_s=None,
) -> dict:
    """Run the DEM tumbling case; returns the summary dict (also written to summary.json).

    cfg: the YAML mapping (see configs/tumble_dem.yaml; unknown keys or non-positive values raise
    ValueError naming the field). duration overrides ``simulation.duration``. ``resume``: continue
    from ``out_dir/checkpoint.npz`` if it was written by the same config (same bed, model
    grid and capacities, so the resumed run is identical to an uninterrupted one).
    ``stop_after``: stop after this many frames *in this call* and leave a checkpoint (for
    wall-clock-limited jobs; call again to continue). The summary then has ``complete`` False.
    ``max_wall_s``: the same, after the first frame that ends this many seconds after the call
    started (bed preparation included).
    """
    if max_wall_s is not None and not max_wall_s > 0:
        raise ValueError(f"max_wall_s must be > 0 (got {max_wall_s})")
    cfg = validate_config(cfg)
    if duration is not None:
        if not duration > 0:
            raise ValueError(f"duration must be > 0 (got {duration})")
        cfg["simulation"]["duration"] = float(duration)
    os.makedirs(out_dir, exist_ok=True)
    t_wall = time.time()
    sc, out, w = cfg["simulation"], cfg["output"], cfg["wheel"]
    bed, cached = load_or_prepare_bed(cfg, progress)
    model, params, state, z_s = setup(cfg, bed)
    N, dt = model.rebuild_every, sc["dt"]
    n_chunks = max(1, int(round(1.0 / (out["fps"] * dt * N))))
    frame_dt = n_chunks * N * dt
    n_drop = int(round(sc["drop_time"] / frame_dt))
    n_drive = max(1, int(round(sc["duration"] / frame_dt)))
    snap_every = max(1, int(round(out["snapshot_every"] / frame_dt)))
    ckpt_every = max(1, int(round(out["checkpoint_every"] / frame_dt)))
    key = dict(cfg, _state_layout=sim.STATE_LAYOUT)  # a checkpoint of another layout is not resumed
    if cfg["bed"]["settle_mu"] is None:  # unset, it leaves the hash of older checkpoints as it was
        key["bed"] = {k: v for k, v in cfg["bed"].items() if k != "settle_mu"}
    cfg_hash = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    ckpt_path = os.path.join(out_dir, "checkpoint.npz")
    treedef = jax.tree_util.tree_structure(state)
    rows: list = []
    start_frame = 0
    ended = None  # "duration" | "end_of_bed" once the run has ended (kept in the checkpoint)
    wall_before = 0.0  # wall time of the earlier calls of a resumed run
    if resume and os.path.exists(ckpt_path):
        with np.load(ckpt_path, allow_pickle=False) as z:
            if str(z["cfg_hash"]) == cfg_hash:
                grid = sim.Grid(
                    tuple(float(v) for v in z["grid_origin"]),
                    float(z["grid_cell"]),
                    tuple(int(v) for v in z["grid_dims"]),
                )
                model = model.replace(
                    K=int(z["K"]),
                    W=int(z["W"]),
                    skin=float(z["skin"]),
                    grid=grid,
                    rebuild_every=int(z["rebuild_every"]),
                )
                leaves = [jnp.asarray(z[f"s{i}"]) for i in range(treedef.num_leaves)]
                state = jax.tree_util.tree_unflatten(treedef, leaves)
                rows = [list(r) for r in np.asarray(z["log"])]
                start_frame = int(z["frame"])
                wall_before = float(z["wall_s"]) if "wall_s" in z.files else 0.0
                ended = (str(z["ended"]) or None) if "ended" in z.files else None
    total = n_drop + n_drive
    end = sc["stop_before_end"]
    x_end = None if end is None else cfg["domain"]["length"] - end  # axle x that ends the run
    x0d = None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=start_frame, desc="tumble DEM", unit="frame")
    snap_dir = os.path.join(out_dir, "snapshots")
    os.makedirs(snap_dir, exist_ok=True)
    drop_params = params._replace(
        wheel=params.wheel._replace(omega=jnp.zeros_like(params.wheel.omega))
    )
    error = None
    if len(rows) > n_drop:
        x0d = rows[n_drop][1] - rows[n_drop][13]
    frame = start_frame
    if ended is not None:
        total = frame
    stop_at = total if stop_after is None else min(total, start_frame + int(stop_after))
    while frame < stop_at and error is None:
        driving = frame >= n_drop
        p = params if driving else drop_params
        if driving and x0d is None:
            x0d = float(state.wheel.pos[0])
        holder = {}

        def on_frame(i, st, aux, holder=holder):
            holder["st"], holder["aux"] = st, aux

        model, state, error = sim.run_frames(
            model, p, state, 1, (n_chunks * N) // model.rebuild_every, on_frame
        )
        if error:
            break
        st, aux = holder["st"], holder["aux"]
        wh = jax.device_get(st.wheel)
        f = np.asarray(aux.wheel_force)
        fg = np.asarray(aux.wheel_grain_force)
        t = (frame + 1 - n_drop) * frame_dt
        dist = float(wh.pos[0]) - x0d if driving else 0.0
        slip = (
            1.0 - dist / (w["omega"] * w["radius"] * t)
            if (driving and t > 0 and w["omega"] > 0)
            else 0.0
        )
        rows.append(
            [
                t,
                *map(float, wh.pos),
                float(wh.vel[0]),
                float(wh.vel[2]),
                *map(float, f),
                float(fg[0]),
                float(fg[2]),
                float(aux.wheel_contacts),
                z_s - (float(wh.pos[2]) - w["radius"]),
                dist,
                slip,
            ]
        )
        frame += 1
        if x_end is not None and driving and float(wh.pos[0]) > x_end:
            ended, total = "end_of_bed", frame  # the rest of the bed is the end-wall pile
        elif frame == total:
            ended = "duration"
        if max_wall_s is not None and time.time() - t_wall > max_wall_s:
            stop_at = frame  # out of wall time: checkpoint below, the next call resumes
        stop_at = min(stop_at, total)
        if frame % snap_every == 0 or frame == total:
            io.write_npz(
                os.path.join(snap_dir, f"snap_{frame:05d}.npz"),
                t=np.asarray(t),
                pos=np.asarray(st.pos),
                quat=np.asarray(st.quat),
                vel=np.asarray(st.vel),
                wheel_pos=np.asarray(wh.pos),
            )
        if frame % ckpt_every == 0 or frame == stop_at:
            leaves = jax.tree_util.tree_leaves(state)
            io.write_npz(
                ckpt_path,
                cfg_hash=np.asarray(cfg_hash),
                K=np.asarray(model.K),
                W=np.asarray(model.W),
                skin=np.asarray(model.skin),
                rebuild_every=np.asarray(model.rebuild_every),
                grid_origin=np.asarray(model.grid.origin),
                grid_cell=np.asarray(model.grid.cell_size),
                grid_dims=np.asarray(model.grid.dims),
                frame=np.asarray(frame),
                wall_s=np.asarray(wall_before + time.time() - t_wall),
                ended=np.asarray(ended or ""),
                log=np.asarray(rows, np.float64),
                **{f"s{i}": np.asarray(a) for i, a in enumerate(leaves)},
            )
        if bar:
            bar.update(1)
    if bar:
        bar.close()
    log = np.asarray(rows, np.float64).reshape(-1, len(LOG_COLUMNS))
    io.write_npz(os.path.join(out_dir, "log.npz"), columns=np.asarray(LOG_COLUMNS), log=log)
    io.write_csv(os.path.join(out_dir, "log.csv"), list(LOG_COLUMNS), log)
    drive = log[log[:, 0] > 0] if len(log) else log
    t_end = float(drive[-1, 0]) if len(drive) else 0.0
    dist = float(drive[-1, 13]) if len(drive) else 0.0
    rigid = w["omega"] * w["radius"] * t_end
    summary = {
        "n_clumps": bed.n_clumps,
        "n_spheres": model.n_spheres,
        "bed_from_cache": bool(cached),
        "bed_settled": bed.meta.get("settled"),
        "bed_settle_time": bed.meta.get("settle_time"),
        "bed_final_max_speed": bed.meta.get("final_max_speed"),
        "bed_surface_height": z_s,
        "duration": t_end,
        "distance": dist,
        "rigid_distance_omega_r_t": rigid,
        "mean_slip": 1.0 - dist / rigid if rigid > 0 else None,
        "mean_velocity": dist / t_end if t_end > 0 else None,
        "max_sinkage": float(np.max(drive[:, 12])) if len(drive) else None,
        "final_sinkage": float(drive[-1, 12]) if len(drive) else None,
        "mean_normal_force": float(np.mean(drive[:, 8])) if len(drive) else None,
        "dt": dt,
        "frame_dt": frame_dt,
        "K": model.K,
        "W": model.W,
        "skin": model.skin,
        "rebuild_every": model.rebuild_every,
        "error": error,
        "complete": frame >= total and error is None,
        "ended": ended if error is None else None,
        "frames": frame,
        "frames_this_call": frame - start_frame,
        "wall_time_s": time.time() - t_wall,
        "wall_time_total_s": wall_before + time.time() - t_wall,
        "resumed_from_frame": start_frame,
        "jax_backend": jax.default_backend(),
        "config": cfg,
    }
    _plots(out_dir, log, w)
    io.write_json(os.path.join(out_dir, "summary.json"), summary)  # last: marks the run written
    return summary


def _plots(out_dir, log, w):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not len(log):
        return
    t = log[:, 0]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(t, log[:, 13], label="DEM")
    ax.plot(t, np.maximum(t, 0) * w["omega"] * w["radius"], "--", label="rigid ωRt")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("down-slope distance (m)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "distance.png"), dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(2, 1, figsize=(6, 6), sharex=True)
    ax[0].plot(t, log[:, 6], label="F_x")
    ax[0].plot(t, log[:, 8], label="F_z")
    ax[0].set_ylabel("contact force on wheel (N)")
    ax[0].legend()
    ax[1].plot(t, log[:, 12])
    ax[1].set_ylabel("sinkage (m)")
    ax[1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "forces.png"), dpi=120)
    plt.close(fig)

"""The tumbler on the DEM bed (cobrax/tumbling.py, docs/model.md §6): the incline frame and the
flat-ground, tilted-gravity frame agree on rigid ground; COBRA's ring on the tiny CPU bed of
configs/tumble_ring_dem_cpu.yaml (38 clumps, settled once: tests/data/ring_dem_cpu_bed.npz, the
bed cache of that config) conserves momentum with the grains in free fall, rests on the flat bed
carrying m g and rolls down the 24° bed carrying m g cos θ; a run stopped by --max-wall and
resumed equals an uninterrupted run; config errors name their field. One compiled frame of the
DEM ring serves every DEM test (only traced parameters differ)."""

import copy
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from cobrax import io
from cobrax.cli import main
from cobrax.config import ConfigError, from_dict, safe_load
from cobrax.tumbling import TumbleConfig, frame_jit, make_tumbler, run_tumble, summarize_tumble

CPU = "configs/tumble_ring_dem_cpu.yaml"
BED = "tests/data/ring_dem_cpu_bed.npz"
RING = {"kind": "ring", "n_links": 12, "link_radius": 0.04, "length": 1.7}
M, G, TH = 6.0, 9.81, np.deg2rad(24.0)
DURATION = 0.1  # s of drive after the config's 0.2 s drop: 30 frames of 10 ms


def _merge(base, over):
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out.get(k) or {}, v) if isinstance(v, dict) else v
    return out


# ----------------------------------------------------------------------------- frames (rigid)


@pytest.mark.parametrize("body", ["ring", "wheel"])
def test_incline_and_tilted_gravity_frames_agree_on_rigid_ground(body):
    """The rigid law on a 24° incline under gravity −z and on flat ground under gravity tilted
    by 24° are one rotation apart: in slope axes (down-slope, normal, lateral) the positions,
    the ring's angle and the ground forces agree, float64, to rounding (1e-9 m, 1e-6 N; forces
    are ~60 N), and so do the summaries. The law is the linearly implicit one: the explicit law
    of configs/tumble_rigid.yaml has a stick branch (slope μ_s/v_crit) that is unstable per step
    at dt = 1e-3 and amplifies rounding (the two frames then part by 8e-6 m in 0.6 s)."""
    with open("configs/tumble_rigid.yaml") as f:
        base = safe_load(f)
    base["sim"] = {"duration": 0.6, "dt": 1e-3, "log_rate": 100}
    base["terrain"]["rigid"]["implicit"] = True
    if body == "ring":
        base.update(body=RING, motion={"lock_lateral": False})
    out = {}
    with jax.enable_x64(True):
        for kind in ("incline", "tilted_gravity"):
            cfg = from_dict(TumbleConfig, dict(base, frame=kind), "")
            tum, params, st, frame = make_tumbler(cfg, jnp.float64)
            assert frame["kind"] == kind
            _, rec = jax.jit(tum.rollout)(params, st)
            rec = jax.tree.map(np.asarray, rec)
            d, n = frame["down"], frame["normal"]
            p = rec["p"] - rec["p"][0]
            out[kind] = dict(
                down=p @ d, normal=p @ n, lateral=p[:, 1], theta=rec["theta"] - rec["theta"][0],
                f_n=rec["force"] @ n, f_t=rec["force"] @ d, tau_y=rec["torque"][:, 1],
                summary=summarize_tumble(cfg, tum, rec, frame),
            )  # fmt: skip
    a, b = out["incline"], out["tilted_gravity"]
    assert np.ptp(a["down"]) > 0.05 and np.max(a["f_n"]) > 40  # it rolls, loaded
    for k in ("down", "normal", "lateral", "theta"):
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-9, err_msg=k)
    for k in ("f_n", "f_t", "tau_y"):
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-6, err_msg=k)
    for k, v in a["summary"].items():
        if isinstance(v, float):
            assert b["summary"][k] == pytest.approx(v, rel=1e-9, abs=1e-9), k


# ----------------------------------------------------------------------------- the DEM ring


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    d = tmp_path_factory.mktemp("ringdem")
    shutil.copy(BED, d / "bed.npz")
    with open(CPU) as f:
        raw = safe_load(f)
    raw["terrain"]["dem"]["bed"]["cache"] = str(d / "bed.npz")
    return raw


@pytest.fixture(scope="module")
def dem(raw):
    cfg = from_dict(TumbleConfig, raw, "")
    tum, params, st, frame = make_tumbler(cfg)
    return tum, params, st, frame


def _frames(tum, params, st, n):
    recs = []
    for _ in range(n):
        st, r = frame_jit(tum, params, st)
        recs.append(jax.device_get(r))
    return st, {k: np.stack([r[k] for r in recs]) for k in recs[0]}


@pytest.fixture(scope="module")
def run(raw, tmp_path_factory):
    """The uninterrupted run: 0.2 s drop (spin 0), 0.1 s drive at ω = π/4."""
    out = str(tmp_path_factory.mktemp("ring_run"))
    s = run_tumble(raw, out, duration=DURATION, progress=False, resume=False)
    return s, out


def test_ring_and_grains_in_free_fall_conserve_momentum(dem):
    """The bed lifted 0.5 m and its floor and walls moved 100 m away: grains and ring fall
    freely under the tilted gravity, the ring 1 m/s faster towards the bed. They collide, and
    the total momentum changes by the weight only, P(T) = P(0) + (M + m_bed) g T: the ring's
    impulse over a step is minus the sum of the sub-step impulses it gives the grains. float32:
    the measured error is 7e-7 kg m/s, ~1e-7 of the ring's momentum M v0 = 6 kg m/s; 1e-5 of it
    is asserted."""
    tum, params, st, _ = dem
    d = params.dem
    params = params._replace(
        pos0=params.pos0 + jnp.asarray([0.0, 0.0, 0.5]),
        dem=d._replace(plane_point=d.plane_point - 100.0 * d.plane_normal),
    )
    v0 = np.array([0.0, 0.0, -1.0])
    s0 = st._replace(
        p=st.p + jnp.asarray([0.0, 0.0, 0.51]),
        v=jnp.asarray(v0, st.p.dtype),
        omega=jnp.zeros_like(st.omega),
        ground=tum.ground.init(params),
    )
    s, rec = _frames(tum, params, s0, 4)
    T = 4 * tum.log_every * tum.dt
    mc, vg = float(d.clump_mass), np.asarray(s.ground.dem.vel, np.float64)
    p = M * np.asarray(s.v, np.float64) + mc * vg.sum(0)
    g = np.asarray(d.gravity, np.float64)
    p_expect = M * v0 + (M + mc * len(vg)) * g * T
    # the config locks the ring's lateral motion: that constraint takes the lateral impulse
    # the grains give the ring, so along y the grains gain minus the ring's contact impulse
    p_expect[1] = -np.sum(rec["force"][:, 1]) * tum.log_every * tum.dt
    assert np.sum(rec["in_contact"][1:]) >= 2  # it hit the grains...
    assert M * (float(s.v[2]) - (v0[2] + g[2] * T)) > 0.2 * M  # ...and gave them momentum
    assert abs(p_expect[1]) > 0.1  # and a lateral push (the grains are not symmetric)
    np.testing.assert_allclose(p, p_expect, rtol=0, atol=1e-5 * M)
    assert not any(tum.ground.diagnostics(s.ground).values())


def test_ring_rests_on_the_flat_bed_carrying_its_weight(dem):
    """Gravity −z on the grains and the ring (slope 0): the ring dropped 2 mm onto the settled
    bed comes to rest, and the bed's mean normal force over the last 0.1 s is m g. Over a window
    T the mean force is exactly m g + m Δv_z / T. The ring bounces on the bed (period ~60 ms,
    0.2 m/s at impact, decaying); over the last T = 0.1 s its |v_z| is below 1e-2 m/s at both
    ends (measured 4.9e-3 and 3.5e-3), which bounds the mean force to within m · 2e-2 / T =
    1.2 N = 2 % of m g; measured 0.991 m g."""
    tum, params, st, _ = dem
    params = params._replace(dem=params.dem._replace(gravity=jnp.asarray([0.0, 0.0, -G])))
    s0 = st._replace(omega=jnp.zeros_like(st.omega), ground=tum.ground.init(params))
    s, rec = _frames(tum, params, s0, 25)
    fz = rec["force"][15:, 2].mean()
    v_a, v_b = float(rec["v"][15, 2]), float(s.v[2])
    assert fz == pytest.approx(M * G + M * (v_b - v_a) / 0.1, abs=0.05)  # Newton, to rounding
    assert abs(v_a) < 1e-2 and abs(v_b) < 1e-2  # at rest: the bounce has decayed
    assert fz == pytest.approx(M * G, rel=0.02)
    assert np.all(rec["in_contact"][15:].sum(1) >= 1)
    assert float(rec["p"][-1, 2]) < float(st.p[2])  # it sank into the bed a little
    assert not any(tum.ground.diagnostics(s.ground).values())


@pytest.mark.run_bound  # the `run` fixture's DEM frames: 4 s optimised, 8 s at level 0
def test_ring_on_the_tilted_bed_carries_m_g_cos_theta(run):
    """The run on the 24° bed (drop, then the prescribed spin): the summary has the fields of
    the rigid tumbler, the mean normal force over the drive is m g cos θ + m Δv_n / T exactly
    (to float32 rounding, 0.05 N) and within 4 % of m g cos θ = 53.8 N (measured 52.8 N). The
    38-clump bed is a plumbing test: the ring pushes its few coarse grains down-slope and
    moves faster than ω r (the physics is the seed bed's, configs/tumble_ring_dem.yaml)."""
    s, out = run
    rec = io.load_npz(os.path.join(out, "tumble.npz"))
    drive = rec["t"] >= -1e-9
    assert s["complete"] and s["ended"] == "duration" and not s["diverged"]
    assert s["frames"] == 30 and np.sum(drive) == 10 and s["duration"] == pytest.approx(DURATION)
    for k in ("descent_distance", "no_slip_distance", "mean_normal_force", "peak_normal_force",
              "mean_tangential_force", "com_height_range", "support_lost_fraction",
              "max_penetration", "lateral_drift", "mean_speed"):  # fmt: skip
        assert isinstance(s[k], float), k
    fn = rec["force"][drive, 2]
    T = DURATION
    v_end = rec["v"][-1, 2] + (rec["force"][-1, 2] / M - G * np.cos(TH)) * 0.01
    exact = M * G * np.cos(TH) + M * (v_end - rec["v"][drive][0, 2]) / T
    assert np.mean(fn) == pytest.approx(exact, abs=0.05)
    assert np.mean(fn) == pytest.approx(M * G * np.cos(TH), rel=0.04)
    assert s["descent_distance"] > 0 and s["support_lost_fraction"] == 0.0
    for f in ("tumble.csv", "tumble.npz", "summary.json", "checkpoint.npz"):
        assert os.path.exists(os.path.join(out, f)), f


@pytest.mark.run_bound
def test_max_wall_stop_and_resume_equal_an_uninterrupted_run(raw, run, tmp_path, capsys):
    """cobrax tumble with --max-wall stops after its first frame with a checkpoint; the same
    command without it resumes and ends equal to the uninterrupted run (1e-6)."""
    cfg_path = tmp_path / "ring.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    out = tmp_path / "out"
    argv = ["tumble", str(cfg_path), "--out", str(out), "--duration", str(DURATION), "--quiet"]
    assert main([*argv, "--max-wall", "1e-6"]) == 0
    first = io.load_npz(str(out / "checkpoint.npz"))
    assert int(first["frame"]) == 1
    capsys.readouterr()
    assert main(argv) == 0
    s = safe_load((out / "summary.json").read_text())
    assert s["complete"] and s["resumed_from_frame"] == 1 and s["frames_this_call"] == 29
    a = io.load_npz(str(out / "tumble.npz"))
    b = io.load_npz(os.path.join(run[1], "tumble.npz"))
    for k in b:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-6, atol=1e-6, err_msg=k)
    ref = run[0]
    for k in ("descent_distance", "mean_normal_force", "peak_normal_force", "com_height_range"):
        assert s[k] == pytest.approx(ref[k], rel=1e-6, abs=1e-9), k


@pytest.mark.parametrize(
    "override, field",
    [
        ({"terrain": {"dem": {"dt": 3e-4}}}, "terrain.dem.dt"),
        ({"terrain": {"dem": {"grains": {"scale": -1.0}}}}, "terrain.dem.grains.scale"),
        (
            {"terrain": {"dem": {"materials": {"terrain": {"E": -1.0}}}}},
            "terrain.dem.materials.terrain.E",
        ),  # fmt: skip
        ({"terrain": {"dem": {"center": [0.5, 0.2]}}}, "terrain.dem.center"),
        ({"body": {"kind": "sphere"}}, "body.kind"),
        ({"body": {"n_links": 2}}, "body.n_links"),
        ({"motion": {"x0": 0.1}}, "motion.x0"),
        ({"motion": {"drop_time": -1.0}}, "motion.drop_time"),
        ({"frame": "incline"}, "frame"),
        ({"sim": {"checkpoint_every": 0.0}}, "sim.checkpoint_every"),
    ],
)
def test_config_errors_name_the_field(raw, tmp_path, override, field):
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match=f"^{field.replace('.', '[.]')}"):
        run_tumble(_merge(raw, override), str(out), progress=False)
    assert not out.exists()  # raised before any output


def test_max_wall_is_for_the_dem_bed_only(tmp_path):
    with open("configs/tumble_rigid.yaml") as f:
        rigid = safe_load(f)
    with pytest.raises(ConfigError, match="^--max-wall"):
        run_tumble(rigid, str(tmp_path / "out"), max_wall_s=10.0)

"""Small-bed physics checks on CPU (DEM.md §3.7 steps 1–4, 9–10; SPEC §7 R6).

Grains are the seed's 4 cm clumps (scale 0.02) but softened to E = 1e7 Pa (DEM.md §3.3 calls
1e7 the safe floor) so that a step of 2e-4 s (≈ 0.14 t_Rayleigh of a 16 mm sphere at E = 1e7,
instead of the seed's 5e-6 s at E = 1e8) keeps the whole file within the CPU budget. Beds are a
few hundred clumps.
"""

import math

import numpy as np
import pytest

import cobrax  # noqa: F401
from cobrax.dem import bed as bedmod
from cobrax.dem import clumps, materials, tumble
from cobrax.dem import simulate as sim
from cobrax.dem.wheel import wheel_params, wheel_state

DT = 2e-4


def _mats(mu=0.5, E=1e7):
    return materials.make_materials(
        {k: dict(E=E, nu=0.3, cor=0.1, mu=mu, crr=0.05) for k in materials.MATERIAL_NAMES}
    )


def test_clump_on_incline_sticks_below_atan_mu_and_slides_above():
    """One flat triangular clump on the floor, gravity tilted by atan(μ) ∓ 4°. Below: it moves
    < 1 mm in 0.3 s (only the elastic tangential spring). Above: it slides, ≥ 80 % of the rigid
    Coulomb distance ½g(sin θ − μ cos θ)t² (the spring and damping delay the slip onset).

    μ = 0.15 (atan μ = 8.5°) because a flat triangular_flat clump *tips over* before it slides
    for tan θ > inradius/height = 0.0041/0.016, i.e. θ ≳ 14° (seen with μ = 0.5: it rocks and
    tumbles at 20.6°) — rigid-body physics, not a friction failure."""
    tmpl = clumps.get_template("triangular_flat", 0.02)
    r = float(tmpl.radius[0])
    grid = sim.Grid.covering([-1, -1, 0], [1, 1, 0.1], 0.04)
    model = sim.DEMModel(1, tmpl, grid, K=4, W=4, skin=0.003, rebuild_every=50, n_planes=1)
    mu = 0.15
    run = sim.advance_jit(model, 30)
    out = {}
    for sign in (-1, 1):
        th = math.degrees(math.atan(mu)) + 4 * sign
        p = sim.make_params(
            tmpl,
            _mats(mu),
            2600.0,
            DT,
            sim.tilted_gravity(9.8, th),
            sim.box_planes(1, 1, walls=False),
            wheel_params(),
        )
        s = sim.init_state(model, [[0.0, 0.0, r]], [[1, 0, 0, 0]])
        s1, _ = run(p, s)
        out[sign] = float(s1.pos[0, 0])
        t = 30 * 50 * DT
        coul = 0.5 * 9.8 * (math.sin(math.radians(th)) - mu * math.cos(math.radians(th))) * t * t
        if sign > 0:
            assert out[sign] > 0.8 * coul
        else:
            assert abs(out[sign]) < 1e-3


def test_wheel_on_rigid_plane_descends_omega_r_t():
    """No grains: the wheel on the floor at 24° with μ = 0.6 > tan 24° cannot slip, so it travels
    ωRt (R6); within 1 % over 2 s (the spin-up transient costs ~1 mm)."""
    tmpl = clumps.get_template("triangular_flat", 0.02)
    grid = sim.Grid.covering([0, 0, 0], [1, 1, 1], 0.04)
    model = sim.DEMModel(0, tmpl, grid, K=4, W=4, rebuild_every=50, n_planes=1, wheel=True)
    mats = {
        "terrain": dict(E=1e8, nu=0.3, cor=0.1, mu=0.67, crr=0.05),
        "wheel": dict(E=1e9, nu=0.3, cor=0.4, mu=0.6, crr=0.02),
        "boundary": dict(E=1e9, nu=0.3, cor=0.4, mu=0.6, crr=0.02),
    }
    wp = wheel_params()
    p = sim.make_params(
        tmpl,
        materials.make_materials(mats),
        2600.0,
        1e-4,
        sim.tilted_gravity(9.8, 24.0),
        sim.box_planes(1, 1, walls=False),
        wp,
    )
    s = sim.init_state(
        model, np.zeros((0, 3)), np.zeros((0, 4)), wheel=wheel_state([0.0, 0.5, 0.2])
    )
    s1, aux = sim.advance_jit(model, 400)(p, s)
    d = float(s1.wheel.pos[0])
    ref = math.pi / 4 * 0.2 * 2.0
    assert d == pytest.approx(ref, rel=0.01)
    # normal force ≈ m g cos 24° = 53.7 N, traction ≈ m g sin 24° = 23.9 N (frame means)
    assert float(aux.wheel_force[2]) == pytest.approx(
        6 * 9.8 * math.cos(math.radians(24)), rel=0.02
    )


CFG = {
    "domain": {"length": 0.6, "width": 0.25, "height": 1.0},
    "materials": {"terrain": {"E": 1.0e7}},
    "wheel": {"x0": 0.22, "drop_height": 0.0},
    "bed": {"fill_height": 0.17, "settle_time": 0.4, "settle_dt": DT},
    "simulation": {
        "dt": DT,
        "duration": 0.8,
        "drop_time": 0.0,
        "rebuild_every": 25,
        "K": 40,
        "W": 14,
    },
    "output": {"fps": 10.0, "snapshot_every": 0.4, "checkpoint_every": 0.4},
}


@pytest.fixture(scope="module")
def small_bed(tmp_path_factory):
    d = tmp_path_factory.mktemp("dem")
    cfg = {**CFG, "bed": {**CFG["bed"], "cache": str(d / "bed.npz")}}
    cfg = tumble.validate_config(cfg)
    bed, cached = tumble.load_or_prepare_bed(cfg, progress=False)
    assert not cached
    return cfg, bed, d


@pytest.mark.slow
def test_bed_preparation_and_reload(small_bed):
    """HCP fill + settling: solid fraction in 0.4–0.65 (DEM.md §3.7 step 2 expects ≈ 0.5–0.6;
    a 6-grain-wide box has wall-packing losses), calm at the end, and the cached npz reloads
    bit-identically (allow_pickle=False)."""
    cfg, bed, d = small_bed
    assert 150 < bed.n_clumps < 600
    assert 0.4 < bed.meta["solid_fraction"] < 0.65
    assert bed.meta["final_max_speed"] < 0.2  # 0.4 s of settling: a few grains still rattle
    again, cached = tumble.load_or_prepare_bed(cfg, progress=False)
    assert cached
    np.testing.assert_array_equal(again.pos, bed.pos)
    assert bedmod.load_bed(d / "bed.npz").meta["n_clumps"] == bed.n_clumps


@pytest.mark.slow
def test_tilted_bed_without_wheel_stays_put(small_bed):
    """The settled bed under gravity tilted to 24° (DEM.md §3.7 step 4): after 0.4 s no clump has
    moved more than a quarter grain (1 cm) at the 90th percentile and the mean speed is below
    5 mm/s. (The max is not bounded: the 0.4 s CPU settle leaves a few rattlers, seen moving
    ~3.5 cm, which are not a slope failure.)"""
    cfg, bed, _ = small_bed
    model, params, state, _ = tumble.setup(cfg, bed)
    model = model.replace(wheel=False)
    model, st, err = sim.run_frames(model, params, state, 2, 40)
    assert err is None
    disp = np.linalg.norm(np.asarray(st.pos) - bed.pos, axis=1)
    assert np.percentile(disp, 90) < 0.01
    assert np.linalg.norm(np.asarray(st.vel), axis=1).mean() < 5e-3


@pytest.mark.slow
def test_wheel_on_dem_bed_descends_less_than_rigid(small_bed, tmp_path):
    """run_tumble on the small bed for 0.8 s: the wheel sinks and descends less than ωRt (R6);
    and outputs (CSV, NPZ, summary, plots, snapshots) are written."""
    cfg, _, _ = small_bed
    summ = tumble.run_tumble(cfg, tmp_path, progress=False)
    assert summ["error"] is None
    assert 0 < summ["distance"] < 0.97 * summ["rigid_distance_omega_r_t"]
    assert summ["max_sinkage"] > 0
    for f in ("log.csv", "log.npz", "summary.json", "distance.png", "forces.png"):
        assert (tmp_path / f).exists()
    log = np.load(tmp_path / "log.npz", allow_pickle=False)["log"]
    assert log.shape == (8, len(tumble.LOG_COLUMNS))
    assert len(list((tmp_path / "snapshots").glob("*.npz"))) == 2


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="simulation.dt"):
        tumble.validate_config({"simulation": {"dt": 0}})
    with pytest.raises(ValueError, match="wheel.colour"):
        tumble.validate_config({"wheel": {"colour": 1}})
    with pytest.raises(ValueError, match="materials.terrain.mu"):
        tumble.validate_config({"materials": {"terrain": {"mu": -1}}})

"""Small-bed physics checks on CPU (docs/dem.md §3.7 steps 1–4, 9–10; docs/model.md §6).

Grains are the seed's 4 cm clumps (scale 0.02) but softened to E = 1e7 Pa (docs/dem.md §3.3 calls
1e7 the safe floor) so that a step of 2.5e-4 s (≈ 0.18 t_Rayleigh of a 16 mm sphere at E = 1e7,
instead of the seed's 5e-6 s at E = 1e8) keeps the whole file within the CPU budget. The bed is
the ``terrain.dem`` section of configs/tumble_dem_cpu.yaml (a few hundred clumps), prepared once
per test run and shared.
"""

import dataclasses
import math
import shutil

import numpy as np
import pytest

import cobrax  # noqa: F401
from cobrax.config import ConfigError, safe_load
from cobrax.dem import bed as bedmod
from cobrax.dem import clumps, materials
from cobrax.dem import simulate as sim
from cobrax.dem.ground import (
    bed_request,
    load_or_prepare_bed,
    make_dem_ground,
    parse_dem_config,
    settling_materials,
)

DT = 2.5e-4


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


def test_slow_motion_far_from_the_origin_is_not_rounded_away():
    """Compensated integration (``simulate.kahan_add``) at the seed's step, 5 µs, in float32: a
    free clump 4 m from the origin (ulp 4.8e-7 m) moving at 1 cm/s and turning at ~0.03 rad/s.
    A plain float32 update loses every increment here (5e-8 m and ~4e-9 per quaternion
    component per step): the clump did not move at all. Over 1000 steps pos + pos_lo is
    v·t to 1e-9 m, and quat + quat_lo the exact rotation q0 ⊗ exp(ω t) (float64) to 1e-8."""
    tmpl = clumps.get_template("triangular_flat", 0.02)
    grid = sim.Grid.covering([3, -1, 0], [5, 1, 1.0], 0.04)
    model = sim.DEMModel(
        1, tmpl, grid, K=4, W=4, skin=0.003, rebuild_every=40, n_planes=1, gyroscopic=False
    )
    h = 5e-6
    p = sim.make_params(
        tmpl, _mats(E=1e8), 2600.0, h, np.zeros(3), sim.box_planes(1, 1, walls=False)
    )
    q0 = np.array([0.5, -0.5, 0.5, 0.5])
    v, w = np.array([0.01, -0.004, 0.002]), np.array([0.02, 0.01, -0.03])
    s = sim.init_state(model, [[4.0, 0.25, 0.5]], [q0], vel=[v], omega=[w])
    s1, _ = sim.advance_jit(model, 25)(p, s)
    t = 1000 * h
    pos = np.asarray(s1.pos, np.float64) + np.asarray(s1.pos_lo, np.float64)
    np.testing.assert_allclose(pos[0] - [4.0, 0.25, 0.5], v * t, rtol=0, atol=1e-9)
    th = np.linalg.norm(w) * t
    dq = np.concatenate([[np.cos(th / 2)], np.sin(th / 2) * w / np.linalg.norm(w)])
    a, b = q0, dq
    exact = np.array([
        a[0] * b[0] - a[1:] @ b[1:],
        *(a[0] * b[1:] + b[0] * a[1:] + np.cross(a[1:], b[1:])),
    ])  # fmt: skip
    quat = np.asarray(s1.quat, np.float64) + np.asarray(s1.quat_lo, np.float64)
    np.testing.assert_allclose(quat[0], exact, rtol=0, atol=1e-8)
    assert np.max(np.abs(quat[0] - q0)) > 100 * 1e-8  # the rotation is resolved, not noise


# The shared small bed (one per test run, prepared once by the module fixture): seed grains
# (scale 0.02, 4 cm clumps), E softened to 1e7, h = 2.5e-4 s. Stable-step scaling: the Rayleigh
# time t_R = πr√(ρ/G)/(0.1631ν + 0.8766) ∝ r/√E is 1.41e-3 s for r = 16 mm at E = 1e7 (4.5e-4 s
# at the seed's 1e8), so h = 2.5e-4 ≈ 0.18 t_R, inside the 0.1–0.2 t_R of docs/dem.md §3.3; h ∝ r/√E
# keeps that fraction for other grains/moduli. Bed 0.8 × 0.24 m, poured from an HCP lattice of
# pitch 2.45 × scale filled to 0.13 m and settled until every clump is < 1 cm/s.
with open("configs/tumble_dem_cpu.yaml") as _f:
    RAW = safe_load(_f)["terrain"]["dem"]
SEC = parse_dem_config(RAW)
FRAME_CHUNKS = 10  # a tilt frame: 10 chunks x 20 steps x 2.5e-4 s = 0.05 s


def _with_bed(sec, **bed):
    return dataclasses.replace(sec, bed=dataclasses.replace(sec.bed, **bed))


BED = "tests/data/dem_cpu_bed.npz"  # the settled bed of SEC (what `cobrax tumble` caches)


@pytest.fixture(scope="module")
def small_bed(tmp_path_factory):
    """(sec, bed, path): the settled bed of configs/tumble_dem_cpu.yaml, committed as
    tests/data/dem_cpu_bed.npz (the pour :func:`load_or_prepare_bed` makes for that section and
    caches), read from a copy so that no test can overwrite it; ``sec`` reads it from ``path``.
    Fresh pours are checked by test_settle_mu_pours_a_denser_bed_and_keys_the_cache and
    test_unsettled_bed_is_flagged."""
    path = str(tmp_path_factory.mktemp("bed") / "bed.npz")
    shutil.copyfile(BED, path)
    sec = _with_bed(SEC, cache=path)
    bed, cached = load_or_prepare_bed(sec)
    assert cached, f"{BED} does not match configs/tumble_dem_cpu.yaml's bed request"
    return sec, bed, path


@pytest.mark.slow
def test_bed_preparation_and_reload(small_bed):
    """The bed of configs/tumble_dem_cpu.yaml (HCP fill + settling until every clump is slower
    than v_tol = 1 cm/s, physical damping only): the criterion was met, solid fraction in
    0.38–0.6 (a loose pour of flat clumps, 2.5 grains deep, 6 grains wide between walls;
    measured 0.44), and the cached npz reloads bit-identically."""
    sec, bed, path = small_bed
    assert 150 < bed.n_clumps < 600
    assert bed.meta["settled"] is True
    assert bed.meta["final_max_speed"] < 0.01
    assert 0.38 < bed.meta["solid_fraction"] < 0.6
    again, cached = load_or_prepare_bed(sec)
    assert cached
    np.testing.assert_array_equal(again.pos, bed.pos)
    np.testing.assert_array_equal(again.quat, bed.quat)
    assert bedmod.load_bed(path).meta["n_clumps"] == bed.n_clumps


@pytest.mark.slow
def test_settle_mu_pours_a_denser_bed_and_keys_the_cache(tmp_path):
    """bed.settle_mu = 0: the same lattice settled with frictionless grains and walls packs
    denser than the loose pour at the terrain's mu; only the settling uses it. A cached bed
    answers only a request with the same settle_mu. On the 38-clump bed of
    configs/tumble_ring_dem_cpu.yaml (its loose pour is tests/data/ring_dem_cpu_bed.npz):
    measured solid fraction 0.40 against 0.33."""
    with open("configs/tumble_ring_dem_cpu.yaml") as f:
        sec = parse_dem_config(safe_load(f)["terrain"]["dem"])
    shutil.copyfile("tests/data/ring_dem_cpu_bed.npz", tmp_path / "loose.npz")  # read, never write
    loose, cached = load_or_prepare_bed(_with_bed(sec, cache=str(tmp_path / "loose.npz")))
    assert cached and loose.meta["settle_mu"] is None
    path = str(tmp_path / "dense.npz")
    dense_sec = _with_bed(sec, cache=path, settle_mu=0.0)
    dense, cached = load_or_prepare_bed(dense_sec)
    assert not cached and dense.meta["settled"] is True and dense.meta["settle_mu"] == 0.0
    assert dense.n_clumps == loose.n_clumps
    assert dense.meta["solid_fraction"] > loose.meta["solid_fraction"] + 0.03
    again, cached = load_or_prepare_bed(dense_sec)
    assert cached and np.array_equal(again.pos, dense.pos)
    made = []
    _, cached = bedmod.get_bed(
        path,
        bed_request(_with_bed(sec, cache=path)),
        lambda: made.append(1) or bedmod.Bed(loose.pos, loose.quat),
    )
    assert not cached and made == [1]  # the dense bed is not handed to a default request
    mat = sec.material_params()
    assert settling_materials(mat, None) is mat
    mu = np.asarray(settling_materials(mat, 0.0).mu)
    t, w, b = (materials.MATERIAL_NAMES.index(n) for n in ("terrain", "wheel", "boundary"))
    assert mu[t, t] == mu[t, b] == mu[b, t] == 0.0
    assert mu[t, w] == np.asarray(mat.mu)[t, w] > 0  # the body's pair is not a settling pair


@pytest.mark.slow
def test_unsettled_bed_is_flagged(small_bed, tmp_path):
    """A bed whose settling stops at its time bound before every clump is slower than
    settle_v_tol warns, naming the field, and says so in its metadata (fresh or cached)."""
    sec = _with_bed(small_bed[0], cache=str(tmp_path / "b.npz"), settle_time=0.01,
                    settle_min_time=0.005)  # fmt: skip
    for cached in (False, True):
        with pytest.warns(UserWarning, match="terrain.dem.bed.settle_time"):
            bed, was_cached = load_or_prepare_bed(sec)
        assert was_cached is cached and bed.meta["settled"] is False


def test_bed_section_errors_name_the_field():
    for bad in (-0.1, "low", True):
        with pytest.raises(ConfigError, match="terrain.dem.bed.settle_mu"):
            parse_dem_config({**RAW, "bed": {**RAW["bed"], "settle_mu": bad}})
    for key in ("settle_time", "settle_dt", "spacing_factor"):
        with pytest.raises(ConfigError, match=f"terrain.dem.bed.{key}"):
            parse_dem_config({**RAW, "bed": {**RAW["bed"], key: 0}})
    assert parse_dem_config({**RAW, "bed": {**RAW["bed"], "settle_mu": 0}}).bed.settle_mu == 0


def _grains(sec, bed, slope=0.0):
    """The grains-only DEM of the section (no body), gravity tilted by ``slope``: (model with
    the section's rebuild interval, params, initial state, bed positions as placed)."""
    ground, gp = make_dem_ground(sec, 1, 1e-3, 9.8, bed=bed, slope_deg=slope)
    model = ground.dem.replace(rebuild_every=sec.rebuild_every)
    return model, gp.dem, sim.init_state(model, gp.pos0, gp.quat0), np.asarray(gp.pos0)


@pytest.mark.slow
def test_fit_capacity_sizes_K_to_the_bed(small_bed):
    """K = max(8, ceil(1.5 c_max) + 2) with c_max the most candidates of any sphere (brute force,
    at the run's skin), the slots come back empty, and a state with history is refused."""
    from cobrax.dem.neighbors import brute_force_neighbors

    sec, bed, _ = small_bed
    model, params, state, _ = _grains(sec, bed)
    xs, *_ = sim.sphere_kinematics(model, params, state)
    r = np.broadcast_to(np.asarray(params.radius)[None], (bed.n_clumps, 3)).reshape(-1)
    ref = brute_force_neighbors(np.asarray(xs), r, np.asarray(sim.owners(model)), model.skin)
    c_max = max(len(x) for x in ref)
    fit, st = sim.fit_capacity(model, params, state)
    assert fit.K == max(8, math.ceil(1.5 * c_max) + 2)
    assert st.nbr.shape == (model.n_spheres, fit.K) and st.pair_xi.shape == (
        model.n_spheres,
        fit.K,
        3,
    )
    assert np.all(np.asarray(st.nbr) == model.n_spheres)
    with pytest.raises(ValueError, match="history"):
        sim.fit_capacity(model, params, sim.rebuild(model, params, state))


def _tilt(sec, bed, slope, n_frames):
    """The settled bed under gravity tilted by ``slope``. Returns the start positions, the
    positions after every frame and the final velocities."""
    model, params, state, pos0 = _grains(sec, bed, slope)
    out = []
    model, st, err = sim.run_frames(
        model, params, state, n_frames, FRAME_CHUNKS, lambda i, s, a: out.append(np.asarray(s.pos))
    )
    assert err is None
    return pos0, np.asarray(out), np.asarray(st.vel)


@pytest.mark.slow
@pytest.mark.run_bound  # bed-scale DEM frames: 37 s optimised, 110 s at level 0
def test_tilted_bed_stays_put_at_24_deg_and_flows_at_50_deg(small_bed):
    """Angle-of-repose bracket (docs/dem.md §3.7 steps 3–4; μ = 0.67, C_rr = 0.05 must give a repose
    angle > 24°). Gravity is tilted suddenly over the flat settled bed (as DEME WheelSlopeSlip
    does). The loose pour first re-consolidates under the new load direction for ≈ 0.45 s
    (mostly down-slope compaction against the end wall: a transient, not flow), then:

    * 24°: at rest — over 0.5–0.6 s the 90th-percentile clump displacement is < 1 mm and the mean
      speed at 0.6 s is < 5 mm/s (still decaying);
    * 50°: it fails — after 0.1 s the median displacement is > 1 cm, the mean speed > 0.1 m/s
      (accelerating) and the top layer (z > 6 cm) has moved > 3 mm further down-slope than the
      bottom layer (z < 3 cm), i.e. the material shears, not only the base slides (floor pair
      μ = 0.635, atan = 32.4°, is exceeded too at 50°). Kept short: the flow soon outruns the
      neighbour skin (reallocation).
    """
    sec, bed = small_bed[0], small_bed[1]
    _, pos, vel = _tilt(sec, bed, 24.0, 12)
    creep = np.linalg.norm(pos[11] - pos[9], axis=1)
    assert np.percentile(creep, 90) < 1e-3
    assert np.linalg.norm(vel, axis=1).mean() < 5e-3
    pos0, pos, vel = _tilt(sec, bed, 50.0, 2)
    assert np.median(np.linalg.norm(pos[1] - pos0, axis=1)) > 0.01
    assert np.linalg.norm(vel, axis=1).mean() > 0.1
    dx, z = pos[1][:, 0] - pos0[:, 0], pos0[:, 2]
    assert np.median(dx[z > 0.06]) - np.median(dx[z < 0.03]) > 3e-3

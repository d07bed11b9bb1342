"""Small-bed physics checks on CPU (docs/dem.md §3.7 steps 1–4, 9–10; docs/model.md §7, R6).

Grains are the seed's 4 cm clumps (scale 0.02) but softened to E = 1e7 Pa (docs/dem.md §3.3 calls
1e7 the safe floor) so that a step of 2.5e-4 s (≈ 0.18 t_Rayleigh of a 16 mm sphere at E = 1e7,
instead of the seed's 5e-6 s at E = 1e8) keeps the whole file within the CPU budget. Beds are a
few hundred clumps; one bed is prepared per test run and shared.
"""

import math

import numpy as np
import pytest

import cobrax  # noqa: F401
from cobrax.dem import bed as bedmod
from cobrax.dem import clumps, materials, tumble
from cobrax.dem import simulate as sim
from cobrax.dem.wheel import wheel_params, wheel_state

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
        tmpl, _mats(E=1e8), 2600.0, h, np.zeros(3), sim.box_planes(1, 1, walls=False),
        wheel_params(),
    )  # fmt: skip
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


# The shared small bed (one per test run, prepared once by the module fixture): seed grains
# (scale 0.02, 4 cm clumps), E softened to 1e7, h = 2.5e-4 s. Stable-step scaling: the Rayleigh
# time t_R = πr√(ρ/G)/(0.1631ν + 0.8766) ∝ r/√E is 1.41e-3 s for r = 16 mm at E = 1e7 (4.5e-4 s
# at the seed's 1e8), so h = 2.5e-4 ≈ 0.18 t_R, inside the 0.1–0.2 t_R of docs/dem.md §3.3; h ∝ r/√E
# keeps that fraction for other grains/moduli. Bed 0.8 × 0.24 m, ~0.094 m deep, 233 clumps,
# poured from an HCP lattice of pitch 2.45 × scale and settled until every clump is < 1 cm/s.
CFG = {
    "domain": {"length": 0.8, "width": 0.24, "height": 1.0},
    "materials": {"terrain": {"E": 1.0e7}},
    "wheel": {"x0": 0.25, "drop_height": 0.0},
    "bed": {
        "fill_height": 0.13,
        "spacing_factor": 2.45,
        "settle_time": 1.5,
        "settle_dt": DT,
        "settle_v_tol": 0.01,
        "settle_min_time": 0.3,
        "settle_rebuild_every": 20,
        "settle_skin": 0.012,
    },
    "simulation": {
        "dt": DT,
        "duration": 0.3,
        "drop_time": 0.3,
        "rebuild_every": 20,
        "K": 24,
        "W": 10,
        "skin": 0.008,
    },
    "output": {"fps": 20.0, "snapshot_every": 0.3, "checkpoint_every": 0.3},
}
FRAME_CHUNKS = 10  # run_tumble's frame at 20 FPS: 10 chunks x 20 steps x 2.5e-4 s = 0.05 s


@pytest.fixture(scope="module")
def small_bed(shared_dem_bed):
    """(cfg, bed, path): the bed poured once per test run (tests/conftest.py ``shared_dem_bed``;
    tests/test_tumbling_findings.py uses the same one), ``cfg`` reading it from ``path``. The
    fresh pour and save of :func:`tumble.load_or_prepare_bed` are checked by
    test_settle_mu_pours_a_denser_bed_and_keys_the_cache and test_unsettled_bed_is_flagged."""
    cfg = tumble.validate_config(CFG)
    bed, path = shared_dem_bed(cfg)
    return {**cfg, "bed": {**cfg["bed"], "cache": path}}, bed, path


@pytest.mark.slow
def test_bed_preparation_and_reload(small_bed):
    """HCP fill + settling until every clump is slower than v_tol = 1 cm/s (physical damping only):
    the criterion is met, solid fraction in 0.38–0.6 (a loose pour of flat clumps, 2.5 grains
    deep, 6 grains wide between walls), and the cached npz reloads bit-identically."""
    cfg, bed, path = small_bed
    assert 150 < bed.n_clumps < 600
    assert bed.meta["settled"] is True
    assert bed.meta["final_max_speed"] < 0.01
    assert 0.38 < bed.meta["solid_fraction"] < 0.6  # measured 0.44
    again, cached = tumble.load_or_prepare_bed(cfg, progress=False)
    assert cached
    np.testing.assert_array_equal(again.pos, bed.pos)
    np.testing.assert_array_equal(again.quat, bed.quat)
    assert bedmod.load_bed(path).meta["n_clumps"] == bed.n_clumps


@pytest.mark.slow
def test_settle_mu_pours_a_denser_bed_and_keys_the_cache(small_bed, tmp_path):
    """bed.settle_mu = 0: the same lattice settled with frictionless grains and walls packs
    denser than the loose pour at the terrain's mu (measured solid fraction 0.51 vs 0.44); only
    the settling uses it. A cached bed answers only a request with the same settle_mu."""
    cfg, loose, _ = small_bed
    path = str(tmp_path / "dense.npz")
    dense_cfg = tumble.validate_config(
        {**cfg, "bed": {**cfg["bed"], "cache": path, "settle_mu": 0.0}}
    )
    dense, cached = tumble.load_or_prepare_bed(dense_cfg, progress=False)
    assert not cached and dense.meta["settled"] is True and dense.meta["settle_mu"] == 0.0
    assert dense.meta["solid_fraction"] > loose.meta["solid_fraction"] + 0.03
    assert loose.meta["settle_mu"] is None
    again, cached = tumble.load_or_prepare_bed(dense_cfg, progress=False)
    assert cached and np.array_equal(again.pos, dense.pos)
    plain = tumble.validate_config({**cfg, "bed": {**cfg["bed"], "cache": path}})
    made = []
    _, cached = bedmod.get_bed(
        path,
        tumble._bed_request(plain),
        lambda: made.append(1) or bedmod.Bed(loose.pos, loose.quat),
    )
    assert not cached and made == [1]  # the dense bed is not handed to a default request
    mat = materials.make_materials(cfg["materials"], cfg["pairs"])
    assert tumble.settling_materials(mat, None) is mat
    mu = np.asarray(tumble.settling_materials(mat, 0.0).mu)
    t, w, b = (materials.MATERIAL_NAMES.index(n) for n in ("terrain", "wheel", "boundary"))
    assert mu[t, t] == mu[t, b] == mu[b, t] == 0.0
    assert mu[t, w] == np.asarray(mat.mu)[t, w] > 0  # the wheel's pair is not a settling pair


@pytest.mark.slow
def test_unsettled_bed_is_flagged(small_bed, tmp_path):
    """A bed whose settling stops at its time bound before every clump is slower than
    settle_v_tol warns, naming the field, and says so in its metadata (fresh or cached)."""
    cfg, _, _ = small_bed
    b = {**cfg["bed"], "cache": str(tmp_path / "b.npz"), "settle_time": 0.01}
    cfg = tumble.validate_config({**cfg, "bed": {**b, "settle_min_time": 0.005}})
    for cached in (False, True):
        with pytest.warns(UserWarning, match="bed.settle_time"):
            bed, was_cached = tumble.load_or_prepare_bed(cfg, progress=False)
        assert was_cached is cached and bed.meta["settled"] is False


@pytest.mark.slow
def test_fit_capacity_sizes_K_to_the_bed(small_bed):
    """K = max(8, ceil(1.5 c_max) + 2) with c_max the most candidates of any sphere (brute force,
    at the run's skin), the slots come back empty, and a state with history is refused."""
    from cobrax.dem.neighbors import brute_force_neighbors

    cfg, bed, _ = small_bed
    model, params, state, _ = tumble.setup(cfg, bed)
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


def _tilt(cfg, bed, slope, n_frames):
    """The settled bed under gravity tilted by ``slope`` (no wheel: it is parked 1 km above the
    bed, so the compiled step is the one run_tumble uses). Returns positions after every frame."""
    cfg = {**cfg, "simulation": {**cfg["simulation"], "slope_deg": slope}}
    model, params, state, _ = tumble.setup(cfg, bed)
    state = state._replace(wheel=state.wheel._replace(pos=state.wheel.pos.at[2].set(1e3)))
    out = []
    model, st, err = sim.run_frames(
        model, params, state, n_frames, FRAME_CHUNKS, lambda i, s, a: out.append(np.asarray(s.pos))
    )
    assert err is None
    return np.asarray(out), np.asarray(st.vel)


@pytest.mark.slow
def test_tilted_bed_stays_put_at_24_deg_and_flows_at_50_deg(small_bed):
    """Angle-of-repose bracket (docs/dem.md §3.7 steps 3–4; μ = 0.67, C_rr = 0.05 must give a repose
    angle > 24°). Gravity is tilted suddenly over the flat settled bed (as DEME WheelSlopeSlip
    does). The loose pour (φ ≈ 0.44) first re-consolidates under the new load direction for
    ≈ 0.45 s (median shift ≈ 1.2 cm, mostly down-slope compaction against the end wall: this
    transient, not flow, is what the old "90th percentile < 1 cm from t = 0" bound caught), then:

    * 24°: at rest — over 0.5–0.6 s the 90th-percentile clump displacement is < 1 mm (measured
      0.65 mm) and the mean speed at 0.6 s is < 5 mm/s (measured 3.4 mm/s, still decaying);
    * 50°: it fails — after 0.1 s the median displacement is > 1 cm (measured 1.9 cm), the mean
      speed > 0.1 m/s (measured 0.33 m/s, accelerating) and the top layer (z > 6 cm) has moved
      > 3 mm further down-slope than the bottom layer (z < 3 cm) (measured 7.6 mm), i.e. the
      material shears, not only the base slides (floor pair μ = 0.635, atan = 32.4°, is exceeded
      too at 50°). Kept short: the flow soon outruns the neighbour skin (reallocation).
    """
    pos, vel = _tilt(small_bed[0], small_bed[1], 24.0, 12)
    creep = np.linalg.norm(pos[11] - pos[9], axis=1)
    assert np.percentile(creep, 90) < 1e-3
    assert np.linalg.norm(vel, axis=1).mean() < 5e-3
    bed = small_bed[1]
    pos, vel = _tilt(small_bed[0], bed, 50.0, 2)
    assert np.median(np.linalg.norm(pos[1] - bed.pos, axis=1)) > 0.01
    assert np.linalg.norm(vel, axis=1).mean() > 0.1
    dx, z = pos[1][:, 0] - bed.pos[:, 0], bed.pos[:, 2]
    assert np.median(dx[z > 0.06]) - np.median(dx[z < 0.03]) > 3e-3


@pytest.fixture(scope="module")
def wheel_run(small_bed, tmp_path_factory):
    cfg, _, _ = small_bed
    out = tmp_path_factory.mktemp("tumble")
    summ = tumble.run_tumble(cfg, out, progress=False)
    return cfg, summ, out


@pytest.mark.slow
def test_wheel_on_dem_bed_runs_and_balances_forces(wheel_run):
    """run_tumble on the small bed: drop phase (spin 0) for 0.3 s, then 0.3 s driven. Outputs
    (CSV, NPZ, summary, plots, snapshots) are written, the lateral position stays locked, and the
    frame-mean contact force carries the wheel: mean F_z over the drive = m g cos 24° = 53.7 N
    within 15 % (the wheel neither flies nor falls through)."""
    cfg, summ, out = wheel_run
    assert summ["error"] is None and summ["complete"]
    for f in ("log.csv", "log.npz", "summary.json", "distance.png", "forces.png"):
        assert (out / f).exists()
    mtime = {f: (out / f).stat().st_mtime_ns for f in ("summary.json", "forces.png", "log.npz")}
    assert mtime["summary.json"] == max(mtime.values())  # last: it marks a complete run
    log = np.load(out / "log.npz", allow_pickle=False)["log"]
    assert log.shape == (12, len(tumble.LOG_COLUMNS))
    assert len(list((out / "snapshots").glob("*.npz"))) == 2
    np.testing.assert_allclose(log[:, 2], 0.12, atol=1e-6)
    drive = log[log[:, 0] > 0]
    assert np.mean(drive[:, 8]) == pytest.approx(6 * 9.8 * math.cos(math.radians(24)), rel=0.15)
    assert summ["distance"] > 0


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="R6 is not reproduced at this CPU scale (wheel R / grain d = 5, bed 2.4 grains deep, "
    "3-6 clump spheres under the wheel): those clumps roll/slide with the wheel, which moves "
    "0.22-0.32 m/s down-slope even with its spin locked (drop phase), and driven it covers "
    "0.080 m in 0.3 s vs wRt = 0.047 m (slip -0.70) while the bed alone is at rest at 24 deg. "
    "The seed bed at full scale (H100, 23k clumps) does the same: slip -3.0 over 1.5 s.",
)
def test_wheel_on_dem_bed_descends_less_than_rigid_R6(wheel_run):
    """docs/model.md §7, R6 on the small bed: DEM descent < ωRt. Strict xfail: it documents that the
    tiny bed does not reproduce R6 and will flag the day it does."""
    _, summ, _ = wheel_run
    assert summ["distance"] < summ["rigid_distance_omega_r_t"]


HELD_BLOCK = 0.05  # s: the held-grains runs read the wheel's x after every block of this length
HELD_DROP, HELD_DRIVE = 0.6, 0.3  # s


@pytest.fixture(scope="module")
def held_grains(small_bed):
    """``run(hold_pose) -> x``: the wheel dropped with its spin locked (ω = 0) for HELD_DROP s,
    then driven at ω = π/4 for HELD_DRIVE s, on the small bed at 24° with the grains held:
    ``hold_pose`` True puts every clump back to its settled pose at rest after each step (a rigid
    bumpy floor of grains); False only stops the clumps rotating (they translate freely). Returns
    the wheel x after every HELD_BLOCK s. One compiled program serves both variants and both
    phases (the hold and the spin are traced)."""
    import jax
    import jax.numpy as jnp

    cfg, bed, _ = small_bed
    model, params, state, _ = tumble.setup(cfg, bed)
    pos0, q0 = state.pos, state.quat
    z = jnp.zeros_like(state.vel)
    N = model.rebuild_every
    n_chunks = round(HELD_BLOCK / DT / N)
    assert n_chunks * N * DT == pytest.approx(HELD_BLOCK)

    @jax.jit
    def block(p, s, hold_pose):
        def one(s, _):
            s, _ = sim.step(model, p, s)
            s = s._replace(
                pos=jnp.where(hold_pose, pos0, s.pos), vel=jnp.where(hold_pose, z, s.vel),
                quat=q0, omega=z,
            )  # fmt: skip
            return s, None

        def chunk(s, _):
            return jax.lax.scan(one, sim.rebuild(model, p, s), None, length=N)[0], None

        return jax.lax.scan(chunk, s, None, length=n_chunks)[0]

    drop = params._replace(wheel=params.wheel._replace(omega=jnp.zeros_like(params.wheel.omega)))
    n_drop, n_drive = round(HELD_DROP / HELD_BLOCK), round(HELD_DRIVE / HELD_BLOCK)

    def run(hold_pose):
        s, x = state, []
        for k in range(n_drop + n_drive):
            s = block(drop if k < n_drop else params, s, jnp.asarray(hold_pose))
            x.append(float(s.wheel.pos[0]))
        f = jax.device_get(s.flags)
        assert not (f.nbr_overflow or f.cell_overflow or f.vel_error)
        return np.asarray(x), n_drop

    return run


@pytest.mark.slow
@pytest.mark.parametrize("hold_pose", [True, False], ids=["grains_pinned", "grain_spin_locked"])
def test_wheel_on_held_grains_sticks_and_rolls_omega_r_t(
    small_bed, wheel_run, held_grains, hold_pose
):
    """R6 diagnosis: the wheel–grain contact is right and the excess descent on the small bed comes
    from the grains rolling under the wheel. On the same settled bed at 24° (wheel-terrain μ =
    0.67 > tan 24°), with the grains pinned, or only kept from rotating, the wheel with its spin
    locked settles into the grains and stops (measured: it slides 2.4 cm pinned, 1.4 cm
    spin-locked, by 0.3 s and 0.5 s, then < 0.1 mm in 0.1 s), and driven at ω = π/4 it
    descends ωRt within 5 % (measured −2.6 % pinned, −1.3 % spin-locked over 0.3 s). How far it
    slides first depends on the poured bed, which changes with the float summation order of the
    compiled step (another pour: 1.7 and 1.25 cm, −1.1 % and +0.2 %). With the
    grains free (the run_tumble drop phase of ``wheel_run``) the same wheel with its spin locked
    slides > 2 cm in 0.3 s (measured 7.9 cm; 0.20–0.50 m/s late in the drop in 6 runs of
    experiments/r6_dem_diagnosis.py from other x0, with and without a pre-tilt): the clumps under
    it stick to the rim and roll down-slope (ω_y mostly 2–10 rad/s) like bearings, and rolling
    resistance (C_rr|F_n| per contact) is far below the m g sin 24° the wheel needs held back
    (docs/results/r6_dem_diagnosis.md)."""
    cfg = small_bed[0]
    x, n_drop = held_grains(hold_pose)
    x0 = cfg["wheel"]["x0"]
    last = round(0.1 / HELD_BLOCK)
    assert x[n_drop - 1] - x0 < 0.035  # settles into the grains
    assert abs(x[n_drop - 1] - x[n_drop - 1 - last]) < 1e-3  # and stops (< 1 cm/s)
    d = x[-1] - x[n_drop - 1]
    assert d == pytest.approx(math.pi / 4 * 0.2 * HELD_DRIVE, rel=0.05)
    log = np.load(wheel_run[2] / "log.npz", allow_pickle=False)["log"]
    drop = log[log[:, 0] <= 0]
    assert drop[-1, 1] - x0 > 0.02  # free grains: the spin-locked wheel slides


@pytest.mark.slow
def test_run_tumble_checkpoint_resume_matches_uninterrupted(small_bed, tmp_path):
    """Stop run_tumble after 2 of 3 frames (drop 1, drive 2), resume from the checkpoint: the log
    and final wheel state equal those of an uninterrupted run (same compiled program, restored
    grid/capacities; CPU XLA is deterministic, so to float32 rounding, 1e-6 m)."""
    cfg, _, _ = small_bed
    cfg = {
        **cfg,
        "simulation": {**cfg["simulation"], "drop_time": 0.05, "duration": 0.1},
        "output": {"fps": 20.0, "snapshot_every": 1.0, "checkpoint_every": 1.0},
    }
    full = tumble.run_tumble(cfg, tmp_path / "a", progress=False)
    part = tumble.run_tumble(cfg, tmp_path / "b", progress=False, stop_after=2)
    assert not part["complete"] and (tmp_path / "b" / "checkpoint.npz").exists()
    rest = tumble.run_tumble(cfg, tmp_path / "b", progress=False)
    assert rest["complete"] and rest["resumed_from_frame"] == 2 and rest["ended"] == "duration"
    # the last checkpoint is kept: rerunning a finished run simulates nothing and gives its log
    again = tumble.run_tumble(cfg, tmp_path / "b", progress=False)
    assert again["complete"] and again["frames_this_call"] == 0 and again["frames"] == 3
    assert again["distance"] == rest["distance"]
    la = np.load(tmp_path / "a" / "log.npz")["log"]
    lb = np.load(tmp_path / "b" / "log.npz")["log"]
    assert la.shape == lb.shape == (3, len(tumble.LOG_COLUMNS))
    np.testing.assert_allclose(lb, la, rtol=0, atol=1e-6)
    assert rest["distance"] == pytest.approx(full["distance"], abs=1e-6)
    # a wall-clock budget (``--max-wall``) stops after the first frame past it, resumable too
    cut = tumble.run_tumble(cfg, tmp_path / "c", progress=False, max_wall_s=1e-6)
    assert not cut["complete"] and (tmp_path / "c" / "checkpoint.npz").exists()
    rest = tumble.run_tumble(cfg, tmp_path / "c", progress=False)
    assert rest["complete"] and rest["resumed_from_frame"] == 1
    # the run's wall time adds up over the calls
    assert rest["wall_time_total_s"] > rest["wall_time_s"] + 0.5 * cut["wall_time_s"]
    np.testing.assert_allclose(np.load(tmp_path / "c" / "log.npz")["log"], la, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="max_wall_s"):
        tumble.run_tumble(cfg, tmp_path / "d", progress=False, max_wall_s=0)
    # the finite bed: the run ends once the axle is within stop_before_end of the end wall (here
    # on the first driven frame that moves it down-slope at all), complete, and stays ended
    x0, length = cfg["wheel"]["x0"], cfg["domain"]["length"]
    near = {**cfg, "simulation": {**cfg["simulation"], "stop_before_end": length - x0 - 1e-4}}
    end = tumble.run_tumble(near, tmp_path / "e", progress=False)
    assert end["complete"] and end["ended"] == "end_of_bed" and end["frames"] == 2
    assert end["distance"] > 0
    assert tumble.run_tumble(near, tmp_path / "e", progress=False)["frames_this_call"] == 0
    with pytest.raises(ValueError, match="simulation.stop_before_end"):
        tumble.validate_config(
            {**cfg, "simulation": {**cfg["simulation"], "stop_before_end": length - x0}}
        )


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="simulation.dt"):
        tumble.validate_config({"simulation": {"dt": 0}})
    with pytest.raises(ValueError, match="wheel.colour"):
        tumble.validate_config({"wheel": {"colour": 1}})
    with pytest.raises(ValueError, match="materials.terrain.mu"):
        tumble.validate_config({"materials": {"terrain": {"mu": -1}}})
    for bad in (0, 2.5, "many", True):
        with pytest.raises(ValueError, match="simulation.K"):
            tumble.validate_config({"simulation": {"K": bad}})
    assert tumble.validate_config({})["simulation"]["K"] == "auto"
    for bad, why in ((0.04, "sides >= 3"), (-1.0, "null or > 0"), (0.1, "below half")):
        wheel = {"link_radius": bad, "sides": 12 if why != "sides >= 3" else 0}
        with pytest.raises(ValueError, match=f"wheel.link_radius.*{why}"):
            tumble.validate_config({"wheel": wheel})
    assert tumble.validate_config({"wheel": {"sides": 12, "link_radius": 0.04}})
    for bad in (-0.1, "low", True):
        with pytest.raises(ValueError, match="bed.settle_mu must be null or >= 0"):
            tumble.validate_config({"bed": {"settle_mu": bad}})
    assert tumble.validate_config({"bed": {"settle_mu": 0}})["bed"]["settle_mu"] == 0

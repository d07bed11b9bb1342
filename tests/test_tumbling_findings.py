"""The seed's tumbling findings (docs/model.md §7, R6/R7) as inequalities on the quick runs of
experiments/tumbling_terrains.py: the wheel (r 0.20 m, 6 kg, ω = π/4; a fine ring of 36
capsules, the same body and the same tumbler on every ground) on a 24° slope, 4 s on rigid ground
(seed law, μ = 0.6) and on the over-damped compliant ground, 0.3 s drop + 0.5 s on the small CPU
DEM bed of configs/tumble_dem_cpu.yaml (233 clumps of 4 cm grains, E = 1e7). Only orderings, no
thesis numbers.

What the small bed does not reproduce is kept as strict xfails (they flag the day it does):
DEM slower than rigid (also in tests/test_dem_physics.py), a lower peak normal force on DEM than
on rigid ground, and brief loss of support on DEM."""

import importlib.util
import json
import os
import shutil

import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location(
    "tumbling_terrains", os.path.join(os.path.dirname(__file__), "..", "experiments",
                                      "tumbling_terrains.py")
)  # fmt: skip
tt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tt)

# the seed's findings at their test size: `pytest -m slow` (README, "Tests")
# and run-bound: the DEM run, 84 s optimised against 202 s at level 0
pytestmark = [pytest.mark.slow, pytest.mark.run_bound]

OMEGA_R = np.pi / 4 * 0.2
DEM_DRIVE = 0.5  # s of drive after the quick run's 0.3 s drop
WEIGHT_N = 6 * 9.81 * np.cos(np.deg2rad(24))

SMALL_BED = "small CPU bed (wheel R / grain d = 5, 2.4 grains deep)"


@pytest.fixture(scope="module")
def ground(tmp_path_factory):
    out = tmp_path_factory.mktemp("tumble_ground")
    results, series = tt.run_all(True, str(out), terrains=("rigid", "compliant"))
    return results, series


@pytest.fixture(scope="module")
def dem(tmp_path_factory, ground):
    """The quick DEM run with DEM_DRIVE s of drive, in two pieces as a wall-clock-limited job runs
    it (``--max-wall``): the first stops after one frame with a checkpoint, the second resumes
    (the same compiled frame, so the same run as an uninterrupted one:
    tests/test_tumbling_dem.py). The settled bed is the committed one of
    configs/tumble_dem_cpu.yaml (tests/data/dem_cpu_bed.npz, also tests/test_dem_physics.py's),
    copied to where the experiment looks for it; neither piece pours a bed of its own."""
    out = tmp_path_factory.mktemp("tumble_dem")
    cache = tt.dem_raw("wheel", True, DEM_DRIVE, str(out))["terrain"]["dem"]["bed"]["cache"]
    os.makedirs(os.path.dirname(cache))
    shutil.copyfile("tests/data/dem_cpu_bed.npz", cache)
    stamp = os.stat(cache).st_mtime_ns
    with pytest.raises(tt.Unfinished, match="rerun the same command to resume"):
        tt.run_all(True, str(out), terrains=("dem",), max_wall_s=1e-6, dem_duration=DEM_DRIVE)
    results, series = tt.run_all(True, str(out), terrains=("dem",), dem_duration=DEM_DRIVE)
    assert results["dem"]["ended"] == "duration"
    assert os.stat(cache).st_mtime_ns == stamp  # the shared bed was used, not a new pour
    with open(out / "tumbling_runs" / "dem" / "summary.json") as f:
        assert json.load(f)["resumed_from_frame"] > 0
    return ground[0], results["dem"], series["dem"]


def test_r6_rigid_wheel_descends_omega_r_t(ground):
    """μ = 0.6 > tan 24°: no slip, the wheel covers ω r t (within 1 %) and the ground carries
    m g cos θ and holds back m g sin θ."""
    r = ground[0]["rigid"]
    assert not r["diverged"]
    assert r["distance_descended"] == pytest.approx(OMEGA_R * r["duration"], rel=0.01)
    assert r["mean_normal_force"] == pytest.approx(WEIGHT_N, rel=0.01)
    assert r["support_lost_fraction"] == 0.0


def test_r6_rigid_faster_than_overdamped_compliant(ground):
    """The compliant set is genuinely over-damped (ζ > 1 for the wheel's vertical mode at its
    static sinkage; it sinks without overshoot) and the wheel, rolling on the sunken arc,
    descends slower than on rigid ground (measured 3.4 % slower)."""
    res, series = ground
    c, r = res["compliant"], res["rigid"]
    assert not c["diverged"]
    mode = c["parameters"]["vertical_mode"]
    assert mode["zeta"] > 2.0  # measured 4.7
    h = series["compliant"]["height"]
    plateau = np.mean(h[len(h) // 2 :])
    assert plateau < -0.02  # it sinks a few cm (static sinkage 3.7 cm)
    assert np.min(h) > plateau - 0.002  # no overshoot beyond the polygon ripple (~0.5 mm)
    assert c["mean_downslope_speed"] < 0.99 * r["mean_downslope_speed"]
    assert c["distance_descended"] < r["distance_descended"]


def test_dem_run_carries_the_wheel(dem):
    _, d, _ = dem
    assert not d["diverged"]
    assert d["mean_normal_force"] == pytest.approx(WEIGHT_N, rel=0.15)
    assert d["distance_descended"] > 0


def test_r7_dem_com_oscillates_more_than_on_rigid_ground(dem):
    """R7 (vertical oscillation part): the axle bobs on the grains well beyond the 36-gon's
    ripple on rigid ground (measured 2.30 mm vs 0.28 mm half 5-95 % spread, detrended)."""
    ground, d, _ = dem
    assert d["com_height_oscillation"] > 2 * ground["rigid"]["com_height_oscillation"]


@pytest.mark.xfail(
    strict=True,
    reason=f"not reproduced on the {SMALL_BED}: the clumps roll with the wheel, which covers "
    "0.147 m in 0.5 s vs omega r t = 0.079 m",
)
def test_r6_dem_descends_slower_than_rigid(dem):
    ground, d, _ = dem
    assert d["mean_downslope_speed"] < ground["rigid"]["mean_downslope_speed"]


@pytest.mark.xfail(
    strict=True,
    reason=f"not reproduced on the {SMALL_BED}: grain-scale impacts give 5 ms-mean peaks of "
    "77 N on DEM vs 59 N on the seed's rigid law (same 5 ms windows, start-up skipped)",
)
def test_r7_dem_peak_normal_force_lower_than_rigid(dem):
    ground, d, _ = dem
    assert d["peak_normal_force"] < ground["rigid"]["peak_normal_force"]


@pytest.mark.xfail(
    strict=True,
    reason=f"not reproduced on the {SMALL_BED}: the wheel never leaves the grains; the lowest "
    "5 ms-mean normal force is 42 N, 78 % of m g cos 24 deg",
)
def test_r7_dem_brief_loss_of_support(dem):
    _, d, _ = dem
    assert d["support_lost_fraction"] > 0

"""Rigid tumbling (docs/model.md §6, R6): the equivalent wheel and the closed ring on a 24°
incline."""

import numpy as np
import pytest

from cobrax.config import ConfigError, safe_load
from cobrax.tumbling import run_rigid_tumble


@pytest.fixture(scope="module")
def raw():
    with open("configs/tumble_rigid.yaml") as f:
        return safe_load(f)


def test_rigid_wheel_descends_omega_r_t(raw, tmp_path, capsys):
    """μ = 0.6 > tan 24°: no slip, so the wheel travels ω r t = 2.20 m in 14 s (within 1 %)."""
    s = run_rigid_tumble(raw, str(tmp_path))
    err = capsys.readouterr().err.splitlines()  # the phases, on stderr (progress=True)
    assert err[0] == "cobrax: compiling the rollout..."
    assert err[2].startswith("cobrax: simulating 14 s")
    assert not s["diverged"]
    assert abs(s["no_slip_distance"] - np.pi / 4 * 0.2 * 14) < 1e-9
    assert s["descent_distance"] == pytest.approx(s["no_slip_distance"], rel=0.01)
    # quasi-static force balance on the slope
    assert s["mean_normal_force"] == pytest.approx(6 * 9.81 * np.cos(np.deg2rad(24)), rel=0.01)
    assert s["mean_tangential_force"] == pytest.approx(-6 * 9.81 * np.sin(np.deg2rad(24)), rel=0.03)
    for f in ("tumble.csv", "tumble.npz", "tumble.png", "summary.json"):
        assert (tmp_path / f).exists()


def test_free_rolling_wheel_accelerates_as_rolling_without_slip(raw, tmp_path):
    """Free rotation, I = 0.75 m r²: a = g sin θ / (1 + I/(m r²)) = g sin θ / 1.75 without contact
    damping (within 1 % after 1.5 s); the law's damping b adds viscoelastic rolling resistance
    (points compress with damping at the front, release at the back), so it rolls slower."""
    dist = {}
    for b in (0.0, 1e3):
        rigid = dict(raw["terrain"]["rigid"], b=b)
        r = dict(
            raw,
            motion={"prescribed": False, "lock_lateral": True},
            terrain=dict(raw["terrain"], rigid=rigid),
            sim={"duration": 1.5, "dt": 1e-3, "log_rate": 100},
            output={"dir": str(tmp_path), "plot": False},
        )
        dist[b] = run_rigid_tumble(r, str(tmp_path))["descent_distance"]
    a = 9.81 * np.sin(np.deg2rad(24)) / 1.75
    assert dist[0.0] == pytest.approx(0.5 * a * 1.5**2, rel=0.01)
    assert dist[1e3] < 0.95 * dist[0.0]


def test_closed_ring_rolls_as_a_polygon(raw, tmp_path):
    r = dict(
        raw,
        body={"kind": "ring", "n_links": 12, "link_radius": 0.04, "length": 1.7},
        motion={"lock_lateral": False},
        sim={"duration": 4.0, "dt": 1e-3, "log_rate": 100},
        output={"dir": str(tmp_path), "plot": False},
    )
    s = run_rigid_tumble(r, str(tmp_path))
    # a 12-gon rolling without slip covers its perimeter (+ cap arcs) per turn, within ~3 %
    assert s["descent_distance"] == pytest.approx(s["no_slip_distance"], rel=0.03)
    assert abs(s["lateral_drift"]) < 1e-3  # symmetric ring, flat incline: no drift
    assert s["com_height_range"] > 1e-3  # the polygon's centre bobs as it rolls


def test_tumble_config_errors(raw, tmp_path):
    with pytest.raises(ConfigError, match="body.kind"):
        run_rigid_tumble(dict(raw, body={"kind": "sphere"}), str(tmp_path))
    with pytest.raises(ConfigError, match="slope_deg"):
        run_rigid_tumble(dict(raw, slope_deg=95.0), str(tmp_path))
    assert not list(tmp_path.iterdir())

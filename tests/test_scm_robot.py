"""The robot on SCM soil through the common ground interface and the CLI outputs."""

import json

import numpy as np
import pytest

from cobrax.config import load_config
from cobrax.simulate import simulate

SMALL = [
    "terrain.scm={soil: seed_sand, size: [2.4, 1.2], center: [0.85, 0.0], spacing: 0.02, "
    "window: auto, bulldozing: {enabled: true, erosion_angle: 25.0, flow_factor: 1.0, "
    "iterations: 2, rings: 3}}",
    "sim.log_rate=100",
]


@pytest.fixture(scope="module")
def resting(tmp_path_factory):
    out = tmp_path_factory.mktemp("scm_rest")
    cfg = load_config(
        "configs/sidewinding_scm.yaml", SMALL + ["sim.duration=1.5", "gait.t_settle=10.0"]
    )
    summary = simulate(cfg, str(out))
    with np.load(out / "rollout.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return out, summary, arrays


def test_robot_rests_on_soil(resting):
    """Lying still on seed sand: the soil carries the weight (Σ normal force = m·g within 1 %),
    every link is supported, the sinkage is a few millimetres to centimetres, and no link's
    footprint left its window or the grid."""
    _, summary, a = resting
    fn = a["normal_force"][-20:].sum(axis=1)
    np.testing.assert_allclose(fn, 6.0 * 9.81, rtol=0.01)
    assert np.all(a["in_contact"][-20:] == 1)
    assert summary["ground_diagnostics"] == {"scm_overflow": 0, "scm_off_grid": 0, "scm_crowded": 0}
    assert not summary["diverged"]
    s = a["final_max_sinkage"]
    assert 1e-3 < s.max() < 0.04
    # plastic sinkage never exceeds the deepest sinkage reached
    assert np.all(a["final_plastic_sinkage"] <= s + 1e-9)


def test_scm_outputs(resting):
    out, summary, a = resting
    for f in ("rollout.npz", "head.csv", "summary.json", "summary.png", "sinkage.png"):
        assert (out / f).exists(), f
    # summary.json last: its presence marks a complete output folder
    newest = max(out.iterdir(), key=lambda p: p.stat().st_mtime_ns)
    assert newest.name == "summary.json"
    ny, nx = 60, 120
    assert a["final_level"].shape == (ny, nx)
    assert a["snap_pressure"].ndim == 3 and a["snap_pressure"].shape[1:] == (ny, nx)
    assert np.all(np.diff(a["snap_t"]) > 0)
    assert json.loads((out / "summary.json").read_text())["terrain"] == "scm"

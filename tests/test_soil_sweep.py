"""experiments/soil_sweep.py in its quick configuration, shrunk to 2 x 1 x 2 variants, 1 s and a
6-link robot: finite displacement per cycle for every variant, one CSV row per variant in grid
order, the JSON summary written last and its statistics matching the rows. And a sweep flags SCM
worlds whose footprint left the grid.

Both sweeps run a 6-link, 5-joint robot: compile and trace time grow with the number of links
(MJX unrolls the body tree, SCM loops over the bodies) and neither check depends on it."""

import importlib.util
import json
import os

import numpy as np
import pytest

from cobrax.sweep import read_csv

_PATH = os.path.join(os.path.dirname(__file__), "..", "experiments", "soil_sweep.py")
SMALL = ["robot.n_links=6", "robot.length=0.85", "robot.mass=3.0"]


def _module():
    spec = importlib.util.spec_from_file_location("soil_sweep", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_quick_soil_sweep_writes_one_row_per_variant(tmp_path):
    ss = _module()
    grid = {ss.AMP: [15.0, 30.0], ss.KPHI: [5e4], ss.PHI: [22.0, 34.0]}
    res = ss.soil_sweep(
        quick=True, out=str(tmp_path), grid=grid, sets=SMALL + ["sim.duration=1.0"], progress=False,
        command="test",
    )  # fmt: skip
    rows = res["rows"]
    assert len(rows) == 4
    d = np.array([r["displacement_per_cycle"] for r in rows], float)
    assert np.all(np.isfinite(d)) and np.all(d > 0), d
    assert not any(r["diverged"] for r in rows), [r["divergence_reason"] for r in rows]
    assert all(np.isfinite(r["max_penetration"]) and r["max_penetration"] > 0 for r in rows)
    csv_rows = read_csv(tmp_path / "soil_sweep.csv")
    assert [r["variant"] for r in csv_rows] == [0, 1, 2, 3]
    np.testing.assert_allclose([r[ss.AMP] for r in csv_rows], [15, 15, 30, 30])
    np.testing.assert_allclose([r[ss.PHI] for r in csv_rows], [22, 34, 22, 34])
    np.testing.assert_allclose([r["displacement_per_cycle"] for r in csv_rows], d, rtol=1e-6)
    for f in ("soil_sweep.png", "soil_sweep_sinkage.png"):
        assert (tmp_path / f).stat().st_size > 0
    meta = json.loads((tmp_path / "soil_sweep.json").read_text())
    assert meta["n_variants"] == 4 and meta["grid_shape"] == [2, 1, 2]
    assert meta["metrics"]["displacement_per_cycle"]["max"] == float(d.max())
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")]


def test_sweep_flags_worlds_off_the_scm_grid():
    """The robot (head at x = 0, tail at x ≈ 0.8 m) on a grid ending at x = 0.6 m: its tail links
    are off the grid, so every world is flagged by the SCM counters (``run_sweep`` reads
    ``SCMGround.counters`` of the final state) even though nothing blows up."""
    from cobrax.config import load_config
    from cobrax.simulate import make_simulation
    from cobrax.sweep import run_sweep

    sets = SMALL + ["sim.duration=0.2", "sim.log_rate=50", "gait.t_settle=0.1", "gait.t_ramp=0.1",
            "terrain.scm={soil: seed_sand, size: [1.2, 0.8], center: [0.0, 0.0], spacing: 0.04, "
            "window: 8, bulldozing: {enabled: false}}"]  # fmt: skip
    sim = make_simulation(load_config("configs/sidewinding_scm.yaml", sets))
    rows = run_sweep(sim, {"ground.soil.phi_deg": [22.0, 34.0]}, progress=False)
    assert all(r["diverged"] for r in rows)
    assert all("scm_off_grid" in r["divergence_reason"] for r in rows), rows[0]
    assert all(np.isfinite(r["net_displacement_xy"]) for r in rows)

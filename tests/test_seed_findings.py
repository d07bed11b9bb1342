"""The seed thesis' sidewinding findings (SPEC §7) asserted as inequalities on quick runs:
Gait 1 (40°/20°, 0.4 Hz) and Gait 2 (60°/30°, 0.3 Hz), 0.5 s settle + 0.5 s ramp + 6 s, on the
seed's rigid law and on SCM seed sand with bulldozing (3 × 2.4 m grid at 2 cm). No numbers
from the thesis are hard-coded; only the orderings it reports."""

import jax
import numpy as np
import pytest

from cobrax.batch import batched_rollout, make_batch
from cobrax.config import load_config
from cobrax.simulate import make_simulation
from cobrax.summary import summarize

COMMON = ["sim.duration=7.0", "sim.log_rate=100", "gait.t_settle=0.5", "gait.t_ramp=0.5"]
SCM = [
    "terrain.scm={soil: seed_sand, size: [3.0, 2.4], center: [0.85, 0.6], spacing: 0.02, "
    "window: 16, bulldozing: {enabled: true, erosion_angle: 25.0, flow_factor: 1.0, "
    "iterations: 2, rings: 3}}"
]
GAITS = {
    "gait.amp_pitch": np.deg2rad([40.0, 60.0]),
    "gait.amp_yaw": np.deg2rad([20.0, 30.0]),
    "gait.freq": np.array([0.4, 0.3]),
}
FREQ = [0.4, 0.3]


def _run(config, extra):
    s = make_simulation(load_config(config, COMMON + extra))
    p, axes = make_batch(s.params, GAITS)
    final, log = jax.jit(lambda p: batched_rollout(s.sim, p, axes, s.qpos0))(p)
    log = jax.tree.map(np.asarray, log)
    out = []
    for i, f in enumerate(FREQ):
        li = jax.tree.map(lambda x, i=i: x[i], log)
        sm = summarize(li, t_start=1.0, freq=f)
        sm["links_in_contact"] = float(li.in_contact[li.t >= 1.0].sum(1).mean())
        out.append(sm)
    return out, final


@pytest.fixture(scope="module")
def runs():
    rigid, _ = _run("configs/sidewinding_rigid.yaml", [])
    scm, final = _run("configs/sidewinding_scm.yaml", SCM)
    return rigid, scm, jax.tree.map(np.asarray, final.ground)


def test_r1_rigid_moves_in_a_stable_direction(runs):
    rigid, _, _ = runs
    for r in rigid:
        assert not r["diverged"]
        assert r["displacement_per_cycle"] > 0.1


def test_r2_scm_shorter_per_cycle_same_direction(runs):
    rigid, scm, _ = runs
    for r, s in zip(rigid, scm):
        assert not s["diverged"]
        assert s["displacement_per_cycle"] < r["displacement_per_cycle"]
        assert abs(s["heading_deg"] - r["heading_deg"]) < 20.0


def test_r3_contact_broader_and_longer_on_scm(runs):
    rigid, scm, _ = runs
    for r, s in zip(rigid, scm):
        assert np.mean(s["contact_duty_factor"]) > np.mean(r["contact_duty_factor"])
        assert s["links_in_contact"] > r["links_in_contact"]


def test_r4_peak_normal_force_lower_on_scm(runs):
    rigid, scm, _ = runs
    for r, s in zip(rigid, scm):
        assert max(s["peak_normal_force"]) < max(r["peak_normal_force"])


def test_r5_permanent_trench_berms_and_gait2_deeper(runs):
    _, _, g = runs
    K = 2.5e6  # seed sand's elastic K (> K_phi, so not clamped)
    deepest = g.sp + g.sy / K  # (2, ny, nx)
    permanent = g.level0 - g.level
    for i in range(2):
        assert permanent[i].max() > 5e-3  # depressions remain after the robot has passed
        assert g.level[i].max() > 0.0  # bulldozed material stands above the original surface
    assert deepest[1].max() > deepest[0].max()  # Gait 2 sinks deeper than Gait 1
    assert permanent[1][g.sy[1] > 0].mean() > permanent[0][g.sy[0] > 0].mean()

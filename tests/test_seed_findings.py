"""The seed thesis' sidewinding findings (docs/model.md §7) asserted as inequalities on quick runs:
Gait 1 (40°/20°, 0.4 Hz) and Gait 2 (60°/30°, 0.3 Hz), 0.5 s settle + 0.5 s ramp + 6 s, on the
seed's rigid law and on SCM seed sand with bulldozing (3 × 2.4 m grid at 2 cm). No numbers
from the thesis are hard-coded; only the orderings it reports.

The rigid run also serves the rigid whole-robot checks that used to have their own run in
test_rollout.py (static equilibrium while lying flat, R1 over 3 full Gait 1 cycles against the
zero-amplitude noise floor): one batch of 3 worlds (Gait 1, Gait 2, zero amplitude) over 8.52 s,
one compile of the 12-link rigid program instead of two. The findings read its first 7 s, the
samples a 7 s run logs (the trajectory up to 7 s does not depend on the duration)."""

import jax
import numpy as np
import pytest

from cobrax.batch import batched_rollout, make_batch
from cobrax.config import load_config
from cobrax.simulate import make_simulation
from cobrax.summary import summarize

COMMON = ["sim.duration=7.0", "sim.log_rate=100", "gait.t_settle=0.5", "gait.t_ramp=0.5"]
FINDINGS_LOG = 700  # samples of the 7 s findings window at 100 Hz
RIGID_DURATION = 8.52  # 0.5 s settle + 0.5 s ramp + 3 full Gait 1 cycles (0.4 Hz) + 2 samples
SCM = [
    "terrain.scm={soil: seed_sand, size: [3.0, 2.4], center: [0.85, 0.6], spacing: 0.02, "
    "window: auto, bulldozing: {enabled: true, erosion_angle: 25.0, flow_factor: 1.0, "
    "iterations: 2, rings: 3}}"
]
GAITS = {
    "gait.amp_pitch": np.deg2rad([40.0, 60.0]),
    "gait.amp_yaw": np.deg2rad([20.0, 30.0]),
    "gait.freq": np.array([0.4, 0.3]),
}
FREQ = [0.4, 0.3]
RIGID_GAITS = {  # Gait 1, Gait 2, and Gait 1's frequency at zero amplitude (the noise floor)
    "gait.amp_pitch": np.deg2rad([40.0, 60.0, 0.0]),
    "gait.amp_yaw": np.deg2rad([20.0, 30.0, 0.0]),
    "gait.freq": np.array([0.4, 0.3, 0.4]),
}

# the seed's findings at their test size: `pytest -m slow` (README, "Tests")
# and run-bound: 8.5 s rigid and 7 s SCM rollouts, 71 s optimised against 224 s at level 0
pytestmark = [pytest.mark.slow, pytest.mark.run_bound]


def _run(config, extra, gaits=GAITS):
    s = make_simulation(load_config(config, COMMON + extra))
    p, axes = make_batch(s.params, gaits)
    final, log = jax.jit(lambda p: batched_rollout(s.model, p, axes, s.qpos0))(p)
    log = jax.tree.map(np.asarray, log)
    return s, final, log


def _summaries(log):
    """Per-gait findings metrics over the first 7 s (worlds 0 and 1 are Gait 1 and Gait 2)."""
    out = []
    for i, f in enumerate(FREQ):
        li = jax.tree.map(lambda x, i=i: x[i, :FINDINGS_LOG], log)
        sm = summarize(li, t_start=1.0, freq=f)
        sm["links_in_contact"] = float(li.in_contact[li.t >= 1.0].sum(1).mean())
        out.append(sm)
    return out


@pytest.fixture(scope="module")
def rigid_run():
    """The rigid batch of RIGID_GAITS over 8.52 s, logged at 100 Hz: (simulation, NumPy log)."""
    s, _, log = _run(
        "configs/sidewinding_rigid.yaml", [f"sim.duration={RIGID_DURATION}"], RIGID_GAITS
    )
    assert log.t.shape == (3, 852)
    np.testing.assert_allclose(log.t[0, :FINDINGS_LOG], np.arange(FINDINGS_LOG) / 100, atol=1e-3)
    return s, log


@pytest.fixture(scope="module")
def runs(rigid_run):
    _, final, scm_log = _run("configs/sidewinding_scm.yaml", SCM)
    assert scm_log.t.shape[1] == FINDINGS_LOG
    return _summaries(rigid_run[1]), _summaries(scm_log), jax.tree.map(np.asarray, final.ground)


def test_static_equilibrium_rigid(rigid_run):
    """Lying flat and still: normal forces sum to m·g within 1 % (docs/model.md §7)."""
    s, log = rigid_run
    t = log.t[0]
    sel = (t > 0.3) & (t < 0.5)
    total = log.normal_force[0, sel].sum(axis=1)
    np.testing.assert_allclose(total, 6.0 * 9.81, rtol=0.01)
    # all 12 links in contact while lying flat
    assert np.all(log.in_contact[0, sel] == 1)


def test_sidewinding_rigid_consistent_direction(rigid_run):
    """Seed finding R1 over 3 full Gait 1 cycles: a stable direction, net displacement far above
    the noise floor (the zero-amplitude world)."""
    s, log = rigid_run
    t = log.t[0]
    com = log.com
    f = 0.4
    starts = [np.searchsorted(t, 1.0 + c / f) for c in range(4)]
    steps = np.array([com[0, starts[c + 1], :2] - com[0, starts[c], :2] for c in range(3)])
    net = com[0, starts[-1], :2] - com[0, starts[0], :2]
    noise = np.linalg.norm(com[2, -1, :2] - com[2, starts[0], :2])
    assert np.linalg.norm(net) > 0.3  # > 0.1 m per cycle
    assert np.linalg.norm(net) > 100 * max(noise, 1e-6)
    unit = net / np.linalg.norm(net)
    cosines = steps @ unit / np.linalg.norm(steps, axis=1)
    assert np.all(cosines > np.cos(np.deg2rad(20))), cosines
    # sidewinding moves sideways: mostly perpendicular to the initial body axis (x)
    assert abs(unit[1]) > 0.8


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

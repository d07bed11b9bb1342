"""Calibration against synthetic recordings on the compliant ground (SPEC §8).

One problem structure (12-link robot, 1.4 s at dt 2 ms, gait from 0.2 s, log 50 Hz, 2 starts,
parameters mu, k_t, eps_v) is compiled once for the module; every fit reuses it. float64: the
recovery and resume comparisons are tight. eps_v (the slip-velocity floor, 1 mm/s) has no effect
in this motion (no contact slides slower than it), so it must be reported unidentifiable.
"""

import os

import jax
import numpy as np
import pytest

import cobrax  # noqa: F401
from cobrax.calibrate import calibrate, prepare_target
from cobrax.config import load_config
from cobrax.recording import RecordingError, Trajectory, synthesize, write_tum
from cobrax.simulate import make_simulation

CFG = os.path.join(os.path.dirname(__file__), "..", "configs", "sidewinding_compliant.yaml")
BASE = [
    "sim.duration=1.4",
    "sim.dt=2e-3",
    "sim.log_rate=50",
    "gait.t_settle=0.2",
    "gait.t_ramp=0.2",
    "gait.freq=1.0",
    "sim.dtype=float64",
]
TRUTH = {"mu": 0.6, "k_t": 3000.0}
NAMES = "mu,k_t,eps_v"


@pytest.fixture(scope="module")
def problem():
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    sim = make_simulation(load_config(CFG, BASE))
    rollout = jax.jit(lambda p: sim.sim.rollout(p, sim.sim.init(p, sim.qpos0))[1])
    g = sim.params.ground._replace(mu=np.float64(TRUTH["mu"]), k_t=np.float64(TRUTH["k_t"]))
    log = jax.tree.map(np.asarray, rollout(sim.params._replace(ground=g)))

    def recording(noise, seed):
        # at the log rate and on the log times: the noise-free recording is exact
        return synthesize(
            log.t, log.xpos[:, 0], log.xquat[:, 0], rate_hz=50.0, noise_sigma=noise, seed=seed
        )

    yield sim, recording
    jax.config.update("jax_enable_x64", old)


def _fit(sim, rec, **kw):
    kw.setdefault("optimizer", "lm")
    kw.setdefault("steps", 6)
    # start in the basin: k_t's loss valley is shallow and not convex over a factor 3 (a
    # multi-start from the nominal 5e3 stalled at 4.3e3 within 6 iterations)
    kw.setdefault("init_ranges", {"mu": (0.5, 0.7), "k_t": (2500.0, 3600.0)})
    kw.setdefault("include_nominal", False)
    return calibrate([prepare_target(sim, rec)], NAMES, starts=2, seed=0, progress=False, **kw)


def test_noise_free_recovery_and_unidentifiable_flag(problem, tmp_path):
    sim, recording = problem
    res = _fit(sim, recording(0.0, 1), out_dir=str(tmp_path))
    est = res.as_dict()
    for k, v in TRUTH.items():
        assert abs(est[k] / v - 1) < 0.05, (k, est[k], v)
        assert res.identifiable[res.names.index(k)]
    j = res.names.index("eps_v")
    assert not res.identifiable[j]
    assert not np.isfinite(res.sigma_log[j]) or res.sigma_log[j] > 1.0
    rep = res.report
    assert "eps_v" in rep["identifiability"]["unidentifiable_parameters"]
    assert any(
        "eps_v" in d["combination"] for d in rep["identifiability"]["unidentifiable_directions"]
    )
    assert os.path.isfile(tmp_path / "calibration.json") and os.path.isfile(tmp_path / "fit.png")
    assert len(rep["final_losses"]) == 2 and len(rep["loss_history"]) == 6


def test_noisy_truth_inside_two_sigma(problem):
    sim, recording = problem
    res = _fit(sim, recording(0.002, 7))
    for k, v in TRUTH.items():
        lo, hi = res.interval[res.names.index(k)]
        assert lo < v < hi, (k, lo, v, hi)
        assert hi / lo < 1.5  # an informative interval, not a vacuous one
    assert res.report["uncertainty"]["sigma2_m2"] == pytest.approx(0.002**2, rel=0.3)


def test_resume_equals_uninterrupted(problem, tmp_path):
    sim, recording = problem
    rec = recording(0.0, 3)
    kw = dict(optimizer="adam", lr=0.05, steps=3, checkpoint_every=1, plot=False)
    full = _fit(sim, rec, out_dir=str(tmp_path / "a"), **kw)
    assert _fit(sim, rec, out_dir=str(tmp_path / "b"), max_steps_this_run=2, **kw) is None
    assert not os.path.exists(tmp_path / "b" / "calibration.json")
    with pytest.raises(ValueError, match="resume"):
        _fit(sim, rec, out_dir=str(tmp_path / "b"), **kw)
    resumed = _fit(sim, rec, out_dir=str(tmp_path / "b"), resume=True, **kw)
    np.testing.assert_array_equal(resumed.theta_starts, full.theta_starts)
    np.testing.assert_array_equal(resumed.history, full.history)


def _bad_tum(path, text):
    path.write_text(text)
    return str(path)


def test_bad_recordings_rejected_and_nothing_written(problem, tmp_path):
    sim, recording = problem
    good = recording(0.0, 1)
    out = tmp_path / "out"
    t = good.t
    jumpy = good.pos.copy()
    jumpy[len(t) // 2 :, 0] += 0.5  # VIO relocalisation jump
    short = Trajectory(t[:3], good.pos[:3], good.quat_wxyz[:3])
    later = Trajectory(t + 100.0, good.pos, good.quat_wxyz)
    nan_file = _bad_tum(tmp_path / "nan.tum", "0 0 0 0 0 0 0 1\n0.1 nan 0 0 0 0 0 1\n")
    dup_file = _bad_tum(tmp_path / "dup.tum", "0 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n")
    write_tum(tmp_path / "ok.tum", good)
    cases = [
        (Trajectory(t, jumpy, good.quat_wxyz), RecordingError, "quality check.*position jump"),
        (short, RecordingError, "samples"),
        (later, RecordingError, "samples"),
        (nan_file, RecordingError, "line 2"),
        (dup_file, RecordingError, "line 2"),
        (str(tmp_path / "missing.tum"), RecordingError, "not found"),
    ]
    for rec, exc, msg in cases:
        with pytest.raises(exc, match=msg):
            calibrate([(sim, rec)], NAMES, out_dir=str(out), progress=False)
        assert not out.exists()
    for names, msg in (("mu,kphi", "does not exist"), ("mu,bogus", "unknown parameter")):
        with pytest.raises(ValueError, match=msg):
            calibrate([(sim, str(tmp_path / "ok.tum"))], names, out_dir=str(out))
        assert not out.exists()

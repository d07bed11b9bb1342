"""Sweeps: grid/random specs, chunking with a padded last chunk, divergence flagged per variant,
4-device sharding equal to one device, CLI input errors (exit 2, nothing written)."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from cobrax.cli import main
from cobrax.config import ConfigError, load_config
from cobrax.simulate import make_simulation
from cobrax.sweep import (
    CPU_CHUNK,
    METRICS,
    NUMERIC_METRICS,
    choose_chunk,
    make_spec,
    per_world_bytes,
    read_csv,
    run_sweep,
)

CFG = "configs/sidewinding_rigid.yaml"
# The compiled sweeps run a 6-link, 5-joint robot: compile time grows with the number of links
# (MJX unrolls the body tree) and the sweep machinery does not depend on it.
SMALL = ["robot.n_links=6", "robot.length=0.85", "robot.mass=3.0"]
SETS = SMALL + [
    "sim.duration=0.4",
    "sim.log_rate=50",
    "gait.t_settle=0.0",
    "gait.t_ramp=0.1",
    "output.plot=false",
]
# The same world in batches of different sizes (or one per device) runs code XLA vectorised
# differently, so float32 rounding differs (observed up to ~3e-7 relative on positions). Positions
# (m) and forces (N): rtol 1e-4, atol 1e-5. heading_deg is atan2 of a few-cm displacement, so a
# 1e-6 m position difference moves it by ~1e-3 deg (observed 1e-4 deg): atol 2e-3 deg.
RTOL, ATOL = 1e-4, 1e-5
ATOL_OF = {"heading_deg": 2e-3}


@pytest.fixture(scope="module")
def simulation():
    """One Simulation for the in-process sweeps, so they share compiled programs."""
    return make_simulation(load_config(CFG, SETS))


def _same_metrics(a, b, exact=False):
    for k in NUMERIC_METRICS:
        x, y = a[k], b[k]
        if x is None or y is None:
            assert x is None and y is None, k
        elif exact:
            assert x == y, (k, x, y)
        else:
            np.testing.assert_allclose(x, y, rtol=RTOL, atol=ATOL_OF.get(k, ATOL), err_msg=k)
    assert a["diverged"] == b["diverged"]


def test_spec_grid_random_and_product():
    s = make_spec(["amp_yaw_deg=10,20,30", "ground.mu_s=0.3:0.6:2"], [], None, 0)
    v = s.variations()
    assert list(v) == ["amp_yaw_deg", "ground.mu_s"]
    np.testing.assert_allclose(v["amp_yaw_deg"], [10, 10, 20, 20, 30, 30])
    np.testing.assert_allclose(v["ground.mu_s"], [0.3, 0.6] * 3)
    r = make_spec([], ["ground.mu_s=0.2:0.8"], 5, 3).variations()["ground.mu_s"]
    assert r.shape == (5,) and np.all((r >= 0.2) & (r <= 0.8))
    np.testing.assert_array_equal(
        r, make_spec([], ["ground.mu_s=0.2:0.8"], 5, 3).variations()["ground.mu_s"]
    )
    both = make_spec(["freq=0.3,0.4"], ["ground.mu_s=0.2:0.8"], 5, 3).variations()
    np.testing.assert_allclose(both["freq"], [0.3] * 5 + [0.4] * 5)
    np.testing.assert_array_equal(both["ground.mu_s"], np.tile(r, 2))  # same draws per point


def test_divergent_variant_flagged_others_unchanged(simulation):
    """An absurd rigid stiffness (k = 1e30 N/m: float32 overflow, NaN state by t = 0.02 s) blows
    one world up. It is flagged, and the other worlds of its chunk equal, bit for bit, those of a
    sweep without it (same compiled program: the 3 good variants padded to the chunk of 4)."""
    good = [5e3, 1e4, 2e4]
    bad = run_sweep(simulation, {"ground.k": [good[0], 1e30, *good[1:]]}, chunk=4, progress=False)
    ref = run_sweep(simulation, {"ground.k": good}, chunk=4, progress=False)
    assert bad[1]["diverged"] and bad[1]["divergence_reason"], bad[1]
    assert [r["variant"] for r in bad] == [0, 1, 2, 3]
    for a, b in zip([bad[0], bad[2], bad[3]], ref):
        assert not a["diverged"]
        _same_metrics(a, b, exact=True)


def test_padded_last_chunk_equals_one_chunk(simulation, tmp_path):
    """3 variants in chunks of 2 (the last one padded) = one chunk of 4 (the program compiled for
    the test above: same simulation, same varied leaf, same chunk)."""
    vals = {"ground.k": [6e3, 1.2e4, 3e4]}
    chunked = run_sweep(simulation, vals, chunk=2, out_dir=str(tmp_path), progress=False)
    whole = run_sweep(simulation, vals, chunk=4, progress=False)
    assert len(chunked) == len(whole) == 3
    for a, b in zip(chunked, whole):
        assert a["ground.k"] == b["ground.k"]
        _same_metrics(a, b)
    meta = json.loads((tmp_path / "sweep.json").read_text())
    assert meta["chunking"]["chunk"] == 2
    assert meta["chunking"]["n_chunks"] == 2
    assert meta["chunking"]["padded_rows"] == 1
    assert meta["traces"] <= 1  # one compiled program for both chunks
    assert len(read_csv(str(tmp_path / "sweep.csv"))) == 3
    assert (tmp_path / "sweep.png").stat().st_size > 1000


def test_cli_sweep_4_devices_equals_single_device(simulation, tmp_path):
    """The CLI end to end in a process with 4 host devices (XLA_FLAGS must be set before JAX
    starts): a 2 x 2 grid sharded one world per device equals the in-process 1-device run; the
    per-variant gait frequency (alias ``freq``) reaches the rollout and the per-cycle metrics."""
    out = tmp_path / "sweep"
    flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "", os.environ["XLA_FLAGS"])
    env = dict(os.environ, XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count=4".strip())
    cmd = [sys.executable, "-m", "cobrax.cli", "sweep", CFG, "--grid", "amp_yaw_deg=10,30"]
    cmd += ["--grid", "freq=0.4,0.8", "--chunk", "4", "--quiet", "--out", str(out)]
    for s in SETS:
        cmd += ["--set", s]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["n_devices"] == 4 and len(meta["devices"]) == 4
    assert meta["chunking"]["chunk"] == 4 and meta["chunking"]["n_chunks"] == 1
    header = (out / "sweep.csv").read_text().splitlines()[0].split(",")
    assert header == ["variant", "amp_yaw_deg", "freq", *METRICS]
    rows = read_csv(str(out / "sweep.csv"))
    assert len(rows) == 4
    assert [(r["amp_yaw_deg"], r["freq"]) for r in rows] == [
        (10.0, 0.4),
        (10.0, 0.8),
        (30.0, 0.4),
        (30.0, 0.8),
    ]
    np.testing.assert_allclose(rows[1]["gait_cycles"], 2 * rows[0]["gait_cycles"], rtol=1e-6)
    assert rows[0]["net_dx"] != rows[1]["net_dx"]  # the frequency changed the gait
    assert (out / "sweep.png").stat().st_size > 1000
    spec = make_spec(["amp_yaw_deg=10,30", "freq=0.4,0.8"], [], None, 0)
    local = run_sweep(simulation, spec.variations(), chunk=4, progress=False)
    for a, b in zip(rows, local):
        assert not a["diverged"]
        _same_metrics(a, b)
    assert abs(local[0]["displacement_per_cycle"]) > 0  # the gait moved the robot


@pytest.mark.parametrize(
    "args, message",
    [
        (["--grid", "gait.amp_yawz=1,2"], "valid names: amp_yaw_deg"),
        (["--grid", "amp_yaw_deg"], "expected name=values"),
        (["--grid", "amp_yaw_deg=10,abc"], "is not a number"),
        (["--grid", "amp_yaw_deg=10:20"], "lo:hi:num"),
        (["--random", "ground.mu_s=0.6:0.3"], "need lo < hi"),
        (["--random", "ground.mu_s=0.3"], "expected name=lo:hi"),
        (["--random", "ground.mu_s=0.2:0.4", "--n", "0"], "--n: must be"),
        (["--grid", "ground.mu_s=0.3", "--random", "ground.mu_s=0.2:0.4"], "both"),
        (["--grid", "freq=0.3", "--grid", "gait.freq=0.4"], "already varied"),
        (["--grid", "ground.mu_s=0.3", "--plot-metric", "speed"], "--plot-metric"),
        (["--grid", "ground.mu_s=0.3", "--chunk", "0"], "--chunk"),
        (["--grid", "ground.mu_s=0.3", "--set", "robot.mass=0"], "robot.mass"),
        ([], "at least one --grid or --random"),
    ],
)
def test_cli_bad_input_exits_2_writes_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "sweep"
    rc = main(["sweep", CFG, *args, "--out", str(out)])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_api_unknown_name_lists_valid(simulation):
    with pytest.raises(ConfigError, match=r"valid names: .*ground\.mu_s"):
        run_sweep(simulation, {"ground.mu": [0.3]}, progress=False)


def test_registry_names_are_sweep_names(simulation):
    """The calibration registry's names address the same leaves in a sweep (robot and ground)."""
    from cobrax.sweep import resolve_name, valid_names

    p = simulation.params
    assert resolve_name(p, "mass") == ("robot.mass", 1.0)
    assert resolve_name(p, "kp") == ("robot.kp", 1.0)
    assert resolve_name(p, "mu_s") == ("ground.mu_s", 1.0)
    assert "joint_damping (= robot.joint_damping)" in valid_names(p)


def test_chunk_choice(simulation):
    """Explicit chunks are kept (rounded up to the device count); the default is sized to a
    device's memory from the per-world bytes (jax.eval_shape), or CPU_CHUNK when unknown."""
    assert choose_chunk(3, 1, 4) == (4, "option")
    assert choose_chunk(10, 4, 5) == (8, "option")
    assert choose_chunk(1000, 1, None) == (CPU_CHUNK, "default")
    assert choose_chunk(5, 4, None) == (8, "default")
    s = simulation
    world = per_world_bytes(s.model, s.params, s.qpos0)
    n_log, nlink = s.model.n_log, s.robot.cfg.n_links
    assert world > n_log * nlink * 6 * 4  # at least the logged wrenches
    c, src = choose_chunk(10**6, 4, None, world, 80e9)
    assert src == "memory estimate" and c % 4 == 0 and 4 <= c <= 8192
    c_small, _ = choose_chunk(10**6, 4, None, world, 80e6)
    assert c_small < c


def test_summarize_flags_a_chattering_world(simulation):
    """A world whose link forces stay finite but far exceed the robot's weight (a chattering
    robot) is flagged by the force bound, with the time and what to check; below the bound, and
    with no bound given, it is not."""
    from types import SimpleNamespace

    from cobrax.summary import summarize

    n, links = 50, 12
    t = np.arange(n) * 0.02
    peak = np.full((n, links), 20.0)
    peak[30, 4] = 900.0
    log = SimpleNamespace(
        t=t,
        xpos=np.zeros((n, links, 3)),
        normal_force=np.full((n, links), 5.0),
        peak_normal=peak,
        in_contact=np.ones((n, links)),
        penetration=np.zeros((n, links)),
        com=np.zeros((n, 3)),
    )
    s = summarize(log, t_start=0.0, freq=None, force_bound=300.0)
    assert s["diverged"] and "900 N > 300 N at t = 0.600 s" in s["divergence_reason"]
    assert "chatters" in s["divergence_reason"]
    assert not summarize(log, t_start=0.0, freq=None, force_bound=1000.0)["diverged"]
    assert not summarize(log, t_start=0.0, freq=None)["diverged"]
    from cobrax.simulate import force_bound, robot_weight

    full = make_simulation(load_config(CFG, SETS[len(SMALL) :]))  # the config's robot
    assert robot_weight(full) == pytest.approx(6.0 * 9.81, rel=0.02)  # docs/model.md §1: 6 kg robot
    assert force_bound(full) == pytest.approx(5 * robot_weight(full))
    assert robot_weight(simulation) == pytest.approx(3.0 * 9.81, rel=0.02)  # the 6-link one

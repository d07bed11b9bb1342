"""Observations beyond the head trajectory (cobrax.observations, docs/calibration.md §10): file
round trips and refusals, each residual block against NumPy on a rollout's log, and the
identifiability they add on SCM.

Problem: a 4-link robot (links link0..link3, joints j0..j2) on seed sand, a 2 m x 1 m grid at
4 cm without bulldozing, Gait 1 at 1 Hz for 1 s at dt 2 ms, log 50 Hz, float64; parameters kphi
and n. One rollout program (the truth's log, reused by make-recording) and one secant-Jacobian
program (2P + 1 rollouts) are compiled for the module.
"""

import json
import os
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cobrax.calibrate.programs as cprog
from cobrax import observations as ob
from cobrax import rollout as ro
from cobrax.align import align
from cobrax.calibrate import identifiability
from cobrax.calibrate.targets import (
    as_targets,
    check_sigmas,
    prepare,
    prepare_scan_target,
)
from cobrax.calibrate_cli import parse_recorded
from cobrax.config import load_config
from cobrax.recording import RecordingError, read_mocap_csv, synthesize
from cobrax.reparam import resolve
from cobrax.simulate import make_simulation

CFG = os.path.join(os.path.dirname(__file__), "..", "configs", "sidewinding_scm.yaml")
SMALL = [
    "terrain.scm={soil: seed_sand, size: [2.0, 1.0], center: [0.85, 0.0], spacing: 0.04, "
    "window: auto, bulldozing: {enabled: false}}",
    "robot.n_links=4",
    "robot.length=0.6",
    "robot.mass=2.0",
    "sim.log_rate=50",
    "sim.duration=1.0",
    "sim.dt=2e-3",
    "gait.t_settle=0.2",
    "gait.t_ramp=0.2",
    "gait.freq=1.0",
    "sim.dtype=float64",
]
NAMES = "kphi,n"
SIG_HEAD, SIG_LINK, SIG_SCAN = 1e-2, 1e-3, 1e-3  # head: VIO-like; links: mocap


@pytest.fixture(scope="module")
def world(x64, tmp_path_factory):
    sim = make_simulation(load_config(CFG, SMALL))
    pset = resolve(NAMES, sim.params)
    u = pset.to_raw(pset.get(sim.params))[None]
    m = sim.model
    p = pset.apply(sim.params, pset.to_physical(jnp.asarray(u[0])))  # as the fit's program
    final, log = ro.rollout_jit(m, p, ro.init(m, p, sim.qpos0))
    log = jax.tree.map(lambda a: np.asarray(a, np.float64), log)
    level = np.asarray(final.ground.level, np.float64)
    g = m.ground
    xs, ys = g.x0 + g.spacing * np.arange(g.nx), g.y0 + g.spacing * np.arange(g.ny)
    d = tmp_path_factory.mktemp("obs")
    head = synthesize(log.t, log.xpos[:, 0], log.xquat[:, 0], rate_hz=30.0,
                      noise_sigma=SIG_HEAD, seed=1)  # fmt: skip
    links = ob.synthesize_link_poses(log.t, log.xpos, log.xquat, [1, 3], rate_hz=40.0,
                                     noise_sigma=SIG_LINK, seed=2)  # fmt: skip
    servo = ob.synthesize_servo_log(log.t, log.q, log.torque, rate_hz=25.0, seed=3,
                                    torque_constant=sim.cfg.robot.torque_constant)  # fmt: skip
    # the scan covers part of the grid, on its own (finer) nodes
    sx, sy = np.linspace(0.1, 1.5, 57), np.linspace(-0.3, 0.3, 25)
    zs, _ = ob.scan_on_grid(ob.TerrainScan(xs, ys, level), sx, sy)
    scan = ob.synthesize_scan(sx, sy, zs, noise_sigma=SIG_SCAN, seed=4)
    ob.write_link_poses(d / "links.csv", links)
    ob.write_servo_log(d / "servo.csv", servo)
    ob.write_scan(d / "scan.npz", scan)
    targets = as_targets([
        prepare("head", sim, head, sigma=SIG_HEAD),
        prepare("links", sim, str(d / "links.csv")),
        prepare("servo", sim, str(d / "servo.csv")),
        prepare("scan", sim, str(d / "scan.npz")),
    ])  # fmt: skip
    data = cprog.target_data(targets, jnp.float64, check_sigmas(targets))
    _, jac, _ = cprog.compiled_programs(targets, pset, "yaw", (0, 1, 2), "forward", "secant")
    r, J, flags = (np.asarray(a, np.float64) for a in jac(jnp.asarray(u), data, jnp.asarray(0.05)))
    return types.SimpleNamespace(
        sim=sim, log=log, level=level, final=final, targets=targets, pset=pset, u=u[0], r=r[0],
        J=J[0], flags=flags[0], dir=d, head=head, links=links, servo=servo, scan=scan,
    )  # fmt: skip


# --------------------------------------------------------------------------- files


def test_round_trips(world, tmp_path):
    a = ob.read_link_poses(world.dir / "links.csv", n_links=4)
    np.testing.assert_array_equal(a.t, world.links.t)
    np.testing.assert_array_equal(a.link, world.links.link)
    np.testing.assert_allclose(a.pos, world.links.pos, rtol=0, atol=0)
    np.testing.assert_allclose(a.quat_wxyz, world.links.quat_wxyz, atol=1e-15)
    assert a.sigma == SIG_LINK and a.tracked == (1, 3)
    s = ob.read_servo_log(world.dir / "servo.csv", n_links=4)
    for k in ("t", "joint", "q", "current"):
        np.testing.assert_array_equal(getattr(s, k), getattr(world.servo, k))
    assert s.sigma_q == world.servo.sigma_q and s.sigma_current == world.servo.sigma_current
    c = ob.read_scan(world.dir / "scan.npz")
    np.testing.assert_array_equal(c.z, world.scan.z)
    assert c.frame == "world" and c.sigma == SIG_SCAN and c.valid.all()
    # units from the header: mm and ms, mA
    p = tmp_path / "mm.csv"
    p.write_text("# units: mm,ms\nt,link,x,y,z,qw,qx,qy,qz\n0,link0,1,2,3,1,0,0,0\n"
                 "20,link0,4,5,6,1,0,0,0\n")  # fmt: skip
    b = ob.read_link_poses(p)
    np.testing.assert_allclose(b.t, [0.0, 0.02])
    np.testing.assert_allclose(b.pos[1], [4e-3, 5e-3, 6e-3])
    p = tmp_path / "ma.csv"
    p.write_text("# current_unit: mA\n# sigma_A: 2.69\nt,joint,position,current\n"
                 "0,j0,0.1,500\n0.01,j0,0.2,-250\n")  # fmt: skip
    s = ob.read_servo_log(p)
    np.testing.assert_allclose(s.current, [0.5, -0.25])
    assert s.sigma_current == pytest.approx(2.69e-3)


LINKS_HEAD = "t,link,x,y,z,qw,qx,qy,qz\n"
GOOD = "0.00,link0,0,0,0,1,0,0,0\n0.02,link0,0.01,0,0,1,0,0,0\n"


@pytest.mark.parametrize(
    "text, line, field",
    [
        ("t,link,x,y,z,qx,qy,qz,qw\n" + GOOD, 1, "header"),  # wrong columns
        (LINKS_HEAD + GOOD + "0.04,link0,0,0\n", 4, "column count"),
        (LINKS_HEAD + GOOD + "0.04,link0,nan,0,0,1,0,0,0\n", 4, "'x'"),  # NaN
        (LINKS_HEAD + GOOD + "0.04,link0,,0,0,1,0,0,0\n", 4, "'x'"),  # missing
        (LINKS_HEAD + GOOD + "0.04,link12,0,0,0,1,0,0,0\n", 4, "'link'"),  # unknown link
        (LINKS_HEAD + GOOD + "0.01,link0,0,0,0,1,0,0,0\n", 4, "'t'"),  # unsorted time
        (LINKS_HEAD + GOOD + "0.04,link0,0,0,0,2,0,0,0\n", 4, "qw,qx,qy,qz"),
        ("# units: mm\n" + LINKS_HEAD + GOOD, 1, "'units'"),  # header vs argument mismatch
    ],
)
def test_link_poses_refused(tmp_path, text, line, field):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    kw = dict(units="m") if "# units" in text else {}
    with pytest.raises(RecordingError) as e:
        ob.read_link_poses(p, **kw)
    msg = str(e.value)
    assert str(p) in msg and f"line {line}" in msg and field in msg, msg


def test_link_poses_refuse_millimetres(tmp_path):
    p = tmp_path / "mm.csv"
    p.write_text(LINKS_HEAD + "".join(f"{0.02 * i},link2,{30.0 * i},0,0,1,0,0,0\n"
                                      for i in range(5)))  # fmt: skip
    with pytest.raises(RecordingError, match=r"mm.csv \(link link2\).*millimetres"):
        ob.read_link_poses(p)


SERVO_HEAD = "t,joint,position,current\n"


@pytest.mark.parametrize(
    "text, line, field",
    [
        ("t,joint,current,position\n0,j0,0,0\n", 1, "header"),
        (SERVO_HEAD + "0,j0,0.1,0.2\n0.01,j11,0.1,0.2\n", 3, "'joint'"),  # unknown joint
        (SERVO_HEAD + "0,j0,0.1,inf\n0.01,j0,0.1,0.2\n", 2, "'current'"),
        (SERVO_HEAD + "0,j0,0.1,0.2\n0,j0,0.1,0.2\n", 3, "'t'"),  # duplicate time
        (SERVO_HEAD + "0,j0,0.1,0.2\n0.01,j0,45.0,0.2\n", 3, "'position'"),  # degrees
        (SERVO_HEAD + "0,j0,0.1,350\n0.01,j0,0.1,0.2\n", 2, "'current'"),  # mA
        ("# current_unit: uA\n" + SERVO_HEAD + "0,j0,0.1,0.2\n", 1, "'current_unit'"),
        ("# sigma_A: -1\n" + SERVO_HEAD + "0,j0,0.1,0.2\n", 1, "'sigma_a'"),
    ],
)
def test_servo_log_refused(tmp_path, text, line, field):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(RecordingError) as e:
        ob.read_servo_log(p)
    msg = str(e.value)
    assert str(p) in msg and f"line {line}" in msg and field in msg, msg


@pytest.mark.parametrize(
    "change, where",
    [
        (dict(z=None), "'z' is missing"),
        (dict(z=np.zeros((3, 4))), "'z' has shape (3, 4)"),
        (dict(x=np.array([0.0, 0.2, 0.1])), "'x'[2]"),  # unsorted
        (dict(z=np.where(np.eye(4, 3, dtype=bool), np.nan, 0.0)), "'z'[0, 0] (row 0, column 0)"),
        (dict(frame=np.array("robot")), "'frame'"),
        (dict(sigma=np.array(0.0)), "'sigma'"),
        (dict(z=np.full((4, 3), 0.0) + np.arange(3) * 100.0), "millimetres"),  # unit mismatch
        (dict(extra=np.zeros(2)), "unknown array 'extra'"),
    ],
)
def test_scan_refused(tmp_path, change, where):
    arrays = dict(x=np.array([0.0, 0.1, 0.2]), y=np.array([0.0, 0.1, 0.2, 0.3]),
                  z=np.zeros((4, 3)))  # fmt: skip
    arrays.update(change)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    p = tmp_path / "bad.npz"
    np.savez(p, **arrays)
    with pytest.raises(RecordingError) as e:
        ob.read_scan(p)
    assert str(p) in str(e.value) and where in str(e.value), str(e.value)


def test_scan_refused_off_scm_and_sigmas_required(world):
    rigid = types.SimpleNamespace(cfg=types.SimpleNamespace(
        terrain=types.SimpleNamespace(model="rigid")))  # fmt: skip
    with pytest.raises(ValueError, match=r"scan.npz: a terrain scan needs SCM ground.*'rigid'"):
        prepare_scan_target(rigid, str(world.dir / "scan.npz"))
    head, links = world.targets[0], world.targets[1]
    nosig = type(head)(**{**head.__dict__, "sigma": None})
    with pytest.raises(ValueError, match="not for .'head:"):
        check_sigmas([nosig, links])
    with pytest.raises(ValueError, match="needs the noise sigma"):
        check_sigmas([type(links)(**{**links.__dict__, "sigma": None})])
    assert check_sigmas([nosig]) is False  # the head alone: the residual in metres, as before


def test_recorded_spec_parsing():
    assert parse_recorded("run1.tum") == dict(kind="head", path="run1.tum")
    assert parse_recorded("kind=scan,path=s.npz,sigma=0.002") == dict(
        kind="scan", path="s.npz", sigma=0.002
    )
    sv = parse_recorded("kind=servo,path=a.csv,sigma_q=1e-3,sigma_current=2e-3,weight=2")
    assert sv["sigma_q"] == 1e-3 and sv["weight"] == 2.0
    for bad, msg in (
        ("kind=scan,sigma=1", "path=... is missing"),
        ("kind=imu,path=a", "kind 'imu'"),
        ("kind=head,path=a,sigma=x", "not a number"),
        ("kind=head,path=a,sigma_q=1", "kind=servo only"),
        ("kind=scan,path=a,time_offset=1", "no time"),
        ("kind=head,path=a,bogus=1", "KEY=VALUE"),
    ):
        with pytest.raises(ValueError, match=msg):
            parse_recorded(bad)


# --------------------------------------------------------------------------- residuals


def _interp(a, index, frac, slot):
    f = frac.reshape(frac.shape + (1,) * (a.ndim - 2))
    return a[index, slot] * (1 - f) + a[index + 1, slot] * f


def test_each_residual_matches_numpy_on_the_log(world):
    """The fit's residual at the truth (the secant program's centre point) block by block
    against NumPy on the truth rollout's Log and final SCM level."""
    log, (th, tl, ts, tc) = world.log, world.targets
    ref = []
    s = _interp(log.xpos, th.index, th.frac, np.zeros_like(th.index))
    ref.append((align(s, th.rec_xyz).aligned - th.rec_xyz).ravel() / SIG_HEAD)
    s = _interp(log.xpos, tl.index, tl.frac, tl.link)
    ref.append((align(s, tl.rec_xyz).aligned - tl.rec_xyz).ravel() / SIG_LINK)
    q = _interp(log.q, ts.index, ts.frac, ts.joint)
    tau = _interp(log.torque, ts.index, ts.frac, ts.joint)
    ref.append(np.concatenate([(q - ts.q) / ts.sigma_q, (tau - ts.torque) / ts.sigma_tau]))
    ref.append((world.level.ravel()[tc.nodes] - tc.z) / SIG_SCAN)
    sizes = [b.size for b in ref]
    assert sizes == [t.n_resid(3) for t in world.targets]
    got = np.split(world.r, np.cumsum(sizes)[:-1])
    # the blocks (cobrax.calibrate.programs.block_residual) on the same Log: rounding only
    (g,) = cprog.target_data(world.targets, jnp.float64, True)
    x = jnp.asarray(log.xpos[:, list(g.links)])
    for t, b, blk in zip(world.targets, ref, g.blocks):
        a = cprog.block_residual(
            blk, x, log.q, log.torque, world.final.ground.level, "yaw", (0, 1, 2)
        )
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-9, atol=1e-9, err_msg=t.kind)
    for t, a, b in zip(world.targets, got, ref):
        # the fit's program (its own scan emitting only these observables, vmapped over the
        # secant points) against the Log, in units of σ: it rounds differently from the single
        # rollout, and SCM contact amplifies that over the run (measured: 2e-5 σ for the head,
        # 5e-4 σ for the links, 0.02 σ for the servo's register-resolution σ); a wrong sample,
        # joint, link or node would be off by O(1)
        print(t.kind, "max |fit - numpy| in sigma units", np.abs(a - b).max())
        np.testing.assert_allclose(a, b, rtol=0, atol=0.1, err_msg=t.kind)
        # synthetic noise at the stated sigma: whitened residuals of unit scale
        assert 0.2 < np.sqrt(np.mean(a**2)) < 2.0, (t.kind, np.sqrt(np.mean(a**2)))
    assert np.all(world.flags == 0)
    # the torque is the actuator force the model applies: within the servo's saturation
    assert np.abs(ts.torque).max() <= world.sim.cfg.robot.torque_limit + 1e-9


def test_observation_targets_draw_the_noise_of_each_sigma(world):
    """cobrax.design.observation_targets from the fixture's rollout, noise-free (as design's
    Fisher information) and noisy (as the calibration benchmark's recordings), the same seeds:
    the recorded values differ by white noise of each kind's default σ; the servo log is the
    same register-rounded draw in both."""
    from cobrax.design import DEFAULT_NOISE, Observe, observation_targets

    obs = [Observe("head"), Observe("links", links=(0, 2)), Observe("servo"), Observe("scan")]
    args = (world.sim, world.log, world.final, obs)
    clean, noisy = (observation_targets(*args, seed=5, noisy=n) for n in (False, True))
    for c, n, o in zip(clean, noisy, obs, strict=True):
        assert c.kind == n.kind == o.kind and c.sigma == n.sigma
        if o.kind == "servo":
            np.testing.assert_array_equal(c.torque, n.torque)
            continue
        d = (n.z - c.z) if o.kind == "scan" else (n.rec_xyz - c.rec_xyz).ravel()
        assert np.std(d) == pytest.approx(DEFAULT_NOISE[o.kind], rel=0.25), o.kind
        assert abs(np.mean(d)) < 0.5 * DEFAULT_NOISE[o.kind], o.kind


def test_scan_world_dz_profiles_out_an_offset(world):
    sc = world.scan
    shifted = ob.TerrainScan(sc.x, sc.y, sc.z + 0.05, None, "world_dz", SIG_SCAN, "dz")
    t = prepare_scan_target(world.sim, shifted)
    b = cprog._block(t, (0,), True, jnp.float64)
    r = np.asarray(
        cprog.block_residual(b, None, None, None, world.final.ground.level, "yaw", (0, 1, 2))
    )
    d = world.level.ravel()[t.nodes] - t.z
    np.testing.assert_allclose(r, (d - d.mean()) / SIG_SCAN, atol=1e-9)
    assert t.n_nuisance("yaw") == 1 and world.targets[3].n_nuisance("yaw") == 0


def test_head_alone_cannot_identify_kphi_and_n_the_scan_and_servo_can(world):
    """Fisher analysis (cobrax.calibrate.identifiability) of the secant Jacobian at the truth:
    the head trajectory alone leaves a direction of (kphi, n) unconstrained at its noise level;
    head + links + servo + scan identify both."""
    dl = np.asarray(world.pset.dlogtheta_du(jnp.asarray(world.u)))
    J = world.J / dl[None, :]
    n = [t.n_resid(3) for t in world.targets]
    cut = np.cumsum(n)[:-1]
    Jh, rh = np.split(J, cut)[0], np.split(world.r, cut)[0]
    head = identifiability(Jh, rh, ["kphi", "n"], n_nuisance=4)
    both = identifiability(J, world.r, ["kphi", "n"], n_nuisance=4 + 4 + 0 + 0)
    print("head sigma_log", head["sigma_log"], "all", both["sigma_log"])
    assert not head["identifiable"].all() and head["unidentifiable"], head["sigma_log"]
    assert both["identifiable"].all() and np.all(both["sigma_log"] < 0.05), both["sigma_log"]
    # per source and parameter, the Fisher information (squared Jacobian column): the scan and
    # the servo torques each see kphi and n far more than the head track does
    info = [np.sum(b**2, 0) for b in np.split(J, cut)]
    print("information per source (head, links, servo, scan)", info)
    assert np.all(info[3] > 20 * info[0]) and np.all(info[2] > 1000 * info[0]), info


def test_make_recording_writes_every_kind(world, tmp_path, monkeypatch):
    """The CLI writes every kind, into folders it creates (the README's worked example writes
    into runs/demo/ of a fresh clone); its simulation is the fixture's (the run is the fixture's
    rollout, so no second program compiles)."""
    import cobrax.simulate
    from cobrax.cli import main

    monkeypatch.setattr(cobrax.simulate, "run", lambda *a, **k: (world.final, world.log, 0.0, []))
    base, tmp_path = tmp_path, tmp_path / "new" / "demo"  # neither folder exists yet
    out = tmp_path / "rec.csv"
    args = ["make-recording", CFG, "--out", str(out), "--rate", "30", "--noise", "0.001",
            "--links-out", str(tmp_path / "l.csv"), "--links", "link0,link2",
            "--servo-out", str(tmp_path / "s.csv"), "--servo-rate", "25",
            "--scan-out", str(tmp_path / "z.npz"), "--scan-noise", "0.001"]  # fmt: skip
    for s in SMALL:
        args += ["--set", s]
    assert main(args) == 0
    assert read_mocap_csv(out).sigma == 0.001  # the head file states its white noise ...
    assert prepare("head", world.sim, str(out)).sigma == 0.001  # ... and is weighted by it
    lp = ob.read_link_poses(tmp_path / "l.csv", n_links=4)
    assert lp.tracked == (0, 2) and lp.sigma == 0.001
    sv = ob.read_servo_log(tmp_path / "s.csv", n_links=4)
    assert set(np.unique(sv.joint)) == {0, 1, 2} and np.median(np.diff(np.unique(sv.t))) == (
        pytest.approx(0.04)
    )
    sc = ob.read_scan(tmp_path / "z.npz")
    assert sc.z.shape == world.level.shape
    assert np.std(sc.z - world.level) == pytest.approx(0.001, rel=0.1)
    side = json.loads((tmp_path / "rec.csv.truth.json").read_text())
    assert {"links", "servo", "scan"} <= set(side)
    assert side["servo"]["torque_constant"] == pytest.approx(10.6 / 4.4)
    # a scan of rigid ground is refused before anything runs or is written
    bad = ["make-recording", CFG, "--out", str(base / "no" / "r2.csv"), "--set",
           "terrain.model=rigid", "--scan-out", str(base / "no" / "z2.npz")]  # fmt: skip
    assert main(bad) == 2
    assert not (base / "no").exists()

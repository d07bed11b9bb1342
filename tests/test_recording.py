"""Recorded-data input for calibration: readers/writers, validation, resampling, alignment,
quality check and synthetic recordings (cobrax.recording, cobrax.align)."""

import math
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import cobrax  # noqa: F401  (sets JAX flags before any JAX work)
from cobrax import recording as rc
from cobrax.align import align, align_jax, align_time_offset
from cobrax.recording import RecordingError, Trajectory

# Tolerances, and why they are that size.
TOL_EXACT = 1e-12  # float64 closed forms on O(1) data: a few ulps of accumulated rounding
TOL_F32 = 1e-5  # float32 closed forms on O(1) data (eps ~ 1.2e-7, sums over ~100 points)
TOL_FD = 1e-6  # check_grads central differences in float64 (eps 1e-6 -> O(eps^2) truncation)


@pytest.fixture(scope="module", autouse=True)
def x64():
    """float64 for reference comparisons and gradient checks; x64 is process-global, so restore
    the previous setting for the other test modules."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", old)


def _yaw(th):
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _sim_traj(n=601, T=6.0):
    """A serpentine-like head path: forward drift plus lateral and small vertical undulation,
    heading following the lateral oscillation."""
    t = np.linspace(0.0, T, n)
    pos = np.stack([0.08 * t, 0.15 * np.sin(2.0 * t), 0.01 * np.cos(3.0 * t)], axis=1)
    yaw = 0.4 * np.sin(2.0 * t)
    quat = np.stack([np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)], axis=1)
    return Trajectory(t, pos, quat, "sim")


def _write(path, text):
    path.write_text(text)
    return path


# --------------------------------------------------------------------------- round trips


def test_tum_round_trip_and_quaternion_order(tmp_path):
    tr = _sim_traj(50)
    p = tmp_path / "head.tum"
    rc.write_tum(p, tr, comment="synthetic\ntest")
    first = [ln for ln in p.read_text().splitlines() if not ln.startswith("#")][0].split()
    # TUM stores qx qy qz qw: the last field is w
    assert float(first[7]) == tr.quat_wxyz[0, 0] and float(first[6]) == tr.quat_wxyz[0, 3]
    back = rc.read_tum(p)
    np.testing.assert_array_equal(back.t, tr.t)
    np.testing.assert_array_equal(back.pos, tr.pos)
    np.testing.assert_allclose(back.quat_wxyz, tr.quat_wxyz, rtol=0, atol=1e-15)
    assert back.source == str(p)
    assert [f.name for f in tmp_path.iterdir()] == ["head.tum"]  # no temp files left


def test_tum_reader_skips_comments_and_blank_lines(tmp_path):
    p = _write(
        tmp_path / "a.txt",
        "# t tx ty tz qx qy qz qw\n\n0.0 1 2 3 0 0 0 1  # inline\n0.5 1 2 3 0 0 0 1\n",
    )
    tr = rc.read_tum(p)
    np.testing.assert_array_equal(tr.quat_wxyz, [[1, 0, 0, 0]] * 2)
    assert len(tr) == 2 and tr.rate_hz == 2.0


def test_head_recordings_state_their_noise_sigma(tmp_path):
    """A ``# sigma_m:`` header (in the file's length unit) gives Trajectory.sigma: the writers
    write it where the trajectory has one, both readers read it back, resampling and frame
    changes keep it, and a bad value is refused naming the file, line and field."""
    import dataclasses

    tr = dataclasses.replace(_sim_traj(20), sigma=0.002)
    for name, write, read in (("h.tum", rc.write_tum, rc.read_tum),
                              ("h.csv", rc.write_trajectory_csv, rc.read_mocap_csv)):  # fmt: skip
        write(tmp_path / name, tr)
        assert "# sigma_m: 0.002\n" in (tmp_path / name).read_text()
        back = read(tmp_path / name)
        assert back.sigma == 0.002
        np.testing.assert_array_equal(back.pos, tr.pos)
        write(tmp_path / name, _sim_traj(20))  # none stated: no header, None
        assert "sigma" not in (tmp_path / name).read_text() and read(tmp_path / name).sigma is None
    assert rc.resample(tr, tr.t[:5]).sigma == 0.002
    assert tr.transformed(np.eye(3), np.ones(3)).sigma == 0.002 and tr.validate().sigma == 0.002
    mm = _write(tmp_path / "mm.tum", "# sigma_m: 2\n0 1000 0 0 0 0 0 1\n1 1001 0 0 0 0 0 1\n")
    assert rc.read_tum(mm, units="mm", check_units=False).sigma == pytest.approx(0.002)
    for bad, msg in (("abc", "cannot parse 'abc' in header field 'sigma_m'"),
                     ("-1", "header field 'sigma_m' must be > 0"),
                     ("nan", "header field 'sigma_m' must be > 0")):  # fmt: skip
        p = _write(tmp_path / "bad.tum", f"# t tx ty tz qx qy qz qw\n# sigma_m: {bad}\n"
                   "0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n")  # fmt: skip
        with pytest.raises(rc.RecordingError, match=f"bad.tum, line 2: {msg}"):
            rc.read_tum(p)


def test_csv_round_trip_custom_columns(tmp_path):
    tr = _sim_traj(40)
    cols = {
        "t": "Time",
        "x": "X",
        "y": "Y",
        "z": "Z",
        "qw": "QW",
        "qx": "QX",
        "qy": "QY",
        "qz": "QZ",
    }
    p = tmp_path / "mocap.csv"
    rc.write_trajectory_csv(p, tr, columns=cols)
    assert p.read_text().splitlines()[0] == "Time,X,Y,Z,QW,QX,QY,QZ"
    back = rc.read_mocap_csv(p, columns=cols)
    np.testing.assert_array_equal(back.t, tr.t)
    np.testing.assert_array_equal(back.pos, tr.pos)
    np.testing.assert_allclose(back.quat_wxyz, tr.quat_wxyz, rtol=0, atol=1e-15)
    assert rc.read_trajectory(p, columns=cols).pos.shape == (40, 3)


def test_mocap_csv_units_quat_order_and_extra_columns(tmp_path):
    # Motive-like export: ms, mm, quaternion x y z w, an extra column, semicolons
    p = _write(
        tmp_path / "m.csv",
        "Frame;Time;QX;QY;QZ;QW;X;Y;Z\n"
        "0;0;0;0;0;1;1000;2000;100\n"
        "1;8.5;0;0;0.0998334;0.9950042;1010;2000;100\n"
        "2;17;0;0;0.1986693;0.9800666;1020;2000;100\n",
    )
    tr = rc.read_mocap_csv(
        p,
        columns=["Time", "X", "Y", "Z", "QX", "QY", "QZ", "QW"],
        quat_order="xyzw",
        delimiter=";",
        units="mm,ms",
    )
    np.testing.assert_allclose(tr.t, [0.0, 0.0085, 0.017])
    np.testing.assert_allclose(tr.pos[:, 0], [1.0, 1.01, 1.02])
    np.testing.assert_allclose(tr.quat_wxyz[1], [0.9950042, 0, 0, 0.0998334], atol=1e-7)
    assert np.allclose(np.linalg.norm(tr.quat_wxyz, axis=1), 1.0, atol=1e-15)  # renormalised
    assert rc.parse_units({"length": "mm", "time": "ms"}) == (1e-3, 1e-3, 1.0)


def test_joint_csv_round_trip_and_columns(tmp_path):
    t = np.arange(20) / 50.0
    q = 0.5 * np.sin(t[:, None] * 2 * np.pi + np.arange(11)[None, :])
    rec = rc.JointRecording(t, q, tuple(f"q{i}" for i in range(11)), "cmd")
    p = tmp_path / "enc.csv"
    rc.write_joint_csv(p, rec)
    back = rc.read_joint_csv(p)
    assert back.names == rec.names
    np.testing.assert_array_equal(back.q, q)
    np.testing.assert_array_equal(back.t, t)
    sub = rc.read_joint_csv(p, joint_columns=["q3", "q1"])
    assert sub.names == ("q3", "q1") and np.array_equal(sub.q, q[:, [3, 1]])
    # degrees + ms file
    deg = tmp_path / "deg.csv"
    _write(deg, "time,a,b\n0,10,-20\n20,30,90\n40,0,0\n")
    r = rc.read_joint_csv(deg, time_column="time", units="ms,deg")
    np.testing.assert_allclose(r.q[1], np.deg2rad([30, 90]))
    np.testing.assert_allclose(r.t, [0, 0.02, 0.04])


# --------------------------------------------------------------------------- bad recordings

GOOD = "0.0 0 0 0 0 0 0 1\n0.1 0.01 0 0 0 0 0 1\n0.2 0.02 0 0 0 0 0 1\n"

BAD_TUM = [
    ("0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 1\n", r"line 2: expected 8 values .* found 7"),
    ("0.0 0 0 0 0 0 0 1\n0.1 0 abc 0 0 0 0 1\n", r"line 2: cannot parse 'abc' in column 'ty'"),
    ("0.0 0 0 0 0 0 0 1\n0.1 0 nan 0 0 0 0 1\n", r"line 2: value nan in column 'ty' is NaN"),
    ("0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n", r"line 3: duplicate time"),
    ("0.0 0 0 0 0 0 0 1\n0.2 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n", r"line 3: non-monotone time"),
    ("# only a comment\n0.0 0 0 0 0 0 0 1\n", r"too few rows: 1 data row"),
    ("0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 0.5\n", r"line 2: non-unit quaternion \(norm 0.5"),
    (
        "0 1000 2000 0 0 0 0 1\n0.1 1001 2000 0 0 0 0 1\n0.2 1002 2000 0 0 0 0 1\n",
        r"looks like millimetres; pass units='mm'",
    ),
    (
        "0 0 0 0 0 0 0 1\n0.1 12 0 0 0 0 0 1\n0.2 12 0 0 0 0 0 1\n",
        r"position jumps by 12 m between lines 1 and 2: looks like millimetres",
    ),
    ("0 0 0 0 0 0 0 1\n33 0.01 0 0 0 0 0 1\n66 0.02 0 0 0 0 0 1\n", r"looks like milliseconds"),
]


@pytest.mark.parametrize("text,msg", BAD_TUM)
def test_tum_bad_recordings_name_file_line_and_problem(tmp_path, text, msg):
    p = _write(tmp_path / "bad.tum", text)
    with pytest.raises(RecordingError, match=msg) as e:
        rc.read_tum(p)
    assert str(p) in str(e.value)


def test_tum_small_quaternion_deviation_is_normalised_and_units_check_can_be_off(tmp_path):
    p = _write(tmp_path / "q.tum", "0 0 0 0 0 0 0 1.0004\n0.1 0 0 0 0 0 0 0.9997\n")
    tr = rc.read_tum(p)
    np.testing.assert_array_equal(tr.quat_wxyz[:, 0], [1.0, 1.0])
    p2 = _write(tmp_path / "mm.tum", "0 1000 0 0 0 0 0 1\n0.1 1001 0 0 0 0 0 1\n")
    assert rc.read_tum(p2, check_units=False).pos[1, 0] == 1001.0
    assert rc.read_tum(p2, units="mm").pos[1, 0] == pytest.approx(1.001)
    # a time unit already given is kept in the suggestion
    p3 = _write(tmp_path / "mmms.tum", "0 1000 0 0 0 0 0 1\n33 1001 0 0 0 0 0 1\n")
    with pytest.raises(RecordingError, match=r"pass units='mm,ms'"):
        rc.read_tum(p3, units="ms")


BAD_CSV = [
    ("t,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n0.1,0,0,1,0,0,0\n", r"line 3: wrong column count: 7"),
    ("t,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n0.1,0,,0,1,0,0,0\n", r"line 3: missing value .*'y'"),
    ("t,x,y,z,QW,qx,qy,qz\n0,0,0,0,1,0,0,0\n0.1,0,0,0,NaN,0,0,0\n", r"line 3: value nan .*'QW'"),
    ("t,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n0,0,0,0,1,0,0,0\n", r"line 3: duplicate time"),
    ("time,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n", r"column 't' not in the header"),
    ("", r"no header row"),
]


@pytest.mark.parametrize("text,msg", BAD_CSV)
def test_csv_bad_recordings(tmp_path, text, msg):
    p = _write(tmp_path / "bad.csv", text)
    with pytest.raises(RecordingError, match=msg) as e:
        rc.read_mocap_csv(p)
    assert str(p) in str(e.value)


def test_joint_csv_bad_recordings(tmp_path):
    p = _write(tmp_path / "j.csv", "t,q0,q1\n0,0.1,0.2\n0.02,0.1\n")
    with pytest.raises(RecordingError, match=r"j.csv, row at line 3: wrong column count"):
        rc.read_joint_csv(p)
    p = _write(tmp_path / "d.csv", "t,q0,q1\n0,10,20\n0.02,30,45\n")
    with pytest.raises(RecordingError, match=r"looks like degrees; pass units='deg'"):
        rc.read_joint_csv(p)
    p = _write(tmp_path / "b.csv", "t,q0\n0,0\n0.02,0\n0.01,0\n")
    with pytest.raises(RecordingError, match=r"row at line 4: non-monotone time"):
        rc.read_joint_csv(p)


def test_unreadable_and_non_utf8_recordings_name_the_file(tmp_path):
    """Bytes that are not UTF-8 (a Latin-1 degree sign in a comment, line 2) and a path that
    cannot be read: one RecordingError naming the file (the CLI prints it, exit 2), for every
    reader."""
    rows = b"0,0,0,0,1,0,0,0\n0.1,0,0,0,1,0,0,0\n"
    cases = [
        (rc.read_tum, "r.tum", b"# t tx ty tz qx qy qz qw\n# 20\xb0C\n0 0 0 0 0 0 0 1\n"),
        (rc.read_mocap_csv, "m.csv", b"t,x,y,z,qw,qx,qy,qz\n#\xb0\n" + rows),
        (rc.read_joint_csv, "j.csv", b"t,q0\n\xff\n0,0\n0.02,0\n"),
    ]
    for read, name, data in cases:
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(RecordingError, match=r"line 2: not UTF-8 text \(byte 0x(b0|ff)") as e:
            read(p)
        assert str(e.value).startswith(str(p))
        with pytest.raises(RecordingError, match="cannot read the recording") as e:
            read(tmp_path / "missing" / name)
        assert str(tmp_path / "missing" / name) in str(e.value)
    (tmp_path / "adir.tum").mkdir()
    with pytest.raises(RecordingError, match=r"adir.tum: cannot read the recording"):
        rc.read_trajectory(tmp_path / "adir.tum")  # a folder


def test_written_recordings_get_the_usual_file_mode(tmp_path):
    """0666 less the umask, as any file a program creates (the atomic writer's temporary file
    is 0600): 0644 under umask 022, 0640 under 027."""
    tr = _sim_traj(5, 0.4)
    for mask, mode in ((0o022, 0o644), (0o027, 0o640)):
        old = os.umask(mask)
        try:
            for name, write in (("a.tum", rc.write_tum), ("a.csv", rc.write_trajectory_csv)):
                p = tmp_path / f"{mask:o}{name}"
                write(p, tr)
                assert os.stat(p).st_mode & 0o777 == mode, (name, oct(os.stat(p).st_mode))
        finally:
            os.umask(old)


def test_writers_leave_nothing_on_bad_target_or_bad_data(tmp_path, monkeypatch):
    tr = _sim_traj(10)
    # target is a directory
    d = tmp_path / "adir"
    d.mkdir()
    with pytest.raises(RecordingError, match="target is a directory"):
        rc.write_tum(d, tr)
    assert list(d.iterdir()) == []
    # missing folder
    with pytest.raises(RecordingError, match="does not exist"):
        rc.write_trajectory_csv(tmp_path / "nope" / "x.csv", tr)
    assert not (tmp_path / "nope").exists()
    # bad data: NaN, and non-monotone time; an existing file keeps its content
    old = _write(tmp_path / "old.tum", GOOD)
    bad_pos = tr.pos.copy()
    bad_pos[3, 1] = np.nan
    with pytest.raises(RecordingError, match=r"row 3: value nan in column 'y'"):
        rc.write_tum(old, Trajectory(tr.t, bad_pos, tr.quat_wxyz, "mem"))
    bad_t = tr.t.copy()
    bad_t[5] = bad_t[4]
    with pytest.raises(RecordingError, match="row 5: duplicate time"):
        rc.write_trajectory_csv(tmp_path / "new.csv", Trajectory(bad_t, tr.pos, tr.quat_wxyz))
    jr = rc.JointRecording([0.0, 0.0], [[0.0], [1.0]], ("q0",))
    with pytest.raises(RecordingError, match="duplicate time"):
        rc.write_joint_csv(tmp_path / "j.csv", jr)
    # failure at the final move: temp file removed, old content intact
    monkeypatch.setattr(rc.os, "replace", lambda *a: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError, match="disk full"):
        rc.write_tum(old, tr)
    assert old.read_text() == GOOD
    assert sorted(f.name for f in tmp_path.iterdir()) == ["adir", "old.tum"]


# --------------------------------------------------------------------------- resampling


def test_resample_linear_position_and_slerp_orientation():
    t = np.array([0.0, 1.0, 3.0])
    pos = np.array([[0.0, 0, 0], [1.0, 2, 0], [3.0, 2, -2]])
    yaw = np.array([0.0, 1.0, 3.0])  # rad; slerp of a fixed axis is linear in angle
    quat = np.stack([np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)], axis=1)
    quat[2] *= -1.0  # same rotation, other hemisphere: slerp must take the short arc
    tr = Trajectory(t, pos, quat, "r")
    tn = np.array([0.0, 0.25, 1.0, 2.0, 2.9, 3.0])
    out = rc.resample(tr, tn)
    np.testing.assert_allclose(out.pos[:, 0], tn, atol=TOL_EXACT)
    np.testing.assert_allclose(out.pos[:, 1], np.interp(tn, t, pos[:, 1]), atol=TOL_EXACT)
    ang = np.interp(tn, t, yaw)
    got = 2 * np.arctan2(out.quat_wxyz[:, 3], out.quat_wxyz[:, 0])
    np.testing.assert_allclose(np.abs(np.cos((got - ang) / 2)), 1.0, atol=TOL_EXACT)
    with pytest.raises(RecordingError, match=r"r: requested times .* outside the recording"):
        rc.resample(tr, [-0.01, 1.0])
    assert rc.resample(tr, [3.005], tol=0.01).pos[0, 0] == 3.0
    jr = rc.JointRecording(t, pos[:, :2], ("a", "b"))
    np.testing.assert_allclose(rc.resample_joints(jr, [0.5]).q, [[0.5, 1.0]])


# --------------------------------------------------------------------------- alignment


def _frame_case(rng, mode, n=80):
    sim = _sim_traj(n).pos + rng.normal(0, 0.05, (n, 3))
    if mode == "yaw":
        R = _yaw(2.3)
    else:
        A = rng.normal(size=(3, 3))
        R, _ = np.linalg.qr(A)
        R = R * np.sign(np.linalg.det(R))
    t = np.array([1.5, -4.0, 0.3])
    return sim, sim @ R.T + t, R, t


@pytest.mark.parametrize("mode", ["yaw", "se3"])
def test_align_recovers_known_frame_exactly(mode):
    rng = np.random.default_rng(0)
    sim, rec, R, t = _frame_case(rng, mode)
    w = rng.uniform(0.1, 1.0, sim.shape[0])
    for weights in (None, w):
        al = align(sim, rec, weights, mode)
        np.testing.assert_allclose(al.R, R, atol=TOL_EXACT)
        np.testing.assert_allclose(al.t, t, atol=TOL_EXACT)
        assert al.rmse < TOL_EXACT


def test_align_yaw_on_tilted_frame_leaves_residual_se3_removes_it():
    rng = np.random.default_rng(1)
    sim, rec, _, _ = _frame_case(rng, "se3")
    assert align(sim, rec, mode="yaw").rmse > 1e-3
    assert align(sim, rec, mode="se3").rmse < TOL_EXACT
    with pytest.raises(ValueError, match="mode"):
        align(sim, rec, mode="sim3")
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        align(sim[:, :2], rec[:, :2])


def test_align_time_offset_recovers_offset_and_frame():
    sim = _sim_traj(301, T=6.0)
    offset, R, t = 0.3137, _yaw(-1.1), np.array([0.4, 2.0, -0.1])
    # Recording samples lie exactly at t_sim + offset (plus 1 s of padding either side at 50 Hz),
    # so the noise-free residual is exactly 0 at the true offset.
    pad = np.arange(1, 51) / 50.0
    t_rec = np.concatenate(
        [sim.t[0] + offset - pad[::-1], sim.t + offset, sim.t[-1] + offset + pad]
    )
    tt = t_rec - offset
    pos_true = np.stack([0.08 * tt, 0.15 * np.sin(2.0 * tt), 0.01 * np.cos(3.0 * tt)], axis=1)
    rec = Trajectory(t_rec, pos_true @ R.T + t, np.tile([1.0, 0, 0, 0], (len(t_rec), 1)), "r")
    res = align_time_offset(sim.t, sim.pos, rec, bounds=(-0.5, 1.0), n_grid=31, xtol=1e-7)
    assert res.offset == pytest.approx(offset, abs=1e-6)
    np.testing.assert_allclose(res.R, R, atol=1e-5)
    np.testing.assert_allclose(res.t, t, atol=1e-5)
    assert res.rmse < 1e-5
    with pytest.raises(RecordingError, match="does not cover"):
        align_time_offset(sim.t, sim.pos, rec, bounds=(-2.0, 0.0))


@pytest.mark.parametrize("mode", ["yaw", "se3"])
def test_align_jax_matches_numpy_jitted_float64_and_float32(mode):
    rng = np.random.default_rng(2)
    sim, rec, _, _ = _frame_case(rng, mode)
    rec = rec + rng.normal(0, 0.01, rec.shape)
    w = rng.uniform(0.1, 1.0, sim.shape[0])
    ref = align(sim, rec, w, mode)
    f = jax.jit(align_jax, static_argnames="mode")
    for dt, tol in ((jnp.float64, TOL_EXACT * 100), (jnp.float32, TOL_F32)):
        R, t, al, rmse = f(
            jnp.asarray(sim, dt), jnp.asarray(rec, dt), jnp.asarray(w, dt), mode=mode
        )
        assert R.dtype == dt and rmse.dtype == dt
        np.testing.assert_allclose(R, ref.R, atol=tol)
        np.testing.assert_allclose(t, ref.t, atol=tol * 10)
        np.testing.assert_allclose(al, ref.aligned, atol=tol * 10)
        np.testing.assert_allclose(rmse, ref.rmse, atol=tol)


@pytest.mark.parametrize("mode", ["yaw", "se3"])
def test_align_jax_gradient_matches_finite_differences(mode):
    rng = np.random.default_rng(3)
    sim, rec, _, _ = _frame_case(rng, mode, n=30)
    rec = jnp.asarray(rec + rng.normal(0, 0.02, rec.shape), jnp.float64)
    w = jnp.asarray(rng.uniform(0.1, 1.0, sim.shape[0]), jnp.float64)

    def loss(s):
        R, t, al, rmse = align_jax(s, rec, w, mode)
        return rmse + 0.1 * jnp.sum(al[:, :2] ** 2) / s.shape[0]

    check_grads(loss, (jnp.asarray(sim, jnp.float64),), order=1, modes=["rev"], eps=TOL_FD)


def test_align_jax_gradient_finite_at_perfect_fit_and_degenerate_input():
    rng = np.random.default_rng(4)
    sim, rec, _, _ = _frame_case(rng, "yaw")
    for mode in ("yaw", "se3"):
        g = jax.grad(lambda s, m=mode: align_jax(s, jnp.asarray(rec), mode=m)[3])(
            jnp.asarray(sim, jnp.float64)
        )
        assert np.isfinite(g).all()
    same = jnp.ones((5, 3), jnp.float64)  # all points coincident: atan2(0, 0)
    g = jax.grad(lambda s: align_jax(s, same + 1.0, mode="yaw")[3])(same)
    assert np.isfinite(g).all()


# --------------------------------------------------------------------------- quality


def _clean_rec(rate=30.0, T=20.0):
    t = np.arange(int(T * rate)) / rate
    pos = np.stack([0.05 * t, 0.1 * np.sin(t), 0.002 * np.sin(3 * t)], axis=1)
    return Trajectory(t, pos, np.tile([1.0, 0, 0, 0], (len(t), 1)), "vio.tum")


def test_quality_passes_clean_recording():
    rep = rc.check_quality(_clean_rec())
    assert rep.ok and rep.reasons == []
    rep.raise_if_bad()


def test_quality_flags_gap_jump_and_drift_each_with_reason():
    clean = _clean_rec()
    keep = np.ones(len(clean), bool)
    keep[300:330] = False  # 1 s dropout
    gap = Trajectory(clean.t[keep], clean.pos[keep], clean.quat_wxyz[keep], "gap")
    rep = rc.check_quality(gap, max_speed=None)
    assert not rep.ok and len(rep.reasons) == 1
    assert "gap in time stamps of 1.033 s at t=9.96667 s (rows 299-300" in rep.reasons[0]

    pos = clean.pos.copy()
    pos[400:, 0] += 0.5  # relocalisation jump
    rep = rc.check_quality(Trajectory(clean.t, pos, clean.quat_wxyz, "jump"))
    assert not rep.ok
    assert any("position jump of 0.5" in r and "rows 399-400" in r for r in rep.reasons)
    assert any(r.startswith("speed spike") for r in rep.reasons)

    pos = clean.pos.copy()
    pos[:, 2] += 0.02 * clean.t  # 0.4 m of height drift over 20 s
    rep = rc.check_quality(Trajectory(clean.t, pos, clean.quat_wxyz, "drift"))
    assert not rep.ok and len(rep.reasons) == 1
    assert re.match(r"drift: height \(axis 2\) wanders by 0\.(39|40)\d* m", rep.reasons[0])
    with pytest.raises(RecordingError, match=r"drift: recording rejected .* wanders"):
        rep.raise_if_bad()

    rep = rc.check_quality(clean, max_loop_error_m=0.05)
    assert not rep.ok and re.search(r"end-to-start loop error 1\.00\d* m", rep.reasons[0])


# --------------------------------------------------------------------------- synthesis


def test_synthesize_deterministic_rate_frame_and_noise_statistics():
    sim = _sim_traj(6001, T=60.0)
    kw = dict(rate_hz=30.0, noise_sigma=0.004, drift_rate=0.0, seed=7)
    a = rc.synthesize(sim.t, sim.pos, sim.quat_wxyz, **kw)
    b = rc.synthesize(sim.t, sim.pos, sim.quat_wxyz, **kw)
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.quat_wxyz, b.quat_wxyz)
    c = rc.synthesize(sim.t, sim.pos, sim.quat_wxyz, **{**kw, "seed": 8})
    assert not np.allclose(a.pos, c.pos)
    np.testing.assert_allclose(np.diff(a.t), 1 / 30.0, atol=1e-12)
    assert len(a) == 1801

    rec, (R, t) = rc.synthesize(sim.t, sim.pos, sim.quat_wxyz, **kw, return_frame=True)
    truth = rc.resample(sim, rec.t).transformed(R, t)
    err = rec.pos - truth.pos
    # std of 1801 samples per axis: relative standard error ~ 1/sqrt(2N) = 1.7%; allow 4 sigma
    np.testing.assert_allclose(err.std(axis=0), 0.004, rtol=0.07)
    np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=4 * 0.004 / math.sqrt(1801))
    np.testing.assert_allclose(rec.quat_wxyz, truth.quat_wxyz, atol=TOL_EXACT)
    assert abs(R[2, 2] - 1.0) < TOL_EXACT  # random frame is yaw-only (gravity aligned)
    # alignment undoes the random frame up to the noise
    al = align(rc.resample(sim, rec.t).pos, rec.pos)
    np.testing.assert_allclose(al.R, R, atol=1e-3)
    assert al.rmse == pytest.approx(0.004 * math.sqrt(3), rel=0.1)


def test_synthesize_drift_rates_and_mocap_rate():
    sim = _sim_traj(6001, T=60.0)
    lin, (R, t) = rc.synthesize(
        sim.t, sim.pos, sim.quat_wxyz, rate_hz=120.0, drift_rate=0.01, seed=1,
        start_frame="identity", return_frame=True,
    )  # fmt: skip
    assert len(lin) == 7201 and np.allclose(np.diff(lin.t), 1 / 120.0)
    d = lin.pos - rc.resample(sim, lin.t).pos
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 0.01 * (lin.t - lin.t[0]), atol=1e-12)
    rw = rc.synthesize(
        sim.t, sim.pos, sim.quat_wxyz, rate_hz=120.0, random_walk=0.02, seed=2,
        start_frame=(np.eye(3), np.zeros(3)),
    )  # fmt: skip
    inc = np.diff(rw.pos - rc.resample(sim, rw.t).pos, axis=0)
    # increment std = random_walk * sqrt(dt); 3 x 7200 samples -> ~0.5% standard error
    np.testing.assert_allclose(inc.std(), 0.02 * math.sqrt(1 / 120.0), rtol=0.03)


def test_synthesized_recording_round_trips_and_aligns(tmp_path):
    sim = _sim_traj(601, T=6.0)
    rec = rc.synthesize(sim.t, sim.pos, sim.quat_wxyz, rate_hz=30.0, seed=3)
    p = tmp_path / "vio.tum"
    rc.write_tum(p, rec)
    back = rc.read_tum(p)
    al = align(rc.resample(sim, back.t).pos, back.pos)
    assert al.rmse < TOL_EXACT
    assert os.path.getsize(p) > 0

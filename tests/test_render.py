"""Rendering a run directory to a GIF (cobrax.render, ``cobrax render``), a few frames each: a
tiny SCM simulation (height field from its terrain snapshots) and, to keep the test cheap, a
rigid-ground run directory written by hand (the rigid config plus a log made with MuJoCo's
forward kinematics: the renderer reads only t, xpos, xquat and q). Frame tests are skipped,
saying why, where offscreen OpenGL is unavailable."""

import os

import numpy as np
import pytest
from PIL import Image

from cobrax import io
from cobrax.cli import main
from cobrax.config import load_config, to_dict
from cobrax.render import GLUnavailable, RenderError, _mp4_writer, gl_available, render_run
from cobrax.simulate import simulate

GL_OK, GL_WHY = gl_available()
try:
    _mp4_writer("x.mp4")
    HAVE_MP4 = True
except RenderError:
    HAVE_MP4 = False
needs_gl = pytest.mark.skipif(
    not GL_OK,
    reason=f"offscreen GL is unavailable on this machine, so no frames can be rendered: {GL_WHY}",
)

MOVING = ["gait.t_settle=0.0", "gait.t_ramp=0.1", "sim.log_rate=50"]
SCM_SMALL = [
    "terrain.scm={soil: seed_sand, size: [2.4, 1.2], center: [0.85, 0.0], spacing: 0.04, "
    "window: 10}",
    "output.plot=false",
]


def _frames(path):
    im = Image.open(path)
    out = []
    for k in range(im.n_frames):
        im.seek(k)
        out.append(np.asarray(im.convert("RGB"), dtype=np.int16))
    return out


@pytest.fixture(scope="module")
def rigid_run(tmp_path_factory):
    """config.json + rollout.npz of a 0.4 s rigid run at 50 Hz: the body drifts along +y while
    the joints wave (what `cobrax simulate` would log, without the 15 s compile)."""
    import mujoco

    from cobrax.robot import model_from_config

    out = tmp_path_factory.mktemp("render_rigid")
    cfg = load_config("configs/sidewinding_rigid.yaml", MOVING + ["sim.duration=0.4"])
    rcfg = cfg.robot.to_robot_config(cfg.sim.dt, cfg.sim.gravity)
    m = model_from_config(rcfg)
    d = mujoco.MjData(m)
    t = np.arange(1, 21) * 0.02
    xpos, xquat, q = [], [], []
    for tk in t:
        d.qpos[:] = m.qpos0
        d.qpos[0:3] = [0.0, 0.5 * tk, rcfg.radius]
        d.qpos[7:] = 0.6 * np.sin(2 * np.pi * 2.0 * tk + 0.5 * np.arange(rcfg.n_joints))
        mujoco.mj_kinematics(m, d)
        xpos.append(d.xpos[1:].copy())
        xquat.append(d.xquat[1:].copy())
        q.append(d.qpos[7:].copy())
    io.write_json(str(out / "config.json"), to_dict(cfg))
    io.write_npz(str(out / "rollout.npz"), t=t, xpos=np.array(xpos), xquat=np.array(xquat),
                 q=np.array(q))  # fmt: skip
    return out


@pytest.fixture(scope="module")
def scm_run(tmp_path_factory):
    """A 0.4 s SCM run of a 6-link, 5-joint robot (compile time grows with the number of links:
    MJX unrolls the body tree, SCM loops over the bodies; the renderer reads any robot)."""
    out = tmp_path_factory.mktemp("render_scm")
    small = ["robot.n_links=6", "robot.length=0.85", "robot.mass=3.0"]
    cfg = load_config(
        "configs/sidewinding_scm.yaml", SCM_SMALL + small + MOVING + ["sim.duration=0.4"]
    )
    simulate(cfg, str(out))
    return out


def _check_frames(frames, n, w=96, h=64):
    assert len(frames) == n
    for f in frames:
        assert f.shape == (h, w, 3)
        assert f.std() > 5.0, "blank frame"
    # the robot moves: a visible share of the pixels changes between first and last frame
    changed = np.mean(np.any(frames[0] != frames[-1], axis=-1))
    assert changed > 0.02, f"frames do not change over time ({changed:.2%} of pixels differ)"


@needs_gl
def test_render_rigid_gif(rigid_run, tmp_path):
    gif = tmp_path / "rigid.gif"
    r = render_run(str(rigid_run), str(gif), fps=10, width=96, height=64)
    assert gif.exists() and r["bytes"] == gif.stat().st_size > 0
    # log at 50 Hz from t = 0.02 to 0.4: frames at 0.02, 0.12, ..., 0.32 s
    assert r["frames"] == 4
    _check_frames(_frames(gif), 4)
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp-")]


@needs_gl
def test_render_scm_gif_follows_snapshots(scm_run, tmp_path):
    """The SCM height field is re-uploaded from the terrain snapshots (several per run)."""
    with np.load(scm_run / "rollout.npz") as z:
        assert z["snap_level"].shape[0] >= 2
    gif = tmp_path / "scm.gif"
    r = render_run(str(scm_run), str(gif), fps=10, width=96, height=64, start=0.05, end=0.35)
    assert r["terrain"] == "scm" and r["frames"] == 4
    _check_frames(_frames(gif), 4)


@needs_gl
def test_cli_render(rigid_run, tmp_path, capsys):
    gif = tmp_path / "cli.gif"
    argv = ["render", str(rigid_run), "--out", str(gif), "--fps", "5", "--width", "96"]
    assert main(argv + ["--height", "64"]) == 0
    assert "wrote 2 frames" in capsys.readouterr().out and gif.exists()


def test_render_errors(tmp_path, capsys):
    assert main(["render", str(tmp_path / "nope"), "--out", str(tmp_path / "a.gif")]) == 2
    assert "run directory not found" in capsys.readouterr().err
    assert main(["render", str(tmp_path), "--out", str(tmp_path / "a.gif")]) == 2
    assert "missing config.json, rollout.npz" in capsys.readouterr().err
    with pytest.raises(RenderError, match="expected a .gif or .mp4"):
        render_run(str(tmp_path), str(tmp_path / "a.avi"))
    assert not (tmp_path / "a.gif").exists()
    if not HAVE_MP4:
        assert main(["render", str(tmp_path), "--out", str(tmp_path / "a.mp4")]) == 2
        assert "write a .gif instead" in capsys.readouterr().err


def test_no_gl_is_reported(rigid_run, tmp_path, monkeypatch):
    """With GL switched off the renderer says offscreen GL is unavailable and what to try."""
    monkeypatch.setenv("MUJOCO_GL", "disable")
    ok, why = gl_available()
    assert not ok and "offscreen GL is unavailable" in why and "MUJOCO_GL=egl" in why
    with pytest.raises(GLUnavailable, match="MUJOCO_GL=osmesa"):
        render_run(str(rigid_run), str(tmp_path / "x.gif"), fps=5, width=32, height=32)
    assert not (tmp_path / "x.gif").exists()


@needs_gl
def test_diverged_samples_hold_last_pose(rigid_run, tmp_path):
    """Non-finite poses (a diverged run) render as the last finite pose instead of failing."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(rigid_run, run)
    a = io.load_npz(str(run / "rollout.npz"))
    a["xpos"][10:] = np.nan
    io.write_npz(str(run / "rollout.npz"), **a)
    r = render_run(str(run), str(tmp_path / "d.gif"), fps=10, width=96, height=64)
    assert r["frames"] == 4
    _check_frames(_frames(tmp_path / "d.gif"), 4)

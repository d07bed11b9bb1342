"""The single-body SCM scripts from their CLI: experiments/scm_drag.py (a plain cylinder dragged
from a chosen position) and experiments/scm_plate_sinkage.py (a box plate), run in-process on a
tiny grid for a few tens of steps; their CSV and the final height field they write; option errors
that stop before any work (exit status 2, one error line naming the option)."""

import importlib.util
import os

import numpy as np
import pytest

import cobrax  # noqa: F401

_EXP = os.path.join(os.path.dirname(__file__), "..", "experiments")
D = 0.02


def _load(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(_EXP, f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


drag = _load("scm_drag")
plate = _load("scm_plate_sinkage")


def _csv(path):
    with open(path) as f:
        header = f.readline().strip().split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def _heightfield(path):
    with np.load(path, allow_pickle=False) as z:
        hf = {k: z[k] for k in z.files}
    assert set(hf) == {"level", "level_init", "sinkage", "x0", "y0", "spacing"}
    assert hf["level"].shape == hf["level_init"].shape == hf["sinkage"].shape
    assert hf["level"].ndim == 2 and all(np.isfinite(v).all() for v in hf.values())
    np.testing.assert_allclose(hf["sinkage"], hf["level_init"] - hf["level"], atol=1e-7)
    ny, nx = hf["level"].shape
    d = float(hf["spacing"])
    X, Y = np.meshgrid(float(hf["x0"]) + d * np.arange(nx), float(hf["y0"]) + d * np.arange(ny))
    return hf, X, Y


def test_cylinder_drag_at_a_chosen_position_writes_csv_and_heightfield(tmp_path, capsys):
    r, half, x0, y0, speed, settle, dur = 0.03, 0.05, 0.04, -0.03, 0.5, 0.02, 0.03
    out, hf_path = tmp_path / "drag.csv", tmp_path / "sub" / "drag_hf.npz"
    drag.main(["--shape", "cylinder", "--radius", str(r), "--half-length", str(half),
               "--mass", "0.5", "--pos", f"{x0},{y0}", "--settle", str(settle), "--drag",
               str(dur), "--speed", str(speed), "--grid", "0.3", "--out", str(out),
               "--heightfield", str(hf_path)])  # fmt: skip
    assert "overflow 0, off-grid 0" in capsys.readouterr().out  # the window holds the body
    header, rows = _csv(out)
    assert header == ["t", "x", "z", "fx", "fz"]
    t, x, z, fx, fz = rows.T
    assert len(t) == round((settle + dur) / 1e-3)
    np.testing.assert_allclose(x, x0 + speed * np.maximum(t - settle, 0), atol=1e-6)
    assert z[0] == pytest.approx(r)  # axis across the drag: lowest point on the surface
    assert z[-1] < r and fz.max() > 0 and fx[t > settle + 0.005].mean() < 0  # sinks, resisted
    hf, X, Y = _heightfield(hf_path)
    assert np.all(hf["level_init"] == 0.0)  # flat soil at z = 0
    # under the final contact line (the axis runs along y, |y - y0| <= half): a rut
    under = (np.abs(X - x[-1]) < D / 2) & (np.abs(Y - y0) < half - D)
    assert under.any() and np.all(hf["sinkage"][under] > 0)
    assert np.all(hf["sinkage"] >= -1e-7)  # no bulldozing: nothing rises
    far = (X < x0 - r - 2 * D) | (X > x[-1] + r + 2 * D) | (np.abs(Y - y0) > half + 2 * D)
    assert far.any() and np.all(hf["sinkage"][far] == 0.0)


def test_box_plate_writes_csv_and_heightfield(tmp_path, capsys):
    out, hf_path = tmp_path / "plate.csv", tmp_path / "plate.npz"
    lx, ly, lz = 0.12, 0.08, 0.04
    plate.main(["--mass", "5", "--size", f"{lx},{ly},{lz}", "--grid", "0.3", "--duration",
                "0.04", "--out", str(out), "--heightfield", str(hf_path)])  # fmt: skip
    assert "overflow 0, off-grid 0" in capsys.readouterr().out
    header, rows = _csv(out)
    assert header == ["t", "x", "z", "fx", "fz"] and rows.shape == (40, 5)
    t, x, z, fx, fz = rows.T
    assert z[0] == pytest.approx(lz / 2) and z[-1] < lz / 2 and fz[-1] > 0
    np.testing.assert_allclose(x, D / 2)  # half a cell off the node lines, only z free
    hf, X, Y = _heightfield(hf_path)
    xc = yc = D / 2
    inside = (np.abs(X - xc) < lx / 2) & (np.abs(Y - yc) < ly / 2)
    assert inside.sum() == 6 * 4
    np.testing.assert_allclose(hf["sinkage"][inside], lz / 2 - z[-1], rtol=1e-3)
    assert np.all(hf["sinkage"][~inside] == 0.0)


CASES = [
    (drag, ["--shape", "sphere"], "--shape"),
    (drag, ["--radius", "-0.1"], "--radius"),
    (drag, ["--pos", "1,2,3,4"], "--pos"),
    (drag, ["--pos", "0.1,x,0"], "--pos"),
    (drag, ["--pos", "0.7,0"], "--pos"),  # off the 1 m grid
    (drag, ["--shape", "box"], "--size"),
    (drag, ["--speed", "-1"], "--speed"),
    (plate, ["--size", "0.1,0,0.1"], "--size"),
    (plate, ["--axis", "along"], "--axis"),
    (plate, ["--shape", "capsule", "--length", "0.1"], "--radius"),
    (plate, ["--pos", "0,-0.55"], "--pos"),
]


@pytest.mark.parametrize("mod,argv,opt", CASES, ids=[f"{m.__name__}{a}" for m, a, _ in CASES])
def test_bad_option_exits_2_naming_it_before_any_work(tmp_path, capsys, mod, argv, opt):
    out = tmp_path / "never.csv"
    with pytest.raises(SystemExit) as e:
        mod.main(["--mass", "1", "--out", str(out), *argv])
    assert e.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"{mod.__name__}.py: error: ") and opt in last
    assert not out.exists()

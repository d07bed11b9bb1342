"""Config validation and the CLI: one clear error naming the field, exit code 2, nothing
written."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from cobrax.cli import main
from cobrax.config import ConfigError, load_config


def test_shipped_configs_validate():
    for f in sorted(os.listdir("configs")):
        if f.endswith(".yaml") and not f.startswith("tumble_"):
            load_config(os.path.join("configs", f))


@pytest.mark.parametrize(
    "override, field",
    [
        ("robot.masss=3", "robot.masss: unknown key"),
        ("robot.mass=-1", "robot.mass: must be > 0"),
        ("robot.mass=heavy", "robot.mass: expected a number"),
        ("terrain.rigid.k=0", "terrain.rigid.k: must be > 0"),
        ("terrain.compliant.k_n=-5", "terrain.compliant.k_n: must be > 0"),
        ("sim.dt=0", "sim.dt: must be > 0"),
        ("sim.log_rate=300", "sim.log_rate: must divide"),
        ("gait.preset=gait9", "gait.preset: unknown gait"),
        ("terrain.model=lava", "terrain.model: expected rigid"),
        ("robot.n_links=2.5", "robot.n_links: expected an integer"),
        ("terrain.surface.kind=heightmap", "terrain.surface.heightmap: required"),
        ("gait.csv=/nonexistent.csv", "gait.csv: file not found"),
    ],
)
def test_config_errors_name_the_field(override, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_config("configs/sidewinding_rigid.yaml", [override])


def test_unreadable_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(str(tmp_path / "missing.yaml"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("gait: [1, 2\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(str(bad))
    top = tmp_path / "list.yaml"
    top.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(str(top))


def test_cli_bad_config_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(
        ["simulate", "configs/sidewinding_rigid.yaml", "--set", "robot.mass=0", "--out", str(out)]
    )
    assert rc == 2
    assert "robot.mass" in capsys.readouterr().err
    assert not out.exists()


def test_cli_export_model(tmp_path):
    for fmt in ("mjcf", "urdf"):
        p = tmp_path / f"cobra.{fmt}"
        assert main(["export-model", "--format", fmt, "--out", str(p)]) == 0
        assert p.stat().st_size > 1000


def test_cli_simulate_writes_outputs(tmp_path):
    """The console script end to end on a short rollout (separate process, as a user runs it), of
    a 6-link, 5-joint robot: compile time grows with the number of links (MJX unrolls the body
    tree) and the outputs do not depend on it."""
    out = tmp_path / "run"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "cobrax.cli",
            "simulate",
            "configs/sidewinding_rigid.yaml",
            "--duration",
            "0.3",
            "--set",
            "sim.log_rate=100",
            "--set",
            "robot.n_links=6",
            "--set",
            "robot.length=0.85",
            "--set",
            "robot.mass=3.0",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    # stdout: the summary's JSON and nothing else (no "Failed to import warp" from mujoco.mjx);
    # stderr: the short-duration warning and one line per phase
    assert set(json.loads(r.stdout)) >= {"net_displacement", "diverged", "steps"}
    assert "warp" not in r.stderr
    err = r.stderr.splitlines()
    assert err[0].startswith("cobrax: warning: sim.duration 0.3 s ends inside the gait's settle")
    for phase in ("building the simulation", "compiling the rollout", "simulating 0.3 s"):
        assert any(ln.startswith(f"cobrax: {phase}") for ln in err), (phase, err)
    assert any(re.fullmatch(r"cobrax: done in \d+\.\d s", ln) for ln in err), err
    for f in ("rollout.npz", "head.csv", "summary.json", "summary.png", "config.json"):
        assert (out / f).exists(), f
    head = np.loadtxt(out / "head.csv", delimiter=",", skiprows=1)
    assert head.shape == (30, 8)
    with np.load(out / "rollout.npz", allow_pickle=False) as z:
        assert z["wrench"].shape == (30, 6, 6)

"""The CLI's rough edges: output locations checked before any work, files and messages a user
expects, warnings, progress, Ctrl-C and complete --help. No test here compiles a JAX program."""

import json
import os
import re
import sys

import numpy as np
import pytest

from cobrax import _env, io
from cobrax.cli import main
from cobrax.config import ConfigError, config_warnings, load_config


def test_quiet_import_drops_exactly_the_warp_lines(tmp_path, monkeypatch, capsys):
    """The finder cobrax installs for mujoco.mjx.warp, on a stand-in module printing the same two
    lines beside a real message: only the two are dropped, the other goes to stderr, stdout
    stays empty; the module works as imported normally."""
    name = "cobrax_fake_noisy_module"
    (tmp_path / f"{name}.py").write_text(
        "print(\"Failed to import warp: No module named 'warp'\")\n"
        "print('warp backend: something real went wrong')\n"
        "print(\"Failed to import mujoco_warp: No module named 'warp'\")\n"
        "VALUE = 42\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(sys, "meta_path", list(sys.meta_path))
    _env.quiet_import(name, _env.WARP_NOISE)
    try:
        mod = __import__(name)
    finally:
        sys.modules.pop(name, None)
    assert mod.VALUE == 42
    out, err = capsys.readouterr()
    assert out == ""
    assert err == "warp backend: something real went wrong\n"


def test_compile_cache_folder(monkeypatch, tmp_path):
    """COBRAX_COMPILE_CACHE picks the persistent cache's folder or turns it off; a user's own
    JAX_COMPILATION_CACHE_DIR is left to JAX; the default is under XDG_CACHE_HOME. This run's
    own setting (conftest: one fresh cache per test run) is what JAX was configured with."""
    import jax

    assert jax.config.jax_compilation_cache_dir == _env.compile_cache_dir()
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("COBRAX_COMPILE_CACHE", str(tmp_path / "c"))
    assert _env.compile_cache_dir() == str(tmp_path / "c")
    for off in ("off", "0", "OFF", "no"):
        monkeypatch.setenv("COBRAX_COMPILE_CACHE", off)
        assert _env.compile_cache_dir() is None
    monkeypatch.delenv("COBRAX_COMPILE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert _env.compile_cache_dir() == str(tmp_path / "xdg" / "cobrax" / "jax")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "j"))
    assert _env.compile_cache_dir() is None


def _parsers(parser, path=("cobrax",)):
    """(command path, parser) of the root and every subcommand, depth first."""
    import argparse

    yield path, parser
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from _parsers(sub, (*path, name))


def test_help_is_complete():
    """Every subcommand has a description and a line in its parent's list, every option and
    positional a help text, every default worth showing is shown, and every --help renders."""
    import argparse

    from cobrax.cli import build_parser

    seen = []
    for path, parser in _parsers(build_parser()):
        where = " ".join(path)
        seen.append(where)
        assert parser.description, f"{where}: no description"
        text = parser.format_help()  # raises on a bad %-format in a help text
        fmt = parser._get_formatter()
        for a in parser._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            name = "/".join(a.option_strings) or a.dest
            if isinstance(a, argparse._SubParsersAction):
                for c in a._choices_actions:
                    assert c.help, f"{where} {c.dest}: no help line"
                continue
            assert a.help and a.help != argparse.SUPPRESS, f"{where} {name}: no help"
            shown = fmt._expand_help(a) if a.help else ""
            if a.option_strings and a.default not in (None, False):
                assert "default" in shown.lower(), f"{where} {name}: default not shown"
        assert "%(" not in text
    assert len(seen) == 11  # cobrax and its 10 commands


def test_help_exits_0_with_the_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out, err = capsys.readouterr()
    for cmd in ("simulate", "calibrate", "make-recording", "tumble", "sweep", "bench", "render"):
        assert cmd in out
    assert "warp" not in out + err
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    out = capsys.readouterr().out
    assert "--duration S" in out and "summary.json" in out


# --------------------------------------------------------------------------- output locations

CFG = "configs/sidewinding_rigid.yaml"


@pytest.fixture
def no_work(monkeypatch):
    """Every command's first piece of work fails the test: the checks must come before it."""
    import cobrax.calibrate
    import cobrax.calibrate.targets
    import cobrax.simulate
    import cobrax.tumbling

    def work(*a, **k):
        raise AssertionError("work started before the output location was checked")

    for mod, name in (
        (cobrax.simulate, "simulate"),
        (cobrax.simulate, "make_simulation"),
        (cobrax.calibrate, "calibrate"),
        (cobrax.tumbling, "run_rigid_tumble"),
    ):
        monkeypatch.setattr(mod, name, work)


def _one_error(capsys, start):
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if not ln.startswith("cobrax: warning:")]
    assert len(lines) == 1 and lines[0].startswith(start), err
    assert "Traceback" not in err
    return lines[0]


def test_unwritable_outputs_exit_2_before_any_work(tmp_path, capsys, no_work):
    """An existing file where a folder goes, a folder below a file, a folder where a file goes:
    exit 2, one line naming the location, for every command that writes."""
    f = tmp_path / "file.txt"
    f.write_text("keep me\n")
    rec = tmp_path / "r.tum"
    rec.write_text("")
    rigid = "configs/tumble_rigid.yaml"
    cases = [
        (["simulate", CFG, "--out", str(f)], "output folder", "exists and is not a folder"),
        (["simulate", CFG, "--out", str(f / "run")], "output folder", "file.txt is a file"),
        (
            ["calibrate", CFG, "--recorded", str(rec), "--params", "mu_d", "--out", str(f)],
            "output folder",
            "exists and is not a folder",
        ),
        (["make-recording", CFG, "--out", str(tmp_path)], "output file", "is a folder"),
        (["make-recording", CFG, "--out", str(f / "r.tum")], "output file", "file.txt is a file"),
        (["tumble", rigid, "--out", str(f)], "output folder", "exists and is not a folder"),
        (["sweep", CFG, "--grid", "freq=0.2,0.3", "--out", str(f)], "output folder", "exists"),
        (["export-model", "--format", "mjcf", "--out", str(tmp_path)], "output file", "folder"),
        (["render", str(tmp_path), "--out", str(f / "a.gif")], "output file", "file.txt is a file"),
    ]
    for argv, what, why in cases:
        assert main(argv) == 2, argv
        line = _one_error(capsys, f"cobrax: error: {what} ")
        assert why in line and str(tmp_path) in line, (argv, line)
    assert f.read_text() == "keep me\n"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_output_folder_exits_2(tmp_path, capsys, no_work):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert main(["simulate", CFG, "--out", str(ro)]) == 2
        assert "Permission denied" in _one_error(capsys, "cobrax: error: output folder")
        assert main(["simulate", CFG, "--out", str(ro / "run")]) == 2
        _one_error(capsys, "cobrax: error: output folder")
    finally:
        ro.chmod(0o755)


def test_check_out_dir_probes_and_clears_creating_nothing(tmp_path):
    d = tmp_path / "a" / "b"
    io.check_out_dir(str(d), clear=("summary.json",))
    assert list(tmp_path.iterdir()) == []  # checked, not created: a refused run leaves nothing
    d.mkdir(parents=True)
    (d / "summary.json").write_text("{}")
    (d / "rollout.npz").write_text("x")
    io.check_out_dir(str(d), clear=("summary.json", "absent.json"))
    assert [p.name for p in d.iterdir()] == ["rollout.npz"]
    with pytest.raises(io.OutputError, match="b/rollout.npz: exists and is not a folder"):
        io.check_out_dir(str(d / "rollout.npz"))
    io.check_out_file(str(tmp_path / "c" / "x.json"))
    assert not (tmp_path / "c").exists()


def test_atomic_writers_give_the_usual_file_mode(tmp_path):
    old = os.umask(0o027)
    try:
        io.write_json(str(tmp_path / "a.json"), {"a": 1})
        io.write_text(str(tmp_path / "a.txt"), "x")
        io.write_csv(str(tmp_path / "a.csv"), ["a"], np.zeros((2, 1)))
    finally:
        os.umask(old)
    for p in tmp_path.iterdir():
        assert p.stat().st_mode & 0o777 == 0o640, p.name


# --------------------------------------------------------------------------- stale results


def test_rerun_clears_the_old_summary_before_any_work(tmp_path, capsys, monkeypatch):
    """A rerun into a used folder that dies at once (here Ctrl-C as the simulation is built)
    leaves no summary.json from the earlier run beside what it wrote."""
    import cobrax.simulate

    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text('{"old": true}')
    (out / "head.csv").write_text("old")

    def killed(cfg):
        assert not (out / "summary.json").exists()
        raise KeyboardInterrupt

    monkeypatch.setattr(cobrax.simulate, "make_simulation", killed)
    assert main(["simulate", CFG, "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert err.rstrip().splitlines()[-1] == "cobrax: interrupted" and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == ["head.csv"]


# --------------------------------------------------------------------------- configs


def test_empty_config_is_refused_naming_the_file(tmp_path, capsys):
    for text in ("", "# only a comment\n\n"):
        p = tmp_path / "empty.yaml"
        p.write_text(text)
        with pytest.raises(ConfigError, match=f"{p}: the config is empty"):
            load_config(str(p))
        assert main(["simulate", str(p), "--out", str(tmp_path / "run")]) == 2
        _one_error(capsys, f"cobrax: config error: {p}: the config is empty")
        assert main(["tumble", str(p), "--out", str(tmp_path / "run")]) == 2
        _one_error(capsys, f"cobrax: config error: {p}: the config is empty")
    assert not (tmp_path / "run").exists()


def test_config_warnings():
    assert config_warnings(load_config(CFG)) == []
    (w,) = config_warnings(load_config(CFG, ["sim.duration=2.5"]))
    assert w.startswith("sim.duration 2.5 s ends inside the gait's settle + ramp")
    assert "gait.t_settle 2 s + gait.t_ramp 1 s" in w and "settling phase" in w
    assert config_warnings(load_config(CFG, ["sim.duration=3.5"])) == []
    # make-recording and calibrate report no per-cycle metrics
    assert config_warnings(load_config(CFG, ["sim.duration=2.5"]), metrics=False) == []
    (w,) = config_warnings(load_config(CFG, ["terrain.rigid.mu_d=0.6"]))
    assert w.startswith("terrain.rigid.mu_d 0.6 > terrain.rigid.mu_s 0.5")
    # the rigid section is unused on other terrains
    cfg = load_config(CFG, ["terrain.rigid.mu_d=0.6", "terrain.model=compliant"])
    assert config_warnings(cfg) == []


def test_simulate_cli_streams(tmp_path, capsys, monkeypatch):
    """stdout: only the summary's JSON; stderr: the warnings, then the phases."""
    import cobrax.simulate

    keys = ["name", "terrain", "diverged", "divergence_reason", "net_displacement"]
    keys += ["displacement_per_cycle", "mean_speed", "heading_deg", "total_mean_normal_force"]
    keys += ["max_penetration", "steps", "wall_time_s"]

    def fake(cfg, out, progress=None):
        progress("simulating...")
        return dict.fromkeys(keys, 0.0) | {"diverged": False}

    monkeypatch.setattr(cobrax.simulate, "simulate", fake)
    argv = ["simulate", CFG, "--duration", "1", "--set", "terrain.rigid.mu_d=0.7"]
    assert main([*argv, "--out", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert set(json.loads(out)) == set(keys)
    lines = err.splitlines()
    assert lines[0].startswith("cobrax: warning: sim.duration 1 s ends inside")
    assert lines[1].startswith("cobrax: warning: terrain.rigid.mu_d 0.7 > ")
    assert lines[2].startswith("cobrax: building the simulation (rigid ground, 12 links)")
    assert lines[3] == "cobrax: simulating..."
    assert re.fullmatch(r"cobrax: done in \d+\.\d s", lines[4])
    assert lines[5].startswith(f"cobrax: outputs in {tmp_path}/")


# --------------------------------------------------------------------------- Ctrl-C


def test_ctrl_c_in_calibrate_names_resume(tmp_path, capsys, monkeypatch):
    import cobrax.calibrate
    import cobrax.calibrate.targets
    import cobrax.simulate

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(cobrax.simulate, "make_simulation", lambda cfg: None)
    monkeypatch.setattr(cobrax.calibrate.targets, "prepare", lambda *a, **k: None)
    monkeypatch.setattr(cobrax.calibrate, "calibrate", interrupted)
    out = tmp_path / "fit"
    argv = ["calibrate", CFG, "--recorded", "r.tum", "r2.tum", "--params", "mu_d"]
    argv += ["--set", "terrain.rigid.mu_d=0.7", "--set", "sim.duration=1", "--out", str(out)]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err
    # the two targets' warning once; no settle-phase warning (a fit reports no per-cycle metrics)
    assert [ln for ln in err.splitlines() if "warning" in ln] == [
        "cobrax: warning: terrain.rigid.mu_d 0.7 > terrain.rigid.mu_s 0.5: dynamic friction "
        "above static (the slip friction then rises with the slip speed)"
    ]
    last = err.rstrip().splitlines()[-1]
    assert last == (
        "cobrax: interrupted; rerun the same command with --resume to continue from the last "
        f"checkpoint in {out}/checkpoints"
    )


def test_ctrl_c_as_a_program_exits_130_at_once(tmp_path):
    """Run as the program (argv from sys.argv), the interrupt skips the interpreter's shutdown
    (os._exit): status 130, the message last, no traceback, atexit handlers not run."""
    import subprocess

    script = f"""
import atexit, sys
import cobrax.calibrate, cobrax.calibrate.targets, cobrax.simulate
from cobrax import cli

def interrupted(*a, **k):
    raise KeyboardInterrupt

cobrax.simulate.make_simulation = lambda cfg: None
cobrax.calibrate.targets.prepare = lambda *a, **k: None
cobrax.calibrate.calibrate = interrupted
atexit.register(lambda: print("shutdown ran", file=sys.stderr))
sys.argv = ["cobrax", "calibrate", {CFG!r}, "--recorded", "r.tum", "--params", "mu_d",
            "--out", {str(tmp_path / "fit")!r}]
sys.exit(cli.main())
"""
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 130, r.stderr
    assert r.stdout == "" and "Traceback" not in r.stderr and "shutdown ran" not in r.stderr
    assert r.stderr.rstrip().splitlines()[-1].startswith("cobrax: interrupted; rerun the same")


def test_tumble_and_calibrate_stdout_is_json(tmp_path, capsys, monkeypatch):
    """The rigid tumble's and calibrate's results: the whole JSON on stdout (the tumble's not cut
    at 4000 characters, without the config it echoes), the words on stderr."""
    import types

    import cobrax.calibrate
    import cobrax.calibrate.targets
    import cobrax.simulate
    import cobrax.tumbling

    big = {"name": "ring", "descent_distance": 2.2, "config": {"x": "y" * 5000}}
    big["log"] = list(range(2000))
    monkeypatch.setattr(cobrax.tumbling, "run_rigid_tumble", lambda raw, out, **k: dict(big))
    assert main(["tumble", "configs/tumble_rigid.yaml", "--out", str(tmp_path / "t")]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out) == {k: v for k, v in big.items() if k != "config"}
    assert err.splitlines()[-1] == f"cobrax: outputs in {tmp_path / 't'}/"

    report = dict(parameters={"mu_d": {"value": 0.3}}, best_loss=1e-9, iterations=4)
    report.update(stop_reason="converged", identifiability={"unidentifiable_parameters": ["k"]})
    report.update(uncertainty={"coverage_note": "SCM ground: use --interval bootstrap"})
    report.update(noise_check={"whitened": True, "at_noise_level": False, "note": "2.3x"})
    fake = types.SimpleNamespace(report=report)
    monkeypatch.setattr(cobrax.simulate, "make_simulation", lambda cfg: None)
    monkeypatch.setattr(cobrax.calibrate.targets, "prepare", lambda *a, **k: None)
    monkeypatch.setattr(cobrax.calibrate, "calibrate", lambda *a, **k: fake)
    fit = tmp_path / "fit"
    argv = ["calibrate", CFG, "--recorded", "r.tum", "--params", "mu_d", "--out", str(fit)]
    assert main(argv) == 0
    out, err = capsys.readouterr()
    assert json.loads(out) == {
        "parameters": {"mu_d": {"value": 0.3}},
        "best_loss": 1e-9,
        "iterations": 4,
        "stop_reason": "converged",
        "unidentifiable_parameters": ["k"],
        "at_noise_level": False,
    }
    assert err.splitlines()[-5:] == [
        "cobrax: stopped after 4 iterations: converged",
        "cobrax: unidentifiable from these data: k",
        "cobrax: note: SCM ground: use --interval bootstrap",
        "cobrax: note: 2.3x",
        f"cobrax: report in {fit}/calibration.json, plot in {fit}/fit.png",
    ]

"""benchmarks/run.py: a suite records each case's JSON, exit code and wall time atomically,
skips finished cases on a rerun, records a failing case and goes on, and names bad suites."""

import importlib.util
import json
import os
import sys

import pytest

_spec = importlib.util.spec_from_file_location(
    "bench_run", os.path.join(os.path.dirname(__file__), "..", "benchmarks", "run.py")
)
run = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(run)

WRITE = "import json, sys; json.dump({'value': float(sys.argv[2])}, open(sys.argv[1], 'w'))"


def _case(name, out, *args, timeout=60):
    return {"name": name, "argv": [sys.executable, "-c", *args], "json": out, "timeout": timeout}


def test_suite_records_resumes_and_survives_a_failure(tmp_path):
    a, b = str(tmp_path / "a.json"), str(tmp_path / "b.json")
    cases = [
        _case("ok", a, WRITE, a, "1.5"),
        _case("fails", b, "import sys; print('boom'); sys.exit(3)"),
    ]
    path = str(tmp_path / "suite" / "cpu.json")
    os.makedirs(os.path.dirname(path))
    logs = []
    rec = run.run_suite("demo", cases, path, log=logs.append)
    saved = json.load(open(path))
    assert saved == rec
    assert saved["cases"]["ok"]["rc"] == 0 and saved["cases"]["ok"]["result"] == {"value": 1.5}
    assert saved["cases"]["fails"]["rc"] == 3 and "boom" in saved["cases"]["fails"]["output_tail"]
    assert "device" in saved and "jax" in saved
    # a rerun keeps the finished case (its result file may be gone) and retries the failed one
    os.remove(a)
    logs.clear()
    rec = run.run_suite("demo", cases, path, log=logs.append)
    assert rec["cases"]["ok"]["result"] == {"value": 1.5}
    assert any("ok: done earlier, skipped" in m for m in logs)
    assert any("fails: rc 3" in m for m in logs)
    # a changed command is not the recorded case: it runs again
    cases[0] = _case("ok", a, WRITE, a, "2.5")
    rec = run.run_suite("demo", cases, path, log=logs.append)
    assert rec["cases"]["ok"]["result"] == {"value": 2.5}


def test_a_case_with_a_working_folder_starts_clean(tmp_path):
    """A cut-off calibration case leaves checkpoints in its folder; the next attempt must not
    find them (bench_calibrate.py refuses a folder with another run's checkpoints)."""
    work = tmp_path / "cal"
    (work / "checkpoints").mkdir(parents=True)
    (work / "checkpoints" / "3").write_text("left by a cut-off attempt")
    out = str(work / "r.json")
    check = f"import os, sys; sys.exit(5 if os.path.exists({str(work / 'checkpoints')!r}) else 0)"
    case = {**_case("cal", out, check), "fresh": str(work)}
    rec = run.run_suite("demo", [case], str(tmp_path / "cpu.json"), log=lambda m: None)
    assert rec["cases"]["cal"]["rc"] == 0
    assert not (work / "checkpoints").exists()
    # every calibration case of the real suites names its own folder, except the resumable one
    # (its progress is carried as state, so it must not start clean)
    cal = run.suites(False, str(tmp_path / "t"))["calibration"]
    fresh = [c for c in cal if not c.get("state")]
    assert fresh and all(c["fresh"] == os.path.dirname(c["json"]) for c in fresh)
    assert all(c.get("fresh") is None for c in cal if c.get("state"))


def test_state_carries_a_resumable_case_to_a_bare_machine(tmp_path):
    """A case that needs two attempts (a checkpoint counter, rc 3 until it reaches 2): with
    ``state_dir`` its checkpoint is kept after the first attempt and restored on a machine where
    the working copy is gone, so the second attempt finishes."""
    ckpt, out = tmp_path / "work" / "ckpt.txt", str(tmp_path / "r.json")
    step = (
        "import json, os, sys; p = sys.argv[1]; n = int(open(p).read()) + 1 if os.path.exists(p)"
        " else 1; os.makedirs(os.path.dirname(p), exist_ok=True); open(p, 'w').write(str(n));"
        " json.dump({'n': n}, open(sys.argv[2], 'w')); sys.exit(0 if n >= 2 else 3)"
    )
    case = {**_case("ring", out, step, str(ckpt), out), "state": [str(ckpt)]}
    path, state = str(tmp_path / "suite.json"), str(tmp_path / "state")
    logs = []
    rec = run.run_suite("demo", [case], path, log=logs.append, state_dir=state)
    assert rec["cases"]["ring"]["rc"] == 3 and rec["cases"]["ring"]["result"] == {"n": 1}
    assert (tmp_path / "state" / "ring" / "ckpt.txt").read_text() == "1"
    ckpt.unlink()  # the next machine starts bare
    rec = run.run_suite("demo", [case], path, log=logs.append, state_dir=state)
    assert rec["cases"]["ring"]["rc"] == 0 and rec["cases"]["ring"]["result"] == {"n": 2}
    assert any("restored" in m for m in logs) and any("kept" in m for m in logs)
    # without a state folder a bare machine starts the case from the beginning
    ckpt.unlink()
    rec = run.run_suite("demo", [case], path, force=True, log=logs.append)
    assert rec["cases"]["ring"]["result"] == {"n": 1}


def test_budget_leaves_cases_unstarted_and_timeout_is_recorded(tmp_path):
    path = str(tmp_path / "cpu.json")
    slow = _case("slow", str(tmp_path / "s.json"), "import time; time.sleep(30)", timeout=1)
    rec = run.run_suite("demo", [slow], path, log=lambda m: None)
    assert rec["cases"]["slow"]["rc"] == "timeout"
    logs = []
    rec = run.run_suite("demo", [slow], path, budget=10, log=logs.append)
    assert any("not started" in m for m in logs)


def test_every_suite_is_listed_and_a_bad_name_exits_2(capsys):
    assert run.main(["--list"]) == 0
    out = capsys.readouterr().out
    for s in ("throughput", "scm", "gradient", "calibration", "dem", "sweep", "tumble-full"):
        assert s in out
    for s, cases in run.suites(False, "/tmp/x").items():
        for c in cases:  # every case's program exists
            prog = c["argv"][1]
            assert prog == "-m" or os.path.exists(os.path.join(run.ROOT, prog)), (s, prog)
    assert run.main(["--suite", "nope"]) == 2
    assert "--suite" in capsys.readouterr().err


@pytest.mark.parametrize("quick", [True, False])
def test_suites_write_inside_the_tmp_folder(quick, tmp_path):
    for cases in run.suites(quick, str(tmp_path)).values():
        for c in cases:
            if c["name"] not in ("seed_case", "ring_dem_seed"):  # tumbling: resumable run folders
                assert c["json"].startswith(str(tmp_path))

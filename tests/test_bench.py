"""`cobrax bench` writes its JSON with the card, versions, dtype and numbers (tiny CPU case), and
rejects an unknown terrain before any work."""

import json

from cobrax.cli import main


def test_bench_writes_results_json(tmp_path):
    out = tmp_path / "bench.json"
    # a 6-link, 5-joint robot: compile time grows with the number of links (MJX unrolls the body
    # tree) and the JSON does not depend on it
    small = ["--set", "robot.n_links=6", "--set", "robot.length=0.85", "--set", "robot.mass=3.0"]
    rc = main(["bench", "--terrains", "rigid", "--batches", "2", "--steps", "5", "--repeats", "1",
               *small, "--out", str(out)])  # fmt: skip
    assert rc == 0
    res = json.loads(out.read_text())
    for key in ("device", "platform", "jax", "mujoco", "dtype", "throughput"):
        assert key in res
    assert res["sets"] == small[1::2]
    (row,) = res["throughput"]
    assert row["terrain"] == "rigid" and row["batch"] == 2 and row["steps"] == 5
    assert row["steps_per_s"] > 0 and row["wall_s"] > 0


def test_bench_rejects_unknown_terrain(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--terrains", "sand", "--out", str(out)]) == 2
    assert "unknown terrain 'sand'" in capsys.readouterr().err
    assert not out.exists()

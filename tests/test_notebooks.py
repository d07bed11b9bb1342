"""Notebooks run top to bottom in a fresh kernel, smaller than the QUICK size they are committed
at (TEST_SIZE); they are committed with the outputs of a QUICK run
(experiments/execute_notebooks.py), so a reader sees the plots."""

import os

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted(f for f in os.listdir("notebooks") if f.endswith(".ipynb"))

# Edits (old text -> new) of each notebook's first code cell, its size switch: shorter runs and
# fewer worlds than QUICK, at which every cell, plot and assert still applies. Each old text
# must occur exactly once, so a notebook whose knobs change fails here instead of silently
# running at its QUICK size.
TEST_SIZE = {
    # 2 s: 1 s of gait after the 0.5 s settle and 0.5 s ramp (summarize and the batch from 1 s)
    "01_quickstart.ipynb": [("DURATION = 4.0 if QUICK", "DURATION = 2.0 if QUICK")],
    # 2 x 2 soils (the extremes of K_phi) over one 2 s gait cycle after the 0.5 s start
    "02_soil_study.ipynb": [
        ("KPHI = [1e4, 5e4, 3e5]", "KPHI = [1e4, 3e5]"),
        ('SETS = ["sim.duration=3.5"', 'SETS = ["sim.duration=2.5"'),
    ],
    # 0.4 s of full gait after the 0.2 s settle and 0.2 s ramp; 2 LM steps
    "03_calibration.ipynb": [("[33.0], 1.0, 2, 3", "[33.0], 0.8, 2, 2")],
    "04_tumbling.ipynb": [("DURATION = 3.0 if QUICK", "DURATION = 2.0 if QUICK")],
}


# the two heaviest run with the slow checks (`pytest -m slow`), and their kernels compile
# optimised (run-bound: 45 + 53 s against 59 + 64 s at level 0; tests/conftest.py)
SLOW = {"02_soil_study.ipynb", "03_calibration.ipynb"}


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=[pytest.mark.slow, pytest.mark.run_bound]) if n in SLOW else n
        for n in NOTEBOOKS
    ],
)
def test_notebook_executes(name):
    path = os.path.join("notebooks", name)
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.get("execution_count") for c in code), (
        "commit notebooks executed (python experiments/execute_notebooks.py)"
    )
    assert any(o.get("output_type") == "display_data" for c in code for o in c.get("outputs", []))
    assert "QUICK = True" in code[0].source, "commit notebooks in QUICK mode"
    for old, new in TEST_SIZE[name]:
        assert code[0].source.count(old) == 1, (name, old)
        code[0].source = code[0].source.replace(old, new)
    for c in code:  # run afresh
        c.outputs, c.execution_count = [], None
    NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": "notebooks"}}
    ).execute()

"""Notebooks run top to bottom (QUICK mode) in a fresh kernel; they are committed with the
outputs of such a run (experiments/execute_notebooks.py), so a reader sees the plots."""

import os

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted(f for f in os.listdir("notebooks") if f.endswith(".ipynb"))


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_executes(name):
    path = os.path.join("notebooks", name)
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.get("execution_count") for c in code), (
        "commit notebooks executed (python experiments/execute_notebooks.py)"
    )
    assert any(o.get("output_type") == "display_data" for c in code for o in c.get("outputs", []))
    for c in code:  # run afresh
        c.outputs, c.execution_count = [], None
    NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": "notebooks"}}
    ).execute()

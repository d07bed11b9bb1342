"""Notebooks run top to bottom (QUICK mode) in a fresh kernel; they are committed without
outputs."""

import os

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted(f for f in os.listdir("notebooks") if f.endswith(".ipynb"))


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_executes(name):
    path = os.path.join("notebooks", name)
    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), (
        "commit notebooks without outputs"
    )
    NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": "notebooks"}}
    ).execute()

"""Execute the notebooks top to bottom and save them with their outputs (plots, tables, prints).

    python experiments/execute_notebooks.py                 # every notebooks/*.ipynb, as committed
    python experiments/execute_notebooks.py 01_quickstart   # one (name with or without .ipynb)

Each notebook runs in a fresh kernel from the ``notebooks/`` folder in the mode it is committed
in (``QUICK = True``: CPU-sized; set ``QUICK = False`` in its first code cell for the full run),
and is written back atomically only if every cell ran, so a failing notebook keeps its last good
outputs. The test suite executes the same notebooks again (``tests/test_notebooks.py``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import nbformat
from nbclient import NotebookClient

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NB_DIR = os.path.join(ROOT, "notebooks")
sys.path.insert(0, ROOT)


def execute(path: str, timeout: int = 1800) -> float:
    """Run ``path`` in a fresh kernel and save it with outputs; returns the wall seconds."""
    from cobrax.io import write_text

    nb = nbformat.read(path, as_version=4)
    t0 = time.perf_counter()
    NotebookClient(
        nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": NB_DIR}}
    ).execute()
    write_text(path, nbformat.writes(nb) + "\n")
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("names", nargs="*", help="notebooks to run (default: all)")
    ap.add_argument("--timeout", type=int, default=1800, help="seconds per cell")
    a = ap.parse_args(argv)
    names = a.names or sorted(f for f in os.listdir(NB_DIR) if f.endswith(".ipynb"))
    for n in names:
        path = os.path.join(NB_DIR, n if n.endswith(".ipynb") else n + ".ipynb")
        if not os.path.exists(path):
            ap.error(f"no notebook {path}")
        print(f"{os.path.basename(path)}: {execute(path, a.timeout):.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

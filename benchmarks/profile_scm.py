"""What bounds the SCM rollout? Time per step vs grid area at a fixed batch, and the optimised
HLO's operations that read or write whole grids.

    python benchmarks/profile_scm.py --batch 1024 --steps 200 --out DIR

If the step cost is per touched node (windows), a 9 x 8 m and a 3 x 2.4 m grid cost the same; if
it grows with the area, some operation streams whole grids every step. The HLO census lists, per
opcode, the instructions whose result is a whole batched grid (B, ny, nx) inside the compiled
program (copies, scatters, dynamic-update-slices, fusions), the usual suspects.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import os
import re
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402

from cobrax import bench  # noqa: E402
from cobrax.batch import batched_rollout  # noqa: E402
from cobrax.io import write_json  # noqa: E402


def census(hlo: str, shape: str) -> dict:
    pat = re.compile(r"=\s*" + re.escape(shape) + r"\{[^}]*\}\s+([\w-]+)\(")
    c = collections.Counter(m.group(1) for m in pat.finditer(hlo))
    return dict(c.most_common())


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--sizes", default="9.0x8.0,3.0x2.4")
    ap.add_argument("--out", default="runs/profile_scm")
    a = ap.parse_args(argv)
    rows = []
    for size in a.sizes.split(","):
        sx, sy = (float(v) for v in size.split("x"))
        sets = [f"terrain.scm.size=[{sx}, {sy}]", "terrain.scm.center=[0.85, 0.6]"]
        s = bench.simulation_for("scm", a.steps * 1e-3, sets=sets)
        params, axes = bench.variants(s, "scm", a.batch)
        fn = jax.jit(lambda p, s=s, axes=axes: batched_rollout(s.model, p, axes, s.qpos0)[1].xpos)
        compiled = fn.lower(params).compile()
        m = s.model.ground
        shape = f"f32[{a.batch},{m.ny},{m.nx}]"
        hlo = compiled.as_text()
        os.makedirs(a.out, exist_ok=True)
        with gzip.open(os.path.join(a.out, f"hlo_{m.ny}x{m.nx}.txt.gz"), "wt") as f:
            f.write(hlo)
        _, dt = bench.time_call(compiled, (params,), 2)
        r = {
            "grid": [m.ny, m.nx],
            "batch": a.batch,
            "steps": s.model.n_steps,
            "ms_per_step": 1e3 * dt / s.model.n_steps,
            "steps_per_s": a.batch * s.model.n_steps / dt,
            "grid_bytes_per_world": m.state_bytes(),
            "whole_grid_ops": census(hlo, shape),
        }
        print(r, flush=True)
        rows.append(r)
        write_json(os.path.join(a.out, "profile_scm.json"), {**bench.device_meta(), "rows": rows})


if __name__ == "__main__":
    main()

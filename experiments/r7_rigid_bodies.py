"""R7's peak force against the rolling body on rigid ground (docs/model.md §6–§7): does the choice
of rigid body decide "DEM attenuates peak impact forces relative to stiff ground"?

The tumbling comparison (tumbling_terrains.py) rolls the seed's equivalent wheel, a fine 36-gon
of capsules, on the rigid incline. The seed's rigid model (Simscape) rolled COBRA's closed ring
of 12 links, whose corners strike the ground once per link. This script runs the rigid case of
tumbling_terrains.py (24°, prescribed ω = π/4, Simscape law, 14 s, forces in the same 5 ms
means, the first second skipped) with three bodies and prints the same metrics:

* ``wheel36``: the wheel of the tumbling experiment (r 0.20 m);
* ``polygon12``: a 12-sided ring of 4 cm capsules with the wheel's rolling perimeter;
* ``ring12_robot``: COBRA's ring, 12 links of 1.7/12 m, 4 cm capsules (circumradius 0.27 m).

    python experiments/r7_rigid_bodies.py --out docs/results/r7_rigid_bodies   # ~20 s CPU
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

import tumbling_terrains as tt  # noqa: E402

import cobrax  # noqa: E402,F401
from cobrax import io  # noqa: E402

BODIES = {
    "wheel36": {},
    "polygon12": {"kind": "wheel", "n_links": 12, "link_radius": 0.04},
    "ring12_robot": {"kind": "ring", "n_links": 12, "link_radius": 0.04},
}
KEYS = ("distance_descended", "mean_downslope_speed", "mean_normal_force", "peak_normal_force",
        "peak_normal_force_1kHz", "com_height_oscillation", "support_lost_fraction")  # fmt: skip


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/r7_rigid_bodies", help="r7_rigid_bodies.json goes here")
    ap.add_argument("--runs", default="runs/r7_rigid_bodies", help="each body's tumble run")
    ap.add_argument("--duration", type=float, default=14.0)
    args = ap.parse_args(argv)
    results = {}
    for name, body in BODIES.items():
        raw = tt.rigid_raw(args.duration)
        raw["body"] = {**raw["body"], **body}
        m, _ = tt.run_ground(raw, os.path.join(args.runs, name), t_skip=1.0)
        results[name] = {k: m[k] for k in KEYS} | {"body": raw["body"]}
        print(f"{name:13s} {m['distance_descended']:.3f} m, peak F_n {m['peak_normal_force']:.1f} N"
              f" (5 ms), {m['peak_normal_force_1kHz']:.1f} N (1 kHz)")  # fmt: skip
    io.write_json(os.path.join(args.out, "r7_rigid_bodies.json"), results)
    return results


if __name__ == "__main__":
    main()

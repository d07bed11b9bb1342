"""How much a DEM tumbling run's bed moves, from its snapshots (issue 6: is the 24° bed at rest?).

    python benchmarks/dem_bed_motion.py RUN_DIR [--json OUT]

RUN_DIR is a ``cobrax tumble`` output directory (``bed.npz`` may be elsewhere: ``--bed``). For
each ``snapshots/snap_*.npz``: the fraction of clumps faster than 1 cm/s, the mean down-slope
velocity and displacement (since the settled bed) of the top 10 % of clumps farther than 0.5 m
from the wheel, the mean displacement of all clumps, and the largest speed. Also prints the
settling metadata of the bed and the wheel's slip at each logged second.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from cobrax.dem.bed import load_bed  # noqa: E402
from cobrax.io import write_json  # noqa: E402


def bed_motion(run_dir: str, bed_path: str | None = None) -> dict:
    bed = load_bed(bed_path or os.path.join(run_dir, "bed.npz"))
    p0 = np.asarray(bed.pos, np.float64)
    rows = []
    for f in sorted(glob.glob(os.path.join(run_dir, "snapshots", "snap_*.npz"))):
        with np.load(f, allow_pickle=False) as z:
            p, v, w, t = z["pos"], z["vel"], z["wheel_pos"], float(z["t"])
        sp = np.linalg.norm(v, axis=1)
        top = p[:, 2] > np.percentile(p[:, 2], 90)
        far = top & (np.abs(p[:, 0] - w[0]) > 0.5)
        d = p - p0
        rows.append(
            dict(
                t=t,
                wheel_x=float(w[0]),
                frac_faster_1cm_s=float(np.mean(sp > 0.01)),
                top_far_mean_vx=float(v[far, 0].mean()),
                top_far_mean_dx=float(d[far, 0].mean()),
                all_mean_dx=float(d[:, 0].mean()),
                max_speed=float(sp.max()),
            )
        )
    out = dict(run_dir=run_dir, bed=bed.meta, snapshots=rows)
    log = os.path.join(run_dir, "log.npz")
    if os.path.exists(log):
        with np.load(log, allow_pickle=False) as z:
            cols, lg = [str(c) for c in z["columns"]], z["log"]
        i_t, i_d, i_s = cols.index("t"), cols.index("distance"), cols.index("slip")
        sec = [r for r in lg if r[i_t] > 0 and abs(r[i_t] - round(r[i_t])) < 1e-6]
        out["wheel"] = [
            dict(t=float(r[i_t]), distance=float(r[i_d]), slip=float(r[i_s])) for r in sec
        ]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--bed", default=None)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    out = bed_motion(a.run_dir, a.bed)
    m = out["bed"]
    print(f"bed: {m.get('n_clumps')} clumps, settled={m.get('settled')} after "
          f"{m.get('settle_time')} s, final max speed {m.get('final_max_speed')}")  # fmt: skip
    for r in out["snapshots"]:
        print("t={t:5.2f} wheel x={wheel_x:.3f} moving>1cm/s {frac_faster_1cm_s:.3f} "
              "top-far vx {top_far_mean_vx:+.4f} dx {top_far_mean_dx:+.4f} "
              "all dx {all_mean_dx:+.4f} max speed {max_speed:.3f}".format(**r))  # fmt: skip
    for r in out.get("wheel", []):
        print("t={t:5.2f} distance {distance:.3f} m slip {slip:+.3f}".format(**r))
    if a.json:
        write_json(a.json, out)


if __name__ == "__main__":
    main()

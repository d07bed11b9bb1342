"""Terrain figures: permanent sinkage, deepest sinkage and a pressure snapshot around the path."""

from __future__ import annotations

import numpy as np


def _crop(model, path_xy, margin=0.4):
    x0, x1, y0, y1 = model.extent()
    lo = np.nanmin(path_xy, axis=0) - margin - 0.3
    hi = np.nanmax(path_xy, axis=0) + margin + 0.3
    ix0 = int(np.clip((lo[0] - x0) / model.spacing, 0, model.nx - 1))
    ix1 = int(np.clip((hi[0] - x0) / model.spacing, 1, model.nx))
    iy0 = int(np.clip((lo[1] - y0) / model.spacing, 0, model.ny - 1))
    iy1 = int(np.clip((hi[1] - y0) / model.spacing, 1, model.ny))
    ext = (
        x0 + ix0 * model.spacing,
        x0 + (ix1 - 1) * model.spacing,
        y0 + iy0 * model.spacing,
        y0 + (iy1 - 1) * model.spacing,
    )
    return (slice(iy0, iy1), slice(ix0, ix1)), ext


def plot_terrain(model, fields: dict, link_xyz: np.ndarray):
    """fields: ``final_sinkage``, ``final_max_sinkage`` (ny, nx) and ``snap_pressure``
    (n, ny, nx), as written to rollout.npz; link_xyz: (T, nlink, 3) link positions (link 0 =
    head, whose path is drawn)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    link_xyz = np.asarray(link_xyz)
    head_xy = link_xyz[:, 0, :2]
    sl, ext = _crop(model, link_xyz[..., :2].reshape(-1, 2), margin=0.0)
    panels = [
        ("final_sinkage", "permanent sinkage (mm)", 1e3, "RdBu_r"),
        ("final_max_sinkage", "deepest sinkage (mm)", 1e3, "viridis"),
    ]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6))
    for a, (key, title, scale, cmap) in zip(ax[:2], panels):
        img = fields[key][sl] * scale
        if cmap == "RdBu_r":
            v = max(np.nanmax(np.abs(img)), 1e-6)
            im = a.imshow(img, origin="lower", extent=ext, cmap=cmap, vmin=-v, vmax=v)
        else:
            im = a.imshow(img, origin="lower", extent=ext, cmap=cmap)
        fig.colorbar(im, ax=a, shrink=0.8)
        a.plot(head_xy[:, 0], head_xy[:, 1], "k-", lw=0.6)
        a.set_title(title)
        a.set_xlabel("x (m)")
        a.set_ylabel("y (m)")
    p = fields["snap_pressure"]
    i = int(np.argmax(p.reshape(p.shape[0], -1).max(axis=1)))
    im = ax[2].imshow(p[i][sl] / 1e3, origin="lower", extent=ext, cmap="magma")
    fig.colorbar(im, ax=ax[2], shrink=0.8, label="kPa")
    ax[2].set_title(f"pressure snapshot {i + 1}/{p.shape[0]}")
    fig.tight_layout()
    return fig

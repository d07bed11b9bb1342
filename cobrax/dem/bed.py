"""Granular-bed preparation: HCP lattice fill, settling under gravity, atomic ``.npz`` IO
(docs/dem.md §1.2 HCPSampler, §3.1).

The fill is paid once: :func:`get_bed` loads a saved bed whose metadata match the request and
otherwise prepares and saves one. Beds are flat (settled under vertical gravity); the slope is
made later by tilting gravity (docs/dem.md §3.1).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from cobrax import io
from cobrax.dem import simulate as sim
from cobrax.dem.clumps import ClumpTemplate, random_quaternions
from cobrax.dem.neighbors import Grid


def hcp_points(lo, hi, spacing: float) -> np.ndarray:
    """Hexagonal close-packed lattice points (M, 3) inside the box [lo, hi] with nearest-neighbour
    distance ``spacing``: row pitch s√3/2, layer pitch s√(2/3), density √2/s³ (DEME HCPSampler)."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    s = float(spacing)
    dy, dz = s * np.sqrt(3.0) / 2.0, s * np.sqrt(2.0 / 3.0)
    nz = int(np.floor((hi[2] - lo[2]) / dz)) + 1
    ny = int(np.floor((hi[1] - lo[1]) / dy)) + 1
    nx = int(np.floor((hi[0] - lo[0]) / s)) + 1
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    x = lo[0] + i * s + 0.5 * s * ((j + k) % 2)
    y = lo[1] + j * dy + (s / (2.0 * np.sqrt(3.0))) * (k % 2)
    z = lo[2] + k * dz
    pts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    keep = np.all((pts >= lo - 1e-12) & (pts <= hi + 1e-12), axis=1)
    return pts[keep]


@dataclass
class Bed:
    """A settled bed: pos (Nc, 3), quat (Nc, 4), and ``meta`` (template name, scale, domain,
    density, ... as plain JSON-able values)."""

    pos: np.ndarray
    quat: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def n_clumps(self) -> int:
        return len(self.pos)

    def surface_height(self, r_sphere: float, x_range=None) -> float:
        """Mean height of the top layer: the 95th percentile of sphere-top heights (z + r) of the
        clump centres within ``x_range``."""
        z = self.pos[:, 2]
        if x_range is not None:
            m = (self.pos[:, 0] >= x_range[0]) & (self.pos[:, 0] <= x_range[1])
            z = z[m]
        return float(np.percentile(z, 95) + r_sphere)


def save_bed(path, bed: Bed) -> None:
    """Write atomically (:func:`cobrax.io.write_npz`: temp file, then rename)."""
    io.write_npz(os.fspath(path), pos=bed.pos, quat=bed.quat, meta=np.asarray(json.dumps(bed.meta)))


def load_bed(path) -> Bed:
    with np.load(os.fspath(path), allow_pickle=False) as z:
        return Bed(np.asarray(z["pos"]), np.asarray(z["quat"]), json.loads(str(z["meta"])))


def fill_hcp(template: ClumpTemplate, domain, fill_height: float, spacing: float, seed: int):
    """Clump centres on an HCP lattice of pitch ``spacing`` (m; DEME demos use 2.2–3 × the clump
    scale, the seed 2.7 × 0.02), kept one clump extent from every wall, with random
    orientations. Returns (pos (Nc, 3), quat (Nc, 4))."""
    r_ext = float(np.max(np.linalg.norm(template.local, axis=1) + template.radius))
    if spacing < 2 * r_ext:
        raise ValueError(f"bed.spacing {spacing:g} m < clump extent {2 * r_ext:g} m (overlaps)")
    lo = np.array([r_ext, r_ext, r_ext])
    hi = np.array([domain[0] - r_ext, domain[1] - r_ext, fill_height])
    pts = hcp_points(lo, hi, spacing)
    rng = np.random.default_rng(seed)
    return pts, random_quaternions(rng, len(pts))


def bed_model(
    template: ClumpTemplate,
    n_clumps: int,
    domain,
    height: float,
    K=32,
    W=12,
    skin=None,
    rebuild_every=40,
    build_chunk=32768,
) -> sim.DEMModel:
    """DEMModel for a bed in the box [0, domain] with the cell grid up to ``height`` (spheres above
    are clipped into the top cells, which stays correct; see neighbors.py)."""
    r_max = float(np.max(template.radius))
    skin = 0.1 * r_max if skin is None else skin
    grid = Grid.covering([0.0, 0.0, 0.0], [domain[0], domain[1], height], 2.0 * r_max + skin)
    return sim.DEMModel(
        n_clumps,
        template,
        grid,
        K=K,
        W=W,
        skin=skin,
        rebuild_every=rebuild_every,
        n_planes=5,
        build_chunk=build_chunk,
    )


def settle(
    template,
    mat,
    pos,
    quat,
    domain,
    density,
    dt,
    settle_time,
    g=9.8,
    v0=0.05,
    rebuild_every=40,
    K=32,
    W=12,
    skin=None,
    v_tol=None,
    min_time=0.0,
    frame_time=0.05,
    progress=False,
    dtype=jnp.float32,
):
    """Settle clumps under vertical gravity g, starting with a downward velocity v0 (DEME demos
    use 0.05 m/s), with the physical contact damping only (CoR; no artificial damping, as in
    DEME's bed-preparation demos).

    Stopping rule: if ``v_tol`` is None, run ``settle_time`` s. Otherwise run frames of
    ``frame_time`` s until, after at least ``min_time`` s, the largest clump speed is below
    ``v_tol`` m/s (the bed is at rest, rattlers included), with ``settle_time`` as the upper
    bound. ``info["settled"]`` says whether the criterion was met. Returns (pos, quat, info).
    """
    n = len(pos)
    height = float(np.max(pos[:, 2])) + 2 * float(np.max(template.radius))
    model = bed_model(template, n, domain, height, K=K, W=W, skin=skin, rebuild_every=rebuild_every)
    params = sim.make_params(
        template,
        mat,
        density,
        dt,
        [0.0, 0.0, -g],
        sim.box_planes(domain[0], domain[1], dtype=dtype),
        dtype=dtype,
    )
    vel = np.zeros((n, 3))
    vel[:, 2] = -v0
    state = sim.init_state(model, pos, quat, vel=vel, dtype=dtype)
    n_chunks = max(1, int(round(frame_time / (dt * rebuild_every))))
    f_dt = n_chunks * rebuild_every * dt
    n_frames = max(1, int(np.ceil(settle_time / f_dt - 1e-9)))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_frames, desc="settling bed", unit="frame")
    ke, vmax = [], []
    frames = 0
    settled = False
    while frames < n_frames:
        n_ch = (n_chunks * rebuild_every) // model.rebuild_every  # rebuild_every may be halved
        model, state, err = sim.run_frames(model, params, state, 1, n_ch)
        if err:
            raise RuntimeError(f"bed settling failed: {err}")
        frames += 1
        v = np.asarray(state.vel)
        sp = np.linalg.norm(v, axis=1) if n else np.zeros(1)
        ke.append(float(0.5 * np.sum(v * v) * template.mass(density)))
        vmax.append(float(np.max(sp)))
        if bar:
            bar.update(1)
        if v_tol is not None and frames * f_dt >= min_time - 1e-12 and vmax[-1] < v_tol:
            settled = True
            break
    if bar:
        bar.close()
    info = {
        "settle_time": frames * f_dt,
        "settled": bool(settled) if v_tol is not None else None,
        "v_tol": v_tol,
        "final_kinetic_energy": ke[-1] if ke else 0.0,
        "final_max_speed": vmax[-1] if vmax else 0.0,
        "K": model.K,
        "W": model.W,
        "skin": model.skin,
        "rebuild_every": model.rebuild_every,
    }
    return np.asarray(state.pos, np.float64), np.asarray(state.quat, np.float64), info


def prepare_bed(
    template,
    mat,
    domain,
    fill_height,
    density,
    dt,
    settle_time,
    spacing,
    seed=0,
    progress=False,
    dtype=jnp.float32,
    extra_meta=None,
    **settle_kw,
) -> Bed:
    """HCP fill up to ``fill_height`` + settling (``settle_kw`` go to :func:`settle`: v_tol,
    min_time, K, W, skin, rebuild_every, ...); returns a :class:`Bed` with metadata."""
    pos, quat = fill_hcp(template, domain, fill_height, spacing, seed)
    pos, quat, info = settle(
        template,
        mat,
        pos,
        quat,
        domain,
        density,
        dt,
        settle_time,
        progress=progress,
        dtype=dtype,
        **settle_kw,
    )
    r = float(np.max(template.radius))
    bed = Bed(pos, quat)
    phi_vol = len(pos) * template.volume
    top = bed.surface_height(r)
    meta = {
        "template": template.name,
        "n_clumps": int(len(pos)),
        "domain": list(map(float, domain)),
        "fill_height": float(fill_height),
        "density": float(density),
        "seed": int(seed),
        "spacing": float(spacing),
        "surface_height": top,
        "solid_fraction": float(phi_vol / (domain[0] * domain[1] * top)),
        **info,
    }
    meta.update(extra_meta or {})
    bed.meta = meta
    return bed


def get_bed(path, request: dict, make) -> tuple[Bed, bool]:
    """Load the bed at ``path`` if its metadata contain ``request`` (a dict of JSON values),
    else call ``make()`` and save it. Returns (bed, loaded_from_cache)."""
    if path and os.path.exists(path):
        bed = load_bed(path)
        if all(bed.meta.get(k) == v for k, v in request.items()):
            return bed, True
    bed = make()
    bed.meta.update(request)
    if path:
        save_bed(path, bed)
    return bed, False

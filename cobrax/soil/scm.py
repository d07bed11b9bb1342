"""SCM (Soil Contact Model) deformable terrain in pure JAX, following Chrono's ``SCMTerrain``
(docs/scm.md describes the algorithm; section numbers below refer to it).

Grid. Nodes ``(ix, iy)`` at ``(x0 + ix*d, y0 + iy*d)``, arrays shaped ``(ny, nx)``; with the
default 9 x 8 m at d = 0.02 m, ``nx, ny = 450, 400`` and node (nx//2, ny//2) sits at the grid
centre (Chrono puts node (0, 0) at the SCM origin). State (:class:`SCMState`): current level,
initial level, plastic sinkage s_p, yield pressure sigma_y, shear displacement j, pressure and
shear stress of the last step, plus window bookkeeping and overflow counters.

Per step (explicit coupling: forces from the state at t_n, docs/scm.md §1):

1. **Windows.** Each body b owns a static W x W window of nodes centred on its centre node
   (``lax``-style gathers with traced offsets). All per-step work happens in the windows, so the
   cost is ``n_bodies * W^2`` nodes whatever the grid size. For every window node the vertical ray
   (§2.2, window [h - 0.4, h + test_height], exact analytic geometry from
   :mod:`cobrax.soil.raycast`) is tested against every body that can reach the window (its
   bounding box overlaps the window's box of nodes and levels; at most ``candidates`` bodies,
   more are counted in ``state.crowded``; 0 tests all bodies); the node belongs to the body with
   the lowest hit, and only that body's window processes it. Updates are scattered back as
   **deltas with scatter-add**, so overlapping windows of neighbouring links are well defined and
   every hit node is updated exactly once. A body whose footprint (world AABB) is not inside its
   window while it is within test height of the soil increments ``state.overflow``; one whose
   footprint leaves the grid increments ``state.off_grid``. Nothing is clipped silently.
2. **Patch and b** (§2.3): see *deviations* (docs/scm.md §7).
3. **Per-node law** (§2.4), :func:`node_law`: elastic trial K(s - s_p); skip if < 0;
   Bekker (K_c/b + K_phi) s^n if the trial exceeds sigma_y, then sigma_y, s_p updated; damping
   R(-v_n) added after the yield logic (unclamped); Mohr-Coulomb tau_max = c + sigma tan(phi) and
   Janosi tau = tau_max (1 - exp(-j/k)) with j += |v_t| dt (never reset); node force
   A_c (sigma N + tau T) with N the undeformed surface normal and T opposite to the slip; moment
   about the COM with the lever arm from the node at its old level.
4. **Bulldozing** (§2.5) optionally, :mod:`cobrax.soil.bulldozing`.

Deliberate deviations from Chrono, and why:

* **Patches are per body**, and b = 2A/L uses the *span polygon* of the body's hit nodes
  (per grid row the leftmost and rightmost hit node, the polygon through those end points; the
  same per column; the one with the larger area) instead of the convex hull of a 4-connected
  component. Exact for axis-aligned rectangles of nodes (a plate: A = (m-1)^2 d^2,
  L = 4 (m-1) d as in Chrono) and for capsules at 0, 45, 90 degrees yaw; for other yaws b is
  under-estimated by up to 6.1 % (mean 1.7 %), measured in ``tests/test_scm_patch.py`` against a
  NumPy flood-fill + convex-hull reference on COBRA-link capsule footprints. (Rows alone: up
  to 22 %.) Chrono merges touching patches of different bodies;
  we never do, because a connected-component labelling over overlapping windows needs an
  iterative propagation per step. For the snake the K_c/b term is ~1 % of K_phi (seed sand), so
  the difference is small. A < 1e-6 m^2 gives 1/b = 0 as in Chrono.
* **Zero slip**: Chrono's normalise returns T = (1, 0, 0) for exactly zero tangential velocity,
  giving a resting body a spurious +x shear force once j > 0; we use T = 0 there.
* **Rays starting inside a body** (entry below h - 0.4) count as no hit (Bullet behaviour).
* **Bulldozing** is Jacobi (all fluxes from the same levels) and exactly conservative; see
  :mod:`cobrax.soil.bulldozing`.
* Only bodies passed to ``step`` are hit (Chrono hits any collision model, docs/scm.md §4 item 10).

Non-smooth points of the exact law and what we do about them (requirement: differentiability in
K_phi, K_c, n, c, phi, k, K, R):

* contact onset (sigma_trial < 0 skips the node) and the yield switch (sigma_trial > sigma_y) are
  branch selections; along a rollout the gradient is that of the branch taken (finite). Damping
  makes the force jump by A_c R |v_n| at onset. With ``sharpness`` (1/m, config field) both gates
  become sigmoids, ``sigmoid(beta (s - s_p))`` and ``sigmoid(beta (sigma_trial - sigma_y)/K)``;
  ``sharpness=None`` (default) is the exact law, the limit beta -> inf. The gradient tests pass
  with the exact law.
* s^n at s = 0 has infinite slope for n < 1: :func:`cobrax.mathx.safe_pow` (zero gradient at 0).
* |v_t| at zero slip: :func:`cobrax.mathx.safe_norm`. Grazing rays: safe square roots.
* The shear direction T = -v_t/|v_t| has a derivative of size tau/|v_t| at low slip: exact per
  step, but it makes the tangents of a rollout grow without bound (measured for Gait 1 on seed
  sand, d(head displacement)/d(yaw amplitude): forward mode = central FD (1e-7) to 1e-8 at
  0.5 s, ~1e4x too large at 2 s, 1e11 at 4 s). ``slip_eps`` (m/s, config field) uses
  -v_t / max(|v_t|, slip_eps): with 0.01 the same derivative matches FD (1e-7) over 2 and 4 s.
  ``slip_eps=0`` (default) is the exact law.
* Mohr-Coulomb is not capped separately in SCM: tau = tau_max (1 - exp(-j/k)) is smooth in j.
* The hit set and b are piecewise constant in the body pose (discrete grid): no gradient flows
  through the choice of nodes, only through the per-node values.
* Smooth formulation (config, widths in m, 0 = exact; each tends to the exact law as its width
  -> 0, ``tests/test_scm_smoothing.py``): ``contact_ramp`` (node force and j increment ramp in
  over the first w of elastic trial penetration s - s_p), ``damping_ramp`` (only the damping),
  ``owner_ramp`` (a node hit by several bodies shares its force by softmin of their hit heights,
  :meth:`SCMModel._shared_forces`), ``bulldozing.touch_ramp`` (weights for the touched set, its
  boundary and the erosion domain, :func:`cobrax.soil.bulldozing.bulldoze`). What each removes of
  the roughness of a rollout is measured with ``experiments/scm_gradient_usefulness.py``
  (:mod:`cobrax.gradcheck`, README "Gradients through SCM").
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cobrax.contact.base import Kinematics, LinkShape, TerrainOutput
from cobrax.contact.ground import Surface, SurfaceParams, make_surface
from cobrax.mathx import safe_norm, safe_pow, smoothstep
from cobrax.soil import bulldozing as bz
from cobrax.soil import tiles, windows
from cobrax.soil.config import SCMConfig
from cobrax.soil.params import (
    FIELDS,
    SoilParams,
    check_soil_values,
    get_preset,
    nonpassive_message,
)
from cobrax.soil.raycast import KINDS, MISS, body_extent, footprint_aabb, in_window, ray_body

TEST_DOWN = 0.4  # Chrono: test_offset_down 0.5 m minus test_offset_up 0.1 m below the surface
CULL_MARGIN = 0.25  # grid spacings added to each body's AABB before the window-reach test


class SCMParams(NamedTuple):
    """Traced parameters: soil (scalars or (ny, nx) for ``spatial_fields``) and the initial
    surface (normals of the undeformed terrain, initial level)."""

    soil: SoilParams
    surface: SurfaceParams


class SCMState(NamedTuple):
    """Per-world grid state. Grid arrays (ny, nx) with ``storage: dense``; with ``storage:
    tiles`` each is a flat pool (capacity size²,) of tiles, ``level`` and ``level0`` relative to
    the undeformed surface (:mod:`cobrax.soil.tiles`; :meth:`SCMModel.grid_state` gives the dense
    fields of either). ``origin`` (nbody, 2) int32 window origins of the last step (ix, iy), to
    reset its pressure; ``overflow`` / ``off_grid`` () int32 counts of body-steps whose footprint
    left its window / the grid; ``crowded`` () int32 count of window-steps where more bodies
    could reach a window than ``SCMModel.candidates``; ``table`` (nty, ntx) int32 the tiles'
    pool slots (-1: never worked; (0, 0) for the dense grid), ``tiles_used`` () int32 the slots
    handed out, ``tiles_full`` () int32 tile allocations that found the pool full. ``overflow``,
    ``off_grid``, ``crowded`` and ``tiles_full`` must stay 0 for valid results."""

    level: jax.Array
    level0: jax.Array
    sp: jax.Array
    sy: jax.Array
    j: jax.Array
    sigma: jax.Array
    tau: jax.Array
    origin: jax.Array
    overflow: jax.Array
    off_grid: jax.Array
    crowded: jax.Array
    table: jax.Array
    tiles_used: jax.Array
    tiles_full: jax.Array


class Patch(NamedTuple):
    area: jax.Array
    perimeter: jax.Array
    oob: jax.Array  # 1/b = L / (2A), 0 for A < 1e-6 m^2


def row_span_patch(mask, d):
    """Area, perimeter and 1/b of the row-span polygon of the True nodes of ``mask`` (..., R, C)
    (rows along y, columns along x, spacing d): through the first and last node of each row."""
    R, C = mask.shape[-2:]
    cidx = jnp.arange(C)
    anyr = jnp.any(mask, axis=-1)
    cmin = jnp.min(jnp.where(mask, cidx, C), axis=-1)
    cmax = jnp.max(jnp.where(mask, cidx, -1), axis=-1)
    w = jnp.where(anyr, cmax - cmin, 0.0) * d
    pair = anyr[..., :-1] & anyr[..., 1:]
    area = jnp.sum(jnp.where(pair, 0.5 * d * (w[..., :-1] + w[..., 1:]), 0.0), axis=-1)
    dl = (cmin[..., 1:] - cmin[..., :-1]) * d
    dr = (cmax[..., 1:] - cmax[..., :-1]) * d
    sides = jnp.sqrt(d * d + jnp.where(pair, dl, 0.0) ** 2) + jnp.sqrt(
        d * d + jnp.where(pair, dr, 0.0) ** 2
    )
    ridx = jnp.arange(R)
    first = jnp.min(jnp.where(anyr, ridx, R), axis=-1)
    last = jnp.max(jnp.where(anyr, ridx, -1), axis=-1)
    wsel = lambda r: jnp.take_along_axis(w, jnp.clip(r, 0, R - 1)[..., None], axis=-1)[..., 0]
    ends = jnp.where(last > first, wsel(first) + wsel(last), 2.0 * wsel(first))
    perim = jnp.sum(jnp.where(pair, sides, 0.0), axis=-1) + jnp.where(jnp.any(anyr, -1), ends, 0.0)
    ok = area >= 1e-6
    oob = jnp.where(ok, perim / (2.0 * jnp.where(ok, area, 1.0)), 0.0)
    return Patch(area, perim, oob)


def span_patch(mask, d):
    """Patch of a hit mask (..., R, C): the row-span or the column-span polygon, whichever has
    the larger area (both lie inside the convex hull of the nodes; the larger is closer to it)."""
    pr = row_span_patch(mask, d)
    pc = row_span_patch(jnp.swapaxes(mask, -1, -2), d)
    use_r = pr.area >= pc.area
    return Patch(*(jnp.where(use_r, a, b) for a, b in zip(pr, pc)))


class NodeResult(NamedTuple):
    level: jax.Array
    sp: jax.Array
    sy: jax.Array
    j: jax.Array
    sigma: jax.Array  # pressure including damping (0 where not loaded)
    tau: jax.Array  # Janosi shear stress
    weight: jax.Array  # 1 where the node was processed (loaded), 0 else (sigmoid if smoothed)
    s: jax.Array  # total sinkage of processed nodes


def node_law(soil: SoilParams, hit, z_hit, level, level0, sp, sy, j, ca, vn, vt, oob, dt,
             sharpness=None, passive=False, contact_ramp=0.0,
             damping_ramp=0.0) -> NodeResult:  # fmt: skip
    """Chrono's per-node update (docs/scm.md §2.4, steps 2-11), elementwise on broadcastable
    arrays. hit: bool, node hit by its owner body; z_hit: hit z; level/level0/sp/sy/j: node state;
    ca = n0.z; vn = v.N; vt = |v_t|; oob = 1/b of the node's patch; dt step.

    s* = ca (level0 - z_hit);  sigma_t = K (s* - s_p), K = max(K, K_phi)
    skip if sigma_t < 0; else level = z_hit, j += vt dt and
    if sigma_t > sigma_y: sigma = (K_c oob + K_phi) s*^n, sigma_y = sigma, s_p = s* - sigma/K
    else: sigma = sigma_t;  then sigma += R (-vn);  tau = (c + sigma tan phi)(1 - exp(-j/k)).

    passive=True (config ``terrain.scm.node_law: passive``) caps the plastic branch at the elastic
    trial, sigma = min(Bekker, sigma_t), so s_p never decreases. Chrono's law (passive=False)
    sets sigma = Bekker even where Bekker exceeds sigma_t, i.e. wherever K s < (K_c/b + K_phi)
    s^n (n < 1, s below :func:`cobrax.soil.params.nonpassive_sinkage`): s_p then falls below
    zero and a load/unload cycle returns more work than it took (the node is an energy source).
    With K >> K_phi that region is microscopic (56 um for seed sand) and both laws agree.

    contact_ramp > 0 (m): the returned sigma and tau and the increment of j are multiplied by
    smoothstep(s - s_p, contact_ramp); damping_ramp > 0 (m): only the damping R(-v_n) is. The
    other state updates are the exact ones; both tend to the exact law as the width -> 0.
    """
    K = jnp.maximum(soil.K, soil.K_phi)
    s = ca * (level0 - z_hit)
    sig_t = K * (s - sp)
    bek = (soil.K_c * oob + soil.K_phi) * safe_pow(s, soil.n)
    if passive:
        bek = jnp.minimum(bek, jnp.maximum(sig_t, 0.0))
    if sharpness is None:
        w = (hit & (sig_t >= 0.0)).astype(s.dtype)
        plastic = sig_t > sy
        sig = jnp.where(plastic, bek, sig_t)
        sy_new = jnp.where(plastic, bek, sy)
        sp_new = jnp.where(plastic, s - bek / K, sp)
    else:
        w = hit * jax.nn.sigmoid(sharpness * (s - sp))
        wy = jax.nn.sigmoid(sharpness * (sig_t - sy) / K)
        sig_t = jnp.maximum(sig_t, 0.0)
        sig = wy * bek + (1.0 - wy) * sig_t
        sy_new = wy * bek + (1.0 - wy) * sy
        sp_new = wy * (s - bek / K) + (1.0 - wy) * sp
    damp = soil.R * (-vn)
    if damping_ramp > 0.0:
        damp = damp * smoothstep(s - sp, damping_ramp)
    sig = sig + damp
    # contact_ramp: the node force and the shear-displacement increment ramp in over the first
    # contact_ramp (m) of elastic trial penetration s - s_p (= sigma_trial / K)
    wf = smoothstep(s - sp, contact_ramp) if contact_ramp > 0.0 else 1.0
    j_new = j + wf * vt * dt
    wf = w * wf
    tan_phi = jnp.tan(soil.phi_deg * (math.pi / 180.0))
    tau = (soil.c + sig * tan_phi) * (1.0 - jnp.exp(-j_new / soil.k))
    blend = lambda new, old: old + w * (new - old)
    return NodeResult(
        level=blend(z_hit, level), sp=blend(sp_new, sp), sy=blend(sy_new, sy), j=blend(j_new, j),
        sigma=wf * sig, tau=wf * tau, weight=w, s=w * s,
    )  # fmt: skip


@dataclass(frozen=True)
class SCMModel:
    """Static structure of an SCM terrain (every field static; changing one recompiles).

    nx, ny, spacing, x0, y0: grid (node (ix, iy) at (x0 + ix d, y0 + iy d)); window: W, nodes per
    side of each body's window; kinds: per-body shape kind ("capsule", "cylinder", "box");
    surface: the undeformed surface kind; spatial_fields: soil fields stored per node;
    bulldozing / iterations / rings: bulldozing switches; sharpness: None (exact law) or the
    sigmoid sharpness in 1/m; test_height: Chrono's ray test height above the surface;
    slip_eps: shear-direction regularisation in m/s (0: exact); contact_ramp, damping_ramp,
    owner_ramp, touch_ramp: widths (m) of the smooth formulation (0: exact, see the module
    docstring); storage: "dense" (every node of the grid per world) or "tiles" (tiles of
    ``tile_size`` nodes allocated where worked, at most ``tile_capacity`` a world,
    :mod:`cobrax.soil.tiles`); transfer: how windows move
    between the grid and the node law ("auto" | "slice" | "index", :func:`windows.use_index`);
    node_law: "chrono" (Chrono's per-node law) or "passive" (its plastic branch capped at the
    elastic trial, :func:`node_law`); candidates: the most bodies each window's nodes are
    ray-tested against, 0 for all (:meth:`_rays`; config ``ray_candidates``).
    """

    nx: int
    ny: int
    spacing: float
    x0: float
    y0: float
    window: int
    kinds: tuple[str, ...]
    surface: Surface = Surface("plane")
    spatial_fields: tuple[str, ...] = ()
    bulldozing: bool = False
    iterations: int = 2
    rings: int = 3
    sharpness: float | None = None
    test_height: float = 0.1
    slip_eps: float = 0.0
    contact_ramp: float = 0.0
    damping_ramp: float = 0.0
    touch_ramp: float = 0.0
    owner_ramp: float = 0.0
    transfer: str = "auto"
    node_law: str = "chrono"
    candidates: int = 0
    storage: str = "dense"
    tile_size: int = 8
    tile_capacity: int = 0

    @property
    def n_bodies(self) -> int:
        return len(self.kinds)

    @property
    def tiled(self) -> bool:
        return self.storage == "tiles"

    @property
    def tile_grid(self) -> tuple[int, int]:
        """(nty, ntx) tiles covering the grid (``storage: tiles``)."""
        return tiles.tile_grid((self.ny, self.nx), self.tile_size)

    # ----------------------------------------------------------------------------- host side
    def node_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """(xs (nx,), ys (ny,)): the nodes' world x and y coordinates, float64 on the host."""
        xs = self.x0 + self.spacing * np.arange(self.nx, dtype=np.float64)
        ys = self.y0 + self.spacing * np.arange(self.ny, dtype=np.float64)
        return xs, ys

    def node_xy(self, dtype=jnp.float32):
        """(ny, nx, 2) world xy of every node."""
        xs = self.x0 + self.spacing * jnp.arange(self.nx, dtype=dtype)
        ys = self.y0 + self.spacing * jnp.arange(self.ny, dtype=dtype)
        X, Y = jnp.meshgrid(xs, ys)
        return jnp.stack([X, Y], axis=-1)

    def init(self, params: SCMParams) -> SCMState:
        dtype = params.surface.z0.dtype
        i0 = jnp.zeros((), jnp.int32)
        common = dict(origin=jnp.zeros((self.n_bodies, 2), jnp.int32), overflow=i0,
                      off_grid=i0, crowded=i0, tiles_used=i0, tiles_full=i0)  # fmt: skip
        if self.tiled:
            z = jnp.zeros((self.tile_capacity * self.tile_size**2,), dtype)
            table = jnp.full(self.tile_grid, -1, jnp.int32)
            return SCMState(level=z, level0=z, sp=z, sy=z, j=z, sigma=z, tau=z, table=table,
                            **common)  # fmt: skip
        h0 = self.undeformed(params, dtype)
        z = jnp.zeros_like(h0)
        return SCMState(level=h0, level0=h0, sp=z, sy=z, j=z, sigma=z, tau=z,
                        table=jnp.zeros((0, 0), jnp.int32), **common)  # fmt: skip

    def state_bytes(self, dtype=jnp.float32) -> int:
        """Bytes of one world's SCMState, plus its per-node soil fields (``spatial_fields``,
        always dense), if any."""
        item = jnp.dtype(dtype).itemsize
        small = self.n_bodies * 8 + 5 * 4
        fields = len(self.spatial_fields) * self.nx * self.ny * item
        if self.tiled:
            nty, ntx = self.tile_grid
            pools = 7 * self.tile_capacity * self.tile_size**2 * item
            return pools + nty * ntx * 4 + fields + small
        return 7 * self.nx * self.ny * item + fields + small

    def undeformed(self, params: SCMParams, dtype):
        """(ny, nx) level of every node of the undeformed surface."""
        return self.surface.height_normal(params.surface, self.node_xy(dtype))[0]

    def _base(self, params: SCMParams, dtype):
        """h0(r, c): the undeformed level at node rows r and columns c (as :meth:`init`)."""

        def base(r, c):
            x = self.x0 + self.spacing * c.astype(dtype)
            y = self.y0 + self.spacing * r.astype(dtype)
            xy = jnp.stack(jnp.broadcast_arrays(x, y), axis=-1)
            return self.surface.height_normal(params.surface, xy)[0]

        return base

    def _store(self, params: SCMParams, table, dtype):
        if self.tiled:
            return tiles.TileStore(table, self.tile_size, self.tile_capacity, (self.ny, self.nx),
                                   self._base(params, dtype))  # fmt: skip
        return tiles.DenseStore(windows.use_index(self.transfer))

    def grid_state(self, params: SCMParams, state: SCMState) -> SCMState:
        """The state with dense (ny, nx) grid fields (``state`` itself for ``storage: dense``;
        traceable)."""
        if not self.tiled:
            return state
        shape = (self.ny, self.nx)
        f = lambda a: tiles.dense_field(a, state.table, self.tile_size, self.tile_capacity, shape)  # noqa: E731
        h0 = self.undeformed(params, state.level.dtype)
        return state._replace(level=h0 + f(state.level), level0=h0 + f(state.level0),
                              sp=f(state.sp), sy=f(state.sy), j=f(state.j),
                              sigma=f(state.sigma), tau=f(state.tau))  # fmt: skip

    def heights(self, params: SCMParams, state: SCMState):
        """(ny, nx) current soil level of every node (traceable)."""
        return self.grid_state(params, state).level

    # ----------------------------------------------------------------------------- traced
    def _origins(self, center):
        d, W = self.spacing, self.window
        ic = jnp.round((center[:, 0] - self.x0) / d).astype(jnp.int32)
        jc = jnp.round((center[:, 1] - self.y0) / d).astype(jnp.int32)
        ox = jnp.clip(ic - (W - 1) // 2, 0, self.nx - W)
        oy = jnp.clip(jc - (W - 1) // 2, 0, self.ny - W)
        return jnp.stack([ox, oy], axis=-1)

    def _rays(self, xy, kin, shape, half_extents, level):
        """Windowed lowest hit z of the bodies that may reach each window, for every window node:
        ``(z, cand, crowded)`` with z (nwin, ncand, W, W) (MISS where not hit in [h - 0.4,
        h + test_height]), cand (nwin, ncand) int32 the body of each slot (ascending, so the
        first lowest slot is the lowest-index body, as over all bodies), crowded () int32
        windows that more than ``candidates`` bodies could reach.

        candidates = 0: every body in every window (ncand = nbody, cand[w] = 0..nbody-1).
        candidates = K: the bodies whose world AABB (:func:`body_extent`), grown by
        ``CULL_MARGIN`` d, overlaps the window's box of nodes in x and y and the band
        [min h - 0.4, max h + test_height] of its node levels in z; a body outside that box has
        no point above or below any window node inside the ray window, so it has no hit there.
        The first K such bodies fill the slots, padded by empty (MISS) slots; beyond K the
        window is counted in ``crowded`` and its further bodies are not tested. Bodies of
        mixed shape kinds are all tested."""
        nb, d = self.n_bodies, self.spacing
        K = self.candidates
        if K == 0 or K >= nb or len(set(self.kinds)) > 1:
            z = []
            for b, kind in enumerate(self.kinds):
                z.append(ray_body(kind, xy, kin.center[b], kin.rot[b], shape.radius[b],
                                  shape.half_length[b], half_extents[b]))  # fmt: skip
            z = jnp.swapaxes(jnp.stack(z), 0, 1)
            ok = in_window(z, level[:, None], TEST_DOWN, self.test_height)
            cand = jnp.broadcast_to(jnp.arange(nb, dtype=jnp.int32), (nb, nb))
            return jnp.where(ok, z, MISS), cand, jnp.zeros((), jnp.int32)
        kind = self.kinds[0]
        ext = jnp.stack([body_extent(kind, kin.rot[b], shape.radius[b], shape.half_length[b],
                                     half_extents[b]) for b in range(nb)])  # fmt: skip
        m = CULL_MARGIN * d
        lo, hi = kin.center - ext - m, kin.center + ext + m  # (nb, 3)
        w_lo = xy[:, 0, 0, :]  # (nwin, 2): the window's lowest x and y
        w_hi = xy[:, -1, -1, :]
        z_lo = jnp.min(level, axis=(1, 2)) - TEST_DOWN
        z_hi = jnp.max(level, axis=(1, 2)) + self.test_height
        reach = jnp.all(
            (lo[None, :, :2] <= w_hi[:, None]) & (hi[None, :, :2] >= w_lo[:, None]), axis=-1
        )
        reach = reach & (lo[None, :, 2] <= z_hi[:, None]) & (hi[None, :, 2] >= z_lo[:, None])
        # slot k of window w holds the reaching body of rank k (ascending index): a one-hot
        # (nwin, K, nb) selection, exact (one term of each sum is non-zero) and without a sort
        rank = jnp.cumsum(reach, axis=-1) - 1
        pick = reach[:, None, :] & (rank[:, None, :] == jnp.arange(K)[None, :, None])
        filled = jnp.any(pick, axis=-1)
        crowded = jnp.sum(rank[:, -1] >= K).astype(jnp.int32)

        def select(a):  # (nb, ...) -> (nwin, K, ...)
            p = pick.reshape(pick.shape + (1,) * (a.ndim - 1))
            return jnp.sum(jnp.where(p, a[None, None], jnp.zeros((), a.dtype)), axis=2)

        cand = select(jnp.arange(nb, dtype=jnp.int32))

        def one(xy_w, c, rot, r, hl, he):
            return ray_body(kind, xy_w, c, rot, r, hl, he)

        z = jax.vmap(jax.vmap(one, in_axes=(None, 0, 0, 0, 0, 0)))(
            xy, select(kin.center), select(kin.rot), select(shape.radius),
            select(shape.half_length), select(half_extents),
        )  # fmt: skip
        ok = filled[..., None, None] & in_window(z, level[:, None], TEST_DOWN, self.test_height)
        return jnp.where(ok, z, MISS), cand, crowded

    def _shared_forces(self, z_c, cand, z_hit, hit_any, soil, lev, lev0, sp_w, sy_w, j_w, N,
                       vn, vt, patch, dt):  # fmt: skip
        """Node pressure and shear (nbody, W, W) that each body's window applies to its body when
        a node hit by several bodies is shared among them (``owner_ramp`` w > 0): body b gets
        the share exp(-(z_b - z_min)/w) / sum_b' exp(-(z_b' - z_min)/w) of the node force
        computed with the lowest hit z_min (the state update stays with the lowest body). Tends
        to the exact owner (the lowest body takes all) as w -> 0; continuous where the lowest
        body changes. z_c, cand: :meth:`_rays`."""
        nb = self.n_bodies
        ok = z_c < 0.5 * MISS
        dz = jnp.where(ok, z_c - z_hit[:, None], 0.0)
        ex = jnp.where(ok, jnp.exp(-dz / self.owner_ramp), 0.0)
        tot = jnp.sum(ex, axis=1)
        own = (cand == jnp.arange(nb)[:, None])[..., None, None] & ok
        share = jnp.where(
            tot > 0, jnp.sum(jnp.where(own, ex, 0.0), axis=1) / jnp.where(tot > 0, tot, 1.0), 0.0
        )
        hit_b = hit_any & jnp.any(own, axis=1)
        rf = node_law(soil, hit_b, jnp.where(hit_b, z_hit, lev), lev, lev0, sp_w, sy_w, j_w,
                      N[..., 2], vn, vt, patch.oob[:, None, None], dt, self.sharpness,
                      self.node_law == "passive", self.contact_ramp,
                      self.damping_ramp)  # fmt: skip
        return share * rf.sigma, share * rf.tau

    def step(self, params: SCMParams, state: SCMState, kin: Kinematics, shape: LinkShape, dt,
             half_extents=None):  # fmt: skip
        """One SCM step for one world. kin/shape: (nbody, ...) with nbody == len(kinds);
        half_extents: (nbody, 3) box half sizes (only read for "box" bodies). Returns
        (TerrainOutput, new SCMState)."""
        nb, W, d = self.n_bodies, self.window, self.spacing
        dtype = state.level.dtype
        if half_extents is None:
            half_extents = jnp.zeros((nb, 3), dtype)
        origin = self._origins(kin.center)
        ix = windows.use_index(self.transfer)
        store = self._store(params, state.table, dtype)

        def win(a):
            return store.gather(a, origin, W, in_grid=True)

        lev = store.gather_level(state.level, origin, W, in_grid=True)
        lev0 = store.gather_level(state.level0, origin, W, in_grid=True)
        sp_w, sy_w, j_w = win(state.sp), win(state.sy), win(state.j)
        ar = jnp.arange(W, dtype=dtype)
        X = self.x0 + d * (origin[:, 0, None, None].astype(dtype) + ar[None, None, :])
        Y = self.y0 + d * (origin[:, 1, None, None].astype(dtype) + ar[None, :, None])
        xy = jnp.stack(jnp.broadcast_arrays(X, Y), axis=-1)

        z_c, cand, crowded = self._rays(xy, kin, shape, half_extents, lev)
        z_hit = jnp.min(z_c, axis=1)
        hit_any = z_hit < 0.5 * MISS
        slot = jnp.argmin(z_c, axis=1)
        owner = jnp.take_along_axis(cand[:, :, None, None], slot[:, None], axis=1)[:, 0]
        hit = hit_any & (owner == jnp.arange(nb)[:, None, None])
        patch = span_patch(hit, d)

        soil = params.soil
        if self.spatial_fields:
            soil = soil._replace(
                **{
                    f: windows.gather(getattr(soil, f), origin, W, in_grid=True, index=ix)
                    for f in self.spatial_fields
                }
            )

        _, N = self.surface.height_normal(params.surface, xy)
        p = jnp.concatenate([xy, lev[..., None]], axis=-1)
        r = p - kin.com[:, None, None, :]
        v = kin.vel[:, None, None, :] + jnp.cross(kin.omega[:, None, None, :], r)
        vn = jnp.sum(v * N, axis=-1)
        vt_vec = v - vn[..., None] * N
        vt = safe_norm(vt_vec)
        if self.slip_eps > 0.0:  # regularised shear direction (config terrain.scm.slip_eps)
            T = -vt_vec / jnp.maximum(vt, self.slip_eps)[..., None]
        else:
            T = -vt_vec / jnp.where(vt > 0, vt, 1.0)[..., None]

        res = node_law(soil, hit, jnp.where(hit, z_hit, lev), lev, lev0, sp_w, sy_w, j_w,
                       N[..., 2], vn, vt,
                       patch.oob[:, None, None], dt, self.sharpness,
                       self.node_law == "passive", self.contact_ramp,
                       self.damping_ramp)  # fmt: skip
        Ac = d * d
        sig_f, tau_f = res.sigma, res.tau
        if self.owner_ramp > 0.0:  # soft ownership of shared nodes (config owner_ramp, m)
            sig_f, tau_f = self._shared_forces(z_c, cand, z_hit, hit_any, soil, lev, lev0, sp_w,
                                               sy_w, j_w, N, vn, vt, patch, dt)  # fmt: skip
        F = Ac * (sig_f[..., None] * N + tau_f[..., None] * T)
        force = jnp.sum(F, axis=(1, 2))
        torque = jnp.sum(jnp.cross(r, F), axis=(1, 2))
        fnorm = safe_norm(jnp.sum(Ac * sig_f[..., None] * N, axis=(1, 2)))
        loaded = res.weight > 0
        touched = res.sigma > 0  # Chrono's bulldozing "touched" test (damping included)

        table, used, full = state.table, state.tiles_used, jnp.zeros((), jnp.int32)
        if self.tiled:  # tiles for every node this step can write (tiles.py)
            P = self.rings + 2 if self.bulldozing else 0
            table, used, full = tiles.allocate(
                table, used, origin - P, W + 2 * P, jnp.any(hit, axis=(1, 2)), self.tile_size,
                self.tile_capacity, (self.ny, self.nx),
            )  # fmt: skip
            store = self._store(params, table, dtype)

        def add(a, new, old):
            return store.add(a, origin, new - old, in_grid=True)

        level = add(state.level, res.level, lev)
        sp = add(state.sp, res.sp, sp_w)
        sy = add(state.sy, res.sy, sy_w)
        j = add(state.j, res.j, j_w)
        sigma = store.set_zero(state.sigma, state.origin, W)
        sigma = store.add(sigma, origin, res.sigma, in_grid=True)
        tau = store.set_zero(state.tau, state.origin, W)
        tau = store.add(tau, origin, res.tau, in_grid=True)

        # Overflow: footprint outside the window / grid while within test height of the soil.
        over = jnp.zeros((), jnp.int32)
        off = jnp.zeros((), jnp.int32)
        for b, kind in enumerate(self.kinds):
            x_lo, x_hi, y_lo, y_hi, z_lo = footprint_aabb(kind, kin.center[b], kin.rot[b],
                                                          shape.radius[b], shape.half_length[b],
                                                          half_extents[b])  # fmt: skip
            i_lo = jnp.ceil((x_lo - self.x0) / d)
            i_hi = jnp.floor((x_hi - self.x0) / d)
            j_lo = jnp.ceil((y_lo - self.y0) / d)
            j_hi = jnp.floor((y_hi - self.y0) / d)
            near = z_lo <= jnp.max(lev[b]) + self.test_height
            outw = (i_lo < origin[b, 0]) | (i_hi > origin[b, 0] + W - 1)
            outw = outw | (j_lo < origin[b, 1]) | (j_hi > origin[b, 1] + W - 1)
            offg = (i_lo < 0) | (i_hi > self.nx - 1) | (j_lo < 0) | (j_hi > self.ny - 1)
            over = over + (near & outw).astype(jnp.int32)
            off = off + (near & offg).astype(jnp.int32)

        level0 = state.level0
        if self.bulldozing:
            Ks = None
            if self.touch_ramp > 0.0:  # smooth touched weights (bulldozing.touch_ramp, m)
                Ks = soil_scalar(jnp.maximum(params.soil.K, params.soil.K_phi))
                touched = smoothstep(res.sigma / Ks, self.touch_ramp)
                dsp = touched * (res.sp - sp_w)
            else:
                dsp = jnp.where(touched, res.sp - sp_w, 0.0)
            level, level0 = bz.bulldoze(
                level, level0, sigma, origin, touched, jnp.sum(dsp, axis=(1, 2)),
                soil_scalar(params.soil.erosion_angle), soil_scalar(params.soil.flow_factor),
                nx=self.nx, ny=self.ny, window=W, spacing=d, iterations=self.iterations,
                rings=self.rings, touch_ramp=self.touch_ramp, stiffness=Ks, store=store,
            )  # fmt: skip

        out = TerrainOutput(
            wrench=jnp.concatenate([force, torque], axis=-1),
            normal_force=fnorm,
            in_contact=jnp.any(loaded, axis=(1, 2)).astype(dtype),
            penetration=jnp.max(res.s, axis=(1, 2)),
        )
        new = SCMState(level, level0, sp, sy, j, sigma, tau, origin, state.overflow + over,
                       state.off_grid + off, state.crowded + crowded, table, used,
                       state.tiles_full + full)  # fmt: skip
        return out, new

    # ----------------------------------------------------------------------------- host side
    def snapshot(self, params: SCMParams, state: SCMState) -> dict:
        """Host copies of the grid fields (ny, nx): level (height map), sinkage (level0 − level,
        permanent where unloaded), max_sinkage (deepest past total sinkage s_p + σ_y/K: at the
        last yield s_p = s − σ_y/K), plastic sinkage, pressure and shear stress of the last
        step, shear displacement j."""
        K = np.maximum(np.asarray(params.soil.K), np.asarray(params.soil.K_phi))
        state = self.grid_state(params, state)
        sp, sy = np.asarray(state.sp), np.asarray(state.sy)
        level, level0 = np.asarray(state.level), np.asarray(state.level0)
        return {
            "level": level,
            "sinkage": level0 - level,
            "max_sinkage": sp + sy / K,
            "plastic_sinkage": sp,
            "pressure": np.asarray(state.sigma),
            "shear": np.asarray(state.tau),
            "j": np.asarray(state.j),
        }

    def counters(self, state: SCMState) -> dict:
        """The :meth:`diagnostics` counts as arrays, traceable (``jax.jit``/``vmap``: a batched
        state gives one count per world); sweeps use it to flag worlds that left the grid."""
        out = {"scm_overflow": state.overflow, "scm_off_grid": state.off_grid,
               "scm_crowded": state.crowded}  # fmt: skip
        return out | ({"scm_tiles_full": state.tiles_full} if self.tiled else {})

    def diagnostics(self, state: SCMState) -> dict:
        """Counts that must be 0 for a valid run: body-steps whose footprint left its window
        (``overflow``: raise ``terrain.scm.window``) or the grid (``off_grid``), window-steps
        with more reaching bodies than ray candidates (``crowded``: raise
        ``terrain.scm.ray_candidates``), tiles that found the pool full (``tiles_full``: raise
        ``terrain.scm.tile_capacity``)."""
        return {k: int(v) for k, v in self.counters(state).items()}

    def extent(self):
        """(x_min, x_max, y_min, y_max) of the node grid, for plots."""
        return (
            self.x0,
            self.x0 + (self.nx - 1) * self.spacing,
            self.y0,
            self.y0 + (self.ny - 1) * self.spacing,
        )


def soil_scalar(x):
    return x if jnp.ndim(x) == 0 else jnp.mean(x)


# --------------------------------------------------------------------------------- builder
def _soil_arrays(cfg: SCMConfig, xy: np.ndarray, path: str):
    base = get_preset(cfg.soil)
    base.update(dict(cfg.overrides))
    base = check_soil_values(base, f"{path}.overrides")
    if not cfg.regions and not cfg.fields:
        return base, ()
    ny, nx = xy.shape[:2]
    arrays = {f: np.full((ny, nx), base[f]) for f in FIELDS[:8]}
    touched = set()
    for i, reg in enumerate(cfg.regions):
        vals = get_preset(reg.soil) if reg.soil else dict(base)
        vals.update(dict(reg.overrides))
        vals = check_soil_values(vals, f"{path}.regions[{i}]")
        x0, x1, y0, y1 = reg.box
        m = (xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1)
        for f in FIELDS[:8]:
            if np.any(arrays[f][m] != vals[f]):
                touched.add(f)
            arrays[f][m] = vals[f]
    for f, file in cfg.fields:
        a = np.load(file, allow_pickle=False)
        if a.shape != (ny, nx):
            raise ValueError(f"{path}.fields.{f}: array shape {a.shape} != grid (ny, nx) "
                             f"{(ny, nx)}")  # fmt: skip
        arrays[f] = np.asarray(a, float)
        touched.add(f)
    full = {f: arrays[f] for f in FIELDS[:8]}
    full.update(erosion_angle=base["erosion_angle"], flow_factor=base["flow_factor"])
    full = check_soil_values(full, f"{path}.fields")  # positivity per node, K clamp per node
    spatial = tuple(f for f in FIELDS[:8] if f in touched or f == "K" and "K_phi" in touched)
    return {f: (full[f] if f in spatial else base[f]) for f in FIELDS}, spatial


AUTO_CANDIDATES = 3  # ray_candidates: auto (a link and its two neighbours in a chain)
AUTO_TILES = 256  # tile_capacity: auto, at least this many tiles a world ...
AUTO_TILE_FRACTION = 0.1  # ... or this fraction of the grid's tiles, if more (at most all)
WINDOW_UNSIZED = 16  # window: auto for bodies of unknown size (0.32 m at 2 cm)


def fit_window(extent: float, spacing: float) -> int:
    """Smallest window (odd, nodes per side) that holds every node a body can hit, in any pose,
    if all its points lie within ``extent`` (m) of its centre.

    The window is centred on the node ic nearest the centre c (|c/d - ic| <= 1/2) and reaches m
    nodes each side; the nodes the body can hit lie inside its footprint's bounding box, from
    ceil((c - extent)/d) to floor((c + extent)/d) (what :meth:`SCMModel.step` counts in
    ``overflow``). That needs ceil(ic - 1/2 - extent/d) >= ic - m, i.e. m > extent/d - 1/2; a
    hundredth of a node more keeps float32 rounding of coordinates (< 1e-5 nodes within 100 m
    at 2 cm) from tipping it. A COBRA link (capsule, half length 0.031 + radius 0.04 m) at
    2 cm: 9 (the fixed default had been 16: 0.32x the nodes)."""
    if not extent > 0:
        raise ValueError(f"window extent must be > 0, got {extent}")
    m = math.floor(extent / spacing - 0.5 + 0.01) + 1
    return 2 * max(m, 1) + 1


def _capacity(cfg: SCMConfig, path: str) -> int:
    """Tiles per world of ``storage: tiles`` (0 for the dense grid)."""
    if cfg.storage != "tiles":
        return 0
    nty, ntx = tiles.tile_grid(cfg.grid_shape, cfg.tile_size)
    if cfg.tile_capacity == "auto":
        return min(nty * ntx, max(AUTO_TILES, math.ceil(AUTO_TILE_FRACTION * nty * ntx)))
    if cfg.tile_capacity > nty * ntx:
        raise ValueError(f"{path}.tile_capacity: {cfg.tile_capacity} tiles exceeds the grid's "
                         f"{nty * ntx} ({nty} x {ntx} tiles of {cfg.tile_size} nodes)")  # fmt: skip
    return cfg.tile_capacity


def make_scm(cfg: SCMConfig | dict, n_bodies: int, dtype=None, kinds=None,
             path: str = "terrain.scm", extent: float | None = None,
             surface: tuple[Surface, SurfaceParams] | None = None):  # fmt: skip
    """Build ``(SCMModel, SCMParams)`` on the host from a config (or a dict, validated by
    :meth:`SCMConfig.from_dict`). kinds: per-body shape kinds (default all "capsule");
    extent: the largest distance (m) of any body point from its centre, which sizes
    ``window: auto`` (:func:`fit_window`; without it, ``WINDOW_UNSIZED``); surface: the
    undeformed terrain as :func:`cobrax.contact.ground.make_surface` builds it (a run config's
    ``terrain.surface``; default flat at z = 0), in ``dtype``."""
    if isinstance(cfg, dict):
        cfg = SCMConfig.from_dict(cfg, path)
    if cfg.window == "auto":
        w = fit_window(extent, cfg.spacing) if extent is not None else WINDOW_UNSIZED
        if min(cfg.grid_shape) < w:
            raise ValueError(f"{path}.window: auto-sized window of {w} nodes exceeds the grid "
                             f"{cfg.grid_shape}")  # fmt: skip
        cfg = dataclasses.replace(cfg, window=w)
    dtype = dtype or jnp.zeros(()).dtype
    kinds = tuple(kinds) if kinds is not None else ("capsule",) * n_bodies
    if len(kinds) != n_bodies:
        raise ValueError(f"{path}: {len(kinds)} shape kinds for {n_bodies} bodies")
    for k in kinds:
        if k not in KINDS:
            raise ValueError(f"{path}: unknown body shape kind {k!r}; expected one of {KINDS}")
    ny, nx = cfg.grid_shape
    d = cfg.spacing
    x0 = cfg.center[0] - (nx // 2) * d
    y0 = cfg.center[1] - (ny // 2) * d
    if cfg.bulldozing.enabled and min(nx, ny) < cfg.window + 2 * (cfg.bulldozing.rings + 2):
        raise ValueError(f"{path}.window: window plus bulldozing margin exceeds the grid")
    surf, sp = surface if surface is not None else make_surface("flat", dtype=dtype)
    xs = x0 + d * np.arange(nx)
    ys = y0 + d * np.arange(ny)
    xy = np.stack(np.meshgrid(xs, ys), axis=-1)
    values, spatial = _soil_arrays(cfg, xy, path)
    values = dict(values)
    values["erosion_angle"] = cfg.bulldozing.erosion_angle
    values["flow_factor"] = cfg.bulldozing.flow_factor
    soil = SoilParams(**{f: jnp.asarray(values[f], dtype) for f in FIELDS})
    model = SCMModel(
        nx=nx, ny=ny, spacing=d, x0=float(x0), y0=float(y0), window=cfg.window, kinds=kinds,
        surface=surf, spatial_fields=spatial, bulldozing=cfg.bulldozing.enabled,
        iterations=cfg.bulldozing.iterations, rings=cfg.bulldozing.rings,
        sharpness=cfg.sharpness, test_height=cfg.test_height, slip_eps=cfg.slip_eps,
        contact_ramp=cfg.contact_ramp, damping_ramp=cfg.damping_ramp,
        touch_ramp=cfg.bulldozing.touch_ramp, owner_ramp=cfg.owner_ramp,
        transfer=cfg.window_transfer, node_law=cfg.node_law,
        candidates=AUTO_CANDIDATES if cfg.ray_candidates == "auto" else cfg.ray_candidates,
        storage=cfg.storage, tile_size=cfg.tile_size, tile_capacity=_capacity(cfg, path),
    )  # fmt: skip
    msg = nonpassive_message(values["K_phi"], values["K"], values["n"], path)
    if msg and cfg.node_law == "chrono":
        warnings.warn(msg, stacklevel=2)
    return model, SCMParams(soil=soil, surface=sp)


def memory_report(model: SCMModel, batch: int = 1, dtype=jnp.float32) -> dict:
    """Bytes of SCM state per world and for ``batch`` worlds."""
    per = model.state_bytes(dtype)
    return dict(grid=(model.ny, model.nx), storage=model.storage,
                tile_capacity=model.tile_capacity, bytes_per_world=per, bytes_total=per * batch,
                window_nodes=model.n_bodies * model.window**2)  # fmt: skip

"""``SCMConfig``: the validated host-side description of an SCM terrain (``terrain.scm`` in a
run config). Build the model with :func:`cobrax.soil.scm.make_scm`.

Example dict (every key optional)::

    {"soil": "seed_sand", "overrides": {"c": 100.0},
     "size": [9.0, 8.0], "spacing": 0.02, "center": [0.0, 0.0],
     "bulldozing": {"enabled": True, "erosion_angle": 25.0, "flow_factor": 1.0,
                    "iterations": 2, "rings": 3, "touch_ramp": 0.0},
     "window": "auto", "sharpness": None, "slip_eps": 0.0, "test_height": 0.1,
     "contact_ramp": 0.0, "damping_ramp": 0.0, "owner_ramp": 0.0,
     "window_transfer": "auto", "node_law": "chrono", "ray_candidates": "auto",
     "storage": "dense", "tile_size": 8, "tile_capacity": "auto",
     "regions": [{"box": [xmin, xmax, ymin, ymax], "soil": "chrono_soft", "overrides": {}}],
     "fields": {"K_phi": "kphi_map.npy"}}

The undeformed surface is the run config's ``terrain.surface`` (flat, incline or height map),
shared by every ground model; :func:`~cobrax.soil.scm.make_scm` takes it built
(``surface=``), flat at z = 0 without it. In a run config this section is
``cfg.terrain.scm``, parsed once by the loader (:func:`cobrax.config.load_config`);
:meth:`SCMConfig.to_dict` gives the mapping that parses back to an equal config.
``regions`` and ``fields`` make the soil spatially varying (per-node arrays for the fields they
touch; see ``SCMModel.spatial_fields``). ``sharpness`` (1/m) switches the contact-onset and
yield gates of the per-node law to sigmoids of that sharpness; ``None`` (default) is Chrono's
exact law, recovered as sharpness -> infinity. ``slip_eps`` (m/s) regularises the shear
direction: T = -v_t / max(|v_t|, slip_eps); 0 (default) is Chrono's exact law. The exact
direction has a derivative ~ tau / |v_t| at low slip, which makes forward/reverse-mode tangents
of a rollout grow without bound after ~1-2 s of sidewinding; 0.01 m/s keeps them bounded over
4 s (measured against finite differences) at the price of a weaker shear force below 1 cm/s.
Use it for gradient work over long horizons (calibration, gait optimisation).
The smooth formulation (each width 0 by default = Chrono's exact law, each tends to it as the
width -> 0; ``tests/test_scm_smoothing.py``): ``contact_ramp`` (m) ramps a node's force and its
shear-displacement increment in with a C1 smoothstep over the first ``contact_ramp`` of elastic
trial penetration s - s_p (= sigma_trial / K), removing the jumps at contact onset and release
(damping R|v_n|, cohesion, the one-step j increment); ``damping_ramp`` (m) ramps only the damping
term R(-v_n) that way; ``owner_ramp`` (m) shares the force of a node hit by several bodies among
them in proportion to exp(-(z_b - z_min) / owner_ramp) of their hit heights instead of giving
it all to the lowest (the node's state update stays the lowest body's); ``bulldozing.touch_ramp``
(m) makes bulldozing's "touched" set a weight smoothstep(sigma / K, touch_ramp) and its boundary
and erosion domain weights (:func:`cobrax.soil.bulldozing.bulldoze`). Keep contact_ramp and
touch_ramp well below sigma / K of a loaded node (1.3 mm for seed sand at 3 kPa) so steady loads
are unchanged.
``window`` is the side, in nodes, of the square window of nodes each body owns per step (all
per-step work is in the windows, so the step costs ~ bodies x window^2). "auto" (default) fits it
to the bodies' size when :func:`~cobrax.soil.scm.make_scm` is given their ``extent`` (the robot
and the tumbling ring are), else takes 16; see :func:`~cobrax.soil.scm.fit_window`.
``window_transfer`` picks how the per-body windows move between the grid and the node law:
"slice" (one start index per window), "index" (per-node indices) or "auto" (default: index on
accelerators, slices on CPU, the faster of the two on each as measured; same results).
``ray_candidates`` is how many bodies each window's nodes are ray-tested against: the first K
(by body index) of those whose bounding box reaches the window, so a window holding more is
counted in ``SCMState.crowded`` (raise K; the results are those of testing every body while
it stays 0). 0 tests every body in every window; "auto" (default) is
:data:`~cobrax.soil.scm.AUTO_CANDIDATES` (``docs/scm.md`` §2.2).
``storage`` is how each world holds the grid: "dense" (default: 7 fields of every node, 5 MB a
world on the 9 x 8 m grid at 2 cm) or "tiles" (tiles of ``tile_size`` x ``tile_size`` nodes
allocated where a body works the soil, at most ``tile_capacity`` a world, as Chrono's SCM keeps
only the nodes it modified; :mod:`cobrax.soil.tiles`). The results are the dense grid's, to float
rounding, while the pool has room; a tile that finds it full is counted in
``SCMState.tiles_full`` and its writes are lost (raise ``tile_capacity``). "auto" capacity is
the larger of :data:`~cobrax.soil.scm.AUTO_TILES` and
:data:`~cobrax.soil.scm.AUTO_TILE_FRACTION` of the grid's tiles, at most all of them (12 s of
the main job's sidewinding works 94 tiles of 8 x 8 nodes; auto gives 285 on its 9 x 8 m grid).
``node_law``: "chrono" (default, Chrono's per-node law) or "passive" (its plastic branch capped
at the elastic trial so plastic sinkage never decreases). They differ only where
K s < K_phi s^n (n < 1): below (K_phi/K)^(1/(1-n)) of sinkage Chrono's law is an energy source
(56 um for seed sand; 0.57 m for K_phi = 2e6 with seed sand's K = 2.5e6, where a resting robot
chatters with forces of tens of body weights). Building such a terrain with "chrono" warns.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from cobrax.soil.params import FIELDS, get_preset
from cobrax.soil.windows import TRANSFERS

NODE_LAWS = ("chrono", "passive")
STORAGES = ("dense", "tiles")


def _num(v, path, positive=False, nonneg=False):
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"{path}: expected a number, got {type(v).__name__} {v!r}")
    v = float(v)
    if not np.isfinite(v):
        raise ValueError(f"{path}: must be finite, got {v}")
    if positive and v <= 0:
        raise ValueError(f"{path}: must be > 0, got {v}")
    if nonneg and v < 0:
        raise ValueError(f"{path}: must be >= 0, got {v}")
    return v


def _int(v, path, minimum=0):
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{path}: expected an integer, got {type(v).__name__} {v!r}")
    if v < minimum:
        raise ValueError(f"{path}: must be >= {minimum}, got {v}")
    return v


def _choice(v, choices, path):
    if v not in choices:
        raise ValueError(f"{path}: expected one of {', '.join(choices)}, got {v!r}")
    return v


def _int_or_auto(v, path, minimum):
    if isinstance(v, str) and v != "auto":
        raise ValueError(f"{path}: expected an integer >= {minimum} or 'auto', got {v!r}")
    return v if v == "auto" else _int(v, path, minimum)


def _pair(v, path, positive=False):
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise ValueError(f"{path}: expected a list of 2 numbers, got {v!r}")
    return tuple(_num(x, f"{path}[{i}]", positive=positive) for i, x in enumerate(v))


def _check_keys(d, cls, path):
    if not isinstance(d, dict):
        raise ValueError(f"{path}: expected a mapping, got {type(d).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]
    for k in d:
        if k not in names:
            raise ValueError(f"{path}.{k}: unknown key; valid keys: {', '.join(names)}")


def _overrides(d, path):
    if not isinstance(d, dict):
        raise ValueError(f"{path}: expected a mapping of soil parameter -> value")
    out = {}
    for k, v in d.items():
        if k in _BULLDOZING_FIELDS:
            # one place for each value: the bulldozing section sets these for the whole grid
            raise ValueError(
                f"{path}.{k}: set it in terrain.scm.bulldozing.{k} (bulldozing values are "
                "not soil overrides)"
            )
        if k not in FIELDS:
            valid = ", ".join(f for f in FIELDS if f not in _BULLDOZING_FIELDS)
            raise ValueError(f"{path}.{k}: unknown soil parameter; valid: {valid}")
        out[k] = _num(v, f"{path}.{k}")
    return out


_BULLDOZING_FIELDS = ("erosion_angle", "flow_factor")


def _preset(name, path):
    if not isinstance(name, str):
        raise ValueError(f"{path}: expected a preset name (string), got {name!r}")
    try:
        get_preset(name)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return name


@dataclass(frozen=True)
class BulldozingConfig:
    enabled: bool = False
    erosion_angle: float = 25.0
    flow_factor: float = 1.0
    iterations: int = 2
    rings: int = 3
    touch_ramp: float = 0.0

    @classmethod
    def from_dict(cls, d, path):
        _check_keys(d, cls, path)
        kw = {}
        if "enabled" in d:
            if not isinstance(d["enabled"], bool):
                raise ValueError(f"{path}.enabled: expected true/false, got {d['enabled']!r}")
            kw["enabled"] = d["enabled"]
        if "erosion_angle" in d:
            a = _num(d["erosion_angle"], f"{path}.erosion_angle", nonneg=True)
            if a >= 90:
                raise ValueError(f"{path}.erosion_angle: must be < 90 degrees, got {a}")
            kw["erosion_angle"] = a
        if "flow_factor" in d:
            kw["flow_factor"] = _num(d["flow_factor"], f"{path}.flow_factor", nonneg=True)
        if "iterations" in d:
            kw["iterations"] = _int(d["iterations"], f"{path}.iterations", 0)
        if "rings" in d:
            kw["rings"] = _int(d["rings"], f"{path}.rings", 0)
        if "touch_ramp" in d:
            kw["touch_ramp"] = _num(d["touch_ramp"], f"{path}.touch_ramp", nonneg=True)
        return cls(**kw)


@dataclass(frozen=True)
class SoilRegion:
    box: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax (world, m)
    soil: str | None = None  # preset replacing the base soil inside the box (else the base)
    overrides: tuple[tuple[str, float], ...] = ()

    @classmethod
    def from_dict(cls, d, path):
        _check_keys(d, cls, path)
        if "box" not in d:
            raise ValueError(f"{path}.box: required (xmin, xmax, ymin, ymax)")
        b = d["box"]
        if not isinstance(b, list | tuple) or len(b) != 4:
            raise ValueError(f"{path}.box: expected 4 numbers, got {b!r}")
        box = tuple(_num(x, f"{path}.box[{i}]") for i, x in enumerate(b))
        if box[1] <= box[0] or box[3] <= box[2]:
            raise ValueError(f"{path}.box: need xmin < xmax and ymin < ymax, got {box}")
        soil = _preset(d["soil"], f"{path}.soil") if "soil" in d else None
        ov = tuple(sorted(_overrides(d.get("overrides", {}), f"{path}.overrides").items()))
        return cls(box=box, soil=soil, overrides=ov)

    def to_dict(self) -> dict:
        """The mapping :meth:`from_dict` reads back to an equal region."""
        out = {"box": list(self.box), "overrides": dict(self.overrides)}
        return out | ({} if self.soil is None else {"soil": self.soil})


@dataclass(frozen=True)
class SCMConfig:
    soil: str = "seed_sand"
    overrides: tuple[tuple[str, float], ...] = ()
    size: tuple[float, float] = (9.0, 8.0)
    spacing: float = 0.02
    center: tuple[float, float] = (0.0, 0.0)
    bulldozing: BulldozingConfig = field(default_factory=BulldozingConfig)
    window: int | str = "auto"
    sharpness: float | None = None
    slip_eps: float = 0.0
    contact_ramp: float = 0.0
    damping_ramp: float = 0.0
    owner_ramp: float = 0.0
    test_height: float = 0.1
    window_transfer: str = "auto"
    node_law: str = "chrono"
    ray_candidates: int | str = "auto"
    storage: str = "dense"
    tile_size: int = 8
    tile_capacity: int | str = "auto"
    regions: tuple[SoilRegion, ...] = ()
    fields: tuple[tuple[str, str], ...] = ()

    @classmethod
    def from_dict(cls, d: dict, path: str = "terrain.scm") -> SCMConfig:
        """Validate a plain dict (from YAML/JSON); errors name the full dotted field."""
        if isinstance(d, dict) and "surface" in d:
            raise ValueError(
                f"{path}.surface: moved to terrain.surface, shared by every ground model (kind, "
                "z0, incline_deg, incline_dir_deg; a height map's file, file_origin and "
                "file_spacing are terrain.surface.heightmap, origin and spacing)"
            )
        _check_keys(d, cls, path)
        kw = {}
        if "soil" in d:
            kw["soil"] = _preset(d["soil"], f"{path}.soil")
        if "overrides" in d:
            kw["overrides"] = tuple(sorted(_overrides(d["overrides"], f"{path}.overrides").items()))
        if "size" in d:
            kw["size"] = _pair(d["size"], f"{path}.size", positive=True)
        if "spacing" in d:
            kw["spacing"] = _num(d["spacing"], f"{path}.spacing", positive=True)
        if "center" in d:
            kw["center"] = _pair(d["center"], f"{path}.center")
        if "bulldozing" in d:
            kw["bulldozing"] = BulldozingConfig.from_dict(d["bulldozing"], f"{path}.bulldozing")
        if "window" in d:
            kw["window"] = _int_or_auto(d["window"], f"{path}.window", 3)
        if "sharpness" in d and d["sharpness"] is not None:
            kw["sharpness"] = _num(d["sharpness"], f"{path}.sharpness", positive=True)
        if "slip_eps" in d:
            kw["slip_eps"] = _num(d["slip_eps"], f"{path}.slip_eps", nonneg=True)
        for k in ("contact_ramp", "damping_ramp", "owner_ramp"):
            if k in d:
                kw[k] = _num(d[k], f"{path}.{k}", nonneg=True)
        if "test_height" in d:
            kw["test_height"] = _num(d["test_height"], f"{path}.test_height", positive=True)
        for k, choices in (("window_transfer", TRANSFERS), ("node_law", NODE_LAWS),
                           ("storage", STORAGES)):  # fmt: skip
            if k in d:
                kw[k] = _choice(d[k], choices, f"{path}.{k}")
        if "ray_candidates" in d:
            kw["ray_candidates"] = _int_or_auto(d["ray_candidates"], f"{path}.ray_candidates", 0)
        if "tile_size" in d:
            kw["tile_size"] = _int(d["tile_size"], f"{path}.tile_size", 2)
        if "tile_capacity" in d:
            kw["tile_capacity"] = _int_or_auto(d["tile_capacity"], f"{path}.tile_capacity", 1)
        if "regions" in d:
            if not isinstance(d["regions"], list | tuple):
                raise ValueError(f"{path}.regions: expected a list")
            kw["regions"] = tuple(
                SoilRegion.from_dict(r, f"{path}.regions[{i}]") for i, r in enumerate(d["regions"])
            )
        if "fields" in d:
            f = d["fields"]
            if not isinstance(f, dict):
                raise ValueError(f"{path}.fields: expected a mapping soil parameter -> .npy path")
            for k, v in f.items():
                if k not in FIELDS[:8]:
                    raise ValueError(f"{path}.fields.{k}: unknown or non-spatial soil "
                                     f"parameter; valid: {', '.join(FIELDS[:8])}")  # fmt: skip
                if not isinstance(v, str) or not v.endswith(".npy"):
                    raise ValueError(f"{path}.fields.{k}: expected a .npy path, got {v!r}")
            kw["fields"] = tuple(sorted(f.items()))
        cfg = cls(**kw)
        n = cfg.grid_shape
        if cfg.window != "auto" and min(n) < cfg.window:
            raise ValueError(f"{path}.window: {cfg.window} nodes exceeds the grid {n}")
        return cfg

    def to_dict(self) -> dict:
        """Every field as the YAML/JSON mapping :meth:`from_dict` reads back to an equal config
        (lists for tuples, mappings for the overrides and fields)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("overrides", "fields"):
                v = dict(v)
            elif f.name == "regions":
                v = [r.to_dict() for r in v]
            elif f.name == "bulldozing":
                v = dataclasses.asdict(v)
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = v
        return out

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(ny, nx) node counts: round(size / spacing) per axis (9 x 8 m at 2 cm: 400 x 450)."""
        return (max(int(round(self.size[1] / self.spacing)), 1),
                max(int(round(self.size[0] / self.spacing)), 1))  # fmt: skip

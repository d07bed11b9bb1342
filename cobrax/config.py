"""Run configuration: YAML in, validated dataclasses out, before any work starts.

Every section is a dataclass; :func:`from_dict` checks each key against the dataclass fields
(unknown key → error listing the valid ones), each value against the field's type, then calls the
section's ``validate(path)`` for ranges; a section class with its own ``from_dict(d, path)``
parser is parsed by it instead. The SCM and DEM sections are typed fields of
:class:`TerrainSection` like the others (``terrain.scm``: :class:`cobrax.soil.config.SCMConfig`,
with its own parser; ``terrain.dem``: :class:`cobrax.dem.ground.DEMSection`), parsed once here
and passed on as objects. Errors are
:class:`ConfigError` (a ``ValueError``) whose message starts with the dotted field name.
``--set a.b=value`` overrides are applied to the raw mapping first (values parsed as YAML
scalars/lists), so they are validated the same way. :func:`to_dict` gives the mapping that loads
back to an equal config.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import types
import typing
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from cobrax.gait import PRESETS

if TYPE_CHECKING:
    from cobrax.dem.ground import DEMSection
    from cobrax.soil.config import SCMConfig


class ConfigError(ValueError):
    pass


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads 1e4 / 1.0e-3 as floats (YAML 1.1 wants 1.0e+4)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+][0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def safe_load(text_or_stream):
    return yaml.load(text_or_stream, Loader=_Loader)  # noqa: S506  (SafeLoader subclass)


# ----------------------------------------------------------------------------- sections


@dataclass
class RobotSection:
    n_links: int = 12
    length: float = 1.7
    radius: float = 0.04
    mass: float = 6.0
    pitch_parity: str = "even"
    kp: float = 30.0
    joint_damping: float = 0.5
    armature: float = 0.01
    torque_limit: float = 10.6
    speed_limit: float = 3.1
    contact_points: int = 3
    urdf: str | None = None  # load the robot from this URDF instead of building it
    # servo torque constant (N·m/A): present current → joint torque for servo telemetry
    # (cobrax.observations.XH540_TORQUE_CONSTANT: XH540-W270 stall torque / current at 12 V)
    torque_constant: float = 10.6 / 4.4
    # multibody dynamics: MJX's tree passes, the serial-chain passes of cobrax.chain, or auto
    # (the chain for a serial chain such as COBRA, else MJX: cobrax.rollout.auto_dynamics)
    dynamics: str = "auto"

    def validate(self, path):
        self.to_robot_config(1e-3, 9.81).validate(path)
        if self.dynamics not in ("auto", "mjx", "chain"):
            raise ConfigError(
                f"{path}.dynamics: expected auto, mjx or chain, got {self.dynamics!r}"
            )
        tc = self.torque_constant
        if isinstance(tc, bool) or not isinstance(tc, (int, float)) or not 0 < tc < math.inf:
            raise ConfigError(f"{path}.torque_constant: must be a number > 0 (N·m/A), got {tc!r}")
        if self.urdf is not None and not os.path.isfile(self.urdf):
            raise ConfigError(f"{path}.urdf: file not found: {self.urdf!r}")

    def to_robot_config(self, dt, gravity):
        from cobrax.robot import RobotConfig

        skip = ("urdf", "torque_constant", "dynamics")  # not part of the MJX model
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in skip}
        return RobotConfig(dt=dt, gravity=gravity, **kw)


@dataclass
class GaitSection:
    preset: str | None = "gait1"  # gait1 | gait2 | null (then amplitudes and freq are required)
    amp_pitch_deg: float | None = None
    amp_yaw_deg: float | None = None
    freq: float | None = None
    phase_step_deg: float = 30.0
    phase0_deg: float = 0.0
    signs: str | list[float] = "alternate_pairs"  # ones | alternate | alternate_pairs | list
    offsets_deg: list[float] | None = None
    t_settle: float = 2.0
    t_ramp: float = 1.0
    csv: str | None = None  # joint commands from this CSV instead of the formula

    def validate(self, path):
        if self.preset is not None and self.preset not in PRESETS:
            raise ConfigError(
                f"{path}.preset: unknown gait {self.preset!r}; expected one of "
                f"{sorted(PRESETS)} or null"
            )
        if self.preset is None and self.csv is None:
            for n in ("amp_pitch_deg", "amp_yaw_deg", "freq"):
                if getattr(self, n) is None:
                    raise ConfigError(f"{path}.{n}: required when preset is null")
        f = self.resolved()[2]
        if not f > 0:
            raise ConfigError(f"{path}.freq: must be > 0, got {f}")
        for n in ("t_settle", "t_ramp"):
            if getattr(self, n) < 0:
                raise ConfigError(f"{path}.{n}: must be >= 0, got {getattr(self, n)}")
        if isinstance(self.signs, str) and self.signs not in (
            "ones",
            "alternate",
            "alternate_pairs",
        ):
            raise ConfigError(
                f"{path}.signs: expected ones, alternate, alternate_pairs or a "
                f"list, got {self.signs!r}"
            )
        if self.csv is not None and not os.path.isfile(self.csv):
            raise ConfigError(f"{path}.csv: file not found: {self.csv!r}")

    def resolved(self):
        a_p, a_y, f = PRESETS[self.preset] if self.preset else (None, None, None)
        return (
            self.amp_pitch_deg if self.amp_pitch_deg is not None else a_p,
            self.amp_yaw_deg if self.amp_yaw_deg is not None else a_y,
            self.freq if self.freq is not None else f,
        )

    def sign_array(self, n_joints):
        if not isinstance(self.signs, str):
            return np.asarray(self.signs, float)
        k = np.arange(n_joints)
        return {
            "ones": np.ones(n_joints),
            "alternate": (-1.0) ** k,
            "alternate_pairs": np.where((k // 2) % 2 == 0, 1.0, -1.0),
        }[self.signs]


@dataclass
class SurfaceSection:
    kind: str = "flat"  # flat | incline | heightmap
    incline_deg: float = 0.0
    incline_dir_deg: float = 0.0
    z0: float = 0.0
    heightmap: str | None = None  # .npy file (ny, nx) of heights, loaded without pickle
    origin: list[float] = field(default_factory=lambda: [0.0, 0.0])
    spacing: float = 0.02

    def validate(self, path):
        if self.kind not in ("flat", "incline", "heightmap"):
            raise ConfigError(
                f"{path}.kind: expected flat, incline or heightmap, got {self.kind!r}"
            )
        if self.kind == "heightmap":
            if self.heightmap is None:
                raise ConfigError(f"{path}.heightmap: required for kind 'heightmap'")
            if not os.path.isfile(self.heightmap):
                raise ConfigError(f"{path}.heightmap: file not found: {self.heightmap!r}")
        if not self.spacing > 0:
            raise ConfigError(f"{path}.spacing: must be > 0, got {self.spacing}")
        if not -80 <= self.incline_deg <= 80:
            raise ConfigError(
                f"{path}.incline_deg: must be within [-80, 80], got {self.incline_deg}"
            )
        if len(self.origin) != 2:
            raise ConfigError(f"{path}.origin: expected [x, y], got {self.origin}")


@dataclass
class RigidSection:
    """The seed's Simscape values (docs/model.md §3)."""

    k: float = 1e4
    b: float = 1e3
    w: float = 1e-3
    mu_s: float = 0.5
    mu_d: float = 0.3
    v_crit: float = 1e-3
    implicit: bool = True

    def validate(self, path):
        for n in ("k", "w", "v_crit"):
            if not getattr(self, n) > 0:
                raise ConfigError(f"{path}.{n}: must be > 0, got {getattr(self, n)}")
        for n in ("b", "mu_s", "mu_d"):
            if not getattr(self, n) >= 0:
                raise ConfigError(f"{path}.{n}: must be >= 0, got {getattr(self, n)}")


@dataclass
class CompliantSection:
    """Defaults: the stiff ("rigid-like") set; configs/sidewinding_compliant_soft.yaml has the
    sand-like set."""

    k_n: float = 1e4
    d_n: float = 100.0
    k_t: float = 5e3
    d_t: float = 50.0
    mu: float = 0.45
    alpha: float = 20.0
    eps_v: float = 1e-3
    implicit: bool = True

    def validate(self, path):
        for n in ("k_n", "k_t", "eps_v"):
            if not getattr(self, n) > 0:
                raise ConfigError(f"{path}.{n}: must be > 0, got {getattr(self, n)}")
        for n in ("d_n", "d_t", "mu", "alpha"):
            if not getattr(self, n) >= 0:
                raise ConfigError(f"{path}.{n}: must be >= 0, got {getattr(self, n)}")


@dataclass
class TerrainSection:
    """``surface`` is the undeformed ground of every model (SCM's initial soil level too);
    ``scm`` and ``dem`` are None unless given, or unless ``model`` selects them (then their
    defaults)."""

    model: str = "rigid"  # rigid | compliant | scm | dem
    surface: SurfaceSection = field(default_factory=SurfaceSection)
    rigid: RigidSection = field(default_factory=RigidSection)
    compliant: CompliantSection = field(default_factory=CompliantSection)
    scm: SCMConfig | None = None  # cobrax.soil.config: parsed by SCMConfig.from_dict
    dem: DEMSection | None = None  # cobrax.dem.ground

    def __post_init__(self):
        if self.model == "scm" and self.scm is None:
            from cobrax.soil.config import SCMConfig

            self.scm = SCMConfig()
        if self.model == "dem" and self.dem is None:
            from cobrax.dem.ground import DEMSection

            self.dem = DEMSection()

    def validate(self, path):
        if self.model not in ("rigid", "compliant", "scm", "dem"):
            raise ConfigError(
                f"{path}.model: expected rigid, compliant, scm or dem, got {self.model!r}"
            )


@dataclass
class InitSection:
    pos: list[float] = field(default_factory=lambda: [0.0, 0.0])  # head xy
    yaw_deg: float = 0.0
    height: float | None = None  # head z; default: capsule radius above the surface

    def validate(self, path):
        if len(self.pos) != 2:
            raise ConfigError(f"{path}.pos: expected [x, y], got {self.pos}")


@dataclass
class SimSection:
    duration: float = 12.0
    dt: float = 1e-3
    log_rate: float = 500.0
    gravity: float = 9.81
    dtype: str = "float32"
    init: InitSection = field(default_factory=InitSection)

    def validate(self, path):
        for n in ("duration", "dt", "log_rate"):
            if not getattr(self, n) > 0:
                raise ConfigError(f"{path}.{n}: must be > 0, got {getattr(self, n)}")
        if self.dtype not in ("float32", "float64"):
            raise ConfigError(f"{path}.dtype: expected float32 or float64, got {self.dtype!r}")
        ratio = 1.0 / (self.dt * self.log_rate)
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(
                f"{path}.log_rate: must divide the step rate 1/dt = "
                f"{1 / self.dt:g} Hz, got {self.log_rate:g}"
            )
        if self.gravity < 0:
            raise ConfigError(f"{path}.gravity: must be >= 0, got {self.gravity}")


@dataclass
class OutputSection:
    dir: str = "runs/default"
    plot: bool = True

    def validate(self, path):
        if not self.dir:
            raise ConfigError(f"{path}.dir: must not be empty")


@dataclass
class Config:
    name: str = "cobrax"
    robot: RobotSection = field(default_factory=RobotSection)
    gait: GaitSection = field(default_factory=GaitSection)
    terrain: TerrainSection = field(default_factory=TerrainSection)
    sim: SimSection = field(default_factory=SimSection)
    output: OutputSection = field(default_factory=OutputSection)

    def validate(self, path=""):
        pass


# ----------------------------------------------------------------------------- loading


def _check_type(value, tp, path):
    """Return value converted to tp (int → float allowed) or raise ConfigError."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(value, a, path)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(
            errors[0]
            if len(errors) == 1
            else f"{path}: expected {_tname(tp)}, got {type(value).__name__} {value!r}"
        )
    if dataclasses.is_dataclass(tp) and hasattr(tp, "from_dict"):  # a section with its own parser
        try:
            return tp.from_dict(value, path)
        except ConfigError:
            raise
        except ValueError as e:
            raise ConfigError(str(e)) from None
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {type(value).__name__}")
        return from_dict(tp, value, path)
    if origin is list:
        (a,) = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__} {value!r}")
        return [_check_type(v, a, f"{path}[{i}]") for i, v in enumerate(value)]
    if tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {type(value).__name__}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {type(value).__name__} {value!r}")
        if not np.isfinite(value):
            raise ConfigError(f"{path}: must be finite, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {type(value).__name__} {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {type(value).__name__} {value!r}")
        return value
    raise TypeError(f"unsupported config type {tp}")


def _tname(tp):
    return getattr(tp, "__name__", str(tp))


def _hints(cls) -> dict:
    """Field types of a section class. The SCM and DEM section classes live with their models,
    whose modules import this one, so their names are resolved here, when a config is read."""
    from cobrax.dem.ground import DEMSection
    from cobrax.soil.config import SCMConfig

    return typing.get_type_hints(cls, localns={"SCMConfig": SCMConfig, "DEMSection": DEMSection})


def from_dict(cls, d: dict, path: str = ""):
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    for k in d:
        if k not in names:
            where = f"{path}.{k}" if path else str(k)
            raise ConfigError(f"{where}: unknown key; valid keys here: {', '.join(names)}")
    kw = {}
    for k, v in d.items():
        kw[k] = _check_type(v, hints[k], f"{path}.{k}" if path else k)
    obj = cls(**kw)
    try:
        obj.validate(path or cls.__name__.lower())
    except ConfigError:
        raise
    except ValueError as e:  # range checks of the domain objects (RobotConfig, SCMConfig...)
        raise ConfigError(str(e)) from None
    return obj


def parse_override(s: str) -> tuple[list[str], Any]:
    if "=" not in s:
        raise ConfigError(f"--set {s!r}: expected key=value (e.g. gait.freq=0.2)")
    key, val = s.split("=", 1)
    key = key.strip()
    if not key or any(not p for p in key.split(".")):
        raise ConfigError(f"--set {s!r}: bad key {key!r}")
    try:
        value = safe_load(val) if val.strip() else None
    except yaml.YAMLError:
        value = val
    return key.split("."), value


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    for s in overrides or []:
        keys, value = parse_override(s)
        node = raw
        for k in keys[:-1]:
            nxt = node.get(k)
            if nxt is None:
                nxt = node[k] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {s!r}: {k} is not a section")
            node = nxt
        node[keys[-1]] = value
    return raw


def _resolve_paths(raw: dict, base: str) -> None:
    """Make file references relative to the config file's directory if they exist there."""

    def fix(sec, key):
        if isinstance(sec, dict) and isinstance(sec.get(key), str):
            p = sec[key]
            if not os.path.isabs(p) and not os.path.exists(p):
                cand = os.path.join(base, p)
                if os.path.exists(cand):
                    sec[key] = cand

    fix(raw.get("robot"), "urdf")
    fix(raw.get("gait"), "csv")
    t = raw.get("terrain")
    if isinstance(t, dict):
        fix(t.get("surface"), "heightmap")


def load_config(
    path: str | None, overrides: list[str] | None = None, raw: dict | None = None
) -> Config:
    """Load and validate a YAML config (or a raw mapping). Raises ConfigError."""
    if raw is None:
        try:
            with open(path) as f:
                raw = safe_load(f)
        except OSError as e:
            raise ConfigError(f"{path}: cannot read config: {e.strerror}") from None
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: invalid YAML: {e}") from None
        if raw is None:  # an empty file (or only comments) is a mistake, not "all defaults"
            raise ConfigError(
                f"{path}: the config is empty; give at least one section (e.g. 'name: run'), or "
                f"copy one of configs/*.yaml"
            )
        if not isinstance(raw, dict):
            raise ConfigError(f"{path}: top level must be a mapping, got {type(raw).__name__}")
        _resolve_paths(raw, os.path.dirname(os.path.abspath(path)))
    raw = apply_overrides(raw, overrides or [])
    cfg = from_dict(Config, raw, "")
    if cfg.terrain.model == "dem":  # the DEM step must sub-cycle the robot's
        from cobrax.dem.ground import substeps

        substeps(cfg.terrain.dem, cfg.sim.dt, "terrain.dem")
    return cfg


def config_warnings(cfg: Config, metrics: bool = True) -> list[str]:
    """What is valid but probably not meant, one line each (the CLI prints them on stderr):

    * with ``metrics`` (commands that report summary metrics: simulate, sweep), a duration that
      ends inside the gait's settle + ramp: the metrics, measured from ``t_settle + t_ramp`` on,
      then fall back to the whole log, the settling phase;
    * the rigid law's dynamic friction above its static one (``mu_d > mu_s``): the law is
      defined for it (the slip friction then rises from ``mu_s`` to ``mu_d`` with the slip
      speed), fits and sweeps may pass through it, so it is not refused, but real surfaces have
      ``mu_d <= mu_s``.
    """
    out = []
    g = cfg.gait
    t0 = g.t_settle + g.t_ramp
    if metrics and g.csv is None and cfg.sim.duration <= t0:
        out.append(
            f"sim.duration {cfg.sim.duration:g} s ends inside the gait's settle + ramp "
            f"(gait.t_settle {g.t_settle:g} s + gait.t_ramp {g.t_ramp:g} s): the per-cycle "
            f"metrics cover the settling phase"
        )
    r = cfg.terrain.rigid
    if cfg.terrain.model == "rigid" and r.mu_d > r.mu_s:
        out.append(
            f"terrain.rigid.mu_d {r.mu_d:g} > terrain.rigid.mu_s {r.mu_s:g}: dynamic friction "
            f"above static (the slip friction then rises with the slip speed)"
        )
    return out


def to_dict(cfg) -> dict:
    """A config (or section) as the plain mapping that loads back to an equal one: sections as
    mappings, a section with its own parser by its ``to_dict()`` (:class:`SCMConfig`)."""
    if dataclasses.is_dataclass(cfg) and hasattr(cfg, "to_dict"):
        return cfg.to_dict()
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, list | tuple):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    return cfg

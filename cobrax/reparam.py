"""Calibration parameters: user names, bounds by reparameterisation, and addressing inside the
simulation's parameters.

A calibrated quantity is named by the user (``kphi``, ``n``, ``mu``, ``k_t``, ``mass``, ...). The
registry :data:`PARAMS` maps each name to the *field name* it sets in one section of
:class:`cobrax.rollout.SimParams` (``scope``: ``ground`` for the ground law or soil, ``robot`` for
the robot's physical parameters, ``gait`` for the gait's amplitudes, phase step and frequency)
and to a bound-enforcing map from an unconstrained raw value ``u`` to the physical value θ:

* ``"log"``   (moduli, stiffnesses, damping, lengths): θ = exp(u), θ ∈ (0, ∞);
* ``"logit"`` (a bounded quantity θ ∈ (lo, hi)): θ = lo + (hi - lo)·sigmoid(u).

The optimiser works on ``u`` (any value is admissible, so no projection is needed); the report
is in θ. :func:`resolve` takes a whole ``SimParams`` (paths then start with ``ground`` or
``robot``) or a ground-params pytree alone (ground names only). The field is found by name
anywhere in its section (NamedTuples, nested:
SCM's ``SCMParams(soil=SoilParams(K_phi, ...), surface)`` or the compliant law's flat
``CompliantParams(k_n, ..., mu, ...)``), so new terrain models need no code here as long as their
params are NamedTuples with these field names. A name whose field the current terrain model does
not have is an error naming the model's parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["ParamSpec", "ParamSet", "PARAMS", "available_names", "registry", "resolve"]


@dataclass(frozen=True)
class ParamSpec:
    """One calibratable quantity.

    Attributes:
        name: user name (``kphi``).  field: NamedTuple field in its section (``K_phi``).
        transform: ``"log"`` or ``"logit"``.  lo, hi: bounds of the logit map (physical units).
        unit: for reports.  doc: one-line meaning.  scope: the ``SimParams`` section that holds
        the field (``"ground"``, ``"robot"`` or ``"gait"``).  section: where in the scope the
        field must sit when it names different quantities in different models: the NamedTuple
        fields above it (``("soil",)`` for the SCM soil's Janosi ``k``, ``()`` for a field of the
        ground law itself, as the rigid law's stiffness ``k``); None: anywhere.
    """

    name: str
    field: str
    transform: str
    lo: float = 0.0
    hi: float = math.inf
    unit: str = ""
    doc: str = ""
    scope: str = "ground"
    section: tuple[str, ...] | None = None


def _log(name, field, unit, doc, scope="ground", section=None):
    return ParamSpec(name, field, "log", 0.0, math.inf, unit, doc, scope, section)


def _logit(name, field, lo, hi, unit, doc, scope="ground"):
    return ParamSpec(name, field, "logit", lo, hi, unit, doc, scope)


PARAMS: dict[str, ParamSpec] = {
    p.name: p
    for p in [
        # SCM soil (cobrax.soil.SoilParams), Chrono's names and units
        _log("kphi", "K_phi", "N/m^(2+n)", "Bekker frictional modulus"),
        _log("kc", "K_c", "N/m^(1+n)", "Bekker cohesive modulus"),
        _logit("n", "n", 0.1, 2.0, "-", "Bekker sinkage exponent"),
        _log("c", "c", "Pa", "Mohr-Coulomb cohesion"),
        _logit("phi", "phi_deg", 5.0, 50.0, "deg", "Mohr-Coulomb friction angle"),
        _log("k", "k", "m", "Janosi shear deformation modulus", section=("soil",)),
        _log("K", "K", "Pa/m", "SCM elastic unload/reload stiffness"),
        _log("R", "R", "Pa*s/m", "SCM vertical damping"),
        _logit("erosion_angle", "erosion_angle", 1.0, 89.0, "deg", "bulldozing repose angle"),
        _logit("flow_factor", "flow_factor", 0.0, 1.0, "-", "bulldozing flow factor"),
        # contact friction (compliant law, SCM robot-soil friction if the model has one)
        _logit("mu", "mu", 0.0, 1.5, "-", "Coulomb friction coefficient"),
        _logit("mu_s", "mu_s", 0.0, 1.5, "-", "static friction (rigid ground)"),
        _logit("mu_d", "mu_d", 0.0, 1.5, "-", "dynamic friction (rigid ground)"),
        # compliant contact-implicit law (cobrax.contact.compliant.CompliantParams)
        _log("k_n", "k_n", "N/m", "normal stiffness per link"),
        _log("d_n", "d_n", "N*s/m", "normal damping per link"),
        _log("k_t", "k_t", "N/m", "tangential stiffness per link"),
        _log("d_t", "d_t", "N*s/m", "tangential damping per link"),
        _log("alpha", "alpha", "1/s", "tangential spring decay in slip"),
        _log("eps_v", "eps_v", "m/s", "slip velocity floor"),
        # rigid ground (cobrax.contact.rigid.RigidParams)
        _log("k_rigid", "k", "N/m", "rigid-ground normal stiffness", section=()),
        _log("b", "b", "N*s/m", "rigid-ground damping"),
        _log("w", "w", "m", "rigid-ground transition width"),
        _log("v_crit", "v_crit", "m/s", "rigid-ground stiction velocity"),
        # the robot (cobrax.rollout.RobotParams)
        _log("mass", "mass", "kg", "robot total mass (links keep their shares)", "robot"),
        _log("kp", "kp", "N*m/rad", "servo position gain", "robot"),
        _log("joint_damping", "joint_damping", "N*m*s/rad", "joint viscous damping", "robot"),
        _log("torque_limit", "torque_limit", "N*m", "servo torque saturation", "robot"),
        _log("speed_limit", "speed_limit", "rad/s", "servo set-point rate limit", "robot"),
        # the gait (cobrax.gait.GaitParams; sweeps also take the *_deg aliases in degrees)
        _logit("amp_pitch", "amp_pitch", 0.0, math.pi / 2, "rad", "pitch-wave amplitude", "gait"),
        _logit("amp_yaw", "amp_yaw", 0.0, math.pi / 2, "rad", "yaw-wave amplitude", "gait"),
        _logit("phase_step", "phase_step", 0.0, math.pi, "rad", "phase lag per joint", "gait"),
        _log("freq", "freq", "Hz", "gait frequency", "gait"),
    ]
}
# Chrono / field spellings accepted as aliases of the user names.
_ALIASES = {"K_phi": "kphi", "K_c": "kc", "phi_deg": "phi"}


def _field_paths(tree, prefix=()) -> dict[str, list[tuple[str, ...]]]:
    """field name → list of paths (tuples of field names) to array leaves in nested NamedTuples."""
    out: dict[str, list[tuple[str, ...]]] = {}
    if not hasattr(tree, "_fields"):
        return out
    for f in tree._fields:
        v = getattr(tree, f)
        if hasattr(v, "_fields"):
            for k, paths in _field_paths(v, prefix + (f,)).items():
                out.setdefault(k, []).extend(paths)
        elif v is not None:
            out.setdefault(f, []).append(prefix + (f,))
    return out


def _get(tree, path):
    for f in path:
        tree = getattr(tree, f)
    return tree


def _set(tree, path, value):
    if len(path) == 1:
        return tree._replace(**{path[0]: value})
    return tree._replace(**{path[0]: _set(getattr(tree, path[0]), path[1:], value)})


#: the SimParams sections a registry name can address
SCOPES = ("ground", "robot", "gait")


def _scoped_paths(params) -> dict[str, dict[str, list[tuple[str, ...]]]]:
    """scope → field name → paths, for a SimParams (paths from its root) or a ground-params
    pytree alone (scope ``ground`` only)."""
    fields = getattr(params, "_fields", ())
    if "ground" in fields and "robot" in fields:
        return {s: _field_paths(getattr(params, s), (s,)) for s in SCOPES if s in fields}
    return {"ground": _field_paths(params)}


def _matching(spec: ParamSpec, scoped, params) -> list[tuple[str, ...]]:
    """The paths of ``spec``'s field in ``params`` that sit in its ``section``."""
    found = scoped.get(spec.scope, {}).get(spec.field, [])
    if spec.section is None:
        return found
    skip = 1 if "robot" in getattr(params, "_fields", ()) else 0  # the scope's own name
    return [p for p in found if tuple(p[skip:-1]) == spec.section]


def available_names(params) -> list[str]:
    """User names of the registry that ``params`` (a SimParams or ground params) can be
    calibrated in."""
    scoped = _scoped_paths(params)
    return [n for n, s in PARAMS.items() if len(_matching(s, scoped, params)) == 1]


def resolve(names, params, model: str = "this terrain model") -> ParamSet:
    """Build a :class:`ParamSet` for ``names`` (a list or a comma-separated string) in
    ``params``: a SimParams (ground and robot names) or a ground-params pytree (ground names).

    Raises ``ValueError`` for an empty list, duplicates, a name not in the registry (listing the
    valid names) and a name the params do not have (listing those they do).
    """
    if isinstance(names, str):
        names = [s.strip() for s in names.split(",") if s.strip()]
    names = [_ALIASES.get(n, n) for n in names]
    if not names:
        raise ValueError("no parameters to calibrate: give at least one name")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"parameter(s) named twice: {', '.join(dup)}")
    unknown = [n for n in names if n not in PARAMS]
    if unknown:
        raise ValueError(
            f"unknown parameter name(s) {', '.join(map(repr, unknown))}; known names: "
            f"{', '.join(PARAMS)}"
        )
    scoped = _scoped_paths(params)
    paths = []
    for n in names:
        spec = PARAMS[n]
        found = _matching(spec, scoped, params)
        if not found:
            where = {
                "ground": model,
                "robot": "these parameters (no robot section)",
                "gait": "these parameters (no gait: a command table or no gait section)",
            }[spec.scope]
            raise ValueError(
                f"parameter {n!r} (field {spec.field!r}) does not exist in {where}; its "
                f"calibratable parameters are: {', '.join(available_names(params))}"
            )
        if len(found) > 1:
            raise ValueError(
                f"parameter {n!r}: field {spec.field!r} is ambiguous in {model} "
                f"({', '.join('.'.join(p) for p in found)})"
            )
        paths.append(found[0])
    return ParamSet(tuple(PARAMS[n] for n in names), tuple(paths))


@dataclass(frozen=True)
class ParamSet:
    """An ordered set of calibrated parameters and where each lives in the params it was
    resolved in (a SimParams or ground params: :meth:`get` and :meth:`apply` take the same kind).

    Vectors are (P,) in the order of ``specs``; every method also accepts leading batch axes
    (..., P). Pure JAX in ``to_physical`` / ``to_raw`` / ``apply`` (traceable), NumPy on the host in
    ``nominal`` and ``sample``.
    """

    specs: tuple[ParamSpec, ...]
    paths: tuple[tuple[str, ...], ...]

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.specs]

    def __len__(self) -> int:
        return len(self.specs)

    def _bounds(self, dtype):
        lo = jnp.asarray([s.lo for s in self.specs], dtype)
        span = jnp.asarray([s.hi - s.lo if s.transform == "logit" else 1.0 for s in self.specs])
        is_log = jnp.asarray([s.transform == "log" for s in self.specs])
        return lo, span.astype(dtype), is_log

    def to_physical(self, u):
        """raw (..., P) → physical θ (..., P)."""
        u = jnp.asarray(u)
        lo, span, is_log = self._bounds(u.dtype)
        return jnp.where(is_log, jnp.exp(u), lo + span * jax.nn.sigmoid(u))

    def dlogtheta_du(self, u):
        """(..., P) diagonal of ∂ log θ / ∂ u, to move a Jacobian from raw to log-θ coordinates."""
        u = jnp.asarray(u)
        lo, span, is_log = self._bounds(u.dtype)
        s = jax.nn.sigmoid(u)
        return jnp.where(is_log, 1.0, span * s * (1.0 - s) / (lo + span * s))

    def to_raw(self, theta):
        """physical θ (..., P) → raw (..., P); θ must lie strictly inside the bounds."""
        theta = np.asarray(theta, dtype=np.float64)
        self.check_inside(theta)
        out = np.empty_like(theta)
        for j, s in enumerate(self.specs):
            x = theta[..., j]
            if s.transform == "log":
                out[..., j] = np.log(x)
            else:
                p = (x - s.lo) / (s.hi - s.lo)
                out[..., j] = np.log(p) - np.log1p(-p)
        return out

    def check_inside(self, theta) -> None:
        """Raise ``ValueError`` naming the first value outside its open interval."""
        theta = np.asarray(theta, dtype=np.float64)
        for j, s in enumerate(self.specs):
            x = theta[..., j]
            if not (np.all(np.isfinite(x)) and np.all(x > s.lo) and np.all(x < s.hi)):
                raise ValueError(
                    f"parameter {s.name!r}: value(s) {np.ravel(x)[:4].tolist()} outside the "
                    f"open interval ({s.lo:g}, {s.hi:g})"
                )

    def _paths_in(self, params) -> tuple[tuple[str, ...], ...]:
        """The paths from ``params``' root: a set resolved in ground params alone also works on a
        whole SimParams (its paths then start at ``ground``)."""
        fields = getattr(params, "_fields", ())
        if "ground" in fields and "robot" in fields:
            return tuple(p if p[0] in SCOPES else ("ground",) + p for p in self.paths)
        return self.paths

    def get(self, params) -> np.ndarray:
        """(P,) the current (uniform) values in ``params``, host float64."""
        vals = []
        for p in self._paths_in(params):
            leaf = np.asarray(_get(params, p), dtype=np.float64)
            vals.append(float(np.mean(leaf)))
        return np.asarray(vals)

    def apply(self, params, theta):
        """``params`` with each parameter set to θ (P,) (broadcast over a spatially varying
        field's shape, in the field's dtype). Traceable."""
        for j, p in enumerate(self._paths_in(params)):
            leaf = _get(params, p)
            v = jnp.broadcast_to(jnp.asarray(theta[j], leaf.dtype), jnp.shape(leaf))
            params = _set(params, p, v)
        return params

    def sample(
        self,
        rng: np.random.Generator,
        n: int,
        nominal,
        *,
        ranges: dict[str, tuple[float, float]] | None = None,
        spread: float = 3.0,
    ) -> np.ndarray:
        """(n, P) physical initial guesses: uniform in raw space over each parameter's range
        (:meth:`raw_box`)."""
        lo_u, hi_u = self.raw_box(nominal, ranges=ranges, spread=spread)
        u = lo_u + (hi_u - lo_u) * rng.uniform(size=(n, len(self)))
        return self.physical_host(u)

    def raw_box(
        self, nominal, *, ranges: dict[str, tuple[float, float]] | None = None, spread: float = 3.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """((P,), (P,)) the raw-space bounds of the initial-guess ranges.

        Range per parameter: ``ranges[name]`` if given, else for ``"log"`` parameters
        [nominal/spread, nominal·spread] (log-uniform), for ``"logit"`` ones the middle 80 % of
        (lo, hi) (uniform in the sigmoid's argument, i.e. denser near the middle).
        """
        ranges = dict(ranges or {})
        unknown = set(ranges) - set(self.names)
        if unknown:
            raise ValueError(f"init ranges for parameters not calibrated: {sorted(unknown)}")
        nominal = np.asarray(nominal, dtype=np.float64)
        lo_u, hi_u = np.empty(len(self)), np.empty(len(self))
        for j, s in enumerate(self.specs):
            if s.name in ranges:
                a, b = (float(v) for v in ranges[s.name])
            elif s.transform == "log":
                if not nominal[j] > 0:
                    raise ValueError(
                        f"parameter {s.name!r}: nominal value {nominal[j]:g} is not > 0; give "
                        f"an initial range for it"
                    )
                a, b = nominal[j] / spread, nominal[j] * spread
            else:
                a, b = s.lo + 0.1 * (s.hi - s.lo), s.hi - 0.1 * (s.hi - s.lo)
            if not a < b:
                raise ValueError(f"parameter {s.name!r}: initial range ({a:g}, {b:g}) is empty")
            lo_u[j], hi_u[j] = self._raw1(j, a), self._raw1(j, b)
        return lo_u, hi_u

    def physical_host(self, u) -> np.ndarray:
        """NumPy float64 twin of :meth:`to_physical` (host; independent of jax_enable_x64)."""
        u = np.asarray(u, np.float64)
        out = np.empty_like(u)
        for j, s in enumerate(self.specs):
            if s.transform == "log":
                out[..., j] = np.exp(u[..., j])
            else:
                out[..., j] = s.lo + (s.hi - s.lo) / (1.0 + np.exp(-u[..., j]))
        return out

    def _raw1(self, j, x):
        s = self.specs[j]
        if s.transform == "log":
            if not x > 0:
                raise ValueError(f"parameter {s.name!r}: range bound {x:g} must be > 0")
            return math.log(x)
        if not s.lo < x < s.hi:
            raise ValueError(f"parameter {s.name!r}: {x:g} outside ({s.lo:g}, {s.hi:g})")
        p = (x - s.lo) / (s.hi - s.lo)
        return math.log(p) - math.log1p(-p)


def describe(pset: ParamSet) -> list[dict[str, Any]]:
    """JSON-friendly description of each parameter (name, field, transform, bounds, unit)."""
    return [
        dict(
            name=s.name,
            field=".".join(p),
            transform=s.transform,
            bounds=[s.lo, s.hi if math.isfinite(s.hi) else None],
            unit=s.unit,
        )
        for s, p in zip(pset.specs, pset.paths)
    ]


def registry(params=None) -> list[dict[str, Any]]:
    """The registry as rows (name, scope, field, transform, bounds, unit, doc); with ``params``
    (a SimParams) also ``path``: the leaf the name addresses there (None where these params
    have no such field). ``cobrax params`` prints it."""
    paths: dict[str, str] = {}
    if params is not None:
        names = available_names(params)
        if names:
            pset = resolve(names, params)
            paths = {n: ".".join(p) for n, p in zip(pset.names, pset.paths)}
    rows = []
    for s in PARAMS.values():
        row = dict(
            name=s.name,
            scope=s.scope,
            field=s.field,
            transform=s.transform,
            bounds=[s.lo, s.hi if math.isfinite(s.hi) else None],
            unit=s.unit,
            doc=s.doc,
        )
        if params is not None:
            row["path"] = paths.get(s.name)
        rows.append(row)
    return rows

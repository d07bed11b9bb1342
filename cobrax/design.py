"""Which data to record: rank candidate experiments by the posterior σ they would give.

A *candidate* is one experiment a user could run: a simulation (the config with overrides: gait,
frequency, amplitudes, duration) and the observations recorded in it (``head``, ``links``,
``servo``, ``scan``, each at a rate and with a noise σ). At a prior guess θ₀ of the parameters,
each candidate's Fisher information in the optimiser's raw coordinates u is::

    F_c = J_cᵀ J_c,   J_c = ∂ r_c / ∂ u  at u₀ (the calibration's whitened residual, r / σ)

computed with the calibration's own residual and Jacobian program
(:func:`cobrax.calibrate.programs.compiled_programs`): the same alignment nuisances, samples and
weights a fit of that recording would use. Independent experiments add their information; the
expected 2σ interval of a set S is the Laplace interval of ``Σ_{c∈S} F_c`` around θ₀, and a
parameter is *identifiable* by the calibration's rule (:func:`cobrax.calibrate.uncertainty.
interval_identifiable`: finite and ``ident_factor`` times narrower than its prior range).

:func:`design` evaluates every candidate (candidates of one structure share one compiled
program), ranks them alone, and picks greedily the smallest set that makes every parameter
identifiable (each step adds the candidate that most lowers Σ_j log(width_j / prior width_j)).

On SCM ground the Jacobian is taken by central differences at a relative step (``secant``): the
tangents of an SCM rollout are exact but jagged beyond ~1 s (README, "Gradients through SCM"),
and the design needs the loss's trend, as the calibration does.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from cobrax.config import ConfigError, load_config, safe_load
from cobrax.observations import XH540_CURRENT_LSB, XH540_POSITION_LSB

__all__ = ["Observe", "Candidate", "DEFAULT_NOISE", "load_candidates", "default_candidates",
           "observation_targets", "design"]  # fmt: skip

KINDS = ("head", "links", "servo", "scan")
#: noise σ per observation kind when a candidate does not state it: head VIO/mocap 2 mm, link
#: mocap 1 mm, servo angle and current at the XH540's register resolution (LSB/√12 would be
#: plain quantisation; dithered logs as make-recording writes them: LSB/√6), scan 2 mm
DEFAULT_NOISE = {
    "head": 2e-3,
    "links": 1e-3,
    "servo_q": XH540_POSITION_LSB / math.sqrt(6),
    "servo_current": XH540_CURRENT_LSB / math.sqrt(6),
    "scan": 2e-3,
}
DEFAULT_RATE = {"head": 30.0, "links": 30.0, "servo": 50.0}
#: what the expected intervals assume, said with every design on SCM ground
SCM_NOTE = (
    "the expected intervals assume a fit that reaches the minimum. On SCM ground the loss is "
    "rough, and precise observations (servo telemetry at register resolution) make its dents "
    "thousands of chi2 units deep: on the 5 s calibration headline the LM from 256 starts "
    "stopped far above the truth's loss, where cobrax calibrate --search cmaes reached it "
    "(BENCHMARKS.md, 'Calibration headline with a global search'); check a fit's noise_check"
)


@dataclass(frozen=True)
class Observe:
    """One observation of a candidate: ``kind`` at ``rate_hz`` (not for a scan) with noise
    ``sigma`` (m; for ``servo`` the joint-angle σ [rad] and ``sigma_current`` [A]); ``links``:
    tracked link indices of a ``links`` observation (None: all)."""

    kind: str
    rate_hz: float | None = None
    sigma: float | None = None
    sigma_current: float | None = None
    links: tuple[int, ...] | None = None


@dataclass(frozen=True)
class Candidate:
    """A candidate experiment: ``sets`` (config overrides) and what is recorded in it."""

    name: str
    sets: tuple[str, ...] = ()
    observe: tuple[Observe, ...] = field(default_factory=lambda: (Observe("head"),))


def _observe(raw, where: str, n_links: int) -> Observe:
    if isinstance(raw, str):
        raw = {"kind": raw}
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a kind name or a mapping, got {raw!r}")
    unknown = set(raw) - {"kind", "rate_hz", "sigma", "sigma_current", "links"}
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}")
    kind = raw.get("kind")
    if kind not in KINDS:
        raise ConfigError(f"{where}.kind: expected one of {list(KINDS)}, got {kind!r}")
    for key in ("rate_hz", "sigma", "sigma_current"):
        v = raw.get(key)
        if v is not None and not (isinstance(v, int | float) and v > 0 and math.isfinite(v)):
            raise ConfigError(f"{where}.{key}: expected a positive number, got {v!r}")
    if kind == "scan" and raw.get("rate_hz") is not None:
        raise ConfigError(f"{where}.rate_hz: a scan is taken once, after the run")
    links = raw.get("links")
    if links is not None:
        if kind != "links":
            raise ConfigError(f"{where}.links: only for kind 'links'")
        ok = isinstance(links, list) and links and all(isinstance(i, int) for i in links)
        if not ok or not all(0 <= i < n_links for i in links):
            raise ConfigError(f"{where}.links: expected link indices in 0..{n_links - 1}")
        links = tuple(links)
    return Observe(kind, raw.get("rate_hz"), raw.get("sigma"), raw.get("sigma_current"), links)


def load_candidates(path: str, n_links: int = 12) -> list[Candidate]:
    """Candidates from a YAML file (validated; errors name the file and the entry)::

    candidates:
      - name: gait1-head
        set: ["gait.freq=0.4"]
        observe: [head]                      # or {kind: head, rate_hz: 30, sigma: 0.002}
      - name: gait1-scan
        observe: [{kind: scan, sigma: 0.002}]
    """
    try:
        with open(path, encoding="utf-8") as f:
            raw = safe_load(f)
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the candidates file ({e.strerror})") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("candidates"), list):
        raise ConfigError(f"{path}: expected a mapping with a 'candidates' list")
    if not raw["candidates"]:
        raise ConfigError(f"{path}: candidates: the list is empty")
    out, names = [], set()
    for i, c in enumerate(raw["candidates"]):
        where = f"{path}: candidates[{i}]"
        if not isinstance(c, dict):
            raise ConfigError(f"{where}: expected a mapping, got {c!r}")
        unknown = set(c) - {"name", "set", "observe"}
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}")
        name = c.get("name", f"candidate{i}")
        if not isinstance(name, str) or name in names:
            raise ConfigError(f"{where}.name: expected a unique string, got {name!r}")
        names.add(name)
        sets = c.get("set", [])
        if not isinstance(sets, list) or not all(isinstance(s, str) for s in sets):
            raise ConfigError(f"{where}.set: expected a list of 'path=value' strings")
        obs = c.get("observe", ["head"])
        if not isinstance(obs, list) or not obs:
            raise ConfigError(f"{where}.observe: expected a non-empty list")
        ob = tuple(_observe(o, f"{where}.observe[{j}]", n_links) for j, o in enumerate(obs))
        out.append(Candidate(name, tuple(sets), ob))
    return out


def default_candidates(terrain_model: str) -> list[Candidate]:
    """One candidate per observation kind in the config's own experiment (the scan on SCM only):
    the design then says which kinds to record."""
    kinds = [k for k in KINDS if k != "scan" or terrain_model == "scm"]
    return [Candidate(k, (), (Observe(k),)) for k in kinds]


def observation_targets(sim, log, final, observe, *, seed: int = 0, noisy: bool = False,
                        name: str = "synthetic"):  # fmt: skip
    """Calibration targets of the observations ``observe`` (:class:`Observe`) synthesised from a
    rollout of ``sim`` (its ``log`` and ``final`` state), each at its rate and σ (defaults:
    :data:`DEFAULT_RATE`, :data:`DEFAULT_NOISE`) and prepared as a fit of that recording would
    be. ``noisy`` False: noise-free positions and heights (the Fisher information does not depend
    on the noise draw); True: white noise of each σ, the i-th observation drawn with seed
    ``seed + i``. Servo logs are always rounded to the register resolution with dither (their
    σ). Sources are named ``name:kind``."""
    from cobrax import observations as ob
    from cobrax.calibrate.targets import prepare
    from cobrax.recording import synthesize

    t = np.asarray(log.t, np.float64)
    xpos, xquat = np.asarray(log.xpos, np.float64), np.asarray(log.xquat, np.float64)
    out = []
    for i, o in enumerate(observe):
        src = f"{name}:{o.kind}"
        rate = o.rate_hz or DEFAULT_RATE.get(o.kind)
        sigma = o.sigma or DEFAULT_NOISE.get(o.kind)
        noise = sigma if noisy else 0.0
        if o.kind == "head":
            rec = synthesize(t, xpos[:, 0], xquat[:, 0], rate_hz=rate, noise_sigma=noise,
                             seed=seed + i, source=src)  # fmt: skip
            out.append(prepare("head", sim, rec, sigma=sigma))
        elif o.kind == "links":
            ids = list(o.links or range(sim.cfg.robot.n_links))
            rec = ob.synthesize_link_poses(t, xpos, xquat, ids, rate_hz=rate, noise_sigma=noise,
                                           seed=seed + i, source=src)  # fmt: skip
            out.append(prepare("links", sim, rec, sigma=sigma))
        elif o.kind == "servo":
            rec = ob.synthesize_servo_log(
                t, np.asarray(log.q, np.float64), np.asarray(log.torque, np.float64),
                rate_hz=rate, torque_constant=sim.cfg.robot.torque_constant, seed=seed + i,
                source=src,
            )  # fmt: skip
            out.append(prepare(
                "servo", sim, rec, sigma_q=o.sigma or DEFAULT_NOISE["servo_q"],
                sigma_current=o.sigma_current or DEFAULT_NOISE["servo_current"],
            ))  # fmt: skip
        else:
            if sim.cfg.terrain.model != "scm":
                raise ConfigError(
                    f"{src}: a terrain scan needs SCM ground (terrain.model: scm), the config is "
                    f"on {sim.cfg.terrain.model!r} ground"
                )
            level = sim.model.ground.heights(sim.params.ground, final.ground)
            level = np.asarray(level, np.float64)
            scan = ob.synthesize_scan(*sim.model.ground.node_axes(), level, noise_sigma=noise,
                                      seed=seed + i, source=src)  # fmt: skip
            out.append(prepare("scan", sim, scan, sigma=sigma))
    return out


def _row_blocks(targets):
    """The residual rows of each target (the calibration's order: one block per target)."""
    from cobrax.calibrate.targets import COMPONENTS

    out, k = [], 0
    for t in targets:
        n = t.n_resid(len(COMPONENTS["xyz"]))
        out.append(np.arange(k, k + n))
        k += n
    return out


def _jacobians(targets, pset, u0, jacobian: str, steps, align_mode: str) -> list[np.ndarray]:
    """The whitened residual's Jacobian (N, P) of ``targets`` (in this order) at raw ``u0``, one
    per secant step of ``steps`` (the tangent ignores the step), by one compiled program on one
    copy of the device data."""
    import cobrax.calibrate.programs as cprog
    from cobrax.calibrate.targets import COMPONENTS, check_sigmas

    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    data = cprog.target_data(targets, dtype, check_sigmas(targets))
    _, jac, _ = cprog.compiled_programs(
        targets, pset, align_mode, COMPONENTS["xyz"], "forward", jacobian
    )
    U = jnp.asarray(u0, dtype)[None]
    out = []
    for step in steps:
        _, J, flags = jac(U, data, jnp.asarray(step, dtype))
        J = np.asarray(J, np.float64)[0]
        if not np.all(np.isfinite(J)) or np.any(np.asarray(flags)):
            raise FloatingPointError("the rollout diverged or left the ground at the prior guess")
        out.append(J)
    return out


def _intervals(pset, u0, F):
    """(P, 2) Laplace 2σ intervals in physical units of the information ``F`` around ``u0``
    (an unidentified direction: infinite)."""
    w, V = np.linalg.eigh(0.5 * (F + F.T))
    tiny = max(float(w.max(initial=0.0)), 1e-300) * 1e-12
    with np.errstate(divide="ignore"):
        inv = np.where(w > tiny, 1.0 / np.where(w > tiny, w, 1.0), np.inf)
    seen = V**2 > 1e-24  # (parameter, eigenvector): the parameter loads on that direction
    with np.errstate(invalid="ignore"):
        var = np.where(seen, V**2 * inv[None, :], 0.0).sum(axis=1)
    sd = np.sqrt(var)
    lo = np.where(np.isfinite(sd), u0 - 2 * sd, -np.inf)
    hi = np.where(np.isfinite(sd), u0 + 2 * sd, np.inf)
    with np.errstate(over="ignore"):
        iv = np.stack([np.asarray(pset.to_physical(jnp.asarray(x))) for x in (lo, hi)], 1)
    for j, s in enumerate(pset.specs):  # a side at ±inf in u: the parameter's bound
        if not np.isfinite(lo[j]):
            iv[j, 0] = s.lo
        if not np.isfinite(hi[j]):
            iv[j, 1] = s.hi
        if not np.isfinite(sd[j]):
            iv[j] = (s.lo, s.hi)
    return iv, sd


#: a parameter whose expected 2σ interval changes by more than this factor between secant steps
#: h and 2h is ``step_sensitive``: the differences see the loss's steps, not its trend
STEP_FACTOR = 2.0


def step_ratio(pset, u0, F_h, F_2h) -> np.ndarray:
    """(P,) expected σ from the information at secant step 2h over that at step h (NaN where
    either is infinite). About 1 where the differences follow a smooth trend; on a rough loss the
    information of a parameter the data see only through jumps falls with the step (ratio > 1)."""
    sd_h = _intervals(pset, u0, F_h)[1]
    sd_2h = _intervals(pset, u0, F_2h)[1]
    ok = np.isfinite(sd_h) & np.isfinite(sd_2h) & (sd_h > 0)
    return np.where(ok, sd_2h / np.where(ok, sd_h, 1.0), np.nan)


def step_sensitive(names, ratio, factor: float = STEP_FACTOR) -> list[str]:
    """The names whose :func:`step_ratio` is beyond ``factor`` either way."""
    r = np.asarray(ratio, np.float64)
    return [n for n, x in zip(names, r) if np.isfinite(x) and max(x, 1.0 / x) > factor]


def _score(pset, u0, F, prior, factor):
    from cobrax.calibrate.uncertainty import interval_identifiable

    iv, sd = _intervals(pset, u0, F)
    ok, ratio = interval_identifiable(iv, prior, [s.transform for s in pset.specs], factor)
    # the greedy objective: Σ log(width / prior width), unidentified directions capped
    score = float(np.sum(-np.log(np.clip(ratio, 1e-6, 1e12))))
    return iv, sd, ok, ratio, score


def design(
    config: str,
    names,
    candidates: Sequence[Candidate] | None = None,
    sets: Sequence[str] = (),
    at: dict[str, float] | None = None,
    jacobian: str = "auto",
    secant_step: float = 0.05,
    align_mode: str = "yaw",
    ident_factor: float | None = None,
    init_spread: float = 3.0,
    seed: int = 0,
    progress=None,
) -> dict:
    """Rank ``candidates`` (default: one per observation kind, :func:`default_candidates`) for
    calibrating ``names`` of ``config`` (with ``sets``) at the prior guess ``at`` (name → value;
    default the config's values). Returns the report: each candidate's expected 2σ intervals,
    width ratios and identifiability alone, and the greedy ``selection`` with the combined
    intervals after each addition (``complete``: whether it makes every parameter identifiable).
    With the secant Jacobian the information is also taken at twice the step: each candidate's
    and each selection step's ``step_ratio`` (:func:`step_ratio`) and the report's
    ``step_check`` (the parameters of the final selection whose expected interval changes by more
    than :data:`STEP_FACTOR`: their expected intervals are optimistic on a rough loss).
    """
    from cobrax import rollout as ro
    from cobrax.calibrate.uncertainty import IDENT_FACTOR, prior_range
    from cobrax.reparam import resolve
    from cobrax.simulate import make_simulation

    factor = IDENT_FACTOR if ident_factor is None else float(ident_factor)
    say = progress or (lambda msg: None)
    base = load_config(config, list(sets))
    if candidates is None:
        candidates = default_candidates(base.terrain.model)
    if not candidates:
        raise ValueError("design: no candidates")
    jac = jacobian
    if jac == "auto":
        jac = "secant" if base.terrain.model == "scm" else "tangent"
    if jac not in ("tangent", "secant"):
        raise ValueError(f"jacobian must be 'auto', 'tangent' or 'secant', got {jacobian!r}")
    if not (secant_step > 0 and math.isfinite(secant_step)):
        raise ValueError(f"secant_step must be > 0, got {secant_step}")
    groups: dict[tuple[str, ...], list[int]] = {}  # one simulation per distinct override set
    for i, c in enumerate(candidates):
        groups.setdefault(tuple(c.sets), []).append(i)
    pset = None
    rows: list = [None] * len(candidates)
    infos: list = [None] * len(candidates)
    infos2: list = [None] * len(candidates)  # at twice the secant step (secant only)
    for sets_c, members in groups.items():
        try:
            cfg = load_config(config, list(sets) + list(sets_c))
        except ConfigError as e:
            names_c = ", ".join(candidates[i].name for i in members)
            raise ConfigError(f"candidate(s) {names_c}: {e}") from None
        sim = make_simulation(cfg)
        ps = resolve(names, sim.params)
        if pset is None:
            pset = ps
            theta0 = np.asarray(pset.get(sim.params), np.float64)
            if at:
                unknown = set(at) - set(pset.names)
                if unknown:
                    raise ValueError(f"--at: {sorted(unknown)} are not among {pset.names}")
                theta0 = np.array([at.get(n, v) for n, v in zip(pset.names, theta0)])
            u0 = pset.to_raw(theta0)
            prior = prior_range(pset, theta0, None, init_spread)
        params = pset.apply(sim.params, pset.to_physical(jnp.asarray(u0)))
        label = ", ".join(candidates[i].name for i in members)
        say(f"{label}: rollout at the prior guess...")
        m = sim.model
        final, log = ro.rollout_jit(m, params, ro.init(m, params, sim.qpos0))
        log = jax.tree.map(np.asarray, log)
        # every observation of the group's candidates in one residual: one Jacobian program,
        # its rows split per candidate (each observation block has its own alignment nuisances,
        # so a block's rows are those it has alone)
        owner, targets = [], []
        for i in members:
            c = candidates[i]
            ts = observation_targets(sim, log, final, c.observe, seed=seed, name=c.name)
            targets += ts
            owner += [i] * len(ts)
        h_txt = f", steps {secant_step:g} and {2 * secant_step:g}" if jac == "secant" else ""
        say(f"{label}: Jacobian ({jac}{h_txt}, {len(pset)} parameters, {len(targets)} "
            "observations)...")  # fmt: skip
        # with the secant, also at twice the step: does the information hold?
        steps = (secant_step, 2 * secant_step) if jac == "secant" else (secant_step,)
        Js = _jacobians(targets, pset, u0, jac, steps, align_mode)
        J, J2 = Js[0], (Js[1] if len(Js) > 1 else None)
        blocks = _row_blocks(targets)
        for i in members:
            sel_rows = np.concatenate([b for o, b in zip(owner, blocks) if o == i])
            Ji = J[sel_rows]
            F = Ji.T @ Ji
            iv, sd, ok, ratio, score = _score(pset, u0, F, prior, factor)
            c = candidates[i]
            infos[i] = F
            rows[i] = dict(
                name=c.name, sets=list(c.sets), observe=[o.kind for o in c.observe],
                residuals=int(Ji.shape[0]), interval_2sigma=iv.tolist(), sigma_raw=_finite(sd),
                width_ratio=_finite(ratio), identifiable=ok.tolist(),
                n_identifiable=int(ok.sum()), score=score,
            )  # fmt: skip
            if J2 is not None:
                infos2[i] = J2[sel_rows].T @ J2[sel_rows]
                rows[i]["step_ratio"] = _finite(step_ratio(pset, u0, F, infos2[i]))
    order = sorted(range(len(rows)), key=lambda i: (-rows[i]["n_identifiable"], rows[i]["score"]))
    selection, chosen = [], []
    F_sum = np.zeros_like(infos[0])
    F2_sum = np.zeros_like(infos[0])
    while len(chosen) < len(rows):
        best = None
        for i in range(len(rows)):
            if i in chosen:
                continue
            r = _score(pset, u0, F_sum + infos[i], prior, factor)
            if best is None or (int(r[2].sum()), -r[4]) > (int(best[1][2].sum()), -best[1][4]):
                best = (i, r)
        i, (iv, sd, ok, ratio, score) = best
        chosen.append(i)
        F_sum = F_sum + infos[i]
        selection.append(dict(
            add=rows[i]["name"], interval_2sigma=iv.tolist(), width_ratio=_finite(ratio),
            identifiable=ok.tolist(), score=score,
        ))  # fmt: skip
        if infos2[i] is not None:
            F2_sum = F2_sum + infos2[i]
            selection[-1]["step_ratio"] = _finite(step_ratio(pset, u0, F_sum, F2_sum))
        if ok.all():
            break
    return dict(
        config=os.path.abspath(config), sets=list(sets), parameters=pset.names,
        prior_guess=theta0.tolist(), prior_range=prior.tolist(), ident_factor=factor,
        jacobian=jac, secant_step=secant_step if jac == "secant" else None,
        rule=f"identifiable: expected 2σ interval finite and {factor:g}x narrower than the prior "
        "range (log θ for log parameters, θ for bounded ones)",
        candidates=rows, ranking=[rows[i]["name"] for i in order], selection=selection,
        complete=bool(selection and all(selection[-1]["identifiable"])),
        **({"note": SCM_NOTE} if base.terrain.model == "scm" else {}),
        **(
            {"step_check": _step_check(pset.names, selection[-1]["step_ratio"], secant_step)}
            if "step_ratio" in selection[-1] else {}
        ),
    )  # fmt: skip


def _step_check(names, ratio, h) -> dict:
    """The report's ``step_check`` of the final selection's ``step_ratio``."""
    r = np.array([np.nan if x is None else x for x in ratio], np.float64)
    bad = step_sensitive(names, r)
    out = dict(steps=[h, 2 * h], factor=STEP_FACTOR, sensitive=bad)
    if bad:
        out["note"] = (
            f"the expected intervals of {', '.join(bad)} change by more than {STEP_FACTOR:g}x "
            f"between secant steps {h:g} and {2 * h:g}: the differences see the loss's steps, not "
            "its trend, so those intervals are optimistic (docs/calibration.md section 11)"
        )
    return out


def _finite(a) -> list:
    return [float(x) if np.isfinite(x) else None for x in np.asarray(a, np.float64)]

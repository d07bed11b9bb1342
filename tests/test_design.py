"""cobrax design (cobrax/design.py): expected intervals from the Fisher information of candidate
experiments, the greedy smallest identifying set, candidate-file validation.

Integration problem: a 6-link robot on rigid ground, 0.6 s at dt 2 ms (gait from 0.1 s), float64,
parameters mu_d and v_crit; candidates head, link poses and servo telemetry of the one experiment
(one simulation: one Jacobian program for the three, rows split per candidate)."""

import json
import os

import numpy as np
import pytest

from cobrax import design as dz
from cobrax.config import ConfigError
from cobrax.reparam import resolve

CFG = os.path.join(os.path.dirname(__file__), "..", "configs", "sidewinding_rigid.yaml")
SETS = [
    "robot.n_links=6",
    "robot.length=0.85",
    "robot.mass=3.0",
    "sim.duration=0.6",
    "sim.dt=2e-3",
    "sim.log_rate=50",
    "gait.t_settle=0.1",
    "gait.t_ramp=0.1",
    "gait.freq=1.0",
    "sim.dtype=float64",
]
NAMES = "mu_d,v_crit"
CANDS = [dz.Candidate("head", (), (dz.Observe("head"),)),
         dz.Candidate("links", (), (dz.Observe("links", links=(2, 5)),)),
         dz.Candidate("servo", (), (dz.Observe("servo"),))]  # fmt: skip


def test_intervals_are_the_laplace_ones_of_the_information():
    """Linear-Gaussian: with F = JᵀJ, the 2σ interval in raw u is u ± 2·sqrt(diag F⁻¹); a
    direction F does not see gives the parameter's whole range."""
    from cobrax.config import load_config
    from cobrax.simulate import make_simulation

    sim = make_simulation(load_config(CFG, ["sim.duration=0.01"]))
    pset = resolve(NAMES, sim.params)
    u0 = pset.to_raw(np.array([0.4, 1e-3]))
    rng = np.random.default_rng(0)
    J = rng.normal(size=(50, 2))
    F = J.T @ J
    iv, sd = dz._intervals(pset, u0, F)
    np.testing.assert_allclose(sd, np.sqrt(np.diag(np.linalg.inv(F))), rtol=1e-10)
    lo = np.asarray(pset.to_physical(u0 - 2 * sd))
    np.testing.assert_allclose(iv[:, 0], lo, rtol=1e-12)
    F1 = np.diag([4.0, 0.0])  # v_crit unseen
    iv, sd = dz._intervals(pset, u0, F1)
    assert sd[0] == pytest.approx(0.5) and not np.isfinite(sd[1])
    assert tuple(iv[1]) == (0.0, np.inf)


def test_step_ratio_flags_information_that_falls_with_the_secant_step():
    """The step check: the σ at twice the secant step over that at the step, per parameter; a
    parameter whose σ changes by more than STEP_FACTOR is step-sensitive; an unseen one is
    neither (NaN)."""
    from cobrax.config import load_config
    from cobrax.simulate import make_simulation

    sim = make_simulation(load_config(CFG, ["sim.duration=0.01"]))
    pset = resolve(NAMES, sim.params)
    u0 = pset.to_raw(np.array([0.4, 1e-3]))
    F_h = np.diag([100.0, 100.0])
    r = dz.step_ratio(pset, u0, F_h, np.diag([81.0, 100.0 / 16]))  # σ ×1.11 and ×4
    np.testing.assert_allclose(r, [10 / 9, 4.0])
    assert dz.step_sensitive(["mu_d", "v_crit"], r) == ["v_crit"]
    assert dz.step_sensitive(["mu_d", "v_crit"], 1.0 / r) == ["v_crit"]  # either way
    r0 = dz.step_ratio(pset, u0, np.diag([100.0, 0.0]), np.diag([100.0, 0.0]))
    assert r0[0] == pytest.approx(1.0) and np.isnan(r0[1])
    chk = dz._step_check(["mu_d", "v_crit"], [1.1, 4.0], 0.05)
    assert (
        chk["sensitive"] == ["v_crit"] and "v_crit" in chk["note"] and chk["steps"] == [0.05, 0.1]
    )
    assert "note" not in dz._step_check(["mu_d", "v_crit"], [1.1, None], 0.05)


def test_candidates_file_is_validated(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("candidates:\n  - name: a\n    observe: [head, {kind: scan, sigma: 0.002}]\n"
                 "  - name: b\n    set: ['gait.freq=0.5']\n    observe: [{kind: links, "
                 "links: [0, 3], rate_hz: 60}]\n")  # fmt: skip
    a, b = dz.load_candidates(str(p), n_links=6)
    assert a.observe[1] == dz.Observe("scan", sigma=0.002)
    assert b.sets == ("gait.freq=0.5",) and b.observe[0].links == (0, 3)
    for text, msg in [
        ("candidates: []\n", "the list is empty"),
        ("foo: 1\n", "'candidates' list"),
        ("candidates:\n  - observe: [sonar]\n", r"candidates\[0\]\.observe\[0\]\.kind"),
        ("candidates:\n  - observe: [{kind: head, rate_hz: -1}]\n", "rate_hz: expected a posi"),
        ("candidates:\n  - observe: [{kind: scan, rate_hz: 5}]\n", "a scan is taken once"),
        ("candidates:\n  - observe: [{kind: links, links: [7]}]\n", r"link indices in 0\.\.5"),
        ("candidates:\n  - {name: a}\n  - {name: a}\n", "unique"),
        ("candidates:\n  - {name: a, sets: []}\n", "unknown key"),
    ]:
        p.write_text(text)
        with pytest.raises(ConfigError, match=msg):
            dz.load_candidates(str(p), n_links=6)


@pytest.fixture(scope="module")
def world(x64):
    """design()'s report, and the same targets' Jacobian from the compiled tangent program it
    used (cached by structure: no second compile) with central differences of the residual
    that program also returns, at u0 ± h e_j."""
    import jax.numpy as jnp

    import cobrax.calibrate.programs as cprog
    from cobrax import rollout as ro
    from cobrax.config import load_config
    from cobrax.simulate import make_simulation

    rep = dz.design(CFG, NAMES, CANDS, sets=SETS, at={"mu_d": 0.4})
    sim = make_simulation(load_config(CFG, SETS))
    pset = resolve(NAMES, sim.params)
    u0 = pset.to_raw(np.asarray(rep["prior_guess"]))
    p = pset.apply(sim.params, pset.to_physical(jnp.asarray(u0)))
    final, log = ro.rollout_jit(sim.model, p, ro.init(sim.model, p, sim.qpos0))
    owner, targets = [], []
    for i, c in enumerate(CANDS):
        ts = dz.observation_targets(sim, log, final, c.observe, seed=0, name=c.name)
        targets += ts
        owner += [i] * len(ts)
    data = cprog.target_data(targets, jnp.float64, True)
    _, jac, _ = cprog.compiled_programs(targets, pset, "yaw", (0, 1, 2), "forward", "tangent")
    h0 = jnp.asarray(0.05, jnp.float64)  # design()'s argument (unused by tangents): same program
    run = lambda u: [np.asarray(a)[0] for a in jac(jnp.asarray(u)[None], data, h0)]  # noqa: E731
    J = run(u0)[1]
    h = 1e-5
    fd = np.stack([(run(u0 + h * e)[0] - run(u0 - h * e)[0]) / (2 * h) for e in np.eye(2)], 1)
    return rep, pset, u0, J, fd, owner, targets


def test_fisher_from_tangents_matches_central_differences(world):
    """The rigid law is C1 along the trajectory: the tangent Jacobian (and so its information)
    equals central differences of the whitened residual (step 1e-5 in raw units, within 5e-5 of
    each column's largest entry); each candidate's reported σ is that of its own rows of it."""
    rep, pset, u0, J, fd, owner, targets = world
    assert rep["jacobian"] == "tangent"
    for j in range(2):  # two of 385 rows differ by 1.6e-5 of the column's largest at XLA level 0
        np.testing.assert_allclose(J[:, j], fd[:, j], rtol=0, atol=5e-5 * np.abs(fd[:, j]).max())
    blocks = dz._row_blocks(targets)
    for i, c in enumerate(rep["candidates"]):
        Ji = J[np.concatenate([b for o, b in zip(owner, blocks) if o == i])]
        assert c["residuals"] == Ji.shape[0] > 0
        _, sd = dz._intervals(pset, u0, Ji.T @ Ji)
        np.testing.assert_allclose(c["sigma_raw"], sd, rtol=1e-9)


def test_ranking_and_selection(world):
    rep = world[0]
    rows = {c["name"]: c for c in rep["candidates"]}
    assert rep["parameters"] == ["mu_d", "v_crit"]
    assert rep["prior_guess"][0] == 0.4
    # more data of the same experiment never widens an interval: the selection's ratios grow
    sel = rep["selection"]
    for prev, nxt in zip(sel, sel[1:]):
        assert all(b >= a * (1 - 1e-9) for a, b in zip(prev["width_ratio"], nxt["width_ratio"]))
    first = rows[sel[0]["add"]]
    assert first["n_identifiable"] == max(c["n_identifiable"] for c in rows.values())
    assert rep["complete"] == all(sel[-1]["identifiable"])
    assert "note" not in rep  # the rough-loss caution is said on SCM ground only
    assert "step_check" not in rep and "step_ratio" not in rep["candidates"][0]  # tangents
    # the ranking is by identified count, then by the summed log width ratio
    key = [(-rows[n]["n_identifiable"], rows[n]["score"]) for n in rep["ranking"]]
    assert key == sorted(key)
    json.dumps(rep)  # a JSON-able report

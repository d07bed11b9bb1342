"""The smooth SCM options (terrain.scm.contact_ramp, damping_ramp): validated, off by default,
and tending to Chrono's exact law as their width goes to 0."""

import jax.numpy as jnp
import numpy as np
import pytest

from cobrax.soil.config import SCMConfig
from cobrax.soil.params import soil_params
from cobrax.soil.scm import make_scm, node_law

pytestmark = pytest.mark.usefixtures("x64")


def _nodes(seed=0, n=4000):
    """Random consistent node states around contact onset: a past deepest sinkage s_last
    (sigma_y = Bekker(s_last), s_p = s_last - sigma_y / K, as after a yield) and trial
    penetrations s - s_p from -1 mm to 3 mm (half of them within 10 um of 0): elastic reloading,
    yielding, not touching; loading and unloading velocities."""
    rng = np.random.default_rng(seed)
    K, oob = 2.5e6, 20.0
    s_last = rng.uniform(0.0, 0.02, n)
    sy = (25.0 * oob + 5e4) * s_last**0.6  # seed sand K_c, K_phi, n
    sp = s_last - sy / K
    e = np.concatenate([rng.uniform(-1e-3, 3e-3, n // 2), rng.uniform(-1e-5, 1e-5, n - n // 2)])
    s = sp + e
    a = dict(hit=rng.uniform(size=n) < 0.9, z_hit=-s, level=-sp, level0=np.zeros(n), sp=sp,
             sy=sy, j=rng.uniform(0, 0.05, n), ca=np.ones(n), vn=rng.normal(0, 0.05, n),
             vt=np.abs(rng.normal(0, 0.05, n)), oob=np.full(n, oob))  # fmt: skip
    return {k: jnp.asarray(v) for k, v in a.items()}, e


def _law(a, **kw):
    soil = soil_params("seed_sand", dtype=jnp.float64)
    return node_law(soil, a["hit"], a["z_hit"], a["level"], a["level0"], a["sp"], a["sy"],
                    a["j"], a["ca"], a["vn"], a["vt"], a["oob"], 1e-3, **kw)  # fmt: skip


@pytest.mark.parametrize("field", ["contact_ramp", "damping_ramp"])
def test_ramp_tends_to_exact_law(field):
    a, e = _nodes()
    exact = _law(a)
    errs = []
    for w in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7):
        r = _law(a, **{field: w})
        for f in ("level", "sp", "sy", "weight", "s"):  # these state updates are the exact ones
            np.testing.assert_array_equal(getattr(r, f), getattr(exact, f))
        diff = np.maximum(np.abs(r.sigma - exact.sigma), np.abs(r.tau - exact.tau))
        diff = np.maximum(diff, 1e6 * np.abs(r.j - exact.j))  # j: the increment is ramped too
        # only nodes inside the ramp (0 < s - s_p < w) differ, and by at most their force
        assert np.all(diff[(e >= w) | (e <= 0)] == 0.0)
        errs.append(float(np.sum(diff)))
    assert all(b < a for a, b in zip(errs, errs[1:]))
    assert errs[-1] < 1e-2 * errs[0]
    # below the smallest positive trial penetration the ramp changes nothing at all
    wmin = 0.5 * float(np.min(e[e > 0]))
    r = _law(a, **{field: wmin})
    for f in ("sigma", "tau", "j"):
        np.testing.assert_array_equal(getattr(r, f), getattr(exact, f))


def test_contact_ramp_is_continuous_at_onset():
    """The node force of the ramp is continuous in the penetration at s = s_p (damping and
    cohesion included); the exact law jumps there by R |v_n| and c (1 - exp(-j/k))."""
    base, _ = _nodes(n=2)
    a = {k: v[:1] for k, v in base.items()}
    a.update(hit=jnp.asarray([True]), vn=jnp.asarray([-0.05]), j=jnp.asarray([0.04]))
    sp = float(a["sp"][0])
    at = lambda e, **kw: _law({**a, "z_hit": jnp.asarray([-(sp + e)])}, **kw)
    for kw, jumps in (({}, True), ({"contact_ramp": 1e-4}, False)):
        lo, hi = at(-1e-12, **kw), at(1e-12, **kw)
        jump = abs(float(hi.sigma[0] - lo.sigma[0])) + abs(float(hi.tau[0] - lo.tau[0]))
        assert (jump > 100.0) if jumps else (jump < 1e-3)


def test_damping_ramp_is_continuous_at_onset():
    base, _ = _nodes(n=2)
    a = {k: v[:1] for k, v in base.items()}
    a.update(hit=jnp.asarray([True]), vn=jnp.asarray([-0.05]), j=jnp.asarray([0.0]))
    sp = float(a["sp"][0])
    at = lambda e, **kw: _law({**a, "z_hit": jnp.asarray([-(sp + e)])}, **kw)
    exact_jump = float(at(1e-12).sigma[0] - at(-1e-12).sigma[0])
    ramp_jump = float(at(1e-12, damping_ramp=1e-4).sigma[0] - at(-1e-12).sigma[0])
    assert exact_jump == pytest.approx(5e3 * 0.05, rel=1e-3)  # R |v_n| of seed sand
    assert abs(ramp_jump) < 1e-3


def test_defaults_are_exact_and_validated():
    cfg = SCMConfig.from_dict({})
    assert cfg.contact_ramp == 0.0 and cfg.damping_ramp == 0.0
    model, _ = make_scm({"size": [0.4, 0.4], "window": 8}, 1)
    assert model.contact_ramp == 0.0 and model.damping_ramp == 0.0
    model, _ = make_scm({"size": [0.4, 0.4], "window": 8, "contact_ramp": 1e-4}, 1)
    assert model.contact_ramp == 1e-4
    for field in ("contact_ramp", "damping_ramp"):
        with pytest.raises(ValueError, match=rf"terrain\.scm\.{field}: must be >= 0"):
            SCMConfig.from_dict({field: -1e-4})
        with pytest.raises(ValueError, match=rf"terrain\.scm\.{field}: expected a number"):
            SCMConfig.from_dict({field: "wide"})


def _bulldoze_case(seed=1):
    """Random levels, three bodies' windows (two overlapping), touched blocks with pressures
    from 1 Pa to 1e4 Pa (sigma / K from 4e-7 to 4e-3 m at K = 2.5e6)."""
    rng = np.random.default_rng(seed)
    ny = nx = 48
    W = 10
    origin = np.array([[12, 14], [17, 18], [30, 10]])
    level = rng.normal(0, 0.01, (ny, nx))
    sigma = np.zeros((ny, nx))
    touched = np.zeros((3, W, W), bool)
    press = np.zeros((3, W, W))
    for b, (ox, oy) in enumerate(origin):
        blk = np.zeros((W, W), bool)
        blk[3:7, 2:8] = True
        touched[b] = blk & (sigma[oy : oy + W, ox : ox + W] == 0)
        p = 10.0 ** rng.uniform(0, 4, (W, W))
        press[b] = np.where(touched[b], p, 0.0)
        sigma[oy : oy + W, ox : ox + W][touched[b]] = p[touched[b]]
    dsp = np.where(touched, rng.uniform(0, 1e-3, (3, W, W)), 0.0)
    return level, sigma, origin, touched, press, dsp, W


def _bz(level, sigma, origin, t_core, dsp_sum, W, **kw):
    from cobrax.soil.bulldozing import bulldoze

    a = [jnp.asarray(x) for x in (level, level, sigma, origin, t_core, dsp_sum)]
    new, _ = bulldoze(*a, 25.0, 1.0, nx=48, ny=48, window=W, spacing=0.02, iterations=3,
                      rings=2, **kw)  # fmt: skip
    return np.asarray(new)


def test_touch_ramp_tends_to_exact_bulldozing():
    from cobrax.mathx import smoothstep

    level, sigma, origin, touched, press, dsp, W = _bulldoze_case()
    K = 2.5e6
    exact = _bz(level, sigma, origin, touched, dsp.sum(axis=(1, 2)), W)
    assert np.sum(np.abs(exact - level)) > 1e-3  # material moved
    errs = []
    for w in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7):
        t = np.asarray(smoothstep(jnp.asarray(press) / K, w))
        new = _bz(level, sigma, origin, t, (t * dsp).sum(axis=(1, 2)), W, touch_ramp=w,
                  stiffness=K)  # fmt: skip
        # exactly conservative: the raise adds the weighted displaced volume, erosion moves it
        assert new.sum() - level.sum() == pytest.approx(float((t * dsp).sum()), abs=1e-12)
        errs.append(float(np.max(np.abs(new - exact))))
    assert all(b < a for a, b in zip(errs, errs[1:]))
    assert errs[-1] < 1e-14  # below the smallest sigma / K (4e-7 m) the weights are 0 / 1


def test_touch_ramp_is_continuous_when_a_node_is_first_touched():
    """A boundary node taking a vanishing pressure: the exact bulldozing jumps (the node leaves
    the boundary and the erosion domain), the smooth one does not."""
    level, sigma, origin, touched, press, dsp, W = _bulldoze_case()
    K, w = 2.5e6, 1e-4
    ox, oy = origin[2]
    sig2 = sigma.copy()
    sig2[oy + 5, ox + 1] = 1e-6  # the node left of body 2's block, 4e-13 m of "penetration"
    t2 = touched.copy()
    t2[2, 5, 1] = True
    a = _bz(level, sigma, origin, touched, dsp.sum(axis=(1, 2)), W)
    b = _bz(level, sig2, origin, t2, dsp.sum(axis=(1, 2)), W)
    assert np.max(np.abs(a - b)) > 1e-5
    from cobrax.mathx import smoothstep

    tw = lambda s: np.asarray(smoothstep(jnp.asarray(s) / K, w))
    p2 = press.copy()
    p2[2, 5, 1] = 1e-6
    a = _bz(level, sigma, origin, tw(press), (tw(press) * dsp).sum((1, 2)), W, touch_ramp=w,
            stiffness=K)  # fmt: skip
    b = _bz(level, sig2, origin, tw(p2), (tw(p2) * dsp).sum((1, 2)), W, touch_ramp=w,
            stiffness=K)  # fmt: skip
    assert np.max(np.abs(a - b)) < 1e-12


def test_touch_ramp_validated():
    assert SCMConfig.from_dict({}).bulldozing.touch_ramp == 0.0
    assert SCMConfig.from_dict({"bulldozing": {"touch_ramp": 1e-4}}).bulldozing.touch_ramp == 1e-4
    with pytest.raises(ValueError, match=r"terrain\.scm\.bulldozing\.touch_ramp: must be >= 0"):
        SCMConfig.from_dict({"bulldozing": {"touch_ramp": -1.0}})


def _two_capsules(owner_ramp, dz2=0.0):
    """One step of two horizontal capsules (axis x) whose footprints overlap around x = 0; the
    second is tilted about y, and placed so that both bottoms are at the same height on the node
    column x = 0 (there the lowest body changes). dz2 moves the second one up. Returns (nbody, 6)
    wrenches and the new level."""
    from cobrax.contact.base import Kinematics, LinkShape
    from cobrax.soil.raycast import ray_capsule

    model, params = make_scm({"size": [0.5, 0.3], "spacing": 0.02, "window": 14,
                              "owner_ramp": owner_ramp}, 2, dtype=jnp.float64)  # fmt: skip
    rot = jnp.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # axis rot[:, 2] = +x
    t = 0.05
    c, s_ = np.cos(t), np.sin(t)
    tilt = jnp.array([[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]]) @ rot
    r, hl = 0.03, 0.06
    c1 = jnp.array([-0.05, 0.0, r - 0.004])
    c2 = jnp.array([0.05, 0.0, r - 0.004])
    xy0 = jnp.array([0.0, 0.0])
    gap = ray_capsule(xy0, c1, rot[:, 2], r, hl) - ray_capsule(xy0, c2, tilt[:, 2], r, hl)
    c2 = c2.at[2].add(gap + dz2)
    center = jnp.stack([c1, c2])
    kin = Kinematics(center=center, rot=jnp.stack([rot, tilt]), com=center,
                     vel=jnp.array([[0.02, 0.0, -0.01], [0.0, 0.01, -0.02]]),
                     omega=jnp.zeros((2, 3)))  # fmt: skip
    shape = LinkShape(radius=jnp.full(2, r), half_length=jnp.full(2, hl), mass=jnp.ones(2))
    out, st = model.step(params, model.init(params), kin, shape, 1e-3)
    return np.asarray(out.wrench), np.asarray(st.level)


def test_owner_ramp_tends_to_exact_owner_and_is_continuous():
    # body 2 0.1 mm higher on the column x = 0: no shared node is a tie
    exact, lev = _two_capsules(0.0, 1e-4)
    assert np.all(np.abs(exact[:, 2]) > 1.0)  # both bodies loaded
    errs = []
    for w in (1e-2, 1e-3, 1e-4, 1e-5, 1e-6):
        wr, lv = _two_capsules(w, 1e-4)
        np.testing.assert_array_equal(lv, lev)  # the state update is the exact one
        # the node forces are split, not created: the total vertical force stays within 0.5 %
        # (a shared node's force is evaluated with each body's velocity and patch)
        assert wr[:, 2].sum() == pytest.approx(exact[:, 2].sum(), rel=5e-3)
        errs.append(float(np.max(np.abs(wr - exact))))
    # measured: 0.35, 0.38, 0.21, 3.5e-5, 0 N (the closest shared node is 0.1 mm from a tie)
    assert errs[0] > 1e-2 and errs[2] > errs[3] > errs[4] and errs[4] < 1e-9
    # moving the second body by 0.2 um moves the owner of the column x = 0: the exact wrench
    # of each body jumps by whole node forces, the shared one changes by o(1)
    jump = lambda w: np.max(np.abs(_two_capsules(w, -1e-7)[0] - _two_capsules(w, 1e-7)[0]))
    assert jump(0.0) > 100 * jump(2e-3)

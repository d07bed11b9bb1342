"""The DEM bed as a ground model (cobrax/dem/ground.py), float64, on a tiny bed of 64 spheres:
the sphere–capsule contact against a NumPy transcription of the law, momentum of a capsule and
grains in free fall, a capsule resting on the bed carrying its weight, jit against no-jit,
slotted contacts against every pair, and config errors naming their field. One compiled step
serves the dynamic tests."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cobrax.config import ConfigError, load_config
from cobrax.contact.base import Kinematics, LinkShape
from cobrax.dem import simulate as sim
from cobrax.dem.bed import Bed
from cobrax.dem.contact import collision_time
from cobrax.dem.ground import Capsules, capsule_contacts, link_sums, make_dem_ground
from cobrax.dem.materials import TERRAIN, WHEEL, make_materials, pair_coeffs

F64 = jnp.float64
R = 0.02  # grain radius (single spheres)
N = 8  # grains per side of the square lattice
M = 0.5  # capsule mass (kg)
RC, HALF = 0.04, 0.08  # capsule radius and half segment (a COBRA-sized link)
DT = 1e-3  # robot step; 10 DEM sub-steps of 1e-4 s
G = 9.81
MATS = {k: {"E": 1e7, "nu": 0.3, "cor": 0.3, "mu": 0.5, "crr": 0.0} for k in
        ("terrain", "wheel", "boundary")}  # fmt: skip
# A capsule along x: geom frame columns (local axes in world), the capsule axis is column 2.
ROT_X = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


@pytest.fixture(scope="module", autouse=True)
def _f64(x64):
    yield


def _lattice():
    i, j = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    pos = np.stack([i.ravel() * 2 * R + R, j.ravel() * 2 * R + R, np.full(N * N, R)], -1)
    return pos, np.tile([1.0, 0.0, 0.0, 0.0], (N * N, 1))


@pytest.fixture(scope="module")
def world():
    """(ground, params, jitted step): a single layer of touching spheres on the floor, no walls."""
    cfg = {
        "size": [2 * R * N] * 2,
        "center": [R * N] * 2,
        "depth": 0.1,
        "grains": {"template": "sphere", "scale": R, "density": 2600.0},
        "materials": MATS,
        "pairs": {},
        "dt": 1e-4,
        "walls": False,
        "K": 8,
        "bed": {"cache": None},
    }
    ground, params = make_dem_ground(cfg, 1, DT, G, F64, bed=Bed(*_lattice(), {}))
    assert (ground.n_sub, ground.n_chunks) == (10, 1)
    return ground, params, jax.jit(ground.step)


SHAPE = LinkShape(jnp.array([RC]), jnp.array([HALF]), jnp.array([M]))


def _kin(x, v, omega=(0.0, 0.0, 0.0)):
    x = jnp.asarray(x, F64)[None]
    v, w = jnp.asarray(v, F64)[None], jnp.asarray(omega, F64)[None]
    return Kinematics(center=x, rot=jnp.asarray(ROT_X)[None], com=x, vel=v, omega=w)


def _drop(step, params, state, x, v, n):
    """The test's robot: a capsule of mass M, translation only (ω = 0), semi-implicit Euler with
    the ground's wrench held over each step. Returns per-step (outputs, x, v) and the state."""
    g = np.array([0.0, 0.0, -G])
    outs, xs, vs = [], [], []
    for _ in range(n):
        out, state = step(params, state, _kin(x, v), SHAPE, DT)
        out = jax.device_get(out)
        v = v + DT * (np.asarray(out.wrench[0, :3]) / M + g)
        x = x + DT * v
        outs.append(out), xs.append(x), vs.append(v)
    return outs, np.array(xs), np.array(vs), state


# ----------------------------------------------------------------------------- (a) the kernel


def _ref_contact(x, arm, v, w, r, mc, cap, xi, age, c, h):
    """NumPy transcription of capsule_contacts + link_sums for one sphere and one capsule
    (docs/dem.md §1.1; closest point on the capsule's segment)."""
    cen, ax, com, vel, om, Rc, half, ml = cap
    rel = x - cen
    t = np.clip(rel @ ax, -half, half)
    d = rel - t * ax
    dist = np.linalg.norm(d)
    n = d / dist
    delta = r + Rc - dist
    if delta <= 0:
        z = np.zeros(3)
        return z, z, z, 0.0, z, z
    lever = (r - 0.5 * delta) * n
    ra, rb = arm - lever, x - lever - com
    rot_a, rot_b = np.cross(w, ra), np.cross(om, rb)
    vrel = v + rot_a - vel - rot_b
    m = mc * ml / (mc + ml)
    vn = vrel @ n
    vt = vrel - vn * n
    xi = xi + h * vt
    xi = xi - (xi @ n) * n
    age = age + h
    E, Gs, beta, mu, crr = (float(q) for q in c)
    a = np.sqrt(r * delta)
    sn = 2 * E * a
    fn = (2 / 3) * sn * delta + 2 * np.sqrt(5 / 6) * beta * np.sqrt(sn * m) * vn
    kt = 8 * Gs * a
    gt = -2 * np.sqrt(5 / 6) * beta * np.sqrt(m * kt)
    ft = -kt * xi - gt * vt
    if np.linalg.norm(ft) > mu * abs(fn):
        ft = ft * mu * abs(fn) / np.linalg.norm(ft)
        xi = -(ft + gt * vt) / kt
    roll = np.zeros(3)
    vr = rot_b - rot_a
    if crr > 0 and age > float(collision_time(E, beta, r, m)) and np.linalg.norm(vr) > 1e-20:
        roll = vr / np.linalg.norm(vr) * crr * abs(fn)
    f = fn * n + ft
    return f, roll, xi, age, -f, -np.cross(rb, f + roll)


def test_capsule_contact_matches_numpy_reference():
    rng = np.random.default_rng(3)
    mats = {k: dict(MATS[k], crr=0.1, mu=0.4) for k in MATS}
    mats["wheel"]["E"] = 1e8
    c = pair_coeffs(make_materials(mats, dtype=F64), TERRAIN, WHEEL)
    L, ns = 2, 12
    ax = rng.normal(size=(L, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    cen = np.array([[0.0, 0.0, 0.0], [0.3, 0.1, 0.05]])
    com = cen + rng.normal(scale=0.01, size=(L, 3))
    vel, om = rng.normal(size=(L, 3)), 3 * rng.normal(size=(L, 3))
    cap = (
        cen,
        ax,
        com,
        vel,
        om,
        np.array([0.04, 0.03]),
        np.array([0.08, 0.05]),
        np.array([0.5, 0.7]),
    )
    # spheres near a random capsule's surface: overlaps from -0.3 r to +0.3 r, some at the caps
    r = rng.uniform(0.01, 0.02, ns)
    own = rng.integers(0, L, ns)
    t = rng.uniform(-1.3, 1.3, ns) * cap[6][own]
    dirs = rng.normal(size=(ns, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    base = cen[own] + np.clip(t, -cap[6][own], cap[6][own])[:, None] * ax[own]
    x = base + dirs * (r + cap[5][own] - rng.uniform(-0.3, 0.3, ns) * r)[:, None]
    arm, v, w = (rng.normal(scale=s, size=(ns, 3)) for s in (0.01, 0.5, 5.0))
    xi = rng.normal(scale=1e-4, size=(ns, L, 3))
    age = rng.uniform(0.0, 2e-3, (ns, L))
    h, mc = 1e-5, 0.05
    sk = sim.SphereKin(*(jnp.asarray(a.T) for a in (x, arm, v, w)), jnp.asarray(r), jnp.asarray(mc))
    caps = Capsules(*(jnp.asarray(a.T) for a in cap[:5]), *(jnp.asarray(a) for a in cap[5:]))
    cc = jax.jit(capsule_contacts)(sk, caps, jnp.asarray(np.moveaxis(xi, -1, 0)),
                                   jnp.asarray(age), c, h)  # fmt: skip
    fl, tl = link_sums(cc)
    f_ref, t_ref = np.zeros((L, 3)), np.zeros((L, 3))
    n_contact = 0
    for i in range(ns):
        for j in range(L):
            capj = tuple(a[j] for a in cap)
            f, roll, xi_n, age_n, flink, tlink = _ref_contact(
                x[i], arm[i], v[i], w[i], r[i], mc, capj, xi[i, j], age[i, j], c, h
            )
            n_contact += np.any(f != 0)
            np.testing.assert_allclose(cc.law.force[:, i, j], f, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(cc.law.roll[:, i, j], roll, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(cc.law.xi[:, i, j], xi_n, rtol=1e-10, atol=1e-16)
            assert float(cc.law.age[i, j]) == pytest.approx(age_n, rel=1e-12, abs=1e-18)
            f_ref[j] += flink
            t_ref[j] += tlink
    assert n_contact >= 5  # the configurations exercise the law (stick, slip, rolling)
    np.testing.assert_allclose(fl, f_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(tl, t_ref, rtol=1e-10, atol=1e-12)


# ----------------------------------------------------------------------------- (b) dynamics


def test_free_fall_conserves_momentum(world):
    """Grains and a capsule in free fall (the lattice lifted 0.3 m: no floor contact in the
    0.1 s) collide; the total momentum changes by the weight only, P(t) = P(0) + (M + m_g) g t,
    because the capsule's impulse over a robot step is minus the sum of the sub-step impulses it
    gave the grains. float64: rounding only (rtol 1e-9 of the capsule's initial momentum)."""
    ground, params, step = world
    params = params._replace(pos0=params.pos0 + jnp.asarray([0.0, 0.0, 0.3]))
    state = ground.init(params)
    mg = float(params.dem.clump_mass) * N * N
    x0 = np.array([-RC - HALF - 0.002, N * R + 0.5 * R, 0.3 + R])  # beside the lattice, moving +x
    v0 = np.array([1.0, 0.0, 0.0])
    outs, _, vs, state = _drop(step, params, state, x0, v0, 100)
    gvel = np.asarray(state.dem.vel)
    assert float(jnp.min(state.dem.pos[:, 2])) > 0.2  # no grain reached the floor
    p = M * vs[-1] + float(params.dem.clump_mass) * gvel.sum(0)
    p_expect = M * v0 + (M + mg) * np.array([0.0, 0.0, -G]) * DT * len(outs)
    assert sum(o.in_contact[0] for o in outs) > 20  # it hit the grains...
    assert M * (v0[0] - vs[-1][0]) > 0.2 * M * v0[0]  # ...and gave them momentum
    np.testing.assert_allclose(p, p_expect, rtol=0, atol=1e-9 * M * v0[0])
    assert not any(ground.diagnostics(state).values())


def test_resting_capsule_carries_its_weight(world):
    """A capsule dropped 1 mm onto the bed comes to rest; the bed's mean vertical force over the
    last 50 steps is its weight m g. Tolerance: over a window T the mean force is exactly
    m g + m Δv_z / T; with the capsule at rest (|v_z| < 1e-4 m/s at both ends of the window)
    that is within 2e-4 m/s · m / 0.05 s = 0.04 % of m g; 0.1 % is asserted."""
    ground, params, step = world
    state = ground.init(params)
    x0 = np.array([N * R, N * R + R, 2 * R + RC + 1e-3])  # between two rows of grains
    outs, xs, vs, state = _drop(step, params, state, x0, np.zeros(3), 250)
    last = outs[-50:]
    fz = np.mean([o.wrench[0, 2] for o in last])
    assert abs(vs[-51][2]) < 1e-4 and abs(vs[-1][2]) < 1e-4
    assert fz == pytest.approx(M * G, rel=1e-3)
    # normal_force is the upward component of the same force; the capsule presses into the bed
    np.testing.assert_allclose([o.normal_force[0] for o in last], [o.wrench[0, 2] for o in last])
    assert all(o.in_contact[0] == 1.0 and 0 < o.penetration[0] < 1e-3 for o in last)
    assert xs[-1][2] < x0[2] - 1e-3
    assert not any(ground.diagnostics(state).values())


# ----------------------------------------------------------------------------- (c) jit


def test_step_jit_equals_no_jit(world):
    """One step of a moving, turning capsule pressed into the grains: the jitted step and the
    step called directly (its loops compiled on their own, the rest op by op) agree."""
    ground, params, step = world
    state = ground.init(params)
    kin = _kin([N * R, N * R + R, 2 * R + RC - 2e-3], [0.2, -0.1, -0.05], [0.5, 1.0, -2.0])
    out_j, st_j = step(params, state, kin, SHAPE, DT)
    out_n, st_n = ground.step(params, state, kin, SHAPE, DT)
    assert float(out_j.normal_force[0]) > 1.0
    for a, b in zip(jax.tree.leaves((out_j, st_j)), jax.tree.leaves((out_n, st_n)), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-14)


# ----------------------------------------------------------------------------- slotted contacts


def _three_links():
    """Three parallel capsules along x, 8 cm apart in y over rows of spheres, 1 mm into the
    sphere tops, sliding +x at 5 cm/s and turning about z: (kinematics, shape)."""
    y = N * R + R + np.array([-4 * R, 0.0, 4 * R])
    x = np.stack([np.full(3, N * R), y, np.full(3, 2 * R + RC - 1e-3)], -1)
    v = jnp.tile(jnp.asarray([0.05, 0.0, 0.0], F64), (3, 1))
    w = jnp.tile(jnp.asarray([0.0, 0.0, 0.3], F64), (3, 1))
    rot = jnp.tile(jnp.asarray(ROT_X)[None], (3, 1, 1))
    kin = Kinematics(center=jnp.asarray(x), rot=rot, com=jnp.asarray(x), vel=v, omega=w)
    return kin, LinkShape(jnp.full(3, RC), jnp.full(3, HALF), jnp.full(3, M))


def test_slotted_contacts_equal_every_pair():
    """Each sphere's 2 nearest links (``body_slots: 2``, reach 2 cm: the spheres midway between
    two links hold both) give the same 20 robot steps of three links pressed into the bed as
    every (sphere, link) pair (``body_slots: 0``): wrenches, grain states and pair histories to
    rounding (float64), with no flag set. With 1 slot and a reach of
    5 cm some sphere has two links within reach (body_overflow). The violation flag marks only a
    step that could have closed a sphere's gap to a link outside its slots: not with a reach of
    1 µm at 5 cm/s (nor with one slot over the 20 steps), but with one slot when the links
    sweep 3 cm in one step."""
    cfg = {"size": [2 * R * N] * 2, "center": [R * N] * 2, "depth": 0.1, "walls": False,
           "grains": {"template": "sphere", "scale": R, "density": 2600.0}, "materials": MATS,
           "pairs": {}, "dt": 1e-4, "K": 8, "bed": {"cache": None}}  # fmt: skip
    kin, shape = _three_links()
    runs = {}
    for name, over in (("all", {"body_slots": 0}), ("slots", {"body_slots": 2, "body_skin": 0.02}),
                       ("overflow", {"body_slots": 1, "body_skin": 0.05}),
                       ("skin", {"body_slots": 2, "body_skin": 1e-6})):  # fmt: skip
        ground, params = make_dem_ground({**cfg, **over}, 3, DT, G, F64, bed=Bed(*_lattice(), {}))
        assert ground.slotted == (name != "all")
        step = jax.jit(ground.step)
        state, outs = ground.init(params), []
        for k in range(20):
            moved = kin._replace(
                center=kin.center + k * DT * kin.vel, com=kin.com + k * DT * kin.vel
            )
            out, state = step(params, state, moved, shape, DT)
            outs.append(out)
        runs[name] = (jax.device_get(outs), jax.device_get(state), ground.diagnostics(state))
        if name == "overflow":  # the same compiled step, links sweeping 3 cm (30 m/s) in one
            fast = kin._replace(vel=kin.vel * 600.0)
            _, s1 = step(params, ground.init(params), fast, shape, DT)
            fast_flags = ground.diagnostics(s1)
    (oa, sa, da), (os_, ss, ds) = runs["all"], runs["slots"]
    assert float(oa[-1].normal_force.min()) > 0.5  # every link is loaded
    assert not any(da.values()) and not any(ds.values())
    for a, b in zip(jax.tree.leaves(oa), jax.tree.leaves(os_), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    for a, b in zip(jax.tree.leaves(sa), jax.tree.leaves(ss), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    assert np.count_nonzero(np.asarray(sa.age)) > 10  # histories were kept and compared
    assert runs["overflow"][2]["body_overflow"] and not runs["overflow"][2]["body_skin_violation"]
    assert not any(runs["skin"][2].values())  # a tiny margin alone is no missed contact
    assert fast_flags["body_skin_violation"], fast_flags  # a sphere's 2nd link within reach


# ----------------------------------------------------------------------------- (d) config


@pytest.mark.parametrize(
    "override, field",
    [
        ({"grains": {"scale": -1.0}}, "terrain.dem.grains.scale"),
        ({"grains": {"template": "cube"}}, "terrain.dem.grains.template"),
        ({"materials": {"terrain": {"E": -1.0}}}, "terrain.dem.materials.terrain.E"),
        ({"materials": {"robot": {"E": 1.0}}}, "terrain.dem.materials.robot"),
        ({"dt": 3e-6}, "terrain.dem.dt"),
        ({"rebuild_every": 30}, "terrain.dem.rebuild_every"),
        ({"bed": {"settle_dt": 0.0}}, "terrain.dem.bed.settle_dt"),
        ({"size": [1.0]}, "terrain.dem.size"),
        ({"K": "many"}, "terrain.dem.K"),
        ({"depth": 0.01}, "terrain.dem.depth"),
        ({"grain": {}}, "terrain.dem.grain"),
        ({"body_slots": -1}, "terrain.dem.body_slots"),
        ({"body_skin": 0.0}, "terrain.dem.body_skin"),
    ],
)
def test_config_error_names_the_field(override, field):
    raw = {"terrain": {"model": "dem", "dem": override}, "sim": {"dt": 1e-3}}
    with pytest.raises(ConfigError, match=f"^{field.replace('.', '[.]')}"):
        load_config(None, raw=raw)
    # the shipped config is valid
    load_config("configs/sidewinding_dem.yaml")

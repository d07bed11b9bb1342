"""Whole-model SCM checks on small grids: quasi-static plate vs Bekker-Wong, drop, jit/no-jit,
vmap over presets, overflow reporting, gradients vs central finite differences (float64).

The plate runs go through one jitted function (:func:`plate_run`: the model and the step count
static, mass, damping and position traced), so runs of one length share a compiled program: the
two quasi-static loads and the drop run 2.5 s on one."""

import functools

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np
import pytest

import cobrax  # noqa: F401
from cobrax.contact.base import Kinematics, LinkShape  # noqa: E402
from cobrax.soil import make_scm, soil_params, stack_soil  # noqa: E402
from cobrax.soil.driver import horizontal_capsule_rot, run_single_body  # noqa: E402
from cobrax.soil.params import bekker_wong_sinkage  # noqa: E402
from cobrax.soil.raycast import in_window, ray_box  # noqa: E402
from cobrax.soil.scm import node_law, row_span_patch  # noqa: E402

F64 = jnp.float64
D = 0.02
HALF = (0.1, 0.1, 0.025)


pytestmark = pytest.mark.usefixtures("x64")  # conftest: float64, restored after


@pytest.fixture(scope="module")
def plate():
    model, params = make_scm({"size": [0.4, 0.4], "spacing": D, "window": 16}, 1, dtype=F64,
                             kinds=("box",))  # fmt: skip
    return model, params


@functools.partial(jax.jit, static_argnums=(0, 2))
def _plate_run(model, params, n_steps, mass, damping, x0, y0):
    return run_single_body(model, params, half_extents=HALF, x0=x0, y0=y0, z0=HALF[2],
                           mass=mass, dt=1e-3, n_steps=n_steps, damping=damping)  # fmt: skip


def plate_run(model, params, n_steps, mass=10.0, damping=0.0, x0=D / 2, y0=D / 2):
    """The 0.2 x 0.2 m plate (HALF) released at rest touching the surface at (x0, y0), dt 1 ms;
    every float passed to the jit (traced), so only the model and n_steps select the program."""
    return _plate_run(
        model, params, n_steps, *(jnp.asarray(v, F64) for v in (mass, damping, x0, y0))
    )


@pytest.mark.parametrize(
    "preset,mass,damping", [("seed_sand", 10.0, 3000.0), ("chrono_soft", 10.0, 500.0)]
)
def test_quasi_static_plate_matches_bekker_wong(plate, preset, mass, damping):
    model, params = plate
    params = params._replace(soil=soil_params(preset, dtype=F64))
    # Heavy body damping -> monotonic (quasi-static) loading, always on the Bekker branch.
    traj, st = plate_run(model, params, 2500, mass, damping)
    sink = HALF[2] - float(traj["z"][-1])
    # Half-cell offset plate: exactly 10 x 10 nodes, hull 0.18 x 0.18 -> b = 0.09 m.
    assert int(jnp.sum(st.sigma > 0)) == 100
    s = params.soil
    ref = bekker_wong_sinkage(mass * 9.81, 100 * D * D, 0.09, float(s.K_c), float(s.K_phi),
                              float(s.n))  # fmt: skip
    assert abs(float(traj["vz"][-1])) < 1e-4
    assert sink == pytest.approx(ref, rel=0.01)
    assert int(st.overflow) == 0 and int(st.off_grid) == 0


def test_drop_overshoots_and_settles_deeper(plate):
    model, params = plate
    traj, st = plate_run(model, params, 2500)  # the quasi-static loads' program
    s = params.soil
    ref = bekker_wong_sinkage(98.1, 0.04, 0.09, float(s.K_c), float(s.K_phi), float(s.n))
    sink = HALF[2] - np.asarray(traj["z"])
    assert sink.max() > sink[-1] > ref  # plastic memory of the first compression
    assert float(traj["fz"][-1]) == pytest.approx(98.1, rel=0.02)


def test_jit_equals_no_jit_and_vmap_equals_loop(plate):
    model, params = plate
    presets = ["seed_sand", "seed_sand_c100", "chrono_soft"]
    soils = [soil_params(p, dtype=F64) for p in presets]
    run = lambda soil: plate_run(model, params._replace(soil=soil), 60)[0]["z"]
    batched = jax.jit(jax.vmap(run))(stack_soil(soils))
    run_one = jax.jit(run)
    for i, s in enumerate(soils):
        np.testing.assert_allclose(batched[i], run_one(s), rtol=1e-13, atol=1e-15)
    # jit vs no-jit of one full step: compare with the step's kernels run eagerly (an eager run
    # of the whole step compiles ~300 ops one by one, ~10 s on CPU).
    st0 = model.init(params)
    c = jnp.asarray([[D / 2, D / 2, 0.02]], F64)
    kin = Kinematics(
        center=c,
        rot=jnp.eye(3, dtype=F64)[None],
        com=c,
        vel=jnp.asarray([[0.01, 0.0, -0.1]], F64),
        omega=jnp.zeros((1, 3), F64),
    )
    shape = LinkShape(*(jnp.zeros(1, F64),) * 3)
    ext = jnp.asarray([HALF], F64)
    out, st1 = jax.jit(lambda st: model.step(params, st, kin, shape, 1e-3, ext))(st0)
    with jax.disable_jit():
        xy = model.node_xy(F64)
        z = ray_box(xy, c[0], kin.rot[0], ext[0])
        hit = in_window(z, st0.level, 0.4, 0.1)
        oob = row_span_patch(hit, D).oob
        soil = params.soil
        res = node_law(soil, hit, jnp.where(hit, z, 0.0), st0.level, st0.level0, st0.sp, st0.sy,
                       st0.j, 1.0, -0.1, 0.01, oob, 1e-3)  # fmt: skip
        fz = float(jnp.sum(res.sigma) * D * D)
        fx = -float(jnp.sum(res.tau) * D * D)
    np.testing.assert_allclose(np.asarray(st1.level), np.asarray(res.level), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(st1.sigma), np.asarray(res.sigma), rtol=1e-12)
    assert float(out.wrench[0, 2]) == pytest.approx(fz, rel=1e-12)
    assert float(out.wrench[0, 0]) == pytest.approx(fx, rel=1e-12)
    assert fz > 0 and fx < 0


def test_overflow_is_reported(plate):
    model, params = plate
    small, p = make_scm({"size": [0.4, 0.4], "spacing": D, "window": 8}, 1, dtype=F64,
                        kinds=("box",))  # fmt: skip
    _, st = plate_run(small, p, 5)
    assert int(st.overflow) == 5  # 0.2 m plate does not fit an 8-node window
    _, st = plate_run(model, params, 3, mass=1.0, x0=0.15, y0=0.0)
    assert int(st.off_grid) == 3


SOIL_NAMES = ("K_phi", "K_c", "n", "c", "phi_deg", "k", "K", "R")


def _fd_check(loss, soil, names, rel_step=1e-6, rtol=2e-3):
    value, g = jax.jit(jax.value_and_grad(loss))(soil)
    f = jax.jit(loss)
    floor = 1e-9 * abs(float(value))  # of the derivative times the parameter
    for name in names:
        x = getattr(soil, name)
        h = rel_step * float(x)
        fp = f(soil._replace(**{name: x + h}))
        fm = f(soil._replace(**{name: x - h}))
        fd = (float(fp) - float(fm)) / (2 * h)
        ga = float(getattr(g, name))
        assert np.isfinite(ga), name
        assert ga == pytest.approx(fd, rel=rtol, abs=floor / float(x)), name


def test_gradient_plate_final_z_vs_finite_differences(plate):
    model, params = plate
    soil = params.soil

    def loss(soil):
        traj, _ = plate_run(model, params._replace(soil=soil), 1000)
        return traj["z"][-1]

    _fd_check(loss, soil, ("K_phi", "K_c", "n", "K", "R"))


def test_gradient_drag_force_vs_finite_differences():
    model, params = make_scm({"size": [0.5, 0.4], "spacing": D, "window": 14}, 1, dtype=F64)

    def loss(soil):
        traj, _ = run_single_body(model, params._replace(soil=soil), radius=0.03,
                                  half_length=0.07, rot=horizontal_capsule_rot(F64), x0=-0.02,
                                  y0=D / 2, z0=0.03, mass=0.5, dt=1e-3, n_steps=1000,
                                  speed=0.05, settle_time=0.3)  # fmt: skip
        return jnp.mean(traj["fx"][400:])

    _fd_check(loss, params.soil, SOIL_NAMES)

"""Forward-mode derivative of the wheel's descent (cobrax.dem.sensitivity.descent_jvp) against a
central finite difference, on a tiny system: the spinning wheel set down on a single layer of
flat clumps on the tilted floor (docs/dem.md §3.6)."""

import math

import numpy as np
import pytest

import cobrax  # noqa: F401
from cobrax.dem import clumps, materials, sensitivity
from cobrax.dem import simulate as sim
from cobrax.dem.wheel import wheel_params, wheel_state

DT = 2e-4


def _case():
    tmpl = clumps.get_template("triangular_flat", 0.02)
    r = float(tmpl.radius[0])
    xs, ys = np.meshgrid(np.arange(-0.12, 0.121, 0.048), np.arange(0.45, 0.551, 0.05))
    pos = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, r)], axis=1)
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (len(pos), 1))
    grid = sim.Grid.covering([-0.3, 0.3, 0.0], [0.3, 0.7, 0.3], 2 * r + 0.004)
    model = sim.DEMModel(
        len(pos), tmpl, grid, K=8, W=6, skin=0.004, rebuild_every=20, n_planes=1, wheel=True
    )
    mats = {k: dict(E=1e7, nu=0.3, cor=0.1, mu=0.67, crr=0.05) for k in materials.MATERIAL_NAMES}
    mats["wheel"] = dict(E=1e9, nu=0.3, cor=0.4, mu=0.6, crr=0.02)
    p = sim.make_params(
        tmpl,
        materials.make_materials(mats, {"wheel-terrain": {"cor": 0.2, "mu": 0.4}}),
        2600.0,
        DT,
        sim.tilted_gravity(9.8, 24.0),
        sim.box_planes(1, 1, walls=False),
        wheel_params(),
    )
    # rim 0.3 mm into the top of the clump layer (2r): in contact from the first step
    s = sim.init_state(model, pos, quat, wheel=wheel_state([0.0, 0.5, 2 * r + 0.2 - 3e-4]))
    return model, p, s


def test_descent_jvp_matches_central_difference():
    """dD/dμ_wheel–terrain over 0.02 s (100 steps, the contacts slip while the wheel spins up, so
    D(μ) is smooth there): finite, positive (more friction, faster spin-up), and within 10 % of the
    central difference [D(μ+0.02) − D(μ−0.02)]/0.04 (measured 4.56e-5 vs 4.57e-5 m; float32;
    the loose tolerance covers f32 rounding and the O(Δμ²) FD error)."""
    model, p, s = _case()
    n_chunks = 5
    d, dd, flags = sensitivity.descent_jvp(model, p, s, n_chunks, "mu", "wheel", "terrain")
    assert not bool(flags.nbr_overflow | flags.cell_overflow | flags.skin_violation)
    d, dd = float(d), float(dd)
    assert math.isfinite(d) and math.isfinite(dd) and dd > 0
    run = sim.advance_jit(model, n_chunks)
    st, _ = run(p, s)  # the jvp primal is the plain run
    assert float(st.wheel.pos[0] - s.wheel.pos[0]) == pytest.approx(d, abs=1e-7)

    def descent(mu):  # the primal of the (cached, already compiled) jvp program
        pm = sensitivity.with_material(p, "mu", "wheel", "terrain", mu)
        return float(sensitivity.descent_jvp(model, pm, s, n_chunks, "mu", "wheel", "terrain")[0])

    h = 0.02
    fd = (descent(0.4 + h) - descent(0.4 - h)) / (2 * h)
    assert dd == pytest.approx(fd, rel=0.1)

"""Forward-mode derivative of a tumbling body's descent on the DEM bed
(cobrax.dem.sensitivity.descent_jvp) against a central finite difference, on a tiny system: the
wheel of the tumbler (cobrax/tumbling.py), spinning, set down on a single layer of flat clumps
on the floor under gravity tilted by 24° (docs/dem.md §3.6). Float64: the check is tight."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import cobrax  # noqa: F401
from cobrax.config import from_dict
from cobrax.dem import bed as bedmod
from cobrax.dem import clumps, sensitivity
from cobrax.tumbling import TumbleConfig, frame_jit, make_tumbler

N_FRAMES = 5  # 5 frames x 4 wheel steps of 1 ms x 5 DEM sub-steps of 2e-4 s = 0.02 s


def _case():
    tmpl = clumps.get_template("triangular_flat", 0.02)
    r = float(tmpl.radius[0])
    xs, ys = np.meshgrid(np.arange(0.18, 0.421, 0.048), np.arange(0.05, 0.151, 0.05))
    pos = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, r)], axis=1)  # bed coordinates
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (len(pos), 1))
    raw = {
        "slope_deg": 24.0,
        "frame": "tilted_gravity",
        "motion": {"x0": 0.3, "drop_height": 0.0},
        "terrain": {"model": "dem", "dem": {
            "size": [0.6, 0.2], "center": [0.3, 0.0], "depth": 0.1, "walls": False,
            "materials": {"terrain": {"E": 1e7}, "boundary": {"E": 1e7, "cor": 0.1,
                                                              "mu": 0.67, "crr": 0.05}},
            "pairs": {"wheel-terrain": {"cor": 0.2, "mu": 0.4}},
            "dt": 2e-4, "rebuild_every": 20, "K": 8, "W": 6, "skin": 0.004, "bed": {"cache": None},
        }},
        "sim": {"duration": 0.02, "dt": 1e-3, "log_rate": 250, "gravity": 9.8},
    }  # fmt: skip
    cfg = from_dict(TumbleConfig, raw, "")
    tum, params, st, _ = make_tumbler(cfg, jnp.float64, bed=bedmod.Bed(pos, quat))
    # 0.3 mm into the top of the clump layer: in contact from the first step
    return tum, params, st._replace(p=st.p.at[2].add(-3e-4))


def test_descent_jvp_matches_central_difference(x64):
    """dD/dμ_wheel–terrain over 0.02 s (the contacts slip while the wheel spins up, so D(μ) is
    smooth near μ = 0.4): finite, positive (more friction, faster spin-up), the primal equal to
    the plain run of the same frames, and equal to the central difference
    [D(μ+h) − D(μ−h)]/2h at h = 1e-4 to 1e-6 (measured 2.6630414e-4 against 2.6630414e-4 m; at
    h = 0.01 the difference is 2.92e-4: a contact starts or ends within ±0.01 of μ)."""
    tum, params, st = _case()
    d, dd, flags = sensitivity.descent_jvp(tum, params, st, N_FRAMES, "mu", "wheel", "terrain")
    assert not bool(flags.nbr_overflow | flags.cell_overflow | flags.skin_violation)
    d, dd = float(d), float(dd)
    assert math.isfinite(d) and math.isfinite(dd) and dd > 0
    s = st
    for _ in range(N_FRAMES):
        s, _ = frame_jit(tum, params, s)
    assert float(s.p[0] - st.p[0]) == pytest.approx(d, rel=1e-12)

    def descent(mu):  # the primal of the (already compiled) jvp program
        dem = sensitivity.with_material(params.dem, "mu", "wheel", "terrain", jnp.float64(mu))
        pm = params._replace(dem=dem)
        return float(sensitivity.descent_jvp(tum, pm, st, N_FRAMES, "mu", "wheel", "terrain")[0])

    h = 1e-4
    fd = (descent(0.4 + h) - descent(0.4 - h)) / (2 * h)
    assert dd == pytest.approx(fd, rel=1e-6)


def test_unknown_parameter_is_refused():
    with pytest.raises(ValueError, match="parameter must be one of"):
        sensitivity.descent_jvp(None, None, None, 1, "density")

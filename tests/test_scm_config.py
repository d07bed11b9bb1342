"""SCMConfig / preset validation, spatially varying soil, memory report."""

import numpy as np
import pytest

import cobrax  # noqa: F401
from cobrax.contact.ground import make_surface
from cobrax.soil import SCMConfig, get_preset, make_scm, memory_report, preset_names, soil_params


@pytest.mark.parametrize(
    "d,field",
    [
        ({"foo": 1}, "terrain.scm.foo"),
        ({"soil": "mud"}, "terrain.scm.soil"),
        ({"spacing": -0.02}, "terrain.scm.spacing"),
        ({"size": [9.0, 0.0]}, "terrain.scm.size[1]"),
        ({"spacing": "0.02"}, "terrain.scm.spacing"),
        ({"bulldozing": {"enabled": True, "rngs": 3}}, "terrain.scm.bulldozing.rngs"),
        ({"bulldozing": {"iterations": 1.5}}, "terrain.scm.bulldozing.iterations"),
        ({"overrides": {"Kphi": 1.0}}, "terrain.scm.overrides.Kphi"),
        # bulldozing values live in the bulldozing section only (an override would be ignored)
        (
            {"overrides": {"erosion_angle": 30.0}},
            "terrain.scm.overrides.erosion_angle: set it in terrain.scm.bulldozing.erosion_angle",
        ),
        (
            {"regions": [{"box": [0, 1, 0, 1], "overrides": {"flow_factor": 0.5}}]},
            "terrain.scm.regions[0].overrides.flow_factor",
        ),
        # the surface is terrain.surface, shared by every ground model
        ({"surface": {"kind": "heightmap"}}, "terrain.scm.surface: moved to terrain.surface"),
        ({"regions": [{"box": [1, 0, 0, 1]}]}, "terrain.scm.regions[0].box"),
        ({"fields": {"R2": "x.npy"}}, "terrain.scm.fields.R2"),
        ({"node_law": "bekker"}, "terrain.scm.node_law"),
    ],
)
def test_config_errors_name_the_field(d, field):
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        SCMConfig.from_dict(d)


def test_non_positive_modulus_and_unknown_override():
    with pytest.raises(ValueError, match=r"terrain\.scm\.overrides\.K_phi"):
        make_scm({"size": [0.4, 0.4], "overrides": {"K_phi": -1.0}}, 1)
    with pytest.raises(ValueError, match="soil.kphi"):
        soil_params("seed_sand", kphi=1.0)
    with pytest.raises(ValueError, match="valid names: .*seed_sand"):
        get_preset("nope")


def test_defaults_and_presets():
    cfg = SCMConfig.from_dict({})
    assert cfg.grid_shape == (400, 450) and cfg.spacing == 0.02
    assert cfg.bulldozing.erosion_angle == 25.0 and cfg.bulldozing.iterations == 2
    s = get_preset("seed_sand")
    assert (s["K_phi"], s["K_c"], s["n"], s["c"], s["phi_deg"], s["k"], s["K"], s["R"]) == (
        0.05e6, 25.0, 0.6, 25.0, 28.0, 0.04, 2.5e6, 5e3)  # fmt: skip
    assert get_preset("seed_sand_c100")["c"] == 100.0
    assert {"chrono_lete", "wong_lete_sand", "wong_lunar_nominal"} <= set(preset_names())
    for name in preset_names():  # every preset builds (K clamped where K < K_phi)
        p = soil_params(name)
        assert float(p.K) >= float(p.K_phi)


def test_spatial_soil_incline_and_memory(tmp_path):
    f = tmp_path / "kphi.npy"
    np.save(f, np.full((20, 30), 7e4))
    model, params = make_scm({"size": [0.6, 0.4], "fields": {"K_phi": str(f)},
                              "regions": [{"box": [0.0, 0.3, -0.2, 0.2], "overrides": {"c": 60}}]},
                             2, surface=make_surface("incline", incline_deg=10.0))  # fmt: skip
    assert set(model.spatial_fields) >= {"K_phi", "c"}
    assert params.soil.K_phi.shape == (20, 30) and np.ndim(params.soil.n) == 0
    c = np.asarray(params.soil.c)
    assert c[:, -1].max() == 60 and c[:, 0].max() == 25
    lvl = np.asarray(model.init(params).level)
    assert lvl[0, 0] > lvl[0, -1]  # descends along +x
    rep = memory_report(make_scm({}, 12)[0], batch=4096)
    assert rep["grid"] == (400, 450) and rep["bytes_per_world"] == 7 * 400 * 450 * 4 + 12 * 8 + 20
    with pytest.raises(ValueError, match=r"fields\.K_phi"):
        np.save(f, np.ones((3, 3)))
        make_scm({"size": [0.6, 0.4], "fields": {"K_phi": str(f)}}, 1)


def test_nonpassive_soil_warns_at_build_and_in_sweeps():
    """Chrono's node law with K_phi s^n > K s over more than 1 mm of sinkage (docs/scm.md §8:
    the K_phi = 2e6 chatter) warns when the terrain is built, naming the fix; the passive law and
    seed sand (57 um) do not; a sweep counts and flags such variants."""
    import warnings

    from cobrax.config import load_config
    from cobrax.simulate import make_simulation
    from cobrax.soil.params import nonpassive_sinkage
    from cobrax.sweep import _nonpassive

    assert float(nonpassive_sinkage(2e6, 2.5e6, 0.6)) == pytest.approx(0.8**2.5, rel=1e-12)
    assert float(nonpassive_sinkage(2e6, 2.5e6, 1.1)) == 0.0
    base = {"size": [0.4, 0.4], "window": 8}
    with pytest.warns(UserWarning, match=r"terrain\.scm: .*not passive below 0\.572 m.*node_law"):
        make_scm({**base, "overrides": {"K_phi": 2e6}}, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_scm({**base, "overrides": {"K_phi": 2e6}, "node_law": "passive"}, 1)
        make_scm(base, 1)
    cfg = load_config("configs/sidewinding_scm.yaml",
                      overrides=["terrain.scm.size=[1.0,1.0]", "sim.duration=0.1"])  # fmt: skip
    sim = make_simulation(cfg)
    s = _nonpassive(sim, {"ground.soil.K_phi": np.array([5e4, 2e6, 2e6])}, 3)
    np.testing.assert_allclose(s, [0.02**2.5, 0.8**2.5, 0.8**2.5], rtol=1e-6)
    s = _nonpassive(sim, {}, 2)
    np.testing.assert_allclose(s, [0.02**2.5] * 2, rtol=1e-6)
    # The calibration report's soil_check at an estimate (cobrax.calibrate.nonpassive_at).
    from types import SimpleNamespace

    from cobrax.calibrate.report import nonpassive_at
    from cobrax.reparam import resolve

    pset = resolve("kphi,n", sim.params.ground)
    tgt = [SimpleNamespace(simulation=sim)]
    assert nonpassive_at(tgt, pset, np.array([5e4, 0.6])) is None
    assert "0.572 m" in nonpassive_at(tgt, pset, np.array([2e6, 0.6]))
    assert nonpassive_at(tgt, pset, np.array([2e6, 1.1])) is None

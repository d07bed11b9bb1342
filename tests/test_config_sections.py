"""The SCM and DEM sections as typed sections of the one config schema: parsed once by the loader,
errors naming the field, ``--set`` reaching the built model, one surface section
(``terrain.surface``, SCM's undeformed soil too) and dump -> load round trips."""

import glob
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from cobrax import reparam
from cobrax.cli import main
from cobrax.config import ConfigError, from_dict, load_config, safe_load, to_dict
from cobrax.dem.ground import DEMSection, parse_dem_config
from cobrax.simulate import make_ground, make_simulation
from cobrax.soil import SCMConfig
from cobrax.tumbling import TumbleConfig, make_tumbler

SCM_CONFIG = "configs/sidewinding_scm.yaml"
SMALL = ["terrain.scm.size=[2.4, 1.2]", "terrain.scm.center=[0.85, 0.0]",
         "terrain.scm.spacing=0.04"]  # fmt: skip


class _CountParses:
    """Counts the calls of SCMConfig.from_dict while installed (pytest.MonkeyPatch)."""

    def __init__(self, mp):
        self.calls = 0
        orig = SCMConfig.from_dict.__func__

        def counted(cls, d, path="terrain.scm"):
            self.calls += 1
            return orig(cls, d, path)

        mp.setattr(SCMConfig, "from_dict", classmethod(counted))


def _initial_level(ground, params):
    """(ny, nx) SCM initial level, jitted (eager op-by-op dispatch takes seconds)."""
    return jax.jit(lambda p: ground.init(p).level)(params)


@pytest.fixture(scope="module")
def scm_sim():
    """A small SCM simulation with soil and bulldozing values set by --set, built while the SCM
    parses are counted: (simulation, parses during load_config + make_simulation)."""
    sets = SMALL + ["terrain.scm.overrides.K_phi=6.0e4", "terrain.scm.bulldozing.erosion_angle=30"]
    with pytest.MonkeyPatch.context() as mp:
        count = _CountParses(mp)
        sim = make_simulation(load_config(SCM_CONFIG, sets))
        return sim, count.calls


def test_scm_section_is_parsed_once_and_set_values_reach_the_model(scm_sim):
    sim, calls = scm_sim
    assert calls == 1
    scm = sim.cfg.terrain.scm
    assert isinstance(scm, SCMConfig)
    assert dict(scm.overrides) == {"K_phi": 6.0e4} and scm.bulldozing.erosion_angle == 30.0
    soil = sim.params.ground.soil
    assert float(soil.K_phi) == 6.0e4 and float(soil.erosion_angle) == 30.0
    assert (sim.model.ground.ny, sim.model.ground.nx) == scm.grid_shape == (30, 60)
    # the registry addresses the same value in the built parameters (sweeps, calibration)
    pset = reparam.resolve("kphi", sim.params.ground)
    np.testing.assert_array_equal(pset.get(sim.params.ground), [6.0e4])


def test_tumbler_parses_the_scm_section_once_and_inclines_terrain_surface(monkeypatch):
    with open("configs/tumble_rigid.yaml") as f:
        raw = safe_load(f)
    raw["terrain"] = {"model": "scm", "scm": {"size": [1.6, 0.8], "center": [0.6, 0.0],
                                              "spacing": 0.04}}  # fmt: skip
    count = _CountParses(monkeypatch)
    cfg = from_dict(TumbleConfig, raw, "")
    tum, params, _, _ = make_tumbler(cfg)
    assert count.calls == 1
    level = np.asarray(_initial_level(tum.ground, params))
    xy = np.asarray(tum.ground.node_xy())
    a = np.deg2rad(cfg.slope_deg)  # the plane through the origin descending along +x
    np.testing.assert_allclose(level, -np.tan(a) * xy[..., 0], atol=1e-5)


def test_dem_section_is_parsed_by_the_loader_and_passed_on():
    cfg = load_config("configs/sidewinding_dem.yaml")
    assert isinstance(cfg.terrain.dem, DEMSection)
    assert parse_dem_config(cfg.terrain.dem, robot_dt=cfg.sim.dt) is cfg.terrain.dem
    # a selected section left out is its defaults; an unselected one stays None
    assert load_config(None, raw={"terrain": {"model": "dem"}}).terrain.dem == DEMSection()
    assert load_config(None, raw={"terrain": {"model": "scm"}}).terrain.scm == SCMConfig()
    rigid = load_config(None, raw={})
    assert rigid.terrain.scm is None and rigid.terrain.dem is None


@pytest.mark.parametrize(
    "sets, field",
    [
        (["terrain.scm.soil=mud"], "terrain.scm.soil: unknown soil preset"),
        (["terrain.scm.bulldozing.flow_factor=-1"], "terrain.scm.bulldozing.flow_factor: must"),
        (["terrain.scm.overrides.erosion_angle=30"],
         "terrain.scm.overrides.erosion_angle: set it in terrain.scm.bulldozing.erosion_angle"),
        (["terrain.scm.spacing=fine"], "terrain.scm.spacing: expected a number"),
        (["terrain.scm=3"], "terrain.scm: expected a mapping"),
        (["terrain.scm.surface={kind: incline}"], "terrain.scm.surface: moved to terrain.surface"),
        (["terrain.surface.kind=heightmap"], "terrain.surface.heightmap: required"),
        (["terrain.model=dem", "terrain.dem.K=many"], "terrain.dem.K: expected 'auto'"),
        (["terrain.model=dem", "terrain.dem.grains.scale=-1"], "terrain.dem.grains.scale: must"),
        (["terrain.model=dem", "terrain.dem.dt=3e-6"], "terrain.dem.dt: 3e-06 s must divide"),
    ],
)  # fmt: skip
def test_section_errors_name_the_field(sets, field, capsys):
    with pytest.raises(ConfigError, match="^" + field.replace(".", "[.]")):
        load_config(SCM_CONFIG, sets)
    # the CLI prints it as one config-error line before any work
    argv = ["simulate", SCM_CONFIG, "--out", "/nonexistent/never-written"]
    assert main(argv + [a for s in sets for a in ("--set", s)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"cobrax: config error: {err[0].split('config error: ', 1)[1]}"]
    assert err[0].split("config error: ", 1)[1].startswith(field)


def test_scm_soil_starts_on_terrain_surface_heightmap(tmp_path):
    """A height map in terrain.surface is SCM's initial level: h = a x + b y + c is reproduced
    exactly at every node by the bilinear map (NumPy reference: the plane itself)."""
    a, b, c, d, origin = 0.05, -0.03, 0.01, 0.1, (-0.5, -0.6)
    ys, xs = origin[1] + d * np.arange(14), origin[0] + d * np.arange(22)
    X, Y = np.meshgrid(xs, ys)
    np.save(tmp_path / "hm.npy", a * X + b * Y + c)
    surface = {"kind": "heightmap", "heightmap": str(tmp_path / "hm.npy"), "origin": list(origin),
               "spacing": d}  # fmt: skip
    scm = {"size": [1.6, 1.0], "center": [0.4, 0.0], "spacing": 0.05}
    raw = {"terrain": {"model": "scm", "surface": surface, "scm": scm}}
    t = load_config(None, raw=raw).terrain
    ground, params = make_ground(t, 2, 3, jnp.float32, extent=0.1)
    xy = np.asarray(ground.node_xy(), np.float64)
    level = np.asarray(_initial_level(ground, params))
    np.testing.assert_allclose(level, a * xy[..., 0] + b * xy[..., 1] + c, rtol=0, atol=1e-6)


RICH_SCM = {
    "soil": "seed_sand", "overrides": {"c": 60, "K_phi": 6e4}, "size": [2.0, 1.0],
    "spacing": 0.05, "center": [0.5, 0.0], "window": 7, "sharpness": 200.0, "slip_eps": 0.01,
    "bulldozing": {"enabled": True, "flow_factor": 0.8},
    "regions": [{"box": [0, 0.5, -0.5, 0.5], "soil": "chrono_soft"},
                {"box": [0.5, 1.0, -0.5, 0.5], "overrides": {"phi_deg": 30}}],
    "fields": {"K_c": "kc.npy"}, "node_law": "passive", "ray_candidates": 0,
}  # fmt: skip


def _round_trips(load, cfg):
    d = to_dict(cfg)
    assert load(json.loads(json.dumps(d))) == cfg  # config.json of a run
    assert load(yaml.load(yaml.safe_dump(d), Loader=yaml.SafeLoader)) == cfg  # plain YAML types


@pytest.mark.parametrize("path", sorted(glob.glob("configs/sidewinding_*.yaml")))
def test_dump_then_load_gives_an_equal_config(path):
    cfg = load_config(path)
    _round_trips(lambda raw: load_config(None, raw=raw), cfg)


def test_dump_then_load_round_trips_every_scm_and_tumble_field():
    cfg = load_config(None, raw={"terrain": {"model": "scm", "scm": RICH_SCM}})
    scm = cfg.terrain.scm
    assert scm.regions[0].soil == "chrono_soft" and scm.fields == (("K_c", "kc.npy"),)
    _round_trips(lambda raw: load_config(None, raw=raw), cfg)
    assert SCMConfig.from_dict(scm.to_dict()) == scm
    with open("configs/tumble_rigid.yaml") as f:
        raw = safe_load(f)
    raw["terrain"] = {"model": "scm", "scm": RICH_SCM}
    _round_trips(lambda r: from_dict(TumbleConfig, r, ""), from_dict(TumbleConfig, raw, ""))

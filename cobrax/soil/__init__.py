"""SCM deformable terrain (Chrono's Soil Contact Model) in pure JAX.

Public API::

    from cobrax.soil import SCMConfig, make_scm, soil_params, get_preset
    model, params = make_scm(SCMConfig.from_dict(cfg_dict), n_bodies=12)   # or make_scm(dict, 12)
    state = model.init(params)
    out, state = model.step(params, state, kin, shape, dt)                 # TerrainOutput
"""

from cobrax.soil.config import BulldozingConfig, SCMConfig, SoilRegion
from cobrax.soil.params import SoilParams, get_preset, preset_names, soil_params, stack_soil
from cobrax.soil.scm import SCMModel, SCMParams, SCMState, make_scm, memory_report, node_law

__all__ = [
    "BulldozingConfig", "SCMConfig", "SoilRegion", "SoilParams", "get_preset", "preset_names",
    "soil_params", "stack_soil", "SCMModel", "SCMParams", "SCMState", "make_scm", "memory_report",
    "node_law",
]  # fmt: skip

"""cobrax: GPU-parallel, differentiable snake-robot locomotion on rigid, compliant and
deformable ground, in JAX on top of MuJoCo MJX.

The public API, importable from the package (modules load on first use, so ``import cobrax``
stays cheap)::

    cfg = cobrax.load_config("configs/sidewinding_scm.yaml", ["gait.freq=0.3"])
    s = cobrax.make_simulation(cfg)                  # Simulation(model, params, qpos0, cfg, robot)
    state = cobrax.init(s.model, s.params, s.qpos0)
    final, log = cobrax.rollout_jit(s.model, s.params, state)   # cobrax.rollout.rollout, jitted

The model is an argument of pure functions (:mod:`cobrax.rollout`); batches of worlds vary any
parameter leaf (:func:`make_batch`, :func:`batched_rollout`); ``cobrax.calibrate.calibrate``
fits parameters of the registry (:data:`PARAMS`) to recordings; :func:`run_sweep` runs sharded
sweeps; :func:`make_gait_optimizer` optimises gaits through the rollout. The names ``rollout``,
``simulate`` and ``calibrate`` are the submodules (``cobrax.simulate.simulate`` runs a config).
"""

from __future__ import annotations

import importlib

from cobrax import _env

_env.configure()

__version__ = "0.1.0"

#: public name → the module that defines it
_EXPORTS = {
    # configuration and the one simulation
    "Config": "cobrax.config",
    "ConfigError": "cobrax.config",
    "load_config": "cobrax.config",
    "Simulation": "cobrax.simulate",
    "make_simulation": "cobrax.simulate",
    "run": "cobrax.simulate",
    # the model as an argument
    "Model": "cobrax.rollout",
    "RobotParams": "cobrax.rollout",
    "SimParams": "cobrax.rollout",
    "SimState": "cobrax.rollout",
    "StepOutput": "cobrax.rollout",
    "Log": "cobrax.rollout",
    "init": "cobrax.rollout",
    "step": "cobrax.rollout",
    "rollout_jit": "cobrax.rollout",
    "robot_model": "cobrax.rollout",
    # batches, sweeps
    "make_batch": "cobrax.batch",
    "batched_rollout": "cobrax.batch",
    "get_leaf": "cobrax.batch",
    "set_leaf": "cobrax.batch",
    "run_sweep": "cobrax.sweep",
    # parameters, calibration, gait optimisation
    "PARAMS": "cobrax.reparam",
    "ParamSet": "cobrax.reparam",
    "resolve": "cobrax.reparam",
    "available_names": "cobrax.reparam",
    "prepare_target": "cobrax.calibrate",
    "synthetic_recording": "cobrax.calibrate",
    "head_positions": "cobrax.calibrate",
    "CalibrationResult": "cobrax.calibrate",
    "GaitBounds": "cobrax.gait_opt",
    "make_gait_optimizer": "cobrax.gait_opt",
    "displacement_per_cycle": "cobrax.gait_opt",
    # recordings
    "Trajectory": "cobrax.recording",
    "read_trajectory": "cobrax.recording",
    "write_tum": "cobrax.recording",
    "write_trajectory_csv": "cobrax.recording",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'cobrax' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))

"""cobrax: GPU-parallel, differentiable snake-robot locomotion on rigid, compliant and
deformable ground, in JAX on top of MuJoCo MJX."""

from cobrax import _env

_env.configure()

__version__ = "0.1.0"

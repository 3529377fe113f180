"""jaxcoh: a differentiable hard-sphere engine in JAX for cohesive powders."""

from jaxcoh.config import Config
from jaxcoh.errors import (
    ConfigError,
    JaxcohError,
    NeighborListOverflow,
    SimulationError,
    Status,
)
from jaxcoh.neighbors import Neighbors, allocate
from jaxcoh.params import Params
from jaxcoh.state import ParticleState, init_state
from jaxcoh.step import StepInfo, make_step

__version__ = "0.1.0"

__all__ = [
    "Config",
    "ConfigError",
    "JaxcohError",
    "NeighborListOverflow",
    "Neighbors",
    "Params",
    "ParticleState",
    "SimulationError",
    "Status",
    "StepInfo",
    "allocate",
    "init_state",
    "make_step",
]

# Product API (cases, runs on disk).
from jaxcoh.io import load_run, save_run  # noqa: E402, F401
from jaxcoh.scenarios import build, load_case  # noqa: E402, F401

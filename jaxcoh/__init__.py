"""jaxcoh: a differentiable hard-sphere engine in JAX for cohesive powders.

The package imports lazily: ``import jaxcoh`` loads only the settings and the errors
(no JAX). The names below are imported on first use, so that the commands that do not
simulate (help, ``scenarios``, ``plot``, ``export``, bad input) answer at once and
JAX and jax-md load only where a run starts (and of jax-md only its neighbour-list
and space modules: :func:`jaxcoh.neighbors.jax_md_modules`).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from jaxcoh.config import Config
from jaxcoh.errors import (
    ConfigError,
    JaxcohError,
    NeighborListOverflow,
    SimulationError,
    Status,
)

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

#: Public names imported on first use, and the module that defines each.
_LAZY = {
    "Neighbors": "jaxcoh.neighbors",
    "allocate": "jaxcoh.neighbors",
    "Params": "jaxcoh.params",
    "ParticleState": "jaxcoh.state",
    "init_state": "jaxcoh.state",
    "StepInfo": "jaxcoh.step",
    "make_step": "jaxcoh.step",
    # Product API (cases, runs on disk).
    "load_run": "jaxcoh.io",
    "save_run": "jaxcoh.io",
    "build": "jaxcoh.scenarios",
    "load_case": "jaxcoh.scenarios",
}

_SUBMODULES = (
    "agglomerate", "broad", "calibrate", "cli", "coagulation", "cohesion", "config",
    "contact", "events", "flight", "resting", "response", "schedule", "toi",
    "ensemble", "errors", "fluid", "initial", "io", "neighbors", "params", "plot",
    "presets", "scenarios", "simulate", "state", "step", "tables",
)

if TYPE_CHECKING:  # pragma: no cover
    from jaxcoh.io import load_run, save_run  # noqa: F401
    from jaxcoh.neighbors import Neighbors, allocate
    from jaxcoh.params import Params
    from jaxcoh.scenarios import build, load_case  # noqa: F401
    from jaxcoh.state import ParticleState, init_state
    from jaxcoh.step import StepInfo, make_step


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        try:
            return importlib.import_module(f"jaxcoh.{name}")
        except ModuleNotFoundError as err:
            if err.name != f"jaxcoh.{name}":
                raise
            raise AttributeError(f"module 'jaxcoh' has no attribute {name!r} "
                                 f"({err})") from err
    raise AttributeError(f"module 'jaxcoh' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY) | set(_SUBMODULES))

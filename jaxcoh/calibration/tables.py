"""Data tables: the calibration CSV format (units in the header) and its problems.

The format is described in ``calibration/README.md``: ``#`` comment lines, ``# key =
value`` metadata (``observable`` required), a header of ``name [unit]`` columns.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcoh.calibration.problems import (
    Problem,
    agglomeration_problem,
    rebound_problem,
    trajectory_problem,
)
from jaxcoh.config import Config
from jaxcoh.errors import ConfigError
from jaxcoh.params import Params
from jaxcoh.state import ParticleState
from jaxcoh.tables import OBSERVABLES, check_table


def read_table(path) -> tuple[dict, dict]:
    """Read a calibration CSV: ``(meta, columns)``.

    Lines starting with ``#`` are comments; ``# key = value`` lines are metadata
    (``observable`` is required). The first other line is the header: each column
    ``name [unit]``. Columns are returned by name (float arrays); their units are in
    ``meta["units"]``. Every cell and every metadata value the fit reads is checked
    first (:func:`jaxcoh.tables.check_table`, the one parser of the format).

    Raises:
      ConfigError: naming the file, the line, the column and the bad value.
    """
    meta, cols = check_table(path)
    return meta, {n: np.asarray(v, float) for n, v in cols.items()}


def write_table(path, observable: str, columns: dict, units: dict, meta=None,
                comment: str = "") -> Path:
    """Write a calibration CSV (see :func:`read_table`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"# {c}" for c in comment.splitlines()] if comment else []
    lines.append(f"# observable = {observable}")
    for k, v in (meta or {}).items():
        lines.append(f"# {k} = {v}")
    names = list(columns)
    lines.append(",".join(f"{n} [{units[n]}]" for n in names))
    cols = [np.asarray(columns[n], float) for n in names]
    for row in zip(*cols, strict=True):
        lines.append(",".join(repr(float(v)) for v in row))
    path.write_text("\n".join(lines) + "\n")
    return path


def problem_from_table(meta: dict, cols: dict, config: Config, params: Params,
                       state: ParticleState, source: str = "data") -> Problem:
    """The :class:`Problem` of a data table for the case ``(config, params, state)``."""
    obs = meta["observable"]
    if obs not in OBSERVABLES:
        raise ConfigError(f"{source}: observable = {obs!r}; known: "
                          f"{', '.join(OBSERVABLES)}")
    need, sig = OBSERVABLES[obs]
    for name, unit in need.items():
        if name not in cols:
            raise ConfigError(f"{source}: observable {obs} needs a column "
                              f"'{name} [{unit}]'")
        if meta["units"][name] != unit:
            raise ConfigError(f"{source}: column {name} is in [{meta['units'][name]}]; "
                              f"expected [{unit}]")
    sigma = cols.get(sig)
    if obs == "height":
        return trajectory_problem(config, params, state, cols["time"], cols["y"],
                                  particle=int(meta.get("particle", 0)),
                                  axis=int(meta.get("axis", 1)), sigma=sigma)
    if obs.startswith("rebound"):
        if "radius" in meta:
            radius = float(meta["radius"])
        else:
            radius = float(np.asarray(state.radius)[np.asarray(state.alive)][0])
        return rebound_problem(obs.split("_")[1], cols["impact_speed"],
                               cols["rebound_speed"], radius, sigma=sigma,
                               dim=config.dim, cohesion=config.cohesion)
    return agglomeration_problem(config, params, state, cols["time"], cols["merges"],
                                 sigma=sigma,
                                 record_every=int(meta.get("record_every", 1)))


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


def read_table(path) -> tuple[dict, dict]:
    """Read a calibration CSV: ``(meta, columns)``.

    Lines starting with ``#`` are comments; ``# key = value`` lines are metadata
    (``observable`` is required). The first other line is the header: each column
    ``name [unit]``. Columns are returned by name (float arrays); their units are in
    ``meta["units"]``.
    """
    meta: dict = {}
    rows = []
    header = None
    for raw in Path(path).read_text().splitlines():
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            body = line[1:].strip()
            if "=" in body:
                k, v = body.split("=", 1)
                meta[k.strip()] = _meta_value(v.strip())
            continue
        if header is None:
            header = [c.strip() for c in line.split(",")]
            continue
        rows.append([float(c) for c in line.split(",")])
    if header is None:
        raise ConfigError(f"{path}: no header line")
    if "observable" not in meta:
        raise ConfigError(f"{path}: needs a '# observable = ...' line ("
                          f"{', '.join(OBSERVABLES)})")
    names, units = [], {}
    for h in header:
        if "[" in h and h.endswith("]"):
            n, u = h[:-1].split("[", 1)
            n, u = n.strip(), u.strip()
        else:
            raise ConfigError(f"{path}: column {h!r} has no unit; write 'name [unit]'")
        names.append(n)
        units[n] = u
    data = np.asarray(rows, float).reshape(-1, len(names))
    meta["units"] = units
    return meta, {n: data[:, k] for k, n in enumerate(names)}


def _meta_value(v: str):
    try:
        return float(v)
    except ValueError:
        return v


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


#: observable -> (required columns with units, optional sigma column)
OBSERVABLES = {
    "height": (dict(time="s", y="m"), "sigma"),
    "rebound_wall": (dict(impact_speed="m/s", rebound_speed="m/s"), "sigma"),
    "rebound_pair": (dict(impact_speed="m/s", rebound_speed="m/s"), "sigma"),
    "merges": (dict(time="s", merges="-"), "sigma"),
}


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


"""Calibration data tables and fit names, checked without JAX.

``jaxcoh calibrate CASE.toml DATA.csv --fit ...`` reads its table with
:func:`jaxcoh.calibrate.read_table`, which parses it with :func:`check_table` (the one
parser of the format; plain Python, importable before JAX): every cell is checked, so
that a bad table gets one line naming the line, the column, the value and what is
allowed.

The format: lines starting with ``#`` are comments, and ``# key = value`` lines are
metadata (``observable`` is required); the first other line is the header, each
column ``name [unit]``; then one row of numbers per line.
"""

from __future__ import annotations

import math
from pathlib import Path

from jaxcoh.errors import ConfigError
from jaxcoh.presets import TIO2_AIR

#: observable -> (required columns with units, optional sigma column); also
#: :data:`jaxcoh.calibrate.OBSERVABLES`.
OBSERVABLES = {
    "height": (dict(time="s", y="m"), "sigma"),
    "rebound_wall": (dict(impact_speed="m/s", rebound_speed="m/s"), "sigma"),
    "rebound_pair": (dict(impact_speed="m/s", rebound_speed="m/s"), "sigma"),
    "merges": (dict(time="s", merges="-"), "sigma"),
}

#: Metadata keys the fit reads: key -> (kind, lowest allowed value, unit).
META = {
    "particle": ("int", 0, "-"),
    "axis": ("int", 0, "-"),
    "record_every": ("int", 1, "steps"),
    "starts": ("int", 1, "-"),
    "max_steps": ("int", 1, "-"),
    "radius": ("positive", 0.0, "m"),
}

#: The fields of :class:`jaxcoh.Params` (a test keeps them equal).
PARAM_FIELDS = tuple(TIO2_AIR) + ("gravity", "fluid_velocity")

#: Short names of fit parameters; also :data:`jaxcoh.calibrate.ALIASES`.
FIT_ALIASES = {
    "e": "restitution",
    "f": "friction",
    "A": "hamaker",
    "D_c": "contact_distance",
    "E": "youngs_modulus",
    "kappa": "cohesion_strength",
    "drag": "fluid_viscosity",
}
KAPPA = "cohesion_strength"


def check_fit_names(text: str) -> list[str]:
    """The names of ``--fit`` (comma-separated), checked: known, none repeated, not
    both kappa and hamaker. Returns them as written (stripped).

    Raises:
      ConfigError: ``--fit=...`` naming the bad name and the known ones.
    """
    names = [n.strip() for n in str(text).split(",") if n.strip()]
    if not names:
        raise ConfigError(f"--fit={text!r}: name at least one parameter")
    known = set(PARAM_FIELDS) | {KAPPA}
    canon = []
    for n in names:
        c = FIT_ALIASES.get(n, n)
        if c not in known:
            raise ConfigError(
                f"--fit={text!r}: {n!r} is not a parameter; allowed: "
                f"{', '.join(sorted(known))} or the aliases {', '.join(FIT_ALIASES)}")
        canon.append(c)
    if len(set(canon)) != len(canon):
        raise ConfigError(f"--fit={text!r} names a parameter twice")
    if KAPPA in canon and "hamaker" in canon:
        raise ConfigError(f"--fit={text!r}: fit either kappa (cohesion_strength) or "
                          "hamaker, not both")
    return names


def _meta_value(v: str):
    try:
        return float(v)
    except ValueError:
        return v


def check_table(path, dim: int | None = None, n_particles: int | None = None
                ) -> tuple[dict, dict]:
    """Read and check a calibration table; ``(meta, columns)`` as
    :func:`jaxcoh.calibrate.read_table` returns them (columns as lists of floats).

    Checks: the file exists and is text; a header of ``name [unit]`` columns, no
    column twice; a known ``# observable``, its columns with their units; at least one
    row; every row has one cell per column, every cell a finite number; ``sigma``
    > 0, impact speeds > 0; the metadata the fit reads (``particle``, ``axis``,
    ``radius``, ``starts``...) in range (``axis`` < ``dim``, ``particle`` <
    ``n_particles`` when given).

    Raises:
      ConfigError: naming the file, the line, the column, the value and what is
        allowed.
    """
    src = str(path)
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"data file {src!r} does not exist")
    if p.is_dir():
        raise ConfigError(f"data file {src!r} is a directory, not a CSV table")
    try:
        text = p.read_text()
    except UnicodeDecodeError:
        raise ConfigError(f"data file {src!r} is not a text (CSV) file") from None
    meta: dict = {}
    header = None
    rows: list[tuple[int, list[str]]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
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
            header = (lineno, [c.strip() for c in line.split(",")])
            continue
        rows.append((lineno, [c.strip() for c in line.split(",")]))
    if header is None:
        raise ConfigError(f"{src}: no header line (columns 'name [unit]', "
                          "comma-separated)")
    obs = meta.get("observable")
    if obs is None:
        raise ConfigError(f"{src}: needs a '# observable = ...' line (one of "
                          f"{', '.join(OBSERVABLES)})")
    if obs not in OBSERVABLES:
        raise ConfigError(f"{src}: observable = {obs!r} is not one of "
                          f"{', '.join(OBSERVABLES)}")
    hline, cols = header
    names, units = [], {}
    for h in cols:
        if not ("[" in h and h.endswith("]")):
            raise ConfigError(f"{src} line {hline}: column {h!r} has no unit; write "
                              "'name [unit]'")
        n, u = h[:-1].split("[", 1)
        n, u = n.strip(), u.strip()
        if not n:
            raise ConfigError(f"{src} line {hline}: column {h!r} has no name")
        if n in units:
            raise ConfigError(f"{src} line {hline}: column {n!r} appears twice")
        names.append(n)
        units[n] = u
    need, sig = OBSERVABLES[obs]
    for name, unit in need.items():
        if name not in units:
            raise ConfigError(f"{src}: observable {obs} needs a column "
                              f"'{name} [{unit}]'; the header has {', '.join(cols)}")
        if units[name] != unit:
            raise ConfigError(f"{src}: column {name} is in [{units[name]}]; expected "
                              f"[{unit}]")
    if not rows:
        raise ConfigError(f"{src}: no data rows after the header")
    data: dict[str, list[float]] = {n: [] for n in names}
    for lineno, cells in rows:
        if len(cells) != len(names):
            raise ConfigError(f"{src} line {lineno}: {len(cells)} values "
                              f"{','.join(cells)!r}; the header has {len(names)} "
                              f"columns ({', '.join(cols)})")
        for n, c in zip(names, cells, strict=True):
            try:
                v = float(c)
            except ValueError:
                raise ConfigError(f"{src} line {lineno}, column {n!r}: {c!r} is not a "
                                  "number; every cell must be a finite number") from None
            if not math.isfinite(v):
                raise ConfigError(f"{src} line {lineno}, column {n!r}: {c!r} is not "
                                  "finite; every cell must be a finite number")
            if n == sig and v <= 0:
                raise ConfigError(f"{src} line {lineno}, column {n!r}: {c!r} must be "
                                  f"> 0 ({units[n]})")
            if n == "impact_speed" and v <= 0:
                raise ConfigError(f"{src} line {lineno}, column {n!r}: {c!r} must be "
                                  f"> 0 ({units[n]})")
            data[n].append(v)
    for key, (kind, lo, unit) in META.items():
        if key not in meta:
            continue
        v = meta[key]
        ok = isinstance(v, float) and math.isfinite(v)
        if kind == "int":
            ok = ok and v == int(v) and v >= lo
            allowed = f"an integer >= {lo}"
            if key == "axis" and dim is not None:
                ok = ok and v < dim
                allowed = f"an integer in [0, {dim - 1}] (the case has dim = {dim})"
            if key == "particle" and n_particles is not None:
                ok = ok and v < n_particles
                allowed = (f"an integer in [0, {n_particles - 1}] (the case has "
                           f"{n_particles} particles)")
        else:
            ok = ok and v > lo
            allowed = f"a number > {lo:g} ({unit})"
        if not ok:
            raise ConfigError(f"{src}: # {key} = {v!r} must be {allowed}")
    meta["units"] = units
    return meta, data

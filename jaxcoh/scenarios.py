"""Cases as data: the TOML case-file schema, its validation, and the built-in cases.

A case file is TOML (stdlib ``tomllib``) with the sections of :data:`SCHEMA`. Every
field has a default, a unit and a documented allowed range; an unknown or misspelt
section or field, a wrong type or a value out of range raises
:class:`jaxcoh.ConfigError` naming the field, the value and what is allowed, before
anything is compiled. :func:`build` turns a validated case into the
``(config, params, state)`` of a simulation.

Reading and checking a case (:func:`load_case`, :func:`prepare`) needs no JAX, so
that bad input is reported at once; JAX is imported by :func:`build`.

The built-in cases (``jaxcoh scenarios``) ship as package data in ``jaxcoh/cases``:
the TiO2 demo and the seed paper's three validation hypotheses.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import tomllib

from jaxcoh import initial
from jaxcoh.config import COHESION_LAWS, CRITERIA, DRAG_LAWS, FRICTION_LOADS, Config
from jaxcoh.errors import ConfigError
from jaxcoh.presets import preset_values


@dataclasses.dataclass(frozen=True)
class Field:
    """One case-file field: default, unit, documentation and allowed values.

    ``kind`` is ``"float"``, ``"int"``, ``"bool"``, ``"str"``, ``"vector"`` (a list of
    numbers, one per dimension) or ``"optional_float"`` / ``"optional_vector"``
    (absent: taken from the parameter preset). ``lo``/``hi`` bound numbers
    (``lo_open``/``hi_open``: strict), ``choices`` bounds strings.
    """

    default: Any
    unit: str
    doc: str
    kind: str = "float"
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple | None = None

    def allowed(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind == "bool":
            return "true or false"
        if self.kind == "str":
            return "a string"
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        left = "(" if (self.lo_open or self.lo is None) else "["
        right = ")" if (self.hi_open or self.hi is None) else "]"
        what = "an integer" if self.kind == "int" else "a number"
        if self.kind in ("vector", "optional_vector"):
            what = "a list of numbers (one per dimension), each"
        return f"{what} in {left}{lo}, {hi}{right}"


_P = dict(kind="optional_float")
_GT0 = dict(lo=0.0, lo_open=True)

#: Every section and field of a case file.
SCHEMA: dict[str, dict[str, Field]] = {
    "case": {
        "name": Field("unnamed", "-", "short name of the case", "str"),
        "description": Field("", "-", "one-line description", "str"),
        "mechanism": Field("", "-", "what drives the collisions (DESIGN.md: where "
                           "collisions come from)", "str"),
        "dim": Field(2, "-", "spatial dimension", "int", choices=(2, 3)),
        "seed": Field(0, "-", "random seed of sizes, placement, velocities and "
                      "Brownian noise (same seed, same result)", "int", lo=0),
    },
    "box": {
        "size": Field([1e-3, 1e-3], "m", "box extents, one per dimension; walls on "
                      "every face, gravity along -y", "vector", **_GT0),
    },
    "time": {
        "dt": Field(1e-4, "s", "time step", **_GT0),
        "duration": Field(0.1, "s", "simulated time (rounded up to whole chunks)",
                          **_GT0),
        "record_every": Field(10, "steps", "record a frame every that many steps",
                              "int", lo=1),
        "chunk_steps": Field(100, "steps", "steps per compiled chunk (a multiple of "
                             "record_every; the unit of progress, overflow recovery "
                             "and checkpoints)", "int", lo=1),
        "checkpoint_every": Field(0, "chunks", "write a resumable checkpoint every "
                                  "that many chunks (0: never)", "int", lo=0),
    },
    "model": {
        "drag": Field("schiller_naumann", "-", "drag law", "str", choices=DRAG_LAWS),
        "cohesion": Field("consistent", "-", "cohesive impulse J_c (docs/physics.md 4.2)",
                          "str", choices=COHESION_LAWS),
        "criterion": Field("kh_impulse", "-", "agglomeration criterion (docs/physics.md 5)",
                           "str", choices=CRITERIA),
        "merge": Field(True, "-", "merge sticking pairs into agglomerates", "bool"),
        "friction_load": Field("seed", "-", "Coulomb bound with cohesion", "str",
                               choices=FRICTION_LOADS),
        "brownian": Field(False, "-", "thermal (Ornstein-Uhlenbeck) forcing", "bool"),
        "cunningham": Field(False, "-", "Cunningham slip correction of the drag",
                            "bool"),
        "faxen": Field(True, "-", "Faxen and fluid-acceleration terms of a "
                       "non-uniform [flow]", "bool"),
        "porous_merge": Field(False, "-", "size agglomerates with params.porosity",
                              "bool"),
        "n_rounds": Field(4, "-", "collision rounds per step", "int", lo=1),
        "capacity": Field(0, "-", "particle slots (0: the number of particles)",
                          "int", lo=0),
    },
    "params": {
        "preset": Field("tio2", "-", "parameter set the fields below override: rutile "
                        "TiO2 in air, or the seed paper's (D_c = 0.02 nm)", "str",
                        choices=("tio2", "seed")),
        "restitution": Field(None, "-", "coefficient of restitution e [tio2: 0.9]",
                             lo=0.0, hi=1.0, **_P),
        "friction": Field(None, "-", "Coulomb friction coefficient [0.3]", lo=0.0,
                          **_P),
        "hamaker": Field(None, "J", "Hamaker constant A [1.5e-19]", lo=0.0, **_P),
        "contact_distance": Field(None, "m", "contact separation D_c [0.4e-9; "
                                  "seed: 0.02e-9]", **_GT0, **_P),
        "youngs_modulus": Field(None, "Pa", "Young's modulus E [230e9]", **_GT0, **_P),
        "poisson_ratio": Field(None, "-", "Poisson ratio [0.27]", lo=-1.0, hi=0.5,
                               lo_open=True, hi_open=True, **_P),
        "particle_density": Field(None, "kg/m^3", "particle density [4230]", **_GT0,
                                  **_P),
        "fluid_viscosity": Field(None, "Pa s", "air viscosity [1.81e-5]", lo=0.0,
                                 **_P),
        "fluid_density": Field(None, "kg/m^3", "air density [1.2]", lo=0.0, **_P),
        "gravity": Field(None, "m/s^2", "gravity vector [(0, -9.81[, 0])]",
                         "optional_vector"),
        "fluid_velocity": Field(None, "m/s", "uniform air current [zero]",
                                "optional_vector"),
        "porosity": Field(None, "-", "agglomerate porosity with porous_merge [0]",
                          lo=0.0, hi=0.99, **_P),
        "temperature": Field(None, "K", "air temperature (Brownian forcing) [293.15]",
                             lo=0.0, **_P),
        "mean_free_path": Field(None, "m", "gas mean free path (Cunningham) "
                                "[0.068e-6]", **_GT0, **_P),
    },
    "particles": {
        "n": Field(100, "-", "number of primary particles", "int", lo=1),
        "placement": Field("lattice", "-", "lattice: jittered lattice (fast, any n); "
                           "random: random sequential addition (denser); given: the "
                           "`positions` and `radii` lists; file: read `file`", "str",
                           choices=("lattice", "random", "given", "file")),
        "size": Field("monodisperse", "-", "size distribution", "str",
                      choices=("monodisperse", "lognormal")),
        "diameter": Field(2e-6, "m", "diameter (median diameter when lognormal)",
                          **_GT0),
        "sigma_g": Field(1.5, "-", "geometric standard deviation of a lognormal "
                         "distribution", lo=1.0),
        "d_min": Field(0.0, "m", "clip diameters below (0: no clip)", lo=0.0),
        "d_max": Field(0.0, "m", "clip diameters above (0: no clip)", lo=0.0),
        "region_lo": Field([0.0, 0.0], "-", "lower corner of the filled region, as "
                           "fractions of the box", "vector", lo=0.0, hi=1.0),
        "region_hi": Field([1.0, 1.0], "-", "upper corner of the filled region, as "
                           "fractions of the box", "vector", lo=0.0, hi=1.0),
        "gap": Field(0.0, "m", "extra clearance between surfaces at the start",
                     lo=0.0),
        "velocity_mean": Field([0.0, 0.0], "m/s", "mean initial velocity", "vector"),
        "velocity_rms": Field(0.0, "m/s", "rms of the Gaussian initial velocity "
                              "fluctuation, per component", lo=0.0),
        "file": Field("", "-", "with placement = 'file': a previous run directory or "
                      "run.npz (continues from its final state), an .npz with "
                      "position/radius[/velocity], or a .csv x,y[,z],radius[,vx,vy"
                      "[,vz]]; relative to the case file", "str"),
        "positions": Field([], "m", "with placement = 'given': the centres, a list of "
                           "[x, y(, z)]", "matrix"),
        "radii": Field([], "m", "with placement = 'given': one radius per centre, or "
                       "a single one for all", "list", **_GT0),
    },
    "flow": {
        "kind": Field("none", "-", "non-uniform air flow added to "
                      "params.fluid_velocity: shear u_x = shear_rate (y - Ly/2); "
                      "cellular u = U (sin kx cos ky, -cos kx sin ky), k = pi "
                      "cells / L (closed cells, no flow through the walls)", "str",
                      choices=("none", "shear", "cellular")),
        "shear_rate": Field(0.0, "1/s", "shear rate G of kind = 'shear'"),
        "amplitude": Field(0.0, "m/s", "peak speed U of kind = 'cellular'", lo=0.0),
        "cells": Field(1, "-", "cells across the box of kind = 'cellular'", "int",
                       lo=1),
    },
}

_VECTOR_DEFAULT_DIM = ("size", "region_lo", "region_hi", "velocity_mean")


# --------------------------------------------------------------------------- parsing
def _fail(where: str, msg: str):
    raise ConfigError(f"{where}: {msg}")


def _check_number(where, key, f: Field, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        _fail(where, f"{key} = {v!r} must be {f.allowed()} ({f.unit})")
    if f.kind == "int" and not isinstance(v, int):
        _fail(where, f"{key} = {v!r} must be {f.allowed()}")
    if not math.isfinite(v):
        _fail(where, f"{key} = {v!r} must be finite: {f.allowed()} ({f.unit})")
    bad = False
    if f.lo is not None:
        bad |= v <= f.lo if f.lo_open else v < f.lo
    if f.hi is not None:
        bad |= v >= f.hi if f.hi_open else v > f.hi
    if f.choices is not None:
        bad |= v not in f.choices
    if bad:
        _fail(where, f"{key} = {v!r} is outside the allowed range: {f.allowed()} "
              f"({f.unit})")
    return float(v) if f.kind in ("float", "optional_float") else v


def _check_field(where, key, f: Field, v, dim):
    if f.kind in ("float", "int", "optional_float"):
        return _check_number(where, key, f, v)
    if f.kind == "bool":
        if not isinstance(v, bool):
            _fail(where, f"{key} = {v!r} must be true or false")
        return v
    if f.kind == "str":
        if not isinstance(v, str):
            _fail(where, f"{key} = {v!r} must be a string")
        if f.choices is not None and v not in f.choices:
            _fail(where, f"{key} = {v!r} is not allowed: {f.allowed()}")
        return v
    scalar = dataclasses.replace(f, kind="float")
    if f.kind == "list":
        if not isinstance(v, list):
            _fail(where, f"{key} = {v!r} must be a list of numbers ({f.unit})")
        return [_check_number(where, f"{key}[{k}]", scalar, x) for k, x in enumerate(v)]
    if f.kind == "matrix":
        if not isinstance(v, list):
            _fail(where, f"{key} = {v!r} must be a list of [x, y(, z)] ({f.unit})")
        row = dataclasses.replace(f, kind="vector")
        return [_check_field(where, f"{key}[{k}]", row,
                             x, dim) for k, x in enumerate(v)]
    # vectors
    if not isinstance(v, list):
        _fail(where, f"{key} = {v!r} must be a list of {dim} numbers ({f.unit})")
    if len(v) != dim:
        _fail(where, f"{key} = {v!r} has {len(v)} components; dim = {dim} needs {dim}")
    return [_check_number(where, f"{key}[{k}]", scalar, x) for k, x in enumerate(v)]


def validate_case(raw: dict, source: str = "case") -> dict:
    """A complete, validated case dict (defaults filled in) from a parsed TOML dict.

    Raises:
      ConfigError: ``"<source>: [section] field = value ..."`` naming what is wrong
        and what is allowed.
    """
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: a case must be a table of sections")
    unknown = sorted(set(raw) - set(SCHEMA))
    if unknown:
        _fail(source, f"unknown section [{unknown[0]}]; allowed sections: "
              f"{', '.join(SCHEMA)}")
    dim = raw.get("case", {}).get("dim", SCHEMA["case"]["dim"].default)
    dim = _check_field(f"{source}: [case]", "dim", SCHEMA["case"]["dim"], dim, 0)
    out: dict[str, dict] = {}
    for section, fields in SCHEMA.items():
        given = raw.get(section, {})
        where = f"{source}: [{section}]"
        if not isinstance(given, dict):
            _fail(source, f"[{section}] must be a table, got {given!r}")
        bad = sorted(set(given) - set(fields))
        if bad:
            _fail(where, f"unknown field {bad[0]!r}; allowed fields: "
                  f"{', '.join(fields)}")
        sec = {}
        for key, f in fields.items():
            if key in given and not (given[key] is None and f.default is None):
                v = _check_field(where, key, f, given[key], dim)
            else:
                v = copy.deepcopy(f.default)
                if key in _VECTOR_DEFAULT_DIM and isinstance(v, list):
                    fill = v[-1] if key != "size" else v[0]
                    v = (v + [fill] * dim)[:dim]
            sec[key] = v
        out[section] = sec
    lo, hi = out["particles"]["region_lo"], out["particles"]["region_hi"]
    for k in range(dim):
        if hi[k] <= lo[k]:
            _fail(f"{source}: [particles]", f"region_hi[{k}] = {hi[k]!r} must be > "
                  f"region_lo[{k}] = {lo[k]!r} (fractions of the box)")
    t = out["time"]
    if t["chunk_steps"] % t["record_every"]:
        _fail(f"{source}: [time]", f"chunk_steps = {t['chunk_steps']} must be a "
              f"multiple of record_every = {t['record_every']}")
    p = out["particles"]
    if p["placement"] == "given":
        if not p["positions"]:
            _fail(f"{source}: [particles]", "placement = 'given' needs positions = "
                  "[[x, y], ...] (m)")
        if len(p["radii"]) not in (1, len(p["positions"])):
            _fail(f"{source}: [particles]", f"radii has {len(p['radii'])} values; "
                  f"give 1 or one per position ({len(p['positions'])})")
        p["n"] = len(p["positions"])
    if p["placement"] == "file" and not p["file"]:
        _fail(f"{source}: [particles]", "placement = 'file' needs file = 'PATH'")
    if 0 < p["d_max"] < p["d_min"]:
        _fail(f"{source}: [particles]", f"d_max = {p['d_max']!r} must be >= d_min = "
              f"{p['d_min']!r} (m)")
    return out


@dataclasses.dataclass(frozen=True)
class Case:
    """A validated case: ``data`` holds every section with its defaults filled in.

    Attributes:
      data: dict of sections (see :data:`SCHEMA`).
      source: where it came from (a path, a built-in name, or ``"case"``).
      base_dir: directory that relative file paths are resolved against.
    """

    data: dict
    source: str = "case"
    base_dir: str = "."

    @property
    def name(self) -> str:
        return self.data["case"]["name"]

    @property
    def n_steps(self) -> int:
        """Steps to run: duration / dt rounded up to whole chunks."""
        t = self.data["time"]
        steps = math.ceil(t["duration"] / t["dt"] - 1e-9)
        chunk = t["chunk_steps"]
        return max(chunk, -(-steps // chunk) * chunk)

    def override(self, **sections) -> Case:
        """A copy with some fields changed, e.g. ``override(particles={"n": 10})``
        (validated again)."""
        raw = copy.deepcopy(self.data)
        for section, fields in sections.items():
            raw.setdefault(section, {}).update(fields)
        return Case(validate_case(raw, self.source), self.source, self.base_dir)


def load_case(path_or_name) -> Case:
    """Read and validate a case: a path to a ``.toml`` file or a built-in name.

    Raises:
      ConfigError: a missing file, invalid TOML, or an invalid field.
    """
    if isinstance(path_or_name, dict):
        return Case(validate_case(path_or_name))
    text_path = str(path_or_name)
    path = Path(text_path)
    if not path.exists() and text_path in builtin_names():
        text = _cases_dir().joinpath(f"{text_path}.toml").read_text()
        return parse_case(text, source=text_path, base_dir=".")
    if not path.exists():
        raise ConfigError(f"case file {text_path!r} does not exist (built-in cases: "
                          f"{', '.join(builtin_names())})")
    if path.is_dir():
        raise ConfigError(f"case file {text_path!r} is a directory; give a .toml file "
                          f"or a built-in case ({', '.join(builtin_names())})")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ConfigError(f"case file {text_path!r} is not a text (TOML) file") from None
    return parse_case(text, source=str(path), base_dir=str(path.parent))


def parse_case(text: str, source: str = "case", base_dir: str = ".") -> Case:
    """Parse and validate the TOML text of a case."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: invalid TOML: {err}") from None
    return Case(validate_case(raw, source), source, base_dir)


def builtin_names() -> list[str]:
    """Names of the shipped cases (``jaxcoh/cases/*.toml``)."""
    files = _cases_dir().iterdir()
    return sorted(f.name[:-5] for f in files if f.name.endswith(".toml"))


def builtin_cases() -> list[Case]:
    return [load_case(name) for name in builtin_names()]


# --------------------------------------------------------------------------- building
def make_flow(flow: dict, box) -> Any:
    """The ``u(x, t)`` callable of a ``[flow]`` section (None for ``kind = 'none'``).

    The callable is cached per (kind, numbers, box), so equal cases give equal (and
    hashable-equal) configs and share compiled steps.
    """
    kind = flow["kind"]
    if kind == "none":
        return None
    key = (kind, float(flow["shear_rate"]), float(flow["amplitude"]),
           int(flow["cells"]),
           tuple(float(b) for b in box))
    if key not in _FLOWS:
        _FLOWS[key] = _build_flow(*key)
    return _FLOWS[key]


_FLOWS: dict = {}


def _build_flow(kind, shear_rate, amplitude, cells, box):
    # JAX is imported inside the callables (when a step traces them), not here: a
    # case with a flow is checked before JAX is loaded.
    dim = len(box)
    if kind == "shear":
        y0 = 0.5 * box[1]

        def shear(x, t):
            import jax.numpy as jnp

            u = jnp.zeros_like(x)
            return u.at[0].set(shear_rate * (x[1] - y0))

        return shear
    kx = math.pi * cells / box[0]
    ky = math.pi * cells / box[1]

    def cellular(x, t):
        import jax.numpy as jnp

        ux = amplitude * jnp.sin(kx * x[0]) * jnp.cos(ky * x[1])
        uy = -amplitude * (kx / ky) * jnp.cos(kx * x[0]) * jnp.sin(ky * x[1])
        parts = [ux, uy] + [jnp.zeros_like(ux)] * (dim - 2)
        return jnp.stack(parts)

    return cellular


def make_config(case: Case, n_particles: int | None = None) -> Config:
    """The static :class:`Config` of a case."""
    d = case.data
    m = d["model"]
    n = n_particles if n_particles is not None else d["particles"]["n"]
    capacity = m["capacity"] or n
    if capacity < n:
        raise ConfigError(f"{case.source}: [model] capacity = {capacity} is smaller "
                          f"than the {n} particles; raise it or use 0 (automatic)")
    return Config(
        dim=d["case"]["dim"], box=tuple(d["box"]["size"]), dt=d["time"]["dt"],
        capacity=capacity, drag=m["drag"], cohesion=m["cohesion"],
        criterion=m["criterion"], merge=m["merge"], friction_load=m["friction_load"],
        flow=make_flow(d["flow"], d["box"]["size"]), faxen=m["faxen"],
        cunningham=m["cunningham"], brownian=m["brownian"],
        porous_merge=m["porous_merge"], n_rounds=m["n_rounds"],
    )


def make_params(case: Case):
    """The :class:`jaxcoh.Params` of a case (preset plus the given fields)."""
    from jaxcoh.params import Params

    d = case.data
    dim = d["case"]["dim"]
    values = {k: v for k, v in d["params"].items() if k != "preset" and v is not None}
    builder = Params.seed if d["params"]["preset"] == "seed" else Params.tio2
    try:
        return builder(dim, **values)
    except ConfigError as err:
        raise ConfigError(f"{case.source}: [params] {err}") from None


def make_particles(case: Case) -> dict:
    """Host arrays ``position``, ``radius``, ``velocity`` of the initial particles."""
    d = case.data
    p = d["particles"]
    dim = d["case"]["dim"]
    box = np.asarray(d["box"]["size"], dtype=np.float64)
    rng = np.random.default_rng(d["case"]["seed"])
    where = f"{case.source}: [particles]"
    try:
        if p["placement"] == "file":
            path = Path(p["file"])
            if not path.is_absolute():
                path = Path(case.base_dir) / path
            parts = initial.from_file(path)
            if parts["position"].shape[1] != dim:
                got = parts["position"].shape[1]
                raise ConfigError(f"file {str(path)!r} holds {got}"
                                  f"-D positions; the case has dim = {dim}")
            if parts["velocity"] is None:
                parts["velocity"] = initial.velocities(
                    len(parts["radius"]), dim, p["velocity_mean"], p["velocity_rms"],
                    rng)
            return parts
        if p["placement"] == "given":
            pos = np.asarray(p["positions"], dtype=np.float64)
            r = np.broadcast_to(np.asarray(p["radii"], dtype=np.float64),
                                (len(pos),)).copy()
            vel = initial.velocities(len(pos), dim, p["velocity_mean"],
                                     p["velocity_rms"], rng)
            return dict(position=pos, radius=r, velocity=vel)
        if p["size"] == "lognormal":
            r = initial.lognormal(p["n"], p["diameter"], p["sigma_g"], rng, p["d_min"],
                                  p["d_max"])
        else:
            r = initial.monodisperse(p["n"], p["diameter"])
        lo = box * np.asarray(p["region_lo"])
        hi = box * np.asarray(p["region_hi"])
        pos = initial.place(r, box, rng, p["placement"], region=(lo, hi), gap=p["gap"])
        vel = initial.velocities(p["n"], dim, p["velocity_mean"], p["velocity_rms"],
                                 rng)
    except ConfigError as err:
        raise ConfigError(f"{where} {err}") from None
    return dict(position=pos, radius=r, velocity=vel)


def prepare(case: Case) -> dict:
    """Everything of :func:`build` that runs on the host, without JAX: the config and
    the checked particles.

    Every check of :func:`build` happens here (placement, sizes, the box, overlaps),
    so that a bad case is reported before JAX is imported.

    Returns:
      ``dict(config=Config, particles=dict(position, radius, velocity, spin, mass))``
      (float64 NumPy arrays of the given particles); pass it to :func:`build`.

    Raises:
      ConfigError: naming the offending field or particle.
    """
    parts = make_particles(case)
    config = make_config(case, n_particles=len(parts["radius"]))
    density = case.data["params"]["particle_density"]
    if density is None:
        density = preset_values(case.data["params"]["preset"])["particle_density"]
    try:
        host = initial.host_particles(config, density, parts["position"],
                                      parts["radius"], velocity=parts["velocity"])
    except ConfigError as err:
        raise ConfigError(f"{case.source}: {err}") from None
    return dict(config=config, particles=host)


def build(case: Case, prepared: dict | None = None):
    """``(config, params, state)`` of a case, validated on the host.

    Args:
      case: a validated case.
      prepared: what :func:`prepare` returned for this case (default: prepared here).

    Raises:
      ConfigError: naming the offending field or particle.
    """
    from jaxcoh.state import init_state

    host = prepare(case) if prepared is None else prepared
    params = make_params(case)
    config, parts = host["config"], host["particles"]
    try:
        state = init_state(config, params, parts["position"], parts["radius"],
                           velocity=parts["velocity"], spin=parts["spin"],
                           mass=parts["mass"], seed=case.data["case"]["seed"],
                           check=False)  # prepare() checked these very arrays
    except ConfigError as err:
        raise ConfigError(f"{case.source}: {err}") from None
    return config, params, state


# --------------------------------------------------------------------------- docs
def reference_markdown() -> str:
    """The case-file reference (every field, default, unit) as Markdown tables."""
    lines = []
    for section, fields in SCHEMA.items():
        lines += [f"**[{section}]**", "",
                  "| field | default | unit | allowed | meaning |",
                  "|---|---|---|---|---|"]
        for key, f in fields.items():
            default = "preset" if f.default is None else _toml(f.default)
            allowed = f.allowed().replace("|", "\\|")
            doc = f.doc.replace("|", "\\|")
            lines.append(f"| `{key}` | `{default}` | {f.unit} | {allowed} | {doc} |")
        lines.append("")
    return "\n".join(lines)


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(v)


def _cases_dir():
    return resources.files("jaxcoh").joinpath("cases")

"""Saving, loading and exporting runs.

A run is a directory with two files:

* ``run.npz``: the recorded frames (``frames/<name>``), the final state
  (``final/<name>``), the parameters (``params/<name>``) and the totals
  (``totals/<name>``), all as NumPy arrays, bit-exact;
* ``run.json``: human-readable metadata: versions of jaxcoh, jax and jax-md, the
  config, the parameters, the seed, the case, the counters and timings.

:func:`load_run` rebuilds the config, parameters, final state and frames exactly.
Exports: VTK PolyData (one ``.vtp`` per frame plus a ``.pvd`` series, for ParaView)
and extended XYZ (one file, all frames, for OVITO).

Reading a run, its summary and the exports need no JAX: the parameters and the final
state of a :class:`RunData` become JAX arrays on first use.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from jaxcoh.config import Config
from jaxcoh.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from jaxcoh.params import Params
    from jaxcoh.state import ParticleState

FORMAT_VERSION = 1


@dataclasses.dataclass
class RunData:
    """A run read back from disk.

    Attributes:
      config: the :class:`Config` (with its flow rebuilt from the case, if any).
      params: the :class:`jaxcoh.Params` (JAX arrays, built on first use).
      state: the final :class:`jaxcoh.ParticleState` (JAX arrays, built on first use).
      frames: dict of recorded arrays (``time``, ``position``, ``velocity``,
        ``radius``, ``alive``, ``n_primary``, ``collisions``, ``wall_collisions``,
        ``merges``, ``cohesive_impulse``), first axis = frame.
      totals: dict of the accumulated counters (``pair_collisions``, ``merges``...).
      meta: the JSON metadata.
      arrays: the NumPy arrays of the parameters (``params``) and of the final state
        (``final``), as stored.
    """

    config: Config
    frames: dict
    totals: dict
    meta: dict
    arrays: dict = dataclasses.field(default_factory=dict, repr=False)

    @functools.cached_property
    def params(self) -> Params:
        import jax.numpy as jnp

        from jaxcoh.params import Params

        return Params(**{k: jnp.asarray(v) for k, v in self.arrays["params"].items()})

    @functools.cached_property
    def state(self) -> ParticleState:
        import jax.numpy as jnp

        from jaxcoh.state import ParticleState

        return ParticleState(**{k: jnp.asarray(v)
                                for k, v in self.arrays["final"].items()})

    @property
    def initial(self) -> dict:
        """The particles at the first recorded frame (alive only)."""
        return frame_particles(self.frames, 0)


def versions() -> dict:
    """Versions of jaxcoh, jax, jaxlib, jax-md and numpy."""
    from importlib import metadata

    out = {}
    for dist in ("jaxcoh", "jax", "jaxlib", "jax-md", "numpy"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def config_to_dict(config: Config) -> dict:
    """JSON-able settings of a config (``flow`` as a description)."""
    d = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if f.name == "flow":
            v = None if v is None else getattr(v, "__name__", repr(v))
        elif isinstance(v, tuple):
            v = list(v)
        d[f.name] = v
    return d


def config_from_dict(d: dict, flow=None) -> Config:
    d = dict(d)
    d["box"] = tuple(d["box"])
    d["flow"] = flow
    names = {f.name for f in dataclasses.fields(Config)}
    return Config(**{k: v for k, v in d.items() if k in names})


def save_run(directory, result, config: Config, params: Params, case=None,
             seed: int | None = None, extra: dict | None = None) -> Path:
    """Write a :class:`jaxcoh.simulate.RunResult` to ``directory`` (created).

    Args:
      directory: output directory; ``run.npz`` and ``run.json`` are written there.
      result: what :func:`jaxcoh.simulate.run` returned.
      config, params: the simulation's settings.
      case: the :class:`jaxcoh.scenarios.Case` it came from (stored in the metadata;
        needed to rebuild a non-uniform flow on load).
      seed: the random seed (default: the case's).
      extra: more JSON-able metadata.

    Returns:
      the path of ``run.npz``.
    """
    from jaxcoh.params import Params
    from jaxcoh.state import ParticleState

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    for key, v in result.frames.items():
        arrays["frames/" + key] = np.asarray(v)
    for f in dataclasses.fields(ParticleState):
        arrays["final/" + f.name] = np.asarray(getattr(result.state, f.name))
    for f in dataclasses.fields(Params):
        arrays["params/" + f.name] = np.asarray(getattr(params, f.name))
    totals = {}
    if result.totals is not None:
        for f in dataclasses.fields(result.totals):
            a = np.asarray(getattr(result.totals, f.name))
            arrays["totals/" + f.name] = a
            totals[f.name] = a.tolist() if a.ndim == 0 else None
    totals = {k: v for k, v in totals.items() if v is not None}
    if seed is None and case is not None:
        seed = case.data["case"]["seed"]
    meta = dict(
        format=FORMAT_VERSION,
        versions=versions(),
        config=config_to_dict(config),
        params={f.name: np.asarray(getattr(params, f.name)).tolist()
                for f in dataclasses.fields(Params)},
        seed=seed,
        case=None if case is None else case.data,
        case_source=None if case is None else case.source,
        steps=int(result.steps),
        wall_time=float(result.wall_time),
        reallocations=int(result.reallocations),
        totals=totals,
        dtype=str(np.asarray(result.state.position).dtype),
        **(extra or {}),
    )
    np.savez_compressed(out / "run.npz", **arrays)
    (out / "run.json").write_text(json.dumps(meta, indent=2, default=_json_default))
    return out / "run.npz"


def _json_default(v):
    if isinstance(v, (np.generic,)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return repr(v)


def _run_files(path) -> tuple[Path, Path]:
    p = Path(path)
    if p.is_dir():
        p = p / "run.npz"
    if p.suffix == ".json":
        p = p.with_suffix(".npz")
    if not p.exists():
        raise ConfigError(f"no run at {str(path)!r} (expected a directory with run.npz "
                          "and run.json)")
    j = p.with_suffix(".json")
    if not j.exists():
        raise ConfigError(f"run metadata {str(j)!r} is missing")
    return p, j


def load_run(path) -> RunData:
    """Read a run written by :func:`save_run` (a directory or its ``run.npz``).

    Raises:
      ConfigError: no run there, or its files are unreadable.
    """
    import zipfile

    npz, js = _run_files(path)
    try:
        meta = json.loads(js.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise ConfigError(f"run metadata {str(js)!r} is not valid JSON: {err}") from None
    try:
        with np.load(npz) as z:
            files = z.files
            frames = {k[7:]: z[k] for k in files if k.startswith("frames/")}
            final = {k[6:]: z[k] for k in files if k.startswith("final/")}
            par = {k[7:]: z[k] for k in files if k.startswith("params/")}
            totals = {k[7:]: z[k] for k in files if k.startswith("totals/")}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise ConfigError(f"run arrays {str(npz)!r} are unreadable: {err}") from None
    missing = [f"frames/{k}" for k in ("time", "position", "velocity", "radius",
                                         "alive", "n_primary") if k not in frames]
    if not (isinstance(meta, dict) and isinstance(meta.get("config"), dict)):
        missing.append("the config in run.json")
    if missing:
        raise ConfigError(f"{str(npz)!r} is not a jaxcoh run: it lacks "
                          f"{', '.join(missing)}")
    flow = None
    if meta.get("case") is not None:
        from jaxcoh.scenarios import make_flow

        flow = make_flow(meta["case"]["flow"], meta["case"]["box"]["size"])
    config = config_from_dict(meta["config"], flow=flow)
    return RunData(config=config, frames=frames, totals=totals, meta=meta,
                   arrays=dict(params=par, final=final))


def frame_particles(frames: dict, k: int) -> dict:
    """The alive particles of frame ``k``: position, velocity, radius, n_primary."""
    alive = np.asarray(frames["alive"][k], dtype=bool)
    return dict(
        time=float(frames["time"][k]),
        position=np.asarray(frames["position"][k])[alive],
        velocity=np.asarray(frames["velocity"][k])[alive],
        radius=np.asarray(frames["radius"][k])[alive],
        n_primary=np.asarray(frames["n_primary"][k])[alive],
        index=np.nonzero(alive)[0],
    )


def _as3(a: np.ndarray) -> np.ndarray:
    """(n, 2) -> (n, 3) with z = 0; (n, 3) unchanged."""
    if a.shape[1] == 3:
        return a
    return np.concatenate([a, np.zeros((a.shape[0], 1), a.dtype)], axis=1)


def _fmt(a) -> str:
    return " ".join(repr(float(x)) for x in np.ravel(a))


def _frames_of(run) -> dict:
    return run.frames if isinstance(run, RunData) else load_run(run).frames


# --------------------------------------------------------------------------- VTK
def export_vtk(run, directory, every: int = 1) -> Path:
    """Write one VTK PolyData file (``frame_XXXXX.vtp``, ASCII) per recorded frame and
    a ParaView collection ``run.pvd`` pointing to them with their times.

    Points are the centres of the alive bodies (z = 0 in 2-D); point data:
    ``radius`` (m), ``velocity`` (m/s, 3 components), ``n_primary`` and ``id`` (the
    slot). In ParaView: open ``run.pvd``, apply Glyph (Sphere, scale by radius,
    factor 2).

    Returns:
      the path of ``run.pvd``.
    """
    frames = _frames_of(run)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    for k in range(0, len(frames["time"]), every):
        p = frame_particles(frames, k)
        name = f"frame_{k:05d}.vtp"
        _write_vtp(out / name, p)
        entries.append(f'    <DataSet timestep="{p["time"]!r}" group="" part="0" '
                       f'file="{name}"/>')
    pvd = out / "run.pvd"
    pvd.write_text(
        '<?xml version="1.0"?>\n'
        '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
        "  <Collection>\n" + "\n".join(entries) + "\n  </Collection>\n</VTKFile>\n")
    return pvd


def _write_vtp(path: Path, p: dict) -> None:
    n = len(p["radius"])
    pos = _as3(np.asarray(p["position"], dtype=np.float64))
    vel = _as3(np.asarray(p["velocity"], dtype=np.float64))
    ints = lambda a: " ".join(str(int(x)) for x in np.ravel(a))
    text = f"""<?xml version="1.0"?>
<VTKFile type="PolyData" version="0.1" byte_order="LittleEndian">
  <PolyData>
    <Piece NumberOfPoints="{n}" NumberOfVerts="{n}" NumberOfLines="0" NumberOfStrips="0" NumberOfPolys="0">
      <Points>
        <DataArray type="Float64" NumberOfComponents="3" format="ascii">{_fmt(pos)}</DataArray>
      </Points>
      <PointData Scalars="radius" Vectors="velocity">
        <DataArray type="Float64" Name="radius" format="ascii">{_fmt(p["radius"])}</DataArray>
        <DataArray type="Float64" Name="velocity" NumberOfComponents="3" format="ascii">{_fmt(vel)}</DataArray>
        <DataArray type="Int32" Name="n_primary" format="ascii">{ints(p["n_primary"])}</DataArray>
        <DataArray type="Int32" Name="id" format="ascii">{ints(p["index"])}</DataArray>
      </PointData>
      <Verts>
        <DataArray type="Int32" Name="connectivity" format="ascii">{ints(np.arange(n))}</DataArray>
        <DataArray type="Int32" Name="offsets" format="ascii">{ints(np.arange(1, n + 1))}</DataArray>
      </Verts>
    </Piece>
  </PolyData>
</VTKFile>
"""  # noqa: E501
    path.write_text(text)


# --------------------------------------------------------------------------- XYZ
def export_xyz(run, path, every: int = 1, box=None) -> Path:
    """Write all recorded frames to one extended-XYZ file (OVITO, ASE).

    Each frame: the number of bodies, a comment line with ``Lattice`` (the box),
    ``Properties=species:S:1:pos:R:3:radius:R:1:velo:R:3:n_primary:I:1:id:I:1``,
    ``Time`` (s) and ``pbc="F F F"``, then one line per alive body. 2-D runs get
    z = 0. Numbers are written with full precision (``repr``).
    """
    if isinstance(run, RunData):
        data = run
    else:
        data = load_run(run)
    frames = data.frames
    if box is None:
        box = list(data.config.box)
    box3 = list(box) + [max(box) * 1e-3] * (3 - len(box))  # thin slab for 2-D
    lattice = f"{box3[0]!r} 0 0 0 {box3[1]!r} 0 0 0 {box3[2]!r}"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        for k in range(0, len(frames["time"]), every):
            p = frame_particles(frames, k)
            pos = _as3(np.asarray(p["position"], dtype=np.float64))
            vel = _as3(np.asarray(p["velocity"], dtype=np.float64))
            fh.write(f"{len(p['radius'])}\n")
            fh.write(f'Lattice="{lattice}" Properties=species:S:1:pos:R:3:radius:R:1:'
                     f'velo:R:3:n_primary:I:1:id:I:1 Time={p["time"]!r} '
                     'pbc="F F F"\n')
            for i in range(len(p["radius"])):
                fh.write(f"TiO2 {_fmt(pos[i])} {float(p['radius'][i])!r} "
                         f"{_fmt(vel[i])} {int(p['n_primary'][i])} "
                         f"{int(p['index'][i])}\n")
    return path


# --------------------------------------------------------------------------- summary
def summary(run) -> dict[str, Any]:
    """Counts of a run: particles, agglomerates, largest agglomerate, collisions,
    merges, computed from the saved frames."""
    data = run if isinstance(run, RunData) else load_run(run)
    f = data.frames
    alive = np.asarray(f["alive"][-1], dtype=bool)
    n_prim = np.asarray(f["n_primary"][-1])[alive]
    first_alive = np.asarray(f["alive"][0], dtype=bool)
    n0 = int(np.asarray(f["n_primary"][0])[first_alive].sum())
    return dict(
        case=(data.meta.get("case") or {}).get("case", {}).get("name"),
        particles=n0,
        bodies=int(alive.sum()),
        agglomerates=int((n_prim > 1).sum()),
        largest_agglomerate=int(n_prim.max()) if n_prim.size else 0,
        pair_collisions=int(f["collisions"][-1]),
        wall_collisions=int(f["wall_collisions"][-1]),
        # of those, resting contacts (runs saved before the key existed: unknown)
        pair_resting=int(f["pair_resting"][-1]) if "pair_resting" in f else None,
        wall_resting=int(f["wall_resting"][-1]) if "wall_resting" in f else None,
        merges=int(f["merges"][-1]),
        simulated_time=float(f["time"][-1]),
        steps=int(data.meta.get("steps", 0)),
        wall_time=float(data.meta.get("wall_time", math.nan)),
    )


def _split(events: int, resting: int | None) -> str:
    if resting is None:
        return ""
    return f" ({events - resting} impacts, {resting} resting contacts)"


def summary_text(s: dict) -> str:
    """The summary as a few lines of text."""
    return (
        f"case: {s['case']}\n"
        f"simulated time: {s['simulated_time']:.6g} s in {s['steps']} steps "
        f"({s['wall_time']:.1f} s wall)\n"
        f"particles: {s['particles']}\n"
        f"bodies at the end: {s['bodies']}\n"
        f"agglomerates: {s['agglomerates']}\n"
        f"largest agglomerate: {s['largest_agglomerate']} particles\n"
        f"particle-particle collisions: {s['pair_collisions']}"
        f"{_split(s['pair_collisions'], s.get('pair_resting'))}\n"
        f"wall collisions: {s['wall_collisions']}"
        f"{_split(s['wall_collisions'], s.get('wall_resting'))}\n"
        f"merges: {s['merges']}\n"
    )

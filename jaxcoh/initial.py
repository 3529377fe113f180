"""Initial conditions on the host: sizes, non-overlapping placement, velocities.

Everything here is plain NumPy (no JAX), runs before anything is compiled and returns
arrays for :func:`jaxcoh.init_state`. Placement is fast for 1e5 particles:

* ``lattice``: a jittered lattice. The region is cut into cells of one largest
  diameter (plus a gap); each particle takes a distinct random cell and a random offset
  inside it that keeps it inside the cell. O(n), vectorised, overlap-free by
  construction; packing up to ~pi/4 (2-D) of the cell-limited maximum.
* ``random``: random sequential addition, largest first, against a cell grid of the
  accepted particles (a few microseconds per try); denser than the lattice for
  polydisperse sizes, slower (seconds for 1e5).

Both raise :class:`jaxcoh.ConfigError` naming the numbers when the particles do not
fit, instead of returning an overlapping state.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from jaxcoh.errors import ConfigError


# --------------------------------------------------------------------------- sizes
def monodisperse(n: int, diameter: float) -> np.ndarray:
    """``n`` radii (m) of equal spheres of ``diameter`` (m)."""
    _positive("diameter", diameter, "m")
    _count(n)
    return np.full(n, 0.5 * float(diameter))


def lognormal(
    n: int,
    median_diameter: float,
    sigma_g: float,
    rng: np.random.Generator | int = 0,
    d_min: float = 0.0,
    d_max: float = 0.0,
) -> np.ndarray:
    """``n`` radii (m) with log-normally distributed diameters.

    Args:
      n: number of particles.
      median_diameter: count median diameter (m).
      sigma_g: geometric standard deviation (-), >= 1 (1 is monodisperse).
      rng: a NumPy generator or a seed.
      d_min, d_max: clip the diameters to [d_min, d_max] (m); 0 leaves a side open.
    """
    _positive("median_diameter", median_diameter, "m")
    _count(n)
    if not (math.isfinite(sigma_g) and sigma_g >= 1.0):
        raise ConfigError(f"sigma_g={sigma_g!r}: must be >= 1 (-)")
    rng = np.random.default_rng(rng)
    d = float(median_diameter) * np.exp(math.log(sigma_g) * rng.standard_normal(n))
    lo = d_min if d_min > 0 else 0.0
    hi = d_max if d_max > 0 else np.inf
    if hi < lo:
        raise ConfigError(f"d_max={d_max!r} m is smaller than d_min={d_min!r} m")
    return 0.5 * np.clip(d, lo, hi)


# --------------------------------------------------------------------------- placement
def place(
    radius,
    box,
    rng: np.random.Generator | int = 0,
    method: str = "lattice",
    region=None,
    gap: float = 0.0,
) -> np.ndarray:
    """Non-overlapping centres (m) for spheres of ``radius`` inside ``box``.

    Args:
      radius: (n,) radii (m).
      box: box extents (m), one per dimension (2 or 3).
      rng: a NumPy generator or a seed.
      method: ``"lattice"`` (jittered lattice) or ``"random"`` (random sequential
        addition).
      region: ``(lo, hi)`` corners (m) of the sub-box to fill; default the whole box.
      gap: extra clearance (m) kept between surfaces and from the walls.

    Returns:
      (n, dim) positions; every sphere is inside the region and no two overlap.

    Raises:
      ConfigError: the particles do not fit (names n, the region and the packing).
    """
    r = np.asarray(radius, dtype=np.float64).reshape(-1)
    box = np.asarray(box, dtype=np.float64)
    rng = np.random.default_rng(rng)
    lo, hi = _region(box, region)
    if r.size == 0:
        return np.zeros((0, box.size))
    if np.any(~np.isfinite(r)) or np.any(r <= 0):
        i = int(np.argmax(~np.isfinite(r) | (r <= 0)))
        raise ConfigError(f"radius of particle {i} is {r[i]!r}; must be > 0 (m)")
    if method == "lattice":
        return _lattice(r, lo, hi, rng, gap)
    if method == "random":
        return _rsa(r, lo, hi, rng, gap)
    raise ConfigError(f"placement={method!r} is not one of ('lattice', 'random')")


def _region(box, region):
    if region is None:
        return np.zeros_like(box), box.copy()
    lo = np.asarray(region[0], dtype=np.float64)
    hi = np.asarray(region[1], dtype=np.float64)
    if lo.shape != box.shape or hi.shape != box.shape:
        raise ConfigError(
            f"region corners have shapes {lo.shape}, {hi.shape}; expected {box.shape}")
    if np.any(lo < 0) or np.any(hi > box * (1 + 1e-12)) or np.any(hi <= lo):
        raise ConfigError(
            f"region {lo.tolist()} .. {hi.tolist()} m must satisfy 0 <= lo < hi <= box "
            f"{box.tolist()} m")
    return lo, np.minimum(hi, box)


def _lattice(r, lo, hi, rng, gap):
    n, dim = r.size, lo.size
    cell = 2.0 * r.max() + gap
    size = hi - lo - gap
    shape = np.floor(size / cell).astype(np.int64)
    cells = int(np.prod(shape)) if np.all(shape > 0) else 0
    if cells < n:
        raise ConfigError(
            f"{n} particles of largest diameter {2 * r.max():.4g} m do not fit on a "
            f"lattice in the region {(hi - lo).tolist()} m ({cells} cells); enlarge "
            "the box or region, use fewer or smaller particles, or placement='random'")
    pick = rng.choice(cells, size=n, replace=False)
    idx = np.stack(np.unravel_index(pick, tuple(shape)), axis=-1).astype(np.float64)
    # Centre the lattice in the region; jitter each sphere inside its own cell.
    spare = size - shape * cell
    origin = lo + 0.5 * gap + 0.5 * spare
    free = (cell - 2.0 * r - gap)[:, None]  # room to move inside a cell
    offset = 0.5 * gap + r[:, None] + rng.uniform(0.0, 1.0, (n, dim)) * free
    return origin + idx * cell + offset


def _rsa(r, lo, hi, rng, gap, max_tries: int = 200):
    n, dim = r.size, lo.size
    order = np.argsort(-r, kind="stable")
    cell = 2.0 * r.max() + gap
    grid: dict[tuple, list[int]] = {}
    pos = np.zeros((n, dim))
    offsets = [tuple(o) for o in np.array(np.meshgrid(*[[-1, 0, 1]] * dim)).reshape(
        dim, -1).T]
    placed = 0
    for i in order:
        ri = r[i]
        a = lo + ri + 0.5 * gap
        b = hi - ri - 0.5 * gap
        if np.any(b < a):
            raise ConfigError(
                f"particle {int(i)} (diameter {2 * ri:.4g} m) does not fit in the "
                "region "
                f"{(hi - lo).tolist()} m")
        tries = rng.uniform(a, b, (max_tries, dim))
        for x in tries:
            key = tuple(np.floor(x / cell).astype(np.int64))
            ok = True
            for off in offsets:
                nbr = grid.get(tuple(k + o for k, o in zip(key, off, strict=True)))
                if nbr:
                    d = np.sqrt(((pos[nbr] - x) ** 2).sum(-1))
                    if np.any(d < r[nbr] + ri + gap):
                        ok = False
                        break
            if ok:
                pos[i] = x
                grid.setdefault(key, []).append(int(i))
                placed += 1
                break
        else:
            frac = packing_fraction(r[order[:placed]], hi - lo)
            raise ConfigError(
                f"random placement found no free spot for particle {placed + 1} of {n} "
                f"after {max_tries} tries (packing fraction so far {frac:.3f}); use a "
                "larger box or region, fewer particles, or placement='lattice'")
    return pos


def packing_fraction(radius, extent) -> float:
    """Solid fraction of spheres (3-D) or discs (2-D) in a box of ``extent`` (m)."""
    r = np.asarray(radius, dtype=np.float64)
    extent = np.asarray(extent, dtype=np.float64)
    if extent.size == 2:
        return float(np.pi * np.sum(r**2) / np.prod(extent))
    return float(4.0 / 3.0 * np.pi * np.sum(r**3) / np.prod(extent))


# --------------------------------------------------------------------------- velocities
def velocities(n: int, dim: int, mean=None, rms: float = 0.0,
               rng: np.random.Generator | int = 0) -> np.ndarray:
    """(n, dim) velocities (m/s): ``mean`` plus Gaussian fluctuations of ``rms``
    per component."""
    if not (math.isfinite(rms) and rms >= 0):
        raise ConfigError(f"velocity_rms={rms!r}: must be >= 0 (m/s)")
    rng = np.random.default_rng(rng)
    mean = np.zeros(dim) if mean is None else np.asarray(mean, dtype=np.float64)
    if mean.shape != (dim,):
        raise ConfigError(f"velocity_mean={mean.tolist()!r} must have {dim} components")
    v = np.broadcast_to(mean, (n, dim)).copy()
    if rms > 0:
        v += rms * rng.standard_normal((n, dim))
    return v


# --------------------------------------------------------------------------- from files
def from_arrays(position, radius, velocity=None) -> dict:
    """Validate user arrays' shapes; returns ``dict(position, radius, velocity)``."""
    pos = np.asarray(position, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ConfigError(f"position has shape {pos.shape}; expected (n, 2) or (n, 3)")
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (pos.shape[0],)).copy()
    vel = None if velocity is None else np.asarray(velocity, dtype=np.float64)
    if vel is not None and vel.shape != pos.shape:
        raise ConfigError(f"velocity has shape {vel.shape}; expected {pos.shape}")
    return dict(position=pos, radius=rad, velocity=vel)


def from_file(path) -> dict:
    """Particles from a file: a previous run (directory or ``run.npz``), an ``.npz``
    with ``position``, ``radius`` (and optionally ``velocity``) arrays, or a ``.csv``
    with a header naming columns ``x,y[,z],radius[,vx,vy[,vz]]`` (SI units).

    A previous run continues from its final state: its alive bodies (agglomerates
    included, with their radius and velocity).
    """
    path = Path(path)
    if path.is_dir():
        path = path / "run.npz"
    if not path.exists():
        raise ConfigError(f"particle file {str(path)!r} does not exist")
    if path.suffix == ".csv":
        return _from_csv(path)
    if path.suffix != ".npz":
        raise ConfigError(f"particle file {str(path)!r}: expected .npz, .csv or a run "
                          "directory")
    with np.load(path) as z:
        if "final/position" in z:  # a jaxcoh run
            alive = z["final/alive"]
            return from_arrays(z["final/position"][alive], z["final/radius"][alive],
                               z["final/velocity"][alive])
        missing = [k for k in ("position", "radius") if k not in z]
        if missing:
            raise ConfigError(f"particle file {str(path)!r} lacks arrays {missing}; it "
                              f"has {sorted(z.files)}")
        vel = z["velocity"] if "velocity" in z else None
        return from_arrays(z["position"], z["radius"], vel)


def _from_csv(path: Path) -> dict:
    with open(path) as fh:
        header = [h.strip() for h in fh.readline().split(",")]
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    cols = {h: data[:, k] for k, h in enumerate(header)}
    axes = ["x", "y", "z"] if "z" in cols else ["x", "y"]
    need = axes + ["radius"]
    missing = [c for c in need if c not in cols]
    if missing:
        raise ConfigError(f"{str(path)!r}: missing columns {missing}; header is "
                          f"{header}, expected x,y[,z],radius[,vx,vy[,vz]]")
    pos = np.stack([cols[a] for a in axes], axis=-1)
    vel = None
    vnames = ["v" + a for a in axes]
    if all(v in cols for v in vnames):
        vel = np.stack([cols[v] for v in vnames], axis=-1)
    return from_arrays(pos, cols["radius"], vel)


def _positive(name, value, unit):
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name}={value!r}: must be > 0 ({unit})")


def _count(n):
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ConfigError(f"n={n!r}: must be an integer >= 1")

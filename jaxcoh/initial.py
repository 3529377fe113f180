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

The checks of an initial condition live here too (:func:`validate_particles`, used by
:func:`jaxcoh.init_state`), with the one definition of a sphere inside the box
(:func:`outside_box`) that :func:`place` and :func:`jaxcoh.init_state` share: a
placement from :func:`place` is always one that :func:`jaxcoh.init_state` accepts.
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
        pos = _lattice(r, lo, hi, rng, gap)
    elif method == "random":
        pos = _rsa(r, lo, hi, rng, gap)
    else:
        raise ConfigError(f"placement={method!r} is not one of ('lattice', 'random')")
    _check_inside(pos, r, box)
    return pos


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
    try:
        pos = np.asarray(position, dtype=np.float64)
        rad = np.asarray(radius, dtype=np.float64)
        vel = None if velocity is None else np.asarray(velocity, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"particle arrays must hold numbers: {err}") from None
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ConfigError(f"position has shape {pos.shape}; expected (n, 2) or (n, 3)")
    if rad.ndim > 1 or (rad.ndim == 1 and rad.shape[0] not in (1, pos.shape[0])):
        raise ConfigError(f"radius has shape {rad.shape}; expected ({pos.shape[0]},) "
                          "or a single value")
    rad = np.broadcast_to(rad, (pos.shape[0],)).copy()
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
    import zipfile

    try:
        with np.load(path) as z:
            if "final/position" in z:  # a jaxcoh run
                alive = z["final/alive"]
                return from_arrays(z["final/position"][alive],
                                   z["final/radius"][alive], z["final/velocity"][alive])
            missing = [k for k in ("position", "radius") if k not in z]
            if missing:
                raise ConfigError(f"particle file {str(path)!r} lacks arrays {missing}; "
                                  f"it has {sorted(z.files)}")
            vel = z["velocity"] if "velocity" in z else None
            return from_arrays(z["position"], z["radius"], vel)
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as err:
        if isinstance(err, ConfigError):
            raise
        raise ConfigError(f"particle file {str(path)!r} is not a readable .npz: "
                          f"{err}") from None


def _from_csv(path: Path) -> dict:
    src = str(path)
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise ConfigError(f"particle file {src!r} is not a text (CSV) file") from None
    rows = [(k, line) for k, line in enumerate(lines, start=1) if line.strip()]
    if not rows:
        raise ConfigError(f"particle file {src!r} is empty; expected a header "
                          "x,y[,z],radius[,vx,vy[,vz]] and one row per particle")
    header = [h.strip() for h in rows[0][1].split(",")]
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise ConfigError(f"{src!r}: column {dup[0]!r} appears twice in the header "
                          f"{header}")
    axes = ["x", "y", "z"] if "z" in header else ["x", "y"]
    need = axes + ["radius"]
    missing = [c for c in need if c not in header]
    if missing:
        raise ConfigError(f"{src!r}: missing columns {missing}; header is "
                          f"{header}, expected x,y[,z],radius[,vx,vy[,vz]]")
    if len(rows) < 2:
        raise ConfigError(f"{src!r}: no particles after the header")
    data = np.zeros((len(rows) - 1, len(header)))
    for r, (lineno, line) in enumerate(rows[1:]):
        cells = [c.strip() for c in line.split(",")]
        if len(cells) != len(header):
            raise ConfigError(f"{src!r} line {lineno}: {len(cells)} values {line!r}; "
                              f"the header has {len(header)} columns {header}")
        for k, c in enumerate(cells):
            try:
                v = float(c)
            except ValueError:
                raise ConfigError(f"{src!r} line {lineno}, column {header[k]!r}: "
                                  f"{c!r} is not a number (SI units)") from None
            if not math.isfinite(v):
                raise ConfigError(f"{src!r} line {lineno}, column {header[k]!r}: "
                                  f"{c!r} is not finite")
            data[r, k] = v
    cols = {h: data[:, k] for k, h in enumerate(header)}
    pos = np.stack([cols[a] for a in axes], axis=-1)
    vel = None
    vnames = ["v" + a for a in axes]
    if all(v in cols for v in vnames):
        vel = np.stack([cols[v] for v in vnames], axis=-1)
    return from_arrays(pos, cols["radius"], vel)


# --------------------------------------------------------------------------- checks
#: Relative tolerance of a contact at the start: a sphere may reach past a wall, and two
#: spheres into each other, by this fraction of their radii (plus the rounding of the
#: centres' coordinates, see :func:`contact_slack`), so that spheres placed exactly in
#: contact (a sphere on the floor, a lattice at its densest) count as touching.
CONTACT_TOLERANCE = 1e-9


def contact_slack(radius, box) -> np.ndarray:
    """How far (m) a sphere of ``radius`` may reach past a wall or into another sphere
    and still count as touching: ``CONTACT_TOLERANCE`` of its radius plus the rounding
    of a coordinate of the size of the box (16 float64 ulps of the largest extent)."""
    scale = float(np.max(np.asarray(box, dtype=np.float64)))
    return CONTACT_TOLERANCE * np.asarray(radius, dtype=np.float64) + (
        16.0 * np.finfo(np.float64).eps * scale)


def outside_box(position, radius, box) -> np.ndarray:
    """Where a sphere leaves the box ``[0, box[k]]``: bool of shape (n, dim).

    The one definition of "inside" that :func:`place` and :func:`jaxcoh.init_state`
    share: sphere i is inside on axis k when ``r_i <= x_ik <= box_k - r_i`` within
    :func:`contact_slack`. A sphere touching a wall is inside.
    """
    pos = np.asarray(position, dtype=np.float64)
    r = np.asarray(radius, dtype=np.float64).reshape(-1, 1)
    box = np.asarray(box, dtype=np.float64)
    slack = contact_slack(r, box)
    return (pos - r < -slack) | (pos + r > box[None, :] + slack)


def _check_inside(pos, r, box):
    out = outside_box(pos, r, box)
    if out.any():
        i, k = (int(v) for v in np.argwhere(out)[0])
        raise ConfigError(
            f"particle {i} at position {pos[i].tolist()} with radius {float(r[i])!r} "
            f"lies outside the box [0, {float(box[k])!r}] on axis {k}")


def validate_particles(config, pos, rad, vel, spin, mass) -> None:
    """Host-side checks of an initial condition; raises :class:`ConfigError`.

    Every value finite, radii and masses > 0, every sphere fits in the box and lies
    inside it (:func:`outside_box`), no two overlap (beyond :func:`contact_slack`).
    """
    box = np.asarray(config.box, dtype=np.float64)
    for name, a in (("position", pos), ("radius", rad), ("velocity", vel),
                    ("spin", spin), ("mass", mass)):
        bad = ~np.isfinite(a)
        if bad.any():
            i = int(np.argwhere(bad)[0][0])
            raise ConfigError(
                f"{name} of particle {i} is not finite: {np.asarray(a[i]).tolist()!r}")
    if np.any(rad <= 0):
        i = int(np.argmax(rad <= 0))
        raise ConfigError(f"radius of particle {i} is {float(rad[i])!r}; must be > 0 (m)")
    if np.any(mass <= 0):
        i = int(np.argmax(mass <= 0))
        raise ConfigError(f"mass of particle {i} is {float(mass[i])!r}; must be > 0 (kg)")
    too_big = 2 * rad[:, None] > box[None, :]
    if too_big.any():
        i, k = (int(v) for v in np.argwhere(too_big)[0])
        raise ConfigError(
            f"particle {i} (radius {float(rad[i])!r} m) does not fit in the box: "
            f"Config.box[{k}]={float(box[k])!r} m < its diameter"
        )
    _check_inside(pos, rad, box)
    i, j, gap = _worst_overlap(pos, rad)
    if i >= 0 and gap < -(contact_slack(rad[i], box) + contact_slack(rad[j], box)):
        raise ConfigError(
            f"particles {i} and {j} overlap at the start by {float(-gap)!r} m "
            f"(centres {pos[i].tolist()} and {pos[j].tolist()}, radii {float(rad[i])!r}, "
            f"{float(rad[j])!r}); place them at least r_i + r_j apart"
        )


def sphere_mass(radius, density):
    """Mass of a solid sphere (kg)."""
    return (4.0 / 3.0) * math.pi * density * radius**3


def host_particles(config, density, position, radius, velocity=None, spin=None,
                   mass=None, check: bool = True) -> dict:
    """The float64 host arrays of an initial condition, checked (no JAX).

    What :func:`jaxcoh.init_state` builds its state from; callable before JAX is
    imported, so that bad input is reported at once.

    Args:
      config: static settings (dim, box, capacity).
      density: particle density (kg/m^3) of the default masses.
      position, radius, velocity, spin, mass: as :func:`jaxcoh.init_state`.
      check: validate (:func:`validate_particles`).

    Returns:
      ``dict(position, radius, velocity, spin, mass)`` of the n given particles.

    Raises:
      ConfigError: naming the offending particle and value.
    """
    pos = np.asarray(position, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != config.dim:
        raise ConfigError(
            f"position has shape {pos.shape}; expected (n, {config.dim}) for dim="
            f"{config.dim}"
        )
    n = pos.shape[0]
    if n > config.capacity:
        raise ConfigError(
            f"{n} particles exceed Config.capacity={config.capacity}; raise capacity"
        )
    rad = np.asarray(radius, dtype=np.float64)
    if rad.ndim > 1 or (rad.ndim == 1 and rad.shape[0] not in (1, n)):
        raise ConfigError(f"radius has shape {rad.shape}; expected ({n},) or a scalar")
    rad = np.broadcast_to(rad, (n,)).copy()
    vel = np.zeros((n, config.dim)) if velocity is None else np.asarray(velocity, float)
    spn = np.zeros((n, config.spin_dim)) if spin is None else np.asarray(spin, float)
    if vel.shape != (n, config.dim):
        raise ConfigError(f"velocity has shape {vel.shape}; expected {(n, config.dim)}")
    if spn.shape != (n, config.spin_dim):
        raise ConfigError(f"spin has shape {spn.shape}; expected {(n, config.spin_dim)}")
    rho = float(np.asarray(density))
    if mass is None:
        ms = sphere_mass(rad, rho)
    else:
        ms = np.asarray(mass, dtype=np.float64)
        if ms.ndim > 1 or (ms.ndim == 1 and ms.shape[0] not in (1, n)):
            raise ConfigError(f"mass has shape {ms.shape}; expected ({n},) or a scalar")
        ms = np.broadcast_to(ms, (n,)).copy()
    if check:
        validate_particles(config, pos, rad, vel, spn, ms)
    return dict(position=pos, radius=rad, velocity=vel, spin=spn, mass=ms)


def _worst_overlap(pos, rad):
    """(i, j, gap) of the pair with the smallest surface gap among the pairs closer
    than 2 r_max (only they can overlap); (-1, -1, inf) when there is none.

    Above 2000 bodies the pairs come from scipy's k-d tree (``query_pairs``, compiled
    code; scipy is a dependency of jax's own). The cell-grid loop in Python it
    replaces took ~100 us a body: 11 s for 1e5 bodies, 100 s for 1e6."""
    n = len(pos)
    if n < 2:
        return -1, -1, np.inf
    if n <= 2000:
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        gap = d - rad[:, None] - rad[None]
        np.fill_diagonal(gap, np.inf)
        k = int(np.argmin(gap))
        i, j = divmod(k, n)
        return i, j, float(gap[i, j])
    from scipy.spatial import cKDTree

    pairs = cKDTree(pos).query_pairs(2.0 * float(rad.max()), output_type="ndarray")
    if not len(pairs):
        return -1, -1, np.inf
    i, j = pairs[:, 0], pairs[:, 1]
    gap = np.linalg.norm(pos[i] - pos[j], axis=-1) - rad[i] - rad[j]
    k = int(np.argmin(gap))
    return int(i[k]), int(j[k]), float(gap[k])


def _positive(name, value, unit):
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name}={value!r}: must be > 0 ({unit})")


def _count(n):
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ConfigError(f"n={n!r}: must be an integer >= 1")

"""ParticleState: the pytree of per-slot arrays that the step advances."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxcoh.config import Config
from jaxcoh.errors import ConfigError
from jaxcoh.params import Params


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ParticleState:
    """State of every slot (fixed capacity; dead slots are masked by ``alive``).

    Attributes:
      position: centres (m), shape (capacity, dim).
      velocity: velocities (m/s), shape (capacity, dim).
      spin: angular velocities (rad/s), shape (capacity, 1) in 2-D (about z) or
        (capacity, 3) in 3-D.
      radius: radii (m), shape (capacity,). Agglomerates are spheres of this radius.
      mass: masses (kg), shape (capacity,).
      alive: bool mask, shape (capacity,); dead slots take part in nothing.
      n_primary: primary particles in each slot (int32), shape (capacity,).
      time: simulated time (s), scalar.
      key: PRNG key (``jax.random.key_data`` form, uint32[2]) for Brownian forcing.
    """

    position: jax.Array
    velocity: jax.Array
    spin: jax.Array
    radius: jax.Array
    mass: jax.Array
    alive: jax.Array
    n_primary: jax.Array
    time: jax.Array
    key: jax.Array

    @property
    def n_alive(self) -> jax.Array:
        return jnp.sum(self.alive)

    def replace(self, **changes) -> ParticleState:
        return dataclasses.replace(self, **changes)


def sphere_mass(radius, density):
    """Mass of a solid sphere (kg)."""
    return (4.0 / 3.0) * math.pi * density * radius**3


def init_state(
    config: Config,
    params: Params,
    position,
    radius,
    velocity=None,
    spin=None,
    mass=None,
    seed: int = 0,
    check: bool = True,
    dtype=None,
) -> ParticleState:
    """Build a validated state; slots beyond the given particles are dead.

    Runs on the host, before anything is compiled. Masses default to solid spheres of
    ``params.particle_density``.

    Args:
      config: static settings (dim, box, capacity).
      params: physical parameters (density for the default masses).
      position: (n, dim) centres (m), n <= capacity.
      radius: (n,) radii (m), or a scalar for all.
      velocity: (n, dim) initial velocities (m/s); default zero.
      spin: (n, 1) in 2-D or (n, 3) in 3-D (rad/s); default zero.
      mass: (n,) masses (kg); default solid spheres.
      seed: seed of the PRNG key carried in the state.
      check: validate (radius > 0, inside the box, no overlap, finite, shapes).
      dtype: floating dtype (default: JAX's default float).

    Raises:
      ConfigError: naming the offending particle and value.
    """
    dtype = dtype or jnp.result_type(float)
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
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,)).copy()
    vel = np.zeros((n, config.dim)) if velocity is None else np.asarray(velocity, float)
    spn = np.zeros((n, config.spin_dim)) if spin is None else np.asarray(spin, float)
    if vel.shape != (n, config.dim):
        raise ConfigError(f"velocity has shape {vel.shape}; expected {(n, config.dim)}")
    if spn.shape != (n, config.spin_dim):
        raise ConfigError(f"spin has shape {spn.shape}; expected {(n, config.spin_dim)}")
    rho = float(np.asarray(params.particle_density))
    ms = sphere_mass(rad, rho) if mass is None else np.broadcast_to(mass, (n,)).copy()
    if check:
        validate_particles(config, pos, rad, vel, spn, ms)

    cap = config.capacity

    def pad(a, fill=0.0):
        out = np.full((cap,) + a.shape[1:], fill, dtype=np.float64)
        out[:n] = a
        return out

    # Dead slots: unit radius/mass (safe divisions), parked at the box centre.
    centre = np.asarray(config.box) / 2.0
    pos_p = pad(pos)
    pos_p[n:] = centre
    alive = np.zeros(cap, bool)
    alive[:n] = True
    return ParticleState(
        position=jnp.asarray(pos_p, dtype),
        velocity=jnp.asarray(pad(vel), dtype),
        spin=jnp.asarray(pad(spn), dtype),
        radius=jnp.asarray(pad(rad, rad.min() if n else 1.0), dtype),
        mass=jnp.asarray(pad(ms, ms.min() if n else 1.0), dtype),
        alive=jnp.asarray(alive),
        n_primary=jnp.asarray(alive.astype(np.int32)),
        time=jnp.asarray(0.0, dtype),
        key=jax.random.key_data(jax.random.PRNGKey(seed)),
    )


def validate_particles(config: Config, pos, rad, vel, spin, mass) -> None:
    """Host-side checks of an initial condition; raises :class:`ConfigError`."""
    box = np.asarray(config.box)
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
    lo = pos - rad[:, None]
    hi = pos + rad[:, None]
    out = (lo < 0) | (hi > box[None, :])
    if out.any():
        i, k = (int(v) for v in np.argwhere(out)[0])
        raise ConfigError(
            f"particle {i} at position {pos[i].tolist()} with radius {float(rad[i])!r} "
            f"lies outside the box [0, {float(box[k])!r}] on axis {k}"
        )
    i, j, gap = _worst_overlap(pos, rad)
    if i >= 0 and gap < -1e-9 * (rad[i] + rad[j]):
        raise ConfigError(
            f"particles {i} and {j} overlap at the start by {float(-gap)!r} m "
            f"(centres {pos[i].tolist()} and {pos[j].tolist()}, radii {float(rad[i])!r}, "
            f"{float(rad[j])!r}); place them at least r_i + r_j apart"
        )


def _worst_overlap(pos, rad):
    """(i, j, gap) of the pair with the smallest surface gap, via a grid (fast)."""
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
    # Cell grid: bucket centres by cells of size 2 r_max; compare neighbouring cells.
    cell = 2 * rad.max()
    keys = np.floor(pos / cell).astype(np.int64)
    order = np.lexsort(keys.T[::-1])
    best = (-1, -1, np.inf)
    buckets: dict[tuple, list[int]] = {}
    for idx in order:
        buckets.setdefault(tuple(keys[idx]), []).append(int(idx))
    dim = pos.shape[1]
    offsets = np.array(np.meshgrid(*[[-1, 0, 1]] * dim)).reshape(dim, -1).T
    for key, members in buckets.items():
        a = np.asarray(members)
        others = []
        for off in offsets:
            nb = buckets.get(tuple(np.asarray(key) + off))
            if nb is not None:
                others.extend(nb)
        b = np.asarray(others)
        d = np.linalg.norm(pos[a][:, None] - pos[b][None], axis=-1)
        gap = d - rad[a][:, None] - rad[b][None]
        gap[a[:, None] == b[None]] = np.inf
        k = int(np.argmin(gap))
        ii, jj = divmod(k, len(b))
        if gap[ii, jj] < best[2]:
            best = (int(a[ii]), int(b[jj]), float(gap[ii, jj]))
    return best

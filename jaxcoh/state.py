"""ParticleState: the pytree of per-slot arrays that the step advances."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxcoh.config import Config
from jaxcoh.initial import (  # noqa: F401 (re-exported: the host checks live there)
    _worst_overlap,
    host_particles,
    outside_box,
    sphere_mass,
    validate_particles,
)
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
    host = host_particles(config, params.particle_density, position, radius,
                          velocity=velocity, spin=spin, mass=mass, check=check)
    pos, rad, ms = host["position"], host["radius"], host["mass"]
    vel, spn = host["velocity"], host["spin"]
    n = pos.shape[0]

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

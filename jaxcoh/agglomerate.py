"""Agglomeration: merging a sticking pair into one slot (docs/physics.md 5, 6).

The criterion itself (``kh_impulse`` or ``zhou_li``, never both) is
:mod:`jaxcoh.cohesion`; this module builds the merged body. Mass,
momentum, centre of mass and angular momentum about the new centre of mass are
conserved; the size is volume-conserving (compact sphere) or, with
``Config.porous_merge``, the envelope of the solid mass at ``Params.porosity``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxcoh import cohesion, contact
from jaxcoh.config import Config
from jaxcoh.params import Params


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Merged:
    position: jax.Array
    velocity: jax.Array
    spin: jax.Array
    mass: jax.Array
    radius: jax.Array


def merged_radius(config: Config, params: Params, m1, m2, r1, r2):
    """Radius of the merged sphere (m)."""
    if config.porous_merge:
        solid = (m1 + m2) / params.particle_density
        envelope = solid / (1.0 - params.porosity)
        return (3.0 * envelope / (4.0 * math.pi)) ** (1.0 / 3.0)
    return (r1**3 + r2**3) ** (1.0 / 3.0)


def merge_pair(config: Config, params: Params, x1, v1, w1, m1, r1, x2, v2, w2, m2, r2):
    """The body that pair (1, 2) becomes (arrays of pairs, shapes (k, dim) / (k,))."""
    m = m1 + m2
    f1 = (m1 / m)[:, None]
    f2 = (m2 / m)[:, None]
    x = f1 * x1 + f2 * x2
    v = f1 * v1 + f2 * v2
    ang = (
        contact.inertia(m1, r1)[:, None] * w1
        + contact.inertia(m2, r2)[:, None] * w2
        + contact.cross_nj(x1 - x, m1[:, None] * (v1 - v))
        + contact.cross_nj(x2 - x, m2[:, None] * (v2 - v))
    )
    r = merged_radius(config, params, m1, m2, r1, r2)
    w = ang / contact.inertia(m, r)[:, None]
    return Merged(position=x, velocity=v, spin=w, mass=m, radius=r)


def critical_velocity(config: Config, params: Params, m1, m2, r1, r2) -> float:
    """Approach speed below which a head-on pair sticks (docs/physics.md 11), host-side.

    From the cohesion law ``config`` selects (:mod:`jaxcoh.cohesion`): for
    ``kh_impulse`` v_crit = (C / (e m*))^(5/6) with J_c = C v^(-1/5); for ``zhou_li``
    beta(v_crit) = 1, beta ~ v^(-6/5).
    """
    law = cohesion.resolve(config)
    return float(law.critical_velocity(params, jnp.asarray(m1), jnp.asarray(m2),
                                       jnp.asarray(r1), jnp.asarray(r2)))


def size_distribution(state, bins=None):
    """(n_primary values, counts) of the alive agglomerates (host)."""
    alive = np.asarray(state.alive)
    n = np.asarray(state.n_primary)[alive]
    values, counts = np.unique(n, return_counts=True)
    return values, counts

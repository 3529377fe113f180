"""Hard-sphere impulses with friction and cohesion (docs/physics.md 1, 3, 4, 5).

Conventions (docs/physics.md 1): ``n`` points from particle 1 to particle 2 (for a wall:
from the particle towards the wall), ``G = v1 - v2``, ``v_n = n . G > 0`` on approach,
``J`` is the impulse on particle 1 (particle 2 receives ``-J``). Spin updates are
``w1 += (r1/I1) n x J`` and ``w2 += (r2/I2) n x J`` with ``I = 2/5 m r^2``.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxcoh import cohesion
from jaxcoh.config import Config
from jaxcoh.params import Params

HERTZ_TIME = cohesion.HERTZ_TIME
SEED_CONSTANT = cohesion.SEED_CONSTANT


def safe_norm(x, axis=-1, keepdims=False):
    """|x| with a zero (not NaN) gradient at x = 0 (double-where)."""
    s = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    ok = s > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, s, 1.0)), 0.0)


def cross_wn(w, n):
    """w x n for spin w ((..., 1) in 2-D about z, (..., 3) in 3-D) and vector n."""
    if n.shape[-1] == 2:
        wz = w[..., 0:1]
        return jnp.concatenate([-wz * n[..., 1:2], wz * n[..., 0:1]], axis=-1)
    return jnp.cross(w, n)


def cross_nj(n, j):
    """n x J as a spin-shaped vector ((..., 1) in 2-D, (..., 3) in 3-D)."""
    if n.shape[-1] == 2:
        return (n[..., 0] * j[..., 1] - n[..., 1] * j[..., 0])[..., None]
    return jnp.cross(n, j)


def inertia(mass, radius):
    """Moment of inertia of a solid sphere, 2/5 m r^2."""
    return 0.4 * mass * radius**2


def reduced(a, b):
    """a b / (a + b)."""
    return a * b / (a + b)


# The cohesion functions of a Config, kept as thin wrappers over the law objects of
# :mod:`jaxcoh.cohesion` (where the physics lives).
def log_cohesive_impulse(config: Config, params: Params, m1, m2, r1, r2, v_n):
    """ln J_c (N s) of the K&H impulse (consistent or seed-literal) of ``config``."""
    literal = config.cohesion == "seed_literal"
    law = cohesion.KosinskiHoffmann(v_min=config.v_min, literal=literal)
    return law.log_impulse(params, m1, m2, r1, r2, v_n)


def cohesive_impulse(config: Config, params: Params, m1, m2, r1, r2, v_n):
    """J_c (N s) of the law ``config`` selects, zero when cohesion is off or A = 0."""
    return cohesion.resolve(config).cohesive_impulse(params, m1, m2, r1, r2, v_n)


def stick_margin(config: Config, params: Params, m1, m2, r1, r2, v_n):
    """Log margin of the agglomeration criterion of ``config`` (see
    :meth:`jaxcoh.cohesion.CohesionLaw.stick_margin`); -inf when it never sticks."""
    return cohesion.resolve(config).stick_margin(params, m1, m2, r1, r2, v_n)


relaxed_stick = cohesion.relaxed_stick


def stick_or_slide(g_ct, m_eff, bound):
    """Tangential impulse that stops the contact-point slip G_ct, or slides.

    docs/physics.md 3: the sticking impulse -(2/7) m* G_ct applies when
    (2/7) m* |G_ct| <= ``bound`` (f times the normal load); otherwise the contact
    slides with -bound t, t = G_ct / |G_ct| (zero slip: zero impulse, double-where).
    """
    slip = safe_norm(g_ct)
    stick = (2.0 / 7.0) * m_eff * slip <= bound
    t = g_ct / jnp.where(slip > 0, slip, 1.0)[..., None]
    return jnp.where(stick[..., None], -(2.0 / 7.0) * m_eff[..., None] * g_ct,
                     -bound[..., None] * t)


def impulse(n, g_c, v_n, m_eff, e, f, j_c, net_load: bool = False):
    """Impulse J on particle 1 of a colliding pair (or a particle at a wall).

    docs/physics.md 3 and 4.1: J = (J_c - (1+e) m* v_n) n + J_t, with the sticking
    tangential impulse -(2/7) m* G_ct when (2/7) m* |G_ct| <= f P, else the sliding
    one -f P t (:func:`stick_or_slide`). P = (1+e) m* v_n + J_c (the paper's
    convention) or, with ``net_load``, max((1+e) m* v_n - J_c, 0).

    Args:
      n: unit normal from 1 to 2 (..., dim).
      g_c: contact-point relative velocity G_c = G + r1 w1 x n + r2 w2 x n.
      v_n: approach speed n . G (> 0 approaching).
      m_eff: reduced mass (m for a wall).
      e, f: restitution and friction. j_c: cohesive impulse (>= 0).
    """
    p_rest = (1.0 + e) * m_eff * v_n
    load = jnp.maximum(p_rest - j_c, 0.0) if net_load else p_rest + j_c
    g_ct = g_c - jnp.sum(g_c * n, axis=-1, keepdims=True) * n
    j_t = stick_or_slide(g_ct, m_eff, f * load)
    return (j_c - p_rest)[..., None] * n + j_t

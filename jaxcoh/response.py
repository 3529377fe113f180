"""Response: impulses at accepted events and the bodies they leave (docs/physics.md 3-6).

Pure functions of the two bodies at impact (their positions, velocities and spins at
the time of impact, so the normal is the one at contact, docs/physics.md 9):

* :func:`pair` -- hard-sphere impulse with stick/slide friction
  (:func:`jaxcoh.contact.impulse`) and the cohesion law's impulse and stick decision;
  a resting contact (approach slower than the resting-speed scale) is plastic and the
  pair shares the acceleration that presses it together;
* :func:`merged` -- the agglomerate a sticking pair becomes (mass, momentum, centre of
  mass and angular momentum conserved) with its fluid coefficients;
* :func:`wall` -- the same at a wall (no cohesion unless ``Config.wall_cohesion``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxcoh import agglomerate, cohesion, contact, fluid

#: A wall is a body of this many times the particle's mass and radius (so
#: m* = m and R* = r to round-off) when a cohesion law acts at walls.
WALL_SCALE = 1e12


def _dot(a, b):
    return jnp.sum(a * b, axis=-1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PairOutcome:
    """What an event does to the two bodies of each pair (arrays over pairs)."""

    vi: jax.Array
    vj: jax.Array
    wi: jax.Array
    wj: jax.Array
    ai: jax.Array
    aj: jax.Array
    j_c: jax.Array  # the law's cohesive impulse (observable), N s
    stick: jax.Array  # the hard stick decision
    soft: jax.Array  # the relaxed stick probability
    resting: jax.Array


def pair(law: cohesion.CohesionLaw, params, xi, vi, wi, mi, ri, ai, xj, vj, wj, mj, rj,
         aj, v_rest, persisting, net_load: bool = False) -> PairOutcome:
    """Collision of pairs at impact (docs/physics.md 3, 4).

    Args:
      law: the cohesion law. params: the parameters.
      xi, vi, wi, mi, ri, ai: body i at impact (position, velocity, spin, mass,
        radius, flight acceleration); likewise for j.
      v_rest: the pair's resting-speed scale (sum of the two bodies').
      persisting: the pair was in contact at the step start (its gap within
        :data:`jaxcoh.resting.CONTACT_GAP` of r_i + r_j); only such a contact can
        be resting, so an impact of bodies that were apart is never one.
      net_load: Coulomb bound on the net instead of the compressive normal load.
    """
    d = xj - xi
    dist = contact.safe_norm(d)
    n = d / jnp.where(dist > 0, dist, 1.0)[:, None]
    g = vi - vj
    v_n = jnp.maximum(_dot(n, g), 0.0)
    resting = (v_n <= v_rest) & persisting
    e = jnp.where(resting, 0.0, params.restitution)
    m_eff = contact.reduced(mi, mj)
    j_c = law.cohesive_impulse(params, mi, mj, ri, rj, v_n)
    margin = law.stick_margin(params, mi, mj, ri, rj, v_n)
    applied = law.applied_impulse(params, mi, mj, ri, rj, v_n, e, j_c)
    g_c = g + ri[:, None] * contact.cross_wn(wi, n) + rj[:, None] * contact.cross_wn(
        wj, n)
    j = contact.impulse(n, g_c, v_n, m_eff, e, params.friction, applied, net_load)
    nxj = contact.cross_nj(n, j)
    # A resting contact: the pair carries the relative acceleration pressing it on.
    ain, ajn = _dot(n, ai), _dot(n, aj)
    shared = (mi * ain + mj * ajn) / (mi + mj)
    carry = (resting & (ain > ajn))[:, None]
    return PairOutcome(
        vi=vi + j / mi[:, None],
        vj=vj - j / mj[:, None],
        wi=wi + (ri / contact.inertia(mi, ri))[:, None] * nxj,
        wj=wj + (rj / contact.inertia(mj, rj))[:, None] * nxj,
        ai=jnp.where(carry, ai + (shared - ain)[:, None] * n, ai),
        aj=jnp.where(carry, aj + (shared - ajn)[:, None] * n, aj),
        j_c=j_c, stick=law.sticks(margin), soft=cohesion.relaxed_stick(params, margin),
        resting=resting,
    )


def merged(config, params, xi, vi, wi, mi, ri, xj, vj, wj, mj, rj, t):
    """The agglomerates that pairs become, with their fluid coefficients at time t.

    Returns (merged bodies, drag rate, flight acceleration) (docs/physics.md 6).
    """
    mg = agglomerate.merge_pair(config, params, xi, vi, wi, mi, ri, xj, vj, wj, mj, rj)
    lam, acc = fluid.coefficients(config, params, mg.position, mg.velocity, mg.radius,
                                  mg.mass, t)
    return mg, lam, acc


def wall_normal(which, dim: int, dtype):
    """Outward unit normal of wall ``which`` (= 2 axis + side; side 1 is upper)."""
    axis = which // 2
    side = which % 2
    return jax.nn.one_hot(axis, dim, dtype=dtype) * jnp.where(side == 1, 1.0,
                                                               -1.0)[:, None]


def resting_wall(params, v_n, acc_n, v_rest, persisting, t_left):
    """Whether wall contacts are resting (plastic), not impacts (docs/physics.md 7.5).

    A contact is resting when its approach ``v_n`` is slower than the resting-speed
    scale ``v_rest`` and either it persists from the step start (``persisting``) or
    its whole bounce series would end within the step: under the acceleration
    ``acc_n`` pressing it on, the bounces after an impact at ``v_n`` last
    2 e v_n / ((1 - e) a_n) in all (drag only shortens them), and resting now leaves
    the body where it would be at the step end, at rest on the wall. So an impact of
    a body that arrives from afar keeps its rebound whatever dt is.
    """
    e = params.restitution
    zeno = 2.0 * e * v_n <= (1.0 - e) * jnp.maximum(acc_n, 0.0) * t_left
    return (v_n <= v_rest) & (persisting | zeno)


def wall(law: cohesion.CohesionLaw | None, params, normal, vel, w, mass, radius, acc,
         v_rest, persisting, t_left):
    """Impulse of bodies at walls, their new velocity, spin and acceleration.

    With a cohesion ``law`` (``Config.wall_cohesion``) the wall is a sphere of
    :data:`WALL_SCALE` times the body's mass and radius (m* = m, R* = r); a body
    the law sticks loses its normal velocity (J_c caps at e m v_n) and rests there.
    ``persisting`` (the body touched that wall at the step start) and ``t_left``
    (the step time left after the impact) decide resting (:func:`resting_wall`).
    Returns (impulse on the body, new velocity, new spin, new acceleration, resting,
    the law's cohesive impulse J_c).
    """
    v_n = jnp.maximum(_dot(normal, vel), 0.0)
    acc_n = _dot(normal, acc)
    resting = resting_wall(params, v_n, acc_n, v_rest, persisting, t_left)
    e = jnp.where(resting, 0.0, params.restitution)
    applied = jnp.zeros_like(v_n)
    j_c = jnp.zeros_like(v_n)
    stuck = jnp.zeros_like(resting)
    if law is not None:
        mw, rw = mass * WALL_SCALE, radius * WALL_SCALE
        j_c = law.cohesive_impulse(params, mass, mw, radius, rw, v_n)
        applied = law.applied_impulse(params, mass, mw, radius, rw, v_n, e, j_c)
        stuck = law.sticks(law.stick_margin(params, mass, mw, radius, rw, v_n))
        applied = jnp.where(stuck, e * mass * v_n, applied)
    g_c = vel + radius[:, None] * contact.cross_wn(w, normal)
    j = contact.impulse(normal, g_c, v_n, mass, e, params.friction, applied)
    new_v = vel + j / mass[:, None]
    # A stuck body keeps no normal velocity, exactly (no zero-time events follow):
    # the wall normal is an axis, so the component is set, not subtracted (a
    # subtraction left round-off of either sign, depending on XLA's fusion).
    new_v = jnp.where(stuck[:, None] & (normal != 0), 0.0, new_v)
    new_w = w + (radius / contact.inertia(mass, radius))[:, None] * contact.cross_nj(
        normal, j)
    # A resting or stuck contact carries the acceleration that presses the body on.
    carry = ((resting | stuck) & (acc_n > 0))[:, None]
    new_acc = jnp.where(carry, acc - acc_n[:, None] * normal, acc)
    return j, new_v, new_w, new_acc, resting, j_c

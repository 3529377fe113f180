"""Hard-sphere impulses with friction and cohesion (PHYSICS.md 1, 3, 4, 5).

Conventions (PHYSICS.md 1): ``n`` points from particle 1 to particle 2 (for a wall:
from the particle towards the wall), ``G = v1 - v2``, ``v_n = n . G > 0`` on approach,
``J`` is the impulse on particle 1 (particle 2 receives ``-J``). Spin updates are
``w1 += (r1/I1) n x J`` and ``w2 += (r2/I2) n x J`` with ``I = 2/5 m r^2``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxcoh.config import Config
from jaxcoh.params import Params

#: Hertz contact-time constant: t_c = HERTZ_TIME (m*^2 / (R* E*^2 v))^(1/5).
#: 2 * (2/5) B(2/5, 1/2) (15/16)^(2/5) = 2.8683 (PHYSICS.md 4.2, 10.11).
HERTZ_TIME = (
    2.0 * 0.4 * math.gamma(0.4) * math.gamma(0.5) / math.gamma(0.9) * (15.0 / 16.0) ** 0.4
)
#: The seed paper's literal constant in S10 (= 2.868 / 12 rounded).
SEED_CONSTANT = 0.238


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


def _log_hertz_time(m_eff, r_eff, e_star, v_n):
    """ln t_c, computed in logs so micron-scale m*^2 / E*^2 never underflows."""
    return math.log(HERTZ_TIME) + 0.2 * (
        2.0 * jnp.log(m_eff) - jnp.log(r_eff) - 2.0 * jnp.log(e_star) - jnp.log(v_n)
    )


def log_cohesive_impulse(config: Config, params: Params, m1, m2, r1, r2, v_n):
    """ln J_c (N s) of a pair at approach speed v_n (PHYSICS.md 4.2).

    ``consistent``: J_c = A R* / (6 D_c^2) * 2.868 (m*^2 / (R* E*^2 v_n))^(1/5).
    ``seed_literal``: J_c = 0.238 (m^2 / (E*^2 v_n))^(1/5) A r^(4/5) / D_c^2 with the
    pair means of m and r standing for the paper's single-particle m and r.
    v_n is floored at ``config.v_min`` (J_c ~ v_n^(-1/5) is singular at 0).
    """
    v = jnp.maximum(v_n, config.v_min)
    e_star = params.effective_modulus
    # ln(A / D_c^2) from the ratio itself: (A, D_c) -> (4A, 2D_c) is then bit-exact.
    log_a_over_d2 = jnp.log(params.hamaker / params.contact_distance**2)
    if config.cohesion == "seed_literal":
        m = 0.5 * (m1 + m2)
        r = 0.5 * (r1 + r2)
        return (
            math.log(SEED_CONSTANT)
            + 0.2 * (2.0 * jnp.log(m) - 2.0 * jnp.log(e_star) - jnp.log(v))
            + log_a_over_d2
            + 0.8 * jnp.log(r)
        )
    m_eff = reduced(m1, m2)
    r_eff = reduced(r1, r2)
    log_force = log_a_over_d2 + jnp.log(r_eff) - math.log(6.0)
    return log_force + _log_hertz_time(m_eff, r_eff, e_star, v)


def cohesive_impulse(config: Config, params: Params, m1, m2, r1, r2, v_n):
    """J_c (N s), zero when cohesion is off or A = 0."""
    if config.cohesion == "none":
        return jnp.zeros_like(v_n)
    has = params.hamaker > 0
    safe = params.replace(hamaker=jnp.where(has, params.hamaker, 1.0))
    return jnp.where(has, jnp.exp(log_cohesive_impulse(config, safe, m1, m2, r1, r2,
                                                        v_n)), 0.0)


def log_zhou_li_beta(config: Config, params: Params, m1, m2, r1, r2, v_n):
    """ln beta, beta = F_c / F_coll (PHYSICS.md 5).

    F_c = A R* / (6 delta^2) with delta = D_c; F_coll is the Hertz peak force
    K^(2/5) (5 m* v^2 / 4)^(3/5), K = (4/3) E* sqrt(R*).
    """
    v = jnp.maximum(v_n, config.v_min)
    m_eff = reduced(m1, m2)
    r_eff = reduced(r1, r2)
    log_fc = (jnp.log(params.hamaker / params.contact_distance**2)
              + jnp.log(r_eff) - math.log(6.0))
    log_k = math.log(4.0 / 3.0) + jnp.log(params.effective_modulus) + 0.5 * jnp.log(r_eff)
    log_fmax = 0.4 * log_k + 0.6 * (math.log(1.25) + jnp.log(m_eff) + 2.0 * jnp.log(v))
    return log_fc - log_fmax


def stick_margin(config: Config, params: Params, m1, m2, r1, r2, v_n):
    """Log margin of the agglomeration criterion; the pair sticks when it is > 0.

    ``kh_impulse``: ln(J_c / (e m* v_n)) (J_c >= e m* v_n: the normal relative velocity
    after the impulses is not separating). ``zhou_li``: ln beta. ``none``: -inf.
    """
    if config.criterion == "none" or config.cohesion == "none":
        return jnp.full_like(v_n, -jnp.inf)
    has = params.hamaker > 0
    safe = params.replace(hamaker=jnp.where(has, params.hamaker, 1.0))
    if config.criterion == "zhou_li":
        margin = log_zhou_li_beta(config, safe, m1, m2, r1, r2, v_n)
    else:
        v = jnp.maximum(v_n, config.v_min)
        e = jnp.maximum(params.restitution, 1e-12)
        log_jc = log_cohesive_impulse(config, safe, m1, m2, r1, r2, v_n)
        margin = log_jc - jnp.log(e * reduced(m1, m2) * v)
    return jnp.where(has, margin, -jnp.inf)


def relaxed_stick(params: Params, margin):
    """Sigmoid of the stick margin: the differentiable (soft) stick probability."""
    return jax.nn.sigmoid(margin / params.stick_temperature)


def impulse(n, g_c, v_n, m_eff, e, f, j_c, net_load: bool = False):
    """Impulse J on particle 1 of a colliding pair (or a particle at a wall).

    PHYSICS.md 3 and 4.1: J = (J_c - (1+e) m* v_n) n + J_t, with the sticking
    tangential impulse -(2/7) m* G_ct when (2/7) m* |G_ct| <= f P, else the sliding
    one -f P t. P = (1+e) m* v_n + J_c (the paper's convention) or, with
    ``net_load``, max((1+e) m* v_n - J_c, 0).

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
    slip = safe_norm(g_ct)
    stick = (2.0 / 7.0) * m_eff * slip <= f * load
    t = g_ct / jnp.where(slip > 0, slip, 1.0)[..., None]
    j_t = jnp.where(
        stick[..., None],
        -(2.0 / 7.0) * m_eff[..., None] * g_ct,
        -(f * load)[..., None] * t,
    )
    return (j_c - p_rest)[..., None] * n + j_t

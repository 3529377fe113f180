"""Cohesion at walls (``Config.wall_cohesion``): a sphere on a flat wall is the pair
limit m2, r2 -> inf (m* = m, R* = r) of the same law (docs/physics.md 4.2, 15).

References are computed here from the closed forms, independently of the law code:
K&H J_c = A R* / (6 D_c^2) * 2.8683 (m*^2 / (R* E*^2 v))^(1/5), rebound
v+ = e v - J_c / m*, v_crit = (C / (e m*))^(5/6); JKR v+ = e sqrt(v^2 - v_crit^2).
"""

import math

import jax
import numpy as np
import pytest

import jaxcoh as jc
from tests._util import no_fluid

R = 5e-6
RHO = 4230.0
E_REST = 0.9
HERTZ = 2.0 * 0.4 * math.gamma(0.4) * math.gamma(0.5) / math.gamma(0.9) * (15 / 16) ** 0.4


def _kh_reference(p, m, v):
    e_star = float(p.effective_modulus)
    kappa = float(p.hamaker) / float(p.contact_distance) ** 2
    c = kappa * R / 6.0 * HERTZ * (m * m / (R * e_star**2)) ** 0.2
    j_c = c * v ** -0.2
    v_crit = (c / (E_REST * m)) ** (5.0 / 6.0)
    return j_c, v_crit


def _run(cohesion, v):
    cfg = jc.Config(dim=2, box=(2e-4, 2e-4), dt=1e-6, capacity=1, drag="none",
                    cohesion=cohesion, wall_cohesion=True)
    p = no_fluid(gravity=False, restitution=E_REST)
    y0 = R + 0.5 * v * cfg.dt  # impact mid-step
    st = jc.init_state(cfg, p, np.array([[1e-4, y0]]), R,
                       velocity=np.array([[0.0, -v]]))
    step = jax.jit(jc.make_step(cfg))
    s, _, info = step(p, st, jc.allocate(cfg, st))
    return p, float(s.velocity[0, 1]), info


def test_kh_law_at_the_wall_sticks_below_and_rebounds_above_v_crit():
    m = 4.0 / 3.0 * math.pi * RHO * R**3
    p = no_fluid(gravity=False, restitution=E_REST)
    _, v_crit = _kh_reference(p, m, 1.0)
    _, vy, info = _run("consistent", 0.5 * v_crit)
    assert int(info.wall_collisions) == 1
    assert abs(vy) <= 1e-9 * v_crit  # stuck: no normal velocity left
    v = 3.0 * v_crit
    _, vy, info = _run("consistent", v)
    j_c, _ = _kh_reference(p, m, v)
    assert vy == pytest.approx(E_REST * v - j_c / m, rel=1e-6)
    assert float(info.cohesive_impulse[0]) == pytest.approx(j_c, rel=1e-6)


def test_no_wall_cohesion_by_default():
    cfg = jc.Config(dim=2, box=(2e-4, 2e-4), dt=1e-6, capacity=1, drag="none")
    p = no_fluid(gravity=False, restitution=E_REST)
    v = 0.01
    st = jc.init_state(cfg, p, np.array([[1e-4, R + 0.5 * v * cfg.dt]]), R,
                       velocity=np.array([[0.0, -v]]))
    s, _, _ = jax.jit(jc.make_step(cfg))(p, st, jc.allocate(cfg, st))
    assert float(s.velocity[0, 1]) == pytest.approx(E_REST * v, rel=1e-9)


def test_jkr_law_at_the_wall_rebound_is_square_root_shaped():
    m = 4.0 / 3.0 * math.pi * RHO * R**3
    p = no_fluid(gravity=False, restitution=E_REST)
    gamma = float(p.hamaker) / (24 * math.pi * float(p.contact_distance) ** 2)
    e_star = float(p.effective_modulus)
    c_w = (2 ** (2 / 3) + 12 * 2 ** (1 / 3)) * math.pi ** (5 / 3) / 5
    w_adh = c_w * (gamma**5 * R**4 / e_star**2) ** (1 / 3)
    v_crit = math.sqrt(2 * w_adh / m)
    _, vy, _ = _run("jkr", 0.8 * v_crit)
    assert abs(vy) <= 1e-9 * v_crit
    v = 1.5 * v_crit
    _, vy, _ = _run("jkr", v)
    assert vy == pytest.approx(E_REST * math.sqrt(v * v - v_crit**2), rel=1e-5)

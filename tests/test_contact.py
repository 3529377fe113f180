"""Impulse kernels: random-collision invariants (PHYSICS.md 3, 10.9), cohesion (10.10,
10.11).

Property-based: hypothesis draws masses, radii, velocities, spins, normals, e, f and
the cohesive impulse; every invariant is a conservation law or a closed form. The
conservation laws are checked on the bodies a real two-body step (``jc.make_step``)
returns, so the library applies its own impulse; the kernel alone is checked against
the closed forms of PHYSICS.md 3 (restitution law, stick and slide).
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import jaxcoh as jc
from jaxcoh import contact
from tests._util import no_fluid

floats = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _approaching_normal(nvec, v1, v2):
    """The unit normal along +-nvec that makes the pair approach (v_n = n.(v1-v2) > 0):
    every drawn pair collides (no example is thrown away for moving apart)."""
    assume(np.linalg.norm(nvec) > 1e-3)
    n = _unit(nvec)
    v_n = float(n @ (v1 - v2))
    assume(abs(v_n) > 1e-6)
    return (n, v_n) if v_n > 0 else (-n, -v_n)


def _tangential(a, n):
    return a - (n @ a) * n


vec = st.lists(floats(-3, 3), min_size=3, max_size=3)


@settings(max_examples=300, deadline=None)
@given(m1=floats(0.1, 10), m2=floats(0.1, 10), r1=floats(0.05, 1), r2=floats(0.05, 1),
       v1=vec, v2=vec, w1=vec, w2=vec, nvec=vec, e=floats(0, 1), f=floats(0, 1),
       cohesion=floats(0, 1))
def test_impulse_kernel_closed_forms(m1, m2, r1, r2, v1, v2, w1, w2, nvec, e, f,
                                     cohesion):
    """PHYSICS.md 3 and 4.1 for the kernel's J (applied here as J on 1, -J on 2 at the
    contact point): n.(v1+ - v2+) = -e v_n + J_c/m*; stick (by the closed-form
    criterion) leaves no tangential contact velocity; slide has |J_t| = f P; kinetic
    energy does not rise."""
    v1, v2, w1, w2 = map(np.asarray, (v1, v2, w1, w2))
    n, v_n = _approaching_normal(nvec, v1, v2)
    m_eff = m1 * m2 / (m1 + m2)
    j_c = cohesion * e * m_eff * v_n  # never more than stops the separation
    g_c = v1 - v2 + r1 * np.cross(w1, n) + r2 * np.cross(w2, n)
    j = np.asarray(contact.impulse(jnp.asarray(n), jnp.asarray(g_c), jnp.asarray(v_n),
                                   jnp.asarray(m_eff), e, f, jnp.asarray(j_c)))
    i1, i2 = 0.4 * m1 * r1**2, 0.4 * m2 * r2**2
    u1, u2 = v1 + j / m1, v2 - j / m2
    o1, o2 = w1 + r1 / i1 * np.cross(n, j), w2 + r2 / i2 * np.cross(n, j)
    ke = lambda a, b, c, d: 0.5 * (m1 * a @ a + m2 * b @ b + i1 * c @ c + i2 * d @ d)
    assert ke(u1, u2, o1, o2) <= ke(v1, v2, w1, w2) * (1 + 1e-12) + 1e-300
    # Normal restitution law with cohesion: v_n+ = -e v_n + J_c / m*.
    assert float(n @ (u1 - u2)) == pytest.approx(-e * v_n + j_c / m_eff, abs=1e-10)
    # Stick iff (2/7) m* |G_ct| <= f P with the seed load P = (1+e) m* v_n + J_c.
    slip = np.linalg.norm(_tangential(g_c, n))
    load = (1 + e) * m_eff * v_n + j_c
    sticks = (2 / 7) * m_eff * slip <= f * load
    gc_after = u1 - u2 + r1 * np.cross(o1, n) + r2 * np.cross(o2, n)
    if sticks:
        np.testing.assert_allclose(_tangential(gc_after, n), 0.0, atol=1e-10 * (1 + slip))
    else:
        # Sliding: the tangential impulse is f times the load, against the slip.
        jt = _tangential(j, n)
        assert np.linalg.norm(jt) == pytest.approx(f * load, rel=1e-10)
        if f * load > 1e-6 * np.linalg.norm(j):  # J_t resolved beside J_n
            assert jt @ _tangential(g_c, n) < 0


# A real two-body step in 3-D vacuum (no gravity, drag or cohesion): one compilation
# for every drawn pair (masses, radii, e and f are arrays, not static).
CFG_PAIR = jc.Config(dim=3, box=(2.0, 2.0, 2.0), dt=1e-3, capacity=2, drag="none",
                     cohesion="none", criterion="none")


@functools.cache
def _pair_step():
    return jax.jit(jc.make_step(CFG_PAIR))


@settings(max_examples=100, deadline=None)
@given(m1=floats(0.1, 10), m2=floats(0.1, 10), r1=floats(0.05, 0.3),
       r2=floats(0.05, 0.3), v1=vec, v2=vec, w1=vec, w2=vec, nvec=vec,
       e=floats(0.05, 1), f=floats(0, 1), gap=floats(0.05, 0.7))
def test_two_body_step_conserves_and_obeys_closed_forms(m1, m2, r1, r2, v1, v2, w1, w2,
                                                        nvec, e, f, gap):
    """PHYSICS.md 3 invariants 1-5 on the bodies the library's step returns: a pair
    meets inside one step (the contact time and normal solved here from the straight
    flight), collides once and flies apart."""
    v1, v2, w1, w2 = map(np.asarray, (v1, v2, w1, w2))
    n0, vn0 = _approaching_normal(nvec, v1, v2)
    dt, big_r = CFG_PAIR.dt, r1 + r2
    x1 = np.full(3, 1.0)
    x2 = x1 + (big_r + gap * vn0 * dt) * n0
    # Contact time: |D - G t| = R with D = x2 - x1, G = v1 - v2 (first root).
    d, g = x2 - x1, v1 - v2
    b, gg = d @ g, g @ g
    disc = b * b - gg * (d @ d - big_r**2)
    assume(disc > 0)
    t_c = (b - math.sqrt(disc)) / gg
    assume(0 < t_c < 0.9 * dt)
    n = (d - g * t_c) / big_r
    v_n = float(n @ g)
    assume(v_n > 1e-3)  # a real approach at the contact (not a graze)
    p = no_fluid(dim=3, gravity=False, restitution=e, friction=f)
    s0 = jc.init_state(CFG_PAIR, p, [x1, x2], [r1, r2], velocity=[v1, v2],
                       spin=[w1, w2], mass=[m1, m2])
    s, _, info = _pair_step()(p, s0, jc.allocate(CFG_PAIR, s0))
    assert int(info.pair_collisions) == 1 and int(info.wall_collisions) == 0
    assert int(info.status) == 0
    y1, y2 = np.asarray(s.position)
    u1, u2 = np.asarray(s.velocity)
    o1, o2 = np.asarray(s.spin)
    i1, i2 = 0.4 * m1 * r1**2, 0.4 * m2 * r2**2
    scale = m1 * np.abs(v1).max() + m2 * np.abs(v2).max() + m1 * r1 * np.abs(w1).max() \
        + m2 * r2 * np.abs(w2).max() + 1e-3
    # 1. linear momentum; 2. angular momentum about a fixed point (free flight before
    # and after the impact conserves it too).
    np.testing.assert_allclose(m1 * u1 + m2 * u2, m1 * v1 + m2 * v2, rtol=0,
                               atol=1e-12 * scale)
    o = np.array([0.3, -1.7, 2.2])
    ang = lambda a, b, c, dd, xa, xb: (m1 * np.cross(xa - o, a) + m2 * np.cross(xb - o, b)
                                       + i1 * c + i2 * dd)
    np.testing.assert_allclose(ang(u1, u2, o1, o2, y1, y2), ang(v1, v2, w1, w2, x1, x2),
                               rtol=0, atol=1e-11 * scale * 5)
    # 3. kinetic energy does not rise.
    ke = lambda a, b, c, dd: 0.5 * (m1 * a @ a + m2 * b @ b + i1 * c @ c + i2 * dd @ dd)
    assert ke(u1, u2, o1, o2) <= ke(v1, v2, w1, w2) * (1 + 1e-12)
    # 4. restitution law along the contact normal.
    assert float(n @ (u1 - u2)) == pytest.approx(-e * v_n, abs=1e-9 * (1 + v_n))
    # 5. stick iff v_n / |G_ct| >= 2 / (7 f (1+e)) (PHYSICS.md 3); then the contact
    # point stops slipping; otherwise |J_t| = f (1+e) m* v_n.
    g_c = g + r1 * np.cross(w1, n) + r2 * np.cross(w2, n)
    slip = float(np.linalg.norm(_tangential(g_c, n)))
    m_eff = m1 * m2 / (m1 + m2)
    margin = 7 * f * (1 + e) * v_n - 2 * slip  # >= 0: stick
    gc_after = u1 - u2 + r1 * np.cross(o1, n) + r2 * np.cross(o2, n)
    boundary = abs(margin) < 1e-9 * (1 + slip)  # both outcomes round-off apart there
    if margin > 0 and not boundary:
        np.testing.assert_allclose(_tangential(gc_after, n), 0.0, rtol=0,
                                   atol=1e-9 * (1 + slip))
    elif not boundary:
        jt = _tangential(m1 * (u1 - v1), n)
        assert np.linalg.norm(jt) == pytest.approx(f * (1 + e) * m_eff * v_n,
                                                   rel=1e-9, abs=1e-12)


def test_kernels_float32_match_float64():
    rng = np.random.default_rng(1)
    n = np.array([_unit(v) for v in rng.normal(size=(64, 3))])
    g = rng.normal(size=(64, 3))
    v_n = np.abs(rng.normal(size=64)) + 0.1
    m = rng.uniform(0.5, 2.0, size=64)
    j_c = 0.3 * m * v_n
    out = {}
    for dt in (np.float32, np.float64):
        out[dt] = np.asarray(contact.impulse(jnp.asarray(n, dt), jnp.asarray(g, dt),
                                             jnp.asarray(v_n, dt), jnp.asarray(m, dt),
                                             dt(0.9), dt(0.3), jnp.asarray(j_c, dt)))
        assert out[dt].dtype == dt
    np.testing.assert_allclose(out[np.float32], out[np.float64], rtol=2e-5, atol=2e-6)


def _hertz_constant_by_quadrature():
    """2 int_0^1 dx / sqrt(1 - x^(5/2)) * (15/16)^(2/5), via x = 1 - u^2 (no endpoint
    singularity) and a fine midpoint rule."""
    u = (np.arange(200000) + 0.5) / 200000
    x = 1 - u * u
    integrand = 2 * u / np.sqrt(1 - x**2.5)
    return 2 * integrand.mean() * (15 / 16) ** 0.4


def test_hertz_constant():
    c = _hertz_constant_by_quadrature()
    assert c == pytest.approx(2.8683, abs=1e-4)
    assert contact.HERTZ_TIME == pytest.approx(c, rel=1e-6)
    assert contact.HERTZ_TIME / 12 == pytest.approx(0.2390, abs=1e-4)  # seed's 0.238


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_cohesive_pair_tio2_numbers(dtype):
    """PHYSICS.md 10.10: 1 um TiO2 pair at 0.1 m/s; float32 must not underflow."""
    d, rho, e_mod, nu, a, dc, e, v = 1e-6, 4230.0, 230e9, 0.27, 1.5e-19, 0.4e-9, 0.9, 0.1
    m = rho * math.pi * d**3 / 6
    assert m == pytest.approx(2.21482e-15, rel=1e-5)
    m_eff, r_eff = m / 2, d / 4
    e_star = e_mod / (2 * (1 - nu**2))
    f_vdw = a * r_eff / (6 * dc**2)
    assert f_vdw == pytest.approx(3.906e-8, rel=1e-3)
    t_c = _hertz_constant_by_quadrature() * (m_eff**2 / (r_eff * e_star**2 * v)) ** 0.2
    j_c_expected = f_vdw * t_c
    assert j_c_expected == pytest.approx(1.41284e-16, rel=1e-4)
    cfg = jc.Config(dim=3, box=(1e-5,) * 3, capacity=2)
    p = jc.Params.tio2(dim=3, dtype=dtype)
    mm = jnp.asarray(m, dtype)
    rr = jnp.asarray(d / 2, dtype)
    j_c = contact.cohesive_impulse(cfg, p, mm, mm, rr, rr, jnp.asarray(v, dtype))
    assert j_c.dtype == dtype
    assert float(j_c) == pytest.approx(j_c_expected, rel=1e-5 if dtype == np.float32
                                       else 1e-9)
    v_after = -e * v + float(j_c) / m_eff
    assert v_after == pytest.approx(0.03758, abs=1e-5)
    assert e * m_eff * v == pytest.approx(9.9667e-17, rel=1e-4)
    margin = contact.stick_margin(cfg, p, mm, mm, rr, rr, jnp.asarray(v, dtype))
    assert float(margin) > 0  # agglomerates (K&H)
    assert f_vdw / (m * 9.81) == pytest.approx(1.8e6, rel=0.01)


def test_seed_literal_is_2_to_the_fifth_larger_for_equal_spheres():
    cfg_c = jc.Config(dim=3, box=(1e-5,) * 3, capacity=2)
    cfg_s = cfg_c.replace(cohesion="seed_literal")
    p = jc.Params.tio2(dim=3)
    m, r, v = jnp.asarray(2.2e-15), jnp.asarray(0.5e-6), jnp.asarray(0.1)
    jc_c = contact.cohesive_impulse(cfg_c, p, m, m, r, r, v)
    jc_s = contact.cohesive_impulse(cfg_s, p, m, m, r, r, v)
    # Consistent, equal spheres (m* = m/2, R* = r/2):
    # A r / (12 D_c^2) * H (m^2 / (2 r E*^2 v))^(1/5) = (H/12) 2^(-1/5) A r^(4/5) ...
    ratio = 0.238 / (contact.HERTZ_TIME / 12 * 2 ** (-0.2))
    assert float(jc_s / jc_c) == pytest.approx(ratio, rel=1e-12)
    assert float(jc_s / jc_c) == pytest.approx(1.144, abs=2e-3)


def test_gradients_finite_at_zero_slip_and_zero_speed():
    n = jnp.array([0.0, 1.0, 0.0])

    def f(g_c, v_n):
        return jnp.sum(contact.impulse(n, g_c, v_n, jnp.asarray(1.0), 0.9, 0.3,
                                       jnp.asarray(0.0)) ** 2)

    grads = jax.grad(f, argnums=(0, 1))(jnp.array([0.0, -1.0, 0.0]), jnp.asarray(1.0))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)
    cfg = jc.Config(dim=3, box=(1e-5,) * 3, capacity=2)
    p = jc.Params.tio2(dim=3)
    m, r = jnp.asarray(2.2e-15), jnp.asarray(0.5e-6)
    g0 = jax.grad(lambda v: contact.cohesive_impulse(cfg, p, m, m, r, r, v))(0.0)
    assert np.isfinite(float(g0))

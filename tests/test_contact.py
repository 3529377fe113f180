"""Impulse kernels: random-collision invariants (PHYSICS.md 10.9), cohesion (10.10-10.11).

Property-based: hypothesis draws masses, radii, velocities, spins, normals, e, f and
the cohesive impulse; every invariant is a conservation law or a closed form.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxcoh as jc
from jaxcoh import contact

floats = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _collide(m1, m2, r1, r2, v1, v2, w1, w2, n, e, f, j_c):
    """Apply the impulse kernel to one pair; returns post-collision (v1, v2, w1, w2)."""
    g_c = v1 - v2 + r1 * np.cross(w1, n) + r2 * np.cross(w2, n)
    v_n = float(n @ (v1 - v2))
    m_eff = m1 * m2 / (m1 + m2)
    j = np.asarray(contact.impulse(jnp.asarray(n), jnp.asarray(g_c), jnp.asarray(v_n),
                                   jnp.asarray(m_eff), e, f, jnp.asarray(j_c)))
    i1, i2 = 0.4 * m1 * r1**2, 0.4 * m2 * r2**2
    return (v1 + j / m1, v2 - j / m2, w1 + r1 / i1 * np.cross(n, j),
            w2 + r2 / i2 * np.cross(n, j), j, v_n)


vec = st.lists(floats(-3, 3), min_size=3, max_size=3)


@settings(max_examples=300, deadline=None)
@given(m1=floats(0.1, 10), m2=floats(0.1, 10), r1=floats(0.05, 1), r2=floats(0.05, 1),
       v1=vec, v2=vec, w1=vec, w2=vec, nvec=vec, e=floats(0, 1), f=floats(0, 1),
       cohesion=floats(0, 1))
def test_random_collision_invariants(m1, m2, r1, r2, v1, v2, w1, w2, nvec, e, f,
                                     cohesion):
    if np.linalg.norm(nvec) < 1e-3:
        return
    n = _unit(nvec)
    v1, v2, w1, w2 = map(np.asarray, (v1, v2, w1, w2))
    v_n = float(n @ (v1 - v2))
    if v_n <= 1e-6:
        return  # only approaching pairs collide
    m_eff = m1 * m2 / (m1 + m2)
    j_c = cohesion * e * m_eff * v_n  # never more than stops the separation
    x1 = np.zeros(3)
    x2 = (r1 + r2) * n
    u1, u2, o1, o2, j, _ = _collide(m1, m2, r1, r2, v1, v2, w1, w2, n, e, f, j_c)
    i1, i2 = 0.4 * m1 * r1**2, 0.4 * m2 * r2**2
    p0, p1 = m1 * v1 + m2 * v2, m1 * u1 + m2 * u2
    scale = m1 * np.abs(v1).max() + m2 * np.abs(v2).max() + 1e-300
    np.testing.assert_allclose(p1, p0, atol=1e-12 * scale)
    # Angular momentum about an arbitrary fixed point.
    o = np.array([0.3, -1.7, 2.2])
    ang = lambda a, b, c, d: (m1 * np.cross(x1 - o, a) + m2 * np.cross(x2 - o, b)
                              + i1 * c + i2 * d)
    np.testing.assert_allclose(ang(u1, u2, o1, o2), ang(v1, v2, w1, w2),
                               atol=1e-11 * (scale * 5 + i1 * 3 + i2 * 3))
    ke = lambda a, b, c, d: 0.5 * (m1 * a @ a + m2 * b @ b + i1 * c @ c + i2 * d @ d)
    assert ke(u1, u2, o1, o2) <= ke(v1, v2, w1, w2) * (1 + 1e-12) + 1e-300
    # Normal restitution law with cohesion: v_n+ = -e v_n + J_c / m*.
    assert float(n @ (u1 - u2)) == pytest.approx(-e * v_n + j_c / m_eff, abs=1e-10)
    # Stick <=> v_n / |G_ct| >= 2 / (7 f (1+e)) without cohesion (seed load with J_c).
    g_c = v1 - v2 + r1 * np.cross(w1, n) + r2 * np.cross(w2, n)
    g_ct = g_c - (n @ g_c) * n
    slip = np.linalg.norm(g_ct)
    load = (1 + e) * m_eff * v_n + j_c
    sticks = (2 / 7) * m_eff * slip <= f * load
    gc_after = u1 - u2 + r1 * np.cross(o1, n) + r2 * np.cross(o2, n)
    gct_after = gc_after - (n @ gc_after) * n
    if sticks:
        np.testing.assert_allclose(gct_after, 0.0, atol=1e-10 * (1 + slip))
    else:
        # Sliding: the tangential impulse is exactly f times the load.
        jt = j - (j @ n) * n
        assert np.linalg.norm(jt) == pytest.approx(f * load, rel=1e-10)
    if j_c == 0 and slip > 1e-9:
        assert sticks == (v_n / slip >= 2 / (7 * f * (1 + e)) if f > 0 else False)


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

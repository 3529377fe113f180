"""PHYSICS.md section 10, cases 1-8: each expected value computed here from formulas."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcoh as jc
from tests._util import (
    ballistic_config,
    central_fd,
    make_rollout,
    no_fluid,
    with_arrays,
)

G = 9.81


# ---------------------------------------------------------------- 10.1 TOI vs naive
def _naive_final_y(y0, e, n_steps=203, dt=0.002):
    """The DiffTaichi 'naive' scheme: flip v_n when found below ground, x += dt v."""

    def body(carry, _):
        y, vy = carry
        below = y < 0.1
        vy = jnp.where(below & (vy < 0), -e * vy, vy)
        return (y + dt * vy, vy), None

    (y, _), _ = jax.lax.scan(body, (y0, jnp.asarray(-2.0)), None, length=n_steps)
    return y


@pytest.mark.parametrize("e", [1.0, 0.9])
def test_toi_gradient_is_minus_e_where_naive_gives_plus_one(e):
    # Ground at centre height 0.1: a particle of radius 0.1 above the floor y = 0.
    dt, n, y0 = 0.002, 203, 0.5001
    T = n * dt
    cfg = ballistic_config(dt=dt)
    p = no_fluid(gravity=False, restitution=e)
    st = jc.init_state(cfg, p, [[0.7, y0]], 0.1, velocity=[[-1.0, -2.0]])
    f = make_rollout(cfg, p, st, n)

    def final_y(y):
        s = with_arrays(st, position=jnp.stack([jnp.asarray(0.7), y])[None])
        return f(p, s)[0].position[0, 1]

    t_hit = (y0 - 0.1) / 2.0
    expected = 0.1 + e * 2.0 * (T - t_hit)
    assert float(final_y(jnp.asarray(y0))) == pytest.approx(expected, abs=1e-12)
    assert float(jax.grad(final_y)(jnp.asarray(y0))) == pytest.approx(-e, abs=1e-12)
    # The naive scheme gets the gradient sign wrong (+1), which TOI fixes.
    naive_grad = float(jax.grad(lambda y: _naive_final_y(y, e))(jnp.asarray(y0)))
    assert naive_grad == pytest.approx(1.0, abs=1e-12)


# ---------------------------------------------------------------- 10.2 bounce sensitivity
def test_gravity_bounce_height_and_sensitivity():
    e, h0, T, dt, r = 0.9, 1.0, 0.6, 1e-3, 0.01
    cfg = ballistic_config(dt=dt)
    p = no_fluid(restitution=e)
    st = jc.init_state(cfg, p, [[1.0, r + h0]], r)
    f = make_rollout(cfg, p, st, round(T / dt))

    def final_y(h):
        s = with_arrays(st, position=jnp.stack([jnp.asarray(1.0), r + h])[None])
        return f(p, s)[0].position[0, 1] - r

    t0 = math.sqrt(2 * h0 / G)
    s = T - t0
    y_expected = e * G * t0 * s - 0.5 * G * s * s
    dy_expected = (1 + e) * G * s / math.sqrt(2 * G * h0) - e
    assert dy_expected == pytest.approx(-0.27522, abs=5e-6)
    assert float(final_y(jnp.asarray(h0))) == pytest.approx(y_expected, abs=1e-10)
    grad = float(jax.grad(final_y)(jnp.asarray(h0)))
    assert grad == pytest.approx(dy_expected, abs=1e-9)
    fd = central_fd(lambda h: final_y(h[0]), [h0], 1e-6)[0]
    assert grad == pytest.approx(fd, abs=1e-7)


# ---------------------------------------------------------------- 10.3 two balls
@pytest.mark.parametrize("e", [1.0, 0.5])
def test_two_ball_gradient(e):
    r, T, dt = 0.1, 1.0, 1e-2
    cfg = ballistic_config(box=(10.0, 2.0), dt=dt, capacity=2)
    p = no_fluid(gravity=False, restitution=e)
    base = np.array([3.0, 1.0])
    st = jc.init_state(cfg, p, [base, base + [0.52, 0.0]], r)
    f = make_rollout(cfg, p, st, round(T / dt))

    def x2_final(z):
        x1, x2, v0, u0 = z
        zero = jnp.zeros(())
        pos = jnp.stack([jnp.stack([x1, zero]), jnp.stack([x2, zero])]) + base
        vel = jnp.stack([jnp.stack([v0, zero]), jnp.stack([u0, zero])])
        return f(p, with_arrays(st, pos, vel))[0].position[1, 0] - base[0]

    z = jnp.array([0.0, 0.52, 1.0, 0.0])
    # Closed form: ball 1 reaches contact at t* = (x2 - x1 - 2r)/v0, then
    # v2 = (1+e)/2 v0 (+ (1-e)/2 u0); x2f = x2 + v2' (T - t*).
    t_star = (0.52 - 2 * r) / 1.0
    x2f = 0.52 + (1 + e) / 2 * 1.0 * (T - t_star)
    assert float(x2_final(z)) == pytest.approx(x2f, abs=1e-12)
    expected = np.array([(1 + e) / 2, (1 - e) / 2, (1 + e) / 2, (1 - e) / 2])
    # At x2 = 0.52 the gradient wrt v0 is (1+e)/2 (T - t*) + ... evaluated exactly:
    expected[2] = (1 + e) / 2 * (T - t_star) + (1 + e) / 2 * t_star
    np.testing.assert_allclose(np.asarray(jax.grad(x2_final)(z)), expected, atol=1e-12)
    if e == 1.0:
        np.testing.assert_allclose(expected, [1, 0, 1, 0], atol=1e-12)
    else:
        np.testing.assert_allclose(expected, [0.75, 0.25, 0.75, 0.25], atol=1e-12)


# ---------------------------------------------------------------- 10.4 bounce sequence
@pytest.mark.parametrize("h0, impacts_in_3s", [(1.8, 3), (1.4, 3), (1.0, 4)])
def test_bounce_sequence(h0, impacts_in_3s):
    e, dt, r = 0.9, 1e-4, 0.005
    n = round(3.0 / dt)
    cfg = ballistic_config(box=(1.0, 2.0), dt=dt)
    p = no_fluid(restitution=e)
    st = jc.init_state(cfg, p, [[0.5, r + h0]], r)
    observe = lambda s, tot: (s.position[0, 1] - r, tot.wall_collisions)
    _, tot, (y, hits) = make_rollout(cfg, p, st, n, 1, observe)(p, st)
    y, hits = np.asarray(y), np.asarray(hits)
    assert int(tot.wall_collisions) == impacts_in_3s
    t0 = math.sqrt(2 * h0 / G)
    impact_times = t0 + np.concatenate([[0.0], np.cumsum([2 * e**k * t0 for k in
                                                           range(1, 5)])])
    first_steps = np.searchsorted(hits, np.arange(1, impacts_in_3s + 1))
    sim_times = (first_steps + 1) * dt  # the event lies inside that step
    np.testing.assert_allclose(sim_times, impact_times[:impacts_in_3s], atol=dt)
    # Apex heights between impacts: h_n = e^(2n) h0 (sampled every dt: g dt^2/8).
    for k in range(1, impacts_in_3s):
        seg = y[first_steps[k - 1] + 1:first_steps[k]]
        assert seg.max() == pytest.approx(e ** (2 * k) * h0, abs=G * dt * dt)
    assert impacts_in_3s == sum(impact_times < 3.0)
    t_inf = t0 * (1 + e) / (1 - e)
    assert t_inf > 3.0  # no rest within the paper's 3 s without drag


# ---------------------------------------------------------------- 10.5 Stokes settling
@pytest.mark.parametrize("diameter", [0.3e-6, 1e-6, 10e-6])
@pytest.mark.parametrize("dt_over_tau", [0.01, 1.0, 1000.0])
def test_stokes_settling_exact_for_any_dt(diameter, dt_over_tau):
    rho_p, mu, rho_f = 4230.0, 1.81e-5, 1.2
    tau = rho_p * diameter**2 / (18 * mu)
    vt = tau * G * (1 - rho_f / rho_p)
    dt = dt_over_tau * tau
    n = 5
    box = (1e-2, 1.0)
    cfg = jc.Config(dim=2, box=box, dt=dt, capacity=1, drag="stokes",
                    cohesion="none", criterion="none")
    p = jc.Params.tio2(dim=2)
    y0 = 0.5
    st = jc.init_state(cfg, p, [[5e-3, y0]], diameter / 2)
    _, _, (vy, y) = make_rollout(cfg, p, st, n, 1,
                                 lambda s, t: (s.velocity[0, 1], s.position[0, 1]))(p, st)
    t = dt * np.arange(1, n + 1)
    v_exact = -vt * (1 - np.exp(-t / tau))
    y_exact = y0 - vt * (t - tau * (1 - np.exp(-t / tau)))
    np.testing.assert_allclose(np.asarray(vy), v_exact, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(np.asarray(y) - y0, y_exact - y0, rtol=1e-10,
                               atol=1e-16)


def test_velocity_after_one_relaxation_time():
    d = 1e-6
    tau = 4230.0 * d**2 / (18 * 1.81e-5)
    assert tau == pytest.approx(1.2983e-5, rel=1e-4)
    cfg = jc.Config(dim=2, box=(1e-3, 1e-3), dt=tau, capacity=1, drag="stokes",
                    cohesion="none", criterion="none")
    p = jc.Params.tio2(dim=2)
    st = jc.init_state(cfg, p, [[5e-4, 5e-4]], d / 2)
    s, _, _ = make_rollout(cfg, p, st, 1)(p, st)
    vt = tau * G * (1 - 1.2 / 4230.0)
    assert vt == pytest.approx(1.2733e-4, rel=1e-4)
    assert float(-s.velocity[0, 1] / vt) == pytest.approx(1 - math.exp(-1), rel=1e-12)


def test_one_micron_tio2_stable_at_one_millisecond():
    """tau_p ~ 13 us, dt = 1 ms: the exponential update stays exact (no blow-up)."""
    cfg = jc.Config(dim=2, box=(1e-3, 1e-2), dt=1e-3, capacity=1, drag="stokes",
                    cohesion="none", criterion="none")
    p = jc.Params.tio2(dim=2)
    st = jc.init_state(cfg, p, [[5e-4, 5e-3]], 0.5e-6, velocity=[[1.0, 1.0]])
    s, tot, _ = make_rollout(cfg, p, st, 20)(p, st)
    tau = 4230.0 * 1e-12 / (18 * 1.81e-5)
    vt = tau * G * (1 - 1.2 / 4230.0)
    np.testing.assert_allclose(np.asarray(s.velocity[0]), [0.0, -vt], atol=1e-15)
    assert int(tot.status) == 0


# ---------------------------------------------------------------- 10.6 Schiller-Naumann
def _sn_terminal(d, rho_p=4230.0, mu=1.81e-5, rho_f=1.2):
    """Solve m g' = 3 pi mu d f(Re) v by bisection (independent of the library)."""
    m = rho_p * math.pi * d**3 / 6
    w = m * G * (1 - rho_f / rho_p)

    def f(re):
        return 1 + 0.15 * re**0.687 if re < 1000 else 0.44 * re / 24

    lo, hi = 0.0, 1e3
    for _ in range(200):
        v = 0.5 * (lo + hi)
        re = rho_f * v * d / mu
        if 3 * math.pi * mu * d * f(re) * v > w:
            hi = v
        else:
            lo = v
    return v


@pytest.mark.parametrize("d, table", [(100e-6, 0.85279), (1e-3, 9.4307), (20e-3, 45.77)])
def test_schiller_naumann_terminal_velocity(d, table):
    vt = _sn_terminal(d)
    assert vt == pytest.approx(table, rel=2e-4)
    tau = 4230.0 * d**2 / (18 * 1.81e-5)
    cfg = jc.Config(dim=2, box=(1.0, 1.0), dt=tau / 5, capacity=1,
                    drag="schiller_naumann", cohesion="none", criterion="none")
    p = jc.Params.tio2(dim=2, fluid_velocity=[0.0, vt])  # an updraft holds it
    st = jc.init_state(cfg, p, [[0.5, 0.5]], d / 2, velocity=[[0.0, vt * 0.5]])
    s, _, _ = make_rollout(cfg, p, st, 400)(p, st)
    # Hovering: particle velocity -> 0 when the updraft equals the settling speed.
    assert abs(float(s.velocity[0, 1])) < 1e-6 * vt


# ---------------------------------------------------------------- 10.7 head-on
def test_head_on_frictionless():
    m1, m2, v1, e = 2.0, 3.0, 1.5, 0.9
    cfg = ballistic_config(box=(4.0, 2.0), dt=1e-3, capacity=2)
    p = no_fluid(gravity=False, restitution=e)
    st = jc.init_state(cfg, p, [[1.0, 1.0], [1.25, 1.0]], 0.1, mass=[m1, m2],
                       velocity=[[v1, 0.0], [0.0, 0.0]])
    s, tot, _ = make_rollout(cfg, p, st, 100)(p, st)
    m_eff = m1 * m2 / (m1 + m2)
    u1 = v1 - (1 + e) * m_eff * v1 / m1
    u2 = (1 + e) * m_eff * v1 / m2
    assert (u1, u2) == pytest.approx((-0.21, 1.14), abs=1e-12)
    np.testing.assert_allclose(np.asarray(s.velocity[:, 0]), [u1, u2], atol=1e-12)
    ke0 = 0.5 * m1 * v1**2
    ke1 = 0.5 * m1 * u1**2 + 0.5 * m2 * u2**2
    assert ke0 - ke1 == pytest.approx(0.5 * m_eff * (1 - e**2) * v1**2, abs=1e-12)
    assert ke0 - ke1 == pytest.approx(0.2565, abs=1e-12)
    assert int(tot.pair_collisions) == 1


# ---------------------------------------------------------------- 10.8 oblique wall
@pytest.mark.parametrize("f, v_after, w_after", [
    (0.3, (5 / 7, 1.8, 0.0), (0.0, 0.0, -10 / 7)),
    (0.05, (0.81, 1.8, 0.0), (0.0, 0.0, -0.95)),
])
def test_oblique_wall_stick_and_slide(f, v_after, w_after):
    r, e = 0.5, 0.9
    v = np.array([1.0, -2.0, 0.0])
    # Closed forms (PHYSICS.md 3, wall limit): stick iff v_n / |G_ct| >= 2/(7 f (1+e)).
    stick = 2.0 / 1.0 >= 2 / (7 * f * (1 + e))
    assert stick == (f == 0.3)
    cfg = ballistic_config(dim=3, box=(4.0, 4.0, 4.0), dt=0.01)
    p = no_fluid(dim=3, gravity=False, restitution=e, friction=f)
    st = jc.init_state(cfg, p, [[1.0, r + 0.011, 2.0]], r, velocity=[v], mass=[1.0])
    s, tot, _ = make_rollout(cfg, p, st, 1)(p, st)
    assert int(tot.wall_collisions) == 1
    np.testing.assert_allclose(np.asarray(s.velocity[0]), v_after, atol=1e-12)
    np.testing.assert_allclose(np.asarray(s.spin[0]), w_after, atol=1e-12)
    if stick:  # rolling: the contact point has no tangential velocity
        n = np.array([0.0, -1.0, 0.0])
        vc = np.asarray(s.velocity[0]) + np.cross(np.asarray(s.spin[0]), r * n)
        assert abs(vc[0]) < 1e-12 and abs(vc[2]) < 1e-12

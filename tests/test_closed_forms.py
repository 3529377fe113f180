"""PHYSICS.md section 10, cases 1-8: each expected value computed here from formulas."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcoh as jc
from jaxcoh import fluid
from jaxcoh.simulate import rollout
from tests._util import (
    ballistic_config,
    compiled_rollout,
    make_rollout,
    no_fluid,
    observe_y,
    with_arrays,
)

G = 9.81


# One set-up for 10.1, 10.2 and 10.4: a single sphere (r = 0.1) in a 2 m box, dt =
# 2 ms, 1500 steps recorded every step; one forward and one gradient compilation.
R1, DT1, N1 = 0.1, 0.002, 1500
C1 = ballistic_config(dt=DT1)


@functools.cache
def _c1_grad():
    step = jc.make_step(C1)

    def y_at(y0, k, p, s, nb):
        pos = jnp.stack([s.position[0, 0], y0])[None]
        records = rollout(step, p, with_arrays(s, position=pos), nb, N1, 1,
                          observe_y)[3]
        return records[0][k]

    return jax.jit(jax.grad(y_at))


def _c1(params, x0, y0, v0=(0.0, 0.0)):
    """Heights (every step) and wall-hit counts; and d y[k] / d y0 as a function."""
    st = jc.init_state(C1, params, [[x0, y0]], R1, velocity=[v0])
    nb = jc.allocate(C1, st)
    _, _, (ys, hits) = compiled_rollout(C1, N1, 1, observe_y)(params, st, nb)
    grad = lambda k, y=y0: float(_c1_grad()(jnp.asarray(y), k, params, st, nb))
    return np.asarray(ys), np.asarray(hits), grad, (st, nb)


# ---------------------------------------------------------------- 10.1 TOI vs naive
@pytest.mark.parametrize("e", [1.0, 0.9])
def test_toi_gradient_is_minus_e_where_naive_gives_plus_one(e):
    """The library's rollout, differentiated: dy/dy0 = -e (PHYSICS.md 10.1; the naive
    flip-when-below scheme of DiffTaichi gives +1 and final y 0.50410 / 0.46330)."""
    # Ground at centre height 0.1: a particle of radius 0.1 above the floor y = 0.
    n, y0 = 203, 0.5001
    T = n * DT1
    p = no_fluid(gravity=False, restitution=e)
    ys, _, grad, _ = _c1(p, 0.7, y0, (-1.0, -2.0))
    t_hit = (y0 - 0.1) / 2.0
    expected = 0.1 + e * 2.0 * (T - t_hit)
    assert expected == pytest.approx({1.0: 0.5119, 0.9: 0.470710}[e], abs=5e-6)
    assert ys[n - 1] == pytest.approx(expected, abs=1e-12)
    assert grad(n - 1) == pytest.approx(-e, abs=1e-12)
    # The same slope by central differences of the library's forward rollout.
    h = 1e-6
    fd = (_c1(p, 0.7, y0 + h, (-1.0, -2.0))[0][n - 1]
          - _c1(p, 0.7, y0 - h, (-1.0, -2.0))[0][n - 1]) / (2 * h)
    assert fd == pytest.approx(-e, abs=1e-8)


# ---------------------------------------------------------------- 10.2 bounce sensitivity
def test_gravity_bounce_height_and_sensitivity():
    e, h0, T = 0.9, 1.0, 0.6
    k = round(T / DT1) - 1
    p = no_fluid(restitution=e)
    ys, _, grad, _ = _c1(p, 1.0, R1 + h0)
    t0 = math.sqrt(2 * h0 / G)
    s = T - t0
    y_expected = e * G * t0 * s - 0.5 * G * s * s
    dy_expected = (1 + e) * G * s / math.sqrt(2 * G * h0) - e
    assert dy_expected == pytest.approx(-0.27522, abs=5e-6)
    assert y_expected == pytest.approx(0.48377, abs=5e-6)
    assert ys[k] - R1 == pytest.approx(y_expected, abs=1e-10)
    g = grad(k)
    assert g == pytest.approx(dy_expected, abs=1e-9)
    h = 1e-6
    fd = (_c1(p, 1.0, R1 + h0 + h)[0][k] - _c1(p, 1.0, R1 + h0 - h)[0][k]) / (2 * h)
    assert g == pytest.approx(fd, abs=1e-7)


# ---------------------------------------------------------------- 10.4 bounce sequence
@pytest.mark.parametrize("h0, impacts_in_3s", [(1.8, 3), (1.4, 3), (1.0, 4)])
def test_bounce_sequence(h0, impacts_in_3s):
    e = 0.9
    p = no_fluid(restitution=e)
    ys, hits, _, _ = _c1(p, 1.0, R1 + h0)
    y = ys - R1
    assert int(hits[-1]) == impacts_in_3s
    t0 = math.sqrt(2 * h0 / G)
    impact_times = t0 + np.concatenate([[0.0], np.cumsum([2 * e**k * t0 for k in
                                                           range(1, 5)])])
    assert impacts_in_3s == int(np.sum(impact_times < 3.0))
    first_steps = np.searchsorted(hits, np.arange(1, impacts_in_3s + 1))
    sim_times = (first_steps + 1) * DT1  # the event lies inside that step
    np.testing.assert_allclose(sim_times, impact_times[:impacts_in_3s], atol=DT1)
    # Apex heights between impacts: h_n = e^(2n) h0 (sampled every dt: g dt^2/8).
    for k in range(1, impacts_in_3s):
        seg = y[first_steps[k - 1] + 1:first_steps[k]]
        assert seg.max() == pytest.approx(e ** (2 * k) * h0, abs=G * DT1 * DT1)
    t_inf = t0 * (1 + e) / (1 - e)
    assert t_inf > 3.0  # no rest within the paper's 3 s without drag


# ------------------------------------------------ 10.4 at the paper's dt = 0.5 s
def test_bounce_apexes_at_the_papers_large_dt():
    """Hypothesis 1 at dt = 0.5 s (the paper's largest step): the three drops keep
    their rebounds, so every step end lies on the flight of bounce n with apex
    e^(2n) h0 (the apex from the state's energy, y + v^2 / 2g), and every impact is
    counted as one, none as a resting contact. Before the resting rule asked for a
    contact that persists from the step start, impacts slower than 2 g dt = 9.8 m/s
    were made plastic and every drop stopped at its first step end (VALIDATION.md)."""
    e, r, dt, T = 0.9, 0.01, 0.5, 3.0
    h0 = np.array([1.8, 1.4, 1.0])
    cfg = ballistic_config(dt=dt, capacity=3)
    p = no_fluid(restitution=e, friction=0.3)
    st = jc.init_state(cfg, p, np.stack([[0.5, 1.0, 1.5], h0], axis=1), r)
    n = round(T / dt)
    res = jc.simulate.run(cfg, p, st, n, chunk_steps=n, record_every=1)
    y = np.asarray(res.frames["position"])[:, :, 1]
    vy = np.asarray(res.frames["velocity"])[:, :, 1]
    t = np.asarray(res.frames["time"])
    apex = y + vy**2 / (2 * G) - r
    impacts = 0
    for k in range(3):
        h = h0[k] - r
        t0 = math.sqrt(2 * h / G)
        hits = t0 + np.concatenate([[0.0], np.cumsum(2 * e ** np.arange(1, 8) * t0)])
        bounce = np.searchsorted(hits, t)  # impacts before each step end
        np.testing.assert_allclose(apex[:, k], e ** (2 * bounce) * h, rtol=ROOT_REL)
        impacts += int(np.sum(hits < T))
    assert int(res.totals.wall_collisions) == impacts == 10
    assert int(res.totals.wall_resting) == 0
    assert int(res.totals.status) == 0


@pytest.mark.parametrize("n_rounds, wall_rounds", [(4, 10), (1, 6), (7, 0)])
def test_bounces_inside_one_large_step_follow_the_closed_form(n_rounds, wall_rounds):
    """A ball leaving the floor at v0 = 0.5 m/s with dt = 0.5 s bounces six times
    inside the step (impact k at (2 v0 / g)(1 - e^k)/(1 - e)); the step end lies on
    the seventh flight, y = r + e^6 v0 s - g s^2 / 2. It touches the floor at the step
    start but leaves it, so none of its returns is a resting contact (each is slower
    than 2 g dt = 9.8 m/s), and each return is found although the flight starts at
    the wall (docs/physics.md 7.5, 9). One impact a round, and a round must be left
    after the sixth (the last round's impact is plastic, see below): seven rounds
    however they are split between pair-and-wall and wall-only rounds (one loop
    serves both kinds, jaxcoh.events.run_rounds)."""
    e, r, v0, dt = 0.9, 0.01, 0.5, 0.5
    cfg = ballistic_config(dt=dt, n_rounds=n_rounds, wall_rounds=wall_rounds)
    p = no_fluid(restitution=e)
    st = jc.init_state(cfg, p, [[1.0, r]], r, velocity=[[0.0, v0]])
    s, _, info = jax.jit(jc.make_step(cfg))(p, st, jc.allocate(cfg, st))
    k = np.arange(1, 12)
    hits = 2 * v0 / G * (1 - e**k) / (1 - e)
    n_hits = int(np.sum(hits < dt))
    assert n_hits == 6
    t_last = hits[n_hits - 1]
    v_last = e**n_hits * v0
    sft = dt - t_last
    assert float(s.position[0, 1]) == pytest.approx(r + v_last * sft - 0.5 * G * sft**2,
                                                    abs=1e-12)
    assert float(s.velocity[0, 1]) == pytest.approx(v_last - G * sft, abs=1e-12)
    assert int(info.wall_collisions) == n_hits and int(info.wall_resting) == 0


@pytest.mark.parametrize("n_rounds, wall_rounds", [(1, 4), (5, 0), (3, 2), (1, 5),
                                                   (6, 0)])
def test_the_last_round_ends_a_bounce_series_at_rest(n_rounds, wall_rounds):
    """The ball above with k = 5 or 6 rounds for its six impacts: the k-th round is
    the step's last, so its impact (at e^k v0 <= 0.30 m/s, far below the resting
    scale) is made plastic (jaxcoh.events.apply_walls): k impacts, and the ball ends
    the step resting on the floor, y = r, v = 0, not through it."""
    e, r, v0, dt = 0.9, 0.01, 0.5, 0.5
    cfg = ballistic_config(dt=dt, n_rounds=n_rounds, wall_rounds=wall_rounds)
    p = no_fluid(restitution=e)
    st = jc.init_state(cfg, p, [[1.0, r]], r, velocity=[[0.0, v0]])
    s, _, info = jax.jit(jc.make_step(cfg))(p, st, jc.allocate(cfg, st))
    assert int(info.wall_collisions) == n_rounds + wall_rounds
    assert float(s.position[0, 1]) == pytest.approx(r, abs=1e-12)
    assert float(s.velocity[0, 1]) == pytest.approx(0.0, abs=1e-12)
    assert int(info.status) == 0


def test_wall_gap_roots_against_the_quadratic():
    """toi.first_root on g(s) = g0 + g1 s + g2 s^2 / 2 against its closed-form roots:
    an approach; a body moving away and pressed back, from a few ulps above the wall
    (no cancellation: the root is the return, 2 g1 / |g2|); a body that just bounced
    (g0 = 0) returns at 2 g1 / |g2| within the step; an overlap that the outward speed
    cannot open before it is pulled back (g1^2 < 2 |g2| |g0|) is an event now, one it
    can open is not."""
    from jaxcoh import toi
    g, smax = 9.81, 0.5

    def root(g0, g1, g2, returns=True):
        return float(toi.first_root(jnp.asarray(g0), jnp.asarray(g1), jnp.asarray(g2),
                                    smax, 1e-3, 1e-3, returns))

    assert root(0.1, -1.0, -g) == pytest.approx((-1.0 + math.sqrt(1 + 2 * g * 0.1)) / g,
                                                rel=1e-12)
    assert root(1e-17, 1.0, -g) == pytest.approx(2.0 / g, rel=1e-12)  # the return
    assert root(0.0, 1.0, -g) == pytest.approx(2.0 / g, rel=1e-12)
    assert root(0.0, 1.0, -g, returns=False) == math.inf
    assert root(0.0, 3.0, -g) == math.inf  # returns after the step (0.61 s > 0.5 s)
    assert root(-1e-3, 1e-2, -g) == 0.0  # 1e-4 < 2 g 1e-3: cannot get out
    out = math.sqrt(2 * g * 1e-3)
    assert root(-1e-3, 2 * out, -g) > 0.0  # gets out, comes back later


#: pair_toi accepts its root after three Newton steps when |f| <= 10 sqrt(eps) R^2
#: (f = |d|^2 - R^2, about 1.5e-7 relative in float64), and its derivatives are those
#: of the three steps (measured 1.4e-7 from the implicit function theorem's on the
#: curved case below): both to 1e-6.
ROOT_REL = 1e-6


def test_pair_contact_time_and_its_derivatives_against_the_closed_form():
    """toi.pair_toi's root of |d0 + d1 s + d2 s^2 / 2| = R and its derivatives, forward
    and reverse, against closed forms: a head-on approach that decelerates (a
    quadratic gap), an oblique straight approach, and an oblique curved one whose
    root is found by bisection and whose derivatives are the implicit function
    theorem's, ds/dq = -(df/dq) / (df/ds) with f = |d(s)|^2 - R^2."""
    from jaxcoh import toi

    def solve(d0, d1, d2, reach):
        args = [jnp.asarray([x], jnp.float64) for x in (d0, d1, d2)]
        return toi.pair_toi(*args, jnp.asarray([reach]), jnp.asarray([1.0]),
                            jnp.asarray([0.0]), 1.0)[0]

    def derivatives(d0, d1, d2, reach):
        q = [jnp.asarray(x, jnp.float64) for x in (d0, d1, d2, reach)]
        rev = jax.grad(solve, argnums=(0, 1, 2, 3))(*q)
        fwd = [jax.jvp(lambda x, k=k: solve(*q[:k], x, *q[k + 1:]), (q[k],),
                       (jnp.ones_like(q[k]),))[1] for k in range(4)]
        return float(solve(*q)), [np.asarray(g) for g in rev], [float(t) for t in fwd]

    # head-on: gap D - R - u s + a s^2 / 2
    big_d, u, a, big_r = 1.0, 2.0, 1.5, 0.4
    g = big_d - big_r
    s = (u - math.sqrt(u * u - 2 * a * g)) / a
    fs = -u + a * s
    val, rev, fwd = derivatives([big_d, 0.0], [-u, 0.0], [a, 0.0], big_r)
    assert val == pytest.approx(s, rel=ROOT_REL)
    want = [[-1 / fs, 0.0], [-s / fs, 0.0], [-0.5 * s * s / fs, 0.0], 1 / fs]  # d1 = -u
    for got, w in zip(rev, want, strict=True):
        np.testing.assert_allclose(got, w, rtol=ROOT_REL, atol=1e-12)
    np.testing.assert_allclose(fwd, [sum(np.ravel(w)) for w in want], rtol=ROOT_REL)

    # oblique straight: s = (D - sqrt(R^2 - h^2)) / u
    h = 0.25
    c = math.sqrt(big_r**2 - h * h)
    s = (big_d - c) / u
    val, rev, fwd = derivatives([big_d, h], [-u, 0.0], [0.0, 0.0], big_r)
    assert val == pytest.approx(s, rel=ROOT_REL)
    np.testing.assert_allclose(rev[0], [1 / u, h / (u * c)], rtol=ROOT_REL)
    np.testing.assert_allclose(rev[3], -big_r / (u * c), rtol=ROOT_REL)

    # oblique curved: bisection for the root, the implicit function theorem for d/dq
    d0, d1, d2 = np.array([big_d, h]), np.array([-u, 0.3]), np.array([0.8, -1.2])

    def f(s):
        d = d0 + d1 * s + 0.5 * d2 * s * s
        return d @ d - big_r**2

    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
    s = 0.5 * (lo + hi)
    d = d0 + d1 * s + 0.5 * d2 * s * s
    fs = 2 * d @ (d1 + d2 * s)
    want = [-2 * d / fs, -2 * d * s / fs, -d * s * s / fs, 2 * big_r / fs]
    val, rev, fwd = derivatives(d0, d1, d2, big_r)
    assert val == pytest.approx(s, rel=ROOT_REL)
    for got, w in zip(rev, want, strict=True):
        np.testing.assert_allclose(got, w, rtol=ROOT_REL)
    np.testing.assert_allclose(fwd, [float(np.sum(w)) for w in want], rtol=ROOT_REL)


def test_resting_needs_a_persisting_contact_or_a_bounce_series_inside_the_step():
    """The resting rule (docs/physics.md 7.5) against its closed form: an approach
    slower than v_rest rests if the contact persists from the step start, or if the
    bounces it would start, 2 e v / ((1 - e) a) long in all, end within the step."""
    from jaxcoh import response
    e, a, t_left, v_rest = 0.5, 9.81, 0.1, 2.0
    p = no_fluid(restitution=e)
    v_zeno = (1 - e) * a * t_left / (2 * e)  # the series lasts exactly t_left
    v = jnp.asarray([0.5 * v_zeno, 0.99 * v_zeno, 1.01 * v_zeno, 1.5, 1.5, 2.5])
    near = jnp.asarray([False, False, False, False, True, True])
    got = response.resting_wall(p, v, jnp.full(6, a), v_rest, near, t_left)
    assert got.tolist() == [True, True, False, False, True, False]
    # no pressing acceleration (or pulling away): no series ends, only persisting rests
    got = response.resting_wall(p, v[:2], jnp.asarray([0.0, -a]), v_rest,
                                jnp.asarray([False, False]), t_left)
    assert got.tolist() == [False, False]


# ---------------------------------------------------------------- 10.3 two balls
# Shared by 10.3 and 10.7: two spheres in a 10 m x 2 m box, dt = 10 ms, 100 steps.
C2, N2 = ballistic_config(box=(10.0, 2.0), dt=1e-2, capacity=2), 100

@pytest.mark.parametrize("e", [1.0, 0.5])
def test_two_ball_gradient(e):
    r, T = 0.1, 1.0
    p = no_fluid(gravity=False, restitution=e)
    base = np.array([3.0, 1.0])
    st = jc.init_state(C2, p, [base, base + [0.52, 0.0]], r)
    f = make_rollout(C2, p, st, N2)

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


# ---------------------------------------------------------------- 10.5 Stokes settling
@pytest.mark.parametrize("diameter", [0.3e-6, 1e-6, 10e-6])
def test_stokes_settling_exact_for_any_dt(diameter):
    """fluid.fly reproduces v(t), x(t) of PHYSICS.md 2.2 for dt from 0.01 to 1000 tau."""
    rho_p, mu, rho_f = 4230.0, 1.81e-5, 1.2
    tau = rho_p * diameter**2 / (18 * mu)
    vt = tau * G * (1 - rho_f / rho_p)
    p = jc.Params.tio2(dim=2)
    cfg = jc.Config(dim=2, box=(1.0, 1.0), capacity=1, drag="stokes")
    r = jnp.asarray([diameter / 2])
    m = jnp.asarray([rho_p * math.pi * diameter**3 / 6])
    x0 = jnp.asarray([[0.5, 0.5]])
    v0 = jnp.zeros((1, 2))
    lam, acc = fluid.coefficients(cfg, p, x0, v0, r, m, 0.0)
    assert float(1 / lam[0]) == pytest.approx(tau, rel=1e-12)
    for dt_over_tau in (0.01, 1.0, 1000.0):
        dt = dt_over_tau * tau
        x, v = x0, v0
        for k in range(1, 6):
            x, v = fluid.fly(x, v, lam, acc, jnp.asarray([dt]))
            t = k * dt
            v_exact = -vt * (1 - math.exp(-t / tau))
            y_exact = -vt * (t - tau * (1 - math.exp(-t / tau)))
            assert float(v[0, 1]) == pytest.approx(v_exact, rel=1e-12, abs=1e-300)
            assert float(x[0, 1]) - 0.5 == pytest.approx(y_exact, rel=1e-9, abs=2e-16)
    # At t = tau the velocity is (1 - 1/e) v_t.
    _, v = fluid.fly(x0, v0, lam, acc, jnp.asarray([tau]))
    assert float(-v[0, 1] / vt) == pytest.approx(1 - math.exp(-1), rel=1e-12)


def test_stokes_table_values():
    for d, tau_t, vt_t in ((0.3e-6, 1.1685e-6, 1.1460e-5), (1e-6, 1.2983e-5, 1.2733e-4),
                           (10e-6, 1.2983e-3, 1.2733e-2)):
        p = jc.Params.tio2(dim=2)
        assert float(fluid.relaxation_time(p, d / 2)) == pytest.approx(tau_t, rel=1e-4)
        assert float(-fluid.terminal_velocity_stokes(p, d / 2)[1]) == pytest.approx(
            vt_t, rel=1e-4)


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


@pytest.mark.parametrize("n", [64, 1024])
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_flight_forwards_equals_the_differentiated_flight(dim, dtype, n):
    """fluid.fly as a program that is not differentiated computes it (column by
    column from fluid.COLUMNS_FROM bodies, n = 1024) and as a differentiated one
    does (the per-body factors broadcast: the primal of a jvp) give the same values
    bit for bit, drag on and off (lam = 0),
    flight times from 0 to 1e3 / lam; and both are the closed form x + v phi1 +
    a phi2, v e^{-lam s} + a phi1 (phi1 = (1 - e^{-lam s}) / lam, phi2 = (s - phi1) /
    lam; s and s^2 / 2 at lam = 0) to rounding."""
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        pytest.skip("float64 needs jax_enable_x64")
    assert fluid.by_columns(np.zeros((n, dim))) == (n >= fluid.COLUMNS_FROM)
    rng = np.random.default_rng(3)
    x, v, a = (rng.normal(0, 1, (n, dim)) for _ in range(3))
    lam = np.where(np.arange(n) % 4 == 0, 0.0, 10.0 ** rng.uniform(-2, 5, n))
    s = np.where(np.arange(n) % 5 == 0, 0.0, 10.0 ** rng.uniform(-6, -1, n))
    args = [jnp.asarray(t, dtype) for t in (x, v, lam, a, s)]
    fwd = jax.jit(lambda *z: fluid.fly(*z))(*args)
    prim, _ = jax.jit(lambda *z: jax.jvp(fluid.fly, z, tuple(jnp.ones_like(t) for t in z)))(
        *args)
    for got, want in zip(fwd, prim, strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    c = lam * s
    phi1 = np.where(c > 0, -np.expm1(-c) / np.where(lam > 0, lam, 1.0), s)
    phi2 = np.where(c > 0, (s - phi1) / np.where(lam > 0, lam, 1.0), 0.5 * s * s)
    big = c > 1e-2  # (s - phi1) / lam cancels below: compare the exact form there
    want_x = x + v * phi1[:, None] + a * phi2[:, None]
    want_v = v * np.exp(-c)[:, None] + a * phi1[:, None]
    rtol = 1e-5 if dtype == jnp.float32 else 1e-12
    np.testing.assert_allclose(np.asarray(fwd[1]), want_v, rtol=rtol, atol=rtol)
    np.testing.assert_allclose(np.asarray(fwd[0])[big | (c == 0)],
                               want_x[big | (c == 0)], rtol=rtol, atol=rtol)


@pytest.mark.parametrize("n", [64, 1024])
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_flight_start_and_end_of_the_live_bodies(dim, dtype, n):
    """flight.started and flight.landed: a dead slot's velocity, drag rate and
    acceleration are zero at the start and its position kept at the end (velocity
    0); the pressing acceleration is |acc - lam v| of the live bodies; a live body
    outside the box is reported, a dead one not. The step's program (column by column
    from fluid.COLUMNS_FROM bodies) and the differentiated one (the primal of a jvp)
    give the same values bit for bit."""
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        pytest.skip("float64 needs jax_enable_x64")
    from jaxcoh import flight

    rng = np.random.default_rng(5)
    alive = rng.random(n) < 0.8
    v, acc, x0 = (rng.normal(0, 1, (n, dim)) for _ in range(3))
    lam = 10.0 ** rng.uniform(-2, 4, n)
    box = np.full(dim, 2.0)
    xf = rng.uniform(0.1, 1.9, (n, dim))
    dead = np.flatnonzero(~alive)[:2]
    live = np.flatnonzero(alive)[:1]
    args = [jnp.asarray(t, dtype) for t in (v, lam, acc)]
    start = jax.jit(lambda *z: flight.started(jnp.asarray(alive), *z))
    start_d = jax.jit(lambda *z: jax.jvp(lambda *y: flight.started(jnp.asarray(alive), *y),
                                         z, tuple(jnp.ones_like(t) for t in z))[0])
    got = start(*args)
    for a, b in zip(got, start_d(*args), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    v0, lam0, acc0, press = (np.asarray(t) for t in got)
    assert not v0[~alive].any() and not lam0[~alive].any() and not acc0[~alive].any()
    want = np.linalg.norm(acc - lam[:, None] * v, axis=-1)
    rtol = 1e-5 if dtype == jnp.float32 else 1e-12
    np.testing.assert_allclose(press[alive], want[alive], rtol=rtol)
    assert not press[~alive].any()

    for out_of in (np.zeros(0, int), dead, live):  # bodies past the far wall
        xe = xf.copy()
        xe[out_of, 0] = 2.5
        args = [jnp.asarray(t, dtype) for t in (x0, xe, v)]
        end = jax.jit(lambda *z: flight.landed(jnp.asarray(alive), *z, jnp.asarray(box)))
        end_d = jax.jit(lambda *z: jax.jvp(
            lambda *y: flight.landed(jnp.asarray(alive), *y, jnp.asarray(box)), z,
            tuple(jnp.ones_like(t) for t in z))[0])
        got = end(*args)
        for a, b in zip(got, end_d(*args), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        x1, v1, outside = (np.asarray(t) for t in got)
        np.testing.assert_array_equal(x1, np.where(alive[:, None], xe, x0).astype(dtype))
        np.testing.assert_array_equal(v1, np.where(alive[:, None], v, 0.0).astype(dtype))
        assert bool(outside) == (len(out_of) > 0 and bool(alive[out_of].any()))


@pytest.mark.parametrize("d, table", [(100e-6, 0.85279), (1e-3, 9.4307), (20e-3, 45.77)])
def test_schiller_naumann_terminal_velocity(d, table):
    """The drag law balances the buoyant weight exactly at the terminal speed."""
    vt = _sn_terminal(d)
    assert vt == pytest.approx(table, rel=2e-4)
    cfg = jc.Config(dim=2, box=(1.0, 1.0), capacity=1)
    p = jc.Params.tio2(dim=2)
    r = jnp.asarray([d / 2])
    m = jnp.asarray([4230.0 * math.pi * d**3 / 6])
    lam, acc = fluid.coefficients(cfg, p, jnp.asarray([[0.5, 0.5]]),
                                  jnp.asarray([[0.0, -vt]]), r, m, 0.0)
    net = acc - lam[:, None] * jnp.asarray([[0.0, -vt]])
    assert abs(float(net[0, 1])) < 1e-9 * G


# One stepped set-up for the drag tests: a sphere in a 1 m box, dt = 1 ms.
C5, N5 = jc.Config(dim=2, box=(1.0, 1.0), dt=1e-3, capacity=1), 2000


def test_schiller_naumann_hover_in_updraft():
    d = 100e-6
    vt = _sn_terminal(d)
    p = jc.Params.tio2(dim=2, fluid_velocity=[0.0, vt])  # an updraft holds it
    st = jc.init_state(C5, p, [[0.5, 0.5]], d / 2, velocity=[[0.0, vt * 0.5]])
    s, tot, _ = make_rollout(C5, p, st, N5)(p, st)
    # Hovering: the particle velocity -> 0 when the updraft equals the settling speed.
    assert abs(float(s.velocity[0, 1])) < 1e-6 * vt
    assert int(tot.status) == 0


def test_one_micron_tio2_stable_at_one_millisecond():
    """tau_p ~ 13 us, dt = 1 ms: the exponential update stays exact (no blow-up)."""
    d = 1e-6
    p = jc.Params.tio2(dim=2)
    st = jc.init_state(C5, p, [[0.5, 0.5]], d / 2, velocity=[[1.0, 1.0]])
    s, tot, _ = make_rollout(C5, p, st, N5)(p, st)
    vt = _sn_terminal(d)
    np.testing.assert_allclose(np.asarray(s.velocity[0]), [0.0, -vt], rtol=1e-9,
                               atol=1e-15)
    # First step: linear drag at the start-of-step Reynolds number, exact flight; the
    # velocity has relaxed to v_t within that step, so later steps settle at v_t (the
    # second step's relaxation from the first step's terminal speed, at f(Re0), to the
    # true one moves it by (w0 - v_t) tau ~ 3e-11 m).
    tau = 4230.0 * d**2 / (18 * 1.81e-5)
    re0 = 1.2 * math.sqrt(2.0) * d / 1.81e-5
    tau0 = tau / (1 + 0.15 * re0**0.687)
    w0 = -tau0 * G * (1 - 1.2 / 4230.0)
    y1 = 0.5 + w0 * C5.dt + (1.0 - w0) * tau0 * (1 - math.exp(-C5.dt / tau0))
    y_expected = y1 - vt * (N5 - 1) * C5.dt
    assert float(s.position[0, 1]) == pytest.approx(y_expected, abs=1e-10)
    assert int(tot.status) == 0


# ---------------------------------------------------------------- 10.7 head-on
def test_head_on_frictionless():
    m1, m2, v1, e = 2.0, 3.0, 1.5, 0.9
    p = no_fluid(gravity=False, restitution=e)
    st = jc.init_state(C2, p, [[1.0, 1.0], [1.25, 1.0]], 0.1, mass=[m1, m2],
                       velocity=[[v1, 0.0], [0.0, 0.0]])
    s, tot, _ = make_rollout(C2, p, st, N2)(p, st)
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


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_flight_terms_and_their_derivatives_match_the_exponentials(dtype):
    """fluid.flight_terms (phi1, phi2, e^{-lam s}) from one expm1 against the closed
    forms (1 - e^{-c}) / lam, (s - phi1) / lam, e^{-c} for c = lam s from 1e-8 to 50,
    and their s-derivatives d phi2/ds = phi1, d phi1/ds = e^{-c} (finite at c -> 0:
    the series branches, double-where safe)."""
    lam = dtype(1e4)
    c = np.concatenate([np.geomspace(1e-8, 50.0, 60), [0.0]])
    s = jnp.asarray(c / 1e4, dtype)
    phi1, phi2, decay = fluid.flight_terms(lam, s)
    exact1 = -np.expm1(-c) / 1e4
    # e2(c) = (c - 1 + e^{-c}) / c^2 = sum_k (-c)^k / (k + 2)!, to round-off in float64
    # (30 terms below c = 1; the closed form above, where it loses < 2 eps / c).
    series = sum((-c) ** k / math.factorial(k + 2) for k in range(30))
    closed = (c + np.expm1(-c)) / np.where(c > 0, c, 1.0) ** 2
    exact2 = (c / 1e4) ** 2 * np.where(c < 1.0, series, closed)
    eps = np.finfo(dtype).eps
    np.testing.assert_allclose(np.asarray(phi1), exact1, rtol=8 * eps, atol=0)
    np.testing.assert_allclose(np.asarray(phi2), exact2, rtol=32 * eps, atol=0)
    np.testing.assert_allclose(np.asarray(decay), np.exp(-c), rtol=8 * eps, atol=eps)
    d1 = jax.vmap(jax.grad(lambda t: fluid.flight_terms(lam, t)[0]))(s)
    d2 = jax.vmap(jax.grad(lambda t: fluid.flight_terms(lam, t)[1]))(s)
    assert np.all(np.isfinite(np.asarray(d1))) and np.all(np.isfinite(np.asarray(d2)))
    np.testing.assert_allclose(np.asarray(d1), np.exp(-c), rtol=64 * eps, atol=2 * eps)
    np.testing.assert_allclose(np.asarray(d2), exact1, rtol=64 * eps, atol=0)

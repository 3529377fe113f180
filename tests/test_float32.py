"""The float32 tier: the physics users rely on, in the library's default dtype.

conftest turns x64 on for the whole suite, which ``jaxcoh run`` and the library's
defaults never do. Every test here runs inside ``jax.enable_x64(False)`` (an autouse
fixture), builds its parameters and state there (float32 by default) and asserts so.
Each tolerance is set where it is used, from float32's epsilon (EPS = 1.19e-7) and
the number of operations that accumulate it; the closed forms are PHYSICS.md 10.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcoh as jc
from jaxcoh import initial
from jaxcoh.simulate import rollout
from tests._util import (
    assert_floats_are,
    ballistic_config,
    compiled_rollout,
    eps,
    no_fluid,
    observe_y,
    with_arrays,
)

F32 = jnp.float32
EPS = eps(F32)
G = 9.81


@pytest.fixture(autouse=True)
def float32():
    with jax.enable_x64(False):
        assert jnp.result_type(float) == F32
        yield


# ------------------------------------------------- one sphere: 10.1, 10.2, 10.4
R1, DT1, N1 = 0.1, 0.002, 1500
C1 = ballistic_config(dt=DT1)


@functools.cache
def _c1_grad():
    step = jc.make_step(C1)

    def y_at(y0, k, p, s, nb):
        pos = jnp.stack([s.position[0, 0], y0])[None]
        return rollout(step, p, with_arrays(s, position=pos), nb, N1, 1, observe_y)[3][0][k]

    return jax.jit(jax.grad(y_at))


def _c1(params, x0, y0, v0=(0.0, 0.0)):
    """Heights (every step), wall-hit counts, and d y[k] / d y0 as a function."""
    st = jc.init_state(C1, params, [[x0, y0]], R1, velocity=[v0])
    assert_floats_are((params, st), F32)
    nb = jc.allocate(C1, st)
    s, _, (ys, hits) = compiled_rollout(C1, N1, 1, observe_y)(params, st, nb)
    assert s.position.dtype == F32 and ys.dtype == F32
    grad = lambda k: float(_c1_grad()(jnp.asarray(y0, F32), k, params, st, nb))
    return np.asarray(ys, float), np.asarray(hits), grad


def test_bounce_heights_float32():
    """PHYSICS.md 10.4, h0 = 1 m, e = 0.9: 4 impacts in 3 s at t0 + 2 e^k t0 and apex
    heights e^(2n) h0. Tolerance: the g dt^2 of sampling every step plus one rounding
    of the height (EPS h0) per step, accumulated over the 1500 steps."""
    e, h0 = 0.9, 1.0
    ys, hits, _ = _c1(no_fluid(restitution=e), 1.0, R1 + h0)
    assert int(hits[-1]) == 4
    t0 = math.sqrt(2 * h0 / G)
    impact_times = t0 + np.concatenate([[0.0], np.cumsum([2 * e**k * t0
                                                          for k in range(1, 4)])])
    first = np.searchsorted(hits, np.arange(1, 5))
    np.testing.assert_allclose((first + 1) * DT1, impact_times, atol=DT1)
    atol = G * DT1**2 + N1 * EPS * h0
    for k in range(1, 4):
        seg = ys[first[k - 1] + 1:first[k]] - R1
        assert seg.max() == pytest.approx(e ** (2 * k) * h0, abs=atol), k


def test_bounce_apexes_at_the_papers_large_dt_float32():
    """The hypothesis-1 drops at dt = 0.5 s (docs/physics.md 7.5): every step end lies
    on the flight of bounce n with apex e^(2n) h0 (from the energy y + v^2 / 2g), all
    10 impacts counted as impacts. Tolerance: a few roundings of the height and of
    v^2 / 2g per event (6 steps, at most 4 events), 100 EPS h0."""
    e, r, dt, T = 0.9, 0.01, 0.5, 3.0
    h0 = np.array([1.8, 1.4, 1.0])
    cfg = ballistic_config(dt=dt, capacity=3)
    p = no_fluid(restitution=e, friction=0.3)
    st = jc.init_state(cfg, p, np.stack([[0.5, 1.0, 1.5], h0], axis=1), r)
    assert_floats_are((p, st), F32)
    n = round(T / dt)
    res = jc.simulate.run(cfg, p, st, n, chunk_steps=n, record_every=1)
    y = np.asarray(res.frames["position"], np.float64)[:, :, 1]
    vy = np.asarray(res.frames["velocity"], np.float64)[:, :, 1]
    t = np.asarray(res.frames["time"], np.float64)
    apex = y + vy**2 / (2 * G) - r
    for k in range(3):
        h = h0[k] - r
        t0 = math.sqrt(2 * h / G)
        hits = t0 + np.concatenate([[0.0], np.cumsum(2 * e ** np.arange(1, 8) * t0)])
        bounce = np.searchsorted(hits, t)
        np.testing.assert_allclose(apex[:, k], e ** (2 * bounce) * h, atol=100 * EPS * h)
    assert int(res.totals.wall_collisions) == 10
    assert int(res.totals.wall_resting) == 0


@pytest.mark.parametrize("e", [1.0, 0.9])
def test_toi_gradient_float32(e):
    """PHYSICS.md 10.1: final y 0.5119 / 0.470710 and dy/dy0 = -e, by autodiff of the
    rollout and by central differences (h = 1e-2, relative 2e-2: the error EPS / h
    of float32 differences, the event sequence the same at +-h)."""
    n, y0 = 203, 0.5001
    p = no_fluid(gravity=False, restitution=e)
    ys, _, grad = _c1(p, 0.7, y0, (-1.0, -2.0))
    expected = 0.1 + e * 2.0 * (n * DT1 - (y0 - 0.1) / 2.0)
    assert ys[n - 1] == pytest.approx(expected, abs=n * EPS)
    assert grad(n - 1) == pytest.approx(-e, abs=n * EPS)
    h = 1e-2
    fd = (_c1(p, 0.7, y0 + h, (-1.0, -2.0))[0][n - 1]
          - _c1(p, 0.7, y0 - h, (-1.0, -2.0))[0][n - 1]) / (2 * h)
    assert fd == pytest.approx(-e, abs=10 * EPS / h)


def test_gravity_bounce_sensitivity_float32():
    """PHYSICS.md 10.2: y(0.6 s) = 0.48377 m and dy/dh0 = -0.27522 (autodiff and
    central differences, h = 1e-2 m: truncation ~ h^2 y''' / 6 < 1e-4)."""
    e, h0, T = 0.9, 1.0, 0.6
    k = round(T / DT1) - 1
    p = no_fluid(restitution=e)
    ys, _, grad = _c1(p, 1.0, R1 + h0)
    assert ys[k] - R1 == pytest.approx(0.48377, abs=5e-6 + k * EPS)
    assert grad(k) == pytest.approx(-0.27522, abs=5e-6 + k * EPS)
    h = 1e-2
    fd = (_c1(p, 1.0, R1 + h0 + h)[0][k] - _c1(p, 1.0, R1 + h0 - h)[0][k]) / (2 * h)
    assert fd == pytest.approx(-0.27522, abs=1e-4 + 10 * EPS / h)


def test_two_ball_gradient_float32():
    """PHYSICS.md 10.3, e = 0.5: x2f = 1.03 and d x2f / d(x1, x2, v0, u0) = (0.75,
    0.25, 0.75, 0.25), by autodiff and by central differences (h = 1e-2)."""
    e, r = 0.5, 0.1
    cfg = ballistic_config(box=(10.0, 2.0), dt=1e-2, capacity=2)
    p = no_fluid(gravity=False, restitution=e)
    base = np.array([3.0, 1.0])
    st = jc.init_state(cfg, p, [base, base + [0.52, 0.0]], r)
    assert_floats_are((p, st), F32)
    nb = jc.allocate(cfg, st)
    f = compiled_rollout(cfg, 100)

    def x2_final(z):
        zero = jnp.zeros((), F32)
        pos = jnp.stack([jnp.stack([z[0], zero]), jnp.stack([z[1], zero])]) + base
        vel = jnp.stack([jnp.stack([z[2], zero]), jnp.stack([z[3], zero])])
        return f(p, with_arrays(st, pos.astype(F32), vel), nb)[0].position[1, 0] - base[0]

    z = jnp.array([0.0, 0.52, 1.0, 0.0], F32)
    assert float(x2_final(z)) == pytest.approx(1.03, abs=100 * EPS * 3)
    expected = np.array([0.75, 0.25, 0.75, 0.25])
    g = np.asarray(jax.jit(jax.grad(x2_final))(z))
    assert g.dtype == F32
    np.testing.assert_allclose(g, expected, atol=100 * EPS)
    h = 1e-2
    fx = jax.jit(x2_final)
    fd = [(float(fx(z.at[k].add(h))) - float(fx(z.at[k].add(-h)))) / (2 * h)
          for k in range(4)]
    np.testing.assert_allclose(fd, expected, atol=10 * EPS * 4 / h)


# ------------------------------------------------------------------ a stack at rest
def test_stack_rests_float32():
    """A column of 3 spheres in a channel 2.2 r wide settles and stays: no sinking
    (heights r (1 + 2k) to the overlap tolerance plus a float32 rounding of each
    height) and no jitter (speeds below EPS g dt x the 2000 steps at rest)."""
    r, depth = 0.01, 3
    cfg = jc.Config(dim=2, box=(2.2 * r, 0.3), dt=1e-3, capacity=5, drag="none",
                    cohesion="none", criterion="none")
    p = no_fluid(restitution=0.5, friction=0.3)
    pos = [[1.1 * r, r + 2.0 * r * k + 0.002 * k] for k in range(depth)]
    st = jc.init_state(cfg, p, pos, r)
    assert_floats_are((p, st), F32)
    lst = jc.allocate(cfg, st)
    f = compiled_rollout(cfg, 2000)
    s, _, _ = f(p, st, lst)  # settle
    y_settled = np.asarray(s.position, float)[:depth, 1]
    s, tot, _ = f(p, s, lst)  # 2000 steps at rest
    assert_floats_are((s, tot), F32)
    y = np.asarray(s.position, float)[:depth, 1]
    want = r * (1 + 2 * np.arange(depth))
    np.testing.assert_allclose(y, want, atol=(cfg.overlap_tolerance + 4 * EPS) * want.max())
    np.testing.assert_allclose(y, y_settled, atol=4 * EPS * want.max())
    assert np.abs(np.asarray(s.velocity, float)[:depth]).max() <= 2000 * EPS * G * cfg.dt
    assert int(tot.status) == 0


# ------------------------------------------------------------------ dense box
def test_dense_box_invariants_float32():
    """2-D, 300 spheres at area fraction 0.3, e = 0.9, f = 0.2, no gravity or drag,
    600 steps: nobody leaves, momentum changes only by the reported wall impulse,
    kinetic energy never rises (float32 tolerances: the momentum sums carry ~EPS per
    collision and per body; the energy sum ~EPS per body)."""
    n, dim = 300, 2
    box = (0.4, 0.4)
    r = np.full(n, np.sqrt(0.3 * 0.16 / (n * np.pi)))
    pos = initial.place(r, box, rng=3)
    vel = np.random.default_rng(3).normal(0.0, 1.0, (n, dim))
    cfg = jc.Config(dim=dim, box=box, dt=2e-4, capacity=n, drag="none",
                    cohesion="none", criterion="none")
    p = no_fluid(gravity=False, restitution=0.9, friction=0.2)
    st = jc.init_state(cfg, p, pos, r, velocity=vel)
    assert_floats_are((p, st), F32)

    def observe(s, tot):
        mom = jnp.sum(s.mass[:, None] * jnp.where(s.alive[:, None], s.velocity, 0.0), 0)
        ke = 0.5 * jnp.sum(jnp.where(s.alive, s.mass, 0.0) * jnp.sum(s.velocity**2, -1))
        return mom, tot.wall_impulse, ke

    lst = jc.allocate(cfg, st)
    steps, every = 600, 20
    s, tot, (mom, wimp, ke) = compiled_rollout(cfg, steps, every, observe)(p, st, lst)
    assert_floats_are((s, tot, mom, ke), F32)
    assert int(tot.status) == 0, jc.errors.describe_status(int(tot.status))
    assert int(tot.pair_collisions) > 3 * n  # a really colliding system
    x = np.asarray(s.position, float)
    assert np.all(x - r[:, None] >= -EPS) and np.all(x + r[:, None] <= 0.4 + EPS)
    m = np.asarray(st.mass, float)
    p0 = (m[:, None] * np.asarray(st.velocity, float)).sum(0)
    scale = float(np.sum(m[:, None] * np.abs(np.asarray(st.velocity, float))))
    n_events = int(tot.pair_collisions) + int(tot.wall_collisions)
    np.testing.assert_allclose(np.asarray(mom, float) - p0, np.asarray(wimp, float),
                               rtol=0, atol=EPS * scale * math.sqrt(n_events))
    ke = np.asarray(ke, float)
    ke0 = 0.5 * float(np.sum(m * np.sum(np.asarray(st.velocity, float) ** 2, -1)))
    assert np.all(np.diff(np.concatenate([[ke0], ke])) <= n * EPS * ke0)
    assert ke[-1] < 0.9 * ke0  # and it dissipates (e = 0.9, friction)


# ------------------------------------------------------------------ merges
def test_pair_merge_conserves_mass_and_momentum_float32():
    """PHYSICS.md 10.10, 10.12 and 6: 1 um TiO2 pair at 0.1 m/s with a transverse
    drift merges into d_a = 1.25992 um; mass, momentum and the angular momentum about
    the new centre of mass (merged spin) to a few float32 roundings."""
    d, v = 1e-6, 0.1
    cfg = jc.Config(dim=3, box=(1e-3,) * 3, dt=1e-6, capacity=2, drag="none",
                    criterion="kh_impulse")
    p = no_fluid(dim=3, gravity=False, restitution=0.9, friction=0.3)
    r = d / 2
    gap = 0.3 * v * cfg.dt
    x0 = np.array([[0.5e-3 - r - gap / 2, 0.5e-3, 0.5e-3],
                   [0.5e-3 + r + gap / 2, 0.5e-3, 0.5e-3]])
    v0 = np.array([[v / 2, 0.03, 0.0], [-v / 2, 0.0, 0.0]])
    st = jc.init_state(cfg, p, x0, r, velocity=v0)
    assert_floats_are((p, st), F32)
    s, tot, _ = compiled_rollout(cfg, 4)(p, st, jc.allocate(cfg, st))
    assert_floats_are((s, tot), F32)
    assert int(tot.merges) == 1
    assert np.asarray(s.alive).tolist() == [True, False]
    m = float(st.mass[0])  # float32 mass of one sphere
    assert m == pytest.approx(4230.0 * math.pi * d**3 / 6, rel=2 * EPS)
    assert float(s.mass[0]) == pytest.approx(2 * m, rel=2 * EPS)
    assert float(s.radius[0]) == pytest.approx(1.25992e-6 / 2, rel=1e-5)
    assert float(s.radius[0]) == pytest.approx(2 ** (1 / 3) * r, rel=4 * EPS)
    np.testing.assert_allclose(2 * m * np.asarray(s.velocity[0], float),
                               m * v0.sum(0), rtol=0, atol=8 * EPS * m * v)
    g = v0[0] - v0[1]
    w = 0.5 * m * np.cross(x0[0] - x0[1], g) / (0.4 * 2 * m * (2 ** (1 / 3) * r) ** 2)
    np.testing.assert_allclose(np.asarray(s.spin[0], float), w, rtol=0,
                               atol=1e-4 * abs(w[2]))


def test_many_merges_conserve_mass_and_momentum_float32():
    """60 cohesive 2-D spheres (a 200 um box, no gravity or drag), 600 steps, many
    merges: total mass to n EPS, primaries counted, and the momentum change equals
    the reported wall impulse (walls are the only external impulse)."""
    n, box = 60, (200e-6, 200e-6)
    cfg = jc.Config(dim=2, box=box, dt=2e-5, capacity=n, drag="none",
                    criterion="kh_impulse", pair_capacity=8 * n)
    p = no_fluid(gravity=False, restitution=0.5, friction=0.3,
                 contact_distance=0.2e-9)
    rng = np.random.default_rng(4)
    r = rng.uniform(1.5e-6, 2.5e-6, n)
    pos = initial.place(r, box, rng=4)
    vel = rng.normal(0, 0.3, (n, 2))
    st = jc.init_state(cfg, p, pos, r, velocity=vel)
    assert_floats_are((p, st), F32)
    s, tot, _ = compiled_rollout(cfg, 600)(p, st, jc.allocate(cfg, st))
    assert_floats_are((s, tot), F32)
    assert int(tot.status) == 0
    assert int(tot.merges) >= 5
    alive = np.asarray(s.alive)
    assert int(np.asarray(s.n_primary)[alive].sum()) == n
    m0 = np.asarray(st.mass, float)
    m1 = np.asarray(s.mass, float)
    assert m1[alive].sum() == pytest.approx(m0.sum(), rel=n * EPS)
    p0 = (m0[:, None] * np.asarray(st.velocity, float)).sum(0)
    p1 = (m1[alive, None] * np.asarray(s.velocity, float)[alive]).sum(0)
    scale = float(np.sum(m0[:, None] * np.abs(np.asarray(st.velocity, float))))
    n_events = int(tot.pair_collisions) + int(tot.wall_collisions)
    np.testing.assert_allclose(p1 - p0, np.asarray(tot.wall_impulse, float), rtol=0,
                               atol=EPS * scale * math.sqrt(n_events))

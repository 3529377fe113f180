"""Agglomeration (PHYSICS.md 4-6, 10.10, 10.12, 11, 12): criteria, merges, bookkeeping."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcoh as jc
from jaxcoh import agglomerate, contact, initial
from jaxcoh.simulate import rollout
from tests._util import batched_rollout, compiled_rollout, no_fluid

RHO, E_MOD, NU, A, DC, E = 4230.0, 230e9, 0.27, 1.5e-19, 0.4e-9, 0.9
E_STAR = E_MOD / (2 * (1 - NU**2))


def v_crit_kh(d, dc=DC, e=E):
    """PHYSICS.md 11, computed here: J_c = C v^(-1/5), v_crit = (C / (e m*))^(5/6)."""
    m = RHO * math.pi * d**3 / 6
    m_eff, r_eff = m / 2, d / 4
    c = A * r_eff / (6 * dc**2) * contact.HERTZ_TIME * (m_eff**2 / (r_eff * E_STAR**2)
                                                        ) ** 0.2
    return (c / (e * m_eff)) ** (5 / 6)


def v_crit_zl(d, dc=DC):
    """beta = F_c / F_max = 1 with F_max = K^(2/5) (5 m* v^2 / 4)^(3/5)."""
    m = RHO * math.pi * d**3 / 6
    m_eff, r_eff = m / 2, d / 4
    f_c = A * r_eff / (6 * dc**2)
    k = 4 / 3 * E_STAR * math.sqrt(r_eff)
    # f_c = k^0.4 (1.25 m*)^0.6 v^1.2
    return (f_c / (k**0.4 * (1.25 * m_eff) ** 0.6)) ** (1 / 1.2)


def test_critical_velocity_table_and_scaling():
    assert v_crit_kh(1e-6) == pytest.approx(0.134, rel=5e-3)
    assert v_crit_kh(0.3e-6) == pytest.approx(0.365, rel=5e-3)
    assert v_crit_kh(10e-6) == pytest.approx(0.0196, rel=5e-3)
    assert v_crit_kh(1e-6, dc=0.02e-9) == pytest.approx(19.7, rel=5e-3)
    assert v_crit_zl(1e-6) / v_crit_kh(1e-6) == pytest.approx(
        (0.2718 * E) ** (5 / 6), rel=2e-3)
    assert v_crit_zl(1e-6) / v_crit_kh(1e-6) == pytest.approx(0.309, abs=2e-3)
    # The library's critical velocity (kh_impulse) against PHYSICS.md 11's table and
    # its closed-form size exponent d^(-5/6) for equal spheres.
    cfg = jc.Config(dim=3, box=(1e-3,) * 3, capacity=2)
    p = jc.Params.tio2(dim=3)

    def v_lib(d):
        m = RHO * math.pi * d**3 / 6
        return agglomerate.critical_velocity(cfg, p, m, m, d / 2, d / 2)

    for d, table in ((0.3e-6, 0.365), (1e-6, 0.134), (10e-6, 0.0196), (100e-6, 2.88e-3),
                     (20e-3, 3.48e-5)):
        assert v_lib(d) == pytest.approx(table, rel=5e-3), d
        assert v_lib(d) == pytest.approx(v_crit_kh(d), rel=1e-9), d
    for d1, d2 in ((1e-6, 10e-6), (1e-6, 20e-3)):
        slope = math.log(v_lib(d2) / v_lib(d1)) / math.log(d2 / d1)
        assert slope == pytest.approx(-5 / 6, abs=1e-9)
    # Zhou-Li: every entry x (0.2718 e)^(5/6) = 0.309 (PHYSICS.md 11).
    zl = cfg.replace(criterion="zhou_li")
    m = RHO * math.pi * 1e-18 / 6
    assert agglomerate.critical_velocity(zl, p, m, m, 0.5e-6, 0.5e-6) == pytest.approx(
        v_crit_zl(1e-6), rel=1e-9)
    assert agglomerate.critical_velocity(zl, p, m, m, 0.5e-6, 0.5e-6) / v_lib(
        1e-6) == pytest.approx(0.309, abs=2e-3)


# One compiled set-up for every head-on pair: two spheres in a 1 mm vacuum box,
# dt = 1 us, 4 steps; pairs differ by radius and speed (vmap over states).
CFG = {crit: jc.Config(dim=3, box=(1e-3,) * 3, dt=1e-6, capacity=2, drag="none",
                       criterion=crit) for crit in ("kh_impulse", "zhou_li")}
P = no_fluid(dim=3, gravity=False, restitution=E, friction=0.3)


def _pair_states(cfg, d, speeds):
    """Head-on pairs of diameter d approaching at `speeds` (contact within 1 step)."""
    r = d / 2
    states = []
    for v in speeds:
        gap = 0.3 * v * cfg.dt
        x1 = np.array([0.5e-3 - r - gap / 2, 0.5e-3, 0.5e-3])
        x2 = np.array([0.5e-3 + r + gap / 2, 0.5e-3, 0.5e-3])
        states.append(jc.init_state(cfg, P, [x1, x2], r,
                                    velocity=[[v / 2, 0, 0], [-v / 2, 0, 0]]))
    return jax.tree.map(lambda *a: jnp.stack(a), *states)


def _outcomes(cfg, d, speeds):
    batch = _pair_states(cfg, d, speeds)
    one = jax.tree.map(lambda a: a[0], batch)
    lst = jc.allocate(cfg, one.replace(radius=one.radius * 1.5,
                                       velocity=one.velocity * 50))
    return batched_rollout(cfg, 4)(P, batch, lst)


@pytest.mark.parametrize("crit, vfun", [("kh_impulse", v_crit_kh), ("zhou_li", v_crit_zl)])
def test_sticks_below_and_rebounds_above_v_crit(crit, vfun):
    cfg = CFG[crit]
    for d in (1e-6, 10e-6, 100e-6):
        vc = vfun(d)
        s, tot = _outcomes(cfg, d, [0.5 * vc, 0.99 * vc, 1.01 * vc, 2.0 * vc])
        np.testing.assert_array_equal(np.asarray(tot.merges), [1, 1, 0, 0])
        np.testing.assert_array_equal(np.asarray(tot.pair_collisions), [1, 1, 1, 1])
        # Rebound speed above v_crit: v_n+ = -e v + J_c / m* (separating).
        v = 2.0 * vc
        rel = float(s.velocity[3, 1, 0] - s.velocity[3, 0, 0])
        if crit == "kh_impulse":
            j_c_over_m = E * vc ** 1.2 / v ** 0.2  # J_c/m* = e vc^(6/5) v^(-1/5)
            assert rel == pytest.approx(E * v - j_c_over_m, rel=1e-9)
        else:  # Zhou-Li: beta <= 1 separates with its restitution (PHYSICS.md 5)
            assert rel == pytest.approx(E * v, rel=1e-9)
        # Momentum of each pair (equal masses, merged or not): the centre of mass
        # stays at rest.
        mom = (np.asarray(s.mass)[..., None] * np.asarray(s.velocity)).sum(axis=1)
        np.testing.assert_allclose(mom, 0.0, atol=1e-12 * v * float(s.mass[0, 0]))


def test_tio2_pair_agglomerates_and_merge_bookkeeping():
    """PHYSICS.md 10.10 and 10.12: 1 um pair at 0.1 m/s merges to 1.25992 um; mass and
    momentum exact, kinetic energy loss = m* |G|^2 / 2."""
    cfg = CFG["kh_impulse"]
    d, v = 1e-6, 0.1
    batch = _pair_states(cfg, d, [v] * 4)  # batch of 4: the compiled shape shared
    # Give the pair some transverse motion too (oblique merge), momentum stays exact.
    batch = batch.replace(velocity=batch.velocity.at[0, 0, 1].set(0.03))
    s, tot = _outcomes_from(cfg, batch)
    assert int(tot.merges[0]) == 1
    alive = np.asarray(s.alive[0])
    assert alive.tolist() == [True, False]
    assert float(s.radius[0, 0]) == pytest.approx(1.25992e-6 / 2, rel=1e-5)
    assert float(s.radius[0, 0]) ** 3 == pytest.approx(2 * (d / 2) ** 3, rel=1e-12)
    assert int(s.n_primary[0, 0]) == 2 and int(s.n_primary[0, 1]) == 0
    m = RHO * math.pi * d**3 / 6
    assert float(s.mass[0, 0]) == 2 * m * (1 + 0) or float(s.mass[0, 0]) == pytest.approx(
        2 * m, rel=1e-15)
    v0 = np.asarray(batch.velocity[0])
    p0 = m * v0.sum(axis=0)
    np.testing.assert_allclose(2 * m * np.asarray(s.velocity[0, 0]), p0, rtol=1e-13,
                               atol=1e-30)
    g = v0[0] - v0[1]
    ke0 = 0.5 * m * (v0**2).sum()
    ke1 = 0.5 * 2 * m * (np.asarray(s.velocity[0, 0]) ** 2).sum()
    assert ke0 - ke1 == pytest.approx(0.5 * (m / 2) * (g @ g), rel=1e-9)
    # Spin (PHYSICS.md 6): angular momentum about the new centre of mass. For equal
    # masses L = (m/2) (x1 - x2) x (v1 - v2), constant in free flight (so the same at
    # the contact as at the start), and w = L / ((2/5) 2m r_a^2).
    x0 = np.asarray(batch.position[0])
    ang = 0.5 * m * np.cross(x0[0] - x0[1], g)
    r_a = 2 ** (1 / 3) * d / 2
    w_expected = ang / (0.4 * 2 * m * r_a**2)
    assert abs(w_expected[2]) > 1e3  # an oblique merge really spins the agglomerate
    np.testing.assert_allclose(np.asarray(s.spin[0, 0]), w_expected, rtol=1e-9,
                               atol=1e-9 * abs(w_expected[2]))


def test_unequal_pair_merges_into_the_heavier_slot():
    """The agglomerate takes the heavier body's slot (here slot 1, so not the lower
    index): its centre moves least. Mass, primaries and momentum are conserved, the
    merged centre is the centre of mass at impact (PHYSICS.md 6), and the lighter
    slot is dead with nothing left moving in it."""
    cfg = jc.Config(dim=3, box=(1e-3,) * 3, dt=1e-6, capacity=2, drag="none",
                    criterion="kh_impulse")
    p = no_fluid(dim=3, gravity=False, restitution=E, friction=0.3)
    r = np.array([0.4e-6, 0.5e-6])
    m = RHO * 4.0 / 3.0 * math.pi * r**3
    v = 0.05  # closing speed, well below v_crit of the pair (~0.15 m/s)
    gap = 0.3 * v * cfg.dt
    x0 = np.array([[0.5e-3 - r[0] - gap / 2, 0.5e-3, 0.5e-3],
                   [0.5e-3 + r[1] + gap / 2, 0.5e-3, 0.5e-3]])
    v0 = np.array([[v * m[1] / m.sum(), 0.0, 0.0], [-v * m[0] / m.sum(), 0.0, 0.0]])
    st = jc.init_state(cfg, p, x0, r, velocity=v0)
    s, tot, _ = compiled_rollout(cfg, 3)(p, st, jc.allocate(cfg, st))
    assert int(tot.merges) == 1
    assert np.asarray(s.alive).tolist() == [False, True]
    assert np.asarray(s.n_primary).tolist() == [0, 2]
    assert float(s.mass[1]) == pytest.approx(m.sum(), rel=1e-12)
    assert float(s.radius[1]) == pytest.approx((r**3).sum() ** (1 / 3), rel=1e-12)
    # Zero total momentum at the start: the agglomerate is at rest at the centre of
    # mass, which did not move.
    np.testing.assert_allclose(np.asarray(s.velocity), 0.0, atol=1e-12 * v)
    com = (m[:, None] * x0).sum(0) / m.sum()
    np.testing.assert_allclose(np.asarray(s.position[1]), com, rtol=0, atol=1e-9 * r[0])
    np.testing.assert_array_equal(np.asarray(s.spin[0]), 0.0)


def _outcomes_from(cfg, batch):
    one = jax.tree.map(lambda a: a[0], batch)
    lst = jc.allocate(cfg, one.replace(radius=one.radius * 1.5,
                                       velocity=one.velocity * 50))
    return batched_rollout(cfg, 4)(P, batch, lst)


# ---------------------------------------------------------------- many merges
def _cohesive_box(n=200, seed=0, hamaker=A):
    box = (200e-6, 200e-6)
    cfg = jc.Config(dim=2, box=box, dt=2e-5, capacity=n, drag="none",
                    criterion="kh_impulse", pair_capacity=8 * n)
    p = no_fluid(gravity=False, restitution=0.5, friction=0.3, hamaker=hamaker,
                 contact_distance=0.2e-9)
    rng = np.random.default_rng(seed)
    r = rng.uniform(1.5e-6, 2.5e-6, n)
    pos = initial.place(r, box, rng=seed)
    vel = rng.normal(0, 0.3, (n, 2))
    return cfg, p, jc.init_state(cfg, p, pos, r, velocity=vel)


def test_mass_and_momentum_through_hundreds_of_merges():
    cfg, p, st = _cohesive_box()
    res = jc.simulate.run(cfg, p, st, 1000, chunk_steps=500, record_every=100)
    s = res.state
    alive = np.asarray(s.alive)
    m = np.asarray(s.mass)
    assert int(res.totals.merges) >= 100
    assert int(np.asarray(s.n_primary)[alive].sum()) == 200
    m0 = float(np.asarray(st.mass).sum())
    assert float(m[alive].sum()) == pytest.approx(m0, rel=1e-14)
    # Momentum: the walls are the only external impulse (no gravity, no drag).
    dp = np.asarray(jc.step.total_momentum(s) - jc.step.total_momentum(st))
    scale = float(np.sum(np.asarray(st.mass)[:, None] * np.abs(np.asarray(
        st.velocity))))
    np.testing.assert_allclose(dp, np.asarray(res.totals.wall_impulse),
                               atol=1e-12 * scale)
    # Observables of the paper's Figs. 6 and 7 are recorded.
    fr = res.frames
    assert np.all(np.diff(fr["collisions"]) >= 0) and np.all(np.diff(fr["merges"]) >= 0)
    assert fr["merges"][-1] == int(res.totals.merges)
    assert fr["collisions"][-1] >= fr["merges"][-1]
    assert fr["cohesive_impulse"].shape == (10, 200)
    values, counts = agglomerate.size_distribution(s)
    assert int((values * counts).sum()) == 200


def test_permutation_gives_same_statistics():
    cfg, p, st = _cohesive_box(n=60, seed=4)
    perm = np.random.default_rng(1).permutation(60)
    st2 = jax.tree.map(lambda a: a[perm] if a.ndim and a.shape[0] == 60 else a, st)
    lst, lst2 = jc.allocate(cfg, st), jc.allocate(cfg, st2)
    f = compiled_rollout(cfg, 600)
    s1, t1, _ = f(p, st, lst)
    s2, t2, _ = f(p, st2, lst2)
    assert int(t1.merges) > 5
    assert int(t1.merges) == int(t2.merges)
    assert int(t1.pair_collisions) == int(t2.pair_collisions)
    sizes = lambda s: sorted(np.asarray(s.n_primary)[np.asarray(s.alive)].tolist())
    assert sizes(s1) == sizes(s2)


def test_a_dc_invariance_of_trajectories():
    """(A, D_c) -> (4A, 2 D_c) gives the same trajectory (PHYSICS.md 10.13)."""
    cfg, p, st = _cohesive_box(n=60, seed=4)
    lst = jc.allocate(cfg, st)
    f = compiled_rollout(cfg, 600)
    s1, t1, _ = f(p, st, lst)
    q = p.replace(hamaker=4 * p.hamaker, contact_distance=2 * p.contact_distance)
    s2, t2, _ = f(q, st, lst)
    assert int(t1.merges) == int(t2.merges) > 0
    # A / D_c^2 is formed as a ratio, and scaling by powers of two is exact.
    np.testing.assert_array_equal(np.asarray(s1.position), np.asarray(s2.position))


def test_relaxed_merge_count_gradient_matches_fd():
    """100 steps, 40 bodies, ~20 merges: d(soft merge count)/d ln A by autodiff equals
    central differences (the event sequence is the same at +-h)."""
    cfg, p, st = _cohesive_box(n=40, seed=7)
    lst = jc.allocate(cfg, st)
    step = jc.make_step(cfg)

    def soft(log_a):
        q = p.replace(hamaker=jnp.exp(log_a), stick_temperature=jnp.asarray(0.5))
        tot = rollout(step, q, st, lst, 100)[2]
        return tot.merges_soft, tot.merges, tot.pair_collisions

    f = jax.jit(soft)
    la = jnp.log(jnp.asarray(A))
    g = float(jax.jit(jax.grad(lambda x: soft(x)[0]))(la))
    h = 1e-6
    up, dn, mid = f(la + h), f(la - h), f(la)
    assert int(mid[2]) > 3
    assert [int(up[1]), int(up[2])] == [int(mid[1]), int(mid[2])] == [int(dn[1]),
                                                                       int(dn[2])]
    fd = (float(up[0]) - float(dn[0])) / (2 * h)
    assert g > 0  # stronger cohesion, more (soft) merges
    assert g == pytest.approx(fd, rel=1e-6)


def test_growth_past_cutoff_reallocates():
    """A cutoff that covers the primaries but not the agglomerates: the step flags
    CUTOFF_TOO_SMALL and `run` regrows the list and repeats the chunk."""
    cfg, p, st = _cohesive_box(n=200, seed=2)
    vel = np.asarray(st.velocity) * 0.05
    reach = 2 * np.linalg.norm(vel, axis=1).max() * cfg.dt
    cfg = cfg.replace(cutoff=2 * 2.5e-6 * 1.05 + 2 * reach, skin=1e-6)
    st = jc.init_state(cfg, p, np.asarray(st.position), np.asarray(st.radius),
                       velocity=vel)
    res = jc.simulate.run(cfg, p, st, 1000, chunk_steps=250, record_every=0)
    assert res.reallocations >= 1
    assert int(res.totals.merges) > 10
    assert int(res.totals.status) == 0
    # The regrown run equals one that had room from the start (a cutoff covering the
    # largest agglomerate of the whole run), as test_ensemble's overflow check does.
    roomy_cut = 2 * 1.1 * float(np.asarray(res.state.radius).max()) + 2 * reach
    roomy = jc.simulate.run(cfg.replace(cutoff=roomy_cut), p, st, 1000, chunk_steps=250,
                            record_every=0)
    assert roomy.reallocations == 0 and int(roomy.totals.status) == 0
    for name in ("merges", "pair_collisions", "wall_collisions"):
        assert int(getattr(res.totals, name)) == int(getattr(roomy.totals, name)), name
    np.testing.assert_array_equal(np.asarray(res.state.alive),
                                  np.asarray(roomy.state.alive))
    np.testing.assert_array_equal(np.asarray(res.state.n_primary),
                                  np.asarray(roomy.state.n_primary))
    np.testing.assert_allclose(np.asarray(res.state.position),
                               np.asarray(roomy.state.position), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(res.state.velocity),
                               np.asarray(roomy.state.velocity), rtol=0, atol=1e-12)


def test_large_travel_per_step_hits_and_misses_exactly():
    """Travel per step of 1 and 2 contact distances R: a pass at impact parameter
    1.1 R is no collision (the gap's local Taylor model has a spurious root there),
    and a hit at 0.5 R happens at the true contact point: frictionless, the struck
    sphere leaves along the line of centres at impact (exact time of impact)."""
    cfg = CFG["kh_impulse"]
    d = 2e-6
    big_r = d  # contact distance r_i + r_j
    c = np.full(3, 0.5e-3)
    states, normals = [], []
    for travel in (1.0, 2.0):
        v = travel * big_r / cfg.dt
        for b in (1.1 * big_r, 0.5 * big_r):
            xc = np.sqrt(max(big_r**2 - b**2, 0.0))
            x0 = c + np.array([-xc - 1.5 * v * cfg.dt, b, 0.0])
            states.append(jc.init_state(cfg, P, [x0, c], d / 2,
                                        velocity=[[v, 0, 0], [0, 0, 0]]))
            normals.append(np.array([xc, -b, 0.0]) / big_r)
    batch = jax.tree.map(lambda *a: jnp.stack(a), *states)
    q = P.replace(friction=jnp.zeros_like(P.friction))
    one = jax.tree.map(lambda a: a[0], batch)
    lst = jc.allocate(cfg, one.replace(velocity=one.velocity * 50))
    s, tot = batched_rollout(cfg, 4)(q, batch, lst)
    np.testing.assert_array_equal(np.asarray(tot.pair_collisions), [0, 1, 0, 1])
    vel = np.asarray(s.velocity)
    v0 = np.asarray(batch.velocity)
    np.testing.assert_array_equal(vel[[0, 2]], v0[[0, 2]])
    for k in (1, 3):
        struck = vel[k, 1]
        n_true = normals[k]
        assert struck @ n_true > 0
        np.testing.assert_allclose(np.cross(struck, n_true), 0.0,
                                   atol=1e-9 * np.linalg.norm(struck))

"""The energy-based JKR cohesion law (docs/physics.md 15) against independent references.

The reference is a NumPy integration of a head-on pair written from the JKR equations
alone (Johnson, Kendall & Roberts 1971), not from the law's code:

* the force-overlap curve from its two parametric equations in the contact radius a,
  delta(a) = a^2/R* - sqrt(2 pi w a / E*), F(a) = 4 E* a^3 / (3 R*) - sqrt(8 pi w E* a^3),
  on the stable branch a >= a_f (the fixed-grip break, d delta / d a = 0), with the
  work of adhesion w = 2 gamma, gamma = A / (24 pi D_c^2) (Israelachvili);
* the relative motion m* delta'' = -F(delta) integrated with velocity Verlet and small
  explicit steps from first touch (delta = 0, where the contact snaps in) at the
  impact speed, until the overlap falls below delta_f (separated: the outgoing speed
  is interpolated at delta_f) or the pair turns back inside the tensile branch
  (stuck: it oscillates in the adhesive well for ever, no elastic loss);
* the restitution e applied to the outgoing elastic-adhesive speed as the law
  defines it (the viscous/plastic loss acts on the whole impact): v+ = e v_sep.

The sticking speed of the reference is found by bisection on the stuck/escaped outcome.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcoh as jc
from jaxcoh import cohesion

RADIUS = 0.5e-6  # 1 um TiO2
E_TRUE = 0.83
RHO = 4230.0


def pair_quantities(params, radius=RADIUS):
    m = jc.state.sphere_mass(radius, RHO)
    return dict(m_eff=m / 2, r_eff=radius / 2, e_star=float(params.effective_modulus),
                w=2 * float(params.hamaker) / (24 * math.pi
                                               * float(params.contact_distance) ** 2),
                m=m)


class Reference:
    """JKR head-on pair, integrated in NumPy (see the module docstring)."""

    def __init__(self, m_eff, r_eff, e_star, w, v_max=1.0, n=400_001, **_):
        self.m, self.r, self.e, self.w = m_eff, r_eff, e_star, w
        self.a_f = (math.pi * w * r_eff**2 / (8 * e_star)) ** (1 / 3)
        # Largest contact radius the fastest impact reaches (Hertz overlap, x2 margin).
        d_max = (15 * m_eff * v_max**2 / (16 * e_star * math.sqrt(r_eff))) ** 0.4
        a_max = math.sqrt(r_eff * 4 * d_max) + 4 * self.a_f
        a = np.linspace(self.a_f, a_max, n)
        self.delta = a**2 / r_eff - np.sqrt(2 * math.pi * w * a / e_star)
        self.force = 4 * e_star * a**3 / (3 * r_eff) - np.sqrt(8 * math.pi * w * e_star
                                                                * a**3)
        assert np.all(np.diff(self.delta) > 0)  # the stable branch is monotonic
        self.delta_f = self.delta[0]

    def work(self):
        """-integral of F d delta over the tensile branch from delta_f to 0 (trapezoid)."""
        k = np.searchsorted(self.delta, 0.0)
        d = np.append(self.delta[:k], 0.0)
        f = np.append(self.force[:k], np.interp(0.0, self.delta, self.force))
        return -float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(d)))

    def separation_speed(self, v0, steps_per_contact=3000):
        """Outgoing elastic-adhesive speed at impact speeds v0 (0 where the pair sticks)."""
        v0 = np.atleast_1d(np.asarray(v0, float))
        # Hertz contact time at the slowest impact sets the step.
        t_c = 2.868 * (self.m**2 / (self.r * self.e**2 * v0.min())) ** 0.2
        dt = t_c / steps_per_contact
        x = np.zeros_like(v0)  # overlap
        u = v0.copy()  # d overlap / dt
        acc = -np.interp(x, self.delta, self.force) / self.m
        out = np.full_like(v0, np.nan)
        live = np.ones(v0.shape, bool)
        for _ in range(60 * steps_per_contact):
            x_new = x + u * dt + 0.5 * acc * dt**2
            acc_new = -np.interp(x_new, self.delta, self.force) / self.m
            u_new = u + 0.5 * (acc + acc_new) * dt
            sep = live & (x_new < self.delta_f)
            if sep.any():  # interpolate the speed at the break point
                frac = (x[sep] - self.delta_f) / (x[sep] - x_new[sep])
                out[sep] = -(u[sep] + frac * (u_new[sep] - u[sep]))
            stuck = live & ~sep & (u < 0) & (u_new >= 0) & (x_new < 0)
            out[stuck] = 0.0
            live &= ~(sep | stuck)
            x, u, acc = x_new, u_new, acc_new
            if not live.any():
                return out
        raise AssertionError("reference integration did not finish")

    def critical_speed(self, lo, hi, rounds=5, k=8):
        """Bisection (k-section, vectorised) on stuck vs escaped."""
        for _ in range(rounds):
            v = np.linspace(lo, hi, k + 2)[1:-1]
            stuck = self.separation_speed(v) == 0.0
            lo = v[stuck].max() if stuck.any() else lo
            hi = v[~stuck].min() if (~stuck).any() else hi
        return 0.5 * (lo + hi), hi - lo


@pytest.fixture(scope="module")
def truth():
    return jc.Params.tio2(2, restitution=E_TRUE)


@pytest.fixture(scope="module")
def ref(truth):
    return Reference(**pair_quantities(truth))


def law_rebound(params, v, radius=RADIUS, law=None):
    """v+ of a head-on pair of equal spheres from the law's applied impulse."""
    law = law or cohesion.JKR()
    m = jnp.asarray(jc.state.sphere_mass(radius, RHO), jnp.result_type(v))
    r = jnp.asarray(radius, m.dtype)
    e = params.restitution
    j = law.applied_impulse(params, m, m, r, r, v, e, None)
    return e * v - j / (m / 2)


def test_work_of_the_force_overlap_curve_is_the_law_constant(truth, ref):
    q = pair_quantities(truth)
    law = cohesion.JKR()
    w_law = float(jnp.exp(law.log_work(truth, q["m"], q["m"], RADIUS, RADIUS)))
    assert ref.work() == pytest.approx(w_law, rel=1e-4)
    gamma = q["w"] / 2
    c_w = ref.work() / (gamma**5 * q["r_eff"] ** 4 / q["e_star"] ** 2) ** (1 / 3)
    assert c_w == pytest.approx(22.516, abs=2e-3)
    # v_crit^2 = 2 W / m* in closed form.
    vc = float(law.critical_velocity(truth, q["m"], q["m"], RADIUS, RADIUS))
    assert vc == pytest.approx(math.sqrt(2 * ref.work() / q["m_eff"]), rel=1e-4)


def test_integrated_head_on_pair_gives_v_crit_and_rebound(truth, ref):
    q = pair_quantities(truth)
    law = cohesion.JKR()
    vc_law = float(law.critical_velocity(truth, q["m"], q["m"], RADIUS, RADIUS))
    vc_ref, width = ref.critical_speed(0.5 * vc_law, 2.0 * vc_law)
    assert width < 0.002 * vc_ref
    assert vc_law == pytest.approx(vc_ref, rel=0.02)
    v = vc_ref * np.array([1.2, 1.3, 1.5, 2.0, 3.0, 5.0, 10.0, 20.0])
    expect = E_TRUE * ref.separation_speed(v)
    got = np.asarray(law_rebound(truth, jnp.asarray(v)))
    np.testing.assert_allclose(got, expect, rtol=0.03)
    # e_eff -> e far above v_crit; below v_crit both stick.
    assert got[-1] / v[-1] == pytest.approx(E_TRUE, rel=2e-3)
    below = vc_ref * np.array([0.5, 0.9, 0.97])
    np.testing.assert_array_equal(ref.separation_speed(below), 0.0)
    np.testing.assert_allclose(np.asarray(law_rebound(truth, jnp.asarray(below))), 0.0,
                               atol=1e-12 * vc_ref)


def test_rebound_gradients_equal_central_differences(truth):
    """d v+ / d(e, A, D_c) (and of the margin) above v_crit, float64."""
    law = cohesion.JKR()
    q = pair_quantities(truth)
    vc = float(law.critical_velocity(truth, q["m"], q["m"], RADIUS, RADIUS))
    v = jnp.asarray(vc * np.array([1.05, 1.5, 3.0]))
    theta = np.array([E_TRUE, float(truth.hamaker), float(truth.contact_distance)])

    def f(th):
        p = truth.replace(restitution=th[0], hamaker=th[1], contact_distance=th[2])
        m = jc.state.sphere_mass(RADIUS, RHO)
        return jnp.concatenate([law_rebound(p, v),
                                law.stick_margin(p, m, m, RADIUS, RADIUS, v)])

    jac = np.asarray(jax.jacfwd(f)(jnp.asarray(theta)))
    jac_rev = np.asarray(jax.jacrev(f)(jnp.asarray(theta)))
    np.testing.assert_allclose(jac_rev, jac, rtol=1e-12)
    fd = np.zeros_like(jac)
    for k in range(3):
        h = 1e-6 * theta[k]
        dx = np.zeros(3)
        dx[k] = h
        fd[:, k] = (np.asarray(f(jnp.asarray(theta + dx)))
                    - np.asarray(f(jnp.asarray(theta - dx)))) / (2 * h)
    np.testing.assert_allclose(jac, fd, rtol=1e-6)
    assert np.all(np.abs(jac[:3]) > 0)
    # A and D_c only through kappa: d/d ln D_c = -2 d/d ln A.
    np.testing.assert_allclose(jac[:, 2] * theta[2], -2 * jac[:, 1] * theta[1],
                               rtol=1e-10)
    # Below v_crit and at zero approach speed: finite (zero) gradients.
    p_below = jnp.asarray(vc * np.array([0.0, 0.5, 1.0]))
    g = jax.jacfwd(lambda th: law_rebound(truth.replace(restitution=th[0],
                                                        hamaker=th[1]), p_below))(
        jnp.asarray(theta[:2]))
    assert np.all(np.isfinite(np.asarray(g)))


def test_float32_finite_and_matches_float64(truth):
    law = cohesion.JKR()
    q = pair_quantities(truth)
    vc = float(law.critical_velocity(truth, q["m"], q["m"], RADIUS, RADIUS))
    v64 = vc * np.array([0.3, 0.99, 1.01, 1.2, 2.0, 10.0, 100.0])
    out = {}
    for dt in (np.float32, np.float64):
        p = jax.tree.map(lambda a, dt=dt: jnp.asarray(a, dt), truth)
        m = jnp.asarray(q["m"], dt)
        r = jnp.asarray(RADIUS, dt)
        v = jnp.asarray(v64, dt)
        vals = [law_rebound(p, v), law.cohesive_impulse(p, m, m, r, r, v) / (m * vc),
                law.stick_margin(p, m, m, r, r, v),
                law.critical_velocity(p, m, m, r, r)[None]]
        for a in vals:
            assert a.dtype == dt
            assert np.all(np.isfinite(np.asarray(a)))
        out[dt] = np.concatenate([np.asarray(a, np.float64) for a in vals])
    np.testing.assert_allclose(out[np.float32], out[np.float64], rtol=2e-5,
                               atol=2e-5 * vc)


# ------------------------------------------------------------------ full steps
def test_full_step_sticks_below_and_rebounds_above_v_crit(truth):
    """Head-on pairs in the engine (``cohesion="jkr"``, merging on): 0.5 and 0.99 v_crit
    merge, 1.01 v_crit and faster rebound at e sqrt(v^2 - v_crit^2)."""
    from jaxcoh import calibrate as cal

    q = pair_quantities(truth)
    vc = float(cohesion.JKR().critical_velocity(truth, q["m"], q["m"], RADIUS, RADIUS))
    f = np.array([0.5, 0.99, 1.01, 1.2, 2.0, 5.0])
    cfg, states, n_steps = cal.rebound_setup("pair", f * vc, RADIUS, cohesion="jkr",
                                             criterion="kh_impulse")
    assert cfg.merge and isinstance(cohesion.resolve(cfg), cohesion.JKR)
    run = cal.model_run(cfg, states, n_steps, batched=True, prepare=cal.rebound_params)
    s, tot, _, status = jax.jit(run)(truth)
    assert int(status) == 0
    np.testing.assert_array_equal(np.asarray(tot.pair_collisions), 1)
    np.testing.assert_array_equal(np.asarray(tot.merges), [1, 1, 0, 0, 0, 0])
    rel = np.asarray(s.velocity[:, 1, 0] - s.velocity[:, 0, 0])[2:]
    v = f[2:] * vc
    np.testing.assert_allclose(rel, E_TRUE * np.sqrt(v**2 - vc**2), rtol=1e-6)


def test_fit_e_kappa_to_the_integrated_curve_recovers_v_crit(truth, ref):
    """Rebounds from the NumPy JKR integration (e applied to its outgoing speed): a
    Levenberg-Marquardt fit of e and kappa with the engine's JKR law from 30 % off
    recovers the reference's sticking speed within 5 %, and e."""
    from jaxcoh import calibrate as cal

    q = pair_quantities(truth)
    vc_law = float(cohesion.JKR().critical_velocity(truth, q["m"], q["m"], RADIUS,
                                                    RADIUS))
    vc_ref, _ = ref.critical_speed(0.5 * vc_law, 2.0 * vc_law)
    v = vc_ref * np.geomspace(1.05, 8.0, 10)
    data = E_TRUE * ref.separation_speed(v)
    pr = cal.rebound_problem("pair", v, data, RADIUS, cohesion="jkr")
    start = truth.replace(restitution=jnp.asarray(0.6), hamaker=1.3 * truth.hamaker)
    res = cal.fit(pr, start, ["e", "kappa"], n_starts=2)
    assert res.converged[res.best] and res.result[res.best] == "successful"
    p = res.params
    vc_fit = float(cohesion.JKR().critical_velocity(p, q["m"], q["m"], RADIUS, RADIUS))
    assert vc_fit == pytest.approx(vc_ref, rel=0.05)
    assert res.estimate["restitution"] == pytest.approx(E_TRUE, rel=0.01)
    # The ridge report reads the law's scalings: A and D_c only through A/D_c^2.
    u = cal.uncertainty(pr, p, ["e", "hamaker", "contact_distance"])
    assert "A/D_c^2" in u.report() and "jkr law" in u.report()

"""Brownian forcing (docs/physics.md 14): exact Ornstein-Uhlenbeck statistics.

Free 0.5 um TiO2 spheres in air (no gravity, Stokes drag) on a lattice 10 um apart,
so they never meet over the test (Brownian travel < 0.1 um): every particle is an
independent OU process, and each check compares a sample statistic with its closed
form within 4 standard errors of that sample (the error is computed, not guessed).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcoh as jc
from jaxcoh import coagulation, fluid
from jaxcoh.params import BOLTZMANN
from jaxcoh.simulate import rollout

RADIUS = 0.25e-6
SPACING = 10e-6
SIDE = 7  # 343 particles


def _setup(dt_over_tau, cunningham=False, maxwell=False, seed=0, side=SIDE):
    p = jc.Params.tio2(dim=3, gravity=np.zeros(3))
    tau = float(fluid.relaxation_time(p, jnp.asarray(RADIUS)))
    if cunningham:
        tau *= float(fluid.cunningham(2 * RADIUS, float(p.mean_free_path)))
    g = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = (g + 0.5) * SPACING
    cfg = jc.Config(dim=3, box=(side * SPACING,) * 3, dt=dt_over_tau * tau,
                    capacity=len(pos), drag="stokes", brownian=True,
                    cunningham=cunningham, criterion="none", cohesion="none")
    st = jc.init_state(cfg, p, pos, RADIUS, seed=seed)
    s2 = BOLTZMANN * float(p.temperature) / float(st.mass[0])
    if maxwell:
        v = np.random.default_rng(seed).normal(size=pos.shape) * math.sqrt(s2)
        st = st.replace(velocity=jnp.asarray(v))
    nbrs = jc.allocate(cfg, st, cutoff=4e-6)
    return cfg, p, st, nbrs, tau, s2


def _trajectory(cfg, p, st, nbrs, n_steps):
    step = jc.make_step(cfg)
    obs = lambda s, t: dict(x=s.position, v=s.velocity, status=t.status,  # noqa: E731
                            pairs=t.pair_collisions)
    f = jax.jit(lambda p, s: rollout(step, p, s, nbrs, n_steps, 1, obs))
    _, _, _, rec = f(p, st)
    assert int(rec["status"][-1]) == 0 and int(rec["pairs"][-1]) == 0
    return np.asarray(rec["x"]), np.asarray(rec["v"])


def _within(sample, expected, n_sigma=4.0):
    """Mean of ``sample`` equals ``expected`` within n_sigma standard errors."""
    sample = np.ravel(sample)
    se = sample.std(ddof=1) / math.sqrt(sample.size)
    assert abs(sample.mean() - expected) < n_sigma * se, (sample.mean(), expected, se)
    return se / expected


def test_equilibrium_velocity_variance_is_kt_over_m():
    """From rest, dt = 3 tau (exact at any dt), 200 steps: the per-component velocity
    variance after 5 steps is kT/m. Samples at different steps are independent to
    e^-6 (velocity correlation e^(-dt/tau) squared), so 195 x 343 x 3 samples give a
    standard error of 0.4 %."""
    cfg, p, st, nbrs, tau, s2 = _setup(3.0)
    _, v = _trajectory(cfg, p, st, nbrs, 200)
    rel = _within(v[5:] ** 2, s2)
    assert rel < 0.006


def test_msd_diffusive_limit_is_2dt():
    """Equilibrium start, dt = 20 tau, 200 steps cut into 10 windows of 400 tau: the
    window displacements are independent (velocity memory tau << 400 tau), giving
    10 x 343 x 3 samples (1.8 % standard error). Their mean square equals the exact
    OU value 2 D (t - tau (1 - e^(-t/tau))), which is 2 D t to 0.25 % (below the
    sample error), with D = kT / (3 pi mu d) from the coagulation module."""
    cfg, p, st, nbrs, tau, s2 = _setup(20.0, maxwell=True)
    x, _ = _trajectory(cfg, p, st, nbrs, 200)
    x = np.concatenate([np.asarray(st.position)[None], x])
    disp = x[20::20] - x[:-20:20]
    d = float(coagulation.diffusion_coefficient(p, 2 * RADIUS))
    assert d == pytest.approx(s2 * tau, rel=1e-12)
    t = 20 * cfg.dt
    exact = 2 * d * (t - tau * (1 - math.exp(-t / tau)))
    _within(disp**2, exact)
    _within(disp**2, 2 * d * t, n_sigma=4.0 + 0.0025 / 0.018)


def test_msd_ballistic_limit_is_kt_over_m_t2():
    """Equilibrium start, dt = tau / 50, 600 steps; one-step displacements taken every
    150 steps (3 tau apart, so nearly independent): 4 x 343 x 3 samples, 2 % error.
    Their mean square is (kT/m) t^2 to t / (3 tau) = 0.7 %; also checked against the
    exact OU value."""
    cfg, p, st, nbrs, tau, s2 = _setup(0.02, maxwell=True)
    x, _ = _trajectory(cfg, p, st, nbrs, 600)
    x = np.concatenate([np.asarray(st.position)[None], x])
    disp = x[1::150][:4] - x[0::150][:4]
    t = cfg.dt
    d = s2 * tau
    _within(disp**2, 2 * d * (t - tau * (1 - math.exp(-t / tau))))
    _within(disp**2, s2 * t * t, n_sigma=4.0 + 0.007 / 0.02)


def test_cunningham_diffusion_uses_the_slip_corrected_mobility():
    """With Cunningham slip the drag rate drops by C_c, and D = kT C_c / (3 pi mu d):
    long-time MSD as in the diffusive test (dt = 20 tau_slip, 10 windows)."""
    cfg, p, st, nbrs, tau, s2 = _setup(20.0, cunningham=True, maxwell=True, seed=3)
    x, _ = _trajectory(cfg, p, st, nbrs, 200)
    x = np.concatenate([np.asarray(st.position)[None], x])
    disp = x[20::20] - x[:-20:20]
    d = float(coagulation.diffusion_coefficient(p, 2 * RADIUS, cunningham=True))
    assert d == pytest.approx(s2 * tau, rel=1e-12)
    t = 20 * cfg.dt
    _within(disp**2, 2 * d * (t - tau * (1 - math.exp(-t / tau))))


def test_noise_is_reproducible_and_differentiable_in_temperature():
    """Same key, same path; the key advances; d<x^2>/dT by reparameterisation equals
    central finite differences (fixed noise), and the T = 0 run is deterministic.
    27 particles, 3 steps. The derivative is forward mode (``jax.jvp``, as the
    least-squares fits take their Jacobians): the Brownian path has no custom
    derivative rules and no loops, so reverse mode is the transpose of this same
    linear map (reverse mode through the step: tests/test_calibrate_gradients.py);
    its trace and compile took 27 s (of this test's 53), the forward one's 8 s."""
    cfg, p, st, nbrs, tau, s2 = _setup(3.0, side=3)
    step = jc.make_step(cfg)

    def msd(temp):
        s, _, _, _ = rollout(step, p.replace(temperature=temp), st, nbrs, 3,
                             checkpoint=False)
        return jnp.sum((s.position - st.position) ** 2)

    f = jax.jit(msd)
    a, b = f(jnp.asarray(293.15)), f(jnp.asarray(293.15))
    assert float(a) == float(b) > 0
    s1, _, _ = jax.jit(step)(p, st, nbrs)
    assert not np.array_equal(np.asarray(s1.key), np.asarray(st.key))
    g = float(jax.jit(lambda t: jax.jvp(msd, (t,), (jnp.ones_like(t),))[1])(
        jnp.asarray(293.15)))
    h = 1.0
    fd = (float(f(jnp.asarray(294.15))) - float(f(jnp.asarray(292.15)))) / (2 * h)
    assert g == pytest.approx(fd, rel=1e-6)
    assert g == pytest.approx(float(a) / 293.15, rel=1e-6)  # <x^2> ~ T
    assert float(f(jnp.asarray(0.0))) == 0.0


def test_bridge_variance_limits():
    """The unresolved (bridge) part of the in-step Brownian path: the full Brownian
    bridge 2 D s in the diffusive limit, a vanishing c^2/4 share of it in the
    ballistic one, finite and monotone in between (docs/physics.md 14)."""
    s2, lam = 2.0, 3.0
    for c in (1e4, 1e6):
        s = c / lam
        assert float(fluid.bridge_variance(jnp.asarray(lam), jnp.asarray(s), s2)) == \
            pytest.approx(2 * s2 / lam * s, rel=3 / c)
    for c in (1e-8, 1e-5, 1e-3):
        s = c / lam
        var = float(fluid.bridge_variance(jnp.asarray(lam), jnp.asarray(s), s2))
        assert var == pytest.approx(2 * s2 / lam * s * c * c / 4, rel=2 * c)
    cs = jnp.logspace(-7, 5, 200)
    w = fluid.bridge_variance(jnp.full_like(cs, lam), cs / lam, s2) / (2 * s2 / lam *
                                                                       cs / lam)
    assert bool(jnp.all(jnp.isfinite(w))) and bool(jnp.all(jnp.diff(w) > 0))
    assert float(w[-1]) < 1.0

"""Gradients through cohesive rollouts, as calibration uses them (float64): reverse
mode against ``check_grads`` and central differences over hundreds of steps, finite
at the singular points, and the relaxed merge count of an ensemble.

Apart from ``test_calibrate.py`` so that the two heavy files run on both workers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxcoh as jc
from jaxcoh import calibrate as cal
from jaxcoh.simulate import rollout

E_TRUE = 0.83


# ------------------------------------------------------------------ gradients
def cohesive_system(capacity=4, gravity=False, seed=0):
    """Three 10 um spheres with drag and cohesion, head-on-ish, one dead slot."""
    cfg = jc.Config(dim=2, box=(100e-6, 100e-6), dt=1e-5, capacity=capacity,
                    n_rounds=3, wall_rounds=1)
    g = np.array([0.0, -9.81]) if gravity else np.zeros(2)
    p = jc.Params.tio2(2, restitution=E_TRUE, gravity=g)
    pos = np.array([[30e-6, 50e-6], [52e-6, 51e-6], [75e-6, 48e-6]])
    vel = np.array([[0.2, 0.0], [-0.1, 0.02], [-0.25, 0.05]])
    s = jc.init_state(cfg, p, pos, 5e-6, velocity=vel)
    return cfg, p, s


def theta_loss(cfg, p, s, n_steps):
    """f(theta), theta = (e, kappa factor, velocity factor): a scalar of the end."""
    nbrs = jc.allocate(cfg, s)
    step = jc.make_step(cfg)

    def run(theta):
        q = p.replace(restitution=theta[0], hamaker=theta[1] * p.hamaker)
        s1, _, tot, _ = rollout(step, q, s.replace(velocity=theta[2] * s.velocity),
                                nbrs, n_steps)
        w = jnp.arange(1.0, cfg.capacity + 1)[:, None]
        val = jnp.sum(w * s1.position) * 1e4 + jnp.sum(w * s1.velocity)
        return val, tot

    return jax.jit(run)


def test_check_grads_20_step_cohesive_rollout():
    cfg, p, s = cohesive_system()
    run = theta_loss(cfg, p, s, 20)
    theta = jnp.asarray([E_TRUE, 1.0, 1.0])
    _, tot = run(theta)
    assert int(tot.pair_collisions) >= 2  # the gradient goes through collisions
    check_grads(lambda t: run(t)[0], (theta,), order=1, modes=("rev",), eps=1e-6,
                atol=1e-6, rtol=1e-6)


def test_gradient_equals_central_fd_500_steps():
    cfg, p, s = cohesive_system(capacity=4, gravity=False)
    run = theta_loss(cfg, p, s, 500)
    theta = np.array([E_TRUE, 1.0, 1.0])
    g = np.asarray(jax.grad(lambda t: run(t)[0])(jnp.asarray(theta)))
    _, tot0 = run(jnp.asarray(theta))
    assert int(tot0.pair_collisions) + int(tot0.wall_collisions) >= 5
    h = 1e-6
    fd = np.zeros(3)
    for k in range(3):
        dx = np.zeros(3)
        dx[k] = h
        fp, tp = run(jnp.asarray(theta + dx))
        fm, tm = run(jnp.asarray(theta - dx))
        for name in ("pair_collisions", "wall_collisions", "merges"):
            assert int(getattr(tp, name)) == int(getattr(tm, name)) == int(
                getattr(tot0, name)), name  # same event sequence at x +- h
        fd[k] = (float(fp) - float(fm)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8 * np.abs(fd).max())


def test_gradients_finite_at_singular_points():
    """Zero tangential slip (head-on), zero approach speed (touching at rest) and dead
    slots: no NaN in any gradient."""
    cfg = jc.Config(dim=2, box=(100e-6, 100e-6), dt=1e-5, capacity=6, n_rounds=2,
                    wall_rounds=1)
    p = jc.Params.tio2(2, restitution=E_TRUE, gravity=np.zeros(2))
    pos = np.array([[20e-6, 30e-6], [40e-6, 30e-6],      # head-on pair
                    [40e-6, 70e-6], [50e-6, 70e-6]])     # touching, at rest
    vel = np.array([[0.3, 0.0], [-0.3, 0.0], [0.0, 0.0], [0.0, 0.0]])
    s = jc.init_state(cfg, p, pos, 5e-6, velocity=vel)
    nbrs = jc.allocate(cfg, s)
    step = jc.make_step(cfg)

    def f(theta, v):
        q = p.replace(restitution=theta[0], hamaker=theta[1] * p.hamaker,
                      friction=theta[2])
        s1, _, tot, _ = rollout(step, q, s.replace(velocity=v), nbrs, 8)
        # Weighted per slot: plain sums of an equal-mass pair's positions and
        # velocities are conserved by the collision (no gradient to check).
        w = jnp.arange(1.0, cfg.capacity + 1)[:, None]
        val = jnp.sum(w * s1.position) * 1e4 + jnp.sum(w * s1.velocity)
        return val + tot.merges_soft, tot

    theta = jnp.asarray([E_TRUE, 1.0, 0.3])
    (val, tot), grads = jax.jit(jax.value_and_grad(f, argnums=(0, 1), has_aux=True))(
        theta, s.velocity)
    assert int(tot.pair_collisions) >= 1
    assert np.isfinite(float(val))
    for gr in grads:
        assert np.all(np.isfinite(np.asarray(gr)))
    # Finite is not enough: where the events do not change under +-h the gradient
    # equals central differences, through the zero-slip (head-on) collision too.
    fj = jax.jit(f)

    def fd(th, v):
        return float(fj(th, v)[0])

    h = 1e-6
    g_theta = np.asarray(grads[0])
    assert abs(g_theta[0]) > 1e-3  # the restitution moves the end state
    for k in range(3):
        d = jnp.zeros(3).at[k].set(h)
        assert int(fj(theta + d, s.velocity)[1].pair_collisions) == int(
            tot.pair_collisions)
        num = (fd(theta + d, s.velocity) - fd(theta - d, s.velocity)) / (2 * h)
        assert g_theta[k] == pytest.approx(num, rel=1e-5, abs=1e-8 * np.abs(
            g_theta).max()), k
    g_vel = np.asarray(grads[1])
    for i, k in ((0, 0), (0, 1), (1, 0), (1, 1)):  # the head-on pair, both axes
        d = jnp.zeros_like(s.velocity).at[i, k].set(h)
        num = (fd(theta, s.velocity + d) - fd(theta, s.velocity - d)) / (2 * h)
        assert g_vel[i, k] == pytest.approx(num, rel=1e-5, abs=1e-8 * np.abs(
            g_vel).max()), (i, k)
    # Dead slots take part in nothing: their velocities move nothing.
    np.testing.assert_array_equal(g_vel[4:], 0.0)


# ------------------------------------------------------------------ other observables
def test_agglomeration_soft_count_gradient_and_ensemble():
    """More cohesion, more (relaxed) merges; the ensemble mean is differentiable."""
    cfg, p, s = cohesive_system()
    p = p.replace(fluid_viscosity=jnp.asarray(1.81e-4))  # slow, sticky collisions
    s2 = jax.tree.map(lambda a: jnp.stack([a, a]), s)
    s2 = s2.replace(velocity=s2.velocity.at[1].multiply(0.5))
    pr = cal.agglomeration_problem(cfg, p, s2, [1e-4, 2e-4], [0.0, 1.0],
                                   record_every=10, ensemble=True)
    par = cal.Parametrization.create(["kappa"], p)

    def soft(z):
        return pr.predict(par.to_params(z, p))[-1]

    z0 = par.to_z(p)
    g = float(jax.grad(soft)(z0)[0])
    assert np.isfinite(g) and g > 0
    # The same slope by central differences of the ensemble's soft count (ln kappa).
    h = 1e-4
    fsoft = jax.jit(soft)
    num = (float(fsoft(z0 + h)) - float(fsoft(z0 - h))) / (2 * h)
    assert g == pytest.approx(num, rel=1e-4)

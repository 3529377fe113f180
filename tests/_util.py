"""Small helpers shared by the tests (not a test module).

Compiled rollouts are cached per (config, n_steps, record_every, observe), with the
parameters, state and neighbour list as arguments, so tests that share a set-up share
one compilation.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

import jaxcoh as jc
from jaxcoh.simulate import rollout


def no_fluid(dim=2, gravity=True, **kw):
    """Params with the fluid switched off (vacuum), optional gravity."""
    g = np.zeros(dim)
    if gravity:
        g[1] = -9.81
    base = dict(fluid_viscosity=0.0, fluid_density=0.0, friction=0.0, gravity=g)
    base.update(kw)
    return jc.Params.tio2(dim=dim, **base)


def ballistic_config(dim=2, box=None, dt=1e-3, capacity=1, **kw):
    box = box or (2.0,) * dim
    base = dict(drag="none", cohesion="none", criterion="none")
    base.update(kw)
    return jc.Config(dim=dim, box=box, dt=dt, capacity=capacity, **base)


@functools.cache
def compiled_rollout(config, n_steps, record_every=0, observe=None):
    """jit ``f(params, state, nbrs) -> (state, totals, records)`` (cached)."""
    step = jc.make_step(config)

    @jax.jit
    def f(p, s, n):
        s, _, tot, rec = rollout(step, p, s, n, n_steps, record_every, observe)
        return s, tot, rec

    return f


@functools.cache
def batched_rollout(config, n_steps):
    """jit ``f(params, states, nbrs) -> (states, totals)`` over a batch of states
    (vmapped ``compiled_rollout``; cached, so tests that batch the same set-up share
    one compilation)."""
    f = compiled_rollout(config, n_steps)
    return jax.jit(jax.vmap(lambda p, s, n: f(p, s, n)[:2], in_axes=(None, 0, None)))


def make_rollout(config, params, state, n_steps, record_every=0, observe=None):
    """``f(params, state) -> (state, totals, records)`` on a list allocated for state."""
    nbrs = jc.allocate(config, state)
    f = compiled_rollout(config, n_steps, record_every, observe)
    return lambda p, s: f(p, s, nbrs)


def with_arrays(state, position=None, velocity=None):
    """Replace the first rows of position / velocity by (traced) arrays."""
    pos = state.position
    vel = state.velocity
    if position is not None:
        pos = pos.at[: position.shape[0]].set(position)
    if velocity is not None:
        vel = vel.at[: velocity.shape[0]].set(velocity)
    return state.replace(position=pos, velocity=vel)


def central_fd(f, x, h):
    """Central finite differences of scalar f at x (numpy float64)."""
    x = np.asarray(x, float)
    g = np.zeros_like(x)
    for k in range(x.size):
        e = np.zeros_like(x)
        e.flat[k] = h
        g.flat[k] = (float(f(jnp.asarray(x + e))) - float(f(jnp.asarray(x - e)))) / (2 * h)
    return g


def observe_y(state, totals):
    """Height of slot 0 and the wall-collision count (for 1-particle tests)."""
    return state.position[0, 1], totals.wall_collisions


def eps(dtype):
    """Machine epsilon of a floating dtype (float32: 1.19e-7, float64: 2.22e-16)."""
    return float(jnp.finfo(dtype).eps)


def assert_floats_are(tree, dtype):
    """Every floating leaf of a pytree (params, state, totals) has ``dtype``."""
    for leaf in jax.tree.leaves(tree):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert jnp.asarray(leaf).dtype == dtype, (jnp.asarray(leaf).dtype, dtype)


def assert_same_to_rounding(got, want, name=""):
    """``got`` equals ``want`` as two XLA programs of the same arithmetic give it:
    floats to rtol 1e-12 and to 1e-12 of the field's largest value (a value that
    cancels to 0 in one program can come out 1e-19 in the other), other dtypes
    exactly."""
    got, want = np.asarray(got), np.asarray(want)
    if not np.issubdtype(want.dtype, np.floating):
        np.testing.assert_array_equal(got, want, name)
        return
    scale = float(np.max(np.abs(want))) if want.size else 0.0
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * scale, err_msg=name)

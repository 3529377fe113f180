"""resting.cancel, the Jacobi sweeps behind the resting contacts, against closed forms.

The walls cancel the part of a rate into them; a pair cancels its approach with
equal and opposite changes split by mass (the plastic impulse m* v_rel); a body at a
wall is immovable for its pairs, so a stack of k bodies settles one level a sweep.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcoh import broad, resting


def _pairs(i, j):
    return broad.Pairs(i=jnp.asarray(i), j=jnp.asarray(j), valid=jnp.ones(len(i), bool),
                       count=jnp.asarray(len(i)))


@functools.partial(jax.jit, static_argnames="sweeps")
def _cancel(q, n, touch, lo, hi, mass, pairs, sweeps):
    return resting.cancel(q, n, touch, lo, hi, mass, pairs, sweeps)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_stack_on_the_floor_settles_one_level_a_sweep(dtype):
    """Four equal bodies stacked on the floor, each accelerating at -g: after k - 1
    sweeps none accelerates into its support; the floor cancels the bottom body's g
    alone, and each pair carries the m g of the body it holds. One sweep fewer
    leaves the top body falling."""
    k, g, m = 4, 9.81, 2.5
    q = jnp.tile(jnp.asarray([0.0, -g], dtype), (k, 1))
    n = jnp.tile(jnp.asarray([0.0, 1.0], dtype), (k - 1, 1))  # from i (below) to j
    pairs = _pairs(np.arange(k - 1), np.arange(1, k))
    lo = jnp.zeros((k, 2), bool).at[0, 1].set(True)
    hi = jnp.zeros((k, 2), bool)
    mass = jnp.full((k,), m, dtype)
    touch = jnp.ones(k - 1, bool)
    q1, wall_dq, pair_fn = _cancel(q, n, touch, lo, hi, mass, pairs, k - 1)
    np.testing.assert_array_equal(np.asarray(q1), 0.0)
    want_wall = np.zeros((k, 2))
    want_wall[0, 1] = g
    np.testing.assert_allclose(np.asarray(wall_dq), want_wall, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(pair_fn), m * g, rtol=1e-6)
    q2, _, _ = _cancel(q, n, touch, lo, hi, mass, pairs, k - 2)
    np.testing.assert_allclose(np.asarray(q2[-1]), [0.0, -g], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(q2[:-1]), 0.0)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_walls_cancel_only_the_normal_part_into_them(dtype):
    """A body at the left wall moving into it and up keeps its upward part; one at
    the right wall moving away from it is left alone; the change is the wall's."""
    q = jnp.asarray([[-1.0, 2.0], [-3.0, 0.5]], dtype)
    lo = jnp.asarray([[True, False], [False, False]])
    hi = jnp.asarray([[False, False], [True, False]])
    no_pairs = _pairs(np.zeros(1, int), np.ones(1, int))
    n = jnp.asarray([[1.0, 0.0]], dtype)
    q1, wall_dq, pair_fn = _cancel(q, n, jnp.zeros(1, bool), lo, hi, jnp.ones(2, dtype),
                                   no_pairs, 8)
    np.testing.assert_array_equal(np.asarray(q1), [[0.0, 2.0], [-3.0, 0.5]])
    np.testing.assert_array_equal(np.asarray(wall_dq), [[1.0, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(np.asarray(pair_fn), 0.0)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_free_pair_stops_plastically_with_momentum_kept(dtype):
    """Two free bodies (masses 1 and 3) approaching head on at 1 and -1: both end at
    the centre-of-mass rate -0.5, and the pair's impulse is m* v_rel = 0.75 x 2."""
    q = jnp.asarray([[1.0, 0.0], [-1.0, 0.0]], dtype)
    mass = jnp.asarray([1.0, 3.0], dtype)
    none = jnp.zeros((2, 2), bool)
    q1, wall_dq, pair_fn = _cancel(q, jnp.asarray([[1.0, 0.0]], dtype), jnp.ones(1, bool),
                                   none, none, mass, _pairs([0], [1]), 8)
    np.testing.assert_allclose(np.asarray(q1), [[-0.5, 0.0], [-0.5, 0.0]], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(wall_dq), 0.0)
    np.testing.assert_allclose(np.asarray(pair_fn), [1.5], rtol=1e-6)


@pytest.mark.parametrize("columns_from", [None, 1])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_projection_puts_every_centre_at_least_r_from_the_walls(dtype, columns_from,
                                                                monkeypatch):
    """resting.project at the walls: a centre within the overlap tolerance of a wall
    (not counted as an overlap) and one beyond it (counted) both end exactly r from
    it; a free body and a dead slot inside a wall are left as they are, bit for
    bit; with no wall overlap at all nothing moves; the differentiated program gives
    the same values. ``columns_from`` 1: the step's program works on the walls column
    by column (as from fluid.COLUMNS_FROM bodies)."""
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        pytest.skip("float64 needs jax_enable_x64")
    from jaxcoh import fluid

    if columns_from is not None:
        monkeypatch.setattr(fluid, "COLUMNS_FROM", columns_from)
    r, tol = 0.1, 1e-3
    box = jnp.asarray([1.0, 1.0], dtype)
    radius = jnp.full((4,), r, dtype)
    mass = jnp.ones((4,), dtype)
    alive = jnp.asarray([True, True, True, False])
    no_pairs = broad.Pairs(i=jnp.zeros(1, int), j=jnp.ones(1, int),
                           valid=jnp.zeros(1, bool), count=jnp.asarray(0))
    project = jax.jit(lambda x: resting.project(x, radius, mass, alive, no_pairs, tol,
                                                box, 8))
    x = jnp.asarray([[r * (1 - tol / 2), 0.5],    # inside the tolerance: not counted
                     [0.5, 1.0 - r * (1 - 2 * tol)],  # beyond it: counted
                     [0.5, 0.5], [0.05, 0.05]], dtype)
    xp, n_over, max_over = project(x)
    want = np.asarray(x).copy()
    want[0, 0] = np.asarray(radius)[0]
    want[1, 1] = np.asarray(box[1] - radius[1])
    np.testing.assert_array_equal(np.asarray(xp), want)
    assert int(n_over) == 1
    np.testing.assert_allclose(float(max_over), 2 * tol, rtol=1e-3)
    # The one within the tolerance alone: no overlap counted, still put at r.
    band = x.at[1, 1].set(0.5)
    xb, n_over, _ = project(band)
    np.testing.assert_array_equal(np.asarray(xb), np.asarray(band.at[0, 0].set(radius[0])))
    assert int(n_over) == 0
    free = x.at[0, 0].set(2 * r).at[1, 1].set(0.5)
    xq, n_over, max_over = project(free)
    np.testing.assert_array_equal(np.asarray(xq), np.asarray(free))
    assert int(n_over) == 0 and float(max_over) == 0.0
    # The step's program (the walls' overlaps and clamps column by column, the
    # clamp skipped when nothing needs it) and the differentiated one (broadcast,
    # always: the primal of a jvp) give the same values, bit for bit.
    differentiated = jax.jit(lambda x: jax.jvp(
        lambda y: resting.project(y, radius, mass, alive, no_pairs, tol, box, 8),
        (x,), (jnp.ones_like(x),))[0])
    for case in (x, band, free):
        for got, want in zip(project(case), differentiated(case), strict=True):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_wall_friction_rolls_or_slides_and_a_gas_gets_none(dtype):
    """resting.friction at the floor (docs/physics.md 3), 2-D, f = 0.3: a sphere
    sliding at u with a floor impulse J >= (2/7) m u / f sticks: v = 5/7 u, w =
    -5/7 u / r (rolling: no contact-point slip); with J below that it slides: v = u -
    f J / m, w = -(5/2) f J / (m r). A body with no wall impulse is left alone, and
    with none at all (a gas) nothing changes. The step's program (walls skipped when
    no body has a wall impulse) and the differentiated one (walls always, the primal
    of a jvp) give the same values."""
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        pytest.skip("float64 needs jax_enable_x64")
    import jaxcoh as jc

    f, m, r, u = 0.3, 2.0, 0.01, 0.5
    params = jc.Params.tio2(2).replace(friction=jnp.asarray(f, dtype))
    stick_j, slide_j = 2.0 * (2 / 7) * m * u / f, 0.5 * (2 / 7) * m * u / f
    x = jnp.asarray([[0.1, r], [0.3, r], [0.5, 0.5]], dtype)
    v = jnp.asarray([[u, 0.0], [u, 0.0], [u, 0.2]], dtype)
    w = jnp.zeros((3, 1), dtype)
    radius = jnp.full((3,), r, dtype)
    mass = jnp.full((3,), m, dtype)
    alive = jnp.ones(3, bool)
    j_wall = jnp.asarray([[0.0, stick_j], [0.0, slide_j], [0.0, 0.0]], dtype)
    no_pairs = broad.Pairs(i=jnp.zeros(1, int), j=jnp.ones(1, int),
                           valid=jnp.zeros(1, bool), count=jnp.asarray(0))
    sets = ((no_pairs, jnp.zeros(1, dtype)),)

    def run(p, j):
        return resting.friction(p, x, v, w, radius, mass, alive, j, sets)

    forward = jax.jit(run)
    primal = jax.jit(lambda p, j: jax.jvp(lambda e: run(p.replace(friction=e), j),
                                          (p.friction,), (jnp.ones((), dtype),))[0])
    vf, wf, jw = forward(params, j_wall)
    tol = dict(rtol=1e-5 if dtype == jnp.float32 else 1e-12)
    np.testing.assert_allclose(np.asarray(vf[0]), [5 / 7 * u, 0.0], atol=1e-7, **tol)
    np.testing.assert_allclose(float(wf[0, 0]), -5 / 7 * u / r, **tol)
    np.testing.assert_allclose(np.asarray(vf[1]), [u - f * slide_j / m, 0.0], atol=1e-7,
                               **tol)
    np.testing.assert_allclose(float(wf[1, 0]), -2.5 * f * slide_j / (m * r), **tol)
    np.testing.assert_array_equal(np.asarray(vf[2]), np.asarray(v[2]))
    np.testing.assert_array_equal(np.asarray(wf[2]), 0.0)
    np.testing.assert_allclose(np.asarray(jw), [m * (vf[0, 0] + vf[1, 0] - 2 * u), 0.0],
                               **tol)
    for got, want in zip(primal(params, j_wall), (vf, wf, jw), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    gas = jnp.zeros_like(j_wall)
    for out in (forward(params, gas), primal(params, gas)):
        np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(v))
        np.testing.assert_array_equal(np.asarray(out[1]), 0.0)
        np.testing.assert_array_equal(np.asarray(out[2]), 0.0)

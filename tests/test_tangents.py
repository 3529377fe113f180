"""jaxcoh.tangents: loop carries get tangents before the loop, so JAX linearises a
loop body once instead of once per carry that turns out to depend on the inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src.interpreters import ad, batching  # fixpoint passes (counted below)

import jaxcoh as jc
from jaxcoh import simulate, tangents
from tests._util import ballistic_config, no_fluid


def _geometric(e, instantiate, prepare=None):
    """sum over 4 steps of a_k, a_k = e^k: 1 + e + e^2 + e^3 (per component).
    ``prepare(carry, e)``: applied to the loop's first carry."""
    carry = (jnp.ones(3), jnp.zeros(3), jnp.zeros((), jnp.int32))
    if instantiate:
        carry = tangents.instantiate(carry, e)
    if prepare is not None:
        carry = prepare(carry, e)

    def body(c, _):
        a, s, k = c
        return (a * e, s + a, k + 1), None

    (_, s, k), _ = jax.lax.scan(body, carry, None, length=4)
    return jnp.sum(s) + 0.0 * k


def _count_calls(monkeypatch, owner, name, transform, fn, *args):
    """Calls of ``owner.name`` while tracing ``transform(fn)(*args)``."""
    calls = []
    orig = getattr(owner, name)

    def counted(*a, **k):
        calls.append(1)
        return orig(*a, **k)

    monkeypatch.setattr(owner, name, counted)
    jax.make_jaxpr(transform(fn))(*args)
    monkeypatch.setattr(owner, name, orig)
    return len(calls)


def _count_linearisations(monkeypatch, fn, *args):
    return _count_calls(monkeypatch, ad, "linearize_jaxpr", jax.grad, fn, *args)


@pytest.mark.parametrize("e", [0.5, 0.9])
def test_values_gradients_and_jvp_are_the_closed_form(e):
    value = 3.0 * (1 + e + e**2 + e**3)
    slope = 3.0 * (1 + 2 * e + 3 * e**2)
    for inst in (False, True):
        v, g = jax.value_and_grad(_geometric)(e, inst)
        _, t = jax.jvp(lambda x, inst=inst: _geometric(x, inst), (e,), (1.0,))
        np.testing.assert_allclose([v, g, t], [value, slope, slope], rtol=1e-6)


def test_the_scan_is_linearised_once(monkeypatch):
    without = _count_linearisations(monkeypatch, lambda e: _geometric(e, False), 0.5)
    with_ = _count_linearisations(monkeypatch, lambda e: _geometric(e, True), 0.5)
    # Without: the running sum gains a tangent after the first linearisation, so
    # the body is linearised again (and once more to confirm the fixpoint).
    assert without == with_ + 2, (without, with_)


def test_an_infinite_cotangent_does_not_reach_the_anchor():
    # d sqrt(x)/dx is infinite at 0: a coupling 0 * tangent would give 0 * inf = NaN.
    g = jax.grad(lambda e: jnp.sum(jnp.sqrt(tangents.instantiate(jnp.zeros(2), e))))(1.0)
    assert g == 0.0


def test_outside_differentiation_it_is_the_identity():
    tree = dict(x=jnp.arange(3.0), n=jnp.arange(3))
    out = jax.jit(tangents.instantiate)(tree, jnp.ones(()))
    assert out["n"].dtype == tree["n"].dtype
    np.testing.assert_array_equal(out["x"], tree["x"])
    np.testing.assert_array_equal(out["n"], tree["n"])


def test_a_rollout_linearises_its_step_once(monkeypatch):
    """The rollout's scan over steps: one linearisation of the step for a start that
    does not depend on the parameters (the usual fit), where the fixpoint needs more
    without it (two here, three for compile.py's 64-body case); and the gradient
    through it is the closed form."""
    config = ballistic_config(dim=2, box=(1.0, 1.0), dt=1e-3)
    params = no_fluid(2, restitution=0.8)
    state = jc.init_state(config, params, np.array([[0.5, 0.0105]]), np.array([0.01]),
                          velocity=np.array([[0.0, -1.0]]))
    nbrs = jc.allocate(config, state)
    step = jc.make_step(config)

    def loss(e):
        s, _, _, _ = simulate.rollout(step, params.replace(restitution=e), state, nbrs, 3)
        return s.velocity[0, 1]

    # One bounce in the first step (gap 0.5 mm at 1 m/s): v_end = e v_impact - g t,
    # so dv_end/de = v_impact = 1 m/s + g (0.5 ms) = 1.005 m/s.
    g = jax.grad(loss)(0.8)
    assert g == pytest.approx(1.0 + 9.81 * 5e-4, rel=1e-3)
    with_ = _count_linearisations(monkeypatch, loss, 0.8)
    monkeypatch.setattr(tangents, "instantiate", lambda tree, anchor: tree)
    without = _count_linearisations(monkeypatch, loss, 0.8)
    assert with_ == 1 and without > with_, (with_, without)


# ------------------------------------------------------------ remat_in_reverse
def _chain(a, e, unused):
    """Eight sines, then a scale: a's intermediates are what a reverse pass keeps."""
    for _ in range(8):
        a = jnp.sin(a)
    return a * e, e


def _loop(wrap, e, a0):
    """Three rounds, each a ``cond`` as in jaxcoh.events.run_rounds."""
    fn = wrap(_chain)

    def body(i, c):
        a, e = c
        return jax.lax.cond(i >= 0, fn, lambda a, e, u: (a, e), a, e, a0)

    a, _ = jax.lax.fori_loop(0, 3, body, (a0, e))
    return jnp.sum(a)


def _sin8(a):
    for _ in range(8):
        a = np.sin(a)
    return a


def test_remat_in_reverse_values_gradient_and_jvp_are_the_closed_form():
    """a_{k+1} = e sin^8(a_k), three times; d/de by the chain rule in closed form."""
    a0, e = np.linspace(0.1, 1.0, 5), 0.7
    a1 = e * _sin8(a0)
    a2 = e * _sin8(a1)
    a3 = e * _sin8(a2)

    def d_sin8(a):  # derivative of sin^8 at a
        d = np.ones_like(a)
        for _ in range(8):
            d, a = d * np.cos(a), np.sin(a)
        return d

    da1 = _sin8(a0)
    da2 = _sin8(a1) + e * d_sin8(a1) * da1
    da3 = _sin8(a2) + e * d_sin8(a2) * da2
    for wrap in (lambda f: f, tangents.remat_in_reverse):
        v, g = jax.value_and_grad(_loop, argnums=1)(wrap, e, jnp.asarray(a0))
        _, t = jax.jvp(lambda x, wrap=wrap: _loop(wrap, x, jnp.asarray(a0)), (e,), (1.0,))
        np.testing.assert_allclose([v, g, t], [a3.sum(), da3.sum(), da3.sum()],
                                   rtol=1e-12)


def _residual_bytes(wrap):
    a0 = jnp.linspace(0.1, 1.0, 1000)
    _, f_jvp = jax.linearize(lambda e: _loop(wrap, e, a0), 0.7)
    return sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(f_jvp))


def test_remat_in_reverse_keeps_the_inputs_not_the_intermediates():
    """Linearised, the loop keeps each round's input (3 x 1000 values), not the
    eight sines of each round (and their cosines)."""
    plain, remat = _residual_bytes(lambda f: f), _residual_bytes(tangents.remat_in_reverse)
    per_round = 1000 * 8
    assert plain >= 3 * 8 * per_round, plain
    assert remat <= 3 * 2 * per_round, remat


def test_remat_in_reverse_forwards_and_prunes_as_the_function_does():
    """A ``cond`` passes an output that is an input straight through (JAX forwards
    it), with the function as with the wrapped one; a bare jax.checkpoint hides it.
    The input the function does not read is not an input of the checkpoint."""
    def f(a, lam, unused):
        return a * jnp.sin(lam), lam

    remat = jax.make_jaxpr(jax.checkpoint(jnp.sin))(1.0).jaxpr.eqns[0].primitive

    def cond_outputs(fn):
        def prog(a, lam, u, p):
            return jax.lax.cond(p, fn, lambda a, lam, u: (a, lam), a, lam, u)

        jx = jax.make_jaxpr(prog)(jnp.ones(3), jnp.ones(3), jnp.ones(3), True)
        (c,) = [q for q in jx.jaxpr.eqns if q.primitive.name == "cond"]
        inner = jax.make_jaxpr(fn)(jnp.ones(3), jnp.ones(3), jnp.ones(3)).jaxpr
        checkpoints = [q for q in inner.eqns if q.primitive is remat]
        return len(c.outvars), [len(q.invars) for q in checkpoints]

    assert cond_outputs(f) == (1, [])
    assert cond_outputs(tangents.remat_in_reverse(f)) == (1, [2])
    assert cond_outputs(jax.checkpoint(f)) == (2, [3])


# ------------------------------------------------------------------- batch_like
def _count_batchings(monkeypatch, fn, *args):
    """Batchings of loop bodies while tracing ``vmap(fn)`` (a loop's batching rule
    batches its body once per pass of its fixpoint)."""
    return _count_calls(monkeypatch, batching, "batch_jaxpr", jax.vmap, fn, *args)


def test_batch_like_batches_every_leaf_and_changes_no_value():
    tree = dict(x=jnp.arange(3.0), n=jnp.arange(3), b=jnp.asarray(True),
                key=jnp.asarray([7, 9], jnp.uint32))
    e = jnp.linspace(0.5, 1.0, 4)
    # Outside vmap, and for each member under it, the values are the tree's.
    out = jax.jit(tangents.batch_like)(tree, e[0])
    members = jax.vmap(lambda a: tangents.batch_like(tree, a))(e)
    for k, v in tree.items():
        assert out[k].dtype == v.dtype, k
        np.testing.assert_array_equal(out[k], v)
        np.testing.assert_array_equal(members[k], np.broadcast_to(v, (4,) + v.shape))
    # Under vmap every leaf is batched with the anchor (out_axes=None refuses a
    # batched output; the unchanged tree is not batched).
    jax.vmap(lambda a: tree, out_axes=None)(e)
    with pytest.raises(ValueError):
        jax.vmap(lambda a: tangents.batch_like(tree["n"], a), out_axes=None)(e)
    # No tangent is added: the anchor's tangent does not reach the leaves.
    _, t = jax.jvp(lambda a: tangents.batch_like(jnp.arange(3.0), a), (1.0,), (1.0,))
    np.testing.assert_array_equal(t, np.zeros(3))


def test_the_scan_is_batched_once(monkeypatch):
    e = jnp.asarray([0.5, 0.9])
    without = _count_batchings(monkeypatch, lambda x: _geometric(x, False), e)
    with_ = _count_batchings(
        monkeypatch, lambda x: _geometric(x, False, tangents.batch_like), e)
    # Without: a turns out batched after the first pass, the running sum after the
    # second, so the body is batched three times (the counter stays unbatched).
    assert (with_, without) == (1, 3), (with_, without)
    got = jax.vmap(lambda x: _geometric(x, False, tangents.batch_like))(e)
    np.testing.assert_allclose(got, 3.0 * (1 + e + e**2 + e**3), rtol=1e-12)


def test_a_vmapped_rollout_batches_fewer_bodies_and_gives_the_same_bits(monkeypatch):
    """vmap over start states of a rollout (as the rebound fits run): the step's
    loops (rollout, rounds, sweeps) are batched once each instead of once per
    carry found batched, and every value is the same bit for bit."""
    config = ballistic_config(dim=2, box=(1.0, 1.0), dt=1e-3)
    params = no_fluid(2, restitution=0.8)
    one = [jc.init_state(config, params, np.array([[0.5, y]]), np.array([0.01]),
                         velocity=np.array([[0.0, -1.0]])) for y in (0.0105, 0.0205, 0.3)]
    states = jax.tree.map(lambda *a: jnp.stack(a), *one)
    first = jax.tree.map(lambda a: a[0], states)
    nbrs = jc.allocate(config, first)
    step = jc.make_step(config)

    def end(s):
        s, _, tot, _ = simulate.rollout(step, params, s, nbrs, 12)
        return s.position, s.velocity, tot.wall_collisions

    with_ = _count_batchings(monkeypatch, end, states)
    got = jax.jit(jax.vmap(end))(states)
    monkeypatch.setattr(tangents, "batch_like", lambda tree, anchor: tree)
    without = _count_batchings(monkeypatch, end, states)
    ref = jax.jit(jax.vmap(end))(states)
    assert with_ < without, (with_, without)
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_array_equal(a, b)
    # The first two spheres bounce (gaps 0.5 mm and 10.5 mm at 1 m/s), the third not.
    np.testing.assert_array_equal(got[2], [1, 1, 0])


def _fast_and_full():
    """Equal values, distinguishable derivatives: ``fast`` is x + sg(x) (slope 1),
    ``full`` 2 x (slope 2); a second output passes ``y`` through, a third is made
    from ``y`` alone (its tangent is zero when only x moves)."""
    def fast(x, y):
        return x + jax.lax.stop_gradient(x), y, 3.0 * y

    def full(x, y):
        return 2.0 * x, y, 3.0 * y

    return tangents.forward_only(fast, full)


def test_forward_only_runs_fast_forwards_and_full_differentiated():
    """The value is fast's (= full's); grad, jvp, jacfwd under vmap and a vmapped
    grad all give full's slope 2, not fast's 1."""
    f = _fast_and_full()
    x, y = jnp.asarray([0.5, -1.5]), jnp.asarray(4.0)
    out = jax.jit(f)(x, y)
    np.testing.assert_array_equal(out[0], 2.0 * np.asarray(x))
    assert float(out[1]) == 4.0 and float(out[2]) == 12.0
    g = jax.grad(lambda x: jnp.sum(f(x, y)[0]))(x)
    np.testing.assert_array_equal(g, [2.0, 2.0])
    _, t = jax.jvp(lambda x: f(x, y)[0], (x,), (jnp.ones(2),))
    np.testing.assert_array_equal(t, [2.0, 2.0])
    np.testing.assert_array_equal(jax.jacfwd(lambda x: f(x, y)[0])(x), 2.0 * np.eye(2))
    gv = jax.vmap(jax.grad(lambda x: f(x, y)[0]))(x)
    np.testing.assert_array_equal(gv, [2.0, 2.0])
    # Both inputs moving: y's output slopes are full's too (1 and 3).
    _, ty = jax.jvp(lambda y: f(x, y)[1:], (y,), (1.0,))
    assert [float(v) for v in ty] == [1.0, 3.0]


def test_forward_only_keeps_zero_tangents_symbolic():
    """Differentiated in x alone, the output made from y has a symbolic zero tangent,
    as without the wrapper: sqrt(3 y - 12) at y = 4 has an infinite slope in y, and
    an instantiated zero tangent would give 0 * inf = NaN in the x-gradient."""
    f = _fast_and_full()
    x, y = jnp.asarray([0.5, -1.5]), jnp.asarray(4.0)

    def loss(x):
        a, _, c = f(x, y)
        return jnp.sum(a) + jnp.sqrt(c - 12.0)

    np.testing.assert_array_equal(jax.grad(loss)(x), [2.0, 2.0])
    np.testing.assert_array_equal(jax.jacfwd(loss)(x), [2.0, 2.0])


def test_forward_only_in_a_scan_gives_full_the_inputs_fast_does_not_read():
    """``full`` may read an input that ``fast`` does not: here full = 2 x +
    y (x - sg(x)), of value 2 x and slope 2 + y. Inside a scan, whose body is
    differentiated after its trace has ended, the rule gets y's value: the slope
    over three steps is 2.25^3 at y = 0.25 (8 with y lost to a placeholder zero)."""
    def fast(x, y):
        return x + jax.lax.stop_gradient(x)

    def full(x, y):
        return 2.0 * x + y * (x - jax.lax.stop_gradient(x))

    f = tangents.forward_only(fast, full)

    def loop(x, y):
        def body(c, _):
            return f(c, y), None
        return jax.lax.scan(body, x, None, length=3)[0]

    x, y = 0.5, jnp.asarray(0.25)
    out, t = jax.jvp(lambda x: loop(x, y), (x,), (1.0,))
    np.testing.assert_allclose([out, t], [x * 8.0, 2.25**3], rtol=1e-15)
    np.testing.assert_allclose(jax.grad(loop)(x, y), 2.25**3, rtol=1e-15)


# ------------------------------------------------------------------------ until
def _halving(early, count=10):
    """x halves (the step count grows, the step index is kept) while x > 1: from 20,
    five steps (20 -> 10 -> 5 -> 2.5 -> 1.25 -> 0.625), at most ``count``."""
    def step(i, c):
        x, n, last = c
        return x / 2.0, n + 1, jnp.asarray(i).astype(last.dtype)

    def run(x):
        return tangents.until(count, step, (x, jnp.int32(0), jnp.int32(-1)),
                              lambda c: c[0] > 1.0, early)

    return run


def test_until_stops_at_the_first_quiet_carry_both_ways():
    """The while_loop (early) and the fori_loop of conds give the same carry: five
    halvings from 20 (the fifth from 1.25, the first carry not above 1, is the last
    that runs), the step index of the last one, and nothing past ``count``."""
    for early in (True, False):
        x, n, last = jax.jit(_halving(early))(jnp.asarray(20.0))
        assert (float(x), int(n), int(last)) == (0.625, 5, 4), early
        x, n, last = jax.jit(_halving(early, count=3))(jnp.asarray(20.0))
        assert (float(x), int(n), int(last)) == (2.5, 3, 2), early


def test_until_early_runs_only_the_iterations_it_needs():
    """Forwards, the early loop is a while_loop whose trip count follows the data
    (no cond per skipped iteration), and the full one differentiates in reverse
    mode: d x_end / d x0 = 2^-5 at x0 = 20."""
    early = jax.make_jaxpr(_halving(True))(20.0)
    full = jax.make_jaxpr(_halving(False))(20.0)
    prims = [e.primitive.name for e in early.jaxpr.eqns]
    assert prims == ["while"] and "cond[" not in str(early)
    assert "cond[" in str(full)
    run = tangents.forward_only(_halving(True), _halving(False))
    g = jax.grad(lambda x: run(x)[0])(20.0)
    assert float(g) == 2.0**-5
    assert float(jax.jit(lambda x: run(x)[0])(20.0)) == 0.625

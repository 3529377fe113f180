"""Loop carries with tangents, and batched, from the first trace (trace time).

``lax.scan`` and ``lax.fori_loop`` find which of their carries have tangents by a
fixpoint: JAX traces (and linearises) the loop body, and again each time another
carry turns out to depend on the inputs being differentiated. A rollout from a
state that does not depend on the parameters traced the whole step three times;
a loop whose accumulator starts at zero traces its body twice. :func:`instantiate`
gives a loop's carries tangents before it starts, so the first trace is the
fixpoint. Values are unchanged and nothing is added to the compiled program: each
value and each tangent is the input's (zero where it has none) plus a select with a
constant predicate, which XLA folds away.

:func:`batch_like` does the same for ``vmap``: a loop's batching rule traces (and
batches) its body again each time another carry turns out to be batched, and nested
loops multiply those passes.

:func:`remat_in_reverse` is ``jax.checkpoint`` for a loop body whose forward program
must stay the body's own (a bare checkpoint hides passed-through outputs from JAX's
forwarding, and results then differ in the last bit).

:func:`forward_only` computes a cheaper function forwards and the full one when
differentiated, and :func:`until` is the loop that uses it most: up to ``count``
iterations that stop once nothing is left to do, a ``while_loop`` forwards and a
reverse-differentiable ``fori_loop`` of conditionals when differentiated.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import ClosedJaxpr, Var, jaxpr_as_fun


def _is_real(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


def _zero(anchor):
    """0, through a select with a constant predicate on the sum of ``anchor``: it
    depends on the anchor (tangents, batch axes) but adds nothing forwards or
    backwards (not even 0 * inf = NaN), and XLA folds it away."""
    s = sum(jnp.sum(a) for a in anchor)
    return jax.lax.select_n(np.True_, s, jnp.zeros_like(s))


@jax.custom_jvp
def _instantiate(leaves, anchor):
    # The outputs depend on the anchor as their tangents do, so that under vmap a
    # constant leaf (zeros) is batched where its tangent is.
    z = _zero(anchor)
    return [x + z.astype(x.dtype) for x in leaves]


@_instantiate.defjvp
def _instantiate_jvp(primals, tangents):
    leaves, anchor = primals
    d_leaves, d_anchor = tangents
    # A tangent known to be zero counts as none: each must depend on the anchor's.
    z = _zero(d_anchor)
    return _instantiate(leaves, anchor), [t + z.astype(t.dtype) for t in d_leaves]


def instantiate(tree, anchor):
    """``tree`` unchanged; under differentiation, its real leaves carry tangents
    whenever ``anchor`` (a pytree) does, so that a loop over them needs one trace.

    Outside differentiation (or when ``anchor`` has no tangent) it is the identity.
    """
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    real = [i for i, x in enumerate(leaves) if _is_real(x)]
    anchors = [a for a in jax.tree_util.tree_leaves(anchor) if _is_real(a)]
    if not real or not anchors:
        return tree
    out = _instantiate([leaves[i] for i in real], anchors)
    for i, x in zip(real, out, strict=True):
        leaves[i] = x
    return jax.tree_util.tree_unflatten(treedef, leaves)


def batch_like(tree, anchor):
    """``tree`` unchanged; under ``vmap``, every leaf is batched whenever a leaf of
    ``anchor`` is, so that a loop over them batches its body once.

    A loop's batching rule finds which carries are batched by a fixpoint: it batches
    the body, and again each time another carry turns out to be batched (a counter
    or an accumulator that starts unbatched); a loop inside that body repeats its
    own passes on every one of them. Each leaf here gains a zero that depends on
    the anchor's values (:func:`_zero`; the anchor behind a ``stop_gradient``, so
    nothing is differentiated and no tangent is added):
    the values, their tangents and the program outside ``vmap`` are unchanged, and
    XLA folds the zero away. Under ``vmap`` a leaf that would have stayed unbatched
    is batched: cheap for the loop carries this serves (scalars and per-body
    arrays that the body batches anyway).
    """
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    # The anchor's primal values only: nothing here is differentiated.
    anchors = [jax.lax.stop_gradient(a) if _is_real(a) else jnp.asarray(a, jnp.float32)
               for a in jax.tree_util.tree_leaves(anchor)]
    if not leaves or not anchors:
        return tree
    z = _zero(anchors)
    # lax's own operations (jnp's would be jitted calls, each linearised apart).
    out = [jax.lax.bitwise_or(x, z.astype(bool)) if jnp.result_type(x) == jnp.bool_
           else jax.lax.add(x, z.astype(jnp.result_type(x))) for x in leaves]
    return jax.tree_util.tree_unflatten(treedef, out)


def _forwarding(f, wrap):
    """``f``'s outputs that are its inputs, passed straight through; the rest by
    ``wrap(g, used, in_tree, made)(*flat inputs)``: ``g`` is ``f``'s program less
    those outputs and its unread inputs (a flat function of the inputs it reads),
    ``used`` their indices among ``f``'s flattened arguments, ``in_tree`` the
    arguments' structure and ``made`` the indices of the outputs ``g`` returns."""

    def call(*args):
        flat, in_tree = jax.tree_util.tree_flatten(args)
        closed, out_shape = jax.make_jaxpr(
            lambda *xs: f(*jax.tree_util.tree_unflatten(in_tree, xs)),
            return_shape=True)(*flat)
        jaxpr = closed.jaxpr
        index = {v: k for k, v in enumerate(jaxpr.invars)}
        forward = [index.get(v) if isinstance(v, Var) else None for v in jaxpr.outvars]
        made = [k for k, j in enumerate(forward) if j is None]
        live = {jaxpr.outvars[k] for k in made if isinstance(jaxpr.outvars[k], Var)}
        eqns = []
        for eqn in reversed(jaxpr.eqns):
            if eqn.effects or any(v in live for v in eqn.outvars):
                live.update(v for v in eqn.invars if isinstance(v, Var))
                eqns.append(eqn)
        used = [k for k, v in enumerate(jaxpr.invars) if v in live]
        # f's program less the passed-through outputs and the unread inputs.
        pruned = jaxpr.replace(invars=[jaxpr.invars[k] for k in used],
                               outvars=[jaxpr.outvars[k] for k in made],
                               eqns=eqns[::-1], debug_info=None)
        g = jaxpr_as_fun(ClosedJaxpr(pruned, closed.consts))
        out = wrap(g, used, in_tree, made)(*flat)
        made_out = dict(zip(made, out, strict=True))
        out_flat = [flat[j] if j is not None else made_out[k]
                    for k, j in enumerate(forward)]
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape),
                                            out_flat)

    return call


def remat_in_reverse(f):
    """``jax.checkpoint(f)`` whose forward program is ``f``'s own.

    Rematerialisation: the reverse pass keeps the call's inputs and recomputes its
    intermediates. Outside differentiation a checkpoint is inlined, but a bare
    ``jax.checkpoint`` still changes the program: JAX passes an output that is an
    input straight through a loop or a ``cond`` (and prunes what only unused outputs
    need), and cannot see through the checkpoint, so loop carries and fusions
    change and results can differ in the last bit from ``f``'s (a run with fitted
    buffers then differs from one with the start's). Here ``f`` is traced once to a
    jaxpr; its passed-through outputs are returned as the inputs themselves, its
    unread inputs and dead equations are dropped, and only the rest is
    checkpointed, so a program that is not differentiated is ``f``'s.

    ``f`` takes pytrees and returns one; it must take every traced value it uses
    as an argument (so that forwarding sees them).
    """
    def wrap(g, used, *_):
        return lambda *xs: jax.checkpoint(g)(*[xs[k] for k in used])

    return _forwarding(f, wrap)


def forward_only(fast, full):
    """A function that computes ``fast`` forwards and ``full`` when differentiated.

    ``fast`` and ``full`` take the same pytrees and must return the same values
    (``fast``: the same arithmetic on less work, e.g. on a prefix of a buffer that
    holds the whole set). A program that is not differentiated runs ``fast``;
    under ``jvp``, ``grad`` or ``linearize`` the values and derivatives are
    ``full``'s, so a differentiated program holds ``full``'s derivative alone (not
    one for each of ``fast``'s branches). Zero tangents stay symbolic through it
    both ways, as without it; passed-through outputs are forwarded as in
    :func:`remat_in_reverse`.
    """
    from jax.custom_derivatives import SymbolicZero

    def wrap(g, used, in_tree, made):
        # Every input is an argument (the rule runs full on them: nothing is closed
        # over, and the rule may run after the trace that called it has ended).
        def full_flat(*xs):
            out = jax.tree_util.tree_leaves(
                full(*jax.tree_util.tree_unflatten(in_tree, list(xs))))
            return [out[k] for k in made]

        def read(*xs):
            return g(*[xs[k] for k in used])

        f = jax.custom_jvp(read)

        def g_jvp(primals, tangents):
            nz = [k for k, t in enumerate(tangents) if type(t) is not SymbolicZero]

            def jvp(prim, tan):
                def of_nonzero(*xs):
                    vals = list(prim)
                    for k, x in zip(nz, xs, strict=True):
                        vals[k] = x
                    return full_flat(*vals)
                return jax.jvp(of_nonzero, [prim[k] for k in nz], tan)

            tan = [tangents[k] for k in nz]
            closed = jax.make_jaxpr(jvp)(list(primals), tan)
            jaxpr = closed.jaxpr
            # Which output tangents depend on an input tangent (the rest are zero).
            dep = set(jaxpr.invars[len(primals):])
            for eqn in jaxpr.eqns:
                if any(isinstance(v, Var) and v in dep for v in eqn.invars):
                    dep.update(eqn.outvars)
            outs = jaxpr_as_fun(closed)(*primals, *tan)
            n_out = len(outs) // 2
            p_out, t_out = outs[:n_out], outs[n_out:]
            t_out = [t if isinstance(v, Var) and v in dep
                     else SymbolicZero(jax.typeof(p).to_tangent_aval())
                     for t, v, p in zip(t_out, jaxpr.outvars[n_out:], p_out,
                                        strict=True)]
            return p_out, t_out

        f.defjvp(g_jvp, symbolic_zeros=True)
        return f

    return _forwarding(fast, wrap)


def until(count: int, step, carry, running, early: bool):
    """Up to ``count`` iterations of ``carry = step(i, carry)``, stopping at the first
    carry for which ``running(carry)`` is False (an iteration then changes nothing).

    ``early=True``: a ``while_loop`` that stops there (a program that is not
    differentiated: it pays for the iterations that run, not for ``count``).
    ``early=False``: a ``fori_loop`` of ``count`` iterations, each a ``cond`` that
    skips ``step`` once the carry has stopped running, which reverse mode can
    differentiate. Both run the same iterations (XLA may round the two programs
    differently in the last bit); callers pick them through :func:`forward_only`,
    which needs the loop's inputs as arguments.
    """
    if early:
        def body(c):
            i, x = c
            return i + 1, step(i, x)

        return jax.lax.while_loop(lambda c: (c[0] < count) & running(c[1]), body,
                                  (jnp.int32(0), carry))[1]

    def iteration(i, x):
        return jax.lax.cond(running(x), lambda y: step(i, y), lambda y: y, x)

    return jax.lax.fori_loop(0, count, iteration, carry)

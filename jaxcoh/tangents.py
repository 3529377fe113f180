"""Loop carries with tangents from the first trace (trace time of gradients).

``lax.scan`` and ``lax.fori_loop`` find which of their carries have tangents by a
fixpoint: JAX traces (and linearises) the loop body, and again each time another
carry turns out to depend on the inputs being differentiated. A rollout from a
state that does not depend on the parameters traced the whole step three times;
a loop whose accumulator starts at zero traces its body twice. :func:`instantiate`
gives a loop's carries tangents before it starts, so the first trace is the
fixpoint. Values are unchanged and nothing is added to the compiled program: each
value and each tangent is the input's (zero where it has none) plus a select with a
constant predicate, which XLA folds away.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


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

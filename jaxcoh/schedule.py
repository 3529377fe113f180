"""Schedule: which of the found events happen in this round (docs/physics.md 7).

A pair event is accepted when it is the earliest event of both its bodies (wall events
included); a wall event when it is earlier than every pair event of its body. Exactly
simultaneous pair events of a body are tie-broken by the pair's (lower index, higher
index), never by its position in the candidate list (which changes when the list is
regrown). Each body takes part in at most one accepted event per round, so the
accepted events can be applied in parallel: every body reads its new values from the
one event it is in (:func:`owners`), with gathers instead of per-field scatters.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

INF = jnp.inf


def scatter_min(n: int, index, values, fill=INF):
    """Per-slot minimum of ``values`` over the entries with that ``index``."""
    return jnp.full((n,), fill, values.dtype).at[index].min(values)


def _pair_key(n: int, pi, pj):
    """A per-pair integer ordered by (lower index, higher index), or None when
    n^2 does not fit int32 (then two passes are used)."""
    lo, hi = jnp.minimum(pi, pj), jnp.maximum(pi, pj)
    if n * n < 2**31 - 1:
        return lo * n + hi, None
    return lo, hi


def _pick(n, pi, pj, key, tied_i, tied_j):
    """Among each body's tied candidates, the one with the smallest key."""
    both = jnp.concatenate([pi, pj])
    big = jnp.iinfo(key.dtype).max
    best = scatter_min(n, both, jnp.concatenate([jnp.where(tied_i, key, big),
                                                  jnp.where(tied_j, key, big)]),
                       fill=big)
    return tied_i & (key == best[pi]), tied_j & (key == best[pj])


def accept(n: int, pi, pj, t_pair, t_wall):
    """Accepted pair events (k,), accepted wall events (n,) and each body's earliest
    pair time (n,).

    ``t_pair`` (k,) and ``t_wall`` (n,) are absolute in-step event times, inf for
    none; the decision is made on their values (no gradient flows through it).
    """
    tp = jax.lax.stop_gradient(t_pair)
    tw = jax.lax.stop_gradient(t_wall)
    both = jnp.concatenate([pi, pj])
    pmin = scatter_min(n, both, jnp.concatenate([tp, tp]))
    tied_i = tp == pmin[pi]
    tied_j = tp == pmin[pj]
    key, second = _pair_key(n, pi, pj)
    win_i, win_j = _pick(n, pi, pj, key, tied_i, tied_j)
    if second is not None:
        win_i, win_j = _pick(n, pi, pj, second, win_i, win_j)
    acc_pair = jnp.isfinite(tp) & (tp <= tw[pi]) & (tp <= tw[pj]) & win_i & win_j
    return acc_pair, pmin


def owners(n: int, pi, pj, acc_pair):
    """For every body, the row of its accepted pair event in ``concat(i-side,
    j-side)`` (k + index for the j side), or -1 when it has none."""
    k = pi.shape[0]
    rows = jnp.arange(k, dtype=jnp.int32)
    both = jnp.concatenate([pi, pj])
    val = jnp.concatenate([jnp.where(acc_pair, rows, -1), jnp.where(acc_pair, rows + k,
                                                                     -1)])
    return jnp.full((n,), -1, jnp.int32).at[both].max(val)


def accept_walls(t_wall, pmin, owner):
    """Wall events earlier than every pair event of their body, whose body is in no
    accepted pair event this round."""
    tw = jax.lax.stop_gradient(t_wall)
    return jnp.isfinite(tw) & (tw <= pmin) & (owner < 0)

"""Broad phase: the pairs that can touch within a step, and the pairs that touch.

One pass over jax-md's ordered half neighbour list keeps the pairs whose gap is within
the two bodies' in-step reach (:func:`candidates`); the time-of-impact rounds work on
that compacted list only. The resting-contact solvers work on a second, smaller
compacted set: the candidates actually touching (:func:`touching`). Both buffers have
a static size; a fuller set than the buffer is an overflow that the step reports as a
status bit (never a silently dropped pair, because the host driver then regrows the
buffer and repeats the chunk).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxcoh import contact


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Pairs:
    """A compacted set of pairs: indices (i, j), a validity mask and the count.

    ``count`` is the number of pairs that qualified, which exceeds ``i.size`` on
    overflow (then only the first ``i.size`` are kept).
    """

    i: jax.Array
    j: jax.Array
    valid: jax.Array
    count: jax.Array

    @property
    def size(self) -> int:
        return self.i.shape[0]

    @property
    def overflow(self) -> jax.Array:
        return self.count > self.size


def first_true(mask, size: int):
    """Indices of the first ``size`` True entries of ``mask`` (1-D), in order, padded
    with 0; and their count (all of them, which may exceed ``size``).

    ``jnp.nonzero(mask, size=size)`` does the same with a scatter over the whole
    mask; a running count and a binary search for each of the ``size`` slots is
    1.4-2x faster on XLA:CPU (a 32808-entry mask: 368 -> 177 us for 64 slots,
    475 -> 297 us for 2388; benchmarks/README.md) and parallel on a GPU. The search
    is a loop on the CPU (:data:`SEARCH_CPU`) and unrolled elsewhere
    (:data:`SEARCH_OTHER`).
    """
    cs = jnp.cumsum(mask, dtype=jnp.int32)
    count = cs[-1] if mask.shape[0] else jnp.zeros((), jnp.int32)
    sel = search(cs, jnp.arange(1, size + 1, dtype=jnp.int32))
    return jnp.where(sel < mask.shape[0], sel, 0), count


def search(cs, queries):
    """For each query q, the index of the q-th True entry of a mask whose running
    count is ``cs`` (``cs.size`` when there are fewer than q)."""
    def method(m):
        return lambda c, q: jnp.searchsorted(c, q, side="left", method=m)

    return jax.lax.platform_dependent(cs, queries, cpu=method(SEARCH_CPU),
                                      default=method(SEARCH_OTHER))


#: ``jnp.searchsorted``'s method in :func:`first_true` on XLA:CPU: the binary search
#: as a loop. Unrolled, XLA:CPU fuses its chain of dependent gathers into kernels
#: that cost more (the settled demo's step, 32808-entry list, two compilations of
#: each interleaved: 2388 slots 5.33, 5.30 -> 4.26, 4.31 ms; 64 slots unchanged
#: within noise; benchmarks/README.md).
SEARCH_CPU = "scan"
#: ... on other backends: unrolled (a GPU pays for each loop iteration).
SEARCH_OTHER = "scan_unrolled"


def compact(mask, ii, jj, size: int) -> Pairs:
    """The pairs (ii, jj)[mask], first ``size`` of them, padded with (0, 0)."""
    sel, count = first_true(mask, size)
    valid = jnp.arange(size) < count
    return Pairs(i=ii[sel], j=jj[sel], valid=valid, count=count)


def reach(path, b, dt):
    """Distance each body can travel in the step (m): 2 |u| dt + |alpha| dt^2 / 2.

    The factor 2 on the slope covers the change of path at an event within the step.
    """
    speed = contact.safe_norm(jax.lax.stop_gradient(path.slope(b)))
    alpha = contact.safe_norm(jax.lax.stop_gradient(path.curvature(b)))
    return 2.0 * speed * dt + 0.5 * alpha * dt * dt


#: Touching bodies qualify as candidates up to this fraction of r past contact.
TOUCH_SLACK = 1e-9


def list_reach(radius, alive, travel):
    """Per slot (m): how far from its centre a body can meet another this step
    (radius, travel and the touching slack of :func:`candidates`; 0 for a dead
    slot), the reach :meth:`jaxcoh.neighbors.Neighbors.update` keeps the list
    complete for."""
    return jnp.where(alive, (1.0 + TOUCH_SLACK) * radius + travel, 0.0)


def candidates(idx, x, radius, alive, travel, size: int) -> Pairs:
    """Pairs of the neighbour list ``idx`` (2, m) that can touch within the step.

    A pair qualifies when its gap is at most the sum of the two bodies' ``travel``
    (plus :data:`TOUCH_SLACK` r: touching bodies always qualify). Padding entries of
    the list (index = capacity) never qualify.
    """
    n = x.shape[0]
    pad = jnp.full((1,), n, idx.dtype)  # never empty
    ii = jnp.concatenate([idx[0], pad])
    jj = jnp.concatenate([idx[1], pad])
    listed = (ii < n) & (jj < n)
    ii = jnp.where(listed, ii, 0)
    jj = jnp.where(listed, jj, 0)
    xs = jax.lax.stop_gradient(x)
    gap = contact.safe_norm(xs[jj] - xs[ii]) - radius[ii] - radius[jj]
    near = listed & alive[ii] & alive[jj] & (
        gap <= travel[ii] + travel[jj] + TOUCH_SLACK * radius[ii])
    return compact(near, ii.astype(jnp.int32), jj.astype(jnp.int32), size)


def touching(cand: Pairs, x, radius, alive, slack, size: int) -> Pairs:
    """Candidates whose gap is at most ``slack`` (per candidate, m), compacted.

    The resting-contact solvers and the overlap projection run on this set.
    """
    xs = jax.lax.stop_gradient(x)
    pi, pj = cand.i, cand.j
    gap = contact.safe_norm(xs[pj] - xs[pi]) - radius[pi] - radius[pj]
    ok = cand.valid & alive[pi] & alive[pj] & (gap <= slack)
    return compact(ok, pi, pj, size)

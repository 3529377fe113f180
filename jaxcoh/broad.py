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
import functools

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

    def padded(self, size: int) -> Pairs:
        """The set in ``size`` slots (empty slots (0, 0), not valid, appended)."""
        pad = size - self.size
        if pad <= 0:
            return self
        return Pairs(i=jnp.pad(self.i, (0, pad)), j=jnp.pad(self.j, (0, pad)),
                     valid=jnp.pad(self.valid, (0, pad)), count=self.count)

    def head(self, k: int) -> Pairs:
        """The first ``k`` slots (the whole set while the count fits in them: the
        set is compacted); ``count`` stays the set's."""
        if k >= self.size:
            return self
        return Pairs(i=self.i[:k], j=self.j[:k], valid=self.valid[:k], count=self.count)


def first_true(mask, size: int):
    """Indices of the first ``size`` True entries of ``mask`` (1-D), in order, padded
    with 0; and their count (all of them, which may exceed ``size``).

    Each slot's entry is found by a binary search in the mask's running count
    (:func:`search`; ``jnp.nonzero(mask, size=size)`` does the same with a scatter
    over the whole mask, 1.4-2x slower on XLA:CPU and serial on a GPU). The mask is
    read in blocks of :data:`BLOCK` entries (:func:`running_count`). While a mask
    of at least :data:`FEW_FROM` entries holds at most :data:`PAGE` True entries (a
    settled powder's few candidates in a list of thousands of pairs), the search
    is among the blocks' running count, then within each slot's block: the
    running count of every entry is not needed. Against the running count by
    ``jnp.cumsum`` for every mask: the settled demo's candidate pass (32809
    entries, 2388 slots, 2 candidates) 300 -> 102 us, its touching sets (2388
    entries, 32 slots) 44-55 -> 27-28 us (benchmarks/README.md). From
    :data:`PREFIX_FROM` slots, only the first :func:`prefixes` of them that the
    count fits in are searched for (the rest hold 0).
    """
    n = mask.shape[0]
    if n == 0:
        return jnp.zeros((size,), jnp.int32), jnp.zeros((), jnp.int32)
    def every_slot(cs):
        def first(k):
            sel = search(cs, jnp.arange(1, k + 1, dtype=jnp.int32))
            sel = jnp.where(sel < n, sel, 0)
            return sel if k == size else jnp.pad(sel, (0, size - k))

        # The slots past the count hold 0: only the first prefix of the slots that
        # the count fits in is searched for.
        sizes = prefixes(size)
        if not sizes:
            return first(size)
        return jax.lax.switch(prefix_index(cs[-1], sizes),
                              [functools.partial(first, k) for k in sizes + (size,)])

    if n < FEW_FROM:
        cs = running_count(mask)
        return every_slot(cs), cs[-1]
    blocks = _blocks(mask)
    total = jnp.sum(blocks, axis=1, dtype=jnp.int32)
    before = running_count(total, BLOCK) - total
    count = before[-1] + total[-1]
    page = min(size, PAGE)

    def by_blocks(k, _=None):
        # The first k slots: each one's block by a search among the blocks' running
        # count, then its place within the block (16 entries).
        q = jnp.arange(1, k + 1, dtype=jnp.int32)
        r = jnp.minimum(search(before + total, q), blocks.shape[0] - 1)
        within = jnp.cumsum(blocks[r], axis=1, dtype=jnp.int32)
        col = jnp.sum(within < (q - before[r])[:, None], axis=1, dtype=jnp.int32)
        sel = jnp.where(q <= count, r * BLOCK + col, 0)
        return sel if k == size else jnp.pad(sel, (0, size - k))

    if n >= SPARSE * size:
        # Few slots for the mask (the candidate pass: 2 N slots for a list of ~130
        # entries a body): every slot by the blocks, never the running count of
        # every entry (an int32 array as long as the mask, written and searched).
        sizes = tuple(sorted({page, *prefixes(size)} - {size}))
        return jax.lax.switch(prefix_index(count, sizes),
                              [functools.partial(by_blocks, k) for k in sizes + (size,)],
                              None), count

    def many(_):
        return every_slot(_joined(before, _within(blocks), n))

    return jax.lax.cond(count <= page, functools.partial(by_blocks, page), many,
                        None), count


#: Entries of a block of :func:`first_true` and :func:`running_count`.
BLOCK = 16
#: :func:`first_true` searches the blocks first from masks of this many entries.
FEW_FROM = 4096
#: ... and fills this many slots that way while the mask holds at most as many,
#: or every slot when the mask has at least SPARSE entries a slot.
PAGE = 64
SPARSE = 16

#: Sets of at least this many slots are worked on in their first sixteenth or
#: first half while their count fits in it (:func:`prefixes`).
PREFIX_FROM = 1024


def prefixes(size: int) -> tuple[int, ...]:
    """The prefixes of a compacted set of ``size`` slots that the work on it is cut
    to while its count fits in one: a sixteenth and a half of it, from
    :data:`PREFIX_FROM` slots (none below).

    A buffer is sized at twice a start's need, so a set that keeps its start's
    count fits in the half; one whose count falls (a gas whose bodies merge: the
    throughput case's candidates go from 2618 to about 200 of 5236 slots within
    ten steps, its touching pairs at the step end from 533 to about 50) fits in
    the sixteenth. Each prefix is one more copy of the work in the program, a
    branch of a ``lax.switch``: under ``vmap``, every branch runs.
    """
    return (size // 16, size // 2) if size >= PREFIX_FROM else ()


def prefix_index(count, sizes):
    """The index of the first of ``sizes`` (ascending) that ``count`` fits in, or
    ``len(sizes)`` when it fits in none (traced)."""
    return sum((count > k).astype(jnp.int32) for k in sizes)


def _blocks(m):
    """The mask ``m`` as rows of :data:`BLOCK` entries (padded with False)."""
    rows = -(-m.shape[0] // BLOCK)
    return jnp.concatenate([m, jnp.zeros((rows * BLOCK - m.shape[0],), m.dtype)]
                           ).reshape(rows, BLOCK)


def _joined(before, within, n: int):
    """The running count of ``n`` entries from each block's count ``before`` it and
    the running count ``within`` it."""
    return (before[:, None] + within).reshape(-1)[:n]


def _within(blocks):
    """Running count within each block (:data:`WITHIN_CPU` on XLA:CPU)."""
    def product(b):
        ones = jnp.triu(jnp.ones((BLOCK, BLOCK), jnp.float32))
        return jnp.dot(b.astype(jnp.float32), ones,
                       precision=jax.lax.Precision.HIGHEST).astype(jnp.int32)

    def cumsum(b):
        return jnp.cumsum(b, axis=1, dtype=jnp.int32)

    return jax.lax.platform_dependent(
        blocks, cpu=product if WITHIN_CPU == "product" else cumsum, default=cumsum)


#: How :func:`_within` counts on XLA:CPU: ``"product"``, a product with a triangular
#: matrix of ones (float32, exact while every sum is an integer below :data:`EXACT`,
#: which :func:`running_count` keeps to), or ``"cumsum"`` (``jnp.cumsum``, as on
#: other backends).
WITHIN_CPU = "product"
#: float32 holds every integer up to 2**24.
EXACT = 2**24


def running_count(mask, bound: int = 1):
    """``jnp.cumsum(mask, dtype=int32)`` of a 1-D mask, or of counts of at most
    ``bound`` each.

    Block by block (:data:`BLOCK`): the running count within each block
    (:func:`_within`), plus the blocks' totals (at most ``BLOCK bound`` each)
    counted the same way, one level up. XLA:CPU's own cumulative sum (a cascade of
    ``reduce_window``) is 2.8x slower (a 32809-entry mask: 231 -> 83 us;
    benchmarks/README.md). A level whose block sums could reach :data:`EXACT`
    (the float32 products would no longer be exact) counts by ``jnp.cumsum``: the
    fifth level up (counts of 16^5 entries of a mask each; 153 of them for a mask
    of 1.6e8 entries). Until
    2026-12-25 a mask of 2**24 entries or more was counted by ``jnp.cumsum`` at
    every level: the candidate pass over the list of the 3-D reference case at
    N = 1e6 (1.6e8 entries) took that path.
    """
    n = mask.shape[0]
    if n <= BLOCK or bound * BLOCK >= EXACT:
        return jnp.cumsum(mask, dtype=jnp.int32)
    blocks = _blocks(mask)
    within = _within(blocks)
    total = within[:, -1]
    return _joined(running_count(total, bound * BLOCK) - total, within, n)


def search(cs, queries):
    """For each query q, the index of the q-th True entry of a mask whose running
    count is ``cs`` (``cs.size`` when there are fewer than q)."""
    def method(m):
        return lambda c, q: jnp.searchsorted(c, q, side="left", method=m)

    if cs.size * queries.size <= COMPARE_ALL:
        return method("compare_all")(cs, queries)
    return jax.lax.platform_dependent(cs, queries, cpu=method(SEARCH_CPU),
                                      default=method(SEARCH_OTHER))


#: :func:`search` compares every query with every entry (one kernel) while their
#: product is at most this: a binary search is a loop of dependent steps, each a kernel.
COMPARE_ALL = 2**16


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
    u = jax.lax.stop_gradient(path.slope(b))
    alpha = jax.lax.stop_gradient(path.curvature(b))

    def norm(a):  # |a| from the components' slices, not a reduce over them
        s = functools.reduce(jnp.add, [a[:, k] * a[:, k] for k in range(a.shape[-1])])
        return jnp.sqrt(s)

    # Written out once: its three readers would each evaluate the chain again.
    return jax.lax.optimization_barrier(2.0 * norm(u) * dt + 0.5 * norm(alpha) * dt * dt)


#: Touching bodies qualify as candidates up to this fraction of r past contact.
TOUCH_SLACK = 1e-9


def list_reach(radius, alive, travel):
    """Per slot (m): how far from its centre a body can meet another this step
    (radius, travel and the touching slack of :func:`candidates`; 0 for a dead
    slot), the reach :meth:`jaxcoh.neighbors.Neighbors.update` keeps the list
    complete for."""
    return jnp.where(alive, (1.0 + TOUCH_SLACK) * radius + travel, 0.0)


#: :func:`candidates` gathers a list of at least this many entries column by column
#: (below, two row gathers). Measured again on jax 0.10.2 (2-core box, the pass
#: alone jitted, medians of 100-200 calls, the two ways alternated in one process):
#: column gathers win from 27616 entries (throughput.py's 2-D gas at N = 3e3:
#: 257-323 -> 103-124 us; the demo's 32808-entry list: 323-386 -> 204-254 us;
#: N = 1e4, 100480 entries: 426-471 -> 241-250 us; 3-D N = 3e3, 130464 entries:
#: 544-972 -> 211-264 us), rows at 7926 entries and below (3-D N = 300: 82-90
#: against 112-145 us). Until 2026-12-25 this was 2**18 from an older measurement
#: (the demo's pass then 158-177 us by columns, 85-143 by rows).
COLUMNS_FROM = 2**14


def candidates(idx, x, radius, alive, travel, size: int) -> Pairs:
    """Pairs of the neighbour list ``idx`` (2, m) that can touch within the step.

    A pair qualifies when its gap is at most the sum of the two bodies' ``travel``
    (plus :data:`TOUCH_SLACK` r: touching bodies always qualify). Padding entries of
    the list (index = capacity) never qualify.
    """
    n = x.shape[0]
    # The test as gap <= travel_a + travel_b + TOUCH_SLACK r_a, rearranged:
    # |x_b - x_a| <= reach_a + reach_b, with reach_a = (1 + TOUCH_SLACK) r_a +
    # travel_a for the pair's first body and r_b + travel_b for its second; -inf for
    # a dead slot and for the padding row n, so that neither qualifies. One table of
    # rows (x, first reach, second reach), gathered twice per entry.
    t = jnp.where(alive, travel, -jnp.inf)
    table = jax.lax.stop_gradient(jnp.concatenate(
        [x, ((1.0 + TOUCH_SLACK) * radius + t)[:, None], (radius + t)[:, None]], axis=1))
    table = jnp.concatenate([table, jnp.zeros((1,) + table.shape[1:], table.dtype)
                             .at[0, -2:].set(-jnp.inf)])
    # The list's padding entries hold n already (jax-md's and the rebuild's); the
    # minimum keeps any larger index on the padding row. No entry is appended: a
    # copy of the whole list every step (1e5 bodies: 13 of 227 ms a step, XLA:CPU
    # thunk trace); an empty list (a list of every pair of one body) gets one.
    if idx.shape[-1] == 0:
        idx = jnp.full((2, 1), n, jnp.int32)
    ii = jnp.minimum(idx[0], n).astype(jnp.int32)
    jj = jnp.minimum(idx[1], n).astype(jnp.int32)
    if ii.shape[0] < COLUMNS_FROM:
        a, b = table[ii], table[jj]
        near = contact.safe_norm(b[:, :-2] - a[:, :-2]) <= a[:, -2] + b[:, -1]
    else:
        # A long list: one gather per column, the squared distance summed component
        # by component (the order of ``jnp.sum``'s); each end gathers the position
        # and its own reach (8 columns an entry, was 10 with radius and travel
        # apart). XLA:CPU wrote two gathered rows out, four fusions reading them:
        # ~44 ms of a 55-60 ms jitted step of the 3-D reference case at N = 1e4
        # (1.3e6 entries; perfetto trace of the XLA:CPU thunks); the column gathers
        # and the test take ~21 ms.
        d = x.shape[-1]
        a = [table[:, k][ii] for k in range(d + 1)]
        b = [table[:, k][jj] for k in list(range(d)) + [d + 1]]
        d2 = functools.reduce(jnp.add, [(b[k] - a[k]) ** 2 for k in range(d)])
        near = jnp.sqrt(d2) <= a[-1] + b[-1]
    out = compact(near, ii, jj, size)
    # Slots past the count hold the list's first entry, (0, 0) if it is padding.
    return dataclasses.replace(out, i=jnp.where(out.i < n, out.i, 0),
                               j=jnp.where(out.j < n, out.j, 0))


def touching(cand: Pairs, x, radius, alive, slack, size: int) -> Pairs:
    """Candidates whose gap is at most ``slack`` (m), compacted.

    ``slack(pairs)`` gives each pair's slack (or ``slack`` is that array for all of
    ``cand``). The resting-contact solvers and the overlap projection run on this
    set. While the candidates fit in the first :data:`PAGE` slots of a larger
    buffer (they are compacted: a settled run's few), only those slots are tested,
    with the same result; so are the first :func:`prefixes` of a larger buffer that
    they fit in.
    """
    def on(k: int):
        def test(_):
            c = cand.head(k)
            s = slack(c) if callable(slack) else slack[:k]
            xs = jax.lax.stop_gradient(x)
            pi, pj = c.i, c.j
            gap = contact.safe_norm(xs[pj] - xs[pi]) - radius[pi] - radius[pj]
            ok = c.valid & alive[pi] & alive[pj] & (gap <= s)
            # At most k of the tested pairs touch: k slots hold them all.
            return compact(ok, pi, pj, min(k, size)).padded(size)
        return test

    if cand.size <= 2 * PAGE:
        return on(cand.size)(None)
    sizes = (PAGE,) + tuple(k for k in prefixes(cand.size) if k > PAGE)
    return jax.lax.switch(prefix_index(cand.count, sizes),
                          [on(k) for k in sizes + (cand.size,)], None)

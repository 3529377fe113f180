"""The step as a whole: neighbours, jit/vmap/recompilation, dense boxes, piles,
finite-difference gradients through multi-particle collisions (issue: core engine)."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcoh as jc
from jaxcoh import compiling, initial
from jaxcoh import neighbors as nb
from jaxcoh.simulate import rollout
from jaxcoh.step import kinetic_energy, total_momentum
from tests._util import (
    assert_same_to_rounding,
    ballistic_config,
    compiled_rollout,
    no_fluid,
)


# ---------------------------------------------------------------- neighbour lists
@pytest.mark.parametrize("dim", [2, 3])
def test_neighbour_candidates_equal_brute_force(dim):
    n = 600
    box = (1.0,) * dim
    r = np.full(n, 0.004)
    pos = initial.place(r, box, rng=dim)
    cfg = jc.Config(dim=dim, box=box, dt=1e-3, capacity=n)
    p = jc.Params.tio2(dim=dim)
    st = jc.init_state(cfg, p, pos, r)
    lst = jc.allocate(cfg, st, cutoff=0.05, skin=0.02)
    assert not lst.all_pairs
    listed = nb.listed_pairs(lst)
    # jax-md lists exactly the pairs within cutoff + skin at build time.
    assert listed == nb.brute_force_pairs(pos, 0.05 + 0.02)
    assert nb.brute_force_pairs(pos, 0.05) <= listed
    # After moving every particle by less than skin / 2 the list stays valid.
    rng = np.random.default_rng(0)
    moved = pos + rng.uniform(-1, 1, pos.shape) * 0.004
    upd = jax.jit(lambda l, x: l.update(x))(lst, jnp.asarray(moved))
    assert nb.brute_force_pairs(moved, 0.05) <= nb.listed_pairs(upd)


@pytest.mark.parametrize("dim,dtype", [(2, np.float64), (3, np.float32)])
@pytest.mark.parametrize("columns_from", [1, None])
def test_candidates_are_the_list_pairs_within_reach(dim, dtype, columns_from,
                                                    monkeypatch):
    """broad.candidates keeps, in list order, the listed pairs of live bodies whose
    gap is within the sum of their travels (plus TOUCH_SLACK r), as a numpy test of
    the same inequality finds them; padding entries and dead bodies never qualify.
    Both ways of gathering (two row gathers below COLUMNS_FROM entries, one per
    column from it) give these pairs."""
    from jaxcoh import broad

    if columns_from is not None:
        monkeypatch.setattr(broad, "COLUMNS_FROM", columns_from)
    rng = np.random.default_rng(dim)
    n = 60
    x = rng.uniform(0, 1, (n, dim)).astype(dtype)
    r = rng.uniform(0.01, 0.05, n).astype(dtype)
    travel = rng.uniform(0, 0.1, n).astype(dtype)
    alive = rng.uniform(size=n) > 0.2
    i, j = np.triu_indices(n, 1)
    keep = rng.uniform(size=i.size) > 0.3  # a list of some of the pairs, padded
    idx = np.full((2, keep.sum() + 25), n, np.int32)
    idx[:, :keep.sum()] = np.stack([i[keep], j[keep]])
    li, lj = idx[0, :keep.sum()], idx[1, :keep.sum()]
    gap = np.linalg.norm(x[lj] - x[li], axis=-1) - r[li] - r[lj]
    want = (alive[li] & alive[lj] & (gap <= travel[li] + travel[lj] +
                                     broad.TOUCH_SLACK * r[li]))
    assert 10 < want.sum() < want.size - 10  # both outcomes occur
    size = int(want.sum()) + 7
    # a function of this test's own (jit's cache is per function: the other
    # parametrisation's trace would be reused across the monkeypatch)
    got = jax.jit(lambda *a: broad.candidates(*a, size))(
        jnp.asarray(idx), jnp.asarray(x), jnp.asarray(r), jnp.asarray(alive),
        jnp.asarray(travel))
    m = int(want.sum())
    assert int(got.count) == m
    np.testing.assert_array_equal(np.asarray(got.i)[:m], li[want])
    np.testing.assert_array_equal(np.asarray(got.j)[:m], lj[want])
    np.testing.assert_array_equal(np.asarray(got.valid), np.arange(size) < m)


def _can_touch(x, reach):
    """The pairs (i < j) within reach_i + reach_j of each other at ``x`` (brute force)."""
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    return {(i, j) for i, j in zip(*np.nonzero(np.triu(
        d <= reach[:, None] + reach[None], k=1)), strict=True)}


@pytest.mark.parametrize("dim", [2, 3])
def test_list_kept_only_while_it_holds_every_pair_that_can_touch(dim):
    """``Neighbors.update(x, reach)`` keeps the list unless a pair within
    reach_a + reach_b may be missing (neighbors.needs_rebuild), and rebuilds it then.

    Moves from 0.2 to 4 times half the skin, with reaches of up to a quarter of the
    cutoff: every kept list holds every pair that can touch (brute force), a rebuilt
    list is jax-md's list at the new positions, and every move within jax-md's own
    rule (half the skin, reach within the cutoff) keeps the list. Bodies that jump by
    more than half the skin (a merge moves its slot to the centre of mass) keep it
    while the reaches leave room, which jax-md's rule would rebuild."""
    n, cut, skin = 400, 0.05, 0.02
    box = (1.0,) * dim
    r = np.full(n, 0.004)
    pos = initial.place(r, box, rng=dim)
    cfg = jc.Config(dim=dim, box=box, dt=1e-3, capacity=n)
    st = jc.init_state(cfg, jc.Params.tio2(dim=dim), pos, r)
    lst = jc.allocate(cfg, st, cutoff=cut, skin=skin)
    assert not lst.all_pairs and lst.radius == pytest.approx(cut + skin)
    update = jax.jit(lambda l, x, q: l.update(x, q))
    pos = np.asarray(lst.nl.reference_position)
    rng = np.random.default_rng(dim)
    kept = rebuilt = jumps_kept = 0
    for trial in range(24):
        move = (0.2 + 3.8 * trial / 23) * skin / 2
        step = rng.normal(size=pos.shape)
        step *= move * rng.uniform(0, 1, (n, 1)) / np.linalg.norm(step, axis=1)[:, None]
        moved = np.clip(pos + step, 0.01, 0.99)
        reach = rng.uniform(0.004, 0.25 * cut, n)
        out = update(lst, jnp.asarray(moved), jnp.asarray(reach))
        assert not bool(out.did_overflow)
        ref = np.asarray(out.nl.reference_position)
        can_touch = _can_touch(moved, reach)
        if np.array_equal(ref, pos):
            kept += 1
            assert can_touch <= nb.listed_pairs(out)
            jumps_kept += np.linalg.norm(moved - pos, axis=1).max() > skin / 2
        else:
            rebuilt += 1
            np.testing.assert_array_equal(ref, moved)
            assert nb.listed_pairs(out) == nb.brute_force_pairs(moved, cut + skin)
            assert can_touch <= nb.listed_pairs(out)
        jaxmd_keeps = (np.linalg.norm(moved - pos, axis=1).max() <= skin / 2
                       and 2 * reach.max() <= cut)
        assert not (jaxmd_keeps and not np.array_equal(ref, pos))
    assert kept >= 4 and rebuilt >= 4 and jumps_kept >= 1, (kept, rebuilt, jumps_kept)
    # A dead slot (reach 0) never forces a rebuild, wherever it is.
    far = pos.copy()
    far[0] = [0.99] * dim
    out = update(lst, jnp.asarray(far), jnp.asarray(np.where(np.arange(n) == 0, 0.0,
                                                               0.004)))
    np.testing.assert_array_equal(np.asarray(out.nl.reference_position), pos)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_rebuild_bound_sums_the_two_largest_reaches_ties_included(dtype):
    """needs_rebuild's bound (no movers): the list is rebuilt once the two largest
    q = move + reach sum to the list radius (less REBUILD_MARGIN). At the build
    positions q is the reach: two bodies tied for the largest count twice, the
    largest is not counted twice when it stands alone, and a dead slot (reach 0)
    counts nothing however far it moved."""
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        pytest.skip("float64 needs jax_enable_x64")
    x = jnp.zeros((6, 2), dtype)
    rebuild = jax.jit(nb.needs_rebuild)

    def needs(reach, radius, moved=x):
        return bool(rebuild(moved, x, jnp.asarray(reach, dtype), dtype(radius)))

    tied = [0.3, 0.1, 0.3, 0.05, 0.0, 0.0]       # two largest: 0.3 + 0.3
    assert needs(tied, 0.59) and not needs(tied, 0.61)
    alone = [0.3, 0.25, 0.1, 0.25, 0.0, 0.0]     # two largest: 0.3 + 0.25
    assert needs(alone, 0.54) and not needs(alone, 0.56)
    # Slot 4 is dead (reach 0) and far from where it was built: no rebuild.
    far = x.at[4].set(10.0)
    assert not needs(alone, 0.56, far)
    # Alive, the same move is counted (10 + 0.01 + 0.3).
    assert needs([0.3, 0.25, 0.1, 0.25, 0.01, 0.0], 0.56, far)


def test_far_apart_movers_keep_the_list_and_meeting_movers_rebuild_it(monkeypatch):
    """needs_rebuild past the two-largest-moves bound: two bodies far apart that each
    jump 0.6 of the list radius (a merge's jump to a centre of mass; the bound alone
    rebuilds: 1.2 radius > radius) keep the list, and it holds every pair that can
    touch (brute force); two bodies not listed together jumping to touching
    distance of each other rebuild it (the rebuilt list is every pair within the
    radius); with fewer movers allowed than there are (MOVERS = 1) the far jumps
    rebuild it too."""
    n, cut, skin, dim = 400, 0.05, 0.02, 3
    box = (1.0,) * dim
    r = np.full(n, 0.004)
    pos = initial.place(r, box, rng=7)
    cfg = jc.Config(dim=dim, box=box, dt=1e-3, capacity=n)
    st = jc.init_state(cfg, jc.Params.tio2(dim=dim), pos, r)
    lst = jc.allocate(cfg, st, cutoff=cut, skin=skin)
    radius = lst.radius
    pos = np.asarray(lst.nl.reference_position)
    reach = np.full(n, 0.005)
    a, b = int(np.argmin(pos[:, 0])), int(np.argmax(pos[:, 0]))   # ~1 m apart
    assert np.linalg.norm(pos[a] - pos[b]) > 10 * radius

    def update(moved):
        return jax.jit(lambda l, x, q: l.update(x, q))(lst, jnp.asarray(moved),
                                                       jnp.asarray(reach))

    # Jumps of 0.6 radius into space free within the radius (so no other body is
    # near a mover: the list cannot be short there).
    free = pos.copy()
    for k, sign in ((a, 1.0), (b, -1.0)):
        for u in np.random.default_rng(k).normal(size=(200, dim)):
            u[0] = sign * abs(u[0])
            y = pos[k] + 0.6 * radius * u / np.linalg.norm(u)
            others = np.delete(free, k, axis=0)
            if (np.all((y > 0.01) & (y < 0.99)) and
                    np.linalg.norm(others - y, axis=1).min() > 2.5 * 0.005):
                free[k] = y
                break
        assert not np.array_equal(free[k], pos[k])
    out = update(free)
    np.testing.assert_array_equal(np.asarray(out.nl.reference_position), pos)  # kept
    assert _can_touch(free, reach) <= nb.listed_pairs(out)
    # Two bodies 1.05-1.25 radius apart (not listed together) jump towards each
    # other to 0.009 apart (within their reaches): the only movers, they meet, and
    # the list is rebuilt.
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    i, j = (int(v[0]) for v in np.nonzero(np.triu((d > 1.05 * radius) &
                                                   (d < 1.25 * radius), k=1)))
    assert (i, j) not in nb.listed_pairs(lst)
    mid, u = (pos[i] + pos[j]) / 2, (pos[j] - pos[i]) / d[i, j]
    meet = pos.copy()
    meet[i], meet[j] = mid - 0.0045 * u, mid + 0.0045 * u
    q = np.linalg.norm(meet - pos, axis=1) + reach
    assert q[i] + q[j] > radius and np.sum(q >= radius - q.max()) == 2
    assert (i, j) in _can_touch(meet, reach)
    out = update(meet)
    np.testing.assert_array_equal(np.asarray(out.nl.reference_position), meet)
    assert nb.listed_pairs(out) == nb.brute_force_pairs(meet, radius)
    # More movers than MOVERS: rebuilt, however far apart.
    monkeypatch.setattr(nb, "MOVERS", 1)
    out = update(free)
    np.testing.assert_array_equal(np.asarray(out.nl.reference_position), free)


@pytest.mark.parametrize("dim", [2, 3])
def test_sorted_cells_rebuild_lists_every_pair_within_the_radius_once(dim):
    """neighbors.sorted_cells_rebuild (the step's rebuild of a cell-list list)
    against brute force: bodies in clusters (many to a cell), stacked on one point
    (dead slots at a merge), outside the box and on its far faces, on grids of 14,
    3 and 1 cells a side: every pair (i < j) closer than the list radius once, the rest of
    the buffer padding (``capacity``), in jit, float32 and float64, the bodies in one
    block or in eleven (the last one short); a run of cells
    longer than its static width (8 here, where 20 slots share a point), or more
    pairs than the buffer holds, is the list's overflow (never a silently short
    list)."""
    n, cut, skin = 400, 0.05, 0.02
    box = (1.0,) * dim
    r = np.full(n, 0.004)
    cfg = jc.Config(dim=dim, box=box, dt=1e-3, capacity=n)
    st = jc.init_state(cfg, jc.Params.tio2(dim=dim), initial.place(r, box, rng=dim), r)
    lst = jc.allocate(cfg, st, cutoff=cut, skin=skin)
    # The allocation's rebuild: on the cells (of the list radius, or of half of it)
    # whose rows x run width is the smaller.
    mult = cfg.neighbor_capacity_multiplier
    wide = 3 * lst.nl.cell_list_capacity
    half = nb.row_capacity([st.position], box, cut + skin, mult * nb.SPLIT_SLACK, 3, 2)
    assert wide >= nb.row_capacity([st.position], box, cut + skin, mult, 1)
    entries = {1: len(nb._half_stencil(dim, 1)) * wide,
               2: len(nb._half_stencil(dim, 2)) * half}
    split = min(entries, key=entries.get)
    assert lst.rebuild.split == split
    assert lst.rebuild.sorted_cells == (box, cut + skin, n, {1: wide, 2: half}[split])
    rng = np.random.default_rng(dim)
    centres = rng.uniform(0, 1, (6, dim))
    x = centres[rng.integers(0, 6, n)] + rng.normal(0, 0.03, (n, dim))
    x[:20] = x[20]                                   # stacked slots
    x[20:30] = rng.uniform(-0.05, 1.05, (10, dim))   # a few outside the box
    x[30:35] = 1.0                                   # on the far faces
    checked = 0
    for radius, split, dtype, block in itertools.product(
            (cut + skin, 0.3, 0.9),           # 14, 3 and 1 cells a side (28, 6, 2 split)
            (1, 2), (np.float64, np.float32),
            (None, 37)):                      # one block, or 11 (the last of 30 bodies)
        want = nb.brute_force_pairs(x, radius)
        xd = jnp.asarray(x, dtype)
        width = nb.row_capacity([xd], box, radius, 1.0, 0, split)  # just fits
        fits = nb.sorted_cells_rebuild(box, radius, n, len(want) + 7, width, split,
                                       block)
        out = jax.jit(fits)(xd, lst.nl)
        assert not bool(out.did_buffer_overflow)
        idx = np.asarray(out.idx)
        assert idx.shape == (2, len(want) + 7)
        got = list(zip(idx[0][:len(want)].tolist(), idx[1][:len(want)].tolist(),
                       strict=True))
        assert set(got) == nb.brute_force_pairs(np.asarray(xd, np.float64), radius)
        assert len(set(got)) == len(got) and all(i < j for i, j in got)
        assert np.all(idx[:, len(want):] == n)
        np.testing.assert_array_equal(np.asarray(out.reference_position), xd)
        checked += 1
    for split, block in itertools.product((1, 2), (None, 37)):
        width = nb.row_capacity([xd], box, radius, 1.0, 0, split)
        short_row = nb.sorted_cells_rebuild(box, radius, n, len(want) + 7, 8, split,
                                            block)
        short_buf = nb.sorted_cells_rebuild(box, radius, n, len(want) - 1, width, split,
                                            block)
        assert bool(jax.jit(short_row)(xd, lst.nl).did_buffer_overflow)
        assert bool(jax.jit(short_buf)(xd, lst.nl).did_buffer_overflow)
    assert checked == 24


def test_default_skin_is_half_the_cutoff_at_every_size():
    """neighbors.default_skin: half the cutoff at every size (4096, 2^15 and 2^17,
    the old switches to the whole cutoff, and 1e6 bodies), for a single list and for
    an ensemble's lists alike; a skin the config names is kept."""
    from jaxcoh import ensemble

    for n in (2**12, 2**15, 2**17, 10**6):
        cfg = jc.Config(dim=3, box=(1.0,) * 3, dt=1e-4, capacity=n)
        assert nb.default_skin(cfg, 2e-6) == pytest.approx(0.5 * 2e-6)
    n = 1024
    box = (0.01, 0.01)  # the area fraction of 4096 of them in 0.02 m
    r = np.full(n, 2e-5)
    cfg = jc.Config(dim=2, box=box, dt=1e-4, capacity=n)
    p = jc.Params.tio2(2)
    st = jc.init_state(cfg, p, initial.place(r, box, rng=1), r)
    batch = jax.tree.map(lambda a: jnp.stack([a, a]), st)
    lst = jc.allocate(cfg, st)
    assert not lst.all_pairs and lst.skin == pytest.approx(0.5 * lst.cutoff)
    lists = ensemble.allocate(cfg, batch)
    assert lists.skin == pytest.approx(0.5 * lists.cutoff)
    named = jc.allocate(cfg.replace(skin=0.3 * lst.cutoff), st, cutoff=lst.cutoff)
    assert named.skin == pytest.approx(0.3 * lst.cutoff)


def test_all_pairs_list_holds_every_pair_wherever_the_bodies_go():
    """Up to ``neighbors.SMALL`` slots the list holds every pair of slots (the dead
    one too) and the step keeps it as it is (no rebuild): bodies moved anywhere in
    the box, here to its corners, are all still listed."""
    n = 12
    cfg = jc.Config(dim=2, box=(0.2, 0.2), dt=1e-3, capacity=n)
    p = jc.Params.tio2(2)
    pos = initial.place(np.full(n - 1, 0.005), cfg.box, rng=3)
    st = jc.init_state(cfg, p, pos, 0.005)
    lst = jc.allocate(cfg, st)
    assert lst.all_pairs and lst.cutoff >= np.hypot(0.2, 0.2)
    every = {(i, j) for i in range(n) for j in range(i + 1, n)}
    assert nb.listed_pairs(lst) == every
    corners = np.array([[0.005, 0.005], [0.195, 0.195], [0.005, 0.195], [0.195, 0.005]])
    moved = np.concatenate([corners, pos[4:], np.asarray(st.position[n - 1:])])
    assert nb.brute_force_pairs(moved, lst.cutoff) == every
    upd = jax.jit(lambda l, x: l.update(x))(lst, jnp.asarray(moved))
    assert nb.listed_pairs(upd) == every and not bool(upd.did_overflow)
    s1, lst1, info = jax.jit(jc.make_step(cfg))(p, st.replace(position=jnp.asarray(
        moved)), lst)
    assert nb.listed_pairs(lst1) == every and int(info.status) == 0


@pytest.mark.parametrize("method,within", [("scan", "product"),
                                           ("scan_unrolled", "cumsum")])
def test_compaction_keeps_the_first_true_entries_in_order(method, within, monkeypatch):
    """broad.first_true against NumPy's flatnonzero: the first ``size`` True
    entries in order, padded with 0, and the full count (above ``size`` when the
    buffer is short), for sparse, dense, empty and all-True masks, short ones and
    ones long enough for the search among blocks (FEW_FROM), with a few True
    entries (at most PAGE: one page) or more, and masks of SPARSE entries a slot or
    more (every slot found by the blocks); for a buffer of PREFIX_FROM slots or
    more (2400), with a count within its first sixteenth or half (only those slots
    are searched for) or beyond; with the CPU's search and running count and with the other
    backends' (run here on the CPU). broad.running_count equals NumPy's cumsum."""
    from jaxcoh import broad

    monkeypatch.setattr(broad, "SEARCH_CPU", method)
    monkeypatch.setattr(broad, "WITHIN_CPU", within)
    rng = np.random.default_rng(3)
    # functions of this test's own (jit's cache is per function: the other
    # parametrisation's trace would be reused across the monkeypatch)
    f = jax.jit(lambda m, size: broad.first_true(m, size), static_argnums=1)
    cum = jax.jit(lambda m: broad.running_count(m))
    big = broad.FEW_FROM + 37
    sparse = broad.SPARSE * 2400 + 101  # SPARSE entries a slot for every size
    for m, p_true in ((1, 1.0), (7, 0.0), (500, 0.02), (500, 0.5), (4000, 0.999),
                      (big, 0.0), (big, 3 / big), (big, broad.PAGE / big),
                      (big, 0.02), (big, 0.05), (big, 0.2), (big, 1.0),
                      (sparse, 100 / sparse), (sparse, 1000 / sparse),
                      (sparse, 0.05), (sparse, 0.2)):
        mask = rng.random(m) < p_true
        np.testing.assert_array_equal(np.asarray(cum(jnp.asarray(mask))),
                                      np.cumsum(mask))
        want = np.flatnonzero(mask)
        for size in (1, 8, 64, 600, 2400):
            sel, count = f(jnp.asarray(mask), size)
            got = np.asarray(sel)
            assert int(count) == want.size
            k = min(size, want.size)
            np.testing.assert_array_equal(got[:k], want[:k])
            assert np.all(got[k:] == 0)


def test_running_count_is_exact_past_float32s_integers(monkeypatch):
    """broad.running_count counts blocks of 16 by float32 products, each block's sum
    below 2**24, and adds the blocks before it as int32: a mask of 2**24 + 2**20 +
    4097 entries, 1 % of them False (its running count passes 2**24 at odd values;
    until 2026-12-25 masks from 2**24 entries were counted by jnp.cumsum alone),
    equals NumPy's cumsum, and so does first_true's compaction of it (the
    candidate pass of a list of 1.6e8 entries takes this path). A block's sum
    reaches 2**24 only past 2**28 entries, too many for the suite: with the limit
    cut to 2**9, so that the third level up counts by jnp.cumsum, masks and
    counts of at most 16 still equal NumPy's."""
    from jaxcoh import broad

    rng = np.random.default_rng(5)
    mask = rng.random(2**24 + 2**20 + 4097) > 0.01
    got = np.asarray(jax.jit(broad.running_count)(jnp.asarray(mask)))
    want = np.cumsum(mask)
    assert want[-1] > 2**24 + 1
    np.testing.assert_array_equal(got, want)
    sel, count = jax.jit(broad.first_true, static_argnums=1)(jnp.asarray(mask), 3000)
    assert int(count) == want[-1]
    np.testing.assert_array_equal(np.asarray(sel), np.flatnonzero(mask)[:3000])
    del got, want, mask
    monkeypatch.setattr(broad, "EXACT", 2**9)
    small = rng.random(70_001) < 0.3
    np.testing.assert_array_equal(np.asarray(broad.running_count(jnp.asarray(small))),
                                  np.cumsum(small))
    counts = rng.integers(0, 17, size=9_999)
    np.testing.assert_array_equal(
        np.asarray(broad.running_count(jnp.asarray(counts, jnp.int32), 16)),
        np.cumsum(counts))


@pytest.mark.parametrize("count", [5, 64, 65, 150, 151, 240])
@pytest.mark.parametrize("prefix_from", [None, 300])
def test_touching_set_is_every_close_candidate_in_order(count, prefix_from, monkeypatch):
    """broad.touching against NumPy: the valid candidates (the first ``count`` of a
    300-slot buffer) of two live bodies whose gap is at most the slack, in buffer
    order, padded with 0, and their full count (over a short buffer too). With at
    most PAGE candidates only the buffer's first PAGE slots are tested (5, 64); from
    PREFIX_FROM slots (300 here) with at most half the buffer's, only its first half
    (65, 150; its sixteenth is below PAGE); else the whole buffer: all give NumPy's
    set. The slack is given per pair (a function of the tested pairs) or as an
    array for the whole buffer; the set's buffer holds 32, 2 or 200 slots (200:
    more than a prefix tests, whose touching pairs fill its first slots)."""
    from jaxcoh import broad

    if prefix_from is not None:
        monkeypatch.setattr(broad, "PREFIX_FROM", prefix_from)

    rng = np.random.default_rng(7)
    n, size = 40, 300
    x = rng.random((n, 2)) * 1e-4
    r = rng.uniform(2e-6, 6e-6, n)
    alive = rng.random(n) < 0.9
    i = rng.integers(0, n, size)
    j = (i + rng.integers(1, n, size)) % n
    valid = np.arange(size) < count
    cand = broad.Pairs(i=jnp.asarray(i, jnp.int32), j=jnp.asarray(j, jnp.int32),
                       valid=jnp.asarray(valid), count=jnp.asarray(count, jnp.int32))
    gap = np.linalg.norm(x[j] - x[i], axis=1) - r[i] - r[j]
    slack = np.quantile(gap[:count], 0.75) + 1e-3 * (r[i] + r[j])
    alive[[i[0], j[0], i[count - 1], j[count - 1]]] = True  # the first and last
    slack[[0, count - 1]] = gap[[0, count - 1]] + 1e-9       # candidates qualify
    want = np.flatnonzero(valid & alive[i] & alive[j] & (gap <= slack))
    assert 2 <= want.size < count
    def per_pair(c):  # the tested pairs are the buffer's first slots
        return jnp.asarray(slack)[:c.i.shape[0]]

    for k, sl in ((32, per_pair), (32, jnp.asarray(slack)), (2, per_pair),
                  (200, per_pair)):
        got = jax.jit(lambda x, al, sl=sl, k=k: broad.touching(
            cand, x, jnp.asarray(r), al, sl, k))(jnp.asarray(x), jnp.asarray(alive))
        assert int(got.count) == want.size
        m = min(k, want.size)
        np.testing.assert_array_equal(np.asarray(got.i)[:m], i[want[:m]])
        np.testing.assert_array_equal(np.asarray(got.j)[:m], j[want[:m]])
        np.testing.assert_array_equal(np.asarray(got.valid), np.arange(k) < want.size)


def test_every_page_of_accepted_events_is_applied(monkeypatch):
    """One step of one collision round: ten head-on pairs of equal spheres (r = 0.1 m,
    gap 0.02 m, +-1 m/s, e = 0.5; no fluid, gravity, cohesion or friction) that all
    meet within it. The round works on pages (PAGE_FROM below the buffer) and
    responds to its ten accepted events in pages of 3 (EVENT_PAGE): every sphere
    leaves with -e times its approach velocity (equal masses: v' = -e v), and at the
    step end each pair is 2r + e (dt - t*) 2v apart, t* = gap / 2v. A round that
    applied only its first page of events leaves seven pairs flying through each
    other."""
    from jaxcoh import events

    n_pairs, r, gap, v, e, dt = 10, 0.1, 0.02, 1.0, 0.5, 0.1
    y = 0.5 + 0.8 * np.arange(n_pairs)
    pos = np.concatenate([np.stack([np.full(n_pairs, 3.0), y], 1),
                          np.stack([np.full(n_pairs, 3.0 + 2 * r + gap), y], 1)])
    vel = np.concatenate([np.tile([v, 0.0], (n_pairs, 1)),
                          np.tile([-v, 0.0], (n_pairs, 1))])
    cfg = ballistic_config(box=(10.0, 10.0), dt=dt, capacity=2 * n_pairs, n_rounds=1,
                           wall_rounds=0, merge=False)
    p = no_fluid(gravity=False, restitution=e)
    st = jc.init_state(cfg, p, pos, np.full(2 * n_pairs, r), velocity=vel)
    lst = jc.allocate(cfg, st)
    monkeypatch.setattr(events, "PAGE_FROM", 8)
    monkeypatch.setattr(events, "EVENT_PAGE", 3)
    assert events.page_size(cfg.pairs) is not None
    s, _, info = jax.jit(jc.make_step(cfg))(p, st, lst)
    assert int(info.pair_collisions) == n_pairs and int(info.status) == 0
    np.testing.assert_allclose(np.asarray(s.velocity), -e * vel, rtol=1e-9, atol=1e-12)
    sep = np.asarray(s.position[n_pairs:, 0] - s.position[:n_pairs, 0])
    t_star = gap / (2 * v)
    np.testing.assert_allclose(sep, 2 * r + e * 2 * v * (dt - t_star), rtol=1e-9)


@pytest.mark.parametrize("brownian", [False, True])
def test_paged_rounds_give_the_whole_buffers_results(brownian, monkeypatch):
    """A fast start that settles (48 bodies at 0.5 m/s rms, every pair a slot: 1128, pages
    of 141; Brownian, at 1 m/s rms, 1100 slots, pages of 138, all 8 of them used at the
    start, the last one starting 4 slots early so that it overlaps the one before it: a
    round that skipped that page fails here) holds candidates in several pages of the
    buffer at the start and in one by the end, its accepted events in pages of 5. The
    rollout, its event counts and its forward-mode derivative in e (whole buffer when
    differentiated) equal those of the same step without pages (PAGE_FROM above the
    buffer): the event counts exactly, the state and the tallies to rounding,
    deterministic or Brownian (each pair's bridge draw read from its page). The two are
    different XLA programs, and XLA:CPU fuses the same arithmetic differently in them,
    so a few values differ in the last bits (2-4 of the 96 positions by 1-2 ulp in the
    runs tried; which ones, if any, changes with the program around the step; once, a
    velocity that cancels to 0.0 in one came out 1.1e-19 m/s in the other, so each field
    is compared to 1e-12 of its own largest value as well)."""
    from jaxcoh import events, scenarios
    from jaxcoh.step import make_counts

    case = scenarios.load_case("demo").override(
        particles=dict(n=48, velocity_rms=1.0 if brownian else 0.5))
    cfg, p, st = scenarios.build(case)
    cfg = cfg.replace(pair_capacity=1100 if brownian else 48 * 47 // 2,
                      brownian=brownian)
    lst = jc.allocate(cfg, st)
    page = events.page_size(cfg.pairs)
    assert page == (138 if brownian else 141)

    def run(page_from, wall_from):
        monkeypatch.setattr(events, "PAGE_FROM", page_from)
        monkeypatch.setattr(events, "WALL_FROM", wall_from)
        monkeypatch.setattr(events, "WALL_PAGE", WALL_PAGE)
        monkeypatch.setattr(events, "EVENT_PAGE", 5)  # several pages of events a round
        step = jc.make_step(cfg)

        def out(e):
            s, _, tot, _ = rollout(step, p.replace(restitution=e), st, lst, 250)
            return kinetic_energy(s), (s, tot)

        _, (s, tot) = compiling.jit(out)(p.restitution)
        ke, dke = compiling.jit(lambda e: jax.jvp(lambda e: out(e)[0], (e,), (1.0,)))(
            p.restitution)
        return s, tot, ke, dke

    WALL_PAGE = 12
    s1, tot1, ke1, d1 = run(events.PAGE_FROM, 1)
    s0, tot0, ke0, d0 = run(10**9, 10**9)
    counts = jax.jit(lambda s: make_counts(cfg)(p, s, lst)[0])
    assert int(counts(st)) > (7 if brownian else 3) * page, counts(st)
    assert int(counts(st)) <= cfg.pairs and int(counts(s1)) <= page, counts(s1)
    # The wall events of the paged run: of every body while more than WALL_PAGE
    # can reach a wall (the start), of those alone by the end.
    reach = jax.jit(lambda s: _may_reach_wall_count(cfg, p, s))
    assert int(reach(st)) > WALL_PAGE >= int(reach(s1)) > 0, (reach(st), reach(s1))
    assert int(tot1.pair_collisions) > 0 and int(tot1.merges) > 0
    for f in ("pair_collisions", "wall_collisions", "pair_resting", "merges", "status"):
        assert int(getattr(tot1, f)) == int(getattr(tot0, f)), f

    same = assert_same_to_rounding
    for f in ("position", "velocity", "spin", "radius", "alive", "n_primary"):
        same(np.asarray(getattr(s1, f)), np.asarray(getattr(s0, f)), f)
    for f in ("merges_soft", "cohesive_impulse", "wall_impulse"):
        same(np.asarray(getattr(tot1, f)), np.asarray(getattr(tot0, f)), f)
    same(np.asarray([ke1, d1]), np.asarray([ke0, d0]))
    assert np.isfinite(float(d1)) and float(d1) != 0.0


def test_on_used_works_on_the_first_prefix_that_every_count_fits_in(monkeypatch):
    """resting.on_used: with sets of 32 slots (prefixes of 2 and 16 slots), fn sees
    their first 2 slots while every set's count is at most 2, their first 16 while
    at most 16 (per-slot outputs padded back with zeros), all 32 once one count is
    above; under jvp always all 32 (the whole sets when differentiated); below
    PREFIX_FROM slots always all of them."""
    from jaxcoh import broad, resting

    monkeypatch.setattr(broad, "PREFIX_FROM", 32)
    assert broad.prefixes(32) == (2, 16)
    idx = jnp.arange(32, dtype=jnp.int32)

    def sets(counts):
        return [broad.Pairs(i=idx, j=idx + 1, valid=idx < c, count=jnp.int32(c))
                for c in counts]

    def fn(sets, per_slot, a):
        seen = jnp.asarray(sets[0].size, a.dtype)
        return a * seen, [jnp.where(sets[0].valid, per_slot[0] + a, 0.0)]

    w = jnp.arange(32.0)
    for counts, size in (((2, 1), 2), ((0, 0), 2), ((3, 2), 16), ((16, 3), 16),
                         ((16, 17), 32), ((33, 2), 32)):
        out, (slot,) = jax.jit(lambda a, c=counts: resting.on_used(fn, sets(c), [w], a))(
            2.0)
        assert float(out) == 2.0 * size, (counts, out)
        assert slot.shape == (32,)
        want = np.where(np.arange(32) < min(counts[0], 32), np.arange(32.0) + 2.0, 0.0)
        np.testing.assert_array_equal(np.asarray(slot), want)
    _, d = jax.jvp(lambda a: resting.on_used(fn, sets((1, 1)), [w], a)[0], (2.0,), (1.0,))
    assert float(d) == 32.0
    monkeypatch.setattr(broad, "PREFIX_FROM", 33)
    out, _ = jax.jit(lambda a: resting.on_used(fn, sets((1, 1)), [w], a))(2.0)
    assert float(out) == 64.0


def test_touching_set_prefixes_give_the_whole_sets_results(monkeypatch):
    """12 spheres dropped into a bin (the ``pile`` fixture's) settle, their touching
    sets in a buffer of 30 slots: none or one touching pair while they fall, at
    most 15 for the first ~300 steps, more later. With PREFIX_FROM at 1 the step
    works on the sets' first 1 or 15 slots while they fit and on all 30 after
    (resting.on_used). Along the trajectory, each step, from the same state, gives
    the same event counts as the step without prefixes (PREFIX_FROM above the
    buffer), exactly, and the same state, tallies and forward-mode derivatives in
    the friction coefficient f (whole sets when differentiated) to rounding. Step
    by step, not over a rollout: a bouncing pile is chaotic, and the rollouts of two
    XLA programs of the same arithmetic part after a few hundred steps (each
    program's own rounding; 600-step rollouts of the one whole-set step gave 5297 to
    5633 pair events as the program around it changed)."""
    from jaxcoh import broad

    cfg, p, s, lst, _ = _dropped_pile(contact_capacity=30)
    monkeypatch.setattr(broad, "PREFIX_FROM", 1)
    assert broad.prefixes(30) == (1, 15)

    def steps(prefix_from):
        monkeypatch.setattr(broad, "PREFIX_FROM", prefix_from)
        step = jc.make_step(cfg)
        forward = compiling.jit(lambda s, lst: step(p, s, lst))

        def moved(f, s):
            out = step(p.replace(friction=f), s, lst)[0]
            return out.position, out.velocity, out.spin

        tangent = compiling.jit(lambda s: jax.jvp(lambda f: moved(f, s), (p.friction,),
                                                  (1.0,))[1])
        forward(s, lst), tangent(s)  # both compiled under this PREFIX_FROM
        return forward, tangent

    (f1, t1), (f0, t0) = steps(1), steps(10**9)
    same = assert_same_to_rounding
    touching, derivatives = [], 0
    for k in range(600):
        (s1, _, i1), (s0, lst, i0) = f1(s, lst), f0(s, lst)
        for f in ("pair_collisions", "wall_collisions", "pair_resting", "wall_resting",
                  "overlaps", "contacts", "status"):
            assert int(getattr(i1, f)) == int(getattr(i0, f)), (k, f)
        for f in ("position", "velocity", "spin"):
            same(np.asarray(getattr(s1, f)), np.asarray(getattr(s0, f)), f"{k} {f}")
        for f in ("wall_impulse", "max_overlap"):
            same(np.asarray(getattr(i1, f)), np.asarray(getattr(i0, f)), f"{k} {f}")
        if k % 50 == 49:
            d1, d0 = t1(s), t0(s)
            for a, b in zip(d1, d0, strict=True):
                same(np.asarray(a), np.asarray(b), f"{k} derivative")
            derivatives += any(np.any(np.asarray(a) != 0) for a in d1)
        touching.append(int(i0.contacts))
        s = s0
    touching = np.asarray(touching)
    # Every prefix ran, and the whole sets.
    assert np.any(touching <= 1) and np.any((touching > 1) & (touching <= 15)), touching
    assert touching[:300].max() <= 15 < touching.max() <= 30, touching
    assert derivatives > 0
    assert int(i0.pair_resting) > 0 or int(i0.wall_resting) > 0


def _may_reach_wall_count(cfg, p, s):
    """How many bodies of ``s`` can reach a wall in the next step's first round."""
    from jaxcoh import events, flight
    from jaxcoh.step import _start

    path = flight.resolve(cfg)
    b, _, _ = _start(cfg, path, p, s)
    rows = path.rows(b)
    return jnp.sum(events.may_reach_wall(b.x, rows["u"], rows["alpha"], b.radius, b.tp,
                                         b.alive, jnp.asarray(cfg.box, b.x.dtype),
                                         cfg.dt))


@pytest.mark.parametrize("near", [4, 40])
def test_wall_times_of_the_bodies_that_can_reach_a_wall_are_every_bodys(near):
    """``events.wall_times`` with a page (the wall times of impact of the bodies that
    can reach a wall alone, while they fit in it) gives every body the time and the
    wall that ``toi.wall_toi`` gives it. ``near`` of 300 bodies (dead ones among them)
    can reach a wall: by their speed, by their acceleration alone (at rest, pressed
    on), touching it, or 1.3 times their travel from it (no root in the step); the
    others are 2.5 times their travel away. With 4 of them the page's path runs,
    with 40 every body's."""
    from jaxcoh import events, toi
    from jaxcoh.flight import Bodies

    rng = np.random.default_rng(11)
    n, dt, dim = 300, 1e-4, 2
    box = np.array([4e-4, 3e-4])
    r = rng.uniform(2e-6, 6e-6, n)
    u = rng.normal(0, 0.05, (n, dim))
    alpha = rng.normal(0, 10.0, (n, dim))
    tp = rng.uniform(0, 0.5 * dt, n)
    s = dt - tp
    k = np.arange(near)
    axis, side, kind = k % dim, (k // dim) % 2, k % 4
    sign = np.where(side, 1.0, -1.0)  # towards the wall
    u[k, axis] = np.where(kind == 1, 0.0, sign * np.abs(u[k, axis]))
    alpha[k[kind == 1], axis[kind == 1]] = sign[kind == 1] * 20.0
    travel = np.abs(u) * s[:, None] + 0.5 * np.abs(alpha) * (s * s)[:, None]
    margin = r[:, None] + 2.5 * travel  # far from every wall
    x = rng.uniform(margin, box - margin)
    gap = np.select([kind == 2, kind == 3], [-1e-9 * np.ones(near),
                                             1.3 * travel[k, axis]],
                    0.5 * travel[k, axis])
    x[k, axis] = np.where(side, box[axis] - r[k] - gap, r[k] + gap)
    alive = rng.random(n) < 0.9
    b = Bodies(x=jnp.asarray(x), v=jnp.asarray(u), w=jnp.zeros((n,)),
               tp=jnp.asarray(tp), lam=jnp.zeros(n), acc=jnp.asarray(alpha),
               radius=jnp.asarray(r), mass=jnp.ones(n), alive=jnp.asarray(alive),
               n_primary=jnp.ones(n, jnp.int32), v_rest=jnp.full((n,), 1e-3))
    want_t, want_w = jax.jit(lambda b: toi.wall_toi(
        b.x, b.v, b.acc, b.radius, b.tp, b.alive, b.v_rest, jnp.asarray(box), dt))(b)
    got_t, got_w = jax.jit(lambda b: events.wall_times(
        b, dict(u=b.v, alpha=b.acc), jnp.asarray(box), dt, 16))(b)
    reach = events.may_reach_wall(b.x, b.v, b.acc, b.radius, b.tp, b.alive,
                                  jnp.asarray(box), dt)
    assert int(jnp.sum(reach)) == int(np.sum(alive[:near]))
    hit = np.isfinite(np.asarray(want_t))
    assert 0 < hit.sum() and not hit[near:].any()
    assert not hit[:near][(kind == 3) | ~alive[:near]].any()
    got_t = np.asarray(got_t)
    np.testing.assert_array_equal(np.isfinite(got_t), hit)
    assert_same_to_rounding(got_t[hit], np.asarray(want_t)[hit], "time")
    np.testing.assert_array_equal(got_w, want_w)


@pytest.mark.parametrize("wall_from", [1, None])
@pytest.mark.parametrize("ub", [0.0, 0.2])
def test_a_body_a_pair_event_sends_to_a_wall_meets_it_in_the_same_step(wall_from, ub,
                                                                      monkeypatch):
    """Sphere A (r = 0.05 m) flies up at 1 m/s past sphere B (at rest, or moving
    right at 0.2 m/s) and strikes it obliquely (no fluid, gravity, cohesion or
    friction; e = 0.8, dt = 0.2 s); B leaves towards the right wall, which it meets
    later in the same step. At rest, B could not reach a wall at the step start (nor
    could A: its x travel is 0); at 0.2 m/s it could (it is 0.072 m from the wall),
    and its pair event lists it a second time. With the wall events worked on the
    bodies that can reach a wall (``wall_from`` = 1: every body count; the set a page
    of 4, carried from round to round), B's wall event is found only if the round
    after the pair event holds B, and counted once only if B is responded to once:
    B must end with the closed-form velocity (-e v_x, v_y) at the closed-form
    distance from the wall, A with its own, one wall collision and the wall's
    impulse m (1 + e) v_x. With ``None`` (every body's wall times, as a step of fewer
    than ``WALL_FROM`` bodies runs) the same closed forms."""
    from jaxcoh import events

    if wall_from is not None:
        monkeypatch.setattr(events, "WALL_FROM", wall_from)
        monkeypatch.setattr(events, "WALL_PAGE", 4)
    r, e, dt, v = 0.05, 0.8, 0.2, 1.0
    xa = np.array([0.8, 0.5])
    xb = xa + (2 * r + 0.01) / np.sqrt(2.0)
    va, vb = np.array([0.0, v]), np.array([ub, 0.0])
    cfg = ballistic_config(box=(1.0, 2.0), dt=dt, capacity=2, merge=False)
    p = no_fluid(gravity=False, restitution=e)
    st = jc.init_state(cfg, p, np.stack([xa, xb]), np.full(2, r),
                       velocity=np.stack([va, vb]))
    lst = jc.allocate(cfg, st)
    s, _, info = jax.jit(jc.make_step(cfg))(p, st, lst)
    # Contact when |d + (vb - va) t| = 2r, d = xb - xa; the normal impulse of equal
    # masses: each gets (1 + e) / 2 of the normal relative velocity.
    d, w = xb - xa, vb - va
    qa, qb, qc = w @ w, 2 * d @ w, d @ d - (2 * r) ** 2
    t_star = (-qb - np.sqrt(qb * qb - 4 * qa * qc)) / (2 * qa)
    n = (d + w * t_star) / (2 * r)
    kick = 0.5 * (1 + e) * ((va - vb) @ n) * n
    va1, vb1 = va - kick, vb + kick
    xb1 = xb + vb * t_star
    t_wall = t_star + (1.0 - r - xb1[0]) / vb1[0]
    gap = 1.0 - r - xb[0]  # B's from the right wall: within twice its travel iff moving
    assert t_star < t_wall < dt and ub * dt < gap and (gap <= 2 * ub * dt) == (ub > 0)
    want_vb = np.array([-e * vb1[0], vb1[1]])
    want_xb = np.array([1.0 - r + want_vb[0] * (dt - t_wall),
                        xb1[1] + vb1[1] * (dt - t_star)])
    want_xa = xa + va * t_star + va1 * (dt - t_star)
    assert int(info.status) == 0
    assert int(info.pair_collisions) == 1 and int(info.wall_collisions) == 1
    np.testing.assert_allclose(np.asarray(s.velocity), np.stack([va1, want_vb]),
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(s.position), np.stack([want_xa, want_xb]),
                               rtol=1e-9)
    mass = float(st.mass[1])
    np.testing.assert_allclose(np.asarray(info.wall_impulse),
                               [-mass * (1 + e) * vb1[0], 0.0], rtol=1e-9, atol=1e-15)


def test_step_end_touching_set_holds_every_contact_the_solvers_count():
    """The step-end touching set (``resting.end_slack``) holds every pair that
    ``resting.contacts`` counts as touching, for any resting-speed scale; and a fast
    start (v_rest dt far above the contact band) no longer admits pairs whose gap is
    beyond the band: the slack stays below 2 CONTACT_GAP (r_i + r_j)."""
    from jaxcoh import broad, resting

    rng = np.random.default_rng(7)
    k, dt, tol = 4000, 1e-4, 1e-6
    r = rng.uniform(1e-6, 6e-6, (k, 2))
    reach = r.sum(axis=1)
    gap = rng.uniform(-0.02, 0.05, k) * reach
    v_rest = 10.0 ** rng.uniform(-6, 1, (k, 2))  # v_rest dt from 1e-10 m to 1e-3 m
    x = np.zeros((2 * k, 2))
    x[1::2, 0] = reach + gap
    x[:, 1] = np.repeat(np.arange(k), 2) * 1e-3 + 0.5  # pairs 1 mm apart
    radius = jnp.asarray(r.reshape(-1))
    pairs = broad.Pairs(i=jnp.arange(0, 2 * k, 2), j=jnp.arange(1, 2 * k, 2),
                        valid=jnp.ones(k, bool), count=jnp.asarray(k))
    vr = jnp.asarray(v_rest.reshape(-1))
    box = jnp.asarray([1.0, 10.0])
    _, touch, _, _ = resting.contacts(jnp.asarray(x), radius, jnp.ones(2 * k, bool), vr,
                                      pairs, tol, box, dt)
    slack = np.asarray(resting.end_slack(radius, vr, pairs, tol, dt))
    touch = np.asarray(touch)
    assert touch.sum() > 500 and (~touch).sum() > 500  # both kinds occur
    assert np.all(gap[touch] <= slack[touch])
    assert np.all(slack <= 2 * resting.CONTACT_GAP * reach * (1 + 1e-6))
    fast = v_rest.sum(axis=1) * dt > 0.1 * reach
    assert fast.sum() > 500 and not np.any(touch[fast] & (gap[fast] > 0.011 * reach[fast]))


# ---------------------------------------------------------------- a shared small box
def _small_box(seed=0, n=8, dim=2, e=0.8, friction=0.3, gravity=True, cohesion="none",
               drag="none"):
    box = (0.2,) * dim
    cfg = jc.Config(dim=dim, box=box, dt=2e-3, capacity=n, drag=drag,
                    cohesion=cohesion, criterion="none")
    p = no_fluid(dim=dim, gravity=gravity, restitution=e, friction=friction)
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.008, 0.012, n)
    pos = initial.place(r, box, rng=seed)
    vel = rng.normal(0, 0.5, (n, dim))
    st = jc.init_state(cfg, p, pos, r, velocity=vel)
    return cfg, p, st


def test_jit_equals_no_jit():
    cfg, p, st = _small_box()
    lst = jc.allocate(cfg, st)
    step = jc.make_step(cfg)
    s_jit, n_jit = st, lst
    s_raw, n_raw = st, lst
    jstep = jax.jit(step)
    for _ in range(3):
        s_jit, n_jit, i_jit = jstep(p, s_jit, n_jit)
    with jax.disable_jit():
        for _ in range(3):
            s_raw, n_raw, i_raw = step(p, s_raw, n_raw)
    np.testing.assert_allclose(np.asarray(s_raw.position), np.asarray(s_jit.position),
                               rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(s_raw.velocity), np.asarray(s_jit.velocity),
                               rtol=0, atol=1e-11)


def test_vmap_over_params_equals_loop_and_no_recompile():
    cfg, p, st = _small_box(seed=1)
    lst = jc.allocate(cfg, st)
    f = compiled_rollout(cfg, 50)
    es = jnp.array([0.3, 0.6, 0.95])
    batch = p.replace(restitution=es)
    axes = jax.tree.map(lambda _: None, p).replace(restitution=0)
    vf = jax.jit(jax.vmap(lambda q: f(q, st, lst)[0].velocity, in_axes=(axes,)))
    out = np.asarray(vf(batch))
    loop = [np.asarray(f(p.replace(restitution=e), st, lst)[0].velocity) for e in es]
    np.testing.assert_allclose(out, np.stack(loop), atol=1e-12)
    assert not np.allclose(loop[0], loop[2])  # the parameter really matters here
    # New parameter values do not recompile (params are arrays, not static).
    before = f._cache_size()
    f64 = p.restitution.dtype
    f(p.replace(restitution=jnp.asarray(0.5, f64), friction=jnp.asarray(0.1, f64)), st,
      lst)
    assert f._cache_size() == before


# ---------------------------------------------------------------- dense random box
@pytest.mark.runtime_bound
def test_dense_box_invariants():
    """2-D, 2000 particles (area fraction 0.3), no gravity or drag, e = 0.9, 2000 steps:
    nobody leaves the box, momentum changes only by the wall impulses the step reports,
    kinetic energy never rises. Overlaps (collisions left when the rounds run out) are
    rare (< 1 % of collisions) and never deeper than 3 rms travels in one step."""
    n, dim = 2000, 2
    box = (1.0, 1.0)
    r = np.full(n, np.sqrt(0.3 / (n * np.pi)))
    pos = initial.place(r, box, rng=3)
    rng = np.random.default_rng(3)
    vel = rng.normal(0.0, 1.0, (n, dim))
    cfg = jc.Config(dim=dim, box=box, dt=2e-4, capacity=n, drag="none",
                    cohesion="none", criterion="none")
    p = no_fluid(gravity=False, restitution=0.9, friction=0.2)
    st = jc.init_state(cfg, p, pos, r, velocity=vel)

    def observe(s, tot):
        return (total_momentum(s), tot.wall_impulse, kinetic_energy(s), tot.max_overlap,
                tot.pair_collisions, tot.status)

    lst = jc.allocate(cfg, st)
    steps, every = 2000, 20
    _, _, tot, (mom, wimp, ke, over, coll, status) = compiling.jit(
        lambda s, l: rollout(jc.make_step(cfg), p, s, l, steps, every, observe)
    )(st, lst)
    mom, wimp, ke = np.asarray(mom), np.asarray(wimp), np.asarray(ke)
    assert int(tot.status) == 0, jc.errors.describe_status(int(tot.status))
    assert int(tot.pair_collisions) > 10 * n  # a really colliding system
    p0 = np.asarray(total_momentum(st))
    scale = float(np.sum(np.asarray(st.mass)[:, None] * np.abs(vel)))
    np.testing.assert_allclose(mom - p0, wimp, atol=1e-10 * scale)
    assert np.all(np.diff(np.concatenate([[float(kinetic_energy(st))], ke])) <= 1e-12 *
                  ke.max())
    travel = 3.0 * 1.0 * cfg.dt / (2 * r[0])  # 3 rms speeds x dt over r_i + r_j
    assert float(tot.max_overlap) < travel
    assert int(tot.overlaps) < 0.01 * int(tot.pair_collisions)


@pytest.mark.runtime_bound
def test_dense_box_stays_inside():
    n, dim = 1000, 3
    box = (0.5, 0.5, 0.5)
    r = np.full(n, 0.01)
    pos = initial.place(r, box, rng=5)
    vel = np.random.default_rng(5).normal(0.0, 2.0, (n, dim))
    cfg = jc.Config(dim=dim, box=box, dt=5e-4, capacity=n, drag="none",
                    cohesion="none", criterion="none")
    p = no_fluid(dim=3, gravity=True, restitution=0.95, friction=0.3)
    st = jc.init_state(cfg, p, pos, r, velocity=vel)
    # 500 steps: about four pair collisions per body (mean free path ~0.1 m at ~3 m/s
    # rms speed), at least two of them checked below.
    res = jc.simulate.run(cfg, p, st, 500, chunk_steps=500, record_every=0)
    x = np.asarray(res.state.position)
    assert np.all(x - r[:, None] >= -1e-9) and np.all(x + r[:, None] <= 0.5 + 1e-9)
    assert res.totals.pair_collisions > 2 * n


# ---------------------------------------------------------------- resting piles
@pytest.mark.parametrize("depth", [1, 3, 5])
def test_stack_rests_without_sinking(depth):
    """A column of `depth` spheres in a channel 2.2 r wide settles and then stays at
    rest for 1e4 steps: no jitter (zero velocity), no sinking (< 1e-5 r)."""
    r, e = 0.01, 0.5
    cfg = jc.Config(dim=2, box=(2.2 * r, 0.3), dt=1e-3, capacity=5, drag="none",
                    cohesion="none", criterion="none")
    p = no_fluid(restitution=e, friction=0.3)
    pos = [[1.1 * r, r + 2.0 * r * k + 0.002 * k] for k in range(depth)]
    st = jc.init_state(cfg, p, pos, r)
    lst = jc.allocate(cfg, st)
    f = compiled_rollout(cfg, 2000)
    s, _, _ = f(p, st, lst)  # settle
    y_settled = np.asarray(s.position)[:depth, 1]
    for _ in range(5):  # 1e4 steps at rest
        s, tot, _ = f(p, s, lst)
    y = np.asarray(s.position)[:depth, 1]
    np.testing.assert_allclose(y, r * (1 + 2 * np.arange(depth)), atol=1e-5 * r)
    np.testing.assert_allclose(y, y_settled, atol=1e-7 * r)
    assert np.abs(np.asarray(s.velocity)[:depth]).max() < 1e-12
    assert int(tot.status) == 0


def _dropped_pile(**config_kw):
    """(config, params, state, list, r): 12 spheres of r = 1 cm over a 2-D bin 13 cm
    wide, in 4 rows of 3 (e = 0.5, f = 0.3, dt = 1 ms, no fluid, no cohesion)."""
    n, r = 12, 0.01
    cfg = jc.Config(dim=2, box=(0.13, 0.5), dt=1e-3, capacity=n, drag="none",
                    cohesion="none", criterion="none", **config_kw)
    p = no_fluid(restitution=0.5, friction=0.3)
    rng = np.random.default_rng(0)
    pos = np.array([[0.02 + 0.03 * (k % 3) + 0.002 * rng.random(), 0.03 + 0.025 *
                     (k // 3)] for k in range(n)])
    st = jc.init_state(cfg, p, pos, r)
    return cfg, p, st, jc.allocate(cfg, st), r


@pytest.fixture(scope="module")
def pile():
    """12 spheres dropped into a 2-D bin (e = 0.5) settle for 2000 steps, then rest
    for 5 x 2000 more; the state after settling and the end of every rest chunk."""
    cfg, p, st, lst, r = _dropped_pile()
    f = compiled_rollout(cfg, 2000)
    s, _, _ = f(p, st, lst)
    settled = s
    ends = []
    for _ in range(5):
        s, tot, _ = f(p, s, lst)
        ends.append((s, tot))
    return cfg, r, settled, ends


def test_pile_settles_and_stays(pile):
    """The settled pile stays for 1e4 steps: heights do not sink (no pair overlap
    beyond 0.2 %, no wall overlap beyond the overlap tolerance)."""
    cfg, r, settled, ends = pile
    n = cfg.capacity
    y0 = np.asarray(settled.position)
    for _, tot in ends:
        assert float(tot.max_overlap) < 2e-3
    s = ends[-1][0]
    x = np.asarray(s.position)
    # Walls are immovable: the end-of-step projection puts every centre at least r
    # from every wall, exactly (pair overlaps below the tolerance are left alone).
    assert np.all(x[:, 1] >= r * (1 - 1e-9))
    assert np.all(x[:, 0] >= r * (1 - 1e-9)) and np.all(x[:, 0] <= 0.13 - r * (1 - 1e-9))
    assert np.abs(x - y0).max() < 1e-3 * r  # the pile has not moved (nor sunk)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.eye(n)
    assert d.min() > 2 * r * (1 - 2e-3)


@pytest.mark.xfail(strict=True, reason=(
    "resting-contact chatter: a settled 12-sphere pile (e = 0.5, f = 0.3, dt = 1 ms) "
    "keeps speeds of max 1.7e-2 m/s (1.7 g dt), rms 1.0e-2 m/s, and contact-point spin "
    "speeds r|w| up to 2.1e-2 m/s at the end of every 2000-step rest chunk, while the "
    "pile does not move (< 1e-3 r): the bound is 1e-2 g dt = 1e-4 m/s"))
def test_pile_at_rest_has_no_chatter(pile):
    """A pile at rest is at rest: the contacts carry the weight, so no sphere keeps
    more than a small fraction of the g dt that gravity adds in one step (a column
    reaches round-off, test_stack_rests_without_sinking); the old check (KE < 1e-3
    of the pile's potential energy) passed 3 cm/s chatter."""
    cfg, r, _, ends = pile
    bound = 1e-2 * 9.81 * cfg.dt
    for s, _ in ends:
        speed = np.linalg.norm(np.asarray(s.velocity), axis=1)
        rim = r * np.abs(np.asarray(s.spin)).max(axis=1)
        assert speed.max() < bound, speed.max()
        assert rim.max() < bound, rim.max()


def test_cohesion_with_restitution_never_nan():
    """Slow cohesive contacts (J_c ~ v^-1/5 diverges at v -> 0) with merges off."""
    n = 16
    box = (40e-6, 40e-6)
    cfg = jc.Config(dim=2, box=box, dt=1e-4, capacity=n, cohesion="consistent",
                    criterion="none")
    p = jc.Params.tio2(dim=2)
    r = np.full(n, 1e-6)
    pos = initial.place(r, box, rng=2)
    vel = np.random.default_rng(2).normal(0, 0.05, (n, 2))
    st = jc.init_state(cfg, p, pos, r, velocity=vel)
    res = jc.simulate.run(cfg, p, st, 2000, chunk_steps=500, record_every=0)
    assert np.all(np.isfinite(np.asarray(res.state.position)))
    assert np.all(np.isfinite(np.asarray(res.state.velocity)))
    assert int(res.totals.pair_collisions) > 0
    assert int(res.totals.status) == 0


# ---------------------------------------------------------------- FD gradients
def test_autodiff_equals_finite_differences_multi_particle():
    """d(final positions)/d(e, A, D_c, x0) of a 5-particle cohesive run (gravity, drag,
    friction, no merging) equals central differences where the events are unchanged."""
    n, dim = 5, 2
    box = (60e-6, 60e-6)
    cfg = jc.Config(dim=dim, box=box, dt=2e-5, capacity=n, cohesion="consistent",
                    criterion="none")
    base = jc.Params.tio2(dim=2, restitution=0.7, friction=0.2)
    r = np.array([3e-6, 4e-6, 3.5e-6, 5e-6, 4.5e-6])
    pos = np.array([[10e-6, 30e-6], [22e-6, 31e-6], [34e-6, 29e-6], [46e-6, 30.5e-6],
                    [28e-6, 45e-6]])
    vel = 0.15 * np.array([[1.0, 0.1], [-0.6, 0.0], [0.5, -0.2], [-1.0, 0.05],
                           [0.0, -0.8]])
    st = jc.init_state(cfg, base, pos, r, velocity=vel)
    lst = jc.allocate(cfg, st)
    step = jc.make_step(cfg)
    steps = 100

    def run(theta):
        e, log_a, log_dc, dx = theta[0], theta[1], theta[2], theta[3]
        p = base.replace(restitution=e, hamaker=jnp.exp(log_a),
                         contact_distance=jnp.exp(log_dc))
        s = st.replace(position=st.position.at[0, 0].add(dx))
        s, _, tot, _ = rollout(step, p, s, lst, steps)
        return s.position, tot.pair_collisions, tot.wall_collisions

    def loss(theta):
        x = run(theta)[0]
        return jnp.sum(x[:, 0] * jnp.arange(1, n + 1)) * 1e4 + jnp.sum(x[:, 1]) * 1e4

    theta0 = jnp.array([0.7, np.log(1.5e-19), np.log(0.4e-9), 0.0])
    counts0 = jax.jit(run)(theta0)[1:]
    assert int(counts0[0]) >= 3  # several pair collisions inside the horizon
    g = np.asarray(jax.jit(jax.grad(loss))(theta0))
    floss = jax.jit(loss)
    frun = jax.jit(run)
    hs = [1e-6, 1e-6, 1e-6, 1e-11]
    for k, h in enumerate(hs):
        d = np.zeros(4)
        d[k] = h
        up, dn = theta0 + d, theta0 - d
        assert [int(c) for c in frun(up)[1:]] == [int(c) for c in counts0]
        assert [int(c) for c in frun(dn)[1:]] == [int(c) for c in counts0]
        fd = (float(floss(up)) - float(floss(dn))) / (2 * h)
        assert g[k] == pytest.approx(fd, rel=1e-6, abs=1e-9 * abs(g).max()), k
    # Identifiability (PHYSICS.md 12): d/dlnD_c = -2 d/dlnA.
    assert g[2] == pytest.approx(-2 * g[1], rel=1e-9)
    assert abs(g[1]) > 0

"""Neighbour lists: the only module that touches jax-md.

``allocate`` lives on the host (outside ``jit``): it sizes the cutoff and buffers
and builds the first list. ``Neighbors.update`` (called by the step) lives inside
``jit``; it rebuilds the list when a pair that can touch might be missing (a list of
every pair is kept as it is). A list with cells is built
(:func:`sorted_cells_allocate`) and rebuilt by :func:`sorted_cells_rebuild` (the same
pairs as jax-md's rebuild, 2-3.3x faster), one without (and an ensemble's) by jax-md.
Overflow never passes silently: it is a status bit of the step
(``Status.NEIGHBOR_OVERFLOW``), and the host driver reallocates and repeats the chunk.

The list is jax-md's ``OrderedSparse`` format (each pair once, ``idx`` of shape
``(2, max_pairs)``, padding entries equal to ``capacity``) over free space (the box has
walls, no periodic images).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib
import importlib.util
import itertools
import sys
import types
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jaxcoh import broad
from jaxcoh.config import Config
from jaxcoh.errors import ConfigError
from jaxcoh.state import ParticleState


@contextlib.contextmanager
def jax_md_quiet():
    """Silence jax-md's own int64 -> int32 scatter FutureWarning (host or trace time).

    jax-md 0.2.29 scatters int64 indices into int32 arrays under x64 on its
    no-cell-list path (``partition.py``: ``candidate_fn`` and
    ``prune_neighbor_list_sparse`` call ``jnp.arange(N)`` without ``dtype=i32``; its
    cell-list twin passes it). The indices are below N < 2**31, so the cast is exact;
    the warning is about jax-md's code, which a user cannot act on, and it printed
    twice in every float64 ``jaxcoh run``. Only that message is silenced, only around
    the calls into jax-md.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="scatter inputs have incompatible types",
                                category=FutureWarning)
        yield


def jax_md_modules():
    """jax-md's ``partition`` and ``space`` modules, without the rest of jax-md.

    ``import jax_md`` runs the package's ``__init__``, which imports all of jax-md:
    its ``energy`` pulls ``nn`` -> e3nn-jax -> scipy.signal and sympy, and
    ``rigid_body`` builds tables at import. That costs about 6 s of CPU (``python
    -X importtime``: 6.6 s of the 7.7 s of ``python -c 'import jax_md'`` on the
    2-core box), on every ``jaxcoh run``, notebook kernel and worker. jaxcoh needs
    two of its modules, whose own imports are ``space``, ``util``, ``dataclasses``
    and jraph. So while they load, a bare package object stands in for ``jax_md``
    (same ``__path__``, so the same files); it is removed after. A later
    ``import jax_md`` (benchmarks, user code) then runs the real ``__init__``, which
    finds these submodules in ``sys.modules`` and reuses them: one
    ``jax_md.partition`` in the process either way. When jax-md is already imported
    its modules are used as they are.
    """
    if "jax_md" not in sys.modules:
        spec = importlib.util.find_spec("jax_md")
        if spec is not None and spec.submodule_search_locations:
            stub = types.ModuleType("jax_md")
            stub.__path__ = list(spec.submodule_search_locations)
            sys.modules["jax_md"] = stub
            try:
                importlib.import_module("jax_md.partition")
                importlib.import_module("jax_md.space")
            finally:
                if sys.modules.get("jax_md") is stub:
                    del sys.modules["jax_md"]
    partition = importlib.import_module("jax_md.partition")
    space = importlib.import_module("jax_md.space")
    return partition, space


@dataclasses.dataclass(frozen=True)
class Neighbors:
    """A jax-md neighbour list plus the static cutoff it was built for.

    Attributes:
      nl: the jax-md ``NeighborList`` (OrderedSparse).
      cutoff: the pair cutoff (m) the list guarantees between rebuilds (static).
      skin: the extra shell (m) beyond the cutoff: the list holds every pair within
        ``cutoff + skin`` of each other at its last build.
      all_pairs: True when the cutoff spans the whole box (every pair is listed).
      rebuild: ``rebuild(position, nl) -> nl``, an unconditional rebuild (the same
        list radius and buffer): :func:`sorted_cells_rebuild` for a list with cells,
        jax-md's update function without; used by :meth:`update` with ``reach``.
    """

    nl: jax_md.partition.NeighborList  # noqa: F821 (jax-md is imported on use)
    cutoff: float
    skin: float
    all_pairs: bool
    rebuild: object = None

    @property
    def idx(self) -> jax.Array:
        return self.nl.idx

    @property
    def did_overflow(self) -> jax.Array:
        return self.nl.did_buffer_overflow

    @property
    def radius(self) -> float:
        """The list radius (m): every pair this close at the last build is listed."""
        return self.cutoff + self.skin

    def update(self, position: jax.Array, reach: jax.Array | None = None) -> Neighbors:
        """Inside jit: refresh for new positions (rebuilds when needed).

        Without ``reach``, jax-md's own rule: rebuild once a body moved more than
        half the skin since the last build. With ``reach`` (per slot, m: the radius
        plus the distance the body can travel this step, 0 for dead slots), rebuild
        only when a pair that can touch this step might be missing
        (:func:`needs_rebuild`); that is never more often than jax-md's rule while
        the cutoff covers 2 (r + travel) (``Status.CUTOFF_TOO_SMALL`` is clear),
        and an agglomeration step, whose merged bodies jump to their centre of
        mass, no longer rebuilds the whole list.

        A list of every pair (``all_pairs``: the cutoff spans the box diagonal, no
        skin) is returned as it is: every pair of bodies inside the box is within
        its cutoff, so a rebuild lists the same pairs in the same order, and with
        no skin jax-md would rebuild it at every step. Skipping it saves the
        rebuild's run time and its part of the step's program (2-D, 4 slots, XLA
        level 0: forward compile 1.74 -> 1.48 s, 37 -> 31 us a step). A body that
        leaves the box is the step's ``OUTSIDE_BOX`` error either way."""
        if self.all_pairs:
            return self
        with jax_md_quiet():
            if reach is None or self.rebuild is None:
                return dataclasses.replace(self, nl=self.nl.update(position))
            need = needs_rebuild(position, self.nl.reference_position, reach,
                                 self.radius, movers=hasattr(self.rebuild,
                                                             "sorted_cells"))
            nl = jax.lax.cond(need, lambda nl: self.rebuild(position, nl),
                              lambda nl: nl, self.nl)
            return dataclasses.replace(self, nl=nl)


jax.tree_util.register_dataclass(
    Neighbors, data_fields=["nl"], meta_fields=["cutoff", "skin", "all_pairs", "rebuild"]
)

#: Relative margin of :func:`needs_rebuild` against round-off in the distances.
REBUILD_MARGIN = 1e-5


#: The most bodies :func:`needs_rebuild` checks pair by pair (the "movers").
MOVERS = 256


def needs_rebuild(position, reference, reach, radius, movers: bool = False):
    """Whether a list built at ``reference`` with list radius ``radius`` may miss a
    pair that can touch this step (inside jit; no gradient flows through it).

    A pair (a, b) the list does not hold was at least ``radius`` apart at the build,
    so it is now at least ``radius - d_a - d_b`` apart (d: each body's move since
    the build). It can touch within the step only if its distance is at most
    ``reach_a + reach_b`` (radii plus in-step travel, as
    :func:`jaxcoh.broad.candidates` tests). So such a pair has
    ``q_a + q_b >= radius``, ``q = d + reach``, and the list is complete while the
    two largest ``q`` over the bodies sum to less than ``radius`` (less a relative
    :data:`REBUILD_MARGIN`).

    With ``movers`` (lists rebuilt on sorted cells, :func:`sorted_cells_rebuild`:
    more than 256 slots, where a rebuild costs many steps), past that bound: both
    bodies of such a pair have ``q >= radius - max q`` (the movers), and while there
    are at most :data:`MOVERS` of them the list is rebuilt only if two movers with
    ``q_a + q_b >= radius`` are within ``reach_a + reach_b`` of each other now (the
    same bound, pair by pair). Merges move bodies far (a merged body jumps to its
    centre of mass) but apart: the reference case at N = 1e5 rebuilt at step 17 of
    30 (one step of 2-3 s against 0.15-0.35 s) with 17 movers, none near another,
    and now keeps its list. Smaller lists keep the bound alone (their rebuild is
    cheap, and a list that is short of room overflows at the earliest step).
    """
    x = jax.lax.stop_gradient(position)
    reach = jax.lax.stop_gradient(reach)
    n = x.shape[0]
    d = jnp.sqrt(jnp.sum((x - reference) ** 2, axis=-1))
    q = jnp.where(reach > 0, d + reach, 0.0)
    # The two largest q from plain reductions (q >= 0): the largest, and either it
    # again (when two bodies hold it) or the largest of the others. XLA:CPU's
    # argmax is a variadic reduce, 50 us over 1e4 bodies, a max 5 us.
    q_max = jnp.max(q)
    top = q == q_max
    second = jnp.where(jnp.sum(top, dtype=jnp.int32) > 1, q_max,
                       jnp.max(jnp.where(top, 0.0, q)))
    top2 = q_max + second
    bound = (1.0 - REBUILD_MARGIN) * radius
    if not movers:
        return ~(top2 < bound)
    k = min(n, MOVERS)

    def movers_meet(_):
        mover = (q >= bound - q_max) & (reach > 0)
        (m,) = jnp.nonzero(mover, size=k, fill_value=n)
        ok = m < n
        m = jnp.minimum(m, n - 1)
        xm, qm, rm = x[m], q[m], reach[m]
        d2 = jnp.sum((xm[:, None] - xm[None]) ** 2, axis=-1)
        near = d2 <= ((rm[:, None] + rm[None]) * (1.0 + REBUILD_MARGIN)) ** 2
        meet = (near & (qm[:, None] + qm[None] >= bound) & ok[:, None] & ok[None] &
                ~jnp.eye(k, dtype=bool))
        return (jnp.sum(mover) > k) | jnp.any(meet)

    return jax.lax.cond(top2 < bound, lambda _: jnp.asarray(False), movers_meet, None)


def required_cutoff(config: Config, state: ParticleState, gravity=9.81) -> float:
    """A cutoff that covers 2 r_max (after one merge) plus two steps of travel (host)."""
    alive = np.asarray(state.alive)
    r = np.asarray(state.radius)[alive]
    v = np.asarray(state.velocity)[alive]
    r_max = float(r.max()) if r.size else 1.0
    v_max = float(np.linalg.norm(v, axis=-1).max()) if v.size else 0.0
    # The step's per-particle reach is 2 |v| dt + |alpha| dt^2 / 2, and the in-step
    # path curvature alpha is at most 2 |v| / dt (drag) plus gravity.
    reach = 3.0 * v_max * config.dt + abs(gravity) * config.dt**2
    return 2.0 * r_max * 2.0 ** (1.0 / 3.0) + 2.0 * reach


def allocate(
    config: Config,
    state: ParticleState,
    cutoff: float | None = None,
    skin: float | None = None,
    capacity_multiplier: float | None = None,
    extra_capacity: int | None = None,
    jax_md_build: bool = False,
) -> Neighbors:
    """Host side: build a neighbour list for ``state`` (not jittable).

    A list with cells (more than 256 slots, at least 3 cells a side) is built by
    :func:`sorted_cells_allocate` (jaxcoh's rebuild on sorted cells: the same pairs
    and buffer sizes as jax-md's build, 1.8-5.6x faster, and it builds lists that
    jax-md's int32 candidate index cannot: the 3-D reference case at 1e6 bodies);
    one without cells, or with ``jax_md_build``, by jax-md.

    Args:
      config: static settings (box, capacity, cutoff/skin defaults).
      state: the particles.
      cutoff: pair cutoff (m); default ``config.cutoff`` or :func:`required_cutoff`.
      skin: rebuild shell (m); default ``config.skin`` or :func:`default_skin`.
      capacity_multiplier: head-room of the pair buffer.
      extra_capacity: extra pair slots *per particle* beyond jax-md's estimate
        (jax-md's sparse formats multiply it by the number of particles); default 1,
        so a list allocated with no pairs yet is not empty.
      jax_md_build: build the list with jax-md's allocation even where it has
        cells (:func:`jaxcoh.ensemble.allocate` does: its members are built by the
        first one's jax-md builder, whose kernels compile once).
    """
    if extra_capacity is None:
        extra_capacity = 1
    box = np.asarray(config.box, dtype=np.float64)
    cutoff, skin, all_pairs, use_cells = _layout(config, state, cutoff, skin)
    mult = capacity_multiplier or config.neighbor_capacity_multiplier
    if use_cells and not jax_md_build:
        nl, rebuild = sorted_cells_allocate(config, state, cutoff, skin, mult,
                                            extra_capacity)
        return Neighbors(nl=nl, cutoff=cutoff, skin=skin, all_pairs=False,
                         rebuild=rebuild)
    fn = _neighbor_fn(tuple(box.tolist()), cutoff, skin, mult, use_cells,
                      str(state.position.dtype))
    _check_rebuild_size(config, state, cutoff, skin, mult, extra_capacity, use_cells,
                        all_pairs)
    with jax_md_quiet():
        nl = fn.allocate(state.position, extra_capacity=extra_capacity)
    if all_pairs:
        rebuild = None
    elif use_cells:
        rebuild = cells_rebuild(config, [state.position], cutoff + skin,
                                nl.max_occupancy, nl.cell_list_capacity, mult,
                                extra_capacity)
    else:
        rebuild = _neighbor_fn(tuple(box.tolist()), cutoff + skin, 0.0, mult, use_cells,
                               str(state.position.dtype)).update
    # jax-md builds a fresh cell-list closure per allocation; reuse one per setting
    # so that a re-allocated list of the same shapes does not recompile the step.
    key = (fn, nl.cell_list_capacity, nl.max_occupancy)
    if nl.cell_list_fn is not None:
        nl = dataclasses.replace(nl, cell_list_fn=_CELL_FNS.setdefault(key,
                                                                        nl.cell_list_fn))
    return Neighbors(nl=nl, cutoff=cutoff, skin=skin, all_pairs=all_pairs,
                     rebuild=rebuild)


_CELL_FNS: dict = {}


def _layout(config: Config, state: ParticleState, cutoff, skin):
    """``(cutoff, skin, all_pairs, use_cells)`` of the list :func:`allocate` builds
    for ``state`` with these arguments (host)."""
    box = np.asarray(config.box, dtype=np.float64)
    chosen = cutoff or config.cutoff
    cutoff = float(chosen or required_cutoff(config, state))
    skin = float(skin or config.skin or default_skin(config, cutoff))
    diag = float(np.linalg.norm(box))
    # Up to SMALL slots every pair is listed (at most ~2000 pairs): no cutoff to
    # outgrow, however fast the bodies or large the agglomerates become.
    all_pairs = cutoff + skin >= diag or (chosen is None and config.capacity <= SMALL)
    if all_pairs:
        cutoff = diag * 1.001
        skin = 0.0
    cells = np.floor(box / (cutoff + skin))
    # Cells pay off for many particles; never build more cells than ~8 per slot.
    use_cells = (not all_pairs and config.capacity > 256 and bool(np.all(cells >= 3))
                 and float(np.prod(cells)) <= 8.0 * config.capacity + 64)
    return cutoff, skin, all_pairs, use_cells


def check_list_sizes(config: Config, members, cutoff: float, skin: float | None = None,
                     capacity_multiplier: float | None = None,
                     extra_capacity: int | None = None) -> None:
    """The :class:`ConfigError` of :func:`allocate` for the first of ``members``
    (states) whose list, with these arguments, jax-md could not build (too many
    candidate pairs for an int32 index), naming the member; before any is built
    (host; :func:`jaxcoh.ensemble.allocate`, whose members share one cutoff)."""
    mult = capacity_multiplier or config.neighbor_capacity_multiplier
    extra = 1 if extra_capacity is None else extra_capacity
    for i, s in enumerate(members):
        c, k, all_pairs, use_cells = _layout(config, s, cutoff, skin)
        try:
            _check_rebuild_size(config, s, c, k, mult, extra, use_cells, all_pairs)
        except ConfigError as err:
            raise ConfigError(f"ensemble member {i}: {err}") from None


# ------------------------------------------------------- the rebuild on sorted cells
def _cells(box, radius):
    """Cells per side (at least 1) and their widths (m): the widest grid of cells no
    narrower than ``radius`` (jax-md's grid for the same list radius)."""
    box = np.asarray(box, dtype=np.float64)
    side = np.maximum(np.floor(box / radius), 1).astype(np.int64)
    return side, box / side


def row_capacity(positions, box, radius: float, mult: float, extra: int,
                 split: int = 1) -> int:
    """The most bodies in ``2 split + 1`` consecutive cells (of ``radius / split``)
    along the first axis (the longest run of :func:`sorted_cells_rebuild`) over
    ``positions`` (one array per list), times ``mult``, plus ``extra`` (host).
    With ``split = 1`` ``allocate`` gives the rebuild three times jax-md's cell
    capacity, which is at least this with the same ``mult`` and ``extra`` (>= 1),
    and slack for cells that fill up between reallocations."""
    side, width = _cells(box, radius / split)
    most = 1
    for x in positions:
        x = np.asarray(x, dtype=np.float64)
        k = np.clip(np.floor(x / width), 0, side - 1).astype(np.int64)
        grid = np.bincount(np.ravel_multi_index(tuple(k.T[::-1]), tuple(side[::-1])),
                           minlength=int(np.prod(side))).reshape(tuple(side[::-1]))
        pad = np.pad(grid, [(0, 0)] * (grid.ndim - 1) + [(split, split)])
        n0 = grid.shape[-1]
        run = sum(pad[..., o:o + n0] for o in range(2 * split + 1))
        most = max(most, int(run.max()))
    return int(most * mult) + int(extra)


def _half_stencil(dim: int, split: int = 1) -> np.ndarray:
    """Offsets over axes 1.. (within ``split`` cells) of the rows of cells a body is
    paired with, its own row first: each unordered pair of neighbouring rows once
    (the rows above it in the slowest axis that differs), so each pair of bodies is
    found from one side. ``split = 1``: 2 rows in 2-D, 5 in 3-D; 2: 3 and 13."""
    offsets = [o for o in itertools.product(range(-split, split + 1), repeat=dim - 1)
               if any(o) and [c for c in o if c][-1] > 0]
    return np.array([(0,) * (dim - 1)] + sorted(offsets, key=lambda o: o[::-1]))


#: A rebuild on cells of half the list radius (runs of five of them, 13 rows in
#: 3-D) gets this slack over the longest run at its allocation (times the buffer's
#: multiplier), where one on cells of the radius gets three times jax-md's cell
#: capacity (:func:`cells_rebuild`).
SPLIT_SLACK = 1.2


def cells_rebuild(config: Config, positions, radius: float, max_pairs: int,
                  cell_capacity: int, mult: float, extra: int):
    """The :func:`sorted_cells_rebuild` of a list of radius ``radius`` for the bodies
    at ``positions`` (one array per list that shares it: an ensemble's members), on
    the cells that give it fewer entries to try (host).

    Cells of the radius (``split = 1``): runs of three cells, three times jax-md's
    ``cell_capacity`` wide (the fullest cell at the allocation times the
    multiplier, plus the extra slots): the rebuild overflows only where jax-md's
    cell list would. Cells of half of it (``split = 2``): runs of five, as wide as
    the longest run at the allocation times ``mult`` and :data:`SPLIT_SLACK`, plus
    three times ``extra``; a body tries 13 runs in 3-D (3 in 2-D) instead of 5 (2),
    but of a volume of 8.1 r^3 (3.75 r^2) instead of 15 r^3 (6 r^2): chosen when
    rows x width is smaller (dense cells: the reference case's 3-D list at
    N = 1e5, 46 bodies a cell, 291 -> 75 wide, 1455 -> 975 entries a body)."""
    box = tuple(float(b) for b in config.box)
    dim = len(box)
    wide = 3 * int(cell_capacity)
    half = row_capacity(positions, box, radius, mult * SPLIT_SLACK, 3 * int(extra), 2)
    split, width = 1, wide
    if len(_half_stencil(dim, 2)) * half < len(_half_stencil(dim, 1)) * wide:
        split, width = 2, half
    return sorted_cells_rebuild(box, radius, config.capacity, max_pairs, width, split)


#: Entries (body, run, place in the run) a block of :func:`sorted_cells_rebuild`
#: tries at once: 2^23, 8192 bodies of the reference case's 975 (32 MB an int32
#: array of them).
BLOCK_ENTRIES = 2**23


@functools.lru_cache(maxsize=64)
def sorted_cells_rebuild(box: tuple, radius: float, capacity: int, max_pairs: int,
                         width: int, split: int = 1, block: int | None = None):
    """``rebuild(position, nl) -> nl``: jax-md's list ``nl`` rebuilt for ``position``
    with every pair (i < j) closer than ``radius`` (the list radius), the same pairs
    as jax-md's own rebuild of that list, 2-3.3x faster (``benchmarks/rebuild.py``:
    2-D 2.03x and 2.89x at N = 1e4 and 1e5, 3-D 3.00x and 3.33x).

    The bodies are sorted by cell (cells of at least ``radius / split``, the first
    axis fastest), so the bodies of ``2 split + 1`` consecutive cells along the first
    axis are one contiguous run of the sorted order. A body is paired with the bodies
    after it in its own run and with those of the runs of the half stencil above it
    (:func:`_half_stencil`: with ``split = 1`` 2 runs in 2-D, 5 in 3-D, where
    jax-md's cell list tries 3^dim cells of its cell capacity; with 2, 3 and 13
    runs of cells half as wide, :func:`cells_rebuild`); ``width`` (static) bounds a run
    (:func:`row_capacity` is the need). The bodies are taken in blocks (``block``
    bodies, by default as many as make :data:`BLOCK_ENTRIES` entries), one after
    another, each writing its pairs to the next slots of the buffer (in the order of
    the bodies in sorted order), so that memory is that of a block whatever N and
    the list radius. A run longer than ``width`` sets jax-md's
    ``CELL_LIST_OVERFLOW``, more pairs than ``max_pairs`` its
    ``NEIGHBOR_LIST_OVERFLOW``: both are ``did_buffer_overflow``, the step's
    ``Status.NEIGHBOR_OVERFLOW``, and the driver reallocates (with a new ``width``).
    A centre outside the box counts in the edge cell it is nearest to, which keeps
    every pair within ``radius`` in neighbouring cells.
    """
    partition, _ = jax_md_modules()
    pec = partition.PartitionErrorCode
    side, cell = _cells(box, radius / split)
    dim = len(side)
    stride = np.cumprod(np.concatenate([[1], side[:-1]])).astype(np.int64)
    n_cells = int(np.prod(side))
    rows = _half_stencil(dim, split)
    r2 = float(radius) ** 2
    i32 = jnp.int32

    def runs(position):
        """The bodies in cell order and each one's runs ``[lo, hi)`` of it."""
        x = jax.lax.stop_gradient(position)
        n = x.shape[0]
        k = jnp.clip(jnp.floor(x / jnp.asarray(cell, x.dtype)), 0,
                     jnp.asarray(side - 1, x.dtype)).astype(i32)
        cell_of = jnp.sum(k * jnp.asarray(stride, i32), axis=-1)
        order = jnp.argsort(cell_of, stable=True).astype(i32)
        ks, xs = k[order], x[order]
        count = jnp.zeros(n_cells, i32).at[cell_of].add(1)
        start = jnp.concatenate([jnp.zeros(1, i32), jnp.cumsum(count, dtype=i32)])
        # Each sorted body's runs: cells k0 - split .. k0 + split of the rows of the
        # stencil.
        up = ks[:, None, 1:] + jnp.asarray(rows, i32)[None]
        inside = jnp.all((up >= 0) & (up < jnp.asarray(side[1:], i32)), axis=-1)
        row0 = jnp.sum(jnp.clip(up, 0, jnp.asarray(side[1:] - 1, i32)) *
                       jnp.asarray(stride[1:], i32), axis=-1)
        lo = start[row0 + jnp.maximum(ks[:, :1] - split, 0)]
        hi = start[row0 + jnp.minimum(ks[:, :1] + split, side[0] - 1) + 1]
        lo = lo.at[:, 0].set(jnp.arange(1, n + 1, dtype=i32))  # own run: after self
        hi = jnp.where(inside, hi, lo)
        return order, xs, lo, hi

    def blocks(xs, lo, hi, slots):
        """The entries (body, run, place in the run) in blocks of ``size`` bodies,
        one after another (a scan): each block's listed entries get the next of
        ``slots`` slots (none: count only), and their numbers within the block are
        scattered there (int32: a block's entries, not all of them). Memory of one
        block, not of every entry, and 1.4-2x faster than all at once
        (benchmarks/README.md). Returns (size, total, numbers, each block's first
        slot, each block's listed entries)."""
        n = xs.shape[0]
        size = min(n, block or max(1, BLOCK_ENTRIES // (lo.shape[1] * width)))
        n_blocks = -(-n // size)
        pad = n_blocks * size - n

        def padded(a):
            return jnp.concatenate([a, jnp.zeros((pad,) + a.shape[1:], a.dtype)]).reshape(
                (n_blocks, size) + a.shape[1:])

        def one_block(carry, blk):
            offset, ent = carry
            lo_b, hi_b, x_b = blk
            q = lo_b[:, :, None] + jnp.arange(width, dtype=i32)
            d2 = jnp.sum((xs[jnp.minimum(q, n - 1)] - x_b[:, None, None, :]) ** 2, axis=-1)
            near = ((q < hi_b[:, :, None]) & (d2 < r2)).reshape(-1)
            rank = jnp.cumsum(near, dtype=i32)
            if slots:
                slot = jnp.where(near, offset + rank - 1, slots)
                ent = ent.at[slot].set(jnp.arange(near.size, dtype=i32), mode="drop")
            return (offset + rank[-1], ent), (offset, rank[-1])

        (total, ent), (offsets, listed) = jax.lax.scan(
            one_block, (jnp.zeros((), i32), jnp.zeros(slots, i32)),
            (padded(lo), padded(hi), padded(xs)))
        return size, total, ent, offsets, listed

    def rebuild(position, nl):
        n = position.shape[0]
        order, xs, lo, hi = runs(position)
        per_body = lo.shape[1] * width
        size, total, ent, offsets, _ = blocks(xs, lo, hi, max_pairs)
        # Each slot's block, body, run and place: its pair.
        s = jnp.arange(max_pairs, dtype=i32)
        blk = jnp.searchsorted(offsets, s, side="right").astype(i32) - 1
        body = jnp.minimum(blk * size + ent // per_body, n - 1)
        col = ent % per_body
        a = order[body]
        b = order[jnp.minimum(lo[body, col // width] + col % width, n - 1)]
        idx = jnp.where(s < total, jnp.stack([jnp.minimum(a, b), jnp.maximum(a, b)]),
                        capacity)
        err = nl.error.update(pec.NEIGHBOR_LIST_OVERFLOW, total > max_pairs)
        err = err.update(pec.CELL_LIST_OVERFLOW, jnp.any(hi - lo > width))
        return dataclasses.replace(nl, idx=idx.astype(nl.idx.dtype),
                                   reference_position=position, error=err)

    @jax.jit
    def count(position):
        """Each block's pairs closer than ``radius``: their sum, on the host, is the
        buffer a list needs (a block's count is an int32, their sum may not be)."""
        order, xs, lo, hi = runs(position)
        return blocks(xs, lo, hi, 0)[4]

    rebuild.sorted_cells = (box, radius, capacity, width)
    rebuild.split = split
    rebuild.count = count
    rebuild.jit = jax.jit(rebuild)
    return rebuild


def jax_md_cell_capacity(config: Config, state: ParticleState, radius: float,
                         mult: float, extra_capacity: int) -> int:
    """The cell capacity jax-md's allocation of a list of radius ``radius`` gives its
    cell list: the fullest cell (cells of at least ``radius``) times ``mult``, plus
    ``extra_capacity`` (its ``count_cell_filling`` and ``_estimate_cell_capacity``,
    in numpy: no program to compile; a body's cell from its position in the
    positions' own precision)."""
    x = np.asarray(state.position)
    box = np.asarray(config.box, dtype=np.float64)
    side = np.floor(box / radius)
    cell = (box / side).astype(x.dtype)
    k = np.mod((x / cell).astype(np.int64), side.astype(np.int64))
    flat = np.ravel_multi_index(tuple(k.T), tuple(side.astype(np.int64)))
    return int(int(np.bincount(flat).max()) * mult) + int(extra_capacity)


@functools.lru_cache(maxsize=64)
def _jax_md_statics(box: tuple, radius: float, mult: float, dtype: str):
    """jax-md's cell-list function of a list of radius ``radius`` (one per setting,
    so that lists of the same shapes share their static fields)."""
    partition, _ = jax_md_modules()
    return partition.cell_list(jnp.asarray(box, dtype=dtype), radius, mult)


@functools.lru_cache(maxsize=64)
def _sorted_update_fn(rebuild, skin: float, fallback):
    """A jax-md ``update_fn`` for a list :func:`sorted_cells_allocate` built: jax-md's
    rule (rebuild once a body moved more than half the skin) with ``rebuild``; with
    no previous list, ``fallback`` (jax-md's allocation). One per setting, so that
    lists of the same shapes share their static fields."""
    threshold = (0.5 * skin) ** 2

    def update_fn(position, neighbors, **kwargs):
        if neighbors is None:
            return fallback(position, **kwargs)
        moved = jnp.sum((position - neighbors.reference_position) ** 2, axis=-1)
        return jax.lax.cond(jnp.any(moved > threshold),
                            lambda nl: rebuild(position, nl), lambda nl: nl, neighbors)

    return update_fn


def sorted_cells_allocate(config: Config, state: ParticleState, cutoff: float,
                          skin: float, mult: float, extra_capacity: int):
    """``(nl, rebuild)``: the first list of a list with cells (jax-md's
    ``NeighborList``, the fields jax-md's allocation gives it) built by
    :func:`sorted_cells_rebuild`, and that rebuild (host).

    ``allocate`` calls it for every list with cells (unless ``jax_md_build``): it
    is 1.8-5.6x faster than jax-md's build (1e4-1e5 bodies, benchmarks/README.md),
    and it builds lists whose jax-md build would number more candidates than an
    int32 index holds (:data:`INDEX_MAX`; the reference case's 3-D box of 1e6
    bodies, 6.1e9): the sorted cells try a fraction of them (0.94e9 there), in
    blocks, and never number them all. A counting pass (the rebuild without its
    writes, :func:`sorted_cells_rebuild`'s ``count``) gives the pairs within the
    list radius; the buffer holds them times ``mult`` plus ``extra_capacity`` slots
    a body (jax-md's ``max_occupancy``, rounded up to whole blocks of
    ``broad.BLOCK`` entries; at most every pair), and the cell capacity is jax-md's
    (:func:`jax_md_cell_capacity`). A list whose buffer would pass an
    int32 index is a :class:`ConfigError`. The same pairs as jax-md's build; their
    order in the buffer is the rebuild's."""
    partition, _ = jax_md_modules()
    radius = cutoff + skin
    n = config.capacity
    x = state.position
    box = tuple(float(b) for b in config.box)
    cell_cap = jax_md_cell_capacity(config, state, radius, mult, extra_capacity)
    probe = cells_rebuild(config, [x], radius, 0, cell_cap, mult, extra_capacity)
    total = int(np.sum(np.asarray(probe.count(x), dtype=np.int64)))
    # jax-md's buffer, rounded up to whole blocks of the candidate pass's
    # compaction (broad.BLOCK entries; no padded copy of its mask every step).
    block = broad.BLOCK
    max_pairs = min(-(-int(total * mult + n * extra_capacity) // block) * block,
                    n * (n - 1) // 2)
    if max_pairs > INDEX_MAX:
        raise ConfigError(
            f"the neighbour list of {n} bodies cannot be built: it holds {total:.3g} "
            f"pairs within its radius cutoff + skin = {cutoff:.3g} + {skin:.3g} m, a "
            f"buffer of {max_pairs:.3g} slots, more than the {INDEX_MAX} an int32 "
            f"index holds. Shorten the radius (a smaller dt, or config.skin / "
            f"config.cutoff), or split the bodies over several boxes (an ensemble).")
    # The probe's layout (cells and run width) with the buffer: no second pass over
    # the positions for the width.
    rebuild = sorted_cells_rebuild(box, radius, n, max_pairs, probe.sorted_cells[3],
                                   probe.split)
    dtype = str(x.dtype)
    fn = _neighbor_fn(box, cutoff, skin, mult, True, dtype)
    shell = partition.NeighborList(
        jnp.zeros((2, 0), jnp.int32), x,
        partition.PartitionError(jnp.zeros((), jnp.uint8)), cell_cap, max_pairs,
        partition.OrderedSparse, radius, _jax_md_statics(box, radius, mult, dtype),
        _sorted_update_fn(rebuild, skin, fn.allocate))
    with jax_md_quiet():
        nl = rebuild.jit(x, shell)
    return nl, rebuild


#: The most entries an int32 index reaches: jax-md numbers the candidate pairs of its
#: build of a list (the allocation) with one (``prune_cell_list_sparse``'s cumulative
#: sum).
INDEX_MAX = 2**31 - 1


def rebuild_candidates(config: Config, state: ParticleState, radius: float, mult: float,
                       extra_capacity: int, use_cells: bool) -> tuple[int, int]:
    """``(entries, per_body)``: the candidate pairs jax-md's build of a list of radius
    ``radius`` (cutoff + skin) passes over, and of them each body's (host; jax-md
    builds the first list, :func:`sorted_cells_rebuild` the later ones).

    With cells, each body is tried against every slot of the 3^dim cells around its
    own: per_body = 3^dim x cell capacity, the capacity being the fullest cell's
    count at ``radius``-sized cells times ``mult``, plus ``extra_capacity`` (jax-md's
    ``cell_list.allocate``). Without cells, against every slot: per_body = capacity.
    The build holds several int32 arrays of ``entries`` (4 bytes an entry each)."""
    n = config.capacity
    if not use_cells:
        return n * n, n
    per_body = 3**config.dim * jax_md_cell_capacity(config, state, radius, mult,
                                                    extra_capacity)
    return n * per_body, per_body


def _check_rebuild_size(config, state, cutoff, skin, mult, extra_capacity, use_cells,
                        all_pairs):
    """A :class:`ConfigError` naming the sizes where jax-md's build of this list
    would number more candidate pairs than an int32 index holds (it would fail with
    an ``OverflowError`` deep in jax-md, 20 s into the allocation of 1e6 bodies, or
    run out of memory)."""
    if all_pairs:
        return
    entries, per_body = rebuild_candidates(config, state, cutoff + skin, mult,
                                           extra_capacity, use_cells)
    if entries <= INDEX_MAX:
        return
    how = (f"{3**config.dim} cells of up to {per_body // 3**config.dim} bodies each"
           if use_cells else "every slot (no cell list)")
    raise ConfigError(
        f"the neighbour list of {config.capacity} bodies cannot be built: jax-md's "
        f"build of it tries each body against {how}, {config.capacity} x {per_body} = "
        f"{entries:.3g} candidate pairs, more than the {INDEX_MAX} an int32 index "
        f"holds (and several int32 arrays of that length, {4e-9 * entries:.0f} GB "
        f"each). The list radius is cutoff + skin = {cutoff:.3g} + {skin:.3g} m; the "
        f"cutoff covers 2 r_max 2^(1/3) plus 6 v_max dt (neighbors.required_cutoff). "
        f"Shorten it (a smaller dt, or config.skin / config.cutoff), or split the "
        f"bodies over several boxes (an ensemble).")
SMALL = 64
#: The default skin, as a fraction of the cutoff (:func:`default_skin`).
SKIN = 0.5


def default_skin(config: Config, cutoff: float) -> float:
    """The skin (m) when none is given: half the cutoff, at every size.

    A larger skin lists more pairs (the broad phase passes over them every step) and
    rebuilds less often. The whole cutoff was the default from 4096 slots until
    2026-12-23, then from 2^15, then from 2^17 (the first power of two above the
    sizes measured) until 2026-12-25. Since the rebuild sorts the bodies by cell
    (:func:`sorted_cells_rebuild`), half the cutoff is faster at every size
    measured (benchmarks/README.md; float32, 2-core CPU, ms a step, half / whole
    cutoff): ``throughput.py``'s cases at N = 1e5 (medians of 3 alternated calls of
    50 steps, with the rebuild's first runs), 2-D 36.4 / 46.3 and 3-D 172 / 288; at
    N = 1e4 (2026-12-23, with jax-md's rebuild) 3-D 11.6 / 16.8, 2-D 3.70 / 4.47;
    the reference case at N = 1e6 in 3-D (10 steps, one run each, 2026-12-25)
    2660 / 4560, its list 1.6e8 / 3.7e8 slots, 7.0 / 15.2 GB of memory.
    """
    return SKIN * cutoff


@functools.lru_cache(maxsize=64)
def _neighbor_fn(box, cutoff, skin, mult, use_cells, dtype):
    """One jax-md neighbour function per setting, so that re-allocating a list of the
    same shape reuses its update function and does not recompile the step.

    ``skin`` 0 gives jax-md's function that rebuilds at every call (the
    unconditional rebuild of :meth:`Neighbors.update`, list radius ``cutoff``)."""
    partition, space = jax_md_modules()  # imported only where a run starts

    displacement, _ = space.free()
    return partition.neighbor_list(
        displacement,
        jnp.asarray(box, dtype=dtype),
        cutoff,
        dr_threshold=skin,
        capacity_multiplier=mult,
        disable_cell_list=not use_cells,
        format=partition.OrderedSparse,
    )


def grow_kwargs(config: Config, nbrs: Neighbors, need_cutoff: float | None = None,
                previous_extra: int | None = None) -> dict:
    """The :func:`allocate` arguments of a larger list after an overflow (host).

    A short cutoff becomes ``need_cutoff`` itself: the regrowth rule
    (:func:`jaxcoh.driver.regrowth`) holds the margins already (1.5 times the
    required cutoff, at least twice the old one). A further 1.5 here listed
    2.25x the pairs in 2-D and 3.4x in 3-D for nothing: after one regrowth of
    ``benchmarks/throughput.py``'s cases, 2-D N = 1e4 366k -> 175k listed pairs,
    27.2 -> 23.0 ms a step; 3-D N = 1e3 110k -> 39k, 5.85 -> 4.03 ms.

    The list is allocated again from the chunk's start, with half its buffer per
    body as extra slots (jax-md adds them to the start's need, and to its cell
    capacity). Alone, that converges when the chunk overflows again: from the same
    start the buffer tends to twice the start's need (``b' = need + b / 2``), so a
    chunk whose need outgrew that was repeated until the driver gave up. So
    ``previous_extra``, the extra slots of the list being grown when it was
    allocated from this same start (the driver passes it for a chunk that
    overflows again), at least doubles: repeated regrowths grow geometrically.

    A larger cutoff keeps the skin's ratio to it (a skin ``config.skin`` names is
    kept as it is, by :func:`allocate`): the default skin's ratio
    (:func:`default_skin`) for a list allocated with it, and the ratio of one that
    ``allocate(skin=...)`` chose, which a regrown list used to lose.
    """
    if need_cutoff is not None and need_cutoff > nbrs.cutoff:
        grown = dict(cutoff=float(need_cutoff))
        if not config.skin and nbrs.skin:
            grown["skin"] = float(nbrs.skin * need_cutoff / nbrs.cutoff)
        return grown
    n = max(config.capacity, 1)
    extra = max(-(-nbrs.idx.shape[-1] // (2 * n)), 1)  # +50 % pairs, per particle
    if previous_extra is not None:
        extra = max(extra, 2 * int(previous_extra))
    return dict(cutoff=nbrs.cutoff, skin=nbrs.skin or None, extra_capacity=extra)


def repeated_extra(alloc, state) -> int | None:
    """The extra slots per body of the allocation ``alloc`` (a
    :class:`jaxcoh.driver.Allocation`, or None) when it was made from ``state``,
    the start of the chunk that overflowed again (the same time and positions; an
    ensemble's host copy of its members is a new object each time), for
    :func:`grow_kwargs`; None otherwise (host)."""
    if alloc is None:
        return None
    old = alloc.state
    same = old is state or (
        np.array_equal(np.asarray(old.time), np.asarray(state.time)) and
        np.array_equal(np.asarray(old.position), np.asarray(state.position)))
    return int(alloc.kwargs.get("extra_capacity") or 1) if same else None


def grow(config: Config, state: ParticleState, nbrs: Neighbors,
         need_cutoff: float | None = None) -> Neighbors:
    """Host side: a larger list after overflow (more pairs, or a larger cutoff)."""
    return allocate(config, state, **grow_kwargs(config, nbrs, need_cutoff))


def brute_force_pairs(position, radius_reach: float) -> set[tuple[int, int]]:
    """Reference: every pair (i < j) closer than ``radius_reach`` (numpy, for tests)."""
    x = np.asarray(position)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    i, j = np.nonzero(np.triu(d < radius_reach, k=1))
    return set(zip(i.tolist(), j.tolist(), strict=True))


def listed_pairs(nbrs: Neighbors) -> set[tuple[int, int]]:
    """The pairs (i < j) a neighbour list holds (host, for tests)."""
    idx = np.asarray(nbrs.idx)
    n = int(nbrs.nl.reference_position.shape[0])
    ok = (idx[0] < n) & (idx[1] < n)
    a, b = idx[0][ok], idx[1][ok]
    return {(int(min(p, q)), int(max(p, q))) for p, q in zip(a, b, strict=True)}

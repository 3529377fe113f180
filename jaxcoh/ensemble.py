"""Ensembles: many simulations at once, vmapped and sharded over devices.

An ensemble is a batch of simulations that share one :class:`jaxcoh.Config` and differ
in their :class:`jaxcoh.Params`, initial :class:`jaxcoh.ParticleState` or random seed.
Every leaf of the batched pytrees has a leading batch axis of size ``B``. The batch is
advanced by the jitted :func:`jaxcoh.simulate.rollout`, ``vmap``-ed over the members on
each device and ``shard_map``-ed over a 1-D device mesh (axis ``"batch"``), so the same
call runs on one CPU, several GPUs or, after ``jax.distributed.initialize()``, several
hosts (see ``docs/ensembles.md``).

Host side (outside ``jit``): :func:`allocate` (one neighbour list per member, padded to
a shared capacity), :func:`run` / :class:`Ensemble` (chunks, overflow recovery for the
whole batch, typed errors naming the failed members) and the summaries
(:func:`count_statistics`, :func:`largest_distribution`, :func:`sensitivity`).

Batches that do not divide evenly over the devices are padded by repeating the last
member; the padding is dropped from every result and never named in an error.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxcoh import compiling, driver, simulate
from jaxcoh import neighbors as nb
from jaxcoh.config import Config
from jaxcoh.errors import (
    NeighborListOverflow,
    SimulationError,
    Status,
    describe_status,
)
from jaxcoh.params import Params
from jaxcoh.state import ParticleState
from jaxcoh.step import StepInfo, make_step

AXIS = "batch"
"""Name of the mesh axis the batch is sharded over."""

_ERROR_BITS = driver.ERROR_BITS


# ---------------------------------------------------------------------- errors
class EnsembleError(SimulationError):
    """Some members of an ensemble produced a state that cannot be continued.

    Attributes:
      members: indices of the failed members (into the batch the caller passed).
      statuses: ``{member: Status}`` of the failed members.
    """

    def __init__(self, message: str, members: Sequence[int], statuses: dict,
                 status: int = 0, step: int | None = None):
        super().__init__(message, status=status, step=step)
        self.members = tuple(int(m) for m in members)
        self.statuses = {int(k): Status(int(v)) for k, v in statuses.items()}


class EnsembleOverflow(NeighborListOverflow):
    """The shared neighbour list could not be grown enough for some members.

    Attributes:
      members: indices of the members still overflowing.
      statuses: ``{member: Status}`` of those members.
    """

    def __init__(self, message: str, members: Sequence[int], statuses: dict):
        super().__init__(message)
        self.members = tuple(int(m) for m in members)
        self.statuses = {int(k): Status(int(v)) for k, v in statuses.items()}


# ---------------------------------------------------------------------- batching
def stack(trees: Sequence):
    """Stack equally shaped pytrees (params, states, lists) along a new batch axis."""
    if not trees:
        raise ValueError("stack: need at least one member")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def unstack(tree, size: int | None = None) -> list:
    """The members of a batched pytree, as a list of unbatched pytrees."""
    size = batch_size(tree) if size is None else size
    return [jax.tree.map(lambda x, i=i: x[i], tree) for i in range(size)]


def member(tree, i: int):
    """Member ``i`` of a batched pytree."""
    return jax.tree.map(lambda x: x[i], tree)


def broadcast(tree, size: int):
    """Repeat an unbatched pytree ``size`` times along a new leading axis."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (size,) + jnp.shape(x)), tree)


def batch_size(tree) -> int:
    """The leading-axis size of a batched pytree (its leaves must agree)."""
    if isinstance(tree, ParticleState):
        if tree.position.ndim != 3:
            raise ValueError(
                f"state.position has shape {tree.position.shape}; an ensemble state "
                "needs (B, capacity, dim): use ensemble.stack or ensemble.replicate")
        return int(tree.position.shape[0])
    sizes = {int(np.shape(x)[0]) for x in jax.tree.leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"leaves disagree on the batch size: {sorted(sizes)}")
    return sizes.pop()


def is_batched_params(params: Params) -> bool:
    """True when ``params`` carries a leading batch axis (scalar fields are (B,))."""
    return jnp.ndim(params.restitution) == 1


def sweep(params: Params, **fields) -> Params:
    """Batched params: each keyword gives one value per member, the rest is shared.

    Examples:
      >>> p = Params.tio2(2)
      >>> batch = sweep(p, restitution=[0.5, 0.7, 0.9])   # B = 3
    """
    if not fields:
        raise ValueError("sweep: give at least one field, e.g. restitution=[...]")
    sizes = {name: len(v) for name, v in fields.items()}
    if len(set(sizes.values())) != 1:
        raise ValueError(f"sweep: fields have different lengths {sizes}")
    size = next(iter(sizes.values()))
    out = broadcast(params, size)
    changes = {}
    for name, values in fields.items():
        old = getattr(out, name)
        arr = jnp.asarray(values, dtype=old.dtype)
        if arr.shape != old.shape:
            arr = jnp.broadcast_to(arr.reshape((size,) + (1,) * (old.ndim - 1)),
                                   old.shape)
        changes[name] = arr
    return out.replace(**changes)


def seed_keys(seeds: Sequence[int]) -> jax.Array:
    """PRNG keys in the state's ``key_data`` form, one per seed: shape (B, 2)."""
    return jnp.stack([jax.random.key_data(jax.random.PRNGKey(int(s))) for s in seeds])


def replicate(state: ParticleState, size: int | None = None,
              seeds: Sequence[int] | None = None) -> ParticleState:
    """A batch of copies of one state, each with its own seed if ``seeds`` is given."""
    if size is None:
        if seeds is None:
            raise ValueError("replicate: give size or seeds")
        size = len(seeds)
    out = broadcast(state, size)
    if seeds is not None:
        if len(seeds) != size:
            raise ValueError(f"replicate: {len(seeds)} seeds for size={size}")
        out = out.replace(key=seed_keys(seeds))
    return out


def _take(tree, index: np.ndarray):
    return jax.tree.map(lambda x: np.asarray(x)[index], tree)


def _host(x) -> np.ndarray:
    """A (possibly multi-host, sharded) array as a full host numpy array."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


# ---------------------------------------------------------------------- devices
def make_mesh(devices: Sequence | None = None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: every device of every process).

    Args:
      devices: the devices to shard the batch over, e.g. ``jax.devices()[:1]`` for an
        unsharded run.
    """
    devices = list(jax.devices() if devices is None else devices)
    return Mesh(np.asarray(devices, dtype=object), (AXIS,))


def padded_size(size: int, n_devices: int) -> int:
    """The smallest multiple of ``n_devices`` that holds ``size`` members."""
    return n_devices * max(1, math.ceil(size / n_devices))


def _shard(tree, mesh: Mesh):
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))

    def put(x):
        if jax.process_count() == 1:
            return jax.device_put(x, sharding)
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda i: x[i])

    return jax.tree.map(put, tree)


# ---------------------------------------------------------------------- neighbours
def allocate(
    config: Config,
    state: ParticleState,
    cutoff: float | None = None,
    skin: float | None = None,
    capacity_multiplier: float | None = None,
    extra_capacity: int | None = None,
) -> nb.Neighbors:
    """Host side: one neighbour list per member, with a capacity shared by the batch.

    Every member gets the same cutoff and skin (the largest any member needs) and a
    pair buffer as wide as the largest member's; the other members' ``idx`` are
    padded with ``config.capacity`` (an empty entry). All members share the static
    parts of one jax-md list, so the result stacks into one batched pytree.

    Args:
      config: static settings.
      state: batched state (leading axis B).
      cutoff, skin, capacity_multiplier, extra_capacity: as
        :func:`jaxcoh.neighbors.allocate`; cutoff defaults to the largest
        :func:`jaxcoh.neighbors.required_cutoff` over the members.

    Returns:
      batched :class:`jaxcoh.Neighbors` (every array leaf has a leading axis B).
    """
    members = unstack(jax.tree.map(np.asarray, state))
    if cutoff is None and config.cutoff is None:
        cutoff = max(nb.required_cutoff(config, s) for s in members)
    cutoff = cutoff or config.cutoff
    skin = skin or config.skin or nb.default_skin(config, cutoff)
    # Each member's list must be buildable, not only the first's (which allocate
    # checks): a crowded cell in a later member would fail deep in jax-md.
    nb.check_list_sizes(config, members, cutoff, skin, capacity_multiplier,
                        extra_capacity)
    first = nb.allocate(config, members[0], cutoff=cutoff, skin=skin,
                        capacity_multiplier=capacity_multiplier,
                        extra_capacity=extra_capacity, jax_md_build=True)
    extra = 1 if extra_capacity is None else extra_capacity
    # The other members are allocated by the first list's own jax-md builder (its
    # ``update_fn`` with no previous list), so jax-md's jitted kernels compile once.
    with nb.jax_md_quiet():
        lists = [first] + [
            dataclasses.replace(first, nl=first.nl.update_fn(s.position, None,
                                                             extra_capacity=extra))
            for s in members[1:]]
    return _pad_and_stack(config, members, lists, cutoff, skin, capacity_multiplier,
                          extra_capacity)


_BUILDERS: dict = {}


def _shared_statics(config, template, mult, dtype) -> nb.Neighbors:
    """The template with the jax-md builder cached for its (box, cutoff, skin).

    A jax-md list carries its builder closures (``update_fn``, ``cell_list_fn``) as
    static pytree fields, so two allocations never share a treedef and every
    reallocation would recompile the chunk even at identical shapes. Lists built for
    the same box, cutoff, skin, multiplier and dtype have interchangeable builders:
    reuse the first one seen.
    """
    mult = mult or config.neighbor_capacity_multiplier
    key = (config.box, template.cutoff, template.skin, template.all_pairs, float(mult),
           np.dtype(dtype).name)
    fns = _BUILDERS.setdefault(key, (template.nl.update_fn, template.nl.cell_list_fn))
    if len(_BUILDERS) > 256:
        _BUILDERS.pop(next(iter(_BUILDERS)))
    inner = dataclasses.replace(template.nl, update_fn=fns[0], cell_list_fn=fns[1])
    return dataclasses.replace(template, nl=inner)


def _pad_and_stack(config, members, lists, cutoff, skin, mult, extra):
    cell_cap = [nl.nl.cell_list_capacity or 0 for nl in lists]
    width = [nl.nl.max_occupancy for nl in lists]
    t = int(np.argmax(width))
    template = lists[t]
    need_cells = max(cell_cap)
    # The template's static cell capacity must hold every member's cells too.
    while (template.nl.cell_list_capacity or 0) < need_cells:
        more = (extra if extra is not None else 1) + need_cells - (
            template.nl.cell_list_capacity or 0)
        template = nb.allocate(config, members[t], cutoff=cutoff, skin=skin,
                               capacity_multiplier=mult, extra_capacity=more,
                               jax_md_build=True)
        extra = more
    template = _shared_statics(config, template, mult, members[t].position.dtype)
    w = template.nl.max_occupancy
    if getattr(template.rebuild, "sorted_cells", None) is not None:
        # One rebuild for every member: its runs as wide as the fullest member's.
        template = dataclasses.replace(template, rebuild=nb.cells_rebuild(
            config, [m.position for m in members], template.radius, w,
            template.nl.cell_list_capacity, mult or config.neighbor_capacity_multiplier,
            1 if extra is None else extra))
    pad_value = config.capacity

    def conform(nl: nb.Neighbors) -> nb.Neighbors:
        idx = np.asarray(nl.idx)
        out = np.full((2, w), pad_value, dtype=idx.dtype)
        out[:, : idx.shape[1]] = idx
        inner = dataclasses.replace(template.nl, idx=jnp.asarray(out),
                                    reference_position=nl.nl.reference_position,
                                    error=nl.nl.error)
        return dataclasses.replace(template, nl=inner)

    return stack([conform(nl) for nl in lists])


# ---------------------------------------------------------------------- observe
def observe_counts(state: ParticleState, total: StepInfo) -> dict:
    """Default ensemble record: counts, not trajectories (cheap for big batches).

    Keys: ``time``; ``n_bodies`` (alive slots: free primaries plus agglomerates);
    ``n_agglomerates`` (alive slots of two or more primaries); ``largest`` (primaries
    in the largest body); cumulative ``collisions``, ``wall_collisions`` (events),
    ``pair_resting``, ``wall_resting`` (of those, resting contacts), ``merges``.
    """
    alive = state.alive
    n_prim = jnp.where(alive, state.n_primary, 0)
    return dict(
        time=state.time,
        n_bodies=jnp.sum(alive, dtype=jnp.int32),
        n_agglomerates=jnp.sum(alive & (state.n_primary >= 2), dtype=jnp.int32),
        largest=jnp.max(n_prim),
        collisions=total.pair_collisions,
        wall_collisions=total.wall_collisions,
        pair_resting=total.pair_resting,
        wall_resting=total.wall_resting,
        merges=total.merges,
    )


# ---------------------------------------------------------------------- driver
#: One regrowth of the shared list (the chunk was repeated), with its members.
Reallocation = driver.Reallocation


@dataclasses.dataclass
class EnsembleResult:
    """What :func:`run` returns (host numpy arrays, leading axis B on every leaf).

    Attributes:
      state: final batched :class:`jaxcoh.ParticleState`.
      nbrs: final batched neighbour list (pass it back to continue).
      frames: dict of records, each (B, n_frames, ...); cumulative counters run
        from the start of the run.
      totals: accumulated batched :class:`jaxcoh.StepInfo`.
      steps: steps run per member. wall_time: seconds.
      reallocations: every regrowth, with the members that caused it.
      config: the final config (``pair_capacity`` may have grown).
      n_devices: devices the batch was sharded over. padded_size: members run.
    """

    state: ParticleState
    nbrs: nb.Neighbors
    frames: dict
    totals: StepInfo
    steps: int
    wall_time: float
    reallocations: list[Reallocation]
    config: Config
    n_devices: int
    padded_size: int

    @property
    def size(self) -> int:
        return batch_size(self.state)


class Ensemble:
    """Compiled, sharded chunk runner for one config (reused across batches).

    Args:
      config: static settings shared by every member.
      chunk_steps: steps per compiled chunk (the unit of overflow recovery).
      record_every: record ``observe`` every that many steps (divides chunk_steps);
        0 records nothing.
      observe: ``observe(state, totals) -> pytree`` per member;
        default :func:`observe_counts`. Use :func:`jaxcoh.simulate.default_observe`
        for full trajectories.
      mesh: a 1-D mesh with axis ``"batch"``; default :func:`make_mesh` over
        ``devices``.
      devices: devices for the default mesh (default: all of them).
      vectorize: how each device advances its members: ``"vmap"`` (one vectorised
        program: fastest where the device has parallel width to spare, e.g. a GPU),
        ``"map"`` (``lax.map``: the members one after another inside one compiled
        loop; under ``vmap`` the neighbour list's rebuild-if-needed ``cond``
        becomes a rebuild every step, which a CPU pays for) or ``"auto"`` (``"map"``
        on CPU, ``"vmap"`` elsewhere). Results are the same either way.
    """

    def __init__(self, config: Config, chunk_steps: int = 100, record_every: int = 10,
                 observe: Callable | None = None, mesh: Mesh | None = None,
                 devices: Sequence | None = None, vectorize: str = "auto"):
        if record_every and chunk_steps % record_every:
            raise ValueError(
                f"chunk_steps={chunk_steps} must be a multiple of record_every="
                f"{record_every}")
        if chunk_steps < 1:
            raise ValueError(f"chunk_steps={chunk_steps} must be >= 1")
        self.mesh = mesh if mesh is not None else make_mesh(devices)
        if self.mesh.axis_names != (AXIS,):
            raise ValueError(
                f"mesh axes {self.mesh.axis_names}: need a 1-D mesh with axis {AXIS!r}")
        if vectorize not in ("auto", "vmap", "map"):
            raise ValueError(
                f"vectorize={vectorize!r} is not one of ('auto', 'vmap', 'map')")
        if vectorize == "auto":
            platform = self.mesh.devices.flat[0].platform
            vectorize = "map" if platform == "cpu" else "vmap"
        self.vectorize = vectorize
        self.chunk_steps = chunk_steps
        self.record_every = record_every
        self.observe = observe or observe_counts
        self._build(config)

    @property
    def n_devices(self) -> int:
        return int(self.mesh.devices.size)

    def _build(self, config: Config):
        self.config = config
        step = make_step(config)
        chunk, every, observe = self.chunk_steps, self.record_every, self.observe

        def one(p, s, n):
            return simulate.rollout(step, p, s, n, chunk, every, observe,
                                    checkpoint=False)

        if self.vectorize == "vmap":
            members = jax.vmap(one)
        else:
            def members(p, s, n):
                return jax.lax.map(lambda args: one(*args), (p, s, n))

        spec = PartitionSpec(AXIS)
        # No collectives: each device advances its own members. check_vma=False
        # because the step's loop carries start from constants (unvarying).
        local = jax.shard_map(members, mesh=self.mesh, in_specs=(spec,) * 3,
                              out_specs=spec, check_vma=False)
        self._chunk = compiling.jit(local)

    def chunk(self, params: Params, state: ParticleState, nbrs: nb.Neighbors):
        """Inside the mesh: advance a padded, sharded batch by one chunk."""
        return self._chunk(params, state, nbrs)

    def run(
        self,
        params: Params,
        state: ParticleState,
        n_steps: int,
        nbrs: nb.Neighbors | None = None,
        max_reallocations: int = 8,
        validate: bool = True,
        capacity_multiplier: float | None = None,
        extra_capacity: int | None = None,
        progress: Callable[[dict], None] | bool | None = None,
        size_buffers: bool = True,
        checkpoint_every: int = 0,
        checkpoint_path=None,
        resume: bool = False,
    ) -> EnsembleResult:
        """Host driver: run every member ``n_steps`` steps; see :func:`run`.

        ``progress`` gets the dict :func:`jaxcoh.simulate.run` gives (steps,
        total_steps, time, rate in steps/s, eta in s, members); ``True`` prints it
        with :func:`jaxcoh.simulate.print_progress`. ``size_buffers``: as in
        :func:`jaxcoh.simulate.run`, automatic pair buffers (``pair_capacity`` /
        ``contact_capacity`` = 0) are sized from what the batch's initial states
        need (:func:`jaxcoh.simulate.sized`, the largest member) before the first
        chunk compiles; the sized config is kept for later runs (and grows on
        overflow either way). ``checkpoint_every``, ``checkpoint_path``, ``resume``:
        as in :func:`jaxcoh.simulate.run` (the whole batch in one file; the resumed
        run is bit-identical to the uninterrupted one)."""
        driver.check_checkpoint_args(checkpoint_every, checkpoint_path, resume)
        progress = simulate.progress_callback(progress)
        size = batch_size(state)
        if not is_batched_params(params):
            if validate:
                params.validate()
            params = broadcast(params, size)
        elif validate:
            for i, p in enumerate(unstack(params)):
                try:
                    p.validate()
                except Exception as err:
                    raise type(err)(f"member {i}: {err}") from err
        if batch_size(params) != size:
            raise ValueError(
                f"params hold {batch_size(params)} members, state holds {size}")
        if n_steps < 0:
            raise ValueError(f"n_steps={n_steps} must be >= 0")
        config = self.config
        mult, extra = capacity_multiplier, extra_capacity
        alloc = None  # a caller's list: resumable only through its own arrays
        if nbrs is None:
            alloc = driver.Allocation(
                jax.tree.map(_host, state),
                dict(capacity_multiplier=mult, extra_capacity=extra), batched=True)
            nbrs = alloc.make(config)
        elif batch_size(nbrs) != size:
            raise ValueError(f"nbrs hold {batch_size(nbrs)} members, state {size}")

        if size_buffers and not (config.pair_capacity and config.contact_capacity):
            sized = [simulate.sized(config, p, s, n) for p, s, n in zip(
                unstack(params), unstack(state), unstack(nbrs), strict=True)]
            auto = {k: max(getattr(c, k) for c in sized)
                    for k in ("pair_capacity", "contact_capacity")
                    if not getattr(config, k)}
            self._build(config.replace(**auto))
            config = self.config

        padded = padded_size(size, self.n_devices)
        index = np.minimum(np.arange(padded), size - 1)  # repeat the last member

        def to_mesh(tree):
            return _shard(_take(tree, index), self.mesh)

        p_dev = to_mesh(params)
        n_chunks = -(-n_steps // self.chunk_steps)
        drv = _EnsembleDriver(self, p_dev, to_mesh(state), nbrs, to_mesh, size, mult,
                              progress, max_reallocations, alloc, checkpoint_every,
                              checkpoint_path)
        wall = drv.loop(drv.start(resume, state), n_chunks)
        config, s_dev, n_dev, total = self.config, drv.s_dev, drv.n_dev, drv.total
        if total is None:
            total = jax.tree.map(
                jnp.zeros_like,
                jax.eval_shape(jax.vmap(lambda p, s, n: make_step(config)(p, s, n)[2]),
                               p_dev, s_dev, n_dev))
        sl = np.arange(size)
        return EnsembleResult(
            state=_take(jax.tree.map(_host, s_dev), sl),
            nbrs=_take(jax.tree.map(_host, n_dev), sl),
            frames=drv.frames.joined(),
            totals=_take(jax.tree.map(_host, total), sl),
            steps=n_chunks * self.chunk_steps,
            wall_time=wall,
            reallocations=drv.reallocations,
            config=config,
            n_devices=self.n_devices,
            padded_size=padded,
        )


class _EnsembleDriver(driver.Driver):
    """:meth:`Ensemble.run`'s hooks of the shared chunk loop
    (:class:`jaxcoh.driver.Driver`): per-member status, one regrowth for the batch."""

    frame_axis = 1

    def __init__(self, ens, p_dev, s_dev, nbrs, to_mesh, size, mult, progress,
                 max_reallocations, alloc, checkpoint_every, checkpoint_path):
        super().__init__(ens.chunk_steps, max_reallocations, progress,
                         checkpoint_every, checkpoint_path)
        self.ens, self.p_dev, self.s_dev = ens, p_dev, s_dev
        self.nbrs, self.n_dev, self.to_mesh = nbrs, to_mesh(nbrs), to_mesh
        self.size, self.mult, self.alloc, self.config = size, mult, alloc, ens.config

    def rebuild(self, config):
        self.ens._build(config)
        self.config = self.ens.config

    def _members(self, tree):
        return _take(jax.tree.map(_host, tree), np.arange(self.size))

    def snapshot(self):
        return (self._members(self.s_dev), self._members(self.n_dev),
                self._members(self.total))

    def restore(self, state, nbrs, total):
        self.nbrs = nbrs
        self.s_dev, self.n_dev = self.to_mesh(state), self.to_mesh(nbrs)
        self.total = jax.tree.map(_host, self.to_mesh(total))  # totals stay on the host

    def advance(self):
        s, n, tot, rec = self.ens.chunk(self.p_dev, self.s_dev, self.n_dev)
        return (s, n), tot, rec

    def statuses(self, tot):
        return _host(tot.status)[: self.size]

    def regrow(self, status, tot):
        config = self.config
        host_state = self._members(self.s_dev)
        grow = driver.regrowth(
            config, status, int(_host(tot.candidates)[: self.size].max()),
            int(_host(tot.contacts)[: self.size].max()), self.nbrs.cutoff,
            lambda: max(nb.required_cutoff(config, s) for s in unstack(host_state)))
        if grow.config != config:
            self.rebuild(grow.config)
        if grow.relist:
            self.alloc = driver.Allocation(
                host_state, dict(capacity_multiplier=self.mult,
                                 **nb.grow_kwargs(config, self.nbrs, grow.need_cutoff,
                                                  nb.repeated_extra(self.alloc,
                                                                    host_state))),
                batched=True)
            self.nbrs = self.alloc.make(self.config)
            self.n_dev = self.to_mesh(self.nbrs)

    def describe(self, bad, flags):
        return "; ".join(f"member {int(i)}: {describe_status(f)}"
                         for i, f in zip(bad, flags, strict=True))

    def overflow_error(self, message, bad, flags):
        return EnsembleOverflow(message, bad, dict(zip(bad, flags, strict=True)))

    def fail(self, status, failed, step, new):
        _raise_members(status, failed, step, new[0], self.size)

    def commit(self, new):
        self.s_dev, self.n_dev = new

    def host_array(self, x):
        return _host(x)

    def host_record(self, rec):
        return jax.tree.map(lambda v: _host(v)[: self.size], rec)

    def sim_time(self):
        return float(_host(self.s_dev.time)[: self.size].max())

    def members(self):
        return self.size


def _raise_members(status, failed, step, state, size):
    pos = _host(state.position)[:size]
    vel = _host(state.velocity)[:size]
    alive = _host(state.alive)[:size]
    parts = []
    for m in failed:
        flag = Status(int(status[m]))
        bad = alive[m] & ~(np.isfinite(pos[m]).all(-1) & np.isfinite(vel[m]).all(-1))
        where = f", first bad slot {int(np.argmax(bad))}" if bad.any() else ""
        parts.append(f"member {int(m)}: {describe_status(flag & _ERROR_BITS)}{where}")
    union = int(np.bitwise_or.reduce(status[failed]))
    raise EnsembleError(
        f"{len(failed)} of {size} ensemble members failed in the chunk starting at "
        f"step {step} ({'; '.join(parts)}); check those members' Params and initial "
        "state, or lower Config.dt",
        failed, {int(m): int(status[m]) for m in failed}, status=union, step=step)


def run(
    config: Config,
    params: Params,
    state: ParticleState,
    n_steps: int,
    nbrs: nb.Neighbors | None = None,
    chunk_steps: int = 100,
    record_every: int = 10,
    observe: Callable | None = None,
    mesh: Mesh | None = None,
    devices: Sequence | None = None,
    vectorize: str = "auto",
    ensemble: Ensemble | None = None,
    **kwargs,
) -> EnsembleResult:
    """Host driver: run a batch of simulations, sharded over devices.

    Each member is exactly what :func:`jaxcoh.simulate.run` would compute for it with
    the batch's neighbour cutoff; the batch is advanced in chunks of ``chunk_steps``.
    After each chunk the per-member status is read on the host: an overflow in any
    member (neighbour buffer, cutoff, candidate pairs) regrows the list for the whole
    batch and repeats the chunk; non-finite values or particles outside the box raise
    :class:`EnsembleError` naming the members.

    Args:
      config: static settings shared by the batch.
      params: batched (leading axis B) or shared :class:`jaxcoh.Params`.
      state: batched :class:`jaxcoh.ParticleState` (see :func:`stack`,
        :func:`replicate`).
      n_steps: steps per member (rounded up to whole chunks).
      nbrs: batched list from :func:`allocate`; allocated when None.
      chunk_steps, record_every, observe, mesh, devices, vectorize: see
        :class:`Ensemble`.
      ensemble: reuse a compiled :class:`Ensemble` (ignores the six above).
      **kwargs: ``max_reallocations``, ``validate``, ``capacity_multiplier``,
        ``extra_capacity``, ``progress``, ``size_buffers``, ``checkpoint_every``,
        ``checkpoint_path``, ``resume`` of :meth:`Ensemble.run`.

    Returns:
      :class:`EnsembleResult`.

    Raises:
      EnsembleOverflow: the list could not be grown enough (names the members).
      EnsembleError: some members went non-finite or left the box (names them).

    Examples:
      >>> batch = sweep(Params.tio2(2), restitution=[0.5, 0.7, 0.9])
      >>> states = replicate(state, 3, seeds=[0, 1, 2])
      >>> res = run(config, batch, states, n_steps=1000)
      >>> count_statistics(res.frames, "n_bodies")["mean"]
    """
    ensemble = ensemble or Ensemble(config, chunk_steps, record_every, observe, mesh,
                                    devices, vectorize)
    return ensemble.run(params, state, n_steps, nbrs=nbrs, **kwargs)


# ---------------------------------------------------------------------- summaries
def count_statistics(frames: dict, key: str = "n_bodies",
                     quantiles: Sequence[float] = (0.1, 0.5, 0.9)) -> dict:
    """Mean and spread over the batch of a per-frame count, at every frame.

    Args:
      frames: ``EnsembleResult.frames`` (each entry (B, n_frames)).
      key: the count, e.g. ``"n_bodies"``, ``"n_agglomerates"``, ``"largest"``.
      quantiles: batch quantiles to report.

    Returns:
      dict with ``time`` (n_frames,), ``mean``, ``std`` (ddof=1; 0 for B = 1),
      ``sem`` (standard error of the mean), ``min``, ``max`` and ``q`` (len(quantiles),
      n_frames); ``quantiles`` echoes the levels.
    """
    if key not in frames:
        raise KeyError(f"frames have no {key!r}; recorded: {sorted(frames)}")
    x = np.asarray(frames[key], dtype=np.float64)
    if x.ndim < 2:
        raise ValueError(f"frames[{key!r}] has shape {x.shape}; expected (B, n_frames)")
    b = x.shape[0]
    std = x.std(axis=0, ddof=1) if b > 1 else np.zeros(x.shape[1:])
    time = np.asarray(frames["time"])[0] if "time" in frames else np.arange(x.shape[1])
    return dict(
        time=time,
        mean=x.mean(axis=0),
        std=std,
        sem=std / math.sqrt(b),
        min=x.min(axis=0),
        max=x.max(axis=0),
        q=np.quantile(x, np.asarray(quantiles), axis=0),
        quantiles=tuple(quantiles),
    )


def largest_agglomerate(state: ParticleState) -> np.ndarray:
    """Primaries in the largest body of each member: shape (B,)."""
    n = np.where(np.asarray(state.alive), np.asarray(state.n_primary), 0)
    return n.max(axis=-1)


def largest_distribution(state_or_sizes) -> dict:
    """Distribution over the batch of the largest agglomerate (in primaries).

    Args:
      state_or_sizes: a batched final state, or the (B,) largest sizes (e.g.
        ``frames["largest"][:, -1]``).

    Returns:
      dict with ``sizes`` (B,), ``values`` and ``counts`` (the histogram over the
      distinct sizes), ``probability`` (counts / B), ``mean``, ``std`` (ddof=1) and
      ``median``.
    """
    if isinstance(state_or_sizes, ParticleState):
        sizes = largest_agglomerate(state_or_sizes)
    else:
        sizes = np.asarray(state_or_sizes)
    if sizes.ndim != 1 or sizes.size == 0:
        raise ValueError(f"need a non-empty (B,) array of sizes, got {sizes.shape}")
    values, counts = np.unique(sizes, return_counts=True)
    return dict(
        sizes=sizes, values=values, counts=counts, probability=counts / sizes.size,
        mean=float(sizes.mean()),
        std=float(sizes.std(ddof=1)) if sizes.size > 1 else 0.0,
        median=float(np.median(sizes)),
    )


def parameter(params: Params, name: str) -> np.ndarray:
    """The per-member values of one field of batched params, shape (B, ...)."""
    if not hasattr(params, name):
        raise AttributeError(f"Params has no field {name!r}")
    return np.asarray(getattr(params, name))


def sensitivity(x, y) -> dict:
    """Sensitivity of an observable ``y`` to a parameter ``x`` across the batch.

    A least-squares line ``y = intercept + slope * x`` over the members, for each
    trailing entry of ``y`` (e.g. each frame).

    Args:
      x: (B,) parameter values (e.g. ``parameter(batch, "restitution")``).
      y: (B,) or (B, ...) observable per member.

    Returns:
      dict with ``slope`` (dy/dx), ``intercept``, ``r`` (Pearson correlation; nan
      where y is constant), ``stderr`` (standard error of the slope; nan for B < 3)
      and ``elasticity`` (slope * mean(x) / mean(y): the relative change of y per
      relative change of x; nan where mean(y) = 0).

    Raises:
      ValueError: fewer than two members, or x constant over the batch.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 1 or y.shape[:1] != x.shape:
        raise ValueError(f"x has shape {x.shape}, y {y.shape}: need (B,) and (B, ...)")
    b = x.size
    if b < 2:
        raise ValueError("sensitivity needs at least two members")
    dx = x - x.mean()
    sxx = float(dx @ dx)
    if sxx == 0.0:
        raise ValueError(f"the parameter is constant over the batch (x = {x[0]!r})")
    dx_ = dx.reshape((b,) + (1,) * (y.ndim - 1))
    dy = y - y.mean(axis=0)
    slope = (dx_ * dy).sum(axis=0) / sxx
    intercept = y.mean(axis=0) - slope * x.mean()
    syy = (dy * dy).sum(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(syy > 0, slope * math.sqrt(sxx) / np.sqrt(syy), np.nan)
        resid = y - (intercept + slope * x.reshape(dx_.shape))
        stderr = (np.sqrt((resid * resid).sum(axis=0) / (b - 2) / sxx) if b > 2
                  else np.full_like(slope, np.nan))
        my = y.mean(axis=0)
        elasticity = np.where(my != 0, slope * x.mean() / my, np.nan)
    return dict(slope=slope, intercept=intercept, r=r, stderr=stderr,
                elasticity=elasticity)

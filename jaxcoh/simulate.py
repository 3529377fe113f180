"""Time loops: ``rollout`` (one differentiable ``lax.scan``) and ``run`` (host driver).

``rollout`` is pure: jit it, vmap it, differentiate through it. Each step is wrapped
in ``jax.checkpoint`` (and, when recording, each recorded chunk too), so reverse-mode
memory grows with ``n_steps / record_every + record_every`` rather than ``n_steps``.

``run`` is the only impure place: it runs chunks of steps, checks ``info.status`` on
the host after each chunk, grows the neighbour list and repeats the chunk from its
saved start on overflow, and raises a typed error with a readable message otherwise.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time as _time
from collections.abc import Callable

import jax
import numpy as np

from jaxcoh import compiling, driver, tangents
from jaxcoh import neighbors as nb
from jaxcoh.config import Config
from jaxcoh.driver import CUMULATIVE, REGROW_BITS, grow_buffers  # noqa: F401 (API)
from jaxcoh.errors import NeighborListOverflow, SimulationError, Status
from jaxcoh.params import Params
from jaxcoh.state import ParticleState
from jaxcoh.step import StepInfo, make_counts, make_step


def zero_info(config: Config, dtype=None) -> StepInfo:
    """An empty :class:`StepInfo` to accumulate into."""
    return StepInfo.zeros(config.dim, config.capacity, dtype)


def accumulate(total: StepInfo, info: StepInfo) -> StepInfo:
    """Totals over steps: each field as it declares (see :class:`StepInfo`)."""
    return total.accumulate(info)


def default_observe(state: ParticleState, total: StepInfo):
    """What ``run`` records per frame."""
    return dict(
        time=state.time,
        position=state.position,
        velocity=state.velocity,
        radius=state.radius,
        alive=state.alive,
        n_primary=state.n_primary,
        collisions=total.pair_collisions,
        wall_collisions=total.wall_collisions,
        pair_resting=total.pair_resting,
        wall_resting=total.wall_resting,
        merges=total.merges,
        cohesive_impulse=total.cohesive_impulse,
    )


def rollout(
    step: Callable,
    params: Params,
    state: ParticleState,
    nbrs: nb.Neighbors,
    n_steps: int,
    record_every: int = 0,
    observe: Callable | None = None,
    checkpoint: bool = True,
):
    """Advance ``n_steps`` steps as one fixed-length ``lax.scan`` (pure, differentiable).

    Args:
      step: from :func:`jaxcoh.make_step`.
      params, state, nbrs: the inputs of the first step.
      n_steps: number of steps (static).
      record_every: record ``observe(state, totals)`` every that many steps (static;
        must divide ``n_steps``); 0 records nothing.
      observe: what to record; default :func:`default_observe`.
      checkpoint: rematerialise steps in the backward pass (memory ~ sqrt(n_steps)).

    Returns:
      ``(state, nbrs, totals, records)``: the final state and list, the accumulated
      :class:`StepInfo` (status OR-ed over steps) and the stacked records (or None).
    """
    observe = observe or default_observe
    # Zeros of the step's info, built without tracing the step a second time.
    total0 = StepInfo.zeros(state.position.shape[-1], state.radius.shape[-1],
                            state.position.dtype)

    def one(carry, _):
        s, n, tot = carry
        s, n, info = step(params, s, n)
        return (s, n, accumulate(tot, info)), None

    one_fn = jax.checkpoint(one) if checkpoint else one
    # The carries whose tangents the parameters reach (jaxcoh.tangents); radius
    # and mass change only by merges (discrete), the list and the time not at all.
    moving = tangents.instantiate((state.position, state.velocity, state.spin, total0),
                                  params)
    state = state.replace(position=moving[0], velocity=moving[1], spin=moving[2])
    # ... and every carry is batched where the state or the parameters are (one
    # batching of the step under vmap).
    state, nbrs, total0 = tangents.batch_like((state, nbrs, moving[3]), (params, state))

    if not record_every:
        (state, nbrs, total), _ = jax.lax.scan(one_fn, (state, nbrs, total0), None,
                                               length=n_steps)
        return state, nbrs, total, None
    if n_steps % record_every:
        raise ValueError(f"record_every={record_every} must divide n_steps={n_steps}")
    def chunk(carry, _):
        if record_every == 1:  # one step: no scan of one-step scans (traces less)
            carry, _ = one_fn(carry, None)
        else:
            carry, _ = jax.lax.scan(one_fn, carry, None, length=record_every)
        return carry, observe(carry[0], carry[2])

    # A chunk of several steps is rematerialised as a whole; a single step already is.
    chunk_fn = jax.checkpoint(chunk) if checkpoint and record_every > 1 else chunk
    (state, nbrs, total), records = jax.lax.scan(
        chunk_fn, (state, nbrs, total0), None, length=n_steps // record_every)
    return state, nbrs, total, records


@dataclasses.dataclass
class RunResult:
    """What :func:`run` returns (host numpy arrays).

    Attributes:
      state: final :class:`ParticleState`.
      nbrs: final neighbour list (reusable for a continued run).
      frames: dict of stacked records (``time``, ``position``, ``velocity``,
        ``radius``, ``alive``, ``n_primary``, cumulative ``collisions``,
        ``wall_collisions`` (events), ``pair_resting``, ``wall_resting`` (of those,
        resting contacts), ``merges``, per-frame ``cohesive_impulse``...).
      totals: accumulated :class:`StepInfo` over the run.
      steps: steps run. wall_time: seconds. reallocations: neighbour-list regrowths.
      config: the config of the last chunk (its pair buffers as sized, grown or
        shrunk by the run).
    """

    state: ParticleState
    nbrs: nb.Neighbors
    frames: dict
    totals: StepInfo
    steps: int
    wall_time: float
    reallocations: int = 0
    config: Config | None = None


class Runner:
    """Compiled chunk runner for one config (re-used across runs and params).

    :meth:`get` returns a cached runner for equal settings, so repeated
    :func:`run` calls with an equal config compile nothing.
    """

    _cache: dict = {}

    def __init__(self, config: Config, chunk_steps: int = 100, record_every: int = 10,
                 observe: Callable | None = None):
        if record_every and chunk_steps % record_every:
            raise ValueError(
                f"chunk_steps={chunk_steps} must be a multiple of record_every="
                f"{record_every}")
        self.config = config
        self.chunk_steps = chunk_steps
        self.record_every = record_every
        self.step = make_step(config)
        self.observe = observe or default_observe
        self._chunk = compiling.jit(
            lambda p, s, n: rollout(self.step, p, s, n, chunk_steps, record_every,
                                    self.observe, checkpoint=False))
        #: Wall time (s) of the first chunk (trace and compile included) and the
        #: fastest chunk since, as :func:`run` measured them (None until known).
        self.first_wall: float | None = None
        self.chunk_wall: float | None = None

    @classmethod
    def cached(cls, config: Config, chunk_steps: int, record_every: int,
               observe: Callable | None = None) -> bool:
        """Whether :meth:`get` has a runner for these settings already."""
        return (config, chunk_steps, record_every, observe) in cls._cache

    def note_wall(self, wall: float) -> None:
        """Record the wall time of one chunk (host, blocking)."""
        if self.first_wall is None:
            self.first_wall = wall
        else:
            self.chunk_wall = wall if self.chunk_wall is None else min(self.chunk_wall,
                                                                       wall)

    @property
    def compile_wall(self) -> float | None:
        """Estimated trace and compile time (s): first chunk minus the fastest."""
        if self.first_wall is None or self.chunk_wall is None:
            return None
        return max(self.first_wall - self.chunk_wall, 0.0)

    @classmethod
    def get(cls, config: Config, chunk_steps: int = 100, record_every: int = 10,
            observe: Callable | None = None) -> Runner:
        """A cached runner for these settings (built on first use)."""
        key = (config, chunk_steps, record_every, observe)
        runner = cls._cache.get(key)
        if runner is None:
            if len(cls._cache) >= 32:
                cls._cache.pop(next(iter(cls._cache)))
            runner = cls._cache[key] = cls(config, chunk_steps, record_every, observe)
        return runner

    def chunk(self, params, state, nbrs):
        return self._chunk(params, state, nbrs)


@functools.lru_cache(maxsize=32)
def _counts_fn(config: Config):
    return compiling.jit(make_counts(config))


def sized(config: Config, params: Params, state: ParticleState, nbrs: nb.Neighbors,
          headroom: float = 2.0) -> Config:
    """The config with its pair buffers sized from what ``state`` needs (host).

    Only buffers left at 0 (automatic) are sized: the candidate and touching-pair
    counts of one step from ``state`` (measured with the always-sufficient default
    buffers) times ``headroom``, at least 64 and 32
    (:func:`jaxcoh.driver.fitted_buffers`). :func:`run` grows them on
    overflow; a pure :func:`rollout` cannot, so its caller checks
    ``totals.status`` (or keeps the defaults).
    """
    if config.pair_capacity and config.contact_capacity:
        return config
    candidates, contacts = (int(c) for c in _counts_fn(config)(params, state, nbrs))
    pairs, contact_slots = driver.fitted_buffers(config, candidates, contacts, headroom)
    changes = {}
    if not config.pair_capacity:
        changes["pair_capacity"] = pairs
    if not config.contact_capacity:
        changes["contact_capacity"] = contact_slots
    return config.replace(**changes)


def run(
    config: Config,
    params: Params,
    state: ParticleState,
    n_steps: int,
    nbrs: nb.Neighbors | None = None,
    chunk_steps: int = 100,
    record_every: int = 10,
    progress: Callable[[dict], None] | bool | None = None,
    runner: Runner | None = None,
    max_reallocations: int = 8,
    validate: bool = True,
    checkpoint_every: int = 0,
    checkpoint_path=None,
    resume: bool = False,
    size_buffers: bool = True,
) -> RunResult:
    """Host driver: run ``n_steps`` in chunks, recover from overflow, raise on errors.

    Args:
      config, params, state: the simulation.
      n_steps: steps to run (rounded up to a whole number of chunks).
      nbrs: a neighbour list; allocated when None.
      chunk_steps: steps per compiled chunk (the unit of overflow recovery).
      record_every: record a frame every that many steps (divides chunk_steps).
      progress: called after each chunk with a dict (steps, total_steps, time,
        rate in steps/s (after the first chunk, which compiles: the run's own
        speed), eta in s, members = 1: :class:`jaxcoh.driver.Driver`);
        ``True`` prints one updating line on stderr (:func:`print_progress`).
      runner: a :class:`Runner` to reuse compiled chunks.
      max_reallocations: give up growing the neighbour list after this many tries.
      validate: check ``params`` on the host first.
      checkpoint_every: write a checkpoint to ``checkpoint_path`` every that many
        chunks (0: never). A checkpoint holds the state, the neighbour list, the
        totals and the frames so far.
      checkpoint_path: the checkpoint file (``.npz``).
      resume: continue from ``checkpoint_path`` when it exists. The result is
        bit-identical to the uninterrupted run with the same inputs.
      size_buffers: size automatic pair buffers (``pair_capacity`` /
        ``contact_capacity`` = 0) from the initial state (:func:`sized`), and fit
        them once to a need that fell to an eighth of them (a fast start that
        relaxes) when the rest of the run repays the compile
        (:func:`jaxcoh.driver.shrunk_buffers`); they grow on overflow either way.
        Results do not depend on the buffer sizes.

    Raises:
      NeighborListOverflow: the list could not be grown enough.
      SimulationError: non-finite values or particles outside the box.
    """
    if validate:
        params.validate()
    if n_steps < 0:
        raise ValueError(f"n_steps={n_steps} must be >= 0")
    driver.check_checkpoint_args(checkpoint_every, checkpoint_path, resume)
    progress = progress_callback(progress)
    if nbrs is None:
        alloc = driver.Allocation(state, {})
        nbrs = alloc.make(config)
    else:
        alloc = None  # a caller's list: resumable only through its own arrays
    automatic = (False, False)
    if runner is None:
        if size_buffers:
            automatic = (not config.pair_capacity, not config.contact_capacity)
            config = sized(config, params, state, nbrs)
        runner = Runner.get(config, chunk_steps, record_every)
    else:
        config = runner.config
    n_chunks = -(-n_steps // runner.chunk_steps)
    drv = _RunDriver(config, runner, params, state, nbrs, alloc, progress,
                     max_reallocations, checkpoint_every, checkpoint_path, automatic)
    wall = drv.loop(drv.start(resume, state), n_chunks)
    return RunResult(state=drv.state, nbrs=drv.nbrs, frames=drv.frames.joined(),
                     totals=drv.total, steps=n_chunks * drv.runner.chunk_steps,
                     wall_time=wall, reallocations=drv.n_reallocations,
                     config=drv.config)


class _RunDriver(driver.Driver):
    """:func:`run`'s hooks of the shared chunk loop (:class:`jaxcoh.driver.Driver`)."""

    def __init__(self, config, runner, params, state, nbrs, alloc, progress,
                 max_reallocations, checkpoint_every, checkpoint_path,
                 automatic=(False, False)):
        super().__init__(runner.chunk_steps, max_reallocations, progress,
                         checkpoint_every, checkpoint_path)
        self.config, self.runner, self.params = config, runner, params
        self.state, self.nbrs, self.alloc = state, nbrs, alloc
        self.automatic = automatic  # which buffers run() may shrink
        self.shrunk = False

    def resize(self, k, n_chunks, tot, wall):
        """Once per run: fit automatic buffers that the run now needs an eighth of
        (:func:`jaxcoh.driver.shrunk_buffers`), when the rest of the run repays
        the compile (:func:`jaxcoh.driver.worth_shrinking`)."""
        self.runner.note_wall(wall)
        if self.shrunk or k >= n_chunks or not any(self.automatic):
            return
        small = driver.shrunk_buffers(self.config, tot.candidates, tot.contacts,
                                      self.automatic)
        r = self.runner
        if small == self.config or r.chunk_wall is None:
            return
        cost = (0.0 if Runner.cached(small, r.chunk_steps, r.record_every, r.observe)
                else r.compile_wall)
        if driver.worth_shrinking((n_chunks - k) * r.chunk_wall, cost):
            self.shrunk = True
            self.rebuild(small)

    def rebuild(self, config):
        self.config = config
        r = self.runner
        self.runner = Runner.get(config, r.chunk_steps, r.record_every, r.observe)

    def snapshot(self):
        return self.state, self.nbrs, self.total

    def restore(self, state, nbrs, total):
        self.state, self.nbrs, self.total = state, nbrs, total

    def advance(self):
        s, n, tot, rec = self.runner.chunk(self.params, self.state, self.nbrs)
        return (s, n), tot, rec

    def statuses(self, tot):
        return np.asarray(tot.status).reshape(1)

    def regrow(self, status, tot):
        grow = driver.regrowth(self.config, status, tot.candidates, tot.contacts,
                               self.nbrs.cutoff,
                               lambda: nb.required_cutoff(self.config, self.state))
        if grow.config != self.config:
            self.rebuild(grow.config)
        if grow.relist:
            self.alloc = driver.Allocation(
                self.state, nb.grow_kwargs(self.config, self.nbrs, grow.need_cutoff,
                                           nb.repeated_extra(self.alloc, self.state)))
            self.nbrs = self.alloc.make(self.config)

    def overflow_error(self, message, bad, flags):
        return NeighborListOverflow(message)

    def fail(self, status, failed, step, new):
        _raise_state_error(Status(int(status[0])), new[0], step)

    def commit(self, new):
        self.state, self.nbrs = new

    def sim_time(self):
        return float(self.state.time)


def progress_callback(progress) -> Callable[[dict], None] | None:
    """A driver's ``progress`` argument as a callback: ``True`` is
    :func:`print_progress`, ``False`` or None is none."""
    if progress is True:
        return print_progress()
    return progress or None


def print_progress(stream=None, min_interval: float = 0.5) -> Callable[[dict], None]:
    """A ``progress`` callback printing one updating line: steps, simulated time,
    rate and ETA (to ``stream``, default stderr); for :func:`run` and
    :func:`jaxcoh.ensemble.run` alike (an ensemble's line names its members)."""
    import sys

    stream = stream or sys.stderr
    last = [-math.inf]

    def show(p: dict):
        now = _time.perf_counter()
        final = p["steps"] >= p["total_steps"]
        if not final and now - last[0] < min_interval:
            return
        last[0] = now
        end = "\n" if final else "\r"
        members = p.get("members", 1)
        batch = f" x {members} members" if members > 1 else ""
        stream.write(
            f"step {p['steps']}/{p['total_steps']}  t = {p['time']:.4g} s  "
            f"{p['rate']:.0f} steps/s{batch}  ETA {p['eta']:.0f} s   {end}")
        stream.flush()

    return show


def _raise_state_error(status: Status, state: ParticleState, step: int):
    pos = np.asarray(state.position)
    vel = np.asarray(state.velocity)
    alive = np.asarray(state.alive)
    if status & Status.NONFINITE:
        bad = alive & ~(np.isfinite(pos).all(-1) & np.isfinite(vel).all(-1))
        i = int(np.argmax(bad)) if bad.any() else -1
        raise SimulationError(
            f"non-finite position or velocity in the chunk starting at step {step} "
            f"(first bad slot {i}); check Params and lower Config.dt",
            status=int(status), step=step)
    raise SimulationError(
        f"a particle left the box in the chunk starting at step {step}; lower "
        "Config.dt or raise Config.n_rounds", status=int(status), step=step)

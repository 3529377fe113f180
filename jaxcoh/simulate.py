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

from jaxcoh import compiling, driver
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
    """

    state: ParticleState
    nbrs: nb.Neighbors
    frames: dict
    totals: StepInfo
    steps: int
    wall_time: float
    reallocations: int = 0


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
    buffers) times ``headroom``, at least 64 and 32. :func:`run` grows them on
    overflow; a pure :func:`rollout` cannot, so its caller checks
    ``totals.status`` (or keeps the defaults).
    """
    if config.pair_capacity and config.contact_capacity:
        return config
    candidates, contacts = (int(c) for c in _counts_fn(config)(params, state, nbrs))
    n_all = max(config.capacity * (config.capacity - 1) // 2, 1)
    changes = {}
    if not config.pair_capacity:
        changes["pair_capacity"] = min(max(64, int(headroom * candidates)),
                                       n_all)
    if not config.contact_capacity:
        changes["contact_capacity"] = max(32, int(headroom * contacts))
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
        rate in steps/s, eta in s, members = 1: :class:`jaxcoh.driver.Driver`);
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
        ``contact_capacity`` = 0) from the initial state (:func:`sized`); they grow
        on overflow either way. Results do not depend on the buffer sizes.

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
    if runner is None:
        if size_buffers:
            config = sized(config, params, state, nbrs)
        runner = Runner.get(config, chunk_steps, record_every)
    else:
        config = runner.config
    n_chunks = -(-n_steps // runner.chunk_steps)
    drv = _RunDriver(config, runner, params, state, nbrs, alloc, progress,
                     max_reallocations, checkpoint_every, checkpoint_path)
    wall = drv.loop(drv.start(resume, state), n_chunks)
    return RunResult(state=drv.state, nbrs=drv.nbrs, frames=drv.frames.joined(),
                     totals=drv.total, steps=n_chunks * drv.runner.chunk_steps,
                     wall_time=wall, reallocations=drv.n_reallocations)


class _RunDriver(driver.Driver):
    """:func:`run`'s hooks of the shared chunk loop (:class:`jaxcoh.driver.Driver`)."""

    def __init__(self, config, runner, params, state, nbrs, alloc, progress,
                 max_reallocations, checkpoint_every, checkpoint_path):
        super().__init__(runner.chunk_steps, max_reallocations, progress,
                         checkpoint_every, checkpoint_path)
        self.config, self.runner, self.params = config, runner, params
        self.state, self.nbrs, self.alloc = state, nbrs, alloc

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
                self.state, nb.grow_kwargs(self.config, self.nbrs, grow.need_cutoff))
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

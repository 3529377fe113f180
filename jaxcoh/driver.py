"""The host loop that :func:`jaxcoh.simulate.run` and :func:`jaxcoh.ensemble.run` share.

Both drivers advance compiled chunks of steps and, after each chunk, read the status
bits on the host (one per member; a single run is a batch of one):

- an overflow (:data:`REGROW_BITS`) grows the buffers by one rule
  (:func:`regrowth`) and repeats the chunk from its saved start;
- non-finite values or a particle outside the box (:data:`ERROR_BITS`) raise the
  driver's typed error;
- otherwise the chunk is accepted: its totals are accumulated, its frames appended
  with the cumulative counters offset by the chunk before (:class:`Frames`), and
  the progress callback gets one dict with the same keys for both drivers.

A driver supplies what differs (how a chunk runs, where the status lives, how the
list is rebuilt, what its errors say) by overriding the hooks of :class:`Driver`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time as _time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxcoh.config import Config
from jaxcoh.errors import Status, describe_status
from jaxcoh.state import ParticleState
from jaxcoh.step import StepInfo

#: Status bits that the host drivers recover from (regrow, repeat the chunk).
REGROW_BITS = (Status.NEIGHBOR_OVERFLOW | Status.CUTOFF_TOO_SMALL | Status.PAIR_OVERFLOW
               | Status.CONTACT_OVERFLOW)
#: Status bits that end a run with an error.
ERROR_BITS = Status.NONFINITE | Status.OUTSIDE_BOX
#: Frame keys that count from the run's start (offset by the chunk before).
CUMULATIVE = ("collisions", "wall_collisions", "pair_resting", "wall_resting", "merges",
              "cohesive_impulse")


def grow_buffers(config: Config, status: Status, candidates: int, contacts: int
                 ) -> Config:
    """The config with larger pair buffers after an overflow (host).

    ``candidates`` and ``contacts`` are the largest counts the overflowing chunk
    measured (``StepInfo.candidates``, ``StepInfo.contacts``); each overflowing
    buffer at least doubles.
    """
    changes = {}
    if status & Status.PAIR_OVERFLOW:
        changes["pair_capacity"] = max(2 * config.pairs, 2 * int(candidates))
    if status & Status.CONTACT_OVERFLOW:
        changes["contact_capacity"] = max(2 * config.contacts, 2 * int(contacts))
    return config.replace(**changes) if changes else config


#: A buffer is shrunk once the run needs at most this fraction of it.
SHRINK_BELOW = 0.125
#: ... and the rest of the run, at its current rate, takes at least this many times
#: the compile of the smaller buffers (an estimate; 0: shrink whenever oversized).
SHRINK_PAYBACK = 2.0


def fitted_buffers(config: Config, candidates: int, contacts: int,
                   headroom: float = 2.0) -> tuple[int, int]:
    """The pair and contact buffer sizes that fit these counts: ``headroom`` times
    each, at least 64 and 32 slots, the candidates at most every pair (host)."""
    n_all = max(config.capacity * (config.capacity - 1) // 2, 1)
    return (min(max(64, int(headroom * int(candidates))), n_all),
            max(32, int(headroom * int(contacts))))


def shrunk_buffers(config: Config, candidates: int, contacts: int,
                   automatic: tuple[bool, bool]) -> Config:
    """The config with its automatic pair buffers fitted to a smaller need (host).

    ``candidates`` and ``contacts`` are the largest counts the last chunk measured.
    A buffer that the user left automatic (``automatic``: pair, contact) and that
    holds at least 1 / :data:`SHRINK_BELOW` times those counts is resized as
    :func:`jaxcoh.simulate.sized` sizes it (:func:`fitted_buffers`).
    Results do not depend on the buffer sizes; a later overflow grows the buffer
    again (:func:`grow_buffers`).
    """
    want_pairs, want_contacts = fitted_buffers(config, candidates, contacts)
    changes = {}
    if (automatic[0] and int(candidates) <= SHRINK_BELOW * config.pairs
            and want_pairs < config.pairs):
        changes["pair_capacity"] = want_pairs
    if (automatic[1] and int(contacts) <= SHRINK_BELOW * config.contacts
            and want_contacts < config.contacts):
        changes["contact_capacity"] = want_contacts
    return config.replace(**changes) if changes else config


def worth_shrinking(remaining_s: float, compile_s: float) -> bool:
    """Shrink the buffers (one compile) only when the rest of the run, at its
    current rate, takes at least :data:`SHRINK_PAYBACK` times that compile: a
    step over oversized buffers costs in proportion to their size, so a fit to an
    eighth of the need at least halves it, and then the compile is paid back."""
    return remaining_s >= SHRINK_PAYBACK * compile_s


@dataclasses.dataclass(frozen=True)
class Regrowth:
    """What an overflowing chunk needs before it is repeated (host).

    Attributes:
      config: the config with its pair buffers grown (:func:`grow_buffers`).
      relist: the neighbour list must be rebuilt (its buffer or cutoff was short).
      need_cutoff: the cutoff the rebuilt list must cover, or None to keep it (and
        grow its pair buffer instead).
    """

    config: Config
    relist: bool
    need_cutoff: float | None


def regrowth(config: Config, status: Status, candidates: int, contacts: int,
             cutoff: float, required_cutoff: Callable[[], float]) -> Regrowth:
    """The one regrowth rule of both drivers.

    Pair and contact buffers at least double. A short cutoff grows at least
    geometrically, to ``max(1.5 required, 2 cutoff)``: the chunk-start state can
    under-estimate the travel (a particle at rest that then falls).
    ``required_cutoff()`` is :func:`jaxcoh.neighbors.required_cutoff` of the
    chunk-start state (the largest over an ensemble's members), called only when
    the cutoff was short.
    """
    need = None
    if status & Status.CUTOFF_TOO_SMALL:
        need = max(required_cutoff() * 1.5, 2.0 * cutoff)
    relist = bool(status & (Status.NEIGHBOR_OVERFLOW | Status.CUTOFF_TOO_SMALL))
    return Regrowth(grow_buffers(config, status, candidates, contacts), relist, need)


@dataclasses.dataclass(frozen=True)
class Reallocation:
    """One regrowth of the buffers (the chunk was repeated).

    Attributes:
      step: first step of the repeated chunk.
      members: members whose status asked for it (``(0,)`` for a single run).
      statuses: their status bits, in the order of ``members``.
    """

    step: int
    members: tuple[int, ...]
    statuses: tuple[Status, ...]


class Frames:
    """The records of the accepted chunks, joined along the frame ``axis`` (0 for a
    run, 1 for an ensemble's (member, frame) records); the :data:`CUMULATIVE`
    counters of a dict record are offset by the last frame of the chunk before."""

    def __init__(self, axis: int = 0):
        self.axis = axis
        self.chunks: list = []
        self.offsets: dict[str, np.ndarray] = {}

    def add(self, rec) -> None:
        if isinstance(rec, dict):
            rec = dict(rec)
            for key in CUMULATIVE:
                if key in rec:
                    if key in self.offsets:
                        rec[key] = rec[key] + self.offsets[key]
                    self.offsets[key] = np.take(rec[key], [-1], axis=self.axis)
        self.chunks.append(rec)

    def joined(self):
        """All frames so far ({} when none)."""
        if not self.chunks:
            return {}
        return jax.tree.map(lambda *xs: np.concatenate(xs, axis=self.axis),
                            *self.chunks)


@dataclasses.dataclass
class Allocation:
    """How the current neighbour list was allocated (state and arguments), so a
    resumed run rebuilds exactly the same list structure (static shapes).
    ``batched``: an ensemble's list (:func:`jaxcoh.ensemble.allocate`)."""

    state: ParticleState
    kwargs: dict
    batched: bool = False

    def make(self, config: Config):
        if self.batched:
            from jaxcoh.ensemble import allocate
        else:
            from jaxcoh.neighbors import allocate
        return allocate(config, self.state, **self.kwargs)


_STATE_FIELDS = [f.name for f in dataclasses.fields(ParticleState)]


def save_checkpoint(path, config, state, nbrs, total, frames, chunk, alloc, reallocs):
    """Write a checkpoint atomically (``path`` is replaced only when complete): the
    state, the neighbour list, the totals and the frames so far (host arrays; an
    ensemble's with their member axis)."""
    arrays = {}
    for name in _STATE_FIELDS:
        arrays["state/" + name] = np.asarray(getattr(state, name))
        arrays["alloc_state/" + name] = np.asarray(getattr(alloc.state, name))
    for i, leaf in enumerate(jax.tree.leaves(nbrs)):
        arrays[f"nbrs/{i}"] = np.asarray(leaf)
    for f in dataclasses.fields(StepInfo):
        arrays["total/" + f.name] = np.asarray(getattr(total, f.name))
    for key, v in frames.items():
        arrays["frames/" + key] = np.asarray(v)
    meta = dict(chunk=chunk, reallocations=reallocs, pair_capacity=config.pair_capacity,
                contact_capacity=config.contact_capacity, alloc_kwargs=alloc.kwargs,
                batched=alloc.batched, n_nbrs_leaves=len(jax.tree.leaves(nbrs)))
    arrays["meta"] = np.asarray(json.dumps(meta))
    tmp = str(path) + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def load_checkpoint(path, config, state_like) -> dict:
    """Read :func:`save_checkpoint`'s file; the list is rebuilt from its allocation
    and filled with the saved arrays (a mismatch is a readable error)."""
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))

        def st(prefix):
            return ParticleState(**{
                n: jnp.asarray(z[prefix + n], dtype=getattr(state_like, n).dtype)
                for n in _STATE_FIELDS})

        state = st("state/")
        alloc = Allocation(st("alloc_state/"), meta["alloc_kwargs"],
                           meta.get("batched", False))
        cfg = config.replace(pair_capacity=meta["pair_capacity"],
                             contact_capacity=meta.get("contact_capacity", 0))
        fresh = alloc.make(cfg)
        leaves, treedef = jax.tree.flatten(fresh)
        saved = [z[f"nbrs/{i}"] for i in range(meta["n_nbrs_leaves"])]
        if len(saved) != len(leaves) or any(
                np.shape(a) != np.shape(b) for a, b in zip(saved, leaves, strict=True)):
            raise ValueError(f"checkpoint {str(path)!r} does not match this "
                             "simulation's neighbour list; delete it to start afresh")
        nbrs = jax.tree.unflatten(treedef, [
            jnp.asarray(a, dtype=b.dtype) for a, b in zip(saved, leaves, strict=True)])
        total = StepInfo(**{f.name: np.asarray(z["total/" + f.name])
                            for f in dataclasses.fields(StepInfo)})
        frames = {k[len("frames/"):]: z[k] for k in z.files if k.startswith("frames/")}
    return dict(state=state, nbrs=nbrs, total=total, chunk=meta["chunk"], alloc=alloc,
                reallocations=meta["reallocations"], frames=frames,
                pair_capacity=meta["pair_capacity"],
                contact_capacity=meta.get("contact_capacity", 0))


def check_checkpoint_args(checkpoint_every: int, checkpoint_path, resume: bool) -> None:
    """Both drivers' check, before any work: checkpoints need a path."""
    if (checkpoint_every or resume) and checkpoint_path is None:
        raise ValueError("checkpoint_every / resume need a checkpoint_path")


class Driver:
    """The chunk loop (:meth:`loop`) and checkpoints (every ``checkpoint_every``
    chunks to ``checkpoint_path``; :meth:`resume`); a driver overrides the hooks
    below them."""

    frame_axis = 0

    def __init__(self, chunk_steps: int, max_reallocations: int,
                 progress: Callable[[dict], None] | None, checkpoint_every: int = 0,
                 checkpoint_path=None):
        self.chunk_steps = chunk_steps
        self.max_reallocations = max_reallocations
        self.progress = progress
        self.checkpoint_every, self.checkpoint_path = checkpoint_every, checkpoint_path
        self.reallocations: list[Reallocation] = []
        self.n_reallocations = 0
        self.total = None
        self.frames = Frames(self.frame_axis)
        self.alloc: Allocation | None = None
        self.config: Config | None = None

    # ------------------------------------------------------------ checkpoints
    def start(self, resume: bool, state_like) -> int:
        """The chunk to start from: the checkpoint's when ``resume`` and its file
        exists (loaded and made current), else 0."""
        path = self.checkpoint_path
        if not (resume and path is not None and os.path.exists(path)):
            return 0
        return self.resume(load_checkpoint(path, self.config, state_like))

    def resume(self, ck: dict) -> int:
        """Continue from a loaded checkpoint (:func:`load_checkpoint`); returns its
        chunk index."""
        saved = dict(pair_capacity=ck["pair_capacity"],
                     contact_capacity=ck["contact_capacity"])
        if self.config.replace(**saved) != self.config:
            self.rebuild(self.config.replace(**saved))
        self.alloc, self.n_reallocations = ck["alloc"], ck["reallocations"]
        frames = dict(ck["frames"])
        for key in list(frames):
            if key.startswith("_base_"):
                self.frames.offsets[key[len("_base_"):]] = frames.pop(key)
        if frames:
            self.frames.chunks.append(frames)
        self.restore(ck["state"], ck["nbrs"], ck["total"])
        return ck["chunk"]

    def after_chunk(self, k: int, n_chunks: int) -> None:
        """After chunk ``k`` (1-based) was accepted: the checkpoint, when due."""
        if not (self.checkpoint_every and k % self.checkpoint_every == 0
                and k < n_chunks):
            return
        if self.alloc is None:
            raise ValueError("checkpoints need run() to allocate the neighbour list "
                             "(pass nbrs=None)")
        frames = dict(self.frames.joined())
        frames.update({"_base_" + key: v for key, v in self.frames.offsets.items()})
        state, nbrs, total = self.snapshot()
        save_checkpoint(self.checkpoint_path, self.config, state, nbrs, total, frames, k,
                        self.alloc, self.n_reallocations)

    def snapshot(self):
        """The current (state, nbrs, totals) as they are saved."""
        raise NotImplementedError

    def restore(self, state, nbrs, total) -> None:
        """Make a checkpoint's (state, nbrs, totals) current."""
        raise NotImplementedError

    def rebuild(self, config: Config) -> None:
        """Recompile the chunk for ``config`` (grown buffers)."""
        raise NotImplementedError

    def resize(self, k: int, n_chunks: int, totals, wall: float) -> None:
        """After chunk ``k`` (1-based) was accepted in ``wall`` seconds: fit the
        buffers to a smaller need when that pays (default: keep them)."""

    # ------------------------------------------------------------------ hooks
    def advance(self):
        """One chunk from the current state: ``(new, totals, records)``."""
        raise NotImplementedError

    def statuses(self, totals) -> np.ndarray:
        """The status bits of each member (host int array)."""
        raise NotImplementedError

    def regrow(self, status: Status, totals) -> None:
        """Grow what ``status`` (the union of the overflowing members) asks for."""
        raise NotImplementedError

    def overflow_error(self, message: str, bad: np.ndarray,
                       flags: tuple[Status, ...]) -> Exception:
        raise NotImplementedError

    def fail(self, status: np.ndarray, failed: np.ndarray, step: int, new) -> None:
        """Raise the error for the ``failed`` members."""
        raise NotImplementedError

    def commit(self, new) -> None:
        """Make the accepted chunk's output the current state."""
        raise NotImplementedError

    def host_array(self, x) -> np.ndarray:
        """A device array (a chunk's totals) as a host array."""
        return np.asarray(x)

    def host_record(self, rec):
        return jax.tree.map(np.asarray, rec)

    def sim_time(self) -> float:
        raise NotImplementedError

    def members(self) -> int:
        return 1

    def describe(self, bad: np.ndarray, flags: tuple[Status, ...]) -> str:
        return "; ".join(describe_status(f) for f in flags)

    # ------------------------------------------------------------------ loop
    def loop(self, k: int, n_chunks: int) -> float:
        """Run chunks ``k .. n_chunks - 1``; returns the wall time (s)."""
        start = _time.perf_counter()
        k0 = k
        first_done = None  # when the first chunk (which compiles) was accepted
        while k < n_chunks:
            t_chunk = _time.perf_counter()
            new, tot, rec = self.advance()
            status = np.atleast_1d(self.statuses(tot))
            t_chunk = _time.perf_counter() - t_chunk
            bad = np.nonzero(status & int(REGROW_BITS))[0]
            if bad.size:
                step0 = k * self.chunk_steps
                flags = tuple(Status(int(status[i])) for i in bad)
                self.reallocations.append(
                    Reallocation(step0, tuple(int(i) for i in bad), flags))
                self.n_reallocations += 1
                if self.n_reallocations > self.max_reallocations:
                    raise self.overflow_error(
                        f"neighbour list still overflowing after "
                        f"{self.max_reallocations} reallocations in the chunk starting "
                        f"at step {step0} ({self.describe(bad, flags)}); raise "
                        "Config.pair_capacity, Config.contact_capacity, Config.cutoff "
                        "or lower Config.dt", bad, flags)
                self.regrow(Status(int(np.bitwise_or.reduce(status[bad]))), tot)
                continue  # repeat the chunk from its saved start
            failed = np.nonzero(status & int(ERROR_BITS))[0]
            if failed.size:
                self.fail(status, failed, k * self.chunk_steps, new)
            self.commit(new)
            # On the host: eager jnp arithmetic here would compile a small program
            # for each field the first time (0.3 s in the demo's second chunk).
            tot = jax.tree.map(self.host_array, tot)
            self.total = tot if self.total is None else self.total.accumulate(tot)
            if rec is not None:
                self.frames.add(self.host_record(rec))
            k += 1
            self.resize(k, n_chunks, tot, t_chunk)
            self.after_chunk(k, n_chunks)
            if self.progress is not None:
                now = _time.perf_counter()
                done = k * self.chunk_steps
                # The rate of the run after its first chunk, which compiles (a later
                # recompile is in it); until then, the rate including the compile.
                if first_done is None:
                    first_done = now
                    rate = (k - k0) * self.chunk_steps / max(now - start, 1e-12)
                else:
                    rate = (k - k0 - 1) * self.chunk_steps / max(now - first_done,
                                                                 1e-12)
                total_steps = n_chunks * self.chunk_steps
                self.progress(dict(steps=done, total_steps=total_steps,
                                   time=self.sim_time(), rate=rate,
                                   eta=(total_steps - done) / rate,
                                   members=self.members()))
        return _time.perf_counter() - start

"""The pure state-update step: ``step(params, state, nbrs) -> (state, nbrs, info)``.

``make_step`` is a short pipeline of small pure phases (docs/physics.md 7, 9;
the README ("How the step works")), each in its own module:

1. fluid coefficients at the step start and the bodies' in-step flight
   (:mod:`jaxcoh.fluid`, :mod:`jaxcoh.flight`: one path model chosen once);
2. broad phase: the candidate pairs that can touch within the step, from the
   neighbour list (:mod:`jaxcoh.broad`);
3. resting contacts at the step start carry the accelerations pressing them
   (:mod:`jaxcoh.resting`, on the touching set only);
4. ``n_rounds`` collision rounds and ``wall_rounds`` wall-only rounds: time of impact
   (:mod:`jaxcoh.toi`), events earliest for both bodies (:mod:`jaxcoh.schedule`),
   impulses with friction and the cohesion law, merges (:mod:`jaxcoh.response`,
   :mod:`jaxcoh.cohesion`), in :mod:`jaxcoh.events`;
5. the flight to the step end, then the overlap projection, the resting contacts and
   their friction on the touching set at the step end (:mod:`jaxcoh.resting`).

Nothing is checked by raising inside the step: ``info.status`` carries the bits of
:class:`jaxcoh.errors.Status` and the host driver turns them into errors.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxcoh import broad, cohesion, contact, events, fluid, resting
from jaxcoh import flight as flight_mod
from jaxcoh.config import Config
from jaxcoh.errors import Status
from jaxcoh.neighbors import Neighbors
from jaxcoh.params import Params
from jaxcoh.state import ParticleState

#: How each :class:`StepInfo` field accumulates over steps.
SUM, OR, MAX = "sum", "or", "max"


def _info(how: str, doc: str):
    return dataclasses.field(metadata=dict(accumulate=how, doc=doc))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepInfo:
    """What one step did (all arrays). Each field declares how it accumulates over
    steps (``sum``, ``or`` or ``max``), so :meth:`accumulate` serves every driver.

    Attributes:
      status: OR of :class:`jaxcoh.errors.Status` bits (int32).
      pair_collisions: particle-particle events (merges and resting contacts
        included).
      wall_collisions: particle-wall events (resting contacts included).
      pair_resting: of the pair events, resting contacts (in contact at the step
        start and approaching slower than the resting-speed scale: plastic, not an
        impact; docs/physics.md 7.5).
      wall_resting: of the wall events, resting contacts (an impact whose bounce
        series ends within the step is made plastic too, but counts as an impact).
      merges: agglomeration events.
      merges_soft: sum of the relaxed stick probability over pair events
        (differentiable surrogate of ``merges``).
      wall_impulse: total impulse the walls gave the particles (N s), (dim,).
      cohesive_impulse: J_c received by each slot this step (N s), (capacity,).
      overlaps: pairs or walls still overlapping at the step end (before projection).
      max_overlap: the largest of those overlaps relative to r_i + r_j (or r).
      candidates: pairs that could touch within the step (max over steps).
      contacts: touching pairs the resting solvers worked on (max over steps).
    """

    status: jax.Array = _info(OR, "status bits")
    pair_collisions: jax.Array = _info(SUM, "pair events")
    wall_collisions: jax.Array = _info(SUM, "wall events")
    pair_resting: jax.Array = _info(SUM, "resting pair contacts")
    wall_resting: jax.Array = _info(SUM, "resting wall contacts")
    merges: jax.Array = _info(SUM, "merges")
    merges_soft: jax.Array = _info(SUM, "relaxed merges")
    wall_impulse: jax.Array = _info(SUM, "wall impulse")
    cohesive_impulse: jax.Array = _info(SUM, "cohesive impulse per slot")
    overlaps: jax.Array = _info(SUM, "overlaps")
    max_overlap: jax.Array = _info(MAX, "largest relative overlap")
    candidates: jax.Array = _info(MAX, "candidate pairs")
    contacts: jax.Array = _info(MAX, "touching pairs")

    def accumulate(self, info: StepInfo) -> StepInfo:
        """Totals over steps: each field as it declares (summed, OR-ed or maxed)."""
        out = {}
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(info, f.name)
            how = f.metadata["accumulate"]
            # jnp's on device or traced arrays, numpy's on host values (the drivers'
            # totals: arrays and the numpy scalars their sums become).
            maximum = (jnp.maximum if isinstance(a, jax.Array) or isinstance(b, jax.Array)
                       else np.maximum)
            out[f.name] = a | b if how == OR else (maximum(a, b) if how == MAX
                                                   else a + b)
        return StepInfo(**out)

    @classmethod
    def zeros(cls, dim: int, capacity: int, dtype=None) -> StepInfo:
        """An empty info to accumulate into."""
        dtype = dtype or jnp.result_type(float)
        i32 = jnp.zeros((), jnp.int32)
        real = {"merges_soft", "max_overlap"}
        out = {f.name: (jnp.zeros((), dtype) if f.name in real else i32)
               for f in dataclasses.fields(cls)}
        out["wall_impulse"] = jnp.zeros((dim,), dtype)
        out["cohesive_impulse"] = jnp.zeros((capacity,), dtype)
        return cls(**out)


def _start(config: Config, path, params: Params, state: ParticleState):
    """Bodies at the step start: fluid coefficients, resting-speed scale, draws."""
    alive = state.alive
    x0 = state.position
    lam, acc = fluid.coefficients(config, params, x0, state.velocity, state.radius,
                                  state.mass, state.time)
    v0, lam, acc, press = flight_mod.started(alive, state.velocity, lam, acc)
    b = flight_mod.Bodies(
        x=x0, v=v0, w=state.spin, tp=jnp.zeros_like(state.radius), lam=lam, acc=acc,
        radius=state.radius, mass=state.mass, alive=alive, n_primary=state.n_primary,
        v_rest=config.rest_factor * config.dt * press,
    )
    u = fluid.fluid_velocity(config, params, x0, state.time) if config.brownian else None
    return path.start(params, b, state.key, u)


def make_counts(config: Config):
    """``counts(params, state, nbrs) -> (candidates, touching)``: the pair counts the
    step's two buffers need for ``state`` (the broad phase and the end-of-step
    touching test alone, evaluated at the step start; used to size the buffers)."""
    path = flight_mod.resolve(config)
    n_all = max(config.capacity * (config.capacity - 1) // 2, 1)

    def counts(params: Params, state: ParticleState, nbrs: Neighbors):
        b, _, _ = _start(config, path, params, state)
        travel = broad.reach(path, b, config.dt)
        nbrs = nbrs.update(state.position, broad.list_reach(b.radius, b.alive, travel))
        cand = broad.candidates(nbrs.idx, b.x, b.radius, b.alive, travel,
                                max(config.pairs, min(n_all, nbrs.idx.shape[1] + 1)))
        touch = broad.touching(cand, b.x, b.radius, b.alive, lambda c: resting.end_slack(
            b.radius, b.v_rest, c, config.overlap_tolerance, config.dt), cand.size)
        return cand.count, touch.count

    return counts


def make_step(config: Config):
    """Build the pure step for ``config`` (jit it, vmap it, differentiate through it).

    Returns:
      ``step(params, state, nbrs) -> (state, nbrs, info)``.
    """
    dt = config.dt
    box = jnp.asarray(config.box)
    law = cohesion.resolve(config)
    wall_law = law if getattr(config, "wall_cohesion", False) else None
    path = flight_mod.resolve(config)
    tol = config.overlap_tolerance
    sweeps = config.projection_iterations

    def step(params: Params, state: ParticleState, nbrs: Neighbors):
        with jax.named_scope("start"):
            b, key, bridge_key = _start(config, path, params, state)
            bx = box.astype(b.x.dtype)

        # Broad phase: candidate pairs that can touch within the step (one pass),
        # from a list rebuilt only when it may miss one of them.
        with jax.named_scope("list"):
            travel = broad.reach(path, b, dt)
            nbrs = nbrs.update(state.position, broad.list_reach(b.radius, b.alive, travel))
        with jax.named_scope("candidates"):
            cand = broad.candidates(nbrs.idx, b.x, b.radius, b.alive, travel, config.pairs)
            ub = (None if bridge_key is None else
                  jax.random.uniform(bridge_key, (config.pairs,), b.x.dtype))

        # Resting contacts at the step start (touching pairs only).
        with jax.named_scope("support"):
            start_set = broad.touching(
                cand, b.x, b.radius, b.alive,
                lambda c: 2.0 * jnp.maximum(tol, 1e-9) * (b.radius[c.i] + b.radius[c.j]),
                config.contacts)
            a_scale = b.v_rest / (config.rest_factor * dt) if config.rest_factor else \
                jnp.zeros_like(b.v_rest)

            def support(sets, _, b, bx, a_scale):
                acc_s, j_wall_s, j_pair_s = resting.support(b, sets[0], tol, bx, dt,
                                                            sweeps, a_scale)
                return (acc_s, j_wall_s), [j_pair_s]

            (acc_s, j_wall_s), (j_pair_s,) = resting.on_used(support, [start_set], [], b,
                                                             bx, a_scale)
            b = b.replace(acc=acc_s)

        # Collision rounds (only contacts that touch at the step start can rest).
        with jax.named_scope("rounds"):
            near = resting.persisting(b.x, b.v, b.radius, b.alive, a_scale, cand, bx)
            tally = events.Tally.zeros(config.capacity, config.dim, b.x.dtype)
            b, tally = events.rounds(config, law, wall_law, params, path, b, cand, ub,
                                     state.time, near, tally)

        # Flight to the step end; projection, resting contacts and friction there.
        with jax.named_scope("flight"):
            xf, vf, outside = flight_mod.landed(b.alive, b.x, *path.finish(b), bx)
            end_set = broad.touching(
                cand, xf, b.radius, b.alive,
                lambda c: resting.end_slack(b.radius, b.v_rest, c, tol, dt),
                config.contacts)

        with jax.named_scope("settle"):
            def settle(sets, per_slot, params, b, xf, vf, j_wall_s, bx, a_scale):
                end_set, start_set = sets
                with jax.named_scope("project"):
                    xf, n_over, max_over = resting.project(xf, b.radius, b.mass, b.alive,
                                                           end_set, tol, bx, sweeps)
                with jax.named_scope("rest"):
                    vf, j_wall_r, j_pair_r = resting.rest(
                        xf, vf, b.radius, b.mass, b.alive, b.v_rest, end_set, tol, bx, dt,
                        sweeps, a_scale)
                j_wall = j_wall_s * dt + j_wall_r
                with jax.named_scope("friction"):
                    vf, wf, j_fric = resting.friction(
                        params, xf, vf, b.w, b.radius, b.mass, b.alive, j_wall,
                        ((end_set, j_pair_r), (start_set, per_slot[0] * dt)))
                return (xf, vf, wf, n_over, max_over, j_wall, j_fric), []

            (xf, vf, wf, n_over, max_over, j_wall, j_fric), _ = resting.on_used(
                settle, [end_set, start_set], [j_pair_s], params, b, xf, vf, j_wall_s, bx,
                a_scale)

        status = jnp.zeros((), jnp.int32)
        status |= jnp.where(nbrs.did_overflow, int(Status.NEIGHBOR_OVERFLOW), 0)
        status |= jnp.where(cand.overflow, int(Status.PAIR_OVERFLOW), 0)
        status |= jnp.where(start_set.overflow | end_set.overflow,
                            int(Status.CONTACT_OVERFLOW), 0)
        if not nbrs.all_pairs:
            r_max = jnp.max(jnp.where(b.alive, b.radius, 0.0))
            t_max = jnp.max(jnp.where(state.alive, travel, 0.0))
            status |= jnp.where(2.0 * r_max + 2.0 * t_max > nbrs.cutoff,
                                int(Status.CUTOFF_TOO_SMALL), 0)
        finite = jnp.all(jnp.isfinite(xf)) & jnp.all(jnp.isfinite(vf))
        status |= jnp.where(finite, 0, int(Status.NONFINITE))
        status |= jnp.where(outside, int(Status.OUTSIDE_BOX), 0)

        new_state = state.replace(
            position=xf, velocity=vf, spin=jnp.where(b.alive[:, None], wf, 0.0),
            radius=b.radius, mass=b.mass, alive=b.alive, n_primary=b.n_primary,
            time=state.time + dt, key=key,
        )
        info = StepInfo(
            status=status,
            pair_collisions=tally.pair_collisions,
            wall_collisions=tally.wall_collisions,
            pair_resting=tally.pair_resting,
            wall_resting=tally.wall_resting,
            merges=tally.merges,
            merges_soft=tally.merges_soft,
            wall_impulse=tally.wall_impulse + jnp.sum(j_wall, axis=0) + j_fric,
            cohesive_impulse=tally.cohesive,
            overlaps=n_over,
            max_overlap=max_over,
            candidates=cand.count,
            contacts=jnp.maximum(start_set.count, end_set.count),
        )
        return new_state, nbrs, info

    return step


def total_momentum(state: ParticleState):
    """Sum of m v over alive slots (N s)."""
    return jnp.sum(jnp.where(state.alive[:, None], state.mass[:, None] *
                             state.velocity, 0.0), axis=0)


def kinetic_energy(state: ParticleState):
    """Translational plus rotational kinetic energy of alive slots (J)."""
    m = jnp.where(state.alive, state.mass, 0.0)
    trans = 0.5 * jnp.sum(m * jnp.sum(state.velocity**2, axis=-1))
    inert = contact.inertia(m, state.radius)
    rot = 0.5 * jnp.sum(inert * jnp.sum(state.spin**2, axis=-1))
    return trans + rot


def angular_momentum(state: ParticleState, origin=None):
    """Total angular momentum about ``origin`` (z-scalar in 2-D) of alive slots."""
    origin = jnp.zeros(state.position.shape[-1]) if origin is None else origin
    m = jnp.where(state.alive, state.mass, 0.0)
    rel = state.position - origin
    p = m[:, None] * state.velocity
    orb = contact.cross_nj(rel, p)
    spin = contact.inertia(m, state.radius)[:, None] * state.spin
    return jnp.sum(orb + spin, axis=0)


"""Collision rounds: find events, schedule them, respond, update the bodies.

One round (:func:`collision_round`): every body's earliest wall event and every
candidate pair's time of impact (:mod:`jaxcoh.toi`) on the in-step paths
(:mod:`jaxcoh.flight`); the events earliest for both bodies are accepted
(:mod:`jaxcoh.schedule`); their impulses (:mod:`jaxcoh.response`) are applied and the
bodies fly on from the time of impact. A body reads its new values from the one event
it is in (a gather per field; on pages, the page's accepted events write their bodies'
values); merge arithmetic runs only when a pair merges, and the
pair response only when a pair event was accepted. :func:`run_rounds` repeats rounds
and skips the rest once a round accepts nothing (nothing changed, so nothing new can
be found). :func:`rounds`, what the step calls, works on the pages of a large
candidate buffer that hold candidates (forwards only), so that its cost follows the
candidate count and not the buffer sized for a fast start.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from jaxcoh import broad, response, schedule, tangents, toi
from jaxcoh.flight import Bodies, take

INF = jnp.inf


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Tally:
    """Counters of a step's events (scalars, and the per-slot cohesive impulse)."""

    pair_collisions: jax.Array
    wall_collisions: jax.Array
    pair_resting: jax.Array
    wall_resting: jax.Array
    merges: jax.Array
    merges_soft: jax.Array
    wall_impulse: jax.Array
    cohesive: jax.Array

    @classmethod
    def zeros(cls, n: int, dim: int, dtype) -> Tally:
        i32 = jnp.zeros((), jnp.int32)
        return cls(pair_collisions=i32, wall_collisions=i32, pair_resting=i32,
                   wall_resting=i32, merges=i32, merges_soft=jnp.zeros((), dtype),
                   wall_impulse=jnp.zeros((dim,), dtype), cohesive=jnp.zeros((n,), dtype))

    def replace(self, **kw) -> Tally:
        return dataclasses.replace(self, **kw)


def _count(mask):
    return jnp.sum(mask, dtype=jnp.int32)


def _gather_update(owner, old, new_i, new_j):
    """Per slot: the value from its accepted event (row ``owner`` of
    concat(new_i, new_j)), or ``old`` when it has none."""
    rows = jnp.concatenate([new_i, new_j])
    has = owner >= 0
    picked = rows[jnp.maximum(owner, 0)]
    mask = has.reshape(has.shape + (1,) * (old.ndim - 1))
    return jnp.where(mask, picked, old)


def _scatter_update(pi, pj, acc, old, new_i, new_j):
    """:func:`_gather_update` as writes of the accepted events' rows alone (each
    body is in at most one accepted event): the same values, at a cost that
    follows the events, not the bodies."""
    n = old.shape[0]
    return (old.at[jnp.where(acc, pi, n)].set(new_i, mode="drop")
            .at[jnp.where(acc, pj, n)].set(new_j, mode="drop"))


def apply_pairs(config, law, params, path, b: Bodies, ri, rj, cand, t_pair, acc_pair,
                owner, t_abs, near_pair, tally: Tally):
    """Apply the accepted pair events; bodies fly on from their time of impact.

    ``ri``, ``rj``: the path rows of each candidate's two bodies (gathered once per
    round, for the time of impact and here). ``owner``: each body's row in
    concat(i side, j side) of its accepted event, or -1 (every body reads its
    values from it); None: the accepted events write their bodies' values
    (:func:`_scatter_update`: a page of events among many bodies).
    Returns (bodies, tally, each candidate's relaxed stick probability, 0 where
    not accepted: the caller adds its sum to ``merges_soft``)."""
    pi, pj = cand.i, cand.j
    t0 = jnp.maximum(ri["tp"], rj["tp"])
    t = jnp.where(acc_pair, t_pair, t0)
    xi, vi = path.at(ri, t - ri["tp"])
    xj, vj = path.at(rj, t - rj["tp"])
    mi, mj = b.mass[pi], b.mass[pj]
    rad_i, rad_j = b.radius[pi], b.radius[pj]
    wi, wj = b.w[pi], b.w[pj]
    out = response.pair(law, params, xi, vi, wi, mi, rad_i, ri["acc"], xj, vj, wj, mj,
                        rad_j, rj["acc"], b.v_rest[pi] + b.v_rest[pj], near_pair,
                        net_load=config.friction_load == "net")
    merge = acc_pair & out.stick & config.merge & law.merges
    # The heavier body's slot keeps the agglomerate (slot i on equal masses): its
    # centre moves least, so the neighbour list rarely needs a rebuild for it.
    keep_i = merge & (mi >= mj)
    keep_j = merge & ~(mi >= mj)
    lam_i, lam_j = ri["lam"], rj["lam"]
    new = dict(x=(xi, xj), v=(out.vi, out.vj), w=(out.wi, out.wj), acc=(out.ai, out.aj),
               lam=(lam_i, lam_j), radius=(rad_i, rad_j), mass=(mi, mj), tp=(t, t))

    def with_merges(new):
        mg, lam_m, acc_m = response.merged(config, params, xi, vi, wi, mi, rad_i, xj, vj,
                                           wj, mj, rad_j, t_abs + t)

        def rows(merged, a_i, a_j, dead=None):
            """(i row, j row): the merged body in the kept slot, ``dead`` (or the
            body's own value) in the other."""
            ki = keep_i.reshape(keep_i.shape + (1,) * (merged.ndim - 1))
            kj = keep_j.reshape(ki.shape)
            out_i = a_i if dead is None else jnp.where(kj, dead, a_i)
            out_j = a_j if dead is None else jnp.where(ki, dead, a_j)
            return jnp.where(ki, merged, out_i), jnp.where(kj, merged, out_j)

        new = dict(new)
        new["x"] = rows(mg.position, xi, xj)
        new["v"] = rows(mg.velocity, out.vi, out.vj, 0.0)
        new["w"] = rows(mg.spin, out.wi, out.wj, 0.0)
        new["acc"] = rows(acc_m, out.ai, out.aj, 0.0)
        new["lam"] = rows(lam_m, lam_i, lam_j, 0.0)
        new["radius"] = rows(mg.radius, rad_i, rad_j)
        new["mass"] = rows(mg.mass, mi, mj)
        return new

    if config.merge and law.merges:
        new = jax.lax.cond(jnp.any(merge), with_merges, lambda new: new, new)
    update = (functools.partial(_gather_update, owner) if owner is not None else
              functools.partial(_scatter_update, pi, pj, acc_pair))
    upd = {k: update(getattr(b, k), *v) for k, v in new.items()}
    n_i, n_j = b.n_primary[pi], b.n_primary[pj]
    n_prim = update(b.n_primary,
                    jnp.where(keep_i, n_i + n_j, jnp.where(keep_j, 0, n_i)),
                    jnp.where(keep_j, n_i + n_j, jnp.where(keep_i, 0, n_j)))
    j_c = jnp.where(acc_pair, out.j_c, 0.0)
    # Like every other field, the events' rows (no extra pass over every body, which
    # a page of events among many bodies would pay once per page).
    alive = update(b.alive, b.alive[pi] & ~keep_j, b.alive[pj] & ~keep_i)
    cohesive = update(tally.cohesive, tally.cohesive[pi] + j_c, tally.cohesive[pj] + j_c)
    b = b.replace(alive=alive, n_primary=n_prim, **upd)
    tally = tally.replace(
        pair_collisions=tally.pair_collisions + _count(acc_pair),
        pair_resting=tally.pair_resting + _count(acc_pair & out.resting),
        merges=tally.merges + _count(merge),
        cohesive=cohesive,
    )
    return b, tally, jnp.where(acc_pair, out.soft, 0.0)


def apply_walls(config, wall_law, params, path, b: Bodies, rows, t_wall, which, accept,
                near_wall, last, tally: Tally):
    """Apply the accepted wall events; bodies fly on from their time of impact.

    In the ``last`` round a slow impact (below the resting-speed scale) is made
    plastic as a resting contact would be: no round is left for its next bounce,
    which would otherwise carry the body through the wall by the step end. It still
    counts as an impact; more rounds (``Config.wall_rounds``) resolve its series.
    """
    dim = b.x.shape[-1]
    normal = response.wall_normal(which, dim, b.x.dtype)
    t = jnp.where(accept, t_wall, b.tp)
    pos, vel = path.at(rows, jnp.maximum(t - b.tp, 0.0))
    near = jnp.take_along_axis(near_wall, which[:, None], axis=-1)[:, 0]
    j, new_v, new_w, new_acc, resting, j_c = response.wall(
        wall_law, params, normal, vel, b.w, b.mass, b.radius, b.acc, b.v_rest,
        near | last, config.dt - t)
    j = jnp.where(accept[:, None], j, 0.0)
    a = accept[:, None]
    b = b.replace(x=jnp.where(a, pos, b.x), v=jnp.where(a, new_v, b.v),
                  w=jnp.where(a, new_w, b.w), tp=jnp.where(accept, t, b.tp),
                  acc=jnp.where(a, new_acc, b.acc))
    tally = tally.replace(
        wall_collisions=tally.wall_collisions + _count(accept),
        # A bounce series collapsed at once (it ends within the step) is an impact,
        # not a resting contact: only persisting contacts count as resting.
        wall_resting=tally.wall_resting + _count(accept & resting & near),
        wall_impulse=tally.wall_impulse + jnp.sum(j, axis=0),
        cohesive=tally.cohesive + jnp.where(accept, j_c, 0.0),
    )
    return b, tally


#: The fields of :class:`Bodies` that :func:`apply_walls` writes, and those it reads.
_WALL_WRITES = ("x", "v", "w", "tp", "acc")
_WALL_READS = _WALL_WRITES + ("radius", "mass", "v_rest")


def _paged_walls(config, wall_law, params, path, b: Bodies, rows, t_wall, which, accept,
                 near_wall, last, tally: Tally, page: int, known=None):
    """:func:`apply_walls` on the accepted wall events alone while at most ``page``
    bodies have one (gathered, responded to, scattered back); otherwise on every
    body. The bodies without an event are left as they are either way. ``known``:
    the set the round's wall times were computed for (:func:`wall_times_of`); while
    it fits the page, it holds every accepted event and is read instead of
    compacting ``accept`` (its first entry of a body only)."""
    n = b.x.shape[0]
    slot = jnp.arange(page)

    def listed(_):
        sel, count = broad.first_true(accept, page)
        return sel, slot < count, count <= page

    def carried(_):
        sel, count = known
        on = slot < count
        again = jnp.any((sel[:, None] == sel[None, :]) & (slot[None, :] < slot[:, None])
                        & on[None, :], axis=1)
        return sel, on & ~again & accept[sel], jnp.asarray(True)

    if known is None:
        sel, valid, fits = listed(None)
    else:
        sel, valid, fits = jax.lax.cond(known[1] <= page, carried, listed, None)

    def few(args):
        b, tally = args
        sub = b.replace(**{k: getattr(b, k)[sel] for k in _WALL_READS})
        sub_tally = tally.replace(cohesive=jnp.zeros((page,), tally.cohesive.dtype))
        sub, sub_tally = apply_walls(config, wall_law, params, path, sub, take(rows, sel),
                                     t_wall[sel], which[sel], accept[sel] & valid,
                                     near_wall[sel], last, sub_tally)
        to = jnp.where(valid, sel, n)
        b = b.replace(**{k: getattr(b, k).at[to].set(getattr(sub, k), mode="drop")
                         for k in _WALL_WRITES})
        return b, sub_tally.replace(
            cohesive=tally.cohesive.at[to].add(sub_tally.cohesive, mode="drop"))

    def every(args):
        b, tally = args
        return apply_walls(config, wall_law, params, path, b, rows, t_wall, which,
                           accept, near_wall, last, tally)

    return jax.lax.cond(fits, few, every, (b, tally))


def pair_times(config, path, b: Bodies, ri, rj, cand, ub):
    """Absolute in-step time of impact of each candidate pair (inf for none), from
    the path rows ``ri``, ``rj`` of its two bodies."""
    dt = config.dt
    pi, pj = cand.i, cand.j
    t0, d0, d1, d2 = toi.relative_path(ri, rj)
    reach = b.radius[pi] + b.radius[pj]
    smax = dt - t0
    s = toi.pair_toi(d0, d1, d2, reach, smax, b.v_rest[pi] + b.v_rest[pj], dt)
    s_bridge = path.bridge(b, cand, d0, d1, d2, reach, smax, ub)
    if s_bridge is not None:
        separated = jnp.sum(d0 * d0, axis=-1) > reach * reach
        s = jnp.where(separated & ~jnp.isfinite(s), s_bridge, s)
    ok = cand.valid & b.alive[pi] & b.alive[pj]
    return jnp.where(ok, t0 + s, INF)


def _paged_pairs(config, law, params, path, b: Bodies, rows, t_wall, cand, ub, t_abs,
                 near_pair, tally: Tally, page: int, moved_m=None):
    """The pair part of a round on the candidate buffer's pages of ``page`` slots
    that hold candidates (a loop up to the count; forwards only): the times of
    impact page by page, the schedule on the whole buffer (the pages beyond the
    count hold no candidate: inf), then the response on the accepted events alone,
    compacted into pages of :data:`EVENT_PAGE` (each writes its events' rows of the
    bodies and tallies alone, never a pass over every body). Every body is in at
    most one accepted event, so a page changes only bodies no other page changes,
    and the results are the whole buffer's. ``moved_m``: also the bodies of the
    first ``moved_m`` accepted events (i sides, then j sides; :func:`wall_set`)."""
    n = b.x.shape[0]
    size = cand.size
    used = (jnp.minimum(cand.count, size) + page - 1) // page

    def sl(a, p):
        # The last page of a buffer that is not a whole number of pages starts
        # earlier (lax.dynamic_slice clamps its start into the buffer): it overlaps
        # the page before it, whose times it computes again, the same.
        return jax.lax.dynamic_slice_in_dim(a, p * page, page)

    def pairs_of(p):
        return broad.Pairs(i=sl(cand.i, p), j=sl(cand.j, p), valid=sl(cand.valid, p),
                           count=cand.count)

    def times(carry):
        p, t_all = carry
        c = pairs_of(p)
        t = pair_times(config, path, b, take(rows, c.i), take(rows, c.j), c,
                       None if ub is None else sl(ub, p))
        return p + 1, jax.lax.dynamic_update_slice_in_dim(t_all, t, p * page, 0)

    t0 = jnp.full((size,), INF, b.x.dtype)
    _, t_pair = jax.lax.while_loop(lambda c: c[0] < used, times, (jnp.int32(0), t0))

    def schedule_on(k: int):
        """The schedule on the first ``k`` slots (the slots past them hold no
        event: inf), as on the whole buffer: the accepted events and each body's
        row in the whole buffer's concat(i side, j side)."""
        def on(_):
            pi, pj = cand.i[:k], cand.j[:k]
            acc, pmin = schedule.accept(n, pi, pj, t_pair[:k], t_wall)
            own = schedule.owners(n, pi, pj, acc)
            own = jnp.where(own >= k, own - k + size, own)
            return jnp.concatenate([acc, jnp.zeros((size - k,), bool)]), pmin, own
        return on

    # A settled run's candidates fit in the first page: its scatters then cost an
    # eighth (the settled demo: ~20 % of the rounds' time).
    acc_pair, pmin, owner = jax.lax.cond(used <= 1, schedule_on(page),
                                         schedule_on(size), None)
    n_pair = _count(acc_pair)

    # The accepted events are far fewer than the candidates (the reference case at
    # N = 3e4: ~150 merges and collisions a step among 7500-slot pages): they are
    # responded to in pages of their own size.
    epage = min(page, EVENT_PAGE)
    local = jnp.arange(epage, dtype=jnp.int32)

    def apply_page(running, carry):
        p, b, tally, soft_all, moved = carry
        q = p * epage + local
        rows_k = jnp.minimum(broad.search(running, q + 1), size - 1)
        acc = q < n_pair
        c = broad.Pairs(i=cand.i[rows_k], j=cand.j[rows_k], valid=acc, count=n_pair)
        b, tally, soft = apply_pairs(config, law, params, path, b, take(rows, c.i),
                                     take(rows, c.j), c, t_pair[rows_k], acc, None,
                                     t_abs, near_pair[rows_k], tally)
        soft_all = soft_all.at[jnp.where(acc, rows_k, size)].set(soft, mode="drop")
        if moved_m is not None:  # the first moved_m events' bodies (wall_set)
            to = jnp.where(acc & (q < moved_m), q, 2 * moved_m)
            moved = moved.at[to].set(c.i, mode="drop").at[to + moved_m].set(
                c.j, mode="drop")
        return p + 1, b, tally, soft_all, moved

    def pairs_on(args):
        b, tally = args
        # The accepted events, compacted page by page (the q-th accepted candidate
        # is the first with a running count of q): the response runs on them alone.
        running = broad.running_count(acc_pair)
        _, b, tally, soft, moved = jax.lax.while_loop(
            lambda c: c[0] * epage < n_pair, functools.partial(apply_page, running),
            (jnp.int32(0), b, tally, jnp.zeros((size,), b.x.dtype), no_moved))
        return b, tally.replace(merges_soft=tally.merges_soft + jnp.sum(soft)), moved

    no_moved = _no_moved(moved_m)

    def none_on(args):
        return (*args, no_moved)

    b, tally, moved = jax.lax.cond(n_pair > 0, pairs_on, none_on, (b, tally))
    return b, tally, pmin, owner, n_pair, moved


def _no_moved(m):
    """:func:`wall_set`'s bodies of a round without pair events (None: no set)."""
    return None if m is None else jnp.zeros((2 * m,), jnp.int32)


#: The accepted pair events of a paged round are responded to in pages of at most
#: this many (:func:`_paged_pairs`).
EVENT_PAGE = 256


def may_reach_wall(x, u, alpha, radius, tp, alive, box, dt):
    """Per body: whether its path to the step end can reach a wall (the test of
    :func:`wall_times`). A body whose gap to every wall exceeds twice its largest
    travel on its current parabola, |u| s + |alpha| s^2 / 2 with s = dt - tp, has no
    root of that gap in the step, round-off included (the root would lie past 1.4
    times the step), so :func:`jaxcoh.toi.wall_toi` gives it no event. The rounds
    recompute this from each body's current path, after every event."""
    s = (dt - tp)[:, None]
    travel = jnp.abs(u) * s + 0.5 * jnp.abs(alpha) * (s * s)
    gap = jnp.minimum(x - radius[:, None], box - radius[:, None] - x)
    return alive & jnp.any(gap <= 2.0 * travel, axis=-1)


def wall_times(b: Bodies, rows, box, dt, page=None):
    """Every body's earliest wall event (:func:`jaxcoh.toi.wall_toi`): absolute time
    and wall index (:func:`wall_times_of` without a known set)."""
    if page is None:
        return wall_times_of(b, rows, box, dt)
    return wall_times_of(b, rows, box, dt, page)[0]


def wall_times_of(b: Bodies, rows, box, dt, page=None, known=None):
    """Every body's earliest wall event (:func:`jaxcoh.toi.wall_toi`): absolute time
    and wall index; with ``page``, also the bodies it was computed for (below).

    With ``page`` (a step that is not differentiated, many bodies): while at most
    ``page`` bodies can reach a wall (:func:`may_reach_wall`), the times of impact are
    computed for those alone and the others get none (inf, wall 0), as
    ``wall_toi`` gives them; otherwise for every body. A gas in a large box has a
    few such bodies among thousands. ``known``: (indices, count) of a set of bodies
    that holds every body that can reach a wall (:func:`wall_set`; entries may
    repeat); while its count is at most ``page``, the times are computed for it
    instead of testing every body again. Returns (time, wall) and, with ``page``,
    (indices, count) of the bodies computed for (count > ``page``: every body)."""
    def every(_):
        return toi.wall_toi(b.x, rows["u"], rows["alpha"], b.radius, b.tp, b.alive,
                            b.v_rest, box, dt)

    if page is None:
        return every(None)
    n = b.x.shape[0]

    def fresh(_):
        reach = may_reach_wall(b.x, rows["u"], rows["alpha"], b.radius, b.tp, b.alive,
                               box, dt)
        return broad.first_true(reach, page)

    if known is None:
        sel, count = fresh(None)
    else:
        sel, count = jax.lax.cond(known[1] <= page, lambda _: known, fresh, None)

    def few(_):
        valid = jnp.arange(page) < count
        t, which = toi.wall_toi(b.x[sel], rows["u"][sel], rows["alpha"][sel],
                                b.radius[sel], b.tp[sel], b.alive[sel] & valid,
                                b.v_rest[sel], box, dt)
        to = jnp.where(valid, sel, n)
        return (jnp.full((n,), INF, t.dtype).at[to].set(t, mode="drop"),
                jnp.zeros((n,), which.dtype).at[to].set(which, mode="drop"))

    return jax.lax.cond(count <= page, few, every, None), (sel, count)


def wall_set(known, moved, n_moved, page: int):
    """The set of :func:`wall_times_of` for the next round: ``known`` (indices, count)
    and the bodies of this round's accepted pair events, ``moved`` (their i sides,
    then their j sides, ``m`` each; ``n_moved`` events). A body no event moved keeps
    its path, so whether it can reach a wall is unchanged; a wall event moves a body
    of the set alone. Entries past ``page`` are dropped: the count then exceeds
    ``page`` and the next round tests every body again (``m`` >= ``page`` / 2, so
    events that did not fit always make it exceed)."""
    sel, count = known
    m = moved.shape[0] // 2
    q = jnp.arange(m, dtype=jnp.int32)
    to = jnp.concatenate([count + q, count + n_moved + q])
    ok = jnp.concatenate([q < n_moved, q < n_moved])
    sel = sel.at[jnp.where(ok, to, page)].set(moved, mode="drop")
    return sel, count + 2 * n_moved


def _moved_half(page: int) -> int:
    """How many accepted pair events' bodies :func:`wall_set` is handed."""
    return (page + 1) // 2


#: The rounds of a step that is not differentiated compute wall times of impact for
#: the bodies that can reach a wall alone (:func:`wall_times`) from this many bodies,
WALL_FROM = 1024
#: ... while at most this many of them can.
WALL_PAGE = 128


def collision_round(config, law, wall_law, params, path, b: Bodies, cand, ub, t_abs,
                    near, tally: Tally, with_pairs: bool, last=False, page=None,
                    wall_page=None, known=None):
    """One round; returns (bodies, tally, number of accepted events) and, with
    ``wall_page``, the set of bodies that can reach a wall in the next round
    (:func:`wall_set`).

    ``near`` is (pairs, walls) in contact at the step start
    (:func:`jaxcoh.resting.persisting`): only those contacts can be resting.
    ``last``: this is the step's last round (:func:`apply_walls`). ``page``: work on
    the candidate buffer in pages of that many slots, up to the count
    (:func:`_paged_pairs`; not differentiable), or on the whole buffer (None).
    ``wall_page``: the wall times of impact on the bodies that can reach a wall
    (:func:`wall_times`; not differentiable), or on every body (None); ``known``:
    the set of those bodies the round before handed on (None: test every body).
    """
    n = b.x.shape[0]
    dt = config.dt
    box = jnp.asarray(config.box, b.x.dtype)
    rows = path.rows(b)
    m = None if wall_page is None else _moved_half(wall_page)
    if wall_page is None:
        t_wall, which = wall_times(b, rows, box, dt)
    else:
        (t_wall, which), known = wall_times_of(b, rows, box, dt, wall_page, known)

    def pairs_round(args):
        b, tally = args
        if page:
            return _paged_pairs(config, law, params, path, b, rows, t_wall, cand, ub,
                                t_abs, near[0], tally, page, m)
        pi, pj = cand.i, cand.j
        ri, rj = take(rows, pi), take(rows, pj)
        t_pair = pair_times(config, path, b, ri, rj, cand, ub)
        acc_pair, pmin = schedule.accept(n, pi, pj, t_pair, t_wall)
        owner = schedule.owners(n, pi, pj, acc_pair)
        n_pair = _count(acc_pair)

        def pairs_on(args):
            b, tally = args
            b, tally, soft = apply_pairs(config, law, params, path, b, ri, rj, cand,
                                         t_pair, acc_pair, owner, t_abs, near[0], tally)
            return b, tally.replace(merges_soft=tally.merges_soft + jnp.sum(soft))

        b, tally = jax.lax.cond(n_pair > 0, pairs_on, lambda args: args, (b, tally))
        moved = None
        if m is not None:
            sel, _ = broad.first_true(acc_pair, m)
            moved = jnp.concatenate([pi[sel], pj[sel]])
        return b, tally, pmin, owner, n_pair, moved

    def walls_only(args):
        b, tally = args
        return (b, tally, jnp.full((n,), INF, b.x.dtype), jnp.full((n,), -1, jnp.int32),
                jnp.zeros((), jnp.int32), _no_moved(m))

    if isinstance(with_pairs, bool):
        b, tally, pmin, owner, n_pair, moved = (
            pairs_round if with_pairs else walls_only)((b, tally))
    else:  # traced: one loop body serves both kinds of round (run_rounds)
        b, tally, pmin, owner, n_pair, moved = jax.lax.cond(with_pairs, pairs_round,
                                                            walls_only, (b, tally))
    acc_wall = schedule.accept_walls(t_wall, pmin, owner)
    n_wall = _count(acc_wall)

    def walls_on(args):
        b, tally = args
        if wall_page is None:
            return apply_walls(config, wall_law, params, path, b, rows, t_wall, which,
                               acc_wall, near[1], last, tally)
        return _paged_walls(config, wall_law, params, path, b, rows, t_wall, which,
                            acc_wall, near[1], last, tally, wall_page, known)

    b, tally = jax.lax.cond(n_wall > 0, walls_on, lambda args: args, (b, tally))
    if wall_page is None:
        return b, tally, n_pair + n_wall
    return b, tally, n_pair + n_wall, wall_set(known, moved, n_pair, wall_page)


def run_rounds(config, law, wall_law, params, path, b: Bodies, cand, ub, t_abs, near,
               tally: Tally, page=None, early=False, wall_page=None):
    """``config.n_rounds`` pair-and-wall rounds, then ``config.wall_rounds`` wall-only
    rounds, in one loop whose body is compiled once (the kind of round is a
    conditional on the round's index). Once a round accepts nothing, the remaining
    rounds are skipped (a ``lax.cond``: under ``vmap`` both branches run, which is
    still correct): a quiet round had no event left to accept, pair or wall (the
    schedule always accepts the earliest), so no later round, of either kind, would
    find one. The very last round makes slow wall impacts plastic
    (:func:`apply_walls`). ``early``: the loop stops at the first quiet round
    (:func:`jaxcoh.tangents.until`; not differentiable in reverse mode), instead of
    skipping the remaining rounds one conditional at a time.

    ``page``, ``wall_page``: see :func:`collision_round`."""
    n_pair_rounds, count = config.n_rounds, config.n_rounds + config.wall_rounds
    if count == 1:  # one round: nothing to skip, so no loop and no conditional
        b, tally = collision_round(config, law, wall_law, params, path, b, cand, ub,
                                   t_abs, near, tally, True, True, page, wall_page)[:2]
        return b, tally

    # Each round is rematerialised in the reverse pass (tangents.remat_in_reverse;
    # a program that is not differentiated is the round's own): the loop then
    # keeps a round's inputs per iteration, not every intermediate of its time of
    # impact, schedule and response (for a ``cond``, the union of both branches',
    # zeros where the round was skipped). Side by side (gradient.py's 100-body
    # gas, 300 steps, float64): gradient 0.549 -> 0.277 s, its compile
    # 24.7 -> 19.7 s, the forward unchanged (0.048 s).
    # Both kinds of round in one body, compiled once forwards and backwards (the
    # kind is a conditional on the round's index): side by side (compile.py, two
    # runs each) the default step's compile 3.0 -> 2.6 s, its gradient's through a
    # rollout 14.7-16.7 -> 13.2-13.7 s; the step's results are bit-identical (the
    # demo, 300 steps, float64) and its cost unchanged (throughput.py, 2-D).
    static = None if config.wall_rounds else True  # None: both kinds (n_rounds >= 1)

    # With ``wall_page``, the set of bodies that can reach a wall is carried from
    # round to round (wall_set): a round tests every body only when the set the
    # round before handed on has outgrown the page (the first round: always).
    @tangents.remat_in_reverse
    def one_round(b, tally, params, cand, ub, t_abs, near, pairs, last, known):
        out = collision_round(config, law, wall_law, params, path, b, cand, ub, t_abs,
                              near, tally, pairs if static is None else static, last,
                              page, wall_page, known)
        return out[0], out[1], out[2] == 0, out[3:]

    def body(i, carry):
        b, tally, _, known = carry
        known = known[0] if known else None
        return one_round(b, tally, params, cand, ub, t_abs, near, i < n_pair_rounds,
                         i == count - 1, known)

    # Event times and the tallies depend on what the paths do, and every carry is
    # batched where the bodies or parameters are (jaxcoh.tangents: one trace, one
    # batching of the round).
    tp, tally = tangents.instantiate((b.tp, tally), (b.x, b.v))
    known = () if wall_page is None else (
        (jnp.zeros((wall_page,), jnp.int32), jnp.int32(wall_page + 1)),)
    carry = tangents.batch_like((b.replace(tp=tp), tally, jnp.asarray(False), known),
                                (b.x, b.v, params))
    b, tally, _, _ = tangents.until(count, body, carry, lambda c: ~c[2], early)
    return b, tally


#: A candidate buffer of at least this many slots is worked on in pages of an
#: eighth of it, up to the count, by a step that is not differentiated
#: (:func:`rounds`).
PAGE_FROM = 1024


def page_size(size: int):
    """The page of a ``size``-slot candidate buffer's rounds, or None (no pages)."""
    return -(-size // 8) if size >= PAGE_FROM else None


def rounds(config, law, wall_law, params, path, b: Bodies, cand, ub, t_abs, near,
           tally: Tally):
    """:func:`run_rounds` whose pair work follows the candidate count, not the buffer.

    A program that is not differentiated ends the loop of rounds at the first quiet
    one and runs the pair part of each round on the pages of the candidate buffer
    that hold candidates (:func:`page_size`; the set is compacted, so those are the
    first pages), with the same events as on the whole buffer; differentiated, the
    rounds run on the whole buffer, the remaining ones skipped by conditionals
    (:func:`jaxcoh.tangents.forward_only`), so a gradient holds one derivative of
    the rounds, as without pages."""
    args = (b, tally, params, cand, ub, t_abs, near)
    page = page_size(cand.size)

    def whole(b, tally, params, cand, ub, t_abs, near):
        return run_rounds(config, law, wall_law, params, path, b, cand, ub, t_abs, near,
                          tally)

    wall_page = WALL_PAGE if b.x.shape[0] >= WALL_FROM else None

    def fast(b, tally, params, cand, ub, t_abs, near):
        return run_rounds(config, law, wall_law, params, path, b, cand, ub, t_abs, near,
                          tally, page, early=True, wall_page=wall_page)

    return tangents.forward_only(fast, whole)(*args)

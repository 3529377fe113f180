"""Resting contacts, friction at rest and the overlap projection (docs/physics.md 7).

These solvers run on the compacted set of pairs that actually touch
(:func:`jaxcoh.broad.touching`), never on every candidate, and on the walls (per
body). A stack or a pile is held by them:

* :func:`support` -- at the step start, touching bodies that approach slower than
  the resting-speed scale carry the part of their acceleration a - lam v that would
  push them into each other or into a wall (contact forces);
* :func:`project` -- at the step end, residual overlaps beyond
  ``Config.overlap_tolerance`` are removed by a mass-weighted, momentum-free
  projection; walls are immovable, so a centre is put at least r from every wall;
* :func:`rest` -- slow approaches at the step end are stopped (plastic);
* :func:`friction` -- Coulomb friction at the resting contacts, bounded by f times
  the normal impulse they carried over the step.

Each is a few Jacobi sweeps (``Config.projection_iterations``); a body held by a
wall, or by a held body, counts as immovable for its other contacts, so a stack of k
bodies settles in k sweeps. Sweeps stop early once nothing is left to do.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxcoh import broad, contact, fluid, tangents

#: Contacts within this fraction of r_i + r_j (of r at a wall) count as touching for
#: the resting decision: only a contact that persists from the step start (or one the
#: end-of-step rest stops, which persists into the next step) can be resting.
CONTACT_GAP = 0.01


#: Each sweep is rematerialised in the reverse pass (``jax.checkpoint``): the loop
#: keeps a sweep's inputs per iteration, not every intermediate of both branches of
#: its ``cond``, and the reverse pass recomputes only the sweeps that ran. Side by
#: side (``gradient.py``'s 100-body gas, 300 steps, float64): the gradient's compile
#: 26.7 -> 23.9 s, its run time unchanged (0.535 -> 0.531 s). A bare checkpoint
#: leaves the forward program as it is here (unlike the collision rounds, which need
#: jaxcoh.tangents.remat_in_reverse): a sweep changes every value it returns, so there
#: is no passed-through output for it to hide, and it closes over its pairs' data.
_remat = jax.checkpoint


def _dot(a, b):
    return jnp.sum(a * b, axis=-1)


def on_used(fn, sets, per_slot, *args):
    """``fn(sets, per_slot, *args) -> (out, slot_out)`` on the used part of the sets.

    ``sets`` are touching sets of one size (compacted: their pairs fill the first
    ``count`` slots), ``per_slot`` arrays with one entry per slot of them, and
    ``slot_out`` ``fn``'s arrays of one entry per slot, 0 at an empty slot. A
    program that is not differentiated runs ``fn`` on the sets' first
    :func:`jaxcoh.broad.prefixes` that every count fits in (a ``lax.switch``; a
    sixteenth or a half of a buffer of 1024 slots or more), and pads ``slot_out``
    back with zeros: the same values at a fraction of the cost of the pair
    arithmetic. Differentiated, ``fn`` runs on the whole sets
    (:func:`jaxcoh.tangents.forward_only`), so a gradient holds one derivative.
    """
    size = sets[0].size
    sizes = broad.prefixes(size)
    if not sizes:
        return fn(sets, per_slot, *args)

    def on(k):
        def cut(sets, per_slot, *args):
            out, slot_out = fn([s.head(k) for s in sets], [a[:k] for a in per_slot],
                               *args)
            return out, [jnp.pad(a, (0, size - k)) for a in slot_out]
        return cut

    def fast(sets, per_slot, *args):
        most = jnp.max(jnp.stack([s.count for s in sets]))
        return jax.lax.switch(broad.prefix_index(most, sizes),
                              [on(k) for k in sizes] + [fn], sets, per_slot, *args)

    return tangents.forward_only(fast, fn)(sets, per_slot, *args)


def persisting(x, v, radius, alive, a_scale, pairs, box):
    """Contacts at the step start that can be resting: (pairs (k,), walls (n, 2 dim),
    indexed ``2 axis + side`` as :func:`jaxcoh.toi.wall_toi`).

    A contact persists when its gap is within :data:`CONTACT_GAP` of r_i + r_j (of r
    at a wall), G, and its normal speed is below :func:`band_speed` sqrt(2 a G), the
    speed that carries a body across that band against the acceleration scale
    ``a_scale`` (per body, m/s^2; a pair adds its two): a body leaving a wall at the
    step start and coming back within the step, or arriving at it fast, is an
    impact, not a resting contact, whatever dt is.
    """
    pi, pj = pairs.i, pairs.j
    reach = radius[pi] + radius[pj]
    n, dist = _normals(x, pi, pj)
    v_sep = _dot(n, v[pj] - v[pi])
    band = CONTACT_GAP * reach
    near_pair = (pairs.valid & alive[pi] & alive[pj] & (dist - reach <= band)
                 & (jnp.abs(v_sep) <= band_speed(a_scale[pi] + a_scale[pj], reach)))
    r = radius[:, None]
    slow = jnp.abs(v) <= band_speed(a_scale, radius)[:, None]
    gap = CONTACT_GAP * r
    near_wall = jnp.stack([(x - r <= gap) & slow, (box - x - r <= gap) & slow], axis=-1)
    return near_pair, near_wall.reshape(x.shape[0], -1) & alive[:, None]


def band_speed(a_scale, length):
    """sqrt(2 a G), G = :data:`CONTACT_GAP` ``length``: the fastest normal speed of a
    contact that can be resting (it crosses the contact band under ``a_scale``)."""
    return jnp.sqrt(2.0 * a_scale * CONTACT_GAP * length)


def _slow_bounds(v_rest, a_scale, radius, pairs):
    """The speeds below which touching contacts count as resting: the resting-speed
    scale, and never above :func:`band_speed` ((pairs (k,), bodies (n,)))."""
    pi, pj = pairs.i, pairs.j
    pair = jnp.minimum(v_rest[pi] + v_rest[pj],
                       band_speed(a_scale[pi] + a_scale[pj], radius[pi] + radius[pj]))
    return pair, jnp.minimum(v_rest, band_speed(a_scale, radius))


def end_slack(radius, v_rest, pairs, tol, dt):
    """Per pair (m): the gap within which a pair enters the step-end touching set.

    The set must hold every pair that :func:`contacts` can count at the step end
    (gap <= max(2 tol, min(v_rest dt, :data:`CONTACT_GAP`) ...)) and the overlapping
    ones the projection separates; the extra :data:`CONTACT_GAP` (r_i + r_j) covers
    the projection's moves. The resting-speed term is capped as :func:`contacts`
    caps it: a large v_rest dt (dt well above the relaxation time, as at a start
    with fast bodies) would otherwise fill the set, and the buffer sized from it,
    with pairs far apart that no solver ever acts on.
    """
    reach = radius[pairs.i] + radius[pairs.j]
    return (jnp.maximum(2.0 * jnp.maximum(tol, 1e-9) * reach,
                        jnp.minimum((v_rest[pairs.i] + v_rest[pairs.j]) * dt,
                                    CONTACT_GAP * reach))
            + CONTACT_GAP * reach)


def _normals(x, pi, pj):
    d = x[pj] - x[pi]
    dist = contact.safe_norm(d)
    return d / jnp.where(dist > 0, dist, 1.0)[:, None], dist


def contacts(x, radius, alive, v_rest, pairs, tol, box, dt):
    """Touching pairs (normal, mask) and touching walls (lower, upper masks).

    Bodies touch when their gap is below the overlap tolerance or below the distance
    a body at the resting speed scale covers in one step, but never beyond
    :data:`CONTACT_GAP` (a body falling onto a wall from afar at a large dt is not
    resting on it, however slow it is against ``v_rest``).
    """
    pi, pj = pairs.i, pairs.j
    ok = pairs.valid & alive[pi] & alive[pj]
    tol = jnp.maximum(tol, 1e-9)
    r = radius[:, None]
    n, dist = _normals(x, pi, pj)
    reach = radius[pi] + radius[pj]
    slack = jnp.maximum(2.0 * tol * reach, jnp.minimum((v_rest[pi] + v_rest[pj]) * dt,
                                                       CONTACT_GAP * reach))
    touch = ok & (dist - reach <= slack)
    wall_slack = jnp.maximum(2.0 * tol * r, jnp.minimum(v_rest[:, None] * dt,
                                                        CONTACT_GAP * r))
    lo = alive[:, None] & (x - r <= wall_slack)
    hi = alive[:, None] & (box - x - r <= wall_slack)
    return n, touch, lo, hi


def cancel(q, n, touch, lo, hi, mass, pairs, sweeps: int):
    """Jacobi sweeps cancelling the approaching normal part of q at contacts.

    q is a per-body rate (velocity, or acceleration a - lam v). Walls cancel the
    component into them; a pair cancels n . (q_i - q_j) > 0 with equal and opposite
    changes split by mass, scaled by the inverse number of active contacts of the
    busier body. Returns (q, the change of q by the walls (n, dim), the normal
    impulse-rate magnitude of each pair).

    The sweeps stop once one finds nothing to cancel (the remaining ones are
    skipped, one conditional each). A ``while_loop`` that ends there instead (as the
    collision rounds and the projection do forwards, :func:`jaxcoh.tangents.until`)
    runs the same sweeps, but XLA:CPU fuses them differently and some results
    differ in the last bit; a pile that chatters (test_pile_at_rest_has_no_chatter)
    amplifies that, and test_pile_settles_and_stays's pile then ended 1.06e-3 r
    from where it settled after 1e4 steps instead of 2.3e-4 r, beyond its bound of
    1e-3 r. So it is not used here.
    """
    pi, pj = pairs.i, pairs.j
    n_slots = q.shape[0]
    mi, mj = mass[pi], mass[pj]

    def sweep(carry):
        q, pair_fn, held, _ = carry
        press = _dot(n, q[pi] - q[pj])
        act = touch & (press > 0)
        hi_, hj_ = held[pi], held[pj]
        wi = jnp.where(hi_, 0.0, jnp.where(hj_, 1.0, mj / (mi + mj)))
        wj = jnp.where(hj_, 0.0, jnp.where(hi_, 1.0, mi / (mi + mj)))
        both = jnp.concatenate([pi, pj])
        act_f = act.astype(q.dtype)
        cnt = jnp.zeros((n_slots,), q.dtype).at[both].add(jnp.concatenate([act_f,
                                                                            act_f]))
        scale = 1.0 / jnp.maximum(jnp.maximum(cnt[pi], cnt[pj]), 1.0)
        amount = jnp.where(act, press * scale, 0.0)
        amt = amount[:, None] * n
        q = q.at[both].add(jnp.concatenate([-wi[:, None] * amt, wj[:, None] * amt]))
        pair_fn = pair_fn + amount * jnp.where(hi_ & hj_, 0.0,
                                               mi * wi + jnp.where(hi_, mj, 0.0))
        held = held.at[both].max(jnp.concatenate([act & hj_, act & hi_]))
        # A pair of two held bodies presses on but moves nothing (both weights are
        # 0): a sweep whose only active pairs are such changes nothing, and neither
        # would the next, so the sweeps stop there.
        return q, pair_fn, held, jnp.any(act & ~(hi_ & hj_))

    # The walls act once, before the sweeps: a body at a wall is held from the start
    # (its weight in every pair is 0), so no sweep changes its q and a wall pass
    # after any sweep would find nothing to cancel (it was a pass over every body per
    # sweep: 0.34-0.43 ms of the 2.6 ms step of benchmarks/phases.py's 2-D case).
    wall_dq = jnp.where((lo & (q < 0)) | (hi & (q > 0)), -q, 0.0)
    q = q + wall_dq
    # The sum starts at zero but follows q (jaxcoh.tangents: one trace of the sweep).
    pair_fn = tangents.instantiate(jnp.zeros_like(mi), q)
    carry = tangents.batch_like((q, pair_fn, jnp.any(lo | hi, axis=-1), jnp.asarray(True)),
                                (q, n, mi))
    q, pair_fn, _, _ = tangents.until(sweeps, lambda _, c: _remat(sweep)(c), carry,
                                      lambda c: c[-1], early=False)
    return q, wall_dq, pair_fn


def support(b, pairs, tol, box, dt, sweeps: int, a_scale):
    """Resting contacts at the step start carry the accelerations pressing them.

    For touching bodies slower than the resting speed scale and than
    :func:`band_speed` (the contacts :func:`persisting` counts), the part
    of the instantaneous acceleration a - lam v that would push them into each other
    (or into a wall) is cancelled by contact forces (:func:`cancel`). Without it a
    stack sinks by g dt^2 / 2 per step and every resting contact costs a collision
    round. Only bodies actually in contact carry each other (no slack: a body
    resting a hair above the floor falls onto it instead of hovering).

    Returns (acceleration, wall impulse rate (n, dim), pair impulse rate (k,)).
    """
    n, touch, lo, hi = contacts(b.x, b.radius, b.alive, 0.0 * b.v_rest, pairs, tol, box,
                                dt)
    v_n = _dot(n, b.v[pairs.i] - b.v[pairs.j])
    pair_slow, body_slow = _slow_bounds(b.v_rest, a_scale, b.radius, pairs)
    touch = touch & (jnp.abs(v_n) <= pair_slow)
    slow = jnp.abs(b.v) <= body_slow[:, None]
    lo, hi = lo & slow, hi & slow
    drag = b.lam[:, None] * b.v

    def solve(acc):
        net, dq, fn = cancel(acc - drag, n, touch, lo, hi, b.mass, pairs, sweeps)
        return net + drag, b.mass[:, None] * dq, fn

    def skip(acc):
        return acc, jnp.zeros_like(acc), jnp.zeros_like(b.mass[pairs.i])

    any_touch = jnp.any(touch) | jnp.any(lo) | jnp.any(hi)
    return jax.lax.cond(any_touch, solve, skip, b.acc)


def rest(x, v, radius, mass, alive, v_rest, pairs, tol, box, dt, sweeps: int, a_scale):
    """Resting contacts at the step end: stop slow approaches (plastic), those
    slower than the resting speed scale and than :func:`band_speed`.

    Returns (v, wall impulse (n, dim), pair normal impulse (k,)).
    """
    n, touch, lo, hi = contacts(x, radius, alive, v_rest, pairs, tol, box, dt)
    v_n = _dot(n, v[pairs.i] - v[pairs.j])
    pair_slow, body_slow = _slow_bounds(v_rest, a_scale, radius, pairs)
    touch = touch & (v_n <= pair_slow)
    slow = jnp.abs(v) <= body_slow[:, None]
    lo, hi = lo & slow, hi & slow

    def solve(v):
        v, dv, fn = cancel(v, n, touch, lo, hi, mass, pairs, sweeps)
        return v, mass[:, None] * dv, fn

    def skip(v):
        return v, jnp.zeros_like(v), jnp.zeros_like(mass[pairs.i])

    any_touch = jnp.any(touch) | jnp.any(lo) | jnp.any(hi)
    return jax.lax.cond(any_touch, solve, skip, v)


def _pair_on(pairs, alive, j_pair):
    return pairs.valid & alive[pairs.i] & alive[pairs.j] & (j_pair > 0)


def _pair_friction(f, x, v, w, radius, mass, pairs, on, count):
    """Friction impulses (dv, dw) of the pairs ``on`` that carried a normal impulse
    ``j_pair``; ``count`` is each body's number of contacts with friction."""
    pi, pj = pairs.i, pairs.j
    inv_i = radius / contact.inertia(mass, radius)
    n, _ = _normals(x, pi, pj)
    g = v[pi] - v[pj]
    g_c = g + radius[pi][:, None] * contact.cross_wn(w[pi], n) + \
        radius[pj][:, None] * contact.cross_wn(w[pj], n)
    g_ct = g_c - _dot(g_c, n)[:, None] * n
    m_eff = contact.reduced(mass[pi], mass[pj])
    scale = 1.0 / jnp.maximum(jnp.maximum(count[pi], count[pj]), 1.0)
    jt = contact.stick_or_slide(g_ct, m_eff, f * on[1]) * scale[:, None]
    jt = jnp.where(on[0][:, None], jt, 0.0)
    nxj = contact.cross_nj(n, jt)
    both = jnp.concatenate([pi, pj])
    dv = jnp.zeros_like(v).at[both].add(jnp.concatenate([jt / mass[pi][:, None],
                                                         -jt / mass[pj][:, None]]))
    dw = jnp.zeros_like(w).at[both].add(jnp.concatenate([inv_i[pi][:, None] * nxj,
                                                         inv_i[pj][:, None] * nxj]))
    return dv, dw


def _skipped_forwards(fn, idle, fast=None):
    """``fn(on, *args)``, except that a program that is not differentiated gives
    ``idle(on, *args)`` (the same values, without the work) when the scalar ``on`` is
    False, else ``fast(on, *args)`` (the same values; default ``fn``). A derivative
    program always runs ``fn`` (:func:`jaxcoh.tangents.forward_only`): a conditional
    there would change how XLA rounds it."""
    def gated(on, *args):
        return jax.lax.cond(on, fast or fn, idle, on, *args)
    return tangents.forward_only(gated, fn)


def _by_component(fn, x, *args):
    """``fn(x[:, k], k, *args)`` stacked over the components k of ``x`` (n, dim):
    forwards, XLA:CPU's loops over an (n, dim) array with per-body values broadcast
    along its short minor axis cost about twice as much as over its columns
    (:func:`jaxcoh.fluid.fly`)."""
    return jnp.stack([fn(x[:, k], k, *args) for k in range(x.shape[-1])], axis=-1)


def _no_wall_friction(_, f, v, w, *rest):
    return jnp.zeros_like(v), jnp.zeros_like(w), jnp.zeros_like(v)


def _wall_friction(_, f, v, w, radius, mass, inv_i, j_wall, scale_b):
    """:func:`friction`'s impulses at the walls: (dv, dw, wall impulse per body)."""
    dim = v.shape[-1]
    wall_j = jnp.zeros_like(v)
    dv = jnp.zeros_like(v)
    dw = jnp.zeros_like(w)
    for k in range(dim):
        jn = jnp.abs(j_wall[:, k])
        normal = -jnp.sign(j_wall[:, k])[:, None] * jax.nn.one_hot(k, dim, dtype=v.dtype)
        g_c = v + radius[:, None] * contact.cross_wn(w, normal)
        g_ct = g_c - _dot(g_c, normal)[:, None] * normal
        jt = contact.stick_or_slide(g_ct, mass, f * jn) * scale_b[:, None]
        jt = jnp.where((jn > 0)[:, None], jt, 0.0)
        dv = dv + jt / mass[:, None]
        dw = dw + inv_i[:, None] * contact.cross_nj(normal, jt)
        wall_j = wall_j + jt
    return dv, dw, wall_j


def friction(params, x, v, w, radius, mass, alive, j_wall, pair_sets):
    """Coulomb friction at resting contacts, bounded by f times their normal impulse.

    ``j_wall`` (n, dim) is the normal impulse the walls gave over the step;
    ``pair_sets`` is a sequence of (pairs, normal impulse per pair) (the step-start
    and step-end touching sets). The tangential impulse stops the contact-point slip
    when (2/7) m* |G_ct| <= f J_n, else slides with f J_n (docs/physics.md 3), Jacobi
    over contacts (scaled by the inverse contact count of the busier body); the
    pair sets are applied after the walls, one after the other (for one contact,
    bounds applied in turn equal the single bound f (J_1 + J_2)). Returns (v, w,
    impulse given by the walls).
    """
    f = params.friction
    inv_i = radius / contact.inertia(mass, radius)
    count = jnp.sum(j_wall != 0, axis=-1).astype(v.dtype)
    ons = []
    for pairs, j_pair in pair_sets:
        on = _pair_on(pairs, alive, j_pair)
        both = jnp.concatenate([pairs.i, pairs.j])
        count = count.at[both].add(jnp.concatenate([on, on]).astype(v.dtype))
        ons.append((on, j_pair))
    scale_b = 1.0 / jnp.maximum(count, 1.0)
    # A program that is not differentiated skips the pass over every body and wall
    # in a step with no body at rest on a wall (a gas), where it gives nothing (2-D
    # N = 1e4: one fusion of ~60 us a step); differentiated, it always runs
    # (tangents.forward_only): the derivative programs stay as they were.
    dv, dw, wall_j = _skipped_forwards(_wall_friction, _no_wall_friction)(
        jnp.any(j_wall != 0), f, v, w, radius, mass, inv_i, j_wall, scale_b)
    for (pairs, _), on in zip(pair_sets, ons, strict=True):
        dvp, dwp = _pair_friction(f, x, v, w, radius, mass, pairs, on, count)
        dv, dw = dv + dvp, dw + dwp
        v, w = v + dv, w + dw
        dv, dw = jnp.zeros_like(v), jnp.zeros_like(w)
    return v + dv, w + dw, jnp.sum(wall_j, axis=0)


def _pair_overlaps(x, radius, alive, pairs):
    """Relative overlaps of the pairs (of r_i + r_j; the caller counts those beyond
    its tolerance)."""
    pi, pj = pairs.i, pairs.j
    ok = pairs.valid & alive[pi] & alive[pj]
    _, dist = _normals(x, pi, pj)
    reach = radius[pi] + radius[pj]
    return jnp.where(ok, reach - dist, 0.0) / reach


def _wall_overlaps(x, radius, alive, box):
    """Relative overlaps of every body with every wall (of r), (n, dim)."""
    r = radius[:, None]
    wall = jnp.maximum(jnp.maximum(r - x, x + r - box), 0.0)
    return jnp.where(alive[:, None], wall, 0.0) / r


def _wall_stats(rel_wall, tol):
    """(number of wall overlaps beyond ``tol``, the largest one, >= 0) of
    :func:`_wall_overlaps`."""
    return jnp.sum(rel_wall > tol, dtype=jnp.int32), jnp.max(rel_wall, initial=0.0)


def _wall_stats_of(x, radius, alive, box, tol):
    return _wall_stats(_wall_overlaps(x, radius, alive, box), tol)


def _wall_stats_by_component(x, radius, alive, box, tol):
    """:func:`_wall_stats_of` from each component's column (the same values)."""
    stats = [_wall_stats(jnp.where(alive, jnp.maximum(jnp.maximum(
        radius - x[:, k], x[:, k] + radius - box[k]), 0.0), 0.0) / radius, tol)
        for k in range(x.shape[-1])]
    return (sum(c for c, _ in stats),
            functools.reduce(jnp.maximum, [m for _, m in stats]))


def project(x, radius, mass, alive, pairs, tol, box, sweeps: int):
    """Separate residual overlaps (mass-weighted: centre of mass unchanged).

    Pairs overlapping by more than ``tol`` (r_i + r_j) are pushed apart along their
    normal, split by mass; a centre closer than r (1 - tol) to a wall is put at
    exactly r from it after each sweep, and once more at the end (walls are
    immovable). Returns (x, number of overlaps beyond tol before the projection, the
    largest relative overlap).
    """
    rel_pair = _pair_overlaps(x, radius, alive, pairs)
    # The walls' part from each component's column forwards, from
    # fluid.COLUMNS_FROM bodies (the same values).
    columns = fluid.by_columns(x)
    n_wall, max_wall = fluid.forwards_by_columns(_wall_stats_by_component,
                                                 _wall_stats_of, x)(x, radius, alive,
                                                                    box, tol)
    n_over = jnp.sum(rel_pair > tol, dtype=jnp.int32) + n_wall
    max_over = jnp.maximum(jnp.max(rel_pair, initial=0.0), max_wall)

    def solve(early):
        return lambda *a: _project_sweeps(*a, tol=tol, sweeps=sweeps, early=early,
                                          columns=early and columns)

    # The sweeps stop once one moves nothing (forwards the loop ends there).
    x = jax.lax.cond(n_over > 0, tangents.forward_only(solve(True), solve(False)),
                     lambda x, *_: x, x, radius, mass, alive, pairs, box)
    # Walls are immovable: every centre ends at least r from every wall, exactly.
    # A program that is not differentiated skips the clamp when no sweep ran and
    # every centre is at least r from every wall already (it changes nothing then;
    # a pass over every body and component, 2-D N = 1e4: ~45 us a step).
    x = _skipped_forwards(_wall_clamp, lambda on, x, *_: x,
                          _wall_clamp_by_component if columns else None)(
        (n_over > 0) | (max_wall > 0), x, radius, alive, box)
    return x, n_over, max_over


def _wall_clamp(_, x, radius, alive, box):
    lo = jnp.minimum(radius[:, None], 0.5 * box)
    return jnp.where(alive[:, None], jnp.clip(x, lo, box - lo), x)


def _wall_clamp_by_component(_, x, radius, alive, box):
    """:func:`_wall_clamp` column by column (the same values)."""
    def clamp(xk, k):
        lo = jnp.minimum(radius, 0.5 * box[k])
        return jnp.where(alive, jnp.clip(xk, lo, box[k] - lo), xk)
    return _by_component(clamp, x)


def _project_sweeps(x, radius, mass, alive, pairs, box, tol, sweeps: int, early: bool,
                    columns: bool = False):
    """:func:`project`'s Jacobi sweeps (up to ``sweeps``, until one moves nothing;
    ``early``: stop there, forwards only); ``columns``: clamp column by column (the
    same values; forwards only)."""
    pi, pj = pairs.i, pairs.j
    ok = pairs.valid & alive[pi] & alive[pj]
    r = radius[:, None]
    wi = mass[pj] / (mass[pi] + mass[pj])
    both = jnp.concatenate([pi, pj])

    def clamp(x):
        inside = jnp.clip(x, r, box - r)
        fix = alive[:, None] & ((x < r * (1.0 - tol)) | (x > box - r * (1.0 - tol)))
        return jnp.where(fix, inside, x)

    def clamp_by_component(x):  # the same values, column by column
        def one(xk, k):
            fix = alive & ((xk < radius * (1.0 - tol))
                           | (xk > box[k] - radius * (1.0 - tol)))
            return jnp.where(fix, jnp.clip(xk, radius, box[k] - radius), xk)
        return _by_component(one, x)

    def sweep(carry):
        x, _ = carry
        n, dist = _normals(x, pi, pj)
        reach = radius[pi] + radius[pj]
        over = jnp.where(ok, reach - dist, 0.0)
        push = jnp.where(over > tol * reach, over, 0.0)
        x = x.at[both].add(jnp.concatenate([-(push * wi)[:, None] * n,
                                            (push * (1.0 - wi))[:, None] * n]))
        return (clamp_by_component if columns else clamp)(x), jnp.any(push > 0)

    carry = tangents.batch_like((x, jnp.asarray(True)), (x, radius))
    return tangents.until(sweeps, lambda _, c: _remat(sweep)(c), carry, lambda c: c[1],
                          early)[0]

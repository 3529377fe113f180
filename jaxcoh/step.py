"""The pure state-update step: ``step(params, state, nbrs) -> (state, nbrs, info)``.

One step of length dt (PHYSICS.md 7, 9; DESIGN.md "The step"):

1. fluid coefficients at the step start (exact linear-drag flight, :mod:`jaxcoh.fluid`);
2. one pass over the neighbour list keeps the pairs that can touch within the step;
3. ``n_rounds`` collision rounds: every particle's earliest event (a wall or a pair)
   is found by time of impact (TOI) on its in-step path; an event is accepted when it
   is the earliest for each body in it, the impulse uses the normal and velocities at
   impact, and the body flies on from there. Sticking pairs merge (masked slots);
4. ``wall_rounds`` more wall-only rounds, then the exact flight to the step end;
5. residual overlaps (a dense pile, missed contacts) are removed by a mass-weighted,
   momentum-free projection; ``info`` reports how many there were.

Nothing is checked by raising inside the step: ``info.status`` carries the bits of
:class:`jaxcoh.errors.Status` and the host driver turns them into errors.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from jaxcoh import agglomerate, cohesion, contact, fluid
from jaxcoh.config import Config
from jaxcoh.errors import Status
from jaxcoh.neighbors import Neighbors
from jaxcoh.params import BOLTZMANN, Params
from jaxcoh.state import ParticleState

INF = jnp.inf


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepInfo:
    """What one step did (all arrays; sums over steps are meaningful).

    Attributes:
      status: OR of :class:`jaxcoh.errors.Status` bits (int32).
      pair_collisions: particle-particle collision events (merges included).
      wall_collisions: particle-wall events (resting contacts included).
      merges: agglomeration events.
      merges_soft: sum of the relaxed stick probability over pair events
        (differentiable surrogate of ``merges``).
      wall_impulse: total impulse the walls gave the particles (N s), (dim,).
      cohesive_impulse: J_c received by each slot this step (N s), (capacity,).
      overlaps: pairs or walls still overlapping at the step end (before projection).
      max_overlap: the largest of those overlaps relative to r_i + r_j (or r).
      candidates: pairs that could touch within the step.
    """

    status: jax.Array
    pair_collisions: jax.Array
    wall_collisions: jax.Array
    merges: jax.Array
    merges_soft: jax.Array
    wall_impulse: jax.Array
    cohesive_impulse: jax.Array
    overlaps: jax.Array
    max_overlap: jax.Array
    candidates: jax.Array


def first_root(g0, g1, g2, smax, slack=0.0, dt=1.0):
    """Earliest s in [0, smax] where the gap g0 + g1 s + g2 s^2 / 2 reaches 0.

    Returns inf when there is none. A touching or overlapping body (g0 <= 0) has its
    event at s = 0 if it approaches (g1 < 0) or is pressed on at rest (g1 <= 0,
    g2 < 0); approaches slower than 1e-6 ``slack`` (a resting-speed scale, m/s) and
    accelerations below 1e-6 ``slack / dt`` count as none, so round-off in a resting
    contact does not use up collision rounds. The root
    2 g0 / (sqrt(g1^2 - 2 g2 g0) - g1) is the stable form of the smaller positive
    root for both g1 < 0 and g2 < 0.
    """
    touching = g0 <= 0
    eps_v = 1e-6 * slack
    eps_a = eps_v / dt
    now = (g1 < -eps_v) | ((g1 <= eps_v) & (g2 < -eps_a))
    disc = g1 * g1 - 2.0 * g2 * g0
    pos = disc > 0
    sq = jnp.where(pos, jnp.sqrt(jnp.where(pos, disc, 1.0)), 0.0)
    den = sq - g1
    valid = (disc >= 0) & (den > 0)
    s = 2.0 * g0 / jnp.where(valid, den, 1.0)
    late = jnp.where(valid & (s <= smax), s, INF)
    return jnp.where(touching, jnp.where(now, 0.0, INF), late)


def _stick_or_slide(g_ct, m_eff, bound):
    """Tangential impulse: -(2/7) m* G_ct if within the Coulomb bound, else sliding."""
    slip = contact.safe_norm(g_ct)
    stick = (2.0 / 7.0) * m_eff * slip <= bound
    t = g_ct / jnp.where(slip > 0, slip, 1.0)[:, None]
    return jnp.where(stick[:, None], -(2.0 / 7.0) * m_eff[:, None] * g_ct,
                     -bound[:, None] * t)


def _scatter_min(n, index, values, fill=INF):
    return jnp.full((n,), fill, values.dtype).at[index].min(values)


def _tie_break(n, pi, pj, tied_i, tied_j):
    """Among a body's exactly simultaneous earliest pairs, pick the one first in the
    order of (lower index, higher index): independent of where the pairs sit in the
    candidate list (whose order changes when the neighbour list is regrown).

    Returns, per candidate, whether it is the pick of body ``pi`` and of body ``pj``.
    """
    lo, hi = jnp.minimum(pi, pj), jnp.maximum(pi, pj)

    def pick(key, mask_i, mask_j):
        best = _scatter_min(n, pi, jnp.where(mask_i, key, n), fill=n)
        best = jnp.minimum(best, _scatter_min(n, pj, jnp.where(mask_j, key, n), fill=n))
        return mask_i & (key == best[pi]), mask_j & (key == best[pj])

    t_i, t_j = pick(lo, tied_i, tied_j)
    return pick(hi, t_i, t_j)


def _dot(a, b):
    return jnp.sum(a * b, axis=-1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _Carry:
    """In-step state of every slot: its path since its last event at time tp."""

    x: jax.Array  # position at tp
    v: jax.Array  # velocity at tp
    w: jax.Array  # spin
    tp: jax.Array  # time of the last event, in [0, dt]
    lam: jax.Array  # drag rate (1/s)
    acc: jax.Array  # constant acceleration of the flight (m/s^2)
    radius: jax.Array
    mass: jax.Array
    alive: jax.Array
    n_primary: jax.Array
    v_rest: jax.Array  # resting-contact speed scale rest_factor |a - lam v| dt
    pair_collisions: jax.Array
    wall_collisions: jax.Array
    merges: jax.Array
    merges_soft: jax.Array
    wall_impulse: jax.Array
    cohesive: jax.Array
    xi: jax.Array | None = None  # Brownian: standard normals (2, n, dim) of the step
    kt: jax.Array | None = None  # Brownian: k T (J)
    ub: jax.Array | None = None  # Brownian bridge: a uniform per candidate pair

    def replace(self, **kw):
        return dataclasses.replace(self, **kw)


def make_step(config: Config):
    """Build the pure step for ``config`` (jit it, vmap it, differentiate through it).

    Returns:
      ``step(params, state, nbrs) -> (state, nbrs, info)``.
    """
    dim = config.dim
    dt = config.dt
    box = jnp.asarray(config.box)
    n_slots = config.capacity
    n_pairs = config.pairs
    law = cohesion.resolve(config)

    def along(c: _Carry, alpha, u, s, idx=None):
        """Position (in-step parabola) and exact velocity a time s after each slot's
        last event; of the slots ``idx`` (s has their shape), or of all slots."""
        def take(a):
            return a if idx is None else a[idx]

        pos = take(c.x) + take(u) * s[:, None] + 0.5 * take(alpha) * (s * s)[:, None]
        lam = take(c.lam)
        phi1, _ = fluid.flight_factors(lam, s)
        vel = take(c.v) * jnp.exp(-lam * s)[:, None] + take(c.acc) * phi1[:, None]
        if config.brownian:
            vel = vel + thermal(c, s, idx)[1]
        return pos, vel

    def path(c: _Carry, alpha, t):
        """Position and exact velocity of every slot at absolute in-step time t."""
        return along(c, alpha, slope(c), jnp.maximum(t - c.tp, 0.0))

    def curvature(c: _Carry):
        if config.brownian:
            return brownian_path(c)[1]
        return fluid.path_curvature(c.v, c.lam, c.acc, dt - c.tp)

    def slope(c: _Carry):
        """Initial slope of the in-step parabola (the velocity without Brownian)."""
        if config.brownian:
            return brownian_path(c)[0]
        return c.v

    def thermal(c: _Carry, s, idx=None):
        """Brownian (noise_x, noise_v) over time s since each slot's last event.

        After an event the rest of the step reuses the same standard normals for the
        time left: exact for a slot without events, an approximation (the thermal
        increment of a colliding body is not conditioned on its earlier part).
        """
        lam, mass, xi1, xi2 = c.lam, c.mass, c.xi[0], c.xi[1]
        if idx is not None:
            lam, mass, xi1, xi2 = lam[idx], mass[idx], xi1[idx], xi2[idx]
        return fluid.ou_noise(lam, s, c.kt / mass, xi1, xi2)

    def brownian_path(c: _Carry):
        s = dt - c.tp
        return fluid.brownian_path(c.v, c.lam, c.acc, s, thermal(c, s)[0])

    # ------------------------------------------------------------------ walls
    def wall_events(c: _Carry, alpha):
        """Earliest wall TOI per slot: (time, axis*2+side, s) ; side 0 = lower wall."""
        r = c.radius[:, None]
        smax = (dt - c.tp)[:, None]
        slack = c.v_rest[:, None]
        u = slope(c)
        lo = first_root(c.x - r, u, alpha, smax, slack, dt)
        hi = first_root(box - r - c.x, -u, -alpha, smax, slack, dt)
        s_all = jnp.stack([lo, hi], axis=-1).reshape(n_slots, 2 * dim)
        s_all = jnp.where(c.alive[:, None], s_all, INF)
        which = jnp.argmin(s_all, axis=-1)
        s = jnp.take_along_axis(s_all, which[:, None], axis=-1)[:, 0]
        return c.tp + s, which

    def apply_walls(params: Params, c: _Carry, alpha, t_wall, which, accept):
        axis = which // 2
        side = which % 2  # 0: lower wall (normal -e_k), 1: upper (+e_k)
        normal = jax.nn.one_hot(axis, dim, dtype=c.x.dtype) * jnp.where(
            side == 1, 1.0, -1.0)[:, None]
        t = jnp.where(accept, t_wall, c.tp)
        pos, vel = path(c, alpha, t)
        v_n = jnp.maximum(_dot(normal, vel), 0.0)
        resting = v_n <= c.v_rest
        e = jnp.where(resting, 0.0, params.restitution)
        g_c = vel + c.radius[:, None] * contact.cross_wn(c.w, normal)
        j = contact.impulse(normal, g_c, v_n, c.mass, e, params.friction,
                            jnp.zeros_like(v_n))
        j = jnp.where(accept[:, None], j, 0.0)
        a = accept[:, None]
        new_v = vel + j / c.mass[:, None]
        new_w = c.w + (c.radius / contact.inertia(c.mass, c.radius))[:, None] * \
            contact.cross_nj(normal, j)
        # A resting contact carries the acceleration that presses the body on.
        acc_n = _dot(normal, c.acc)
        carry_acc = (resting & accept & (acc_n > 0))[:, None]
        new_acc = jnp.where(carry_acc, c.acc - acc_n[:, None] * normal, c.acc)
        return c.replace(
            x=jnp.where(a, pos, c.x),
            v=jnp.where(a, new_v, c.v),
            w=jnp.where(a, new_w, c.w),
            tp=jnp.where(accept, t, c.tp),
            acc=new_acc,
            wall_collisions=c.wall_collisions + jnp.sum(accept, dtype=jnp.int32),
            wall_impulse=c.wall_impulse + jnp.sum(j, axis=0),
        )

    # ------------------------------------------------------------------ pairs
    def pair_events(c: _Carry, alpha, pi, pj, pvalid):
        """TOI of every candidate pair (absolute in-step time, inf if none)."""
        t0 = jnp.maximum(c.tp[pi], c.tp[pj])
        si = t0 - c.tp[pi]
        sj = t0 - c.tp[pj]
        u = slope(c)
        xi = c.x[pi] + u[pi] * si[:, None] + 0.5 * alpha[pi] * (si * si)[:, None]
        xj = c.x[pj] + u[pj] * sj[:, None] + 0.5 * alpha[pj] * (sj * sj)[:, None]
        d0 = xj - xi
        d1 = (u[pj] + alpha[pj] * sj[:, None]) - (u[pi] + alpha[pi] * si[:, None])
        d2 = alpha[pj] - alpha[pi]
        reach = c.radius[pi] + c.radius[pj]
        dist = contact.safe_norm(d0)
        safe_dist = jnp.where(dist > 0, dist, 1.0)
        n0 = d0 / safe_dist[:, None]
        g1 = _dot(n0, d1)
        g2 = _dot(n0, d2) + (_dot(d1, d1) - g1 * g1) / safe_dist
        smax = dt - t0
        gap = dist - reach
        s_taylor = first_root(gap, g1, g2, smax, c.v_rest[pi] + c.v_rest[pj], dt)
        # Separated pairs: the root of |d(s)|^2 = R^2 on the parabolic relative path,
        # from two first guesses (the exact root of the straight path d0 + d1 s, and
        # the local Taylor model of the gap, which also sees curvature-driven
        # contacts), refined by Newton and kept only if |d(s)| really reaches R: for
        # travel per step comparable to R the Taylor model has roots for pairs that
        # pass each other at a distance.
        b = _dot(d0, d1)
        cc = gap * (dist + reach)
        disc = b * b - _dot(d1, d1) * cc
        line_ok = (b < 0) & (disc >= 0)
        den = jnp.sqrt(jnp.where(line_ok, disc, 0.0)) - b
        s_line = jnp.where(line_ok, cc / jnp.where(line_ok, den, 1.0), INF)
        tol = 10.0 * math.sqrt(float(jnp.finfo(d0.dtype).eps)) * reach * reach

        def clip(s):  # to [0, smax], keeping the root's derivative (straight through)
            return s + jax.lax.stop_gradient(jnp.clip(s, 0.0, smax) - s)

        def refine(s):
            fin = jnp.isfinite(s)
            ss = clip(jnp.where(fin, s, 0.0))
            for _ in range(3):
                d = d0 + d1 * ss[:, None] + 0.5 * d2 * (ss * ss)[:, None]
                fp = 2.0 * _dot(d, d1 + d2 * ss[:, None])
                f = _dot(d, d) - reach * reach
                ok = fp < 0
                ss = clip(ss - f / jnp.where(ok, fp, -1.0) * ok)
            d = d0 + d1 * ss[:, None] + 0.5 * d2 * (ss * ss)[:, None]
            f = _dot(d, d) - reach * reach
            hit = fin & (jnp.abs(f) <= tol) & (_dot(d, d1 + d2 * ss[:, None]) <= 0)
            return jnp.where(hit, ss, INF)

        s = jnp.where(gap <= 0, s_taylor,
                      jnp.minimum(refine(s_line), refine(s_taylor)))
        if config.brownian and config.brownian_bridge:
            s = jnp.where((gap > 0) & ~jnp.isfinite(s),
                          bridge(c, d0, d1, d2, reach, smax, pi, pj), s)
        ok = pvalid & c.alive[pi] & c.alive[pj]
        return jnp.where(ok, t0 + s, INF)

    def bridge(c: _Carry, d0, d1, d2, reach, smax, pi, pj):
        """Time of a Brownian-bridge contact of each separated pair, inf if none.

        A pair whose in-step relative path misses contact may still have touched:
        the unresolved thermal part of the path (variance V per component,
        :func:`fluid.bridge_variance` of both bodies) is a Brownian bridge between
        the step's end points, and a bridge from heights h0 > 0 to h1 > 0 above a
        plane touches it with probability exp(-2 h0 h1 / V). The plane is the
        tangent plane of the contact sphere |d| = R at the point of the chord
        d0 -> d(smax) nearest the origin (every chord point is on its far side);
        the contact is drawn with the pair's uniform of the step and placed at that
        nearest point's time. Only pairs with no event earlier in the step are
        tested (once a body has collided, the rest of its step is no bridge).
        """
        d_end = d0 + d1 * smax[:, None] + 0.5 * d2 * (smax * smax)[:, None]
        q = d_end - d0
        qq = _dot(q, q)
        frac = jnp.clip(-_dot(d0, q) / jnp.where(qq > 0, qq, 1.0), 0.0, 1.0)
        near = d0 + frac[:, None] * q
        n_near = near / contact.safe_norm(near)[:, None]
        h0 = _dot(n_near, d0) - reach
        h1 = _dot(n_near, d_end) - reach
        var = (fluid.bridge_variance(c.lam[pi], smax, c.kt / c.mass[pi])
               + fluid.bridge_variance(c.lam[pj], smax, c.kt / c.mass[pj]))
        arg = 2.0 * jnp.maximum(h0, 0.0) * jnp.maximum(h1, 0.0) / jnp.where(
            var > 0, var, 1.0)
        prob = jnp.where(var > 0, jnp.exp(-arg), 0.0)
        fresh = (c.tp[pi] == 0) & (c.tp[pj] == 0)
        hit = fresh & (jax.lax.stop_gradient(c.ub) < jax.lax.stop_gradient(prob))
        return jnp.where(hit, jax.lax.stop_gradient(frac * smax), INF)

    def apply_pairs(params: Params, c: _Carry, alpha, pi, pj, t_pair, accept, t_abs):
        t = jnp.where(accept, t_pair, jnp.maximum(c.tp[pi], c.tp[pj]))
        # Positions and velocities of both bodies at impact.
        u = slope(c)

        def at(idx):
            return along(c, alpha, u, t - c.tp[idx], idx)

        xi, vi = at(pi)
        xj, vj = at(pj)
        mi, mj = c.mass[pi], c.mass[pj]
        ri, rj = c.radius[pi], c.radius[pj]
        wi, wj = c.w[pi], c.w[pj]
        d = xj - xi
        dist = contact.safe_norm(d)
        n = d / jnp.where(dist > 0, dist, 1.0)[:, None]
        g = vi - vj
        v_n = jnp.maximum(_dot(n, g), 0.0)
        resting = v_n <= c.v_rest[pi] + c.v_rest[pj]
        e = jnp.where(resting, 0.0, params.restitution)
        m_eff = contact.reduced(mi, mj)
        j_c = law.cohesive_impulse(params, mi, mj, ri, rj, v_n)
        margin = law.stick_margin(params, mi, mj, ri, rj, v_n)
        stick = law.sticks(margin)
        soft = cohesion.relaxed_stick(params, margin)
        merge = accept & stick & config.merge & law.merges
        # Without a merge the cohesive impulse can at most stop the separation (the
        # law's applied impulse; Zhou-Li applies none: PHYSICS.md 5).
        j_c_applied = law.applied_impulse(params, mi, mj, ri, rj, v_n, e, j_c)
        g_c = g + ri[:, None] * contact.cross_wn(wi, n) + rj[:, None] * \
            contact.cross_wn(wj, n)
        j = contact.impulse(n, g_c, v_n, m_eff, e, params.friction, j_c_applied,
                            net_load=config.friction_load == "net")
        vi_new = vi + j / mi[:, None]
        vj_new = vj - j / mj[:, None]
        nxj = contact.cross_nj(n, j)
        wi_new = wi + (ri / contact.inertia(mi, ri))[:, None] * nxj
        wj_new = wj + (rj / contact.inertia(mj, rj))[:, None] * nxj
        # Resting contact: the pair carries the relative acceleration pressing it on.
        ai, aj = c.acc[pi], c.acc[pj]
        ain, ajn = _dot(n, ai), _dot(n, aj)
        shared = (mi * ain + mj * ajn) / (mi + mj)
        carry = (resting & (ain > ajn))[:, None]
        ai_new = jnp.where(carry, ai + (shared - ain)[:, None] * n, ai)
        aj_new = jnp.where(carry, aj + (shared - ajn)[:, None] * n, aj)
        lam_i, lam_j = c.lam[pi], c.lam[pj]
        # Merges: pair -> one slot at the centre of mass (PHYSICS.md 6).
        mg = agglomerate.merge_pair(config, params, xi, vi, wi, mi, ri, xj, vj, wj, mj,
                                    rj)
        lam_m, acc_m = fluid.coefficients(config, params, mg.position, mg.velocity,
                                          mg.radius, mg.mass, t_abs + t)
        mm = merge[:, None]
        vi_new = jnp.where(mm, mg.velocity, vi_new)
        wi_new = jnp.where(mm, mg.spin, wi_new)
        xi_new = jnp.where(mm, mg.position, xi)
        ai_new = jnp.where(mm, acc_m, ai_new)
        lam_i_new = jnp.where(merge, lam_m, lam_i)
        ri_new = jnp.where(merge, mg.radius, ri)
        mi_new = jnp.where(merge, mg.mass, mi)

        acc = accept[:, None]

        def upd(arr, i_new, i_old, j_new, j_old):
            mask = acc if arr.ndim == 2 else accept
            di = jnp.where(mask, i_new - i_old, 0.0)
            dj = jnp.where(mask, j_new - j_old, 0.0)
            return arr.at[pi].add(di).at[pj].add(dj)

        x = upd(c.x, xi_new, c.x[pi], xj, c.x[pj])
        v = upd(c.v, vi_new, c.v[pi], jnp.where(mm, 0.0, vj_new), c.v[pj])
        w = upd(c.w, wi_new, c.w[pi], jnp.where(mm, 0.0, wj_new), c.w[pj])
        acc_arr = upd(c.acc, ai_new, ai, jnp.where(mm, 0.0, aj_new), aj)
        lam = upd(c.lam, lam_i_new, lam_i, jnp.where(merge, 0.0, lam_j), lam_j)
        radius = upd(c.radius, ri_new, ri, rj, rj)
        mass = upd(c.mass, mi_new, mi, mj, mj)
        tp = upd(c.tp, t, c.tp[pi], t, c.tp[pj])
        dead = jnp.zeros((n_slots,), bool).at[pj].max(merge)
        n_prim = c.n_primary.at[pi].add(jnp.where(merge, c.n_primary[pj], 0))
        n_prim = n_prim.at[pj].add(jnp.where(merge, -c.n_primary[pj], 0))
        j_c_event = jnp.where(accept, j_c, 0.0)
        cohesive = c.cohesive.at[pi].add(j_c_event).at[pj].add(j_c_event)
        return c.replace(
            x=x, v=v, w=w, tp=tp, acc=acc_arr, lam=lam, radius=radius, mass=mass,
            alive=c.alive & ~dead, n_primary=n_prim,
            pair_collisions=c.pair_collisions + jnp.sum(accept, dtype=jnp.int32),
            merges=c.merges + jnp.sum(merge, dtype=jnp.int32),
            merges_soft=c.merges_soft + jnp.sum(jnp.where(accept, soft, 0.0)),
            cohesive=cohesive,
        )

    # ------------------------------------------------------------------ rounds
    def collision_round(params, c: _Carry, pi, pj, pvalid, t_abs, with_pairs: bool):
        alpha = curvature(c)
        t_wall, which = wall_events(c, alpha)
        t_wall_sg = jax.lax.stop_gradient(t_wall)
        if with_pairs:
            t_pair = pair_events(c, alpha, pi, pj, pvalid)
            tp_sg = jax.lax.stop_gradient(t_pair)
            pmin = _scatter_min(n_slots, pi, tp_sg)
            pmin = jnp.minimum(pmin, _scatter_min(n_slots, pj, tp_sg))
            win_i, win_j = _tie_break(n_slots, pi, pj, tp_sg == pmin[pi],
                                      tp_sg == pmin[pj])
            accept_pair = (
                jnp.isfinite(tp_sg)
                & (tp_sg <= t_wall_sg[pi]) & (tp_sg <= t_wall_sg[pj])
                & win_i & win_j
            )
            busy = jnp.zeros((n_slots,), bool).at[pi].max(accept_pair)
            busy = busy.at[pj].max(accept_pair)
            accept_wall = jnp.isfinite(t_wall_sg) & (t_wall_sg <= pmin) & ~busy
            c = apply_pairs(params, c, alpha, pi, pj, t_pair, accept_pair, t_abs)
            c = apply_walls(params, c, alpha, t_wall, which, accept_wall)
        else:
            accept_wall = jnp.isfinite(t_wall_sg)
            c = apply_walls(params, c, alpha, t_wall, which, accept_wall)
        return c

    # ------------------------------------------------------------------ step
    def step(params: Params, state: ParticleState, nbrs: Neighbors):
        nbrs = nbrs.update(state.position)
        alive = state.alive
        x0, v0 = state.position, state.velocity
        lam, acc = fluid.coefficients(config, params, x0, v0, state.radius,
                                      state.mass, state.time)
        lam = jnp.where(alive, lam, 0.0)
        acc = jnp.where(alive[:, None], acc, 0.0)
        v0 = jnp.where(alive[:, None], v0, 0.0)
        c = _Carry(
            x=x0, v=v0, w=state.spin, tp=jnp.zeros_like(state.radius), lam=lam,
            acc=acc, radius=state.radius, mass=state.mass, alive=alive,
            n_primary=state.n_primary,
            v_rest=config.rest_factor * dt * contact.safe_norm(
                jax.lax.stop_gradient(acc - lam[:, None] * v0)),
            pair_collisions=jnp.zeros((), jnp.int32),
            wall_collisions=jnp.zeros((), jnp.int32),
            merges=jnp.zeros((), jnp.int32),
            merges_soft=jnp.zeros((), x0.dtype),
            wall_impulse=jnp.zeros((dim,), x0.dtype),
            cohesive=jnp.zeros_like(state.radius),
        )
        if config.brownian:
            # Thermal forcing (PHYSICS.md 14): fresh normals from the carried key
            # (reparameterised: differentiable in the temperature). The resting-speed
            # scale leaves out the thermal velocity, so only the pressing
            # acceleration a - lam u of a body moving with the air sets it.
            key, sub = jax.random.split(jax.random.wrap_key_data(state.key))
            c = c.replace(
                xi=jax.random.normal(sub, (2, n_slots, dim), x0.dtype),
                ub=jax.random.uniform(jax.random.fold_in(sub, 1), (n_pairs,),
                                      x0.dtype),
                kt=BOLTZMANN * params.temperature,
                v_rest=config.rest_factor * dt * contact.safe_norm(
                    jax.lax.stop_gradient(acc - lam[:, None] * fluid.fluid_velocity(
                        config, params, x0, state.time))))

        # Candidate pairs: those that can touch within the step (one pass).
        pad = jnp.full((1,), n_slots, nbrs.idx.dtype)  # never empty
        ii = jnp.concatenate([nbrs.idx[0], pad])
        jj = jnp.concatenate([nbrs.idx[1], pad])
        listed = (ii < n_slots) & (jj < n_slots)
        ii = jnp.where(listed, ii, 0)
        jj = jnp.where(listed, jj, 0)
        alpha0 = jax.lax.stop_gradient(curvature(c))
        speed = contact.safe_norm(jax.lax.stop_gradient(v0))
        if config.brownian:  # the in-step path starts with slope u0, not v
            speed = contact.safe_norm(jax.lax.stop_gradient(slope(c)))
        reach = 2.0 * speed * dt + 0.5 * contact.safe_norm(alpha0) * dt * dt
        xs = jax.lax.stop_gradient(x0)
        gap = contact.safe_norm(xs[jj] - xs[ii]) - state.radius[ii] - state.radius[jj]
        near = listed & alive[ii] & alive[jj] & (gap <= reach[ii] + reach[jj] +
                                                  1e-9 * state.radius[ii])
        n_near = jnp.sum(near, dtype=jnp.int32)
        (sel,) = jnp.nonzero(near, size=n_pairs, fill_value=0)
        pvalid = jnp.arange(n_pairs) < n_near
        pi, pj = ii[sel], jj[sel]

        acc_s, j_wall_s, j_pair_s = _support(c, pi, pj, pvalid)
        c = c.replace(acc=acc_s)

        def body(_, c):
            return collision_round(params, c, pi, pj, pvalid, state.time, True)

        c = jax.lax.fori_loop(0, config.n_rounds, body, c)
        c = jax.lax.fori_loop(
            0, config.wall_rounds,
            lambda _, c: collision_round(params, c, pi, pj, pvalid, state.time, False),
            c)

        xf, vf = fluid.fly(c.x, c.v, c.lam, c.acc, dt - c.tp)
        if config.brownian:
            noise_x, noise_v = thermal(c, dt - c.tp)
            xf, vf = xf + noise_x, vf + noise_v
            # Walls reflect the thermal excursion left after the step's events (the
            # reflection principle of a diffusing body at a reflecting wall): a
            # body whose Brownian path ends beyond a wall is mirrored back, its
            # normal velocity pointing inwards.
            r = c.radius[:, None]
            below, above = xf < r, xf > box - r
            xf = jnp.where(below, 2.0 * r - xf, jnp.where(above, 2.0 * (box - r) - xf,
                                                          xf))
            vf = jnp.where(below, jnp.abs(vf), jnp.where(above, -jnp.abs(vf), vf))
        xf = jnp.where(c.alive[:, None], xf, c.x)
        vf = jnp.where(c.alive[:, None], vf, 0.0)
        outside = c.alive[:, None] & ((xf < 0) | (xf > box))
        xf, n_over, max_over = _project(xf, c.radius, c.mass, c.alive, pi, pj, pvalid)
        vf, j_wall_r, j_pair_r = _rest(xf, vf, c.radius, c.mass, c.alive, c.v_rest, pi,
                                       pj, pvalid)
        vf, wf, j_fric = _friction(params, xf, vf, c.w, c.radius, c.mass, c.alive, pi,
                                   pj, pvalid, j_wall_s * dt + j_wall_r,
                                   j_pair_s * dt + j_pair_r)
        j_rest = jnp.sum(j_wall_s * dt + j_wall_r, axis=0) + j_fric

        status = jnp.zeros((), jnp.int32)
        status |= jnp.where(nbrs.did_overflow, int(Status.NEIGHBOR_OVERFLOW), 0)
        status |= jnp.where(n_near > n_pairs, int(Status.PAIR_OVERFLOW), 0)
        if not nbrs.all_pairs:
            r_max = jnp.max(jnp.where(c.alive, c.radius, 0.0))
            travel = jnp.max(jnp.where(alive, reach, 0.0))
            status |= jnp.where(2.0 * r_max + 2.0 * travel > nbrs.cutoff,
                                int(Status.CUTOFF_TOO_SMALL), 0)
        finite = jnp.all(jnp.isfinite(xf)) & jnp.all(jnp.isfinite(vf))
        status |= jnp.where(finite, 0, int(Status.NONFINITE))
        status |= jnp.where(jnp.any(outside), int(Status.OUTSIDE_BOX), 0)

        new_state = state.replace(
            position=xf, velocity=vf, spin=jnp.where(c.alive[:, None], wf, 0.0),
            radius=c.radius, mass=c.mass, alive=c.alive, n_primary=c.n_primary,
            time=state.time + dt,
        )
        if config.brownian:
            new_state = new_state.replace(key=jax.random.key_data(key))
        info = StepInfo(
            status=status,
            pair_collisions=c.pair_collisions,
            wall_collisions=c.wall_collisions,
            merges=c.merges,
            merges_soft=c.merges_soft,
            wall_impulse=c.wall_impulse + j_rest,
            cohesive_impulse=c.cohesive,
            overlaps=n_over,
            max_overlap=max_over,
            candidates=n_near.astype(jnp.int32),
        )
        return new_state, nbrs, info

    def _contacts(x, radius, alive, v_rest, pi, pj, pvalid):
        """Touching pairs (normal, mask) and touching walls (lower, upper masks).

        Bodies touch when their gap is below the overlap tolerance or below the
        distance a body at the resting speed scale covers in one step.
        """
        ok = pvalid & alive[pi] & alive[pj]
        tol = jnp.maximum(config.overlap_tolerance, 1e-9)
        r = radius[:, None]
        d = x[pj] - x[pi]
        dist = contact.safe_norm(d)
        n = d / jnp.where(dist > 0, dist, 1.0)[:, None]
        reach = radius[pi] + radius[pj]
        slack = jnp.maximum(2.0 * tol * reach, (v_rest[pi] + v_rest[pj]) * dt)
        touch = ok & (dist - reach <= slack)
        wall_slack = jnp.maximum(2.0 * tol * r, v_rest[:, None] * dt)
        lo = alive[:, None] & (x - r <= wall_slack)
        hi = alive[:, None] & (box - x - r <= wall_slack)
        return n, touch, lo, hi

    def _cancel(q, n, touch, lo, hi, mass, pi, pj):
        """Jacobi sweeps cancelling the approaching normal part of q at contacts.

        q is a per-body rate (velocity, or acceleration a - lam v). Walls cancel the
        component into them; a pair cancels n . (q_i - q_j) > 0 with equal and
        opposite changes split by mass, scaled by the inverse number of active
        contacts of the busier body. A body held by a wall, or by a held body,
        counts as immovable for its other contacts, so a stack of k bodies settles
        in k sweeps (PHYSICS.md 7.5, resting contact). Returns (q, the change of q
        by the walls (n, dim), the normal impulse-rate magnitude of each pair).
        """
        mi, mj = mass[pi], mass[pj]

        def sweep(_, carry):
            q, wall_dq, pair_fn, held = carry
            lo_act = lo & (q < 0)
            hi_act = hi & (q > 0)
            dq = jnp.where(lo_act | hi_act, -q, 0.0)
            q = q + dq
            wall_dq = wall_dq + dq
            press = _dot(n, q[pi] - q[pj])
            act = touch & (press > 0)
            hi_, hj_ = held[pi], held[pj]
            wi = jnp.where(hi_, 0.0, jnp.where(hj_, 1.0, mj / (mi + mj)))
            wj = jnp.where(hj_, 0.0, jnp.where(hi_, 1.0, mi / (mi + mj)))
            cnt = jnp.zeros((n_slots,), q.dtype).at[pi].add(act).at[pj].add(act)
            scale = 1.0 / jnp.maximum(jnp.maximum(cnt[pi], cnt[pj]), 1.0)
            amt = jnp.where(act, press * scale, 0.0)[:, None] * n
            q = q.at[pi].add(-wi[:, None] * amt).at[pj].add(wj[:, None] * amt)
            pair_fn = pair_fn + jnp.where(act, press * scale, 0.0) * jnp.where(
                hi_ & hj_, 0.0, mi * wi + jnp.where(hi_, mj, 0.0))
            held = held.at[pj].max(act & hi_).at[pi].max(act & hj_)
            return q, wall_dq, pair_fn, held

        carry = (q, jnp.zeros_like(q), jnp.zeros_like(mi), jnp.any(lo | hi, axis=-1))
        q, wall_dq, pair_fn, _ = jax.lax.fori_loop(0, config.projection_iterations,
                                                   sweep, carry)
        lo_act = lo & (q < 0)
        hi_act = hi & (q > 0)
        dq = jnp.where(lo_act | hi_act, -q, 0.0)
        return q + dq, wall_dq + dq, pair_fn

    def _support(c: _Carry, pi, pj, pvalid):
        """Resting contacts at the step start carry the accelerations pressing them.

        For touching bodies that approach slower than the resting speed scale, the
        part of the instantaneous acceleration a - lam v that would push them into
        each other (or into a wall) is cancelled by contact forces (:func:`_cancel`).
        Without it a stack sinks by g dt^2 / 2 per step and every resting contact
        costs a collision round.
        """
        # Only bodies actually in contact carry each other (no slack: a body resting a
        # hair above the floor falls onto it instead of hovering).
        n, touch, lo, hi = _contacts(c.x, c.radius, c.alive, 0.0 * c.v_rest, pi, pj,
                                     pvalid)
        v_n = _dot(n, c.v[pi] - c.v[pj])
        touch = touch & (jnp.abs(v_n) <= c.v_rest[pi] + c.v_rest[pj])
        slow = jnp.abs(c.v) <= c.v_rest[:, None]
        lo, hi = lo & slow, hi & slow
        drag = c.lam[:, None] * c.v

        def solve(acc):
            net, dq, fn = _cancel(acc - drag, n, touch, lo, hi, c.mass, pi, pj)
            return net + drag, c.mass[:, None] * dq, fn

        def skip(acc):
            return acc, jnp.zeros_like(acc), jnp.zeros_like(c.mass[pi])

        any_touch = jnp.any(touch) | jnp.any(lo) | jnp.any(hi)
        return jax.lax.cond(any_touch, solve, skip, c.acc)

    def _rest(x, v, radius, mass, alive, v_rest, pi, pj, pvalid):
        """Resting contacts at the step end: stop slow approaches (plastic).

        Touching bodies approaching slower than the resting speed scale get the
        normal impulses that stop the approach (:func:`_cancel`). Returns
        (v, impulse given by the walls).
        """
        n, touch, lo, hi = _contacts(x, radius, alive, v_rest, pi, pj, pvalid)
        v_n = _dot(n, v[pi] - v[pj])
        touch = touch & (v_n <= v_rest[pi] + v_rest[pj])
        slow = jnp.abs(v) <= v_rest[:, None]
        lo, hi = lo & slow, hi & slow

        def solve(v):
            v, dv, fn = _cancel(v, n, touch, lo, hi, mass, pi, pj)
            return v, mass[:, None] * dv, fn

        def skip(v):
            return v, jnp.zeros_like(v), jnp.zeros_like(mass[pi])

        any_touch = jnp.any(touch) | jnp.any(lo) | jnp.any(hi)
        return jax.lax.cond(any_touch, solve, skip, v)

    def _friction(params, x, v, w, radius, mass, alive, pi, pj, pvalid, j_wall, j_pair):
        """Coulomb friction at resting contacts, bounded by f times their normal impulse.

        ``j_wall`` (n, dim) and ``j_pair`` (k,) are the normal impulses the resting
        contacts carried over the step. The tangential impulse stops the contact-point
        slip when (2/7) m* |G_ct| <= f J_n, else slides with f J_n (PHYSICS.md 3),
        Jacobi over contacts (scaled by the inverse contact count). Returns (v, w,
        impulse given by the walls).
        """
        f = params.friction
        inv_i = radius / contact.inertia(mass, radius)
        # Walls, one axis at a time: normal -sign(J) e_k.
        wall_j = jnp.zeros_like(v)
        pair_on = pvalid & alive[pi] & alive[pj] & (j_pair > 0)
        cnt = jnp.zeros((n_slots,), v.dtype).at[pi].add(pair_on).at[pj].add(pair_on)
        cnt = cnt + jnp.sum(j_wall != 0, axis=-1)
        scale_b = 1.0 / jnp.maximum(cnt, 1.0)
        dv = jnp.zeros_like(v)
        dw = jnp.zeros_like(w)
        for k in range(dim):
            jn = jnp.abs(j_wall[:, k])
            normal = -jnp.sign(j_wall[:, k])[:, None] * jax.nn.one_hot(k, dim,
                                                                          dtype=v.dtype)
            g_c = v + radius[:, None] * contact.cross_wn(w, normal)
            g_ct = g_c - _dot(g_c, normal)[:, None] * normal
            jt = _stick_or_slide(g_ct, mass, f * jn) * scale_b[:, None]
            jt = jnp.where((jn > 0)[:, None], jt, 0.0)
            dv = dv + jt / mass[:, None]
            dw = dw + inv_i[:, None] * contact.cross_nj(normal, jt)
            wall_j = wall_j + jt
        d = x[pj] - x[pi]
        dist = contact.safe_norm(d)
        n = d / jnp.where(dist > 0, dist, 1.0)[:, None]
        g = v[pi] - v[pj]
        g_c = g + radius[pi][:, None] * contact.cross_wn(w[pi], n) + \
            radius[pj][:, None] * contact.cross_wn(w[pj], n)
        g_ct = g_c - _dot(g_c, n)[:, None] * n
        m_eff = contact.reduced(mass[pi], mass[pj])
        scale = jnp.minimum(scale_b[pi], scale_b[pj])
        jt = _stick_or_slide(g_ct, m_eff, f * j_pair) * scale[:, None]
        jt = jnp.where(pair_on[:, None], jt, 0.0)
        nxj = contact.cross_nj(n, jt)
        dv = dv.at[pi].add(jt / mass[pi][:, None]).at[pj].add(-jt / mass[pj][:, None])
        dw = dw.at[pi].add(inv_i[pi][:, None] * nxj).at[pj].add(inv_i[pj][:, None] * nxj)
        return v + dv, w + dw, jnp.sum(wall_j, axis=0)

    def _project(x, radius, mass, alive, pi, pj, pvalid):
        """Separate residual overlaps (mass-weighted: centre of mass unchanged)."""
        ok = pvalid & alive[pi] & alive[pj]
        tol = config.overlap_tolerance
        r = radius[:, None]

        def pair_overlap(x):
            d = x[pj] - x[pi]
            dist = contact.safe_norm(d)
            reach_ = radius[pi] + radius[pj]
            over = jnp.where(ok, reach_ - dist, 0.0)
            n = d / jnp.where(dist > 0, dist, 1.0)[:, None]
            return over, n, reach_

        over0, _, reach0 = pair_overlap(x)
        wall_over0 = jnp.maximum(jnp.maximum(r - x, x + r - box), 0.0)
        wall_over0 = jnp.where(alive[:, None], wall_over0, 0.0)
        rel_pair = over0 / reach0
        rel_wall = wall_over0 / r
        n_over = jnp.sum(rel_pair > tol, dtype=jnp.int32) + jnp.sum(rel_wall > tol,
                                                                dtype=jnp.int32)
        max_over = jnp.maximum(jnp.max(rel_pair, initial=0.0),
                               jnp.max(rel_wall, initial=0.0))
        wi = (mass[pj] / (mass[pi] + mass[pj]))

        def sweep(_, x):
            over, n, reach_ = pair_overlap(x)
            push = jnp.where(over > tol * reach_, over, 0.0)
            x = x.at[pi].add(-(push * wi)[:, None] * n)
            x = x.at[pj].add((push * (1.0 - wi))[:, None] * n)
            lo = jnp.minimum(x - r, 0.0)
            hi = jnp.maximum(x + r - box, 0.0)
            fix = alive[:, None] & ((-lo > tol * r) | (hi > tol * r))
            return jnp.where(fix, x - lo - hi, x)

        x = jax.lax.cond(
            n_over > 0,
            lambda x: jax.lax.fori_loop(0, config.projection_iterations, sweep, x),
            lambda x: x, x)
        return x, n_over.astype(jnp.int32), max_over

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


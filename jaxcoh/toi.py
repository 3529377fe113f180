"""Time of impact on the in-step path: wall roots and pair roots (docs/physics.md 9).

Every body flies along the parabola ``p(s) = x + u s + alpha s^2 / 2`` from its last
event (:mod:`jaxcoh.flight`). A wall event is the earliest root of the gap to a wall;
a pair event the earliest root of |d(s)| = r_i + r_j for the relative parabola
d(s) = d0 + d1 s + d2 s^2 / 2. The roots stay on the differentiable path (only the
clip to the step is straight-through), so gradients through a contact see the time
of impact and not a step boundary: this is what gives d(final)/d(initial) = -e.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxcoh import contact

INF = jnp.inf


def _dot(a, b):
    return jnp.sum(a * b, axis=-1)


def first_root(g0, g1, g2, smax, slack=0.0, dt=1.0, returns=False):
    """Earliest s in [0, smax] where the gap g0 + g1 s + g2 s^2 / 2 reaches 0.

    Returns inf when there is none. A touching or overlapping body (g0 <= 0) has its
    event at s = 0 if it approaches (g1 < 0) or is pressed on (g2 < 0) at rest
    (g1 <= 0) or before an overlap can open (disc < 0); approaches slower than
    1e-6 ``slack`` (a resting-speed scale, m/s) and accelerations below
    1e-6 ``slack / dt`` count as none, so round-off in a resting contact does not use
    up collision rounds.

    For g0 > 0 the root is taken in the form without cancellation: approaching
    (g1 < 0), 2 g0 / (sqrt(g1^2 - 2 g2 g0) - g1); moving away but pressed back
    (g1 >= 0, g2 < 0), (g1 + sqrt(g1^2 - 2 g2 g0)) / (-g2). (The first form on the
    second case divides round-off by round-off when g0 is a few ulps, right after a
    bounce, and found a spurious second impact.)

    ``returns``: a touching body moving away (g1 > 0) but pressed back (g2 < 0) has
    its event when it comes back, at (g1 + sqrt(g1^2 - 2 g2 g0)) / (-g2): the next
    bounce of a body that just bounced, inside the same step. Exact where the gap is
    a quadratic (walls); pairs take their roots from :func:`pair_toi`.
    """
    touching = g0 <= 0
    eps_v = 1e-6 * slack
    eps_a = eps_v / dt
    disc = g1 * g1 - 2.0 * g2 * g0
    # Overlapping (g0 < 0) and pressed back before the gap can open (its largest
    # value g0 + g1^2 / (2 |g2|) stays below 0, i.e. disc < 0) is an event now too:
    # an agglomerate that grew into a wall while moving out of it slowly.
    now = (g1 < -eps_v) | ((g2 < -eps_a) & ((g1 <= eps_v) | (disc < 0)))
    pos = disc > 0
    sq = jnp.where(pos, jnp.sqrt(jnp.where(pos, disc, 1.0)), 0.0)
    closing = g1 < 0
    den = jnp.where(closing, sq - g1, -g2)
    valid = (disc >= 0) & (den > 0)
    s = jnp.where(closing, 2.0 * g0, g1 + sq) / jnp.where(valid, den, 1.0)
    late = jnp.where(valid & (s <= smax), s, INF)
    # Moving away (g1 > 0), ``late`` is already the return root (g1 + sq) / (-g2).
    later = jnp.where(g1 > eps_v, late, INF) if returns else INF
    return jnp.where(touching, jnp.where(now, 0.0, later), late)


def wall_toi(x, u, alpha, radius, tp, alive, v_rest, box, dt):
    """Earliest wall event of every body: (absolute in-step time, wall index).

    The wall index is ``2 axis + side`` (side 0: the lower wall x_k = 0, side 1: the
    upper wall x_k = box_k); the time is inf when the body meets no wall in the step.
    """
    n, dim = x.shape
    r = radius[:, None]
    smax = (dt - tp)[:, None]
    slack = v_rest[:, None]
    lo = first_root(x - r, u, alpha, smax, slack, dt, returns=True)
    hi = first_root(box - r - x, -u, -alpha, smax, slack, dt, returns=True)
    s_all = jnp.stack([lo, hi], axis=-1).reshape(n, 2 * dim)
    s_all = jnp.where(alive[:, None], s_all, INF)
    which = jnp.argmin(s_all, axis=-1)
    s = jnp.take_along_axis(s_all, which[:, None], axis=-1)[:, 0]
    return tp + s, which


def relative_path(ri: dict, rj: dict):
    """Relative parabola d(s) = d0 + d1 s + d2 s^2 / 2 of pairs from the later of
    their two last events t0 (rows of :meth:`jaxcoh.flight.Deterministic.rows`).
    Returns (t0, d0, d1, d2)."""
    t0 = jnp.maximum(ri["tp"], rj["tp"])
    si = t0 - ri["tp"]
    sj = t0 - rj["tp"]
    xi = ri["x"] + ri["u"] * si[:, None] + 0.5 * ri["alpha"] * (si * si)[:, None]
    xj = rj["x"] + rj["u"] * sj[:, None] + 0.5 * rj["alpha"] * (sj * sj)[:, None]
    d1 = (rj["u"] + rj["alpha"] * sj[:, None]) - (ri["u"] + ri["alpha"] * si[:, None])
    return t0, xj - xi, d1, rj["alpha"] - ri["alpha"]


def pair_toi(d0, d1, d2, reach, smax, slack, dt):
    """Earliest s in [0, smax] at which |d(s)| = reach, inf if none (pairs).

    Touching or overlapping pairs use the local Taylor model of the gap (event now
    if they approach). Separated pairs take the root of |d(s)|^2 = R^2 on the
    parabolic relative path from two first guesses (the exact root of the straight
    path d0 + d1 s, and the Taylor model of the gap, which also sees
    curvature-driven contacts), refined by Newton and kept only if |d(s)| really
    reaches R: for travel per step comparable to R the Taylor model has roots for
    pairs that pass each other at a distance.
    """
    dist = contact.safe_norm(d0)
    safe_dist = jnp.where(dist > 0, dist, 1.0)
    n0 = d0 / safe_dist[:, None]
    g1 = _dot(n0, d1)
    g2 = _dot(n0, d2) + (_dot(d1, d1) - g1 * g1) / safe_dist
    gap = dist - reach
    s_taylor = first_root(gap, g1, g2, smax, slack, dt)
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

    return jnp.where(gap <= 0, s_taylor, jnp.minimum(refine(s_line), refine(s_taylor)))

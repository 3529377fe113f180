"""Bodies inside a step and their in-step flight (docs/physics.md 2, 9, 14).

Within a step every body flies from the time ``tp`` of its last event along a path
fixed at that event: the exact linear-drag flight for its velocity, and, for the
time-of-impact search, the parabola ``p(s) = x + u s + alpha s^2 / 2`` through the
flight's end points. A *path model* is chosen once from the config (:func:`resolve`):
:class:`Deterministic`, or :class:`Brownian` (with thermal forcing and, optionally,
Brownian-bridge contacts). No other phase asks ``config.brownian``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from jaxcoh import contact, fluid
from jaxcoh.params import BOLTZMANN


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Bodies:
    """In-step state of every slot: its path since its last event at time ``tp``.

    Attributes:
      x, v, w: position, velocity and spin at ``tp``.
      tp: time of the body's last event in the step, in [0, dt] (s).
      lam: drag rate (1/s); acc: constant acceleration of the flight (m/s^2).
      radius, mass, alive, n_primary: the slot's body.
      v_rest: resting-contact speed scale ``rest_factor |a - lam v| dt`` (m/s).
      xi: Brownian only: the step's standard normals, (2, n, dim).
      kt: Brownian only: k T (J).
    """

    x: jax.Array
    v: jax.Array
    w: jax.Array
    tp: jax.Array
    lam: jax.Array
    acc: jax.Array
    radius: jax.Array
    mass: jax.Array
    alive: jax.Array
    n_primary: jax.Array
    v_rest: jax.Array
    xi: jax.Array | None = None
    kt: jax.Array | None = None

    def replace(self, **kw) -> Bodies:
        return dataclasses.replace(self, **kw)


def take(tree, idx):
    """Rows ``idx`` of every per-slot array of a pytree."""
    return jax.tree.map(lambda a: a[idx], tree)


def started(alive, v, lam, acc):
    """The step start of the flight: (v, lam, acc) of the live bodies (zero in a dead
    slot) and |acc - lam v| (no gradient), the pressing acceleration the resting-speed
    scale reads. Forwards, column by column from :data:`jaxcoh.fluid.COLUMNS_FROM`
    bodies (the same values; :func:`jaxcoh.fluid.fly`)."""
    return fluid.forwards_by_columns(_started_by_columns, _started, v)(alive, v, lam, acc)


def _started(alive, v, lam, acc):
    v0 = jnp.where(alive[:, None], v, 0.0)
    lam = jnp.where(alive, lam, 0.0)
    acc = jnp.where(alive[:, None], acc, 0.0)
    return v0, lam, acc, contact.safe_norm(jax.lax.stop_gradient(acc - lam[:, None] * v0))


def _started_by_columns(alive, v, lam, acc):
    dim = v.shape[-1]
    lam = jnp.where(alive, lam, 0.0)
    vs = [jnp.where(alive, v[:, k], 0.0) for k in range(dim)]
    accs = [jnp.where(alive, acc[:, k], 0.0) for k in range(dim)]
    # The norm as _started takes it (a sum of the squares in another order rounds
    # differently in 3-D).
    push = jnp.stack([accs[k] - lam * vs[k] for k in range(dim)], axis=-1)
    press = contact.safe_norm(jax.lax.stop_gradient(push))
    return jnp.stack(vs, axis=-1), lam, jnp.stack(accs, axis=-1), press


def landed(alive, x0, xf, vf, box):
    """The step end of the flight: (x, v) of the live bodies (a dead slot keeps
    ``x0`` and gets v = 0) and whether a live one is outside the box. Forwards,
    column by column from :data:`jaxcoh.fluid.COLUMNS_FROM` bodies (the same
    values; :func:`jaxcoh.fluid.fly`)."""
    return fluid.forwards_by_columns(_landed_by_columns, _landed, xf)(alive, x0, xf, vf,
                                                                     box)


def _landed(alive, x0, xf, vf, box):
    a = alive[:, None]
    xf, vf = jnp.where(a, xf, x0), jnp.where(a, vf, 0.0)
    return xf, vf, jnp.any(a & ((xf < 0) | (xf > box)))


def _landed_by_columns(alive, x0, xf, vf, box):
    dim = xf.shape[-1]
    xs = [jnp.where(alive, xf[:, k], x0[:, k]) for k in range(dim)]
    vs = [jnp.where(alive, vf[:, k], 0.0) for k in range(dim)]
    out = [jnp.any(alive & ((xs[k] < 0) | (xs[k] > box[k]))) for k in range(dim)]
    return (jnp.stack(xs, axis=-1), jnp.stack(vs, axis=-1),
            functools.reduce(jnp.logical_or, out))


@dataclasses.dataclass(frozen=True)
class Deterministic:
    """The deterministic flight: exact drag flight, parabola through its end points.

    ``Flight`` rows (:meth:`rows`) hold what a body's position and velocity a time
    ``s`` after its last event need: x, u (slope), alpha (curvature), v, acc, lam.
    """

    dt: float
    box: tuple[float, ...]

    def slope(self, b: Bodies):
        """Initial slope u of each body's in-step parabola (its velocity here)."""
        return b.v

    def curvature(self, b: Bodies):
        """Constant acceleration alpha of the parabola through the flight's ends."""
        return fluid.path_curvature(b.v, b.lam, b.acc, self.dt - b.tp)

    def rows(self, b: Bodies) -> dict:
        """Per-slot path data; gather rows with :func:`take`."""
        return dict(x=b.x, u=self.slope(b), alpha=self.curvature(b), v=b.v, acc=b.acc,
                    lam=b.lam, tp=b.tp)

    def thermal(self, b_rows: dict, s):
        """Thermal (position, velocity) increments after time s (none here)."""
        return None

    def at(self, r: dict, s):
        """Position on the parabola and exact velocity a time s after the last event.

        ``r`` are rows from :meth:`rows`, s has their
        leading shape.
        """
        pos = r["x"] + r["u"] * s[:, None] + 0.5 * r["alpha"] * (s * s)[:, None]
        phi1, _, decay = fluid.flight_terms(r["lam"], s)
        vel = r["v"] * decay[:, None] + r["acc"] * phi1[:, None]
        noise = self.thermal(r, s)
        if noise is not None:
            vel = vel + noise[1]
        return pos, vel

    def finish(self, b: Bodies):
        """Exact flight of every body from its last event to the step end."""
        s = self.dt - b.tp
        return fluid.fly(b.x, b.v, b.lam, b.acc, s)

    def start(self, params, b: Bodies, key, fluid_u):
        """Draw the step's random numbers: returns (bodies, next key, bridge key);
        a deterministic path draws none."""
        return b, key, None

    def bridge(self, b: Bodies, cand, d0, d1, d2, reach, smax, ub):
        """Brownian-bridge contacts: none for a deterministic path."""
        return None


@dataclasses.dataclass(frozen=True)
class Brownian(Deterministic):
    """Thermal (Ornstein-Uhlenbeck) forcing on top of the drag flight (section 14).

    The step draws two standard normals per body and component from the carried key.
    After an event, the rest of the step reuses them for the time left: exact for a
    body without events, an approximation for a colliding one (its thermal increment
    is not conditioned on its earlier part).

    Attributes:
      rest_factor: the config's resting-contact factor (the resting-speed scale leaves
        out the thermal velocity: only the pressing acceleration a - lam u sets it).
      use_bridge: collide pairs whose Brownian path touches inside a step although
        the in-step path between its end points does not (:meth:`bridge`).
    """

    rest_factor: float = 2.0
    use_bridge: bool = True

    def _noise(self, b: Bodies, s):
        return fluid.ou_noise(b.lam, s, b.kt / b.mass, b.xi[0], b.xi[1])

    def _path(self, b: Bodies):
        s = self.dt - b.tp
        return fluid.brownian_path(b.v, b.lam, b.acc, s, self._noise(b, s)[0])

    def slope(self, b: Bodies):
        return self._path(b)[0]

    def curvature(self, b: Bodies):
        return self._path(b)[1]

    def rows(self, b: Bodies) -> dict:
        u, alpha = self._path(b)
        return dict(x=b.x, u=u, alpha=alpha, v=b.v, acc=b.acc, lam=b.lam, tp=b.tp,
                    s2=b.kt / b.mass, xi1=b.xi[0], xi2=b.xi[1])

    def thermal(self, r: dict, s):
        return fluid.ou_noise(r["lam"], s, r["s2"], r["xi1"], r["xi2"])

    def finish(self, b: Bodies):
        """Flight plus thermal increment to the step end; walls reflect the thermal
        excursion left after the step's events (the reflection principle)."""
        s = self.dt - b.tp
        xf, vf = fluid.fly(b.x, b.v, b.lam, b.acc, s)
        noise_x, noise_v = self._noise(b, s)
        xf, vf = xf + noise_x, vf + noise_v
        r = b.radius[:, None]
        box = jnp.asarray(self.box, xf.dtype)
        below, above = xf < r, xf > box - r
        xf = jnp.where(below, 2.0 * r - xf, jnp.where(above, 2.0 * (box - r) - xf, xf))
        vf = jnp.where(below, jnp.abs(vf), jnp.where(above, -jnp.abs(vf), vf))
        return xf, vf

    def start(self, params, b: Bodies, key, fluid_u):
        """Fresh normals from the carried key (reparameterised: differentiable in
        the temperature) and the resting-speed scale of a body moving with the air."""
        key, sub = jax.random.split(jax.random.wrap_key_data(key))
        n, dim = b.x.shape
        xi = jax.random.normal(sub, (2, n, dim), b.x.dtype)
        v_rest = self.rest_factor * self.dt * contact.safe_norm(
            jax.lax.stop_gradient(b.acc - b.lam[:, None] * fluid_u))
        b = b.replace(xi=xi, kt=BOLTZMANN * params.temperature, v_rest=v_rest)
        return b, jax.random.key_data(key), jax.random.fold_in(sub, 1)

    def bridge(self, b: Bodies, cand, d0, d1, d2, reach, smax, ub):
        """Time of a Brownian-bridge contact of each separated pair, inf if none.

        A pair whose in-step relative path misses contact may still have touched:
        the unresolved thermal part of the path (variance V per component,
        :func:`fluid.bridge_variance` of both bodies) is a Brownian bridge between
        the step's end points, and a bridge from heights h0 > 0 to h1 > 0 above a
        plane touches it with probability exp(-2 h0 h1 / V). The plane is the
        tangent plane of the contact sphere |d| = R at the point of the chord
        d0 -> d(smax) nearest the origin (every chord point is on its far side); the
        contact is drawn with the pair's uniform ``ub`` of the step and placed at
        that nearest point's time. Only pairs with no event earlier in the step are
        tested (once a body has collided, the rest of its step is no bridge).
        """
        if not self.use_bridge:
            return None
        pi, pj = cand.i, cand.j
        d_end = d0 + d1 * smax[:, None] + 0.5 * d2 * (smax * smax)[:, None]
        q = d_end - d0
        qq = jnp.sum(q * q, axis=-1)
        frac = jnp.clip(-jnp.sum(d0 * q, axis=-1) / jnp.where(qq > 0, qq, 1.0), 0.0, 1.0)
        near = d0 + frac[:, None] * q
        n_near = near / contact.safe_norm(near)[:, None]
        h0 = jnp.sum(n_near * d0, axis=-1) - reach
        h1 = jnp.sum(n_near * d_end, axis=-1) - reach
        var = (fluid.bridge_variance(b.lam[pi], smax, b.kt / b.mass[pi])
               + fluid.bridge_variance(b.lam[pj], smax, b.kt / b.mass[pj]))
        arg = 2.0 * jnp.maximum(h0, 0.0) * jnp.maximum(h1, 0.0) / jnp.where(
            var > 0, var, 1.0)
        prob = jnp.where(var > 0, jnp.exp(-arg), 0.0)
        fresh = (b.tp[pi] == 0) & (b.tp[pj] == 0)
        hit = fresh & (jax.lax.stop_gradient(ub) < jax.lax.stop_gradient(prob))
        return jnp.where(hit, jax.lax.stop_gradient(frac * smax), jnp.inf)


def resolve(config):
    """The path model of ``config``: :class:`Brownian` or :class:`Deterministic`."""
    if config.brownian:
        return Brownian(dt=config.dt, box=config.box, rest_factor=config.rest_factor,
                        use_bridge=config.brownian_bridge)
    return Deterministic(dt=config.dt, box=config.box)

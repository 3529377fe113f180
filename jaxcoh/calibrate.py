"""Calibration: fit :class:`jaxcoh.Params` to data by gradient descent (PHYSICS.md 9, 12).

The pieces, each small and explicit:

* :class:`Parametrization` frees any subset of ``Params`` in unconstrained form: ``log``
  for positive values, ``logit`` for values in (0, 1) (``restitution``, ``porosity``),
  a scaled logit for ``poisson_ratio`` in (-1, 0.5), identity for vectors. The name
  ``cohesion_strength`` (alias ``kappa``) fits kappa = A / D_c^2 directly (``hamaker``
  is set to kappa D_c^2 with the base D_c).
* :class:`Problem`: weighted residuals ``(model - data) / sigma`` of one observable,
  built from a data table by :func:`trajectory_problem` (heights or positions against
  time: e, drag), :func:`rebound_problem` (rebound against impact speed, particle-wall:
  e; particle-particle: e and cohesion, linear in A / D_c^2), :func:`agglomeration_problem`
  (accumulated merges against time through the relaxed count ``merges_soft``, optionally
  averaged over an ensemble) and :func:`windowed_problem` (multiple shooting: windows
  restarted from observed states, for long or chaotic runs; with hard merges compare
  only the bodies that are the same in model and data,
  ``observable="velocity_matched"``, :func:`matched_velocity`). :func:`combine` joins
  them.
* :func:`fit`: optax Adam (default, decaying learning rate) or L-BFGS, several starts at
  once with ``vmap``, stop on tolerance, full loss history.
* :func:`uncertainty`: Gauss-Newton information at the optimum: standard errors, 95 %
  intervals, correlations, eigen-decomposition and a plain report of the directions the
  data do not determine (the A-D_c ridge; the combination with E*).
* :func:`calibrate_cli`: the ``jaxcoh calibrate CASE.toml DATA.csv --fit ...`` command.

The data-table format (CSV with units in the header) is described in
``calibration/README.md`` and read by :func:`read_table`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxcoh.config import Config
from jaxcoh.errors import ConfigError, Status
from jaxcoh.params import Params
from jaxcoh.simulate import rollout
from jaxcoh.state import ParticleState, init_state
from jaxcoh.step import make_step

#: Short names accepted wherever a parameter is named.
ALIASES = {
    "e": "restitution",
    "f": "friction",
    "A": "hamaker",
    "D_c": "contact_distance",
    "E": "youngs_modulus",
    "kappa": "cohesion_strength",
    "drag": "fluid_viscosity",
}
KAPPA = "cohesion_strength"
_UNIT = ("restitution", "porosity")
_IDENTITY = ("gravity", "fluid_velocity")
_FIELDS = tuple(f.name for f in dataclasses.fields(Params))
_ERROR_BITS = (Status.NEIGHBOR_OVERFLOW | Status.PAIR_OVERFLOW | Status.NONFINITE
               | Status.OUTSIDE_BOX | Status.CUTOFF_TOO_SMALL)


def canonical(name: str) -> str:
    """The ``Params`` field (or ``cohesion_strength``) a user-facing name stands for."""
    name = ALIASES.get(name.strip(), name.strip())
    if name not in _FIELDS and name != KAPPA:
        raise ConfigError(f"cannot fit {name!r}: not a Params field; known: "
                          f"{sorted(_FIELDS + (KAPPA,))} or aliases {sorted(ALIASES)}")
    return name


# ------------------------------------------------------------------ parametrization
def _transform(name: str) -> str:
    if name in _UNIT:
        return "logit"
    if name == "poisson_ratio":
        return "logit_poisson"
    if name in _IDENTITY:
        return "identity"
    return "log"


def _forward(kind, z):
    """Unconstrained z -> natural value."""
    if kind == "log":
        return jnp.exp(z)
    if kind == "logit":
        return jax.nn.sigmoid(z)
    if kind == "logit_poisson":
        return -1.0 + 1.5 * jax.nn.sigmoid(z)
    return z


def _inverse(kind, p):
    """Natural value -> unconstrained z."""
    p = jnp.asarray(p)
    if kind == "log":
        return jnp.log(p)
    if kind == "logit":
        return jnp.log(p) - jnp.log1p(-p)
    if kind == "logit_poisson":
        u = (p + 1.0) / 1.5
        return jnp.log(u) - jnp.log1p(-u)
    return p


@dataclasses.dataclass(frozen=True)
class Parametrization:
    """Which parameters are free and how they map to an unconstrained vector z.

    Attributes:
      names: canonical names (``Params`` fields or ``cohesion_strength``).
      sizes: number of entries of z each name takes (1 for scalars, dim for vectors).
    """

    names: tuple[str, ...]
    sizes: tuple[int, ...]

    @classmethod
    def create(cls, names: Sequence[str], params: Params) -> Parametrization:
        canon = tuple(canonical(n) for n in names)
        if len(set(canon)) != len(canon):
            raise ConfigError(f"fit names {list(names)} repeat a parameter")
        if KAPPA in canon and "hamaker" in canon:
            raise ConfigError("fit either cohesion_strength (kappa) or hamaker, not both")
        sizes = tuple(1 if n == KAPPA else int(np.size(getattr(params, n)))
                      for n in canon)
        return cls(canon, sizes)

    @property
    def size(self) -> int:
        return sum(self.sizes)

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(k for n, s in zip(self.names, self.sizes, strict=True)
                     for k in [_transform(n)] * s)

    @property
    def labels(self) -> list[str]:
        out = []
        for n, s in zip(self.names, self.sizes, strict=True):
            out += [n] if s == 1 else [f"{n}[{k}]" for k in range(s)]
        return out

    def natural(self, params: Params) -> np.ndarray:
        """The free values of ``params`` (flat, natural units)."""
        vals = []
        for n in self.names:
            v = params.cohesion_strength if n == KAPPA else getattr(params, n)
            vals.append(jnp.ravel(v))
        return jnp.concatenate(vals)

    def to_z(self, params: Params) -> jax.Array:
        """Unconstrained vector of the free values of ``params``."""
        nat = self.natural(params)
        return jnp.stack([_inverse(k, nat[i]) for i, k in enumerate(self.kinds)])

    def values(self, z) -> jax.Array:
        """Natural values of z (flat)."""
        return jnp.stack([_forward(k, z[i]) for i, k in enumerate(self.kinds)])

    def to_params(self, z, base: Params) -> Params:
        """``base`` with the free values replaced by those of z (jit/grad-safe)."""
        vals = self.values(z)
        changes = {}
        i = 0
        for n, s in zip(self.names, self.sizes, strict=True):
            v = vals[i:i + s]
            i += s
            if n == KAPPA:
                changes["hamaker"] = v[0] * base.contact_distance ** 2
            else:
                ref = getattr(base, n)
                changes[n] = jnp.reshape(v, jnp.shape(ref)).astype(jnp.result_type(ref))
        if "contact_distance" in changes and KAPPA in self.names:
            d = changes["contact_distance"]
            changes["hamaker"] = vals[self.names.index(KAPPA)] * d ** 2
        return base.replace(**changes)

    def log_gradient(self) -> np.ndarray:
        """d ln(natural value) / dz at unit scale: 1 for log entries, else 0.

        (Used to express eigen-directions as powers of the parameters.)
        """
        return np.array([1.0 if k == "log" else 0.0 for k in self.kinds])


# ------------------------------------------------------------------ problems
@dataclasses.dataclass(frozen=True)
class Problem:
    """One observable against its data.

    Attributes:
      predict: ``predict(params) -> model values at the data points`` (jit-able).
      x: independent variable of each data point (host), for plots.
      y: observed values (host).
      sigma: one standard deviation of each observation, or None (unknown: the
        residual scale is then estimated from the fit, PHYSICS.md 12).
      name, xlabel, ylabel: for reports.
      mask: optional ``mask(params) -> bool per data point``: the points the model
        is compared at (``windowed_problem(observable="velocity_matched")``: bodies
        that are the same in model and data); the others have residual exactly zero.
      scale: residual scale used when sigma is None (rms of y).
    """

    predict: Callable[[Params], jax.Array]
    x: np.ndarray
    y: np.ndarray
    sigma: np.ndarray | None
    name: str = "data"
    xlabel: str = "x"
    ylabel: str = "y"
    mask: Callable[[Params], jax.Array] | None = None

    @property
    def scale(self) -> np.ndarray:
        if self.sigma is not None:
            return np.broadcast_to(np.asarray(self.sigma, float), self.y.shape)
        rms = float(np.sqrt(np.mean(np.square(self.y)))) or 1.0
        return np.full(self.y.shape, rms)

    @property
    def known_sigma(self) -> bool:
        return self.sigma is not None

    def residuals(self, params: Params) -> jax.Array:
        """(model - data) / sigma (or / rms(data) when sigma is unknown)."""
        return (self.predict(params) - jnp.asarray(self.y)) / jnp.asarray(self.scale)


@dataclasses.dataclass(frozen=True)
class Combined:
    """Several problems fitted together (residuals concatenated)."""

    problems: tuple[Problem, ...]

    @property
    def known_sigma(self) -> bool:
        return all(p.known_sigma for p in self.problems)

    @property
    def y(self) -> np.ndarray:
        return np.concatenate([p.y for p in self.problems])

    def residuals(self, params: Params) -> jax.Array:
        return jnp.concatenate([p.residuals(params) for p in self.problems])


def combine(*problems: Problem) -> Combined:
    """Fit several observables at once (each weighted by its own sigma)."""
    return Combined(tuple(problems))


def _as_sigma(sigma, y):
    if sigma is None:
        return None
    s = np.broadcast_to(np.asarray(sigma, float), np.shape(y)).copy()
    if np.any(s <= 0) or not np.all(np.isfinite(s)):
        raise ConfigError("sigma must be finite and > 0 for every data point")
    return s


def _check_status(status, what: str):
    status = Status(int(np.bitwise_or.reduce(np.ravel(np.asarray(status)))))
    if status & _ERROR_BITS:
        from jaxcoh.errors import describe_status

        raise ConfigError(f"{what}: the model run reports {describe_status(status)}; "
                          "raise Config capacities or lower dt before calibrating")


def trajectory_problem(config: Config, params: Params, state: ParticleState, times,
                       values, particle=0, axis=1, sigma=None, nbrs=None,
                       name="height") -> Problem:
    """Positions against time (a bouncing or settling particle): e, drag, ...

    The model runs from ``state`` for ``ceil(max(times) / dt)`` steps, recording the
    position of slot ``particle`` along ``axis`` every step, and is linearly
    interpolated at ``times``.

    Args:
      config, params, state: the simulation of the experiment (params: the start).
      times: (n,) observation times (s) from the start of ``state``.
      values: (n,) observed coordinate (m). ``particle``/``axis``: scalar or (n,).
      sigma: measurement standard deviation (m), scalar or (n,), or None.
    """
    times = np.asarray(times, float)
    values = np.asarray(values, float)
    n_steps = max(1, int(math.ceil(times.max() / config.dt - 1e-9)))
    nbrs = nbrs if nbrs is not None else _allocate(config, state)
    step = make_step(config)
    part = jnp.broadcast_to(jnp.asarray(particle), times.shape)
    ax = jnp.broadcast_to(jnp.asarray(axis), times.shape)
    grid = config.dt * np.arange(n_steps + 1)

    def observe(s, tot):
        return dict(x=s.position, status=tot.status)

    def run(p):
        _, _, _, rec = rollout(step, p, state, nbrs, n_steps, 1, observe)
        return rec

    def predict(p):
        x = jnp.concatenate([state.position[None], run(p)["x"]])  # (T+1, cap, dim)
        series = x[:, part, ax]  # (T+1, n)
        return jax.vmap(lambda col, t: jnp.interp(t, jnp.asarray(grid), col),
                        in_axes=(1, 0))(series, jnp.asarray(times))

    _check_status(jax.jit(run)(params)["status"], "trajectory_problem")
    return Problem(jax.jit(predict), times, values, _as_sigma(sigma, values), name,
                   "time (s)", "position (m)")


def _allocate(config, state):
    from jaxcoh.neighbors import allocate

    return allocate(config, state)


def rebound_setup(kind: str, impact_speed, radius: float, dim: int = 2,
                  cohesion: str = "consistent", dt: float | None = None, dtype=None):
    """One collision per impact speed, all at once: ``(config, states, n_steps)``.

    ``kind="wall"``: a sphere of ``radius`` flies at the floor at ``impact_speed``;
    ``kind="pair"``: two equal spheres approach head-on along x at relative speed
    ``impact_speed``. The gap is half a step of travel, so the impact is mid-step;
    gravity and fluid are switched off in :func:`rebound_params` (the data are the
    speeds just before and just after contact). ``criterion="none"``: a collision
    that would stick ends with zero rebound, so use speeds above v_crit.
    """
    v = np.asarray(impact_speed, float)
    if np.any(v <= 0):
        raise ConfigError("impact speeds must be > 0 (m/s)")
    r = float(radius)
    box = 40.0 * r
    dt = dt or float(r / v.max())  # a radius of travel per step at the fastest
    cap = 1 if kind == "wall" else 2
    if kind not in ("wall", "pair"):
        raise ConfigError(f"rebound kind={kind!r}: 'wall' or 'pair'")
    config = Config(dim=dim, box=(box,) * dim, dt=dt, capacity=cap, drag="none",
                    cohesion=cohesion, criterion="none", n_rounds=2, wall_rounds=1)
    p0 = Params.tio2(dim)
    states = []
    for vk in v:
        gap = 0.5 * vk * dt
        c = np.full(dim, box / 2)
        if kind == "wall":
            pos = c[None].copy()
            pos[0, 1] = r + gap
            vel = np.zeros((1, dim))
            vel[0, 1] = -vk
        else:
            pos = np.stack([c, c])
            pos[0, 0] -= r + gap / 2
            pos[1, 0] += r + gap / 2
            vel = np.zeros((2, dim))
            vel[0, 0] = vk / 2
            vel[1, 0] = -vk / 2
        states.append(init_state(config, p0, pos, r, velocity=vel, dtype=dtype))
    batched = jax.tree.map(lambda *a: jnp.stack(a), *states)
    return config, batched, 2


def rebound_params(params: Params) -> Params:
    """``params`` with gravity and fluid switched off (the collision alone)."""
    return params.replace(gravity=jnp.zeros_like(params.gravity),
                          fluid_viscosity=jnp.zeros_like(params.fluid_viscosity),
                          fluid_density=jnp.zeros_like(params.fluid_density))


def rebound_problem(kind: str, impact_speed, rebound_speed, radius: float, sigma=None,
                    dim: int = 2, cohesion: str = "consistent", mass=None,
                    name=None) -> Problem:
    """Rebound speed against impact speed: wall -> e; pair -> e and A / D_c^2.

    Pair rebound: v_n+ = e v_n - J_c / m* with J_c ~ A / D_c^2 E*^(-2/5) (PHYSICS.md
    4, 12); wall: v_n+ = e v_n (no cohesion at walls). Each speed is its own short
    simulation (vmapped), so the model is the engine itself, TOI and all.

    Args:
      kind: ``"wall"`` or ``"pair"``.
      impact_speed: (n,) normal approach speeds (m/s), relative speed for a pair.
      rebound_speed: (n,) observed separation speeds after contact (m/s).
      radius: particle radius (m). sigma: (m/s) scalar or (n,), or None.
    """
    config, states, n_steps = rebound_setup(kind, impact_speed, radius, dim, cohesion)
    if mass is not None:
        states = states.replace(mass=jnp.full_like(states.mass, mass))
    nbrs = _allocate(config, jax.tree.map(lambda a: a[0], states))
    step = make_step(config)

    def one(p, s):
        s, _, tot, _ = rollout(step, p, s, nbrs, n_steps)
        if kind == "wall":
            out = s.velocity[0, 1]
        else:
            out = s.velocity[1, 0] - s.velocity[0, 0]
        return out, tot.status

    def run(p):
        return jax.vmap(one, in_axes=(None, 0))(rebound_params(p), states)

    def predict(p):
        return run(p)[0]

    y = np.asarray(rebound_speed, float)
    return Problem(jax.jit(predict), np.asarray(impact_speed, float), y,
                   _as_sigma(sigma, y), name or f"rebound_{kind}",
                   "impact speed (m/s)", "rebound speed (m/s)")


def _soft_observe(s, tot):
    return dict(soft=tot.merges_soft, merges=tot.merges, status=tot.status,
                n_alive=s.n_alive)


def agglomeration_problem(config: Config, params: Params, state: ParticleState, times,
                          counts, sigma=None, record_every: int = 1, nbrs=None,
                          ensemble: bool = False, name="merges") -> Problem:
    """Accumulated agglomeration events against time, through the relaxed criterion.

    The model observable is the cumulative ``merges_soft`` (sum of
    sigmoid(stick margin / stick_temperature) over pair collisions): differentiable in
    A, D_c, e and E*, while the hard merge count has zero gradient almost everywhere
    (PHYSICS.md 9, failure 4). With ``ensemble=True`` ``state`` carries a leading
    member axis and the observable is the ensemble mean (its gradient stays
    informative where one chaotic trajectory's does not).

    Args:
      times: (n,) times (s); counts: (n,) observed cumulative merges (-).
      record_every: steps between model records (times are interpolated).
    """
    times = np.asarray(times, float)
    counts = np.asarray(counts, float)
    step = make_step(config)
    n_steps = int(math.ceil(times.max() / (config.dt * record_every) - 1e-9)) * \
        record_every
    first = jax.tree.map(lambda a: a[0], state) if ensemble else state
    nbrs = nbrs if nbrs is not None else _allocate(config, first)
    grid = jnp.asarray(config.dt * record_every * np.arange(n_steps // record_every + 1))

    def one(p, s):
        _, _, _, rec = rollout(step, p, s, nbrs, n_steps, record_every, _soft_observe)
        return rec

    def run(p):
        return jax.vmap(one, in_axes=(None, 0))(p, state) if ensemble else one(p, state)

    def predict(p):
        soft = run(p)["soft"]
        if ensemble:
            soft = jnp.mean(soft, axis=0)
        series = jnp.concatenate([jnp.zeros((1,), soft.dtype), soft])
        return jnp.interp(jnp.asarray(times), grid, series)

    _check_status(jax.jit(run)(params)["status"], "agglomeration_problem")
    return Problem(jax.jit(predict), times, counts, _as_sigma(sigma, counts), name,
                   "time (s)", "accumulated merges (-)")


def matched_velocity(velocity, alive, n_primary, obs_velocity, obs_alive,
                     obs_n_primary):
    """Model velocities of the bodies that are the same in model and data.

    A slot is *matched* when it is alive in both and holds the same number of
    primaries (``n_primary``): the same body, as a camera tracking particles would
    pair them. A body whose merge history differs (a collision that stuck in one and
    rebounded in the other) is not comparable, and its velocity is not a smooth
    function of the parameters across that decision.

    Args:
      velocity, alive, n_primary: the model's slots, (..., cap, dim), (..., cap).
      obs_velocity, obs_alive, obs_n_primary: the observed slots, same shapes.

    Returns:
      ``(v, match)``: ``v`` is the model velocity where matched and the observed
      velocity elsewhere (so that residual is exactly zero and carries no gradient);
      ``match`` is the (..., cap) boolean mask.
    """
    match = alive & obs_alive & (n_primary == obs_n_primary)
    return jnp.where(match[..., None], velocity, obs_velocity), match


def windowed_problem(config: Config, params: Params, starts: ParticleState,
                     window_steps: int, observed, observable="merges", sigma=None,
                     nbrs=None, times=None, name="windowed", alive=None,
                     n_primary=None) -> Problem:
    """Multiple shooting: each window restarts the model from an observed state.

    For long or chaotic runs the gradient of one full-horizon trajectory grows
    exponentially with the number of collisions (DESIGN.md, Differentiability); a loss
    over short windows, each started from the state observed at its start, keeps the
    gradient to the few events inside a window.

    Args:
      starts: a batched :class:`ParticleState` (leading axis: windows), the observed
        states at the window starts.
      window_steps: steps per window.
      observed: (k, ...) observed values at the window ends; for
        ``"velocity_matched"`` either the batched observed end states
        (:class:`ParticleState`) or (k, cap, dim) velocities with ``alive`` and
        ``n_primary``.
      observable: ``"merges"`` (merges in the window, modelled by ``merges_soft``),
        ``"velocity"`` (velocities of all slots, dead slots zero),
        ``"velocity_matched"`` (velocities of the bodies that are the same in model
        and data, :func:`matched_velocity`; every other slot has residual exactly
        zero) or a callable ``f(state_end, totals) -> array``.
        With hard merges use ``"velocity_matched"`` and short windows: ``"velocity"``
        compares a merged body with two separate ones wherever a stick decision
        differs between model and data (collisions with an approach speed between
        the two v_crit), a large residual that jumps with the parameters. Between
        such decisions a rebound is linear in e and kappa (PHYSICS.md 12), so the
        matched loss is near-quadratic in them.
      alive, n_primary: (k, cap) observed slots at the window ends (only for
        ``"velocity_matched"`` with array ``observed``).
      times: window start times for plots (default: window index).

    Returns:
      a :class:`Problem`; for ``"velocity_matched"`` its ``mask(params)`` says which
      data points are compared.
    """
    step = make_step(config)
    if nbrs is None:
        nbrs = _allocate(config, jax.tree.map(lambda a: a[0], starts))
    k = len(jax.tree.leaves(starts)[0])
    mask = None
    if observable == "velocity_matched":
        if isinstance(observed, ParticleState):
            alive, n_primary = observed.alive, observed.n_primary
            observed = observed.velocity
        if alive is None or n_primary is None:
            raise ConfigError("observable='velocity_matched' needs the observed alive "
                              "and n_primary of the window ends (or observed end "
                              "states)")
        o_alive = jnp.asarray(alive, bool).reshape(k, -1)
        o_nprim = jnp.asarray(n_primary).reshape(k, -1)
        o_vel = jnp.where(o_alive[..., None], jnp.asarray(observed, float).reshape(
            k, o_alive.shape[1], -1), 0.0)
        observed = o_vel

        def obs(s, tot, o):
            v, m = matched_velocity(s.velocity, s.alive, s.n_primary, *o)
            return v.ravel(), jnp.repeat(m, v.shape[-1])

        extra = (o_vel, o_alive, o_nprim)
    elif observable == "merges":
        def obs(s, tot, o):
            return tot.merges_soft, None
        extra = None
    elif observable == "velocity":
        def obs(s, tot, o):
            return jnp.where(s.alive[:, None], s.velocity, 0.0).ravel(), None
        extra = None
    elif callable(observable):
        def obs(s, tot, o):
            return observable(s, tot), None
        extra = None
    else:
        raise ConfigError(f"observable={observable!r}: 'merges', 'velocity', "
                          "'velocity_matched' or a callable")

    def one(p, s, o):
        s, _, tot, _ = rollout(step, p, s, nbrs, window_steps)
        val, m = obs(s, tot, o)
        return val, m, tot.status

    @jax.jit
    def run(p):
        return jax.vmap(one, in_axes=(None, 0, 0 if extra is not None else None))(
            p, starts, extra)

    # One compiled forward run serves the status check, predict and mask.
    def predict(p):
        return jnp.ravel(run(p)[0])

    if extra is not None:
        def mask(p):
            return jnp.ravel(run(p)[1])

    _check_status(run(params)[2], "windowed_problem")
    y = np.ravel(np.asarray(observed, float))
    x = np.asarray(times, float) if times is not None else np.arange(k, dtype=float)
    x = np.repeat(x, y.size // k)
    return Problem(predict, x, y, _as_sigma(sigma, y), name, "window start",
                   observable if isinstance(observable, str) else "y", mask)


# ------------------------------------------------------------------ fitting
@dataclasses.dataclass
class FitResult:
    """What :func:`fit` returns.

    Attributes:
      params: the best fitted :class:`Params`.
      estimate: dict name -> fitted value (natural units; vectors as lists).
      z: best unconstrained vector; z_starts: (n_starts, p) starts; z_all: ends.
      loss: best loss 0.5 mean(r^2); losses: (n_starts,) final losses.
      history: (n_starts, max_steps) loss per iteration (NaN after the stop).
      n_iter: (n_starts,) iterations used; converged: (n_starts,) stopped on tol.
      best: index of the best start. parametrization: the free parameters.
      uncertainty: :class:`Uncertainty` at the optimum (None if not computed).
    """

    params: Params
    estimate: dict
    z: np.ndarray
    z_starts: np.ndarray
    z_all: np.ndarray
    loss: float
    losses: np.ndarray
    history: np.ndarray
    n_iter: np.ndarray
    converged: np.ndarray
    best: int
    parametrization: Parametrization
    uncertainty: Uncertainty | None = None

    def report(self) -> str:
        head = (f"fit: loss {self.loss:.4g} after {int(self.n_iter[self.best])} "
                f"iterations (best of {len(self.losses)} starts; converged: "
                f"{bool(self.converged[self.best])})")
        if self.uncertainty is None:
            return head + "\n" + "\n".join(f"  {k} = {v}" for k, v in
                                           self.estimate.items())
        return head + "\n" + self.uncertainty.report()


def _optimizer(name: str, learning_rate: float, max_steps: int):
    if name == "adam":
        sched = optax.exponential_decay(learning_rate, transition_steps=max_steps,
                                        decay_rate=1e-2)
        return optax.adam(sched)
    if name == "lbfgs":
        return optax.lbfgs()
    raise ConfigError(f"optimizer={name!r}: 'adam' or 'lbfgs'")


def fit(problem, params: Params, free: Sequence[str], *, optimizer: str = "adam",
        learning_rate: float = 0.05, max_steps: int = 500, tol: float = 1e-14,
        gtol: float = 1e-10, rtol: float = 0.0, n_starts: int = 1,
        spread: float = 0.3, starts=None, seed: int = 0,
        polish: int = 0, with_uncertainty: bool = True) -> FitResult:
    """Fit the free parameters to ``problem`` by gradient descent.

    Minimises 0.5 mean(r^2) of the weighted residuals over the unconstrained vector z
    (:class:`Parametrization`). All starts run at once (``vmap`` over a
    ``lax.while_loop``); each stops when the loss is below ``tol``, the gradient norm
    below ``gtol``, or (``rtol > 0``) the relative loss change below ``rtol``.

    Args:
      problem: a :class:`Problem` or :func:`combine` of several.
      params: base parameters; the free ones are the (first) starting point.
      free: names to fit (``Params`` fields, ``cohesion_strength``/``kappa``, aliases).
      optimizer: ``"adam"`` (learning rate decaying 100x over ``max_steps``) or
        ``"lbfgs"`` (optax.lbfgs with its zoom line search).
      n_starts: starts: the given point plus ``n_starts - 1`` random ones,
        ``z + spread * N(0, 1)`` (``spread`` in unconstrained units, ~30 % for logs).
      starts: explicit list of starting :class:`Params` (overrides n_starts).
      polish: Levenberg-Marquardt (damped Gauss-Newton) steps on the residuals after
        the first-order optimiser, for every start (0: none). Adam gets close fast
        but jitters at the learning-rate scale; a few Gauss-Newton steps finish it.

    Returns:
      :class:`FitResult` (with :func:`uncertainty` at the best optimum).
    """
    par = Parametrization.create(free, params)
    if starts is not None:
        z0 = jnp.stack([par.to_z(s) for s in starts])
    else:
        zc = par.to_z(params)
        noise = jax.random.normal(jax.random.PRNGKey(seed), (n_starts - 1, par.size),
                                  zc.dtype)
        z0 = jnp.concatenate([zc[None], zc[None] + spread * noise])

    def loss_fn(z):
        r = problem.residuals(par.to_params(z, params))
        return 0.5 * jnp.mean(r * r)

    def res_fn(z):
        return problem.residuals(par.to_params(z, params))

    opt = _optimizer(optimizer, learning_rate, max_steps)
    value_and_grad = (optax.value_and_grad_from_state(loss_fn) if optimizer == "lbfgs"
                      else jax.value_and_grad(loss_fn))

    def run_one(z):
        state = opt.init(z)
        hist = jnp.full((max_steps,), jnp.nan, z.dtype)

        def cond(c):
            k, _, _, _, done, _ = c
            return (k < max_steps) & ~done

        def body(c):
            k, z, state, prev, _, hist = c
            if optimizer == "lbfgs":
                val, g = value_and_grad(z, state=state)
                upd, state = opt.update(g, state, z, value=val, grad=g, value_fn=loss_fn)
            else:
                val, g = value_and_grad(z)
                upd, state = opt.update(g, state, z)
            gnorm = jnp.sqrt(jnp.sum(g * g))
            done = (val <= tol) | (gnorm <= gtol) | ~jnp.isfinite(val)
            if rtol > 0:
                done = done | ((k > 5) & (jnp.abs(prev - val) <= rtol * jnp.abs(val)))
            z_new = jnp.where(done, z, optax.apply_updates(z, upd))
            hist = hist.at[k].set(val)
            return k + 1, z_new, state, val, done, hist

        c0 = (jnp.zeros((), jnp.int32), z, state, jnp.asarray(jnp.inf, z.dtype),
              jnp.zeros((), bool), hist)
        k, z, _, _, done, hist = jax.lax.while_loop(cond, body, c0)
        if polish:  # one traced LM step, looped (an unrolled loop multiplies the model)
            z = jax.lax.fori_loop(0, polish, lambda _, z: _lm_step(res_fn, loss_fn, z), z)
        return z, loss_fn(z), hist, k, done

    z_all, losses, hist, n_iter, done = jax.jit(jax.vmap(run_one))(z0)
    losses = np.asarray(losses)
    finite = np.where(np.isfinite(losses), losses, np.inf)
    best = int(np.argmin(finite))
    z_best = z_all[best]
    fitted = par.to_params(z_best, params)
    res = FitResult(
        params=fitted, estimate=_estimate(par, z_best), z=np.asarray(z_best),
        z_starts=np.asarray(z0), z_all=np.asarray(z_all), loss=float(losses[best]),
        losses=losses, history=np.asarray(hist), n_iter=np.asarray(n_iter),
        converged=np.asarray(done), best=best, parametrization=par)
    if with_uncertainty:
        res.uncertainty = uncertainty(problem, fitted, par.names)
    return res


def _lm_step(res_fn, loss_fn, z, damping=(1e-6, 1e-3, 1e-1, 1.0)):
    """One Levenberg-Marquardt step: the best of a few dampings (never worse).

    The residuals come with their Jacobian (one forward-mode pass) and the dampings are
    tried in a ``lax.scan``, so the model appears twice in the traced step, not once
    per damping.
    """
    def with_value(z):
        r = res_fn(z)
        return r, r

    jac, r = jax.jacfwd(with_value, has_aux=True)(z)
    jtj = jac.T @ jac
    g = jac.T @ r
    diag = jnp.diag(jtj) + 1e-30

    def trial(best, mu):
        best_z, best_l = best
        zn = z + jnp.linalg.solve(jtj + mu * jnp.diag(diag), -g)
        ln = loss_fn(zn)
        better = jnp.isfinite(ln) & (ln < best_l)
        return (jnp.where(better, zn, best_z), jnp.where(better, ln, best_l)), None

    (best_z, _), _ = jax.lax.scan(trial, (z, 0.5 * jnp.mean(r * r)),
                                  jnp.asarray(damping, z.dtype))
    return best_z


def _estimate(par: Parametrization, z) -> dict:
    vals = np.asarray(par.values(z))
    out, i = {}, 0
    for n, s in zip(par.names, par.sizes, strict=True):
        out[n] = float(vals[i]) if s == 1 else vals[i:i + s].tolist()
        i += s
    return out


# ------------------------------------------------------------------ uncertainty
@dataclasses.dataclass
class Uncertainty:
    """Gauss-Newton uncertainty and identifiability at an optimum.

    Attributes:
      labels: free entries. estimate, se, lower, upper: natural units (95 %; the
        interval is symmetric in the unconstrained coordinate, so for log entries
        it is a factor exp(+-1.96 se_z)). se is inf for entries the data do not
        determine.
      z, se_z: unconstrained estimate and standard errors.
      covariance_z: covariance of z (pseudo-inverse of the information).
      correlation: (p, p) correlation matrix (regularised inverse, so a ridge shows
        as +-1).
      eigenvalues, eigenvectors: of the information matrix J^T J / s^2 (columns).
      undetermined: list of dicts ``{"direction": {label: coef}, "text": ...}``.
      determined: combinations of log entries that the data do fix despite a ridge
        (e.g. hamaker^1 contact_distance^-2), with estimates and intervals.
      derived: kappa = A/D_c^2 (and kappa' = A/(D_c^2 E^0.4)) when their inputs are free.
      residual_sd: s (scaled units) used for the covariance (1 when sigma is known).
      n_data: number of residuals.
    """

    labels: list
    kinds: tuple
    estimate: np.ndarray
    se: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    z: np.ndarray
    se_z: np.ndarray
    covariance_z: np.ndarray
    correlation: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    undetermined: list
    determined: list
    derived: list
    residual_sd: float
    n_data: int

    def interval(self, label: str) -> tuple[float, float]:
        k = self.labels.index(canonical(label) if label in ALIASES else label)
        return float(self.lower[k]), float(self.upper[k])

    def to_dict(self) -> dict:
        def clean(a):
            a = np.asarray(a, float)
            return [None if not np.isfinite(v) else float(v) for v in a.ravel()]

        return dict(
            labels=self.labels, estimate=clean(self.estimate), se=clean(self.se),
            lower=clean(self.lower), upper=clean(self.upper),
            correlation=np.where(np.isfinite(self.correlation), self.correlation,
                                 0.0).tolist(),
            eigenvalues=clean(self.eigenvalues),
            eigenvectors=np.asarray(self.eigenvectors).tolist(),
            undetermined=self.undetermined, determined=self.determined,
            derived=self.derived, residual_sd=self.residual_sd, n_data=self.n_data)

    def report(self) -> str:
        lines = ["estimates (95 % intervals):"]
        for k, lab in enumerate(self.labels):
            if np.isfinite(self.se[k]):
                lines.append(f"  {lab:18s} = {self.estimate[k]:.6g}  "
                             f"[{self.lower[k]:.6g}, {self.upper[k]:.6g}]  "
                             f"(se {self.se[k]:.3g})")
            else:
                lines.append(f"  {lab:18s} = {self.estimate[k]:.6g}  not determined by "
                             "these data (an arbitrary point on a ridge, not a "
                             "measurement)")
        for d in self.determined + self.derived:
            if d.get("determined", True):
                lines.append(f"  {d['name']:18s} = {d['estimate']:.6g}  "
                             f"[{d['lower']:.6g}, {d['upper']:.6g}]  ({d['text']})")
            else:
                lines.append(f"  {d['name']:18s} = {d['estimate']:.6g}  not determined "
                             f"({d['text']})")
        if len(self.labels) > 1:
            lines.append("correlation matrix:")
            for k, lab in enumerate(self.labels):
                row = " ".join(f"{c:+.3f}" for c in self.correlation[k])
                lines.append(f"  {lab:18s} {row}")
        lines.append("information eigenvalues (unconstrained coordinates): " +
                     ", ".join(f"{v:.3g}" for v in self.eigenvalues))
        if self.undetermined:
            lines.append("undetermined directions:")
            for u in self.undetermined:
                lines.append("  " + u["text"])
        else:
            lines.append("every free parameter is determined by the data")
        return "\n".join(lines)


def _combo_name(coefs: dict) -> str:
    parts = []
    for lab, c in coefs.items():
        if abs(c) < 1e-6:
            continue
        parts.append(f"{lab}^{c:.3g}")
    return " * ".join(parts)


def _normalise(v, labels):
    """Scale a direction so that its smallest significant entry is +-1."""
    v = np.asarray(v, float)
    big = np.abs(v) > 1e-6 * np.abs(v).max()
    ref = v[big][np.argmin(np.abs(v[big]))]
    v = v / ref
    v = np.where(big, v, 0.0)
    return {lab: float(c) for lab, c in zip(labels, v, strict=True) if c != 0.0}


def uncertainty(problem, params: Params, free: Sequence[str], rcond: float = 1e-9
                ) -> Uncertainty:
    """Standard errors, 95 % intervals, correlations and identifiability at ``params``.

    Gauss-Newton: J = d r / d z at the optimum, information F = J^T J / s^2 with s = 1
    when the data carry sigma, else s^2 = RSS / (n - p). Directions with an eigenvalue
    below ``rcond`` times the largest are reported as undetermined (for A and D_c:
    d ln A : d ln D_c = 2 : 1, PHYSICS.md 12) and left out of the covariance
    (pseudo-inverse); the combinations of the log entries they leave fixed are
    reported with their own intervals.
    """
    par = Parametrization.create(free, params)
    z = par.to_z(params)

    def res(z):
        return problem.residuals(par.to_params(z, params))

    r = np.asarray(res(z))
    jac = np.asarray(jax.jacfwd(res)(z))
    n, p = jac.shape
    if problem.known_sigma:
        s2 = 1.0
    else:
        s2 = float(r @ r) / max(n - p, 1)
        s2 = max(s2, 1e-300)
    info = jac.T @ jac / s2
    lam, vec = np.linalg.eigh(info)
    lam_max = max(float(lam.max()), 1e-300)
    good = lam > rcond * lam_max
    inv_lam = np.where(good, 1.0 / np.where(good, lam, 1.0), 0.0)
    cov = (vec * inv_lam) @ vec.T
    null = vec[:, ~good]
    touched = np.any(np.abs(null) > 1e-6, axis=1) if null.size else np.zeros(p, bool)
    se_z = np.where(touched, np.inf, np.sqrt(np.maximum(np.diag(cov), 0.0)))
    reg = np.linalg.inv(info + 1e-10 * lam_max * np.eye(p))
    d = np.sqrt(np.diag(reg))
    corr = reg / np.outer(d, d)

    z_np = np.asarray(z)
    kinds = par.kinds
    est = np.asarray(par.values(z))
    q = 1.959963984540054
    lo = np.asarray(par.values(jnp.asarray(z_np - q * np.where(touched, 0.0, se_z))))
    hi = np.asarray(par.values(jnp.asarray(z_np + q * np.where(touched, 0.0, se_z))))
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    lo = np.where(touched, np.nan, lo)
    hi = np.where(touched, np.nan, hi)
    slope = np.asarray(jax.jacfwd(par.values)(z)).diagonal()
    se = np.where(touched, np.inf, np.abs(slope) * se_z)

    labels = par.labels
    undetermined = []
    for k in range(null.shape[1]):
        coefs = _normalise(null[:, k], labels)
        ratio = " : ".join(f"{c:+.3g} {_coord(lab, kinds[labels.index(lab)])}"
                           for lab, c in coefs.items())
        undetermined.append(dict(
            direction=coefs, eigenvalue=float(lam[~good][k]),
            text=f"changing {ratio} together leaves the model unchanged"))

    determined = []
    if null.size:
        idx = [k for k in range(p) if touched[k]]
        if all(kinds[k] == "log" for k in idx):
            # Basis of the combinations of the touched log entries orthogonal to null.
            sub = null[idx, :]
            u, sv, _ = np.linalg.svd(sub, full_matrices=True)
            rank = int(np.sum(sv > 1e-8))
            for c_sub in u[:, rank:].T:
                c = np.zeros(p)
                c[idx] = c_sub
                c = c / c[idx][np.argmax(np.abs(c_sub) > 1e-6)]
                determined.append(_combination(labels, c, z_np, cov, q, None))
        for dct in determined:
            dct["text"] = "determined: " + dct["text"]
        undetermined.append(dict(direction={}, eigenvalue=0.0, text=(
            "the data fix only " + " and ".join(d["name"] for d in determined) +
            "; the parameters on the ridge cannot be measured separately from these "
            "data" + (" (only kappa = A/D_c^2 enters the collision model, "
                      "PHYSICS.md 12)" if {"hamaker", "contact_distance"} <=
                      set(labels) else ""))) if determined else None)
        undetermined = [u for u in undetermined if u is not None]
    derived = _derived(labels, z_np, cov, null, q)
    return Uncertainty(
        labels=labels, kinds=kinds, estimate=est, se=se, lower=lo, upper=hi, z=z_np,
        se_z=se_z, covariance_z=cov, correlation=corr, eigenvalues=lam,
        eigenvectors=vec, undetermined=undetermined, determined=determined,
        derived=derived, residual_sd=math.sqrt(s2), n_data=n)


def _coord(label, kind):
    return {"log": f"ln {label}", "logit": f"logit {label}"}.get(kind, label)


def _combination(labels, c, z, cov, q, name):
    ln_val = float(c @ z)
    var = float(c @ cov @ c)
    sd = math.sqrt(max(var, 0.0))
    coefs = {lab: float(ck) for lab, ck in zip(labels, c, strict=True) if abs(ck) > 1e-9}
    text = _combo_name(coefs)
    return dict(name=name or text, coefficients=coefs, estimate=math.exp(ln_val),
                lower=math.exp(ln_val - q * sd), upper=math.exp(ln_val + q * sd),
                se_ln=sd, text=text, determined=True)


def _derived(labels, z, cov, null, q):
    """kappa = A / D_c^2 and kappa' = A / (D_c^2 E^(2/5)) when their inputs are free."""
    out = []
    if "hamaker" not in labels or "contact_distance" not in labels:
        return out
    for name, coefs in (("cohesion_strength", dict(hamaker=1.0, contact_distance=-2.0)),
                        ("kappa_prime", dict(hamaker=1.0, contact_distance=-2.0,
                                             youngs_modulus=-0.4))):
        if name == "kappa_prime" and "youngs_modulus" not in labels:
            continue
        c = np.array([coefs.get(lab, 0.0) for lab in labels])
        d = _combination(labels, c, z, cov, q, name)
        ok = (not null.size) or np.all(np.abs(c @ null) < 1e-6 * np.linalg.norm(c))
        d["determined"] = bool(ok)
        d["text"] = _combo_name(coefs) + ("" if ok else
                                          ": also moves along an undetermined direction")
        out.append(d)
    return out


# ------------------------------------------------------------------ data tables
def read_table(path) -> tuple[dict, dict]:
    """Read a calibration CSV: ``(meta, columns)``.

    Lines starting with ``#`` are comments; ``# key = value`` lines are metadata
    (``observable`` is required). The first other line is the header: each column
    ``name [unit]``. Columns are returned by name (float arrays); their units are in
    ``meta["units"]``.
    """
    meta: dict = {}
    rows = []
    header = None
    for raw in Path(path).read_text().splitlines():
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            body = line[1:].strip()
            if "=" in body:
                k, v = body.split("=", 1)
                meta[k.strip()] = _meta_value(v.strip())
            continue
        if header is None:
            header = [c.strip() for c in line.split(",")]
            continue
        rows.append([float(c) for c in line.split(",")])
    if header is None:
        raise ConfigError(f"{path}: no header line")
    if "observable" not in meta:
        raise ConfigError(f"{path}: needs a '# observable = ...' line ("
                          f"{', '.join(OBSERVABLES)})")
    names, units = [], {}
    for h in header:
        if "[" in h and h.endswith("]"):
            n, u = h[:-1].split("[", 1)
            n, u = n.strip(), u.strip()
        else:
            raise ConfigError(f"{path}: column {h!r} has no unit; write 'name [unit]'")
        names.append(n)
        units[n] = u
    data = np.asarray(rows, float).reshape(-1, len(names))
    meta["units"] = units
    return meta, {n: data[:, k] for k, n in enumerate(names)}


def _meta_value(v: str):
    try:
        return float(v)
    except ValueError:
        return v


def write_table(path, observable: str, columns: dict, units: dict, meta=None,
                comment: str = "") -> Path:
    """Write a calibration CSV (see :func:`read_table`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"# {c}" for c in comment.splitlines()] if comment else []
    lines.append(f"# observable = {observable}")
    for k, v in (meta or {}).items():
        lines.append(f"# {k} = {v}")
    names = list(columns)
    lines.append(",".join(f"{n} [{units[n]}]" for n in names))
    cols = [np.asarray(columns[n], float) for n in names]
    for row in zip(*cols, strict=True):
        lines.append(",".join(repr(float(v)) for v in row))
    path.write_text("\n".join(lines) + "\n")
    return path


#: observable -> (required columns with units, optional sigma column)
OBSERVABLES = {
    "height": (dict(time="s", y="m"), "sigma"),
    "rebound_wall": (dict(impact_speed="m/s", rebound_speed="m/s"), "sigma"),
    "rebound_pair": (dict(impact_speed="m/s", rebound_speed="m/s"), "sigma"),
    "merges": (dict(time="s", merges="-"), "sigma"),
}


def problem_from_table(meta: dict, cols: dict, config: Config, params: Params,
                       state: ParticleState, source: str = "data") -> Problem:
    """The :class:`Problem` of a data table for the case ``(config, params, state)``."""
    obs = meta["observable"]
    if obs not in OBSERVABLES:
        raise ConfigError(f"{source}: observable = {obs!r}; known: "
                          f"{', '.join(OBSERVABLES)}")
    need, sig = OBSERVABLES[obs]
    for name, unit in need.items():
        if name not in cols:
            raise ConfigError(f"{source}: observable {obs} needs a column "
                              f"'{name} [{unit}]'")
        if meta["units"][name] != unit:
            raise ConfigError(f"{source}: column {name} is in [{meta['units'][name]}]; "
                              f"expected [{unit}]")
    sigma = cols.get(sig)
    if obs == "height":
        return trajectory_problem(config, params, state, cols["time"], cols["y"],
                                  particle=int(meta.get("particle", 0)),
                                  axis=int(meta.get("axis", 1)), sigma=sigma)
    if obs.startswith("rebound"):
        if "radius" in meta:
            radius = float(meta["radius"])
        else:
            radius = float(np.asarray(state.radius)[np.asarray(state.alive)][0])
        return rebound_problem(obs.split("_")[1], cols["impact_speed"],
                               cols["rebound_speed"], radius, sigma=sigma,
                               dim=config.dim, cohesion=config.cohesion)
    return agglomeration_problem(config, params, state, cols["time"], cols["merges"],
                                 sigma=sigma,
                                 record_every=int(meta.get("record_every", 1)))


# ------------------------------------------------------------------ reports / CLI
def plot_fit(result: FitResult, problem, path, truth: dict | None = None) -> Path:
    """Figure: data against the fitted model (one panel per observable) and the loss
    history of every start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    probs = problem.problems if isinstance(problem, Combined) else (problem,)
    fig, axes = plt.subplots(1, len(probs) + 1, figsize=(4.5 * (len(probs) + 1), 3.6))
    for ax, pr in zip(axes[:-1], probs, strict=True):
        model = np.asarray(pr.predict(result.params))
        order = np.argsort(pr.x, kind="stable")
        if pr.sigma is not None:
            ax.errorbar(pr.x, pr.y, yerr=pr.sigma, fmt="o", ms=3, label="data")
        else:
            ax.plot(pr.x, pr.y, "o", ms=3, label="data")
        ax.plot(pr.x[order], model[order], "-", label="fitted model")
        ax.set_xlabel(pr.xlabel)
        ax.set_ylabel(pr.ylabel)
        ax.set_title(pr.name)
        ax.legend(fontsize=8)
    ax = axes[-1]
    for k, h in enumerate(result.history):
        h = h[np.isfinite(h)]
        ax.semilogy(np.arange(len(h)), np.maximum(h, 1e-300),
                    lw=2 if k == result.best else 0.8)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss 0.5 mean(r^2)")
    ax.set_title("loss history (all starts)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(result: FitResult, problem, out, name: str = "fit",
                 extra: dict | None = None) -> dict:
    """Write ``out/NAME.json``, ``out/NAME.txt`` and ``out/NAME.png``; return paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fig = plot_fit(result, problem, out / f"{name}.png")
    text = result.report()
    (out / f"{name}.txt").write_text(text + "\n")
    rep = dict(estimate=result.estimate, loss=result.loss,
               n_iter=int(result.n_iter[result.best]),
               converged=bool(result.converged[result.best]),
               losses=[float(v) for v in result.losses],
               history=[[float(v) for v in h[np.isfinite(h)]] for h in result.history],
               uncertainty=result.uncertainty.to_dict() if result.uncertainty else None)
    rep.update(extra or {})
    (out / f"{name}.json").write_text(json.dumps(rep, indent=1, default=float))
    return dict(figure=str(fig), text=str(out / f"{name}.txt"),
                json=str(out / f"{name}.json"))


def calibrate_cli(case_path, data_path, fit_names, out) -> int:
    """``jaxcoh calibrate CASE.toml DATA.csv --fit e,hamaker,contact_distance``.

    Builds the case, reads the data table (:func:`read_table`), fits the named
    parameters with Adam from the case's values (4 starts), prints the estimates with
    95 % intervals and the identifiability report, and writes ``OUT/fit.png`` (data
    against the fitted model, loss history), ``OUT/fit.txt`` and ``OUT/fit.json``.
    """
    from jaxcoh.scenarios import build, load_case

    case = load_case(case_path)
    config, params, state = build(case)
    if not Path(data_path).exists():
        raise ConfigError(f"data file {str(data_path)!r} does not exist")
    meta, cols = read_table(data_path)
    problem = problem_from_table(meta, cols, config, params, state, str(data_path))
    free = [canonical(n) for n in fit_names]
    result = fit(problem, params, free, n_starts=int(meta.get("starts", 4)),
                 max_steps=int(meta.get("max_steps", 200)), polish=5)
    print(result.report())
    paths = write_report(result, problem, out, extra=dict(
        case=str(case_path), data=str(data_path), fit=free))
    print(f"wrote {paths['figure']}, {paths['text']}, {paths['json']}")
    return 0

"""Problems: weighted residuals ``(model - data) / sigma`` of one observable.

Every builder runs the engine through one sequence, written once in :func:`model_run`
(make the step, allocate the neighbour list, roll out, vmap over a batch of initial
states, OR the status bits): a builder only says what to observe and how to compare.
The model of a problem is one jitted function ``evaluate(params) -> (values, status)``
(``Problem.predict`` drops the status); nothing is run while a problem is built, so a
fit compiles the rollout once, inside its own solve, and every residual evaluation
carries the step status (:meth:`Problem.residuals_and_status`), checked on the host
(:func:`check_status`).

Builders: :func:`trajectory_problem` (positions against time: e, drag),
:func:`rebound_problem` (rebound against impact speed: wall -> e; pair -> e and
cohesion), :func:`agglomeration_problem` (accumulated merges through the relaxed
count ``merges_soft``, optionally an ensemble mean) and :func:`windowed_problem`
(multiple shooting, for long or chaotic runs). :func:`combine` joins them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxcoh import cohesion, compiling
from jaxcoh.config import Config
from jaxcoh.errors import (
    ConfigError,
    NeighborListOverflow,
    SimulationError,
    Status,
    describe_status,
)
from jaxcoh.params import Params
from jaxcoh.simulate import rollout
from jaxcoh.state import ParticleState, init_state
from jaxcoh.step import make_step

_OVERFLOW_BITS = Status.NEIGHBOR_OVERFLOW | Status.PAIR_OVERFLOW | Status.CUTOFF_TOO_SMALL
#: Status bits that make a model evaluation unusable for a fit.
ERROR_BITS = _OVERFLOW_BITS | Status.NONFINITE | Status.OUTSIDE_BOX
#: XLA options of the calibration programs (a problem's model, a fit's solve): the
#: backend's lowest optimisation level. Compiling the rollout (and, in a fit, its
#: tangent and the solver around it) dominates a table fit on a CPU; this compiles
#: several times faster, numerics unchanged (no fast-math). ``fit(...,
#: compiler_options={})`` restores XLA's default (slower compile, faster long runs).
FAST_COMPILE = compiling.options(xla_backend_optimization_level=0,
                                xla_llvm_disable_expensive_passes=True)


def _jit(fn):
    return jax.jit(fn, compiler_options=FAST_COMPILE)


def check_status(status, what: str):
    """Raise the typed error of the worst bit in ``status`` (any shape, OR-reduced).

    Overflow bits: :class:`jaxcoh.errors.NeighborListOverflow`; non-finite state or a
    particle outside the box: :class:`jaxcoh.errors.SimulationError`.
    """
    flat = np.ravel(np.asarray(status)).astype(np.int64)
    status = Status(int(np.bitwise_or.reduce(flat)) if flat.size else 0)
    if status & _OVERFLOW_BITS:
        raise NeighborListOverflow(f"{what}: the model run reports "
                                   f"{describe_status(status)}; raise Config.capacity, "
                                   "pair_capacity or cutoff before calibrating")
    if status & ERROR_BITS:
        raise SimulationError(f"{what}: the model run reports {describe_status(status)}"
                              "; lower Config.dt or start the fit from other "
                              "parameters", status=int(status))


class Model:
    """A problem's model: ``model(params) -> values``; ``model.evaluate`` adds status.

    Called on concrete parameters it runs one compiled program (XLA options
    :data:`FAST_COMPILE`); inside a trace (a fit's solve, ``jacfwd``) it is a nested
    jitted call, compiled once with the caller's program. Nested, because a solver
    evaluates the model at several sites (shape evaluation, init, linearisation) and
    a jitted function is traced once per signature, where a plain one would trace
    the rollout at every site.
    """

    def __init__(self, evaluate: Callable):
        self.raw = evaluate
        self._compiled = _jit(evaluate)
        self._nested = jax.jit(evaluate)  # XLA options belong to top-level jits only

    def evaluate(self, params):
        traced = any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves(params))
        return self._nested(params) if traced else self._compiled(params)

    def __call__(self, params):
        return self.evaluate(params)[0]


def _no_status(values):
    return jnp.zeros((), jnp.int32)


@dataclasses.dataclass(frozen=True)
class Problem:
    """One observable against its data.

    Attributes:
      predict: ``predict(params) -> model values at the data points`` (jit-able); a
        :class:`Model` (what the builders return) also carries the step status.
      x: independent variable of each data point (host), for plots.
      y: observed values (host).
      sigma: one standard deviation of each observation, or None (unknown: the
        residual scale is then estimated from the fit, docs/physics.md 12).
      name, xlabel, ylabel: for reports.
      mask: optional ``mask(params) -> bool per data point``: the points the model
        is compared at (``windowed_problem(observable="velocity_matched")``); the
        others have residual exactly zero.
      law: the cohesion law of the model (the identifiability report reads its
        parameter scalings); None: the default (Kosinski-Hoffmann) scalings.
    """

    predict: Callable[[Params], jax.Array]
    x: np.ndarray
    y: np.ndarray
    sigma: np.ndarray | None
    name: str = "data"
    xlabel: str = "x"
    ylabel: str = "y"
    mask: Callable[[Params], jax.Array] | None = None
    law: cohesion.CohesionLaw | None = None

    @property
    def problems(self) -> tuple[Problem, ...]:
        return (self,)

    @property
    def scale(self) -> np.ndarray:
        """Residual scale: sigma, or the rms of y when sigma is unknown."""
        if self.sigma is not None:
            return np.broadcast_to(np.asarray(self.sigma, float), self.y.shape)
        rms = float(np.sqrt(np.mean(np.square(self.y)))) or 1.0
        return np.full(self.y.shape, rms)

    @property
    def known_sigma(self) -> bool:
        return self.sigma is not None

    def evaluate(self, params: Params):
        """``(model values, status)`` (status 0 for a plain ``predict``)."""
        ev = getattr(self.predict, "evaluate", None)
        if ev is not None:
            return ev(params)
        values = self.predict(params)
        return values, _no_status(values)

    def residuals_and_status(self, params: Params):
        """``((model - data) / sigma, status)`` (sigma: or rms(data) when unknown)."""
        values, status = self.evaluate(params)
        r = (values - jnp.asarray(self.y)) / jnp.asarray(self.scale)
        return r, status

    def residuals(self, params: Params) -> jax.Array:
        """(model - data) / sigma (or / rms(data) when sigma is unknown)."""
        return self.residuals_and_status(params)[0]


@dataclasses.dataclass(frozen=True)
class Combined:
    """Several problems fitted together (residuals concatenated, statuses OR-ed)."""

    problems: tuple[Problem, ...]

    @property
    def known_sigma(self) -> bool:
        return all(p.known_sigma for p in self.problems)

    @property
    def y(self) -> np.ndarray:
        return np.concatenate([p.y for p in self.problems])

    @property
    def law(self):
        laws = {p.law for p in self.problems if p.law is not None}
        return laws.pop() if len(laws) == 1 else None

    def residuals_and_status(self, params: Params):
        parts = [p.residuals_and_status(params) for p in self.problems]
        status = jnp.zeros((), jnp.int32)
        for _, s in parts:
            status = status | jnp.bitwise_or.reduce(jnp.ravel(s).astype(jnp.int32))
        return jnp.concatenate([r for r, _ in parts]), status

    def residuals(self, params: Params) -> jax.Array:
        return self.residuals_and_status(params)[0]


def combine(*problems: Problem) -> Combined:
    """Fit several observables at once (each weighted by its own sigma)."""
    return Combined(tuple(problems))


def _as_sigma(sigma, y):
    if sigma is None:
        return None
    s = np.broadcast_to(np.asarray(sigma, float), np.shape(y)).copy()
    if np.any(s <= 0) or not np.all(np.isfinite(s)):
        bad = s[(s <= 0) | ~np.isfinite(s)][0]
        raise ConfigError(f"sigma={bad!r}: must be finite and > 0 for every data point")
    return s


def _allocate(config, state):
    from jaxcoh.neighbors import allocate

    return allocate(config, state)


def _or_status(status):
    return jnp.bitwise_or.reduce(jnp.ravel(status).astype(jnp.int32))


def model_run(config: Config, states: ParticleState, n_steps: int, *,
              batched: bool = False, record_every: int = 0, observe=None, nbrs=None,
              prepare: Callable[[Params], Params] | None = None,
              checkpoint: bool = False):
    """The engine as a function of the parameters, written once for every problem.

    Makes the step of ``config``, allocates the neighbour list (from the first state
    of a batch), and returns ``run(params) -> (end_states, totals, records, status)``:
    ``n_steps`` steps from ``states`` (vmapped over the leading axis when
    ``batched``), recording ``observe(state, totals)`` every ``record_every`` steps,
    ``status`` the OR of every step's and member's status bits. Pure and traceable
    (jit it once in the problem's ``evaluate``; forward-mode AD goes through it).

    Args:
      prepare: optional ``params -> params`` applied first (e.g. gravity off).
      checkpoint: rematerialise steps in reverse mode (long Adam fits); forward-mode
        Jacobians (Levenberg-Marquardt) do not need it.
    """
    first = jax.tree.map(lambda a: a[0], states) if batched else states
    nbrs = nbrs if nbrs is not None else _allocate(config, first)
    step = make_step(config)

    def one(p, s):
        return rollout(step, p, s, nbrs, n_steps, record_every, observe,
                       checkpoint=checkpoint)

    def run(p):
        p = prepare(p) if prepare is not None else p
        if batched:
            s, _, tot, rec = jax.vmap(one, in_axes=(None, 0))(p, states)
        else:
            s, _, tot, rec = one(p, states)
        return s, tot, rec, _or_status(tot.status)

    return run


def _position_observe(s, tot):
    return s.position


def trajectory_problem(config: Config, params: Params, state: ParticleState, times,
                       values, particle=0, axis=1, sigma=None, nbrs=None,
                       name="height") -> Problem:
    """Positions against time (a bouncing or settling particle): e, drag, ...

    The model runs from ``state`` for ``ceil(max(times) / dt)`` steps (one compiled
    rollout), recording the position of slot ``particle`` along ``axis`` every step,
    and is linearly interpolated at ``times``.

    Args:
      config, params, state: the simulation of the experiment (params: the start).
      times: (n,) observation times (s) from the start of ``state``.
      values: (n,) observed coordinate (m). ``particle``/``axis``: scalar or (n,).
      sigma: measurement standard deviation (m), scalar or (n,), or None.
    """
    times = np.asarray(times, float)
    values = np.asarray(values, float)
    if times.size == 0 or not np.all(np.isfinite(times)) or times.min() < 0:
        raise ConfigError(f"times={times.tolist()[:3]}...: need finite times >= 0 (s)")
    n_steps = max(1, int(math.ceil(times.max() / config.dt - 1e-9)))
    run = model_run(config, state, n_steps, record_every=1, observe=_position_observe,
                    nbrs=nbrs)
    part = jnp.broadcast_to(jnp.asarray(particle), times.shape)
    ax = jnp.broadcast_to(jnp.asarray(axis), times.shape)
    grid = jnp.asarray(config.dt * np.arange(n_steps + 1))
    t_obs = jnp.asarray(times)

    def evaluate(p):
        _, _, rec, status = run(p)
        x = jnp.concatenate([state.position[None], rec])  # (T+1, cap, dim)
        series = x[:, part, ax]  # (T+1, n)
        out = jax.vmap(lambda col, t: jnp.interp(t, grid, col), in_axes=(1, 0))(
            series, t_obs)
        return out, status

    return Problem(Model(evaluate), times, values, _as_sigma(sigma, values),
                   name, "time (s)", "position (m)", law=cohesion.resolve(config))


def rebound_setup(kind: str, impact_speed, radius: float, dim: int = 2,
                  cohesion: str = "consistent", dt: float | None = None, dtype=None,
                  criterion: str = "none"):
    """One collision per impact speed, all at once: ``(config, states, n_steps)``.

    ``kind="wall"``: a sphere of ``radius`` flies at the floor at ``impact_speed``;
    ``kind="pair"``: two equal spheres approach head-on along x at relative speed
    ``impact_speed``. The gap is half a step of travel, so the impact is mid-step;
    gravity and fluid are switched off in :func:`rebound_params` (the data are the
    speeds just before and just after contact). ``criterion="none"`` (default): a
    collision that would stick ends with zero rebound (no merge).
    """
    if kind not in ("wall", "pair"):
        raise ConfigError(f"rebound kind={kind!r}: 'wall' or 'pair'")
    v = np.asarray(impact_speed, float)
    if v.size == 0 or np.any(~(v > 0)):
        bad = v[~(v > 0)][0] if v.size else v
        raise ConfigError(f"impact speed {bad!r}: impact speeds must be > 0 (m/s)")
    r = float(radius)
    if not (math.isfinite(r) and r > 0):
        raise ConfigError(f"radius={radius!r}: must be finite and > 0 (m)")
    box = 40.0 * r
    dt = dt or float(r / v.max())  # a radius of travel per step at the fastest
    cap = 1 if kind == "wall" else 2
    config = Config(dim=dim, box=(box,) * dim, dt=dt, capacity=cap, drag="none",
                    cohesion=cohesion, criterion=criterion, n_rounds=2, wall_rounds=1)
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

    Pair rebound with the impulse law: v_n+ = e v_n - J_c / m*, J_c ~ A / D_c^2
    E*^(-2/5) (docs/physics.md 4, 12); with ``cohesion="jkr"``:
    v_n+ = e sqrt(v_n^2 - v_crit^2) (docs/physics.md 15); wall: v_n+ = e v_n (no
    cohesion at walls). Each speed is its own short simulation (vmapped), so the
    model is the engine itself, TOI and all.

    Args:
      kind: ``"wall"`` or ``"pair"``.
      impact_speed: (n,) normal approach speeds (m/s), relative speed for a pair.
      rebound_speed: (n,) observed separation speeds after contact (m/s).
      radius: particle radius (m). sigma: (m/s) scalar or (n,), or None.
      cohesion: the ``Config.cohesion`` law of the model.
    """
    config, states, n_steps = rebound_setup(kind, impact_speed, radius, dim, cohesion)
    if mass is not None:
        states = states.replace(mass=jnp.full_like(states.mass, mass))
    run = model_run(config, states, n_steps, batched=True, prepare=rebound_params)

    def evaluate(p):
        s, _, _, status = run(p)
        if kind == "wall":
            return s.velocity[:, 0, 1], status
        return s.velocity[:, 1, 0] - s.velocity[:, 0, 0], status

    y = np.asarray(rebound_speed, float)
    law = _resolve(config)
    return Problem(Model(evaluate), np.asarray(impact_speed, float), y,
                   _as_sigma(sigma, y), name or f"rebound_{kind}",
                   "impact speed (m/s)", "rebound speed (m/s)", law=law)


def _resolve(config):
    return cohesion.resolve(config)


def _soft_observe(s, tot):
    return tot.merges_soft


def agglomeration_problem(config: Config, params: Params, state: ParticleState, times,
                          counts, sigma=None, record_every: int = 1, nbrs=None,
                          ensemble: bool = False, name="merges") -> Problem:
    """Accumulated agglomeration events against time, through the relaxed criterion.

    The model observable is the cumulative ``merges_soft`` (sum of
    sigmoid(stick margin / stick_temperature) over pair collisions): differentiable in
    A, D_c, e and E*, while the hard merge count has zero gradient almost everywhere
    (docs/physics.md 9). With ``ensemble=True`` ``state`` carries a leading member
    axis and the observable is the ensemble mean (its gradient stays informative
    where one chaotic trajectory's does not).

    Args:
      times: (n,) times (s); counts: (n,) observed cumulative merges (-).
      record_every: steps between model records (times are interpolated).
    """
    times = np.asarray(times, float)
    counts = np.asarray(counts, float)
    if not (isinstance(record_every, int) and record_every >= 1):
        raise ConfigError(f"record_every={record_every!r}: must be an int >= 1")
    n_steps = int(math.ceil(times.max() / (config.dt * record_every) - 1e-9)) * \
        record_every
    run = model_run(config, state, n_steps, batched=ensemble, record_every=record_every,
                    observe=_soft_observe, nbrs=nbrs, checkpoint=True)
    grid = jnp.asarray(config.dt * record_every * np.arange(n_steps // record_every + 1))

    def evaluate(p):
        _, _, soft, status = run(p)
        if ensemble:
            soft = jnp.mean(soft, axis=0)
        series = jnp.concatenate([jnp.zeros((1,), soft.dtype), soft])
        return jnp.interp(jnp.asarray(times), grid, series), status

    return Problem(Model(evaluate), times, counts, _as_sigma(sigma, counts),
                   name, "time (s)", "accumulated merges (-)", law=_resolve(config))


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
    exponentially with the number of collisions; a loss over short windows, each
    started from the state observed at its start, keeps the gradient to the few
    events inside a window.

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
        differs between model and data, a large residual that jumps with the
        parameters. Between such decisions a rebound is linear in e and kappa
        (docs/physics.md 12), so the matched loss is near-quadratic in them.
      alive, n_primary: (k, cap) observed slots at the window ends (only for
        ``"velocity_matched"`` with array ``observed``).
      times: window start times for plots (default: window index).

    Returns:
      a :class:`Problem`; for ``"velocity_matched"`` its ``mask(params)`` says which
      data points are compared.
    """
    k = len(jax.tree.leaves(starts)[0])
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

        def obs(s, tot):
            v, m = jax.vmap(matched_velocity)(s.velocity, s.alive, s.n_primary, o_vel,
                                              o_alive, o_nprim)
            return v.reshape(k, -1), jnp.repeat(m, v.shape[-1], axis=-1)
    elif observable == "merges":
        def obs(s, tot):
            return tot.merges_soft, None
    elif observable == "velocity":
        def obs(s, tot):
            return jnp.where(s.alive[..., None], s.velocity, 0.0).reshape(k, -1), None
    elif callable(observable):
        def obs(s, tot):
            return jax.vmap(observable)(s, tot), None
    else:
        raise ConfigError(f"observable={observable!r}: 'merges', 'velocity', "
                          "'velocity_matched' or a callable")
    run = model_run(config, starts, window_steps, batched=True, nbrs=nbrs,
                    checkpoint=True)

    def outputs(p):
        s, tot, _, status = run(p)
        val, m = obs(s, tot)
        return jnp.ravel(val), (None if m is None else jnp.ravel(m)), status

    def evaluate(p):
        val, _, status = outputs(p)
        return val, status

    mask = None
    if observable == "velocity_matched":
        def matched(p):
            _, m, status = outputs(p)
            return m, status

        mask = Model(matched)

    y = np.ravel(np.asarray(observed, float))
    x = np.asarray(times, float) if times is not None else np.arange(k, dtype=float)
    x = np.repeat(x, y.size // k)
    return Problem(Model(evaluate), x, y, _as_sigma(sigma, y), name, "window start",
                   observable if isinstance(observable, str) else "y", mask,
                   law=_resolve(config))

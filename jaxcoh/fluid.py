"""Fluid forces on a particle (docs/physics.md 2) and their exact update over a step.

Over one step the equation of motion is linearised as

    dv/dt = a - lam v,

with the drag rate ``lam = 3 pi mu D f(Re) / (m C_c)`` (1/s) and the constant
``a = lam (u + D^2/24 lap u) + (1 - rho_f V/m) g + (rho_f V/m) Du/Dt`` (m/s^2), both
evaluated at the start of the step. Its exact solution after a time s is

    v(s) = v e^{-lam s} + a phi1(s),      x(s) = x + v phi1(s) + a phi2(s),

with phi1(s) = (1 - e^{-lam s})/lam and phi2(s) = (s - phi1(s))/lam, which stay finite
(s and s^2/2) as lam -> 0. A 1 um TiO2 particle (1/lam ~ 13 us) is therefore stable at
any dt, and the settling speed and its approach are reproduced to round-off.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxcoh import tangents
from jaxcoh.config import Config
from jaxcoh.params import Params

#: Below this c the series of e1(c) = (1 - e^{-c}) / c is used (4 terms: exact to
#: round-off in float64 there; the expm1 form itself has no cancellation).
_E1_SERIES_BELOW = 1e-4
#: Below this c the series of e2(c) = (c - 1 + e^{-c}) / c^2 is used: the closed form
#: loses 2 eps / c to cancellation (1e-4 relative in float32 at c = 1e-3, where the
#: series once stopped); the series keeps to round-off up to here with 6 terms in
#: float32, 10 in float64 (its first term left out is below eps / 4 at c = 0.15).
_E2_SERIES_BELOW = 0.15
_E2_SERIES = tuple((-1.0) ** k / math.factorial(k + 2) for k in range(10))


def _e_terms(c):
    """(e1(c), e2(c)) from one ``expm1`` (double-where safe at c -> 0)."""
    small = c < _E1_SERIES_BELOW
    cs = jnp.where(small, 1.0, c)
    em = jnp.expm1(-cs)
    e1 = jnp.where(small, 1.0 - c / 2.0 + c * c / 6.0 - c**3 / 24.0, -em / cs)
    coefs = _E2_SERIES[:6] if jnp.finfo(jnp.result_type(c)).bits <= 32 else _E2_SERIES
    series = coefs[-1]
    for coef in coefs[-2::-1]:
        series = coef + c * series
    # cs + em is finite wherever the series is not taken (cs >= 1e-4 or cs = 1).
    e2 = jnp.where(c < _E2_SERIES_BELOW, series, (cs + em) / (cs * cs))
    return e1, e2


def _e1(c):
    """(1 - e^{-c}) / c, stable at c -> 0 (double-where safe)."""
    return _e_terms(c)[0]


def _e2(c):
    """(c - 1 + e^{-c}) / c^2, stable at c -> 0 (double-where safe)."""
    return _e_terms(c)[1]


def flight_terms(lam, s):
    """(phi1(s), phi2(s), e^{-lam s}) of the exact linear-drag flight (lam, s
    broadcastable; stable as lam s -> 0, double-where safe).

    phi1 and phi2 share one ``expm1`` per body: XLA:CPU evaluated :func:`_e1`,
    :func:`_e2` and ``exp`` separately in every fusion that read them, and
    :func:`fly` of 1e4 bodies in 2-D took 200 us on a 2-core CPU (70-80 us like
    this). The decay stays ``exp(-c)``: as 1 - c e1 (52-70 us) a vmapped ensemble
    no longer ended where its members' single runs do, the two programs rounding
    differently somewhere (test_members_with_cell_lists_equal_their_single_runs: 6e-9
    m apart after 150 steps of a 400-body gas, against 1e-12).
    """
    c = lam * s
    e1, e2 = _e_terms(c)
    return s * e1, s * s * e2, jnp.exp(-c)


def fly(x, v, lam, a, s):
    """Exact free flight over time s: returns (x(s), v(s)). Shapes (..., dim); lam
    and s (...).

    A program that is not differentiated computes it component by component from
    :data:`COLUMNS_FROM` bodies (the same arithmetic: bit-identical): XLA:CPU's loops
    over an (n, dim) array with a per-body factor broadcast along its short minor
    axis cost twice as much (2-D, 1e4 bodies, float32, alone: 74 -> 33 us;
    benchmarks/README.md). Differentiated, or fewer bodies, the broadcast form
    (:func:`jaxcoh.tangents.forward_only`): the derivative programs stay as they
    were, and a small step's compile too."""
    return forwards_by_columns(_fly_by_component, _fly_broadcast, x)(x, v, lam, a, s)


#: From this many bodies, a program that is not differentiated computes per-body
#: updates of (n, dim) arrays column by column (:func:`fly`,
#: :func:`jaxcoh.resting.project`); below it the extra operations cost compile and
#: save nothing (compile.py's 64-body step, one interleaved run: 3.7-4.2 -> 4.3-4.5 s).
COLUMNS_FROM = 1024


def by_columns(x) -> bool:
    """Whether a program that is not differentiated works on ``x`` (..., dim) column
    by column (:data:`COLUMNS_FROM`)."""
    return math.prod(x.shape[:-1]) >= COLUMNS_FROM


def forwards_by_columns(columns, broadcast, x):
    """``broadcast``, a function of per-body (n, dim) arrays like ``x``; from
    :data:`COLUMNS_FROM` bodies, ``columns`` (its column-by-column twin: the same
    values) in a program that is not differentiated
    (:func:`jaxcoh.tangents.forward_only`)."""
    return tangents.forward_only(columns, broadcast) if by_columns(x) else broadcast


def _fly_broadcast(x, v, lam, a, s):
    phi1, phi2, decay = (t[..., None] for t in flight_terms(lam, s))
    return x + v * phi1 + a * phi2, v * decay + a * phi1


def _fly_by_component(x, v, lam, a, s):
    phi1, phi2, decay = flight_terms(lam, s)
    dim = x.shape[-1]
    xs = [x[..., k] + v[..., k] * phi1 + a[..., k] * phi2 for k in range(dim)]
    vs = [v[..., k] * decay + a[..., k] * phi1 for k in range(dim)]
    return jnp.stack(xs, axis=-1), jnp.stack(vs, axis=-1)


def path_curvature(v, lam, a, s):
    """Constant acceleration of the parabola through the exact flight's end points.

    The in-step path used for time-of-impact searches is
    ``p(t) = x + v t + alpha t^2 / 2`` with ``alpha = 2 E2(lam s) (a - lam v)``, which
    starts at (x, v) and ends exactly at ``fly(x, v, lam, a, s)[0]``; for lam = 0 it
    is the exact ballistic path.
    """
    return 2.0 * _e2(lam * s)[..., None] * (a - lam[..., None] * v)


# Series of H(c) = var(x | v) / (s2 s^2 c) of the OU increment (docs/physics.md 14),
# used at c < 0.5.
_OU_H = (1.0 / 6.0, -1.0 / 60.0, 17.0 / 10080.0, -31.0 / 181440.0, 691.0 / 39916800.0,
         -5461.0 / 3113510400.0, 929569.0 / 5230697472000.0)


def _ou_h(c):
    """(var_x - cov_xv^2 / var_v) / (s2 s^2 c) as a function of c = lam s (stable)."""
    small = c < 0.5
    cs = jnp.where(small, 1.0, c)
    g = (2.0 * cs - 3.0 + 4.0 * jnp.exp(-cs) - jnp.exp(-2.0 * cs)) / cs**3
    big = g - _e1(cs) ** 4 / (2.0 * _e1(2.0 * cs))
    c2 = c * c
    series = _OU_H[-1]
    for coef in _OU_H[-2::-1]:
        series = coef + c2 * series
    return jnp.where(small, series, big)


def ou_noise(lam, s, s2, xi1, xi2):
    """Thermal (Ornstein-Uhlenbeck) increments of position and velocity over time s.

    docs/physics.md 14: with c = lam s, a = e^{-c} and s2 = kT/m,
    var_v = s2 (1 - a^2), var_x = s2 (2 c - 3 + 4 a - a^2) / lam^2,
    cov_xv = s2 (1 - a)^2 / lam, and the noise is
    ``noise_v = sqrt(var_v) xi1``,
    ``noise_x = cov_xv / sqrt(var_v) xi1 + sqrt(var_x - cov_xv^2 / var_v) xi2``,
    added to the deterministic flight :func:`fly`. Written as
    ``sqrt(s2 c) s [E1(c)^2 / sqrt(2 E1(2c)) xi1 + sqrt(H(c)) xi2]``, finite and
    differentiable for c -> 0 (no drag: no noise) and c -> inf (diffusion,
    var_x -> 2 D s with D = s2 / lam). lam, s, s2: (n,); xi1, xi2: (n, dim)
    standard normals. Returns (noise_x, noise_v).
    """
    c = lam * s
    q = s2 * c
    ok = q > 0
    amp = jnp.where(ok, jnp.sqrt(jnp.where(ok, q, 1.0)), 0.0)
    sv = jnp.sqrt(2.0 * _e1(2.0 * c))
    b = _e1(c) ** 2 / sv
    h = jnp.sqrt(_ou_h(c))
    noise_x = (amp * s)[..., None] * (b[..., None] * xi1 + h[..., None] * xi2)
    noise_v = (amp * sv)[..., None] * xi1
    return noise_x, noise_v


def bridge_variance(lam, s, s2):
    """Variance per component of the part of a Brownian path that the in-step
    parabola does not resolve, over time s (m^2): ``2 D s w`` with D = s2 / lam and
    ``w = (1 - E1(c))^2``, c = lam s.

    In the diffusive limit (c >> 1) the path between the step's end points is a
    Brownian bridge of diffusivity D (w -> 1); in the ballistic limit (c << 1) the
    path is smooth on the scale of the step and the parabola resolves it (w ~ c^2/4:
    the unresolved part is the random force acting over the step, variance
    ~ s2 c s^2, up to an order-one factor). The interpolation between the limits is
    a model, not an exact result. lam, s, s2: (n,). Written as
    ``2 s2 s^2 (1 - E1(c))^2 / c``, finite for c -> 0.
    """
    c = lam * s
    small = c < 1e-6
    cs = jnp.where(small, 1.0, c)
    w = jnp.where(small, 0.25 * c, (1.0 - _e1(cs)) ** 2 / cs)
    return 2.0 * s2 * s * s * w


def brownian_path(v, lam, a, s, noise_x):
    """Slope u0 and curvature alpha of the in-step parabola of a Brownian particle.

    The deterministic part interpolates the exact flight m(t) = v phi1(t) + a phi2(t)
    at t = 0, s/2 and s (so for lam s -> 0 it is the exact ballistic path, and for
    lam s >> 1 it does not overshoot by v s / 4 the way a parabola with slope v
    would); the noise part ends at ``noise_x``, parabolic (weight E1(c)) in the
    ballistic limit and linear (weight 1 - E1(c)) in the diffusive one. Returns
    (u0, alpha), each (n, dim); ``p(t) = x + u0 t + alpha t^2 / 2`` ends at
    ``fly(x, v, lam, a, s)[0] + noise_x``.
    """
    c = lam * s
    e1h = _e1(0.5 * c)[..., None]
    e2h = _e2(0.5 * c)[..., None]
    push = a - lam[..., None] * v
    u0 = v * e1h + (0.5 * s)[..., None] * (a * e2h - 0.5 * e1h**2 * push)
    alpha = e1h**2 * push
    w = _e1(c)[..., None]
    pos = s > 0
    ss = jnp.where(pos, s, 1.0)[..., None]
    u0 = u0 + (lam * _e2(c))[..., None] * noise_x
    alpha = alpha + jnp.where(pos[..., None], 2.0 * w * noise_x / (ss * ss), 0.0)
    return u0, alpha


def schiller_naumann(re):
    """Drag correction f(Re): 1 + 0.15 Re^0.687 (Re < 1000), else 0.44 Re / 24."""
    safe = jnp.where(re > 0, re, 1.0)
    low = 1.0 + 0.15 * jnp.where(re > 0, safe**0.687, 0.0)
    return jnp.where(re < 1000.0, low, 0.44 * safe / 24.0)


def cunningham(diameter, mean_free_path):
    """Slip correction C_c = 1 + Kn (1.257 + 0.4 exp(-1.1/Kn)), Kn = 2 lambda / D."""
    kn = 2.0 * mean_free_path / diameter
    return 1.0 + kn * (1.257 + 0.4 * jnp.exp(-1.1 / kn))


def fluid_velocity(config: Config, params: Params, x, t):
    """Fluid velocity at positions x (..., dim) and time t (m/s)."""
    u = jnp.broadcast_to(params.fluid_velocity, x.shape)
    if config.flow is not None:
        u = u + jax.vmap(lambda xi: config.flow(xi, t))(x.reshape(-1, x.shape[-1])
                                                         ).reshape(x.shape)
    return u


def _flow_terms(config: Config, x, t):
    """Laplacian of u and Du/Dt = du/dt + (u . grad) u of the user flow, per particle."""

    def single(xi):
        f = lambda y: config.flow(y, t)
        hess = jax.jacfwd(jax.jacfwd(f))(xi)  # (dim, dim, dim): d2 u_i / dx_j dx_k
        lap = jnp.trace(hess, axis1=1, axis2=2)
        u = f(xi)
        _, du_dx_u = jax.jvp(f, (xi,), (u,))
        _, du_dt = jax.jvp(lambda tt: config.flow(xi, tt), (t,), (jnp.ones_like(t),))
        return lap, du_dx_u + du_dt

    return jax.vmap(single)(x)


def coefficients(config: Config, params: Params, x, v, radius, mass, t):
    """Drag rate lam (n,) and constant acceleration a (n, dim) at the step start.

    Implements docs/physics.md 2.1: gravity and buoyancy once, Stokes drag times f(Re)
    (Schiller-Naumann) or 1 (Stokes), the Faxen term and rho_f V Du/Dt for a
    non-uniform user flow, and the optional Cunningham slip correction.
    """
    diameter = 2.0 * radius
    volume = (4.0 / 3.0) * math.pi * radius**3
    u = fluid_velocity(config, params, x, t)
    frac = (params.fluid_density * volume / mass)[:, None]
    a = (1.0 - frac) * params.gravity
    if config.drag == "none":
        return jnp.zeros_like(radius), a
    lam = 3.0 * math.pi * params.fluid_viscosity * diameter / mass
    if config.cunningham:
        lam = lam / cunningham(diameter, params.mean_free_path)
    if config.drag == "schiller_naumann":
        w = u - v
        speed2 = jnp.sum(w * w, axis=-1)
        speed = jnp.where(speed2 > 0, jnp.sqrt(jnp.where(speed2 > 0, speed2, 1.0)), 0.0)
        visc = jnp.where(params.fluid_viscosity > 0, params.fluid_viscosity, 1.0)
        re = params.fluid_density * speed * diameter / visc
        lam = lam * schiller_naumann(re)
    u_eff = u
    if config.flow is not None and config.faxen:
        lap, dudt = _flow_terms(config, x, t)
        u_eff = u + (diameter**2 / 24.0)[:, None] * lap
        a = a + frac * dudt
    return lam, a + lam[:, None] * u_eff


def relaxation_time(params: Params, radius, mass=None):
    """Stokes relaxation time tau_p = m / (3 pi mu D) (s) (rho_p D^2 / 18 mu)."""
    if mass is None:
        mass = (4.0 / 3.0) * math.pi * params.particle_density * radius**3
    return mass / (3.0 * math.pi * params.fluid_viscosity * 2.0 * radius)


def terminal_velocity_stokes(params: Params, radius):
    """Stokes settling velocity in still air, tau_p g (1 - rho_f/rho_p) (m/s)."""
    tau = relaxation_time(params, radius)
    return tau * params.gravity * (1.0 - params.fluid_density / params.particle_density)

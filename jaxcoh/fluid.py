"""Fluid forces on a particle (PHYSICS.md 2) and their exact update over a step.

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

from jaxcoh.config import Config
from jaxcoh.params import Params


def _e1(c):
    """(1 - e^{-c}) / c, stable at c -> 0 (double-where safe)."""
    small = c < 1e-4
    cs = jnp.where(small, 1.0, c)
    big = -jnp.expm1(-cs) / cs
    series = 1.0 - c / 2.0 + c * c / 6.0
    return jnp.where(small, series, big)


def _e2(c):
    """(c - 1 + e^{-c}) / c^2, stable at c -> 0 (double-where safe)."""
    small = c < 1e-3
    cs = jnp.where(small, 1.0, c)
    big = (cs + jnp.expm1(-cs)) / (cs * cs)
    series = 0.5 - c / 6.0 + c * c / 24.0 - c**3 / 120.0
    return jnp.where(small, series, big)


def flight_factors(lam, s):
    """phi1(s), phi2(s) of the exact linear-drag flight; lam, s broadcastable."""
    c = lam * s
    return s * _e1(c), s * s * _e2(c)


def fly(x, v, lam, a, s):
    """Exact free flight over time s: returns (x(s), v(s)). Shapes (..., dim)."""
    phi1, phi2 = flight_factors(lam[..., None], s[..., None])
    decay = jnp.exp(-lam * s)[..., None]
    return x + v * phi1 + a * phi2, v * decay + a * phi1


def path_curvature(v, lam, a, s):
    """Constant acceleration of the parabola through the exact flight's end points.

    The in-step path used for time-of-impact searches is
    ``p(t) = x + v t + alpha t^2 / 2`` with ``alpha = 2 E2(lam s) (a - lam v)``, which
    starts at (x, v) and ends exactly at ``fly(x, v, lam, a, s)[0]``; for lam = 0 it
    is the exact ballistic path.
    """
    return 2.0 * _e2(lam * s)[..., None] * (a - lam[..., None] * v)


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

    Implements PHYSICS.md 2.1: gravity and buoyancy once, Stokes drag times f(Re)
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

"""Differentiable physical parameters: a pytree of arrays.

Changing a value neither recompiles nor blocks a gradient. Every field is SI.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxcoh.errors import ConfigError
from jaxcoh.presets import BOLTZMANN, SEED_VALUES, TIO2_AIR  # noqa: F401 (re-exported)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Physical parameters (all arrays, all differentiable).

    Attributes:
      restitution: coefficient of restitution e (-), particle-particle and wall.
      friction: Coulomb friction coefficient f (-).
      hamaker: Hamaker constant A (J).
      contact_distance: contact separation D_c (m); cohesion depends on A / D_c^2 only.
      youngs_modulus: Young's modulus E of the particles (Pa).
      poisson_ratio: Poisson ratio nu (-). Pair E* = E / (2 (1 - nu^2)).
      particle_density: material density rho_p (kg/m^3), used to size agglomerates.
      fluid_viscosity: dynamic viscosity mu (Pa s); 0 switches drag off.
      fluid_density: fluid density rho_f (kg/m^3) (buoyancy, Reynolds number).
      gravity: gravitational acceleration vector (m/s^2), shape (dim,).
      fluid_velocity: uniform air current (m/s), shape (dim,).
      porosity: porosity of merged agglomerates (-), with ``Config.porous_merge``.
      temperature: fluid temperature (K) for Brownian forcing.
      mean_free_path: gas mean free path (m) for the Cunningham correction.
      stick_temperature: width of the relaxed (sigmoid) stick criterion, in units of
        the log stick margin (-); used only for the soft merge count.
    """

    restitution: jax.Array
    friction: jax.Array
    hamaker: jax.Array
    contact_distance: jax.Array
    youngs_modulus: jax.Array
    poisson_ratio: jax.Array
    particle_density: jax.Array
    fluid_viscosity: jax.Array
    fluid_density: jax.Array
    gravity: jax.Array
    fluid_velocity: jax.Array
    porosity: jax.Array
    temperature: jax.Array
    mean_free_path: jax.Array
    stick_temperature: jax.Array

    # ------------------------------------------------------------------ builders
    @classmethod
    def create(cls, dim: int = 2, dtype=None, validate: bool = True, **values) -> Params:
        """Parameters from keyword values, TiO2-in-air defaults for the rest.

        Args:
          dim: spatial dimension (sizes ``gravity`` and ``fluid_velocity``).
          dtype: floating dtype of the arrays (default: JAX's default float).
          validate: check ranges on the host (raises :class:`ConfigError`).
          **values: any field of :class:`Params`.
        """
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - fields
        if unknown:
            raise ConfigError(
                f"Params: unknown field(s) {sorted(unknown)}; known: {sorted(fields)}"
            )
        base = dict(TIO2_AIR)
        g = np.zeros(dim)
        g[1] = -9.81
        base["gravity"] = g
        base["fluid_velocity"] = np.zeros(dim)
        base.update(values)
        dtype = dtype or jnp.result_type(float)
        arrays = {k: jnp.asarray(v, dtype=dtype) for k, v in base.items()}
        for k in ("gravity", "fluid_velocity"):
            if arrays[k].shape != (dim,):
                raise ConfigError(
                    f"Params.{k} has shape {arrays[k].shape}; dim={dim} needs ({dim},)"
                )
        p = cls(**arrays)
        if validate:
            p.validate()
        return p

    @classmethod
    def tio2(cls, dim: int = 2, **overrides) -> Params:
        """Realistic rutile TiO2 in air at 20 C (docs/physics.md 4.3)."""
        return cls.create(dim=dim, **overrides)

    @classmethod
    def seed(cls, dim: int = 2, **overrides) -> Params:
        """The seed paper's own choices: e = 0.9, D_c = 0.02 nm (docs/physics.md 4.3, 8.7).

        The paper's D_c is unphysical (400x the cohesion of 0.4 nm); this preset exists
        to reproduce its figures, next to the physical default :meth:`tio2`.
        """
        values = dict(SEED_VALUES)
        values.update(overrides)
        return cls.create(dim=dim, **values)

    def replace(self, **changes) -> Params:
        """A copy with some fields changed (arrays, not validated: usable in jit)."""
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ derived
    @property
    def effective_modulus(self) -> jax.Array:
        """Pair E* = E / (2 (1 - nu^2)) for identical materials (Pa), docs/physics.md 1."""
        return self.youngs_modulus / (2.0 * (1.0 - self.poisson_ratio**2))

    @property
    def cohesion_strength(self) -> jax.Array:
        """kappa = A / D_c^2 (N/m): the only combination of A and D_c that matters."""
        return self.hamaker / self.contact_distance**2

    @property
    def dim(self) -> int:
        return int(self.gravity.shape[-1])

    def validate(self) -> None:
        """Check every value on the host; raise :class:`ConfigError` naming it.

        Traced values (inside jit/vmap/grad) cannot be checked and are skipped.
        """
        if any(isinstance(v, jax.core.Tracer) for v in jax.tree.leaves(self)):
            return
        for f in dataclasses.fields(self):
            a = np.asarray(getattr(self, f.name))
            if not np.all(np.isfinite(a)):
                raise ConfigError(f"Params.{f.name}={a.tolist()!r}: must be finite")
        rules = {
            "restitution": (0.0, 1.0, "in [0, 1]"),
            "friction": (0.0, math.inf, ">= 0"),
            "hamaker": (0.0, math.inf, ">= 0 (J)"),
            "porosity": (0.0, 0.99, "in [0, 0.99]"),
            "fluid_viscosity": (0.0, math.inf, ">= 0 (Pa s)"),
            "fluid_density": (0.0, math.inf, ">= 0 (kg/m^3)"),
            "temperature": (0.0, math.inf, ">= 0 (K)"),
        }
        for name, (lo, hi, text) in rules.items():
            a = np.asarray(getattr(self, name))
            if np.any(a < lo) or np.any(a > hi):
                raise ConfigError(f"Params.{name}={a.tolist()!r}: must be {text}")
        for name, unit in (
            ("contact_distance", "m"),
            ("youngs_modulus", "Pa"),
            ("particle_density", "kg/m^3"),
            ("mean_free_path", "m"),
            ("stick_temperature", "-"),
        ):
            a = np.asarray(getattr(self, name))
            if np.any(a <= 0):
                raise ConfigError(f"Params.{name}={a.tolist()!r}: must be > 0 ({unit})")
        nu = np.asarray(self.poisson_ratio)
        if np.any(nu <= -1) or np.any(nu >= 0.5):
            raise ConfigError(f"Params.poisson_ratio={nu.tolist()!r}: must be in (-1, 0.5)")

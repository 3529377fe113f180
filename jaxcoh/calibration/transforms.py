"""Parameter transforms: which ``Params`` are free and their unconstrained form.

``log`` for positive values, ``logit`` for values in (0, 1) (``restitution``,
``porosity``), a scaled logit for ``poisson_ratio`` in (-1, 0.5), identity for
vectors. The name ``cohesion_strength`` (alias ``kappa``) fits kappa = A / D_c^2
directly (``hamaker`` is set to kappa D_c^2 with the base D_c).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxcoh.errors import ConfigError
from jaxcoh.params import Params
from jaxcoh.tables import FIT_ALIASES, KAPPA

#: Short names accepted wherever a parameter is named (one table, kept with the
#: jax-free checks of ``jaxcoh.tables``).
ALIASES = FIT_ALIASES
_UNIT = ("restitution", "porosity")
_IDENTITY = ("gravity", "fluid_velocity")
_FIELDS = tuple(f.name for f in dataclasses.fields(Params))


def canonical(name: str) -> str:
    """The ``Params`` field (or ``cohesion_strength``) a user-facing name stands for."""
    name = ALIASES.get(name.strip(), name.strip())
    if name not in _FIELDS and name != KAPPA:
        raise ConfigError(f"cannot fit {name!r}: not a Params field; known: "
                          f"{sorted(_FIELDS + (KAPPA,))} or aliases {sorted(ALIASES)}")
    return name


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


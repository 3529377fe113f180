"""Static simulation settings: a frozen, hashable, validated dataclass.

Changing a :class:`Config` recompiles the step; changing :class:`jaxcoh.Params` does not.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

from jaxcoh.errors import ConfigError

DRAG_LAWS = ("schiller_naumann", "stokes", "none")
COHESION_LAWS = ("consistent", "seed_literal", "jkr", "none")
CRITERIA = ("kh_impulse", "zhou_li", "none")
FRICTION_LOADS = ("seed", "net")


def _choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"Config.{name}={value!r} is not one of {allowed}")


@dataclasses.dataclass(frozen=True)
class Config:
    """Static settings of a simulation (hashable; a change recompiles).

    Attributes:
      dim: spatial dimension, 2 or 3. In 2-D the particles are still spheres moving in
        a plane (mass and inertia of a sphere), spin is the scalar about z.
      box: box extents (m), one per dimension; the box is ``[0, box[k]]`` on axis k
        with a solid wall on every face. Gravity points along ``-y`` (axis 1) by
        default (see ``Params.gravity``).
      dt: time step (s). Fluid forces are integrated exactly for linear drag, so dt is
        limited by the collision rate, not by the particle relaxation time.
      capacity: number of particle slots (fixed; agglomerates free slots by masking).
      drag: ``"schiller_naumann"`` (default), ``"stokes"`` (the paper) or ``"none"``.
      cohesion: cohesive impulse J_c: ``"consistent"`` (docs/physics.md 4.2, default),
        ``"seed_literal"`` (the paper's 0.238 form), ``"jkr"`` (energy-based JKR law:
        stick when (1/2) m* v_n^2 <= W_adh, else v+ = e sqrt(v_n^2 - v_crit^2),
        docs/physics.md 15) or ``"none"``.
      criterion: agglomeration test: ``"kh_impulse"`` (J_c >= e m* v_n, default),
        ``"zhou_li"`` (beta > 1, docs/physics.md 5) or ``"none"`` (never merge).
      merge: merge sticking pairs into one agglomerate slot. With ``False`` a sticking
        pair is made perfectly inelastic in the normal direction instead.
      wall_cohesion: apply the cohesion law at walls too (sphere on a flat wall:
        m* = m, R* = r).
      friction_load: Coulomb bound with cohesion: ``"seed"`` uses the compressive load
        (1+e) m* v_n + J_c (the paper's S4-S7), ``"net"`` uses (1+e) m* v_n - J_c.
      flow: optional fluid velocity field ``u(x, t) -> (dim,)`` written in JAX (m/s),
        added to ``Params.fluid_velocity``. ``None``: the uniform current only.
      faxen: add the Faxen term D^2/24 lap(u) and the fluid acceleration
        rho_f V Du/Dt of a non-uniform ``flow`` (docs/physics.md 2.1).
      cunningham: Cunningham slip correction of the drag (sub-micron particles).
      brownian: thermal (Ornstein-Uhlenbeck) forcing at ``Params.temperature``.
      brownian_bridge: with ``brownian``, also collide pairs whose Brownian path
        touches inside a step although the in-step path between its end points does
        not (a random event with the Brownian-bridge crossing probability,
        docs/physics.md 14); without it the collision rate converges to the true one
        only as sqrt(dt).
      porous_merge: size merged agglomerates with ``Params.porosity`` (else compact).
      n_rounds: collision rounds per step (each particle in at most one event a round,
        events accepted in time-of-impact order).
      wall_rounds: extra wall-only rounds after the pair rounds.
      pair_capacity: size of the buffer of pairs that can touch within one step;
        0 picks ``max(64, 2 capacity)`` (at most all pairs), enough for dense,
        touching packings. Overflow is a status bit (``run`` grows it).
      contact_capacity: size of the buffer of touching pairs that the resting-contact
        solvers, friction and the overlap projection work on; 0 picks the candidate
        buffer's size (always enough). :func:`jaxcoh.simulate.run` and
        :func:`jaxcoh.ensemble.run` size both buffers from what the initial state
        needs (``sized``; an ensemble's largest member) and grow them on overflow (a
        status bit).
      rest_factor: a contact that persists from the step start and approaches slower
        than ``rest_factor * |a_n| * dt`` (a_n: the normal acceleration pressing it
        on) is resting: it is made inelastic and the pressing acceleration is carried
        by the contact (docs/physics.md 7.5; impacts of bodies that were apart keep
        their rebound at any dt).
      overlap_tolerance: relative overlap (of r_i + r_j, or r at a wall) beyond which
        the end-of-step projection separates bodies (momentum-free, mass-weighted).
      projection_iterations: Jacobi sweeps of that projection and of the resting-
        contact solvers (a stack of k bodies needs about k sweeps).
      cutoff: neighbour-list cutoff (m); ``None`` picks one from the initial state.
      skin: neighbour-list skin / rebuild threshold (m); ``None`` picks one.
      neighbor_capacity_multiplier: head-room of jax-md's neighbour buffer.
      v_min: floor on the approach speed inside J_c (m/s); J_c ~ v_n^(-1/5).
    """

    dim: int = 2
    box: tuple[float, ...] = (2.0, 2.0)
    dt: float = 1e-3
    capacity: int = 16
    drag: str = "schiller_naumann"
    cohesion: str = "consistent"
    criterion: str = "kh_impulse"
    merge: bool = True
    wall_cohesion: bool = False
    friction_load: str = "seed"
    flow: Callable | None = None
    faxen: bool = True
    cunningham: bool = False
    brownian: bool = False
    brownian_bridge: bool = True
    porous_merge: bool = False
    n_rounds: int = 4
    wall_rounds: int = 2
    pair_capacity: int = 0
    contact_capacity: int = 0
    rest_factor: float = 2.0
    overlap_tolerance: float = 1e-6
    projection_iterations: int = 8
    cutoff: float | None = None
    skin: float | None = None
    neighbor_capacity_multiplier: float = 1.5
    v_min: float = 1e-9

    def __post_init__(self):
        if self.dim not in (2, 3):
            raise ConfigError(f"Config.dim={self.dim!r}: must be 2 or 3")
        box = tuple(float(b) for b in self.box)
        object.__setattr__(self, "box", box)
        if len(box) != self.dim:
            raise ConfigError(
                f"Config.box={box!r} has {len(box)} extents; dim={self.dim} needs "
                f"{self.dim}"
            )
        for k, b in enumerate(box):
            if not (math.isfinite(b) and b > 0):
                raise ConfigError(f"Config.box[{k}]={b!r}: must be finite and > 0 (m)")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ConfigError(f"Config.dt={self.dt!r}: must be finite and > 0 (s)")
        if not (isinstance(self.capacity, int) and self.capacity >= 1):
            raise ConfigError(f"Config.capacity={self.capacity!r}: must be an int >= 1")
        _choice("drag", self.drag, DRAG_LAWS)
        _choice("cohesion", self.cohesion, COHESION_LAWS)
        _choice("criterion", self.criterion, CRITERIA)
        _choice("friction_load", self.friction_load, FRICTION_LOADS)
        if self.flow is not None and not callable(self.flow):
            raise ConfigError(f"Config.flow={self.flow!r}: must be callable u(x, t)")
        for name in ("n_rounds", "wall_rounds", "projection_iterations"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise ConfigError(f"Config.{name}={v!r}: must be an int >= 0")
        if self.n_rounds < 1:
            raise ConfigError(f"Config.n_rounds={self.n_rounds!r}: must be >= 1")
        if not (isinstance(self.pair_capacity, int) and self.pair_capacity >= 0):
            raise ConfigError(
                f"Config.pair_capacity={self.pair_capacity!r}: must be an int >= 0"
            )
        if not (isinstance(self.contact_capacity, int) and self.contact_capacity >= 0):
            raise ConfigError(
                f"Config.contact_capacity={self.contact_capacity!r}: must be an int >= 0"
            )
        for name in ("rest_factor", "overlap_tolerance", "v_min"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"Config.{name}={v!r}: must be finite and >= 0")
        for name in ("cutoff", "skin"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ConfigError(f"Config.{name}={v!r}: must be None or > 0 (m)")
        if not self.neighbor_capacity_multiplier >= 1.0:
            raise ConfigError(
                "Config.neighbor_capacity_multiplier="
                f"{self.neighbor_capacity_multiplier!r}: must be >= 1"
            )

    @property
    def spin_dim(self) -> int:
        """Components of the angular velocity: 1 (about z) in 2-D, 3 in 3-D."""
        return 1 if self.dim == 2 else 3

    @property
    def pairs(self) -> int:
        """Resolved size of the candidate-pair buffer."""
        if self.pair_capacity:
            return self.pair_capacity
        n = self.capacity
        return max(min(max(64, 2 * n), n * (n - 1) // 2), 1)

    @property
    def contacts(self) -> int:
        """Resolved size of the touching-pair buffer."""
        if self.contact_capacity:
            return min(self.contact_capacity, self.pairs)
        return self.pairs

    def replace(self, **changes) -> Config:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

"""Cohesion laws: small static objects behind one interface (docs/physics.md 4, 5, 15).

A law decides, for a colliding pair at approach speed ``v_n`` (> 0 approaching), how
much cohesive normal impulse the pair receives and whether it sticks (and so, with
``Config.merge``, merges into an agglomerate). Every law is a frozen, hashable
dataclass resolved once from :class:`jaxcoh.Config` by :func:`resolve`; its methods
take the differentiable :class:`jaxcoh.Params` and arrays of pairs, so they live
inside ``jit`` and ``vmap``, and changing a parameter never recompiles.

The interface (:class:`CohesionLaw`):

* ``cohesive_impulse(params, m1, m2, r1, r2, v_n)``: the law's cohesive impulse J_c
  (N s, >= 0): the observable recorded per slot (``StepInfo.cohesive_impulse``);
* ``applied_impulse(params, m1, m2, r1, r2, v_n, e, j_c)``: the normal cohesive
  impulse actually applied on particle 1 along +n (N s). The approach speed after the
  collision is v_n+ = -e v_n + applied / m*, and a pair that does not stick keeps
  separating (applied < e m* v_n);
* ``stick_margin(params, m1, m2, r1, r2, v_n)``: a log margin, continuous in the
  parameters (the relaxed criterion is a sigmoid of it), and ``sticks(margin)``;
* ``critical_velocity(params, m1, m2, r1, r2)``: the head-on approach speed below
  which the pair sticks (arrays; jit-able);
* ``kappa_exponents``: how the Hamaker constant A and the contact distance D_c enter
  (every law here depends on them only through kappa = A / D_c^2), and
  ``v_crit_kappa_exponent``: d ln v_crit / d ln kappa, ``v_crit_modulus_exponent``:
  d ln v_crit / d ln E*. Calibration's identifiability report reads them from the law
  in use.

Laws: :class:`KosinskiHoffmann` (``cohesion="consistent"``/``"seed_literal"``),
:class:`ZhouLi` (``criterion="zhou_li"``), :class:`JKR` (``cohesion="jkr"``, energy
based, docs/physics.md 15) and the base class (``"none"``).

A new law is one new subclass and its tests; :func:`resolve` maps the
``Config.cohesion`` / ``Config.criterion`` strings onto the laws.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax
import jax.numpy as jnp

from jaxcoh.params import Params

#: Hertz contact-time constant: t_c = HERTZ_TIME (m*^2 / (R* E*^2 v))^(1/5).
#: 2 * (2/5) B(2/5, 1/2) (15/16)^(2/5) = 2.8683 (docs/physics.md 4.2, 10.11).
HERTZ_TIME = (
    2.0 * 0.4 * math.gamma(0.4) * math.gamma(0.5) / math.gamma(0.9) * (15.0 / 16.0) ** 0.4
)
#: The seed paper's literal constant in S10 (= 2.868 / 12 rounded).
SEED_CONSTANT = 0.238


def reduced(a, b):
    """a b / (a + b)."""
    return a * b / (a + b)


def log_kappa(params: Params):
    """ln(A / D_c^2), from the ratio itself: (A, D_c) -> (4A, 2D_c) is bit-exact."""
    return jnp.log(params.hamaker / params.contact_distance**2)


def _with_safe_hamaker(params: Params):
    """(A > 0 mask, params with A = 1 where A <= 0): logs stay finite (double-where)."""
    has = params.hamaker > 0
    return has, params.replace(hamaker=jnp.where(has, params.hamaker, 1.0))


def relaxed_stick(params: Params, margin):
    """Sigmoid of the stick margin: the differentiable (soft) stick probability."""
    return jax.nn.sigmoid(margin / params.stick_temperature)


@dataclasses.dataclass(frozen=True)
class CohesionLaw:
    """Base law: no cohesion (J_c = 0, never sticks).

    Attributes:
      v_min: floor on the approach speed inside singular expressions (m/s).
      merges: whether the law's stick decision is used (``Config.criterion`` is not
        ``"none"``); with ``False`` the margin is -inf and no pair sticks.
    """

    v_min: float = 1e-9
    merges: bool = True

    name: ClassVar[str] = "none"
    #: A, D_c enter only through A^a D_c^b, here kappa = A / D_c^2.
    kappa_exponents: ClassVar[dict] = {"hamaker": 1.0, "contact_distance": -2.0}
    #: d ln v_crit / d ln kappa.
    v_crit_kappa_exponent: ClassVar[float] = 5.0 / 6.0
    #: d ln v_crit / d ln E* (J_c ~ E*^(-2/5) for the impulse laws).
    v_crit_modulus_exponent: ClassVar[float] = -1.0 / 3.0

    def cohesive_impulse(self, params: Params, m1, m2, r1, r2, v_n):
        """J_c (N s) of pairs at approach speed v_n."""
        return jnp.zeros_like(v_n)

    def applied_impulse(self, params: Params, m1, m2, r1, r2, v_n, e, j_c):
        """Normal cohesive impulse applied along +n on particle 1 (N s).

        The default caps J_c at e m* v_n: without a merge the cohesive impulse can at
        most stop the separation (v_n+ = -e v_n + J/m* <= 0).
        """
        return jnp.minimum(j_c, e * reduced(m1, m2) * v_n)

    def _margin(self, params: Params, m1, m2, r1, r2, v_n):
        return jnp.full_like(v_n, -jnp.inf)

    def stick_margin(self, params: Params, m1, m2, r1, r2, v_n):
        """Log margin of the stick decision (see :meth:`sticks`); -inf never sticks."""
        if not self.merges:
            return jnp.full_like(v_n, -jnp.inf)
        has, safe = _with_safe_hamaker(params)
        return jnp.where(has, self._margin(safe, m1, m2, r1, r2, v_n), -jnp.inf)

    def sticks(self, margin):
        """The hard stick decision from the margin."""
        return margin >= 0

    def critical_velocity(self, params: Params, m1, m2, r1, r2):
        """Head-on approach speed below which the pair sticks (m/s; 0 if never).

        Both impulse criteria have margin(v) = margin(1) - (6/5) ln v.
        """
        one = jnp.ones_like(jnp.asarray(m1, dtype=jnp.result_type(float)))
        margin = self.stick_margin(params, m1, m2, r1, r2, one)
        return jnp.where(jnp.isfinite(margin), jnp.exp(margin / 1.2), 0.0)


@dataclasses.dataclass(frozen=True)
class KosinskiHoffmann(CohesionLaw):
    """Kosinski-Hoffmann cohesive impulse: van der Waals force times Hertz time.

    docs/physics.md 4.2: J_c = A R* / (6 D_c^2) * 2.868 (m*^2 / (R* E*^2 v_n))^(1/5)
    (consistent form). With ``literal`` the seed paper's S10,
    J_c = 0.238 (m^2 / (E*^2 v_n))^(1/5) A r^(4/5) / D_c^2, with the pair means of m
    and r standing for its single-particle m and r. The pair sticks when
    J_c >= e m* v_n (the normal relative velocity after the impulses does not
    separate): margin ln(J_c / (e m* v_n)). Computed in logs, so micron-scale
    m*^2 / E*^2 never underflows in float32.
    """

    literal: bool = False

    name: ClassVar[str] = "kh_impulse"

    def log_impulse(self, params: Params, m1, m2, r1, r2, v_n):
        """ln J_c (A > 0 assumed; v_n floored at ``v_min``)."""
        v = jnp.maximum(v_n, self.v_min)
        e_star = params.effective_modulus
        if self.literal:
            m = 0.5 * (m1 + m2)
            r = 0.5 * (r1 + r2)
            return (math.log(SEED_CONSTANT)
                    + 0.2 * (2.0 * jnp.log(m) - 2.0 * jnp.log(e_star) - jnp.log(v))
                    + log_kappa(params) + 0.8 * jnp.log(r))
        m_eff = reduced(m1, m2)
        r_eff = reduced(r1, r2)
        log_force = log_kappa(params) + jnp.log(r_eff) - math.log(6.0)
        log_tc = math.log(HERTZ_TIME) + 0.2 * (
            2.0 * jnp.log(m_eff) - jnp.log(r_eff) - 2.0 * jnp.log(e_star) - jnp.log(v))
        return log_force + log_tc

    def cohesive_impulse(self, params: Params, m1, m2, r1, r2, v_n):
        has, safe = _with_safe_hamaker(params)
        return jnp.where(has, jnp.exp(self.log_impulse(safe, m1, m2, r1, r2, v_n)), 0.0)

    def _margin(self, params: Params, m1, m2, r1, r2, v_n):
        v = jnp.maximum(v_n, self.v_min)
        e = jnp.maximum(params.restitution, 1e-12)
        return (self.log_impulse(params, m1, m2, r1, r2, v_n)
                - jnp.log(e * reduced(m1, m2) * v))


@dataclasses.dataclass(frozen=True)
class ZhouLi(KosinskiHoffmann):
    """Zhou-Li agglomeration parameter beta = F_c / F_coll (docs/physics.md 5).

    F_c = A R* / (6 D_c^2), F_coll = K^(2/5) (5 m* v^2 / 4)^(3/5) with
    K = (4/3) E* sqrt(R*) (the Hertz peak force). The pair sticks when beta > 1.
    The K&H impulse is never stacked on it: a pair with beta <= 1 separates with its
    restitution alone (applied impulse 0); J_c is still recorded (K&H, ``literal``
    as set) as the observable.
    """

    name: ClassVar[str] = "zhou_li"

    def applied_impulse(self, params: Params, m1, m2, r1, r2, v_n, e, j_c):
        return jnp.zeros_like(v_n)

    def _margin(self, params: Params, m1, m2, r1, r2, v_n):
        v = jnp.maximum(v_n, self.v_min)
        m_eff = reduced(m1, m2)
        r_eff = reduced(r1, r2)
        log_fc = log_kappa(params) + jnp.log(r_eff) - math.log(6.0)
        log_k = (math.log(4.0 / 3.0) + jnp.log(params.effective_modulus)
                 + 0.5 * jnp.log(r_eff))
        log_fmax = 0.4 * log_k + 0.6 * (math.log(1.25) + jnp.log(m_eff)
                                        + 2.0 * jnp.log(v))
        return log_fc - log_fmax

    def sticks(self, margin):
        return margin > 0


def resolve(config) -> CohesionLaw:
    """The law that ``config.cohesion`` and ``config.criterion`` select.

    ``cohesion="jkr"`` carries its own (energy) stick decision: it goes with
    ``criterion="kh_impulse"`` (the default, read as "the law's own criterion") or
    ``"none"`` (never merge); ``"zhou_li"`` is a force criterion and is refused.
    """
    merges = config.criterion != "none"
    if config.cohesion == "none":
        return CohesionLaw(v_min=config.v_min, merges=False)
    if config.cohesion == "jkr":
        if config.criterion == "zhou_li":
            from jaxcoh.errors import ConfigError

            raise ConfigError("Config.criterion='zhou_li' does not apply to "
                              "cohesion='jkr' (its own energy criterion): use "
                              "'kh_impulse' or 'none'")
        return JKR(v_min=config.v_min, merges=merges)
    literal = config.cohesion == "seed_literal"
    if config.criterion == "zhou_li":
        return ZhouLi(v_min=config.v_min, merges=True, literal=literal)
    return KosinskiHoffmann(v_min=config.v_min, merges=merges, literal=literal)


#: JKR work-loss constant c_W in W_adh = c_W (gamma^5 R*^4 / E*^2)^(1/3), gamma the
#: surface energy of one surface (work of adhesion w = 2 gamma), the contact breaking
#: at the fixed-grip JKR instability (see :class:`JKR`): the integral of the tensile
#: branch in closed form, (2^(2/3) + 12 2^(1/3)) pi^(5/3) / 5 = 22.5163
#: (= pi^(5/3) (1 + 6 2^(2/3)) / 10 in units of (w^5 R*^4 / E*^2)^(1/3)).
JKR_WORK_CONSTANT = (2.0 ** (2.0 / 3.0) + 12.0 * 2.0 ** (1.0 / 3.0)) * math.pi ** (
    5.0 / 3.0) / 5.0
#: Israelachvili's gamma = A / (24 pi D_c^2).
GAMMA_FACTOR = 24.0 * math.pi


@dataclasses.dataclass(frozen=True)
class JKR(CohesionLaw):
    """Energy-based JKR cohesion: stick below the adhesion work, sqrt rebound above it.

    docs/physics.md 15. The surface energy is tied to the Hamaker constant and the
    contact distance (Israelachvili): gamma = A / (24 pi D_c^2) = kappa / (24 pi), work
    of adhesion w = 2 gamma, JKR pull-off force F_c = 3 pi gamma R*. The law depends on
    A and D_c only through kappa = A / D_c^2 (docs/physics.md 12), and
    v_crit ~ kappa^(5/6).

    **Work lost to adhesion.** JKR (Johnson, Kendall & Roberts, Proc. R. Soc. A 324,
    1971) in the contact radius a:

        delta(a) = a^2 / R* - sqrt(2 pi w a / E*),
        F(a)     = 4 E* a^3 / (3 R*) - sqrt(8 pi w E* a^3).

    On approach the contact snaps in at delta = 0 (a^3 = 2 pi w R*^2 / E*, no work:
    delta is fixed during the jump), is loaded and unloaded reversibly along the
    curve, and on unloading follows the tensile branch (delta < 0) until it breaks.
    The kinetic energy lost is the work of the tensile branch,

        W_adh = - integral_{a_f}^{a(delta=0)} F(a) delta'(a) da.

    Break point: the fixed-grip (displacement-controlled) instability
    d delta / d a = 0, a_f^3 = pi w R*^2 / (8 E*) = a_0^3 / 36 (a_0 the zero-load
    radius), delta_f = -a_0^2 / (2 6^(1/3) R*), the separation criterion Thornton &
    Ning (Powder Technol. 99, 154, 1998) use for an impacting sphere: the sphere is
    not held at fixed load, it keeps moving outwards past the pull-off force -F_c
    (reached at a_0 / 16^(1/3)) and separates where the adhesive neck can no longer
    follow the displacement. Scaling a by (w R*^2 / E*)^(1/3) makes the integral a
    pure number: W_adh = c_W (gamma^5 R*^4 / E*^2)^(1/3) with
    c_W = (2^(2/3) + 12 2^(1/3)) pi^(5/3) / 5 = 22.516 (the integral is elementary;
    the fixed-load break, a_0 / 16^(1/3), would give 21.75, and breaking only at
    a = 0 20.38, so the choice moves v_crit by under 5 %). Then
    v_crit^2 = 2 W_adh / m*; for a sphere on a flat wall (m* = m, R* = r) this is
    v_crit = 1.84 [w^5 / (rho^3 E*^2 r^5)]^(1/6), Thornton & Ning's constant with
    their surface-energy symbol read as the work of adhesion w = 2 gamma.

    **Collision.** A pair at normal approach speed v sticks when (1/2) m* v^2 <= W_adh
    (margin 0.5 ln(2 W_adh / (m* v^2)) = ln(v_crit / v) >= 0); above, the elastic
    energy balance leaves (1/2) m* (v^2 - v_crit^2) and the restitution e acts on the
    whole impact: v+ = e sqrt(v^2 - v_crit^2). The normal impulse relative to the
    plain restitutive one is the cohesive impulse
    J_c = e m* (v - sqrt(max(v^2 - v_crit^2, 0))) (= e m* v when stuck), so with the
    step's v_n+ = -e v_n + J_c / m* the pair separates at e sqrt(v^2 - v_crit^2).
    Everything is computed in logs (gamma^5 R*^4 / E*^2 ~ 1e-59 for micron TiO2
    underflows float32) and sqrt(v^2 - v_crit^2) = v sqrt(-expm1(2 ln(v_crit / v)))
    with the double-where guard, so gradients are finite at and below v_crit.
    """

    name: ClassVar[str] = "jkr"
    #: v_crit ~ (gamma^5 / E*^2)^(1/6): kappa^(5/6) E*^(-1/3).
    v_crit_kappa_exponent: ClassVar[float] = 5.0 / 6.0
    v_crit_modulus_exponent: ClassVar[float] = -1.0 / 3.0
    #: c_W of W_adh = c_W (gamma^5 R*^4 / E*^2)^(1/3).
    work_constant: ClassVar[float] = JKR_WORK_CONSTANT

    def log_work(self, params: Params, m1, m2, r1, r2):
        """ln W_adh (J), A > 0 assumed."""
        log_gamma = log_kappa(params) - math.log(GAMMA_FACTOR)
        r_eff = reduced(r1, r2)
        return (math.log(self.work_constant)
                + (5.0 * log_gamma + 4.0 * jnp.log(r_eff)
                   - 2.0 * jnp.log(params.effective_modulus)) / 3.0)

    def log_critical_velocity(self, params: Params, m1, m2, r1, r2):
        """ln v_crit = 0.5 ln(2 W_adh / m*) (A > 0 assumed)."""
        return 0.5 * (math.log(2.0) + self.log_work(params, m1, m2, r1, r2)
                      - jnp.log(reduced(m1, m2)))

    def _margin(self, params: Params, m1, m2, r1, r2, v_n):
        v = jnp.maximum(v_n, self.v_min)
        return self.log_critical_velocity(params, m1, m2, r1, r2) - jnp.log(v)

    def rebound_factor(self, params: Params, m1, m2, r1, r2, v_n):
        """sqrt(max(1 - (v_crit / v)^2, 0)): v+ = e v_n * this (0 when stuck)."""
        has, safe = _with_safe_hamaker(params)
        v = jnp.maximum(v_n, self.v_min)
        log_ratio = self.log_critical_velocity(safe, m1, m2, r1, r2) - jnp.log(v)
        log_ratio = jnp.where(has, log_ratio, -jnp.inf)
        frac = -jnp.expm1(2.0 * log_ratio)  # 1 - (v_crit / v)^2
        ok = frac > 0
        return jnp.where(ok, jnp.sqrt(jnp.where(ok, frac, 1.0)), 0.0)

    def _impulse(self, params: Params, m1, m2, r1, r2, v_n, e):
        factor = self.rebound_factor(params, m1, m2, r1, r2, v_n)
        return e * reduced(m1, m2) * v_n * (1.0 - factor)

    def cohesive_impulse(self, params: Params, m1, m2, r1, r2, v_n):
        """J_c = e m* (v - sqrt(max(v^2 - v_crit^2, 0))) (N s), e = restitution."""
        return self._impulse(params, m1, m2, r1, r2, v_n, params.restitution)

    def applied_impulse(self, params: Params, m1, m2, r1, r2, v_n, e, j_c):
        """e m* (v - sqrt(max(v^2 - v_crit^2, 0))) with the step's e (<= e m* v)."""
        return self._impulse(params, m1, m2, r1, r2, v_n, e)

    def critical_velocity(self, params: Params, m1, m2, r1, r2):
        """v_crit = sqrt(2 W_adh / m*) (m/s; 0 when A <= 0)."""
        has, safe = _with_safe_hamaker(params)
        return jnp.where(has, jnp.exp(self.log_critical_velocity(safe, m1, m2, r1, r2)),
                         0.0)

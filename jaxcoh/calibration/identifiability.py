"""Uncertainty and identifiability at an optimum (docs/physics.md 12).

Gauss-Newton information at the optimum: standard errors, 95 % intervals,
correlations, eigen-decomposition and a plain report of the directions the data do
not determine (the A-D_c ridge; the combination with E*). The parameter scalings of
the report come from the cohesion law of the problem (``law.kappa_exponents``: how A
and D_c enter, ``law.v_crit_kappa_exponent`` and ``law.v_crit_modulus_exponent``: how
kappa and E* set v_crit), not from one law's formula.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxcoh import cohesion
from jaxcoh.calibration.problems import FAST_COMPILE, check_status
from jaxcoh.calibration.transforms import ALIASES, Parametrization, canonical
from jaxcoh.params import Params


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
      derived: kappa = A/D_c^2 (and kappa' = A/(D_c^2 E^0.4), the exponent from
        the law) when their inputs are free.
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


def uncertainty(problem, params: Params, free: Sequence[str], rcond: float = 1e-9,
                jacobian=None, residuals=None, law=None) -> Uncertainty:
    """Standard errors, 95 % intervals, correlations and identifiability at ``params``.

    Gauss-Newton: J = d r / d z at the optimum, information F = J^T J / s^2 with s = 1
    when the data carry sigma, else s^2 = RSS / (n - p). Directions with an eigenvalue
    below ``rcond`` times the largest are reported as undetermined (for A and D_c:
    d ln A : d ln D_c = 2 : 1, docs/physics.md 12) and left out of the covariance
    (pseudo-inverse); the combinations of the log entries they leave fixed are
    reported with their own intervals.

    Args:
      jacobian, residuals: d r / d z and r at ``params`` if known already (what
        :func:`fit` returns from its solve, in the same coordinates); else computed
        here (one forward-mode pass, the model's status checked).
      law: the cohesion law whose scalings name the determined combinations
        (default: ``problem.law``, else Kosinski-Hoffmann's).
    """
    par = Parametrization.create(free, params)
    z = par.to_z(params)
    law = law or getattr(problem, "law", None) or cohesion.KosinskiHoffmann()

    if jacobian is None or residuals is None:
        def res(z):
            r, status = problem.residuals_and_status(par.to_params(z, params))
            return r, (r, status)

        jac, (r, status) = jax.jit(jax.jacfwd(res, has_aux=True),
                                   compiler_options=FAST_COMPILE)(z)
        check_status(status, "uncertainty")
        jac, r = np.asarray(jac), np.asarray(r)
    else:
        jac, r = np.asarray(jacobian), np.asarray(residuals)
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
            "data" + (f" (only kappa = {_kappa_text(law)} enters the collision "
                      f"model, {law.name} law, docs/physics.md 12)"
                      if {"hamaker", "contact_distance"} <= set(labels) else "")))
            if determined else None)
        undetermined = [u for u in undetermined if u is not None]
    derived = _derived(labels, z_np, cov, null, q, law)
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


def _kappa_text(law) -> str:
    a = law.kappa_exponents["hamaker"]
    b = law.kappa_exponents["contact_distance"]
    return "A/D_c^2" if (a, b) == (1.0, -2.0) else f"A^{a:g} D_c^{b:g}"


def modulus_exponent(law) -> float:
    """Exponent c of E in the combination A^a D_c^b E^c the collision data fix.

    Every law here sets the rebound through kappa and E* as v_crit does:
    v_crit ~ kappa^k E^m, so the determined combination is kappa E^(m / k)
    (-2/5 for both the impulse and the JKR law).
    """
    return law.v_crit_modulus_exponent / law.v_crit_kappa_exponent


def _derived(labels, z, cov, null, q, law=None):
    """kappa = A / D_c^2 and kappa' = kappa E^c (c from the law) when their inputs are
    free."""
    law = law or cohesion.KosinskiHoffmann()
    out = []
    if "hamaker" not in labels or "contact_distance" not in labels:
        return out
    kap = dict(law.kappa_exponents)
    for name, coefs in (("cohesion_strength", kap),
                        ("kappa_prime", dict(kap, youngs_modulus=modulus_exponent(law)))):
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


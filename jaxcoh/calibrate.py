"""Calibration: fit :class:`jaxcoh.Params` to data (docs/physics.md 9, 12, 15).

This module keeps the public names in one place; the code lives in
:mod:`jaxcoh.calibration`, split by idea:

* parameter transforms (:class:`Parametrization`: log, logit, ...; ``kappa``);
* problems: weighted residuals of one observable (:func:`trajectory_problem`,
  :func:`rebound_problem`, :func:`agglomeration_problem`, :func:`windowed_problem`,
  :func:`combine`), all running the engine through one
  :func:`~jaxcoh.calibration.problems.model_run`, every evaluation carrying the step
  status;
* fitting (:func:`fit`): Levenberg-Marquardt (optimistix, forward-mode Jacobians,
  starts vmapped; the default for tables) or optax Adam / L-BFGS;
* uncertainty and identifiability (:func:`uncertainty`), with the parameter scalings
  of the cohesion law in use;
* data tables (:func:`read_table`, :func:`write_table`, :func:`problem_from_table`;
  format in ``calibration/README.md``);
* reports and the ``jaxcoh calibrate`` command (:func:`plot_fit`,
  :func:`write_report`, :func:`calibrate_cli`).
"""

from jaxcoh.calibration.fitting import METHODS, FitResult, fit
from jaxcoh.calibration.identifiability import Uncertainty, modulus_exponent, uncertainty
from jaxcoh.calibration.problems import (
    ERROR_BITS,
    Combined,
    Model,
    Problem,
    agglomeration_problem,
    check_status,
    combine,
    matched_velocity,
    model_run,
    rebound_params,
    rebound_problem,
    rebound_setup,
    trajectory_problem,
    windowed_problem,
)
from jaxcoh.calibration.report import calibrate_cli, plot_fit, write_report
from jaxcoh.calibration.tables import (
    OBSERVABLES,
    problem_from_table,
    read_table,
    write_table,
)
from jaxcoh.calibration.transforms import ALIASES, KAPPA, Parametrization, canonical

#: Kept for scripts written against the single-module version.
_check_status = check_status

__all__ = [
    "ALIASES", "ERROR_BITS", "KAPPA", "METHODS", "OBSERVABLES", "Combined", "FitResult",
    "Model", "Parametrization", "Problem", "Uncertainty", "agglomeration_problem",
    "calibrate_cli", "canonical", "check_status", "combine", "fit", "matched_velocity",
    "model_run", "modulus_exponent", "plot_fit", "problem_from_table", "read_table",
    "rebound_params", "rebound_problem", "rebound_setup", "trajectory_problem",
    "uncertainty", "windowed_problem", "write_report", "write_table",
]

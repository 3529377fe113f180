"""Calibration, by idea (the public names are re-exported by :mod:`jaxcoh.calibrate`).

* :mod:`~jaxcoh.calibration.transforms`: free parameters and their unconstrained form;
* :mod:`~jaxcoh.calibration.problems`: residuals of an observable, the engine run
  written once (:func:`~jaxcoh.calibration.problems.model_run`), status checks;
* :mod:`~jaxcoh.calibration.fitting`: Levenberg-Marquardt (optimistix) and optax;
* :mod:`~jaxcoh.calibration.identifiability`: intervals and undetermined directions;
* :mod:`~jaxcoh.calibration.tables`: the CSV data tables;
* :mod:`~jaxcoh.calibration.report`: figures, reports and the ``calibrate`` command.
"""

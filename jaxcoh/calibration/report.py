"""Reports of a fit: figure (data, model, residuals, loss history), text, JSON, and
the ``jaxcoh calibrate`` command behind :func:`jaxcoh.cli.main`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from jaxcoh.calibration.fitting import FitResult, fit
from jaxcoh.calibration.problems import check_status
from jaxcoh.calibration.tables import problem_from_table, read_table
from jaxcoh.calibration.transforms import canonical
from jaxcoh.errors import ConfigError


def _panels(problem):
    return tuple(problem.problems)


def plot_fit(result: FitResult, problem, path, truth: dict | None = None) -> Path:
    """Figure: per observable the data against the fitted model (top) and the
    residuals (data - model) / sigma (bottom); the loss history of every start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    probs = _panels(problem)
    n = len(probs)
    # The model at the optimum from the fit's own residuals (no new model compile).
    fitted = None
    if result.residuals is not None and np.size(result.residuals) == sum(
            p.y.size for p in probs):
        fitted = np.split(np.asarray(result.residuals),
                          np.cumsum([p.y.size for p in probs])[:-1])
    fig, axes = plt.subplots(2, n + 1, figsize=(4.5 * (n + 1), 6.0),
                             gridspec_kw=dict(height_ratios=(2, 1)), squeeze=False)
    for k, pr in enumerate(probs):
        ax, axr = axes[0, k], axes[1, k]
        if fitted is not None:
            model = pr.y + fitted[k] * pr.scale
        else:
            model, status = (np.asarray(a) for a in pr.evaluate(result.params))
            check_status(status, f"plot of {pr.name}")
        order = np.argsort(pr.x, kind="stable")
        if pr.sigma is not None:
            ax.errorbar(pr.x, pr.y, yerr=pr.sigma, fmt="o", ms=3, label="data")
        else:
            ax.plot(pr.x, pr.y, "o", ms=3, label="data")
        law = f" ({pr.law.name} law)" if pr.law is not None else ""
        ax.plot(pr.x[order], model[order], "-", label="fitted model" + law)
        ax.set_ylabel(pr.ylabel)
        ax.set_title(pr.name)
        ax.legend(fontsize=8)
        axr.axhline(0.0, color="k", lw=0.6)
        axr.plot(pr.x, (pr.y - model) / pr.scale, "o", ms=3)
        axr.set_xlabel(pr.xlabel)
        axr.set_ylabel("(data - model) / " + ("sigma" if pr.known_sigma else "rms"))
    ax = axes[0, -1]
    for k, h in enumerate(result.history):
        h = h[np.isfinite(h)]
        ax.semilogy(np.arange(1, len(h) + 1), np.maximum(h, 1e-300),
                    lw=2 if k == result.best else 0.8)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss 0.5 mean(r^2)")
    ax.set_title(f"loss history ({result.method}, all starts)")
    axes[1, -1].axis("off")
    axes[1, -1].text(0.0, 0.5, result.stop_text(), fontsize=7, wrap=True)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(result: FitResult, problem, out, name: str = "fit",
                 extra: dict | None = None) -> dict:
    """Write ``out/NAME.json``, ``out/NAME.txt`` and ``out/NAME.png``; return paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fig = plot_fit(result, problem, out / f"{name}.png")
    text = result.report()
    (out / f"{name}.txt").write_text(text + "\n")
    k = result.best
    rep = dict(estimate=result.estimate, loss=result.loss, method=result.method,
               n_iter=int(result.n_iter[k]), converged=bool(result.converged[k]),
               stop=dict(result.tolerances, result=result.result[k] if result.result
                         else None, text=result.stop_text()),
               wall_s=result.wall_s,
               losses=[float(v) for v in result.losses],
               history=[[float(v) for v in h[np.isfinite(h)]] for h in result.history],
               uncertainty=result.uncertainty.to_dict() if result.uncertainty else None)
    rep.update(extra or {})
    (out / f"{name}.json").write_text(json.dumps(rep, indent=1, default=float))
    return dict(figure=str(fig), text=str(out / f"{name}.txt"),
                json=str(out / f"{name}.json"))


def calibrate_cli(case_path, data_path, fit_names, out, law: str | None = None,
                  method: str | None = None) -> int:
    """``jaxcoh calibrate CASE.toml DATA.csv --fit e,kappa [--law jkr]``.

    Builds the case (``law``, when given, replaces its ``cohesion``), reads the data
    table, fits the named parameters (Levenberg-Marquardt from the case's values and
    ``starts - 1`` random starts, table metadata ``starts`` (default 4),
    ``max_steps``, ``method``), prints the estimates with 95 % intervals, the stopping
    rule and the identifiability report, and writes ``OUT/fit.png`` (data against
    the fitted model, residuals, loss history), ``OUT/fit.txt`` and ``OUT/fit.json``.
    """
    from jaxcoh.config import COHESION_LAWS
    from jaxcoh.scenarios import build, load_case

    if law is not None and law not in COHESION_LAWS:
        raise ConfigError(f"--law={law!r}: one of {COHESION_LAWS}")
    if not Path(data_path).exists():
        raise ConfigError(f"data file {str(data_path)!r} does not exist")
    free = [canonical(n) for n in fit_names]
    case = load_case(case_path)
    if law is not None:
        case = case.override(model={"cohesion": law})
    config, params, state = build(case)
    meta, cols = read_table(data_path)
    t0 = time.perf_counter()
    problem = problem_from_table(meta, cols, config, params, state, str(data_path))
    method = method or str(meta.get("method", "lm"))
    result = fit(problem, params, free, method=method,
                 n_starts=int(meta.get("starts", 4)),
                 max_steps=int(meta["max_steps"]) if "max_steps" in meta else None,
                 polish=5 if method != "lm" else 0)
    wall = time.perf_counter() - t0
    print(f"cohesion law: {config.cohesion}; fit wall time {wall:.1f} s "
          "(compile included)")
    print(result.report())
    paths = write_report(result, problem, out, extra=dict(
        case=str(case_path), data=str(data_path), fit=free, cohesion=config.cohesion,
        fit_wall_s=wall))
    print(f"wrote {paths['figure']}, {paths['text']}, {paths['json']}")
    return 0

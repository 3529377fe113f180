"""The ``jaxcoh`` command.

Subcommands::

    jaxcoh demo [--out DIR] [--quick]        the TiO2 demo: run, figures, GIF, summary
    jaxcoh run CASE.toml [--out DIR]         run a case file (or a built-in case name)
    jaxcoh plot RUN [--out DIR]              figures and GIF of a saved run
    jaxcoh export RUN --vtk|--xyz [--out P]  ParaView (.vtp + .pvd) / OVITO (.xyz)
    jaxcoh scenarios                         list the built-in cases
    jaxcoh calibrate CASE.toml DATA.csv --fit e,kappa [--law jkr] [--method lm]

Bad input (a misspelt field, a value out of range, overlapping particles, a missing
file, a bad cell of a data table, a bad argument...) prints one line
``jaxcoh: error: ...`` and exits with status 2, no traceback. Every input is checked
before JAX is imported, and jax-md only where a run starts, so that help,
``scenarios``, ``plot``, ``export`` and every input error answer at once. The command
runs in float64 (cohesion and TOI are well conditioned in float32 too; ``--float32``
switches).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from jaxcoh.errors import ConfigError, JaxcohError

EXIT_BAD_INPUT = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, status 2
        raise _UsageError(f"{self.prog}: {message}")


class _UsageError(Exception):
    pass


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jaxcoh", description="Differentiable hard-sphere simulations of "
                "cohesive TiO2 powders in an air current.")
    p.add_argument("--float32", action="store_true", help="run in float32")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    d = sub.add_parser("demo", help="run the TiO2 demo and write figures to --out")
    d.add_argument("--out", default="out", help="output directory (default: out)")
    d.add_argument("--quick", action="store_true",
                   help="a reduced demo (few particles, few steps) for tests; also "
                   "JAXCOH_DEMO_QUICK=1")
    d.add_argument("--quiet", action="store_true", help="no progress line")

    r = sub.add_parser("run", help="run a case file")
    r.add_argument("case", help="CASE.toml, or a built-in name (see `scenarios`)")
    r.add_argument("--out", default=None, help="output directory (default: "
                   "runs/<case name>)")
    r.add_argument("--no-plots", action="store_true", help="skip figures and GIF")
    r.add_argument("--resume", action="store_true",
                   help="continue from OUT/checkpoint.npz if present")
    r.add_argument("--quiet", action="store_true", help="no progress line")

    pl = sub.add_parser("plot", help="figures and GIF of a saved run")
    pl.add_argument("run", help="run directory (holding run.npz and run.json)")
    pl.add_argument("--out", default=None, help="figure directory (default: RUN)")
    pl.add_argument("--no-gif", action="store_true")

    e = sub.add_parser("export", help="export a run for ParaView or OVITO")
    e.add_argument("run", help="run directory")
    g = e.add_mutually_exclusive_group(required=True)
    g.add_argument("--vtk", action="store_true", help=".vtp per frame + run.pvd")
    g.add_argument("--xyz", action="store_true", help="extended XYZ, all frames")
    e.add_argument("--out", default=None, help="VTK directory (default RUN/vtk) or "
                   "XYZ file (default RUN/run.xyz)")
    e.add_argument("--every", type=int, default=1, help="export every k-th frame")

    sub.add_parser("scenarios", help="list the built-in cases")

    c = sub.add_parser("calibrate", help="fit parameters of a case to data")
    c.add_argument("case", help="CASE.toml")
    c.add_argument("data", help="DATA.csv")
    c.add_argument("--fit", default="restitution,hamaker,contact_distance",
                   help="comma-separated parameters to fit (e = restitution)")
    c.add_argument("--out", default="calibration_out", help="output directory")
    c.add_argument("--law", default=None, help="cohesion law of the model (replaces "
                   "the case's cohesion): consistent, seed_literal, jkr or none")
    c.add_argument("--method", default=None, help="lm (default: Levenberg-Marquardt), "
                   "adam or lbfgs")
    return p


def main(argv=None) -> int:
    """Entry point of the ``jaxcoh`` script; returns the exit status."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = _parser().parse_args(argv)
    except _UsageError as err:
        print(f"jaxcoh: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        return _COMMANDS[args.command](args)
    except (JaxcohError, ConfigError, OSError) as err:
        print(f"jaxcoh: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("jaxcoh: interrupted", file=sys.stderr)
        return 130


def _one_line(err) -> str:
    return " ".join(str(err).split())


def _precision(float32: bool):
    """Import JAX, set its precision and its compilation cache (:func:`compile_cache`):
    called where a run starts, after every input has been checked."""
    import jax

    jax.config.update("jax_enable_x64", not float32)
    compile_cache()


#: Where the command keeps compiled programs unless ``JAXCOH_CACHE_DIR`` says.
CACHE_SUBDIR = ("jaxcoh", "xla")


def compile_cache() -> str | None:
    """Turn on JAX's persistent compilation cache for the command; returns its path.

    Compiling a case's step is most of a short run (the demo: ~15 s of XLA compile
    on a 2-core CPU, a 1000-step run after it 4-6 s), and it is the same program for
    every run of a case with the same settings and sizes: a second ``jaxcoh demo``
    or ``jaxcoh run`` of the case loads it from disk. The cache is
    ``$JAXCOH_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxcoh/xla`` (default
    ``~/.cache/jaxcoh/xla``); ``JAXCOH_CACHE_DIR=""`` turns it off. A cache the
    caller configured already (``jax_compilation_cache_dir``) is left as it is. JAX
    keys entries by program, options, JAX version and device, so a stale entry is
    never loaded; programs that compile in under a second are not stored.
    """
    import jax

    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    path = os.environ.get("JAXCOH_CACHE_DIR")
    if path is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(
            os.path.expanduser("~"), ".cache")
        path = os.path.join(base, *CACHE_SUBDIR)
    if not path:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path


def _out_dir(value, flag: str = "--out"):
    """Check an output directory argument (it may not exist yet)."""
    if value is None:
        return None
    p = Path(value)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{flag}={str(value)!r} is an existing file; give a "
                          "directory")
    return value


def _out_file(value, flag: str = "--out"):
    """Check an output file argument (it may not exist yet)."""
    if value is None:
        return None
    if Path(value).is_dir():
        raise ConfigError(f"{flag}={str(value)!r} is a directory; give a file name")
    return value


# --------------------------------------------------------------------------- driver
def run_case(case, out, progress: bool = True, plots: bool = True,
             resume: bool = False, gif: bool = True, prepared: dict | None = None
             ) -> dict:
    """Run a :class:`jaxcoh.scenarios.Case`, save it to ``out`` and write the summary
    (``summary.txt``, ``summary.json``) and, with ``plots``, the figures.

    The first recorded frame is the initial state (t = 0). ``prepared`` is what
    :func:`jaxcoh.scenarios.prepare` returned for the case (default: prepared here).
    Returns the summary.
    """
    import jax
    import numpy as np

    from jaxcoh import io, scenarios, simulate

    config, params, state = scenarios.build(case, prepared)
    t = case.data["time"]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ck = out / "checkpoint.npz"
    if progress:
        print(f"{case.name}: {int(state.n_alive)} particles, {case.n_steps} steps of "
              f"{config.dt:g} s", file=sys.stderr)
    result = simulate.run(
        config, params, state, case.n_steps, chunk_steps=t["chunk_steps"],
        record_every=t["record_every"], progress=simulate.print_progress()
        if progress else None, checkpoint_every=t["checkpoint_every"],
        checkpoint_path=ck if (t["checkpoint_every"] or resume) else None,
        resume=resume)
    first = jax.tree.map(np.asarray, simulate.default_observe(
        state, simulate.zero_info(config, state.position.dtype)))
    frames = {k: np.concatenate([np.asarray(first[k])[None].astype(v.dtype), v])
              for k, v in result.frames.items()}
    result.frames = frames
    io.save_run(out, result, config, params, case=case)
    if ck.exists():
        ck.unlink()
    s = io.summary(out)
    (out / "summary.txt").write_text(io.summary_text(s))
    (out / "summary.json").write_text(json.dumps(s, indent=2))
    if plots:
        from jaxcoh import plot

        plot.all_figures(out, out, gif=gif)
    return s


def _cmd_demo(args) -> int:
    from jaxcoh import scenarios

    start = time.perf_counter()
    _out_dir(args.out)
    case = scenarios.load_case("demo")
    if args.quick or os.environ.get("JAXCOH_DEMO_QUICK", "") not in ("", "0"):
        case = quick(case)
    prepared = scenarios.prepare(case)
    _precision(args.float32)
    s = run_case(case, args.out, progress=not args.quiet, prepared=prepared)
    wall = time.perf_counter() - start
    print(Path(args.out, "summary.txt").read_text().rstrip())
    print(f"demo finished in {wall:.1f} s; outputs in {args.out}/")
    return 0 if s["particles"] > 0 else 1


def quick(case):
    """A reduced version of a case (40 particles in a box of 150 um, about the same
    concentration, 100 steps) for tests."""
    dim = case.data["case"]["dim"]
    return case.override(
        box={"size": [1.5e-4] * dim}, particles={"n": 40},
        time={"duration": 100 * case.data["time"]["dt"],
                                   "chunk_steps": 50, "record_every": 10})


def _cmd_run(args) -> int:
    from jaxcoh import scenarios

    case = scenarios.load_case(args.case)
    out = _out_dir(args.out) or str(Path("runs") / case.name)
    _out_dir(out, "the output directory runs/<case name>")
    prepared = scenarios.prepare(case)
    _precision(args.float32)
    run_case(case, out, progress=not args.quiet, plots=not args.no_plots,
             resume=args.resume, prepared=prepared)
    print(Path(out, "summary.txt").read_text().rstrip())
    print(f"saved to {out}/")
    return 0


def _cmd_plot(args) -> int:
    from jaxcoh import io

    _out_dir(args.out)
    data = io.load_run(args.run)
    from jaxcoh import plot  # matplotlib: after the run was found

    paths = plot.all_figures(data, args.out or args.run, gif=not args.no_gif)
    for p in paths:
        print(p)
    return 0


def _cmd_export(args) -> int:
    from jaxcoh import io

    if args.every < 1:
        raise ConfigError(f"--every={args.every}: must be an integer >= 1 (export "
                          "every k-th frame)")
    (_out_dir if args.vtk else _out_file)(args.out)
    data = io.load_run(args.run)
    if args.vtk:
        path = io.export_vtk(data, args.out or Path(args.run) / "vtk", every=args.every)
    else:
        path = io.export_xyz(data, args.out or Path(args.run) / "run.xyz",
                             every=args.every)
    print(path)
    return 0


def _cmd_scenarios(args) -> int:
    from jaxcoh import scenarios

    for case in scenarios.builtin_cases():
        d = case.data
        print(f"{case.name:12s} {d['case']['description']}")
        print(f"{'':12s} collisions from: {d['case']['mechanism']}")
    print("run one with: jaxcoh run NAME [--out DIR]")
    return 0


def _cmd_calibrate(args) -> int:
    from jaxcoh import scenarios, tables

    # Every input first (case, table, names), then JAX and the fit.
    fit = tables.check_fit_names(args.fit)
    from jaxcoh.config import COHESION_LAWS

    if args.law is not None and args.law not in COHESION_LAWS:
        raise ConfigError(f"--law={args.law!r}: must be one of {COHESION_LAWS}")
    if args.method is not None and args.method not in ("lm", "adam", "lbfgs"):
        raise ConfigError(f"--method={args.method!r}: must be one of "
                          "('lm', 'adam', 'lbfgs')")
    _out_dir(args.out)
    case = scenarios.load_case(args.case)
    prepared = scenarios.prepare(case)
    tables.check_table(args.data, dim=prepared["config"].dim,
                       n_particles=len(prepared["particles"]["radius"]))
    _precision(args.float32)
    try:
        from jaxcoh import calibrate
    except ImportError as err:
        if getattr(err, "name", None) not in ("jaxcoh.calibrate", None):
            raise
        raise ConfigError("calibration is not available in this version "
                          "(jaxcoh.calibrate is missing)") from None
    fn = getattr(calibrate, "calibrate_cli", None)
    if fn is None:
        raise ConfigError("jaxcoh.calibrate has no calibrate_cli(case_path, data_path, "
                          "fit, out)")
    extra = {k: v for k, v in (("law", args.law), ("method", args.method)) if v}
    result = fn(args.case, args.data, fit, args.out, **extra)
    return int(result) if isinstance(result, int) else 0


_COMMANDS = dict(demo=_cmd_demo, run=_cmd_run, plot=_cmd_plot, export=_cmd_export,
                 scenarios=_cmd_scenarios, calibrate=_cmd_calibrate)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""Calibration fits against the clock (a benchmark, never asserted).

    python benchmarks/calibrate.py --json            # every case
    python benchmarks/calibrate.py --json --only height_3500,rebound_pair

Cases: every shipped example of ``calibration/`` (the data tables of
``calibration/data``, fitted as the ``calibration/fit_*.py`` scripts and the CLI fit
them, with the case ``calibration/cases/rebound.toml``), both cohesion laws on the
JKR-shaped table, and the height record of one sphere bouncing on the floor (350
heights over 3.5 s, 3500 steps of 1 ms, e alone; the issue's slow example).

Per case: ``wall_s`` (building the problem and the whole fit, compile included, as a
user waits for it), ``compile_s`` (of that: JAX tracing + XLA compilation, from
``jax.monitoring`` duration events), ``cpu_s`` (process CPU time over the same span:
on a shared machine wall time grows with the load), ``iterations`` (of the best
start), ``converged``
(the solver's tolerances met), the estimate and its error against the known truth.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcoh as jc  # noqa: E402
from jaxcoh import calibrate as cal  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CAL = ROOT / "calibration"
TRUTH = dict(restitution=0.83, cohesion_strength=0.9375, hamaker=1.5e-19,
             contact_distance=0.4e-9)

_COMPILE = {"s": 0.0}
_EVENTS = ("/jax/core/compile/backend_compile_duration",
           "/jax/core/compile/jaxpr_trace_duration",
           "/jax/core/compile/jaxpr_to_mlir_module_duration")


def _listener(event, duration, **_):
    if event in _EVENTS:
        _COMPILE["s"] += duration


jax.monitoring.register_event_duration_secs_listener(_listener)


def table_case(name, data, free, law=None, starts=4):
    case = jc.load_case(str(CAL / "cases" / "rebound.toml"))
    if law:
        case = case.override(model={"cohesion": law})
    config, params, state = jc.build(case)
    meta, cols = cal.read_table(CAL / "data" / data)

    def run():
        pr = cal.problem_from_table(meta, cols, config, params, state, data)
        return pr, cal.fit(pr, params, free, n_starts=starts)

    return name, run, int(cols["impact_speed"].size), config.cohesion


def height_case(n_obs=350, duration=3.5, dt=1e-3, e_true=0.83, starts=1):
    cfg = jc.Config(dim=2, box=(0.1, 0.1), dt=dt, capacity=1, drag="none",
                    cohesion="none", criterion="none")
    truth = jc.Params.tio2(2, restitution=e_true, fluid_viscosity=0.0,
                           fluid_density=0.0, friction=0.0)
    s = jc.init_state(cfg, truth, [[0.05, 0.05]], 5e-3)
    times = np.linspace(duration / n_obs, duration, n_obs)
    # The data: the engine at the truth (its own compiled forward run, not timed).
    data = np.asarray(cal.trajectory_problem(cfg, truth, s, times,
                                             np.zeros_like(times)).predict(truth))
    start = truth.replace(restitution=jax.numpy.asarray(0.6))

    def run():
        pr = cal.trajectory_problem(cfg, start, s, times, data, sigma=1e-5)
        return pr, cal.fit(pr, start, ["e"], n_starts=starts)

    return "height_3500", run, n_obs, "none"


def cases():
    return [
        table_case("rebound_pair", "rebound_pair.csv", ["e", "kappa"]),
        height_case(),
        table_case("rebound_pair_jkr_curve_jkr_law", "rebound_pair_jkr.csv",
                   ["e", "kappa"], law="jkr"),
        table_case("rebound_pair_jkr_curve_kh_law", "rebound_pair_jkr.csv",
                   ["e", "kappa"], law="consistent"),
        table_case("rebound_wall", "rebound_wall.csv", ["e"]),
        table_case("rebound_pair_ridge", "rebound_pair.csv",
                   ["e", "hamaker", "contact_distance"]),
        table_case("rebound_pair_exact", "rebound_pair_exact.csv", ["e", "kappa"]),
    ]


def measure(name, run, n_data, law):
    _COMPILE["s"] = 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    pr, res = run()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    k = res.best
    out = dict(name=name, law=law, n_params=int(res.parametrization.size),
               n_data=n_data, wall_s=round(wall, 2),
               compile_s=round(_COMPILE["s"], 2), run_s=round(wall - _COMPILE["s"], 2),
               cpu_s=round(cpu, 2), load_average=list(os.getloadavg()),
               iterations=int(res.n_iter[k]), converged=bool(res.converged[k]),
               result=res.result[k] if res.result else None,
               starts=len(res.losses), loss=res.loss, estimate=res.estimate,
               tolerances=res.tolerances)
    out["rel_error"] = {n: v / TRUTH[n] - 1 for n, v in res.estimate.items()
                        if n in TRUTH and isinstance(v, float)}
    print(f"{name}: {wall:.1f} s ({_COMPILE['s']:.1f} s compiling), "
          f"{out['iterations']} iterations, converged {out['converged']}",
          file=sys.stderr, flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print the JSON summary")
    ap.add_argument("--only", default="", help="comma-separated case names")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" /
                                         "calibrate.json"))
    args = ap.parse_args(argv)
    if not (CAL / "data" / "rebound_pair_jkr.csv").exists():
        sys.path.insert(0, str(CAL))
        import make_data

        make_data.main(["rebound_pair_jkr.csv"])
    only = {s for s in args.only.split(",") if s}
    todo = [c for c in cases() if not only or c[0] in only]
    if only and len(todo) != len(only):
        known = [c[0] for c in cases()]
        raise SystemExit(f"--only={args.only!r}: known cases {known}")
    out = dict(cases=[], device=jax.devices()[0].platform, cpu_count=os.cpu_count(),
               note="wall_s includes compilation; cpu_s is the process CPU time (all "
               "threads) over the same span: on a CPU shared with other jobs wall_s "
               "grows with the load, cpu_s much less")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    for c in todo:  # written after every case, so a partial run keeps its results
        out["cases"].append(measure(*c))
        Path(args.out).write_text(json.dumps(out, indent=1))
    if args.json:
        print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

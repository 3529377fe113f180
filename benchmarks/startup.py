"""Start-up time of the commands that do not simulate (issue 16, item 1).

Each command runs as a fresh subprocess (``python -m jaxcoh.cli ...``, what the
``jaxcoh`` script runs), ``--repeats`` times; the figure is the median wall time from
process start to exit. The target is under 2 s for every case: help, ``scenarios``,
a case file with a misspelt field, a 2-D case with a 3-component box, a data table
with a non-numeric cell, ``plot`` and ``export`` of a saved run. A tiny run is
simulated once first (not timed) so that ``plot`` and ``export`` have something to
read; ``import jax`` and ``import jax_md`` are timed too, for reference.

Usage::

  python benchmarks/startup.py --json             # 5 repeats
  python benchmarks/startup.py --json --repeats 3

Prints ``{"cases": [{"command": ..., "wall_s": ..., "cpu_s": ..., "runs": [...],
"status": ...}]}`` plus metadata. ``cpu_s`` (the median user + system time of the
child) tells the command's own cost from the machine's load when the machine is
shared.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

TINY_CASE = """
[case]
name = "tiny"
dim = 2
[box]
size = [1e-3, 1e-3]
[time]
dt = 1e-4
duration = 1e-3
chunk_steps = 10
record_every = 5
[particles]
n = 4
diameter = 2e-5
"""


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env.setdefault("MPLBACKEND", "Agg")
    return env


def _time(argv, repeats: int, env: dict, cwd: str) -> dict:
    import resource

    runs, cpu, status = [], [], None
    for _ in range(repeats):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=cwd)
        runs.append(time.perf_counter() - t0)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
        status = proc.returncode
    return dict(wall_s=round(statistics.median(runs), 3),
                cpu_s=round(statistics.median(cpu), 3),
                runs=[round(r, 3) for r in runs], status=status)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="3 repeats")
    args = ap.parse_args(argv)
    repeats = 3 if args.quick else args.repeats
    env = _env()
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        (tmp_path / "tiny.toml").write_text(TINY_CASE)
        (tmp_path / "typo.toml").write_text("[params]\nrestitutoin = 0.9\n")
        (tmp_path / "box3.toml").write_text("[case]\ndim = 2\n[box]\n"
                                            "size = [1e-3, 1e-3, 1e-3]\n")
        (tmp_path / "bad.csv").write_text("# observable = rebound_wall\n"
                                          "impact_speed [m/s],rebound_speed [m/s]\n"
                                          "1,abc\n")
        run_dir = tmp_path / "run"
        t0 = time.perf_counter()
        sim = subprocess.run([py, "-m", "jaxcoh.cli", "run", "tiny.toml", "--out",
                              str(run_dir), "--quiet", "--no-plots"],
                             capture_output=True, text=True, env=env, cwd=tmp)
        setup_s = time.perf_counter() - t0
        if sim.returncode != 0:
            print(sim.stderr, file=sys.stderr)
            return 1
        cli = [py, "-m", "jaxcoh.cli"]
        commands = [
            ("python -c 'import jax'", [py, "-c", "import jax"]),
            ("python -c 'import jax_md'", [py, "-c", "import jax_md"]),
            ("jaxcoh --help", cli + ["--help"]),
            ("jaxcoh scenarios", cli + ["scenarios"]),
            ("jaxcoh run typo.toml (misspelt field)", cli + ["run", "typo.toml"]),
            ("jaxcoh run box3.toml (3 box extents, dim 2)", cli + ["run", "box3.toml"]),
            ("jaxcoh calibrate tiny.toml bad.csv (cell 'abc')",
             cli + ["calibrate", "tiny.toml", "bad.csv"]),
            ("jaxcoh export RUN --xyz", cli + ["export", str(run_dir), "--xyz"]),
            ("jaxcoh plot RUN --no-gif", cli + ["plot", str(run_dir), "--no-gif"]),
            ("jaxcoh plot RUN", cli + ["plot", str(run_dir)]),
        ]
        cases = []
        for name, cmd in commands:
            cases.append(dict(command=name, **_time(cmd, repeats, env, tmp)))
            if not args.json:
                c = cases[-1]
                print(f"{c['wall_s']:7.2f} s wall {c['cpu_s']:7.2f} s cpu  (exit "
                      f"{c['status']})  {name}")
    out = dict(cases=cases, repeats=repeats, setup_run_s=round(setup_s, 1),
               python=platform.python_version(), machine=platform.machine(),
               cpus=os.cpu_count())
    if args.json:
        print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Wall time of the host-side placements (``jaxcoh.initial.place``), in numpy.

The two cases the test suite timed until 2026-12-24 (timed assertions left the suite;
its tests now check what the placements return): ``lattice`` of 1e5 lognormal
spheres (geometric sd 1.5, median 1 um, capped at 3 um) in a 2 mm square, and
``random`` of 5000 of them in a 0.4 mm square. Median of ``--repeats`` calls after
one untimed call; the targets the tests held were 5 s and 10 s on the 2-core box.

Usage::

  python benchmarks/placement.py --json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import machine_info, median_time  # noqa: E402

#: (name, n, box side (m), method, the old test's bound (s)).
CASES = (("lattice", 100_000, 2e-3, "lattice", 5.0), ("random", 5000, 4e-4, "random", 10.0))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true", help="3 repeats instead of 5")
    ap.add_argument("--repeats", type=int, default=None)
    args = ap.parse_args(argv)
    from jaxcoh import initial

    repeats = args.repeats or (3 if args.quick else 5)
    cases = []
    for name, n, side, method, bound in CASES:
        r = initial.lognormal(n, 1e-6, 1.5, rng=0, d_max=3e-6)
        wall = median_time(lambda r=r, side=side, method=method: initial.place(
            r, [side, side], rng=0, method=method), repeats)
        cases.append(dict(case=name, n=n, method=method, wall_s=wall, target_s=bound,
                          met=wall < bound))
        if not args.json:
            print(f"{name}: {n} spheres in {wall:.3f} s (target < {bound} s)",
                  flush=True)
    out = dict(cases=cases, repeats=repeats, machine=machine_info(),
               time=time.strftime("%Y-%m-%dT%H:%M:%S"))
    if args.json:
        json.dump(out, sys.stdout)
        print()
    return out


if __name__ == "__main__":
    main()

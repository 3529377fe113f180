"""The neighbour-list rebuild: jax-md's next to jaxcoh's on sorted cells.

``jaxcoh.neighbors.sorted_cells_rebuild`` (the step's rebuild of a list with cells)
and jax-md's own rebuild of the same list (``partition.neighbor_list(...).update`` with
no skin: what the step called before), each jitted and timed after compilation on
``throughput.py``'s start state (the list ``jc.allocate`` builds for it), medians of
``--repeats`` alternated calls. Both must list the same pairs (checked, as sets).

Usage::

  python benchmarks/rebuild.py --json                  # N = 1e4, 1e5 in 2-D and 3-D
  python benchmarks/rebuild.py --json --quick          # N = 1e4
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import common, throughput  # noqa: E402


def measure(dim: int, n: int, repeats: int) -> dict:
    from jaxcoh import neighbors as nb

    config, _, state, lst = throughput.make_case(dim, n, sized=False)
    radius = lst.cutoff + lst.skin
    mult = config.neighbor_capacity_multiplier
    theirs = nb._neighbor_fn(tuple(float(b) for b in config.box), radius, 0.0, mult, True,
                             str(state.position.dtype)).update
    ours = lst.rebuild
    assert getattr(ours, "sorted_cells", None) is not None, "no cell list at this size"
    f_ours = jax.jit(lambda x, nl: ours(x, nl).idx)
    f_theirs = jax.jit(lambda x, nl: theirs(x, nl).idx)
    x = state.position
    t0 = time.perf_counter()
    a = jax.block_until_ready(f_ours(x, lst.nl))
    c_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    b = jax.block_until_ready(f_theirs(x, lst.nl))
    c_theirs = time.perf_counter() - t0

    def pairs(idx):
        idx = np.asarray(idx).astype(np.int64)
        ok = (idx[0] < n) & (idx[1] < n)
        return set((np.minimum(idx[0], idx[1])[ok] * n + np.maximum(idx[0], idx[1])[ok])
                   .tolist())

    same = pairs(a) == pairs(b)
    (t_ours, t_theirs), times, _ = common.side_by_side(
        [lambda: jax.block_until_ready(f_ours(x, lst.nl)),
         lambda: jax.block_until_ready(f_theirs(x, lst.nl))], repeats)
    return dict(dim=dim, N=n, pairs=len(pairs(a)), same_pairs=same,
                buffer=int(lst.idx.shape[1]), list_radius=radius,
                jaxcoh_s=t_ours, jaxmd_s=t_theirs, speedup=t_theirs / t_ours,
                jaxcoh_times=times[0], jaxmd_times=times[1],
                first_call_s=dict(jaxcoh=c_ours, jaxmd=c_theirs))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--sizes", default=None, help="comma list of N (default 1e4, 1e5)")
    ap.add_argument("--quick", action="store_true", help="N = 1e4 only")
    ap.add_argument("--dims", default="2,3")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    sizes = args.sizes or ("10000" if args.quick else "10000,100000")
    cases = common.each_case(
        [int(d) for d in args.dims.split(",")], [int(float(s)) for s in sizes.split(",")],
        lambda dim, n: measure(dim, n, args.repeats),
        lambda row: (f"jaxcoh {row['jaxcoh_s'] * 1e3:.1f} ms, jax-md "
                     f"{row['jaxmd_s'] * 1e3:.1f} ms ({row['speedup']:.2f}x), same "
                     f"pairs: {row['same_pairs']}"), args.json)
    out = dict(cases=cases, machine=common.machine_info(), repeats=args.repeats,
               wall_s=time.perf_counter() - t0)
    if args.json:
        print(json.dumps(out, default=float))
    return out


if __name__ == "__main__":
    main()

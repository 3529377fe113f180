"""Roofline: bytes and flops of one jaxcoh step per particle against the memory limit.

* Bytes and flops per step from XLA's ``cost_analysis()`` of the compiled jitted step
  (``bytes accessed`` sums every HLO operand and result, so it is an upper bound on
  DRAM traffic: fused intermediates that stay in cache are counted too), and from a
  count of the arrays one step must read and write at least (state in and out, the
  neighbour list read once, the candidate list): the lower bound.
* Memory bandwidth: a large ``jnp`` copy-and-add (``y = x + 1.0``, 2 x 4 bytes per
  element over 256 MiB), median of repeats, after compilation.
* Achieved: bytes per step (XLA estimate) / measured seconds per step (a jitted scan
  of k steps, median), and its fraction of the measured bandwidth.

Usage::

  python benchmarks/roofline.py --json           # N = 1e5, 3-D
  python benchmarks/roofline.py --json --quick   # N = 1e5, 2 x 3 steps timed

Prints ``{"N", "bandwidth_gbs", "bytes_per_particle_step", "achieved_gbs",
"fraction", ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jaxcoh as jc  # noqa: E402
from benchmarks import common  # noqa: E402
from benchmarks import throughput as tp  # noqa: E402


def bandwidth_gbs(mib=256, repeats=7):
    """Measured streaming bandwidth (GB/s) of y = x + 1 over ``mib`` MiB of float32."""
    n = mib * 2**20 // 4
    x = jnp.ones((n,), jnp.float32)
    f = jax.jit(lambda x: x + 1.0)
    jax.block_until_ready(f(x))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(x))
        ts.append(time.perf_counter() - t0)
    t = statistics.median(ts)
    return 2 * 4 * n / t / 1e9, ts


def _cost(compiled):
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return float(ca.get("bytes accessed", float("nan"))), float(ca.get("flops",
                                                                       float("nan")))


def minimal_bytes(state, nbrs, config):
    """Bytes one step must at least move: state read + written, list and candidates."""
    leaves = [x for x in jax.tree_util.tree_leaves(state) if hasattr(x, "nbytes")]
    state_b = sum(int(x.nbytes) for x in leaves)
    nl_b = int(nbrs.idx.nbytes)
    # the candidate buffer: two indices, written once and read once per round
    cand_b = 2 * 4 * config.pairs * (1 + config.n_rounds)
    return 2 * state_b + nl_b + cand_b, dict(state=state_b, neighbor_list=nl_b,
                                             candidates=cand_b)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--json", action="store_true")
    p.add_argument("--N", type=int, default=100_000)
    p.add_argument("--dim", type=int, default=3)
    args = p.parse_args(argv)
    repeats = 2 if args.quick else 5
    t_start = time.perf_counter()
    load_start = [round(x, 2) for x in os.getloadavg()]
    n = args.N
    config, params, state, nbrs = tp.make_case(args.dim, n)
    step = jc.make_step(config)
    one = jax.jit(step)
    bytes_step, flops_step = _cost(one.lower(params, state, nbrs).compile())
    k = 3 if args.quick else 10  # N = 1e5 on 2 loaded cores: 10-25 s per step
    runner = common.rollout_runner(config, params, state, nbrs, k)
    t0 = time.perf_counter()
    runner()
    compile_s = time.perf_counter() - t0
    bw, bw_ts = bandwidth_gbs(repeats=repeats + 2)
    ts = []
    for _ in range(repeats):
        ts.append(common.timed(runner) / k)
    bw2, bw_ts2 = bandwidth_gbs(repeats=repeats + 2)  # before and after: load drift
    bw_med = statistics.median(bw_ts + bw_ts2)
    bandwidth = 2 * 4 * (256 * 2**20 // 4) / bw_med / 1e9
    t_step = statistics.median(ts)
    min_b, parts = minimal_bytes(state, nbrs, config)
    achieved = bytes_step / t_step / 1e9
    out = dict(
        N=n, dim=args.dim,
        bandwidth_gbs=bandwidth,
        bytes_per_particle_step=bytes_step / n,
        flops_per_particle_step=flops_step / n,
        achieved_gbs=achieved,
        fraction=achieved / bandwidth,
        s_per_step=t_step,
        arithmetic_intensity=flops_step / bytes_step,
        achieved_gflops=flops_step / t_step / 1e9,
        min_bytes_per_particle_step=min_b / n,
        min_bytes_parts=parts,
        achieved_gbs_min_bytes=min_b / t_step / 1e9,
        fraction_min_bytes=min_b / t_step / 1e9 / bandwidth,
        neighbor_buffer=int(nbrs.idx.shape[1]), pair_capacity=config.pairs,
        step_times=ts, compile_s=compile_s,
        bytes_source="XLA cost_analysis() of jax.jit(step), one step (incl. "
                     "neighbour update); an upper bound on DRAM traffic",
        machine=tp.machine_info(),
        loadavg_start=load_start,
        steps_per_call=k, repeats=repeats,
        bandwidth_times=bw_ts + bw_ts2,
        wall_s=time.perf_counter() - t_start,
    )
    if args.json:
        print(json.dumps(out, default=float))
    else:
        for key, val in out.items():
            print(f"{key}: {val}")
    return out


if __name__ == "__main__":
    main()

"""Where a step goes: the cost of each phase of the jaxcoh step, from an XLA trace.

``make_step`` names its phases (``jax.named_scope``: ``start``, ``list``,
``candidates``, ``support``, ``rounds``, ``flight``, ``settle/project``,
``settle/rest``, ``settle/friction``); every XLA op carries its phase in its
``op_name``. This script compiles a ``k``-step rollout of a benchmark case, runs
it under ``jax.profiler.trace`` and sums each op's *self* time (its events less
the events nested in them, per thread) by phase. Ops outside every phase (the
status bits, the scan's own bookkeeping) are ``other``; the control-flow thunks
(``while``, ``cond``: their self time is the dispatch of their bodies) are
``control flow`` unless a phase names them.

A traced run is slower than an untraced one (every thunk is an event): the
shares are what to read, next to the untraced ``ms_per_step`` it prints.

Usage::

  python benchmarks/phases.py                       # throughput.py's 2-D case, N = 1e4
  python benchmarks/phases.py --dim 3 --n 10000
  python benchmarks/phases.py --case reference --n 100000 --steps 10
  python benchmarks/phases.py --json --top 20       # also the 20 costliest ops
  python benchmarks/phases.py --xla xla_cpu_use_fusion_emitters=true

The persistent compilation cache is not used here: its key leaves out the ops'
names, so an executable loaded from it may have been compiled from a step without
the phase names.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# No persistent compilation cache (benchmarks.common.enable_compile_cache reads this
# when throughput.py is imported): its key leaves out the ops' names, so it may hand
# back an executable compiled before the phases were named.
os.environ["JAXCOH_BENCH_CACHE"] = ""

import jax  # noqa: E402

#: The phases ``jaxcoh.step.make_step`` names, innermost last.
PHASES = ("start", "list", "candidates", "support", "rounds", "flight", "project",
          "rest", "friction", "settle")


def phase_of(op_name: str) -> str:
    """The innermost phase named in an XLA ``op_name`` (``other`` if none)."""
    parts = op_name.split("/")
    for part in reversed(parts):
        if part in PHASES:
            return part
    return "other"


def op_phases(hlo_text: str) -> dict[str, str]:
    """``{instruction name: phase}`` of every instruction with an ``op_name``."""
    out = {}
    for m in re.finditer(r'^\s*(?:ROOT )?%?([\w.\-]+) = [^\n]*?op_name="([^"]*)"',
                         hlo_text, re.M):
        out[m.group(1)] = phase_of(m.group(2))
    return out


def self_times(trace_dir: str) -> tuple[collections.Counter, collections.Counter]:
    """Each event name's self time (us) and count, from a ``jax.profiler`` trace."""
    (path,) = glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"),
                        recursive=True)[:1]
    events = [e for e in json.load(gzip.open(path))["traceEvents"]
              if e.get("ph") == "X" and e.get("dur")]
    by_thread = collections.defaultdict(list)
    for e in events:
        by_thread[(e["pid"], e["tid"])].append(e)
    own, count = collections.Counter(), collections.Counter()
    for evs in by_thread.values():
        evs.sort(key=lambda e: (e["ts"], -e["dur"]))
        stack = []
        for e in evs:
            while stack and stack[-1]["ts"] + stack[-1]["dur"] <= e["ts"]:
                stack.pop()
            if stack:
                own[stack[-1]["name"]] -= e["dur"]
            own[e["name"]] += e["dur"]
            count[e["name"]] += 1
            stack.append(e)
    return own, count


def make_case(case: str, dim: int, n: int, k: int):
    """(config, params, state, nbrs) of a benchmark case, buffers as its script
    sizes them."""
    if case == "throughput":
        from benchmarks import common, throughput

        config, params, state, nbrs = throughput.make_case(dim, n)
        config, nbrs, _, _ = common.fitted_rollout_runner(config, params, state, nbrs, k)
        return config, params, state, nbrs
    from benchmarks.reference_seed import jaxcoh_case
    from jaxcoh import simulate

    config, params, state, nbrs = jaxcoh_case(n, dim=3)
    return simulate.sized(config, params, state, nbrs), params, state, nbrs


def profile(case: str = "throughput", dim: int = 2, n: int = 10_000, k: int = 50,
            repeats: int = 5, top: int = 0, compiler_options: dict | None = None) -> dict:
    import numpy as np

    import jaxcoh as jc
    from jaxcoh import compiling, simulate

    config, params, state, nbrs = make_case(case, dim, n, k)
    step = jc.make_step(config)
    fn = compiling.jit(lambda p, s, nl: simulate.rollout(step, p, s, nl, k,
                                                         checkpoint=False)[2].merges,
                       compiler_options=compiler_options)
    t0 = time.perf_counter()
    compiled = fn.trace(params, state, nbrs).lower().compile()
    compile_s = time.perf_counter() - t0
    phases = op_phases(compiled.as_text())
    jax.block_until_ready(compiled(params, state, nbrs))
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(params, state, nbrs))
        walls.append(time.perf_counter() - t)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            jax.block_until_ready(compiled(params, state, nbrs))
        own, count = self_times(d)
    cost, thunks = collections.Counter(), collections.Counter()
    ops = []
    for name, us in own.items():
        if name.startswith(("ThunkExecutor", "$")):  # the executor and Python frames
            continue
        ph = phases.get(name) or ("control flow" if name.startswith(("while", "cond",
                                                                      "call"))
                                  else "other")
        cost[ph] += us
        thunks[ph] += count[name]
        ops.append((us, name, ph))
    total = sum(cost.values())
    rows = [dict(phase=ph, ms_per_step=us / k / 1e3, share=us / total,
                 thunks_per_step=thunks[ph] / k) for ph, us in cost.most_common()]
    ops.sort(reverse=True)
    return dict(case=case, dim=config.dim, N=n, steps=k, compile_s=compile_s,
                ms_per_step=float(np.median(walls)) / k * 1e3,
                traced_ms_per_step=total / k / 1e3,
                thunks_per_step=sum(thunks.values()) / k, phases=rows,
                top_ops=[dict(op=nm, phase=ph, ms_per_step=us / k / 1e3)
                         for us, nm, ph in ops[:top]],
                compiler_options=compiling.options(**(compiler_options or {})),
                machine=dict(backend=jax.default_backend(),
                             devices=[str(d) for d in jax.devices()]))


def _option(text: str) -> tuple[str, object]:
    key, _, value = text.partition("=")
    low = value.lower()
    return key, (True if low == "true" else False if low == "false" else
                 int(value) if value.lstrip("-").isdigit() else value)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", choices=("throughput", "reference"), default="throughput")
    p.add_argument("--dim", type=int, default=2, help="throughput case only")
    p.add_argument("--n", type=float, default=10_000)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--top", type=int, default=0, help="also list the costliest ops")
    p.add_argument("--xla", action="append", default=[], metavar="OPTION=VALUE",
                   help="an XLA option over jaxcoh's (jaxcoh.compiling), e.g. "
                        "xla_cpu_use_fusion_emitters=true; repeatable")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quick", action="store_true",
                   help="20 steps, 3 repeats (run_all.py --quick)")
    args = p.parse_args(argv)
    if args.quick:
        args.steps, args.repeats = min(args.steps, 20), min(args.repeats, 3)
    out = profile(args.case, args.dim, int(args.n), args.steps, args.repeats, args.top,
                  dict(_option(o) for o in args.xla))
    if args.json:
        print(json.dumps(out))
        return out
    print(f"{out['case']} dim={out['dim']} N={out['N']}: {out['ms_per_step']:.3f} ms a "
          f"step untraced, {out['traced_ms_per_step']:.3f} traced, "
          f"{out['thunks_per_step']:.0f} thunks a step (compile {out['compile_s']:.1f} s)")
    for r in out["phases"]:
        print(f"  {r['phase']:14s} {r['ms_per_step']:8.3f} ms  {100 * r['share']:5.1f} %"
              f"  {r['thunks_per_step']:7.1f} thunks")
    for r in out["top_ops"]:
        print(f"    {r['ms_per_step']:8.3f} ms  {r['phase']:12s} {r['op']}")
    return out


if __name__ == "__main__":
    main()

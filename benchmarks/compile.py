"""Compile time of the default step and of its reverse-mode gradient through a rollout.

Each figure is the wall time of ``jit(f).lower(...).compile()`` (tracing, lowering
and XLA compilation) in a fresh process with JAX's persistent compilation cache off,
so nothing is loaded from disk. Median of ``--repeats`` processes. ``jit`` is
``jaxcoh.compiling.jit`` (the XLA options ``simulate.run``, ensembles and fits compile
with); ``--xla-default`` measures plain ``jax.jit`` (XLA's defaults) instead.

* ``step``: ``jax.jit(jc.make_step(config))`` for the default ``Config`` (2-D, 64
  slots, gravity, air, cohesion and merges on, float32 unless ``--x64``);
* ``grad_rollout``: ``jax.grad`` of the final height sum through
  ``simulate.rollout`` of 100 steps (checkpointed), with respect to the restitution;
* ``vmap_rollout``: ``jax.vmap`` of that rollout (forward) over 4 start states (as
  ensembles and the rebound fits batch theirs).

Each case also reports ``trace_s``, the part of it spent tracing (``jit(f).trace``),
the part no compilation cache saves. ``--roots A,B`` measures other checkouts too
(the same script on each one's ``jaxcoh``), the processes interleaved.

Usage::

  python benchmarks/compile.py --json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

CHILD = r"""
import json, os, sys, time
sys.path.insert(0, {root!r})
import jax
if {x64}:
    jax.config.update("jax_enable_x64", True)
jax.config.update("jax_enable_compilation_cache", False)
import jax.numpy as jnp
import numpy as np
import jaxcoh as jc
from jaxcoh import compiling, initial, simulate
jit = jax.jit if {xla_default} else compiling.jit

n = 64
cfg = jc.Config(dim=2, box=(4.2e-4, 4.2e-4), dt=1e-5, capacity=n)
p = jc.Params.tio2(2)
rng = np.random.default_rng(0)
r = np.full(n, 5e-6)
pos = initial.place(r, cfg.box, rng, method="random")
st = jc.init_state(cfg, p, pos, r, velocity=rng.normal(0, 0.05, (n, 2)))
nbrs = jc.allocate(cfg, st)
step = jc.make_step(cfg)
what = {what!r}
t0 = time.perf_counter()
if what == "step":
    traced = jit(step).trace(p, st, nbrs)
elif what == "grad_rollout":
    def loss(e):
        s, _, _, _ = simulate.rollout(step, p.replace(restitution=e), st, nbrs, 100)
        return jnp.sum(s.position[:, 1])
    traced = jit(jax.grad(loss)).trace(p.restitution)
else:
    sts = jax.tree.map(lambda *a: jnp.stack(a), *[
        st.replace(velocity=jnp.asarray(rng.normal(0, 0.05, (n, 2)), st.velocity.dtype))
        for _ in range(4)])
    traced = jit(jax.vmap(lambda s: simulate.rollout(step, p, s, nbrs, 100)[0].position)
                 ).trace(sts)
t1 = time.perf_counter()
traced.lower().compile()
print(json.dumps(dict(what=what, compile_s=time.perf_counter() - t0, trace_s=t1 - t0)))
"""


CASES = ("step", "grad_rollout", "vmap_rollout")


def measure(what: str, x64: bool, xla_default: bool = False, root: str = ROOT) -> dict:
    """One fresh process: ``{"compile_s", "trace_s"}`` of case ``what``."""
    code = CHILD.format(root=root, x64=x64, what=what, xla_default=xla_default)
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--xla-default", action="store_true",
                    help="plain jax.jit (XLA's default options), not jaxcoh.compiling")
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated cases")
    ap.add_argument("--roots", default=ROOT,
                    help="comma-separated checkouts to measure, interleaved")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    roots = [os.path.abspath(r) for r in args.roots.split(",") if r]
    cases = []
    for what in args.cases.split(","):
        runs = {r: [] for r in roots}
        for _ in range(args.repeats):
            for r in roots:
                runs[r].append(measure(what, args.x64, args.xla_default, r))
        for r in roots:
            times = [m["compile_s"] for m in runs[r]]
            traces = [m["trace_s"] for m in runs[r]]
            cases.append(dict(what=what, root=r, compile_s=statistics.median(times),
                              trace_s=statistics.median(traces), times=times,
                              trace_times=traces))
            if not args.json:
                print(f"{what} ({r}): {cases[-1]['compile_s']:.2f} s, of which trace "
                      f"{cases[-1]['trace_s']:.2f} s (medians of {args.repeats})")
    out = dict(cases=cases, float=("float64" if args.x64 else "float32"),
               options="xla default" if args.xla_default else "jaxcoh.compiling",
               loadavg=list(os.getloadavg()), wall_s=time.perf_counter() - t0)
    if args.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()

"""Gradient cost and memory of a differentiated rollout (a benchmark, never asserted).

    python benchmarks/gradient.py --json            # N = 100, 1000; steps = 1e3, 1e4
    python benchmarks/gradient.py --json --quick    # N = 32, 100; steps = 100, 1000

For each case: ``forward_s`` (one jitted rollout, compiled beforehand), ``grad_s``
(value and gradient of a scalar loss of the final state with respect to e, A and the
initial velocities, ``rollout(checkpoint=True)``), ``ratio = grad_s / forward_s`` and the
peak temporary memory XLA plans for the gradient with and without per-step
``jax.checkpoint`` (``compiled.memory_analysis().temp_size_in_bytes``, MiB). The
forward and the gradient are timed interleaved, ``--repeats`` calls each (medians;
``ratio_min`` / ``ratio_max``: the extremes of the call-by-call ratios, this shared
box's noise). Memory is
read from the compiled executable at the nominal step count; with ``--time-steps K``
the timings run K steps instead and are scaled by
``steps / K`` (the scan cost is linear in steps), so a quick run stays short on a CPU.

The system: a 2-D cohesive granular gas of 10 um TiO2 spheres in air at area fraction
0.15 with 0.03 m/s random velocities (collisions, some sticking).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jaxcoh as jc  # noqa: E402
from benchmarks import common  # noqa: E402
from jaxcoh import compiling, initial  # noqa: E402
from jaxcoh.simulate import rollout  # noqa: E402


def system(n: int, seed: int = 0):
    d = 10e-6
    side = float(np.sqrt(n * np.pi * (d / 2) ** 2 / 0.15))
    config = jc.Config(dim=2, box=(side, side), dt=2e-5, capacity=n)
    params = jc.Params.tio2(2)
    rng = np.random.default_rng(seed)
    r = np.full(n, d / 2)
    box = np.array([side, side])
    pos = initial.place(r, box, rng, "lattice", region=(np.zeros(2), box), gap=0.0)
    vel = rng.normal(0.0, 0.03, (n, 2))
    state = jc.init_state(config, params, pos, r, velocity=vel)
    return config, params, state


def _mb(compiled) -> float:
    try:
        ma = compiled.memory_analysis()
        return float(ma.temp_size_in_bytes) / 2**20
    except Exception:  # noqa: BLE001 - not every backend reports it
        return float("nan")


def case(n: int, steps: int, time_steps: int | None = None, repeats: int = 5) -> dict:
    config, params, state = system(n)
    nbrs = jc.allocate(config, state)
    step = jc.make_step(config)
    k = time_steps or steps

    def loss(theta, v0, n_steps, checkpoint):
        p = params.replace(restitution=theta[0], hamaker=theta[1] * params.hamaker)
        s = state.replace(velocity=v0)
        s, _, tot, _ = rollout(step, p, s, nbrs, n_steps, checkpoint=checkpoint)
        return jnp.sum(s.position[:, 0] * s.velocity[:, 1]) + tot.merges_soft

    theta = jnp.asarray([params.restitution, 1.0])
    v0 = state.velocity
    grad_of = {ck: compiling.jit(jax.value_and_grad(
        lambda t, v, ck=ck, m=steps: loss(t, v, m, ck), argnums=(0, 1)))
        for ck in (True, False)}
    compiled = {ck: grad_of[ck].lower(theta, v0).compile() for ck in (True, False)}
    mem = {ck: _mb(compiled[ck]) for ck in (True, False)}

    fwd = compiling.jit(lambda t, v: loss(t, v, k, True))
    if k == steps:
        grd = compiled[True]
    else:
        grd = compiling.jit(jax.value_and_grad(lambda t, v: loss(t, v, k, True),
                                         argnums=(0, 1)))
    (t_f, t_g), (all_f, all_g), _ = common.side_by_side(
        [lambda: jax.block_until_ready(fwd(theta, v0)),
         lambda: jax.block_until_ready(grd(theta, v0))], repeats)
    pairs = sorted(g / f for f, g in zip(all_f, all_g, strict=True))
    scale = steps / k
    return dict(N=n, steps=steps, timed_steps=k, repeats=repeats, forward_s=t_f * scale,
                grad_s=t_g * scale, ratio=t_g / t_f,
                ratio_min=pairs[0], ratio_max=pairs[-1], peak_mb_checkpointed=mem[True],
                peak_mb_plain=mem[False],
                memory_ratio=mem[False] / mem[True] if mem[True] else float("nan"),
                device=str(jax.devices()[0].platform))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--quick", action="store_true", help="N = 32, 100; steps 100, 1000")
    ap.add_argument("--repeats", type=int, default=5,
                    help="interleaved forward / gradient calls timed (medians)")
    ap.add_argument("--time-steps", type=int, default=None,
                    help="steps actually timed (scaled to the nominal count)")
    args = ap.parse_args(argv)
    if args.quick:
        sizes, step_counts, ts = (32, 100), (100, 1000), args.time_steps
    else:
        sizes, step_counts, ts = (100, 1000), (1000, 10000), args.time_steps
    cases = []
    for n in sizes:
        for steps in step_counts:
            c = case(n, steps, min(ts, steps) if ts else None, args.repeats)
            cases.append(c)
            if not args.json:
                print(c, file=sys.stderr)
    out = dict(cases=cases, quick=bool(args.quick), machine=common.machine_info())
    print(json.dumps(out, indent=None if args.json else 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

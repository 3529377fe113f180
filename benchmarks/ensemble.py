"""Ensemble throughput: a vmapped, sharded batch vs its members run one after another.

For each (B, N) the batch is B copies of a 2-D box of N particles (random positions,
random velocities, restitution swept over the batch), advanced by one compiled chunk
of ``--steps`` steps. ``psps`` is particle-steps per second (B * N * steps / seconds);
each figure is the median of ``--repeats`` timed calls after a warm-up (compilation
excluded). The sequential figure runs a jitted single-member rollout per member on
the same neighbour list; its cost per member does not depend on B, so for large B it
is timed on the first ``--seq-members`` members and scaled (``sequential_timed``
says how many were timed).

Usage:
  python benchmarks/ensemble.py --json            # B = 1..256, N = 100 and 1000
  python benchmarks/ensemble.py --json --quick    # reduced sweep (< 2 min on a CPU)

Prints ``{"cases": [{"B", "N", "psps_batched", "psps_sequential", "ratio", ...}]}``
(``ratio`` = batched / sequential; > 1 means the batch is faster).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jaxcoh as jc  # noqa: E402
from benchmarks import common  # noqa: E402
from jaxcoh import ensemble as en  # noqa: E402
from jaxcoh import simulate  # noqa: E402

RADIUS = 5e-4  # m
AREA_FRACTION = 0.05
SPEED = 0.2  # m/s


def case(n: int, dt: float = 1e-4):
    """Config and a state builder for N particles at a fixed area fraction."""
    side = common.box_side(2, n, AREA_FRACTION, 2 * RADIUS)
    config = jc.Config(dim=2, box=(side, side), dt=dt, capacity=n, drag="none")
    params = jc.Params.tio2(2, fluid_viscosity=0.0)

    def state(seed: int):
        rng = np.random.default_rng(seed)
        x = common.jittered_lattice(n, 2, 2 * RADIUS, side, rng, shuffle=True)
        v = rng.normal(0.0, SPEED, (n, 2))
        return jc.init_state(config, params, x, RADIUS, velocity=v, seed=seed)

    return config, params, state


def measure(b: int, n: int, steps: int, repeats: int, seq_members: int,
            vectorize: str = "auto") -> dict:
    config, params, state = case(n)
    states = en.stack([state(i) for i in range(b)])
    batch = en.sweep(params, restitution=np.linspace(0.5, 0.95, b))
    # A list sized to the pairs present (jaxcoh's default extra_capacity makes the
    # OrderedSparse list all-pairs: see docs/ensembles.md).
    nbrs = en.allocate(config, states, extra_capacity=1)
    ens = en.Ensemble(config, chunk_steps=steps, record_every=0, vectorize=vectorize)
    index = np.minimum(np.arange(en.padded_size(b, ens.n_devices)), b - 1)
    p_dev, s_dev, n_dev = (en._shard(en._take(t, index), ens.mesh)
                           for t in (batch, states, nbrs))
    t0 = time.perf_counter()
    out = ens.chunk(p_dev, s_dev, n_dev)
    jax.block_until_ready(out)
    compile_batched = time.perf_counter() - t0
    status = np.asarray(out[2].status)[:b]
    t_batched = common.median_time(lambda: ens.chunk(p_dev, s_dev, n_dev), repeats)

    step = jc.make_step(config)
    single = jax.jit(lambda p, s, nl: simulate.rollout(step, p, s, nl, steps, 0,
                                                       checkpoint=False))
    k = min(b, seq_members)
    members = [(en.member(batch, i), en.member(states, i), en.member(nbrs, i))
               for i in range(k)]
    members = [jax.device_put(m) for m in members]

    def sequential():
        return [single(*m) for m in members]

    t_seq = common.median_time(sequential, repeats) * b / k
    work = b * n * steps
    psps_b, psps_s = work / t_batched, work / t_seq
    return dict(B=b, N=n, psps_batched=psps_b, psps_sequential=psps_s,
                ratio=psps_b / psps_s, steps=steps, seconds_batched=t_batched,
                seconds_sequential=t_seq, sequential_timed=k,
                compile_batched_s=compile_batched, pair_width=int(nbrs.idx.shape[-1]),
                vectorize=ens.vectorize, n_devices=ens.n_devices,
                status=[int(s) for s in status])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON only")
    ap.add_argument("--quick", action="store_true", help="reduced sweep (< 2 min)")
    ap.add_argument("--x64", action="store_true", help="float64 (default float32)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--seq-members", type=int, default=None)
    ap.add_argument("--vectorize", default="auto", choices=("auto", "vmap", "map"),
                    help="members per device: vmap, lax.map, or auto (map on CPU)")
    ap.add_argument("--n", type=int, nargs="*", default=None,
                    help="only these N (e.g. --n 100)")
    ap.add_argument("--b", type=int, nargs="*", default=None,
                    help="only these B (e.g. --b 1 16)")
    args = ap.parse_args(argv)
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    if args.quick:
        sweep = [(100, [1, 16, 64], 50), (1000, [1, 16], 20)]
        repeats, seq = args.repeats or 3, args.seq_members or 4
    else:
        bs = [1, 2, 4, 8, 16, 32, 64, 128, 256]
        sweep = [(100, bs, 100), (1000, bs, 50)]
        repeats, seq = args.repeats or 5, args.seq_members or 16
    if args.n:
        sweep = [row for row in sweep if row[0] in args.n]
    if args.b:
        sweep = [(n, args.b, steps) for n, _, steps in sweep]
    cases = []
    start = time.perf_counter()
    for n, bs, steps in sweep:
        for b in bs:
            c = measure(b, n, steps, repeats, seq, args.vectorize)
            cases.append(c)
            # Progress on stderr (also with --json), so a cut-short sweep reports.
            print(f"N={n:5d} B={b:4d}  batched {c['psps_batched']:.3e} psps  "
                  f"sequential {c['psps_sequential']:.3e} psps  "
                  f"ratio {c['ratio']:.2f} ({c['vectorize']})", file=sys.stderr,
                  flush=True)
    out = dict(
        cases=cases,
        devices=[str(d) for d in jax.devices()],
        backend=jax.default_backend(),
        dtype="float64" if args.x64 else "float32",
        jax=jax.__version__,
        machine=common.machine_info(arch=platform.machine()),
        wall_s=time.perf_counter() - start,
    )
    print(json.dumps(out, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

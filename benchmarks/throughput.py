"""Step throughput: the jaxcoh step next to jax-md's own soft-sphere NVE step.

Both codes advance the *same* particles (TiO2-like 1 um spheres on a jittered lattice,
Gaussian velocities) in the *same* box over the *same* jax-md ``OrderedSparse``
neighbour list (the list jaxcoh allocates: same cutoff, skin, buffer and cell-list
choice; the soft-sphere step updates that very list object inside its scan). jaxcoh's
buffers and list are regrown as ``simulate.run`` regrows them until the timed rollout
ends with status 0 (``benchmarks.common.fitted_rollout_runner``: merged agglomerates
outgrow the start's cutoff); jax-md is also timed over the start's list
(``jaxmd_start_list_psps``, ``ratio_vs_start_list``), which its soft spheres do not
outgrow, since over the regrown list it pays for pairs it does not need. Each
side is a jitted ``lax.scan`` of ``k`` steps, timed after compilation with
``block_until_ready``; the figure is the median of ``--repeats`` calls, the two sides
interleaved in one process so that machine load hits both alike.

* jaxcoh: ``jc.make_step`` (Stokes drag, gravity, cohesion, TOI rounds, resting-contact
  solvers), ``jaxcoh.simulate.rollout(..., checkpoint=False)``, compiled as jaxcoh's
  drivers compile it (``jaxcoh.compiling.jit``).
* jax-md: ``energy.soft_sphere_neighbor_list`` (sigma = diameter, alpha = 2, epsilon set
  so a contact lasts ~20 steps) + ``simulate.nve`` (velocity Verlet), masses of the
  particles. Free space (``space.free``), as jaxcoh's walled box. It is compiled twice,
  with XLA's defaults (``jax.jit``) and with jaxcoh's XLA options, and the faster of
  the two is the reference (``jaxmd_softsphere_psps``; both are in the JSON).

Usage::

  python benchmarks/throughput.py --json            # N = 1e3, 1e4, 1e5 in 2-D and 3-D
  python benchmarks/throughput.py --json --quick    # N <= 1e4
  python benchmarks/throughput.py --json --profile  # also the cost breakdown at N = 1e4

Prints ``{"cases": [{"dim", "N", "jaxcoh_psps", "jaxmd_softsphere_psps", "ratio"}]}``
(``ratio`` = jaxcoh / jax-md; psps = particle-steps per second) plus metadata.
``--x64`` runs both sides in float64 (default float32).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

from benchmarks import common  # noqa: E402

if "--x64" in sys.argv:
    jax.config.update("jax_enable_x64", True)


COMPILE_CACHE = common.enable_compile_cache()

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxcoh import compiling, simulate  # noqa: E402

DIAMETER = common.DIAMETER  # m
SPEED = 0.1  # m/s rms per component
FRACTION = {2: 0.10, 3: 0.05}  # area (2-D) / volume (3-D) fraction
DT = 2e-7  # s: a step covers ~3.5 % of a diameter at the rms speed


def machine_info():
    return common.machine_info(compile_cache=COMPILE_CACHE)


def make_case(dim, n, *, dt=DT, fraction=None, speed=SPEED, seed=0, sized=True,
              **config_kw):
    """(config, params, state, nbrs) of N 1 um TiO2 spheres in a closed box in air."""
    config, params, state = common.tio2_box(dim, n, dt=dt,
                                            fraction=fraction or FRACTION[dim],
                                            speed=speed, seed=seed, **config_kw)
    nbrs = common.allocate(config, state)
    if sized:
        # What jaxcoh.simulate.run does: buffers sized from the initial state (x2).
        config = simulate.sized(config, params, state, nbrs)
    return config, params, state, nbrs


def jaxmd_runner(config, params, state, nbrs, k, dt=None, compiler_options=None):
    """jax-md soft-sphere NVE over the same particles and the same neighbour list,
    compiled with XLA's defaults or with ``compiler_options``."""
    from jax_md import energy, space
    from jax_md import simulate as md_sim

    dt = dt or config.dt
    displacement, shift = space.free()
    sigma = 2.0 * float(np.asarray(state.radius)[0])
    m = float(np.asarray(state.mass)[0])
    # harmonic soft sphere: k_spring = eps / sigma^2; contact time pi sqrt(m*/k) = 20 dt
    k_spring = 0.5 * m * (math.pi / (20.0 * dt)) ** 2
    eps = k_spring * sigma**2
    _, energy_fn = energy.soft_sphere_neighbor_list(
        displacement, jnp.asarray(config.box), sigma=sigma, epsilon=eps, alpha=2.0,
        format=nbrs.nl.format)
    init_fn, apply_fn = md_sim.nve(energy_fn, shift, dt)
    mass = jnp.asarray(state.mass)
    md_state = init_fn(jax.random.PRNGKey(0), state.position, 0.0, mass=mass,
                       momenta=mass[:, None] * state.velocity, neighbor=nbrs.nl)

    @functools.partial(jax.jit, compiler_options=compiler_options)
    def run(md_state, nl):
        def body(carry, _):
            s, nl = carry
            nl = nl.update(s.position)
            s = apply_fn(s, neighbor=nl)
            return (s, nl), None

        (s, nl), _ = jax.lax.scan(body, (md_state, nl), None, length=k)
        return s, nl

    def go():
        out = run(md_state, nbrs.nl)
        jax.block_until_ready(out)
        return out

    return go


#: The fewest steps a timed call holds: a window long enough to hold list rebuilds on
#: both sides. With 10 steps at N = 1e5 (the floor was 5) jax-md's list never rebuilt
#: in the window and 2-D N = 1e5 read 0.44; over 50 steps 0.92-0.99 (jax-md 26.6
#: -> 61.8 ms a step, jaxcoh 60.3 -> 62.3; benchmarks/README.md, 2026-12-23).
MIN_STEPS = 50


def steps_for(n, quick):
    """Steps per timed call: enough work per call to swamp dispatch overhead, and at
    least :data:`MIN_STEPS`."""
    target = 3e5 if quick else 1e6  # particle-steps per call
    return int(max(MIN_STEPS, min(200, target // n)))


def measure_case(dim, n, quick, repeats):
    config, params, state, start_nbrs = make_case(dim, n)
    k = steps_for(n, quick)
    # Buffers and list regrown until the timed rollout ends with status 0 (merged
    # agglomerates outgrow the start's cutoff: a rollout on the start's list reports
    # CUTOFF_TOO_SMALL and may miss pairs); jax-md runs over that same list, and
    # over the start's list too (jax-md's soft spheres need no more: the larger list
    # makes it pay for pairs it does not need).
    config, nbrs, rc, _ = common.fitted_rollout_runner(config, params, state,
                                                       start_nbrs, k)
    rm = jaxmd_runner(config, params, state, nbrs, k)
    rs = jaxmd_runner(config, params, state, nbrs, k,
                      compiler_options=compiling.COMPILER_OPTIONS)
    r0d = jaxmd_runner(config, params, state, start_nbrs, k)
    r0s = jaxmd_runner(config, params, state, start_nbrs, k,
                       compiler_options=compiling.COMPILER_OPTIONS)
    (tc, td, ts, t0d, t0s), all_t, comp = common.side_by_side([rc, rm, rs, r0d, r0s],
                                                              repeats)
    tm = min(td, ts)  # jax-md at the faster of its two compilations
    t0 = min(t0d, t0s)  # on the start's list, likewise
    _, _, tot = rc()
    return dict(
        dim=dim, N=n,
        jaxcoh_psps=n * k / tc,
        jaxmd_softsphere_psps=n * k / tm,
        ratio=tm / tc,
        jaxmd_start_list_psps=n * k / t0,
        ratio_vs_start_list=t0 / tc,
        start_list_buffer=int(start_nbrs.idx.shape[1]),
        start_list_cutoff=start_nbrs.cutoff,
        jaxmd_default_options_psps=n * k / td,
        jaxmd_jaxcoh_options_psps=n * k / ts,
        steps_per_call=k, repeats=repeats,
        jaxcoh_s_per_step=tc / k, jaxmd_s_per_step=tm / k,
        jaxcoh_times=all_t[0], jaxmd_times=all_t[1], jaxmd_jaxcoh_options_times=all_t[2],
        compile_s=dict(jaxcoh=comp[0], jaxmd=comp[1], jaxmd_jaxcoh_options=comp[2]),
        neighbor_cutoff=nbrs.cutoff, neighbor_skin=nbrs.skin,
        neighbor_buffer=int(nbrs.idx.shape[1]), pair_capacity=config.pairs,
        candidates_max=int(tot.candidates), pair_collisions=int(tot.pair_collisions),
        wall_collisions=int(tot.wall_collisions), merges=int(tot.merges),
        status=int(tot.status),
    )


def profile(dim, n, quick, repeats, only=None):
    """Cost of the jaxcoh step under variants, each timed next to jax-md's step."""
    base_cfg, params, state, nbrs = make_case(dim, n)
    k = steps_for(n, quick)
    variants = {
        "baseline": dict(),
        "n_rounds=1": dict(n_rounds=1),
        "n_rounds=8": dict(n_rounds=8),
        "wall_rounds=0": dict(wall_rounds=0),
        "unsized buffers (2N)": dict(pair_capacity=2 * n, contact_capacity=2 * n),
        "cohesion and merges off": dict(cohesion="none", criterion="none"),
        "resting solvers off": dict(projection_iterations=0),
        "projection_iterations=2": dict(projection_iterations=2),
        "drag=none": dict(drag="none"),
    }
    if only:
        variants = {k: v for k, v in variants.items() if k in only}
    rows = []
    md = jaxmd_runner(base_cfg, params, state, nbrs, k)
    for name, kw in variants.items():
        cfg = base_cfg.replace(**kw)
        st = state
        runner = common.rollout_runner(cfg, params, st, nbrs, k)
        (t, tm), _, _ = common.side_by_side([runner, md], repeats)
        _, _, tot = runner()
        rows.append(dict(variant=name, s_per_step=t / k, jaxmd_s_per_step=tm / k,
                         ratio=tm / t, candidates_max=int(tot.candidates),
                         pair_capacity=cfg.pairs, status=int(tot.status)))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    if only and "dilute" not in only:
        return dict(dim=dim, N=n, steps_per_call=k, rows=rows)
    # dilute: no resting contacts, almost no candidates (the same N, 100x the volume)
    cfg_d, p_d, s_d, n_d = make_case(dim, n, fraction=FRACTION[dim] / 100.0)
    runner = common.rollout_runner(cfg_d, p_d, s_d, n_d, k)
    md_d = jaxmd_runner(cfg_d, p_d, s_d, n_d, k)
    (t, tm), _, _ = common.side_by_side([runner, md_d], repeats)
    _, _, tot = runner()
    rows.append(dict(variant="dilute (fraction/100)", s_per_step=t / k,
                     jaxmd_s_per_step=tm / k, ratio=tm / t,
                     candidates_max=int(tot.candidates), pair_capacity=cfg_d.pairs,
                     status=int(tot.status)))
    # the pieces of one step on their own (same particles, same list)
    rows.extend(_pieces(base_cfg, params, state, nbrs, k, repeats))
    return dict(dim=dim, N=n, steps_per_call=k, rows=rows)


def _pieces(config, params, state, nbrs, k, repeats):
    """The neighbour update alone, and the candidate pass alone (a k-step scan each)."""
    from jaxcoh import contact

    n_pairs = config.pairs
    dt = config.dt

    @jax.jit
    def nl_only(x, nl):
        def body(nl, i):
            return nl.update(x + 1e-12 * i), None
        nl, _ = jax.lax.scan(body, nl, jnp.arange(k, dtype=x.dtype))
        return nl

    @jax.jit
    def pass_only(x, v, r, nl):
        def body(acc, i):
            xs = x + 1e-12 * i
            ii, jj = nl.idx[0], nl.idx[1]
            ok = (ii < config.capacity) & (jj < config.capacity)
            ii = jnp.where(ok, ii, 0)
            jj = jnp.where(ok, jj, 0)
            reach = 2.0 * contact.safe_norm(v) * dt
            gap = contact.safe_norm(xs[jj] - xs[ii]) - r[ii] - r[jj]
            near = ok & (gap <= reach[ii] + reach[jj])
            (sel,) = jnp.nonzero(near, size=n_pairs, fill_value=0)
            return acc + jnp.sum(sel), None
        acc, _ = jax.lax.scan(body, jnp.zeros((), jnp.int32),
                              jnp.arange(k, dtype=x.dtype))
        return acc

    def r1():
        jax.block_until_ready(nl_only(state.position, nbrs.nl))

    def r2():
        jax.block_until_ready(pass_only(state.position, state.velocity, state.radius,
                                        nbrs.nl))

    (t1, t2), _, _ = common.side_by_side([r1, r2], repeats)
    return [dict(variant="piece: neighbour update only", s_per_step=t1 / k),
            dict(variant="piece: candidate pass + nonzero only", s_per_step=t2 / k)]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="N <= 1e4 only (< 2 min)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--x64", action="store_true", help="float64 on both sides")
    p.add_argument("--profile", action="store_true",
                   help="also time step variants (rounds, pair buffer, dilute)")
    p.add_argument("--variants", type=str, default=None,
                   help="comma list of profile variants (default all)")
    p.add_argument("--profile-only", action="store_true")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--sizes", type=str, default=None, help="comma list of N")
    p.add_argument("--dims", type=str, default="2,3")
    args = p.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 5)
    sizes = ([int(float(s)) for s in args.sizes.split(",")] if args.sizes else
             ([1000, 10_000] if args.quick else [1000, 10_000, 100_000]))
    dims = [int(d) for d in args.dims.split(",")]
    t0 = time.perf_counter()
    cases = common.each_case(
        [] if args.profile_only else dims, sizes,
        lambda dim, n: measure_case(dim, n, args.quick, repeats),
        lambda row: (f"jaxcoh {row['jaxcoh_psps']:.3e} psps, jax-md soft sphere "
                     f"{row['jaxmd_softsphere_psps']:.3e} psps, ratio {row['ratio']:.3f}"),
        args.json)
    out = dict(cases=cases, machine=machine_info(),
               setup=dict(diameter=DIAMETER, speed_rms=SPEED, dt=DT,
                          fraction=FRACTION, drag="stokes", gravity=True,
                          repeats=repeats, quick=args.quick))
    if args.profile:
        only = set(args.variants.split(",")) if args.variants else None
        out["profile"] = profile(2 if 2 in dims else dims[0], 10_000, args.quick,
                                 repeats, only)
        if not args.json:
            for r in out["profile"]["rows"]:
                print(r, flush=True)
    out["wall_s"] = time.perf_counter() - t0
    if args.json:
        print(json.dumps(out, default=float))
    return out


if __name__ == "__main__":
    main()

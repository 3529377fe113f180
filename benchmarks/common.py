"""What the benchmark scripts share: placement, the TiO2 box case, timing, metadata.

* :func:`jittered_lattice`: N non-overlapping spheres on a jittered simple-cubic
  (square) lattice: the one generator of every script that places spheres itself
  (the seed loop, LAMMPS, the ensemble batch).
* :func:`tio2_box`: N 1 um TiO2 spheres in a closed box in air, placed by
  :func:`jaxcoh.initial.place` with Gaussian velocities (throughput, roofline and the
  LAMMPS comparison's jaxcoh side).
* :func:`rollout_runner`: a jitted k-step rollout as a thunk; :func:`timed`,
  :func:`median_time` and :func:`side_by_side` time thunks after compilation (the
  last interleaves several so that machine load hits them alike).
* :func:`machine_info` and :func:`enable_compile_cache` for every JSON result.

NumPy only at import: ``reference_seed.py`` (the seed loop) imports this module
without JAX; the JAX parts are imported where they are used.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import sys
import time

import numpy as np

DIAMETER = 1e-6  # m: the TiO2 primary particle of the paper


def sphere_volume(dim: int, diameter: float) -> float:
    """Volume of a sphere (3-D) or area of a disc (2-D) of ``diameter``."""
    return math.pi / 6 * diameter**3 if dim == 3 else math.pi / 4 * diameter**2


def box_side(dim: int, n: int, fraction: float, diameter: float = DIAMETER) -> float:
    """Side of the cube (square) holding ``n`` spheres at volume (area) ``fraction``."""
    return (n * sphere_volume(dim, diameter) / fraction) ** (1.0 / dim)


def jittered_lattice(n: int, dim: int, diameter: float, box: float, rng,
                     shuffle: bool = False) -> np.ndarray:
    """``n`` non-overlapping centres in ``[0, box]^dim`` (host).

    Centres on a simple-cubic (square) lattice of ``ceil(n^(1/dim))`` sites per side,
    each displaced uniformly by less than half the free space between neighbours, so
    no two spheres of ``diameter`` can overlap or touch a wall. The first ``n`` sites
    in index order are used, or ``n`` sites in random order with ``shuffle``.

    Raises:
      ValueError: the lattice spacing is not larger than ``diameter``.
    """
    per_side = math.ceil(n ** (1.0 / dim) - 1e-9)
    a = box / per_side
    if a <= diameter:
        raise ValueError(f"box {box} too small for a jittered lattice of {n} spheres "
                         f"of diameter {diameter} (spacing {a})")
    sites = rng.permutation(per_side**dim)[:n] if shuffle else np.arange(n)
    idx = np.array(np.unravel_index(sites, (per_side,) * dim)).T
    jitter = rng.uniform(-0.5, 0.5, size=(n, dim)) * (a - diameter) * 0.999
    return (idx + 0.5) * a + jitter


def tio2_box(dim: int, n: int, *, dt: float, fraction: float, speed: float,
             seed: int = 0, params=None, **config_kw):
    """(config, params, state) of ``n`` 1 um TiO2 spheres in a closed box in air.

    Random non-overlapping positions (:func:`jaxcoh.initial.place`), Gaussian
    velocities of rms ``speed`` per component, Stokes drag unless ``config_kw`` says
    otherwise; ``params`` defaults to :meth:`jaxcoh.Params.tio2`.
    """
    import jaxcoh as jc
    from jaxcoh import initial

    side = box_side(dim, n, fraction)
    kw = dict(drag="stokes")
    kw.update(config_kw)
    config = jc.Config(dim=dim, box=(side,) * dim, dt=dt, capacity=n, **kw)
    params = params if params is not None else jc.Params.tio2(dim)
    rng = np.random.default_rng(seed)
    radius = initial.monodisperse(n, DIAMETER)
    pos = initial.place(radius, config.box, rng)
    vel = rng.normal(0.0, speed, (n, dim))
    state = jc.init_state(config, params, pos, radius, velocity=vel, seed=seed)
    return config, params, state


def allocate(config, state, **kw):
    """``jc.allocate`` with an explicit per-particle extra buffer of 1 pair.

    jax-md multiplies ``extra_capacity`` by N for sparse formats; 1 is jaxcoh's
    default since the O(N^2)-buffer fix. Passing it keeps the figures independent
    of that default.
    """
    import jaxcoh as jc

    return jc.allocate(config, state, extra_capacity=1, **kw)


def rollout_runner(config, params, state, nbrs, k: int):
    """A ``k``-step rollout compiled as jaxcoh's drivers compile it
    (:func:`jaxcoh.compiling.jit`); returns a thunk that runs it once, blocks, and
    returns ``(state, nbrs, totals)``."""
    import jax

    import jaxcoh as jc
    from jaxcoh import compiling, simulate

    step = jc.make_step(config)

    @compiling.jit
    def run(params, state, nbrs):
        s, n, tot, _ = simulate.rollout(step, params, state, nbrs, k, checkpoint=False)
        return s, n, tot

    def go():
        return jax.block_until_ready(run(params, state, nbrs))

    return go


def fitted_rollout_runner(config, params, state, nbrs, k: int, tries: int = 6):
    """:func:`rollout_runner` with :func:`jaxcoh.simulate.run`'s buffers and list: the
    candidate and contact buffers sized from ``state``, then buffers and neighbour list
    regrown by ``simulate.run``'s rule (:func:`jaxcoh.driver.regrowth`) while the
    ``k``-step rollout ends with an overflow or a cutoff too small for its bodies. A
    pure rollout cannot grow them itself, and one that ends so may have missed pairs:
    neither right nor a fair timing. Returns ``(config, nbrs, thunk, seconds of the
    compile and first run)``; raises if the rollout still fails after ``tries``."""
    from jaxcoh import driver, simulate
    from jaxcoh import neighbors as nb
    from jaxcoh.errors import Status

    growable = (Status.PAIR_OVERFLOW | Status.CONTACT_OVERFLOW
                | Status.NEIGHBOR_OVERFLOW | Status.CUTOFF_TOO_SMALL)
    config = simulate.sized(config, params, state, nbrs)
    for _ in range(tries):
        run = rollout_runner(config, params, state, nbrs, k)
        t0 = time.perf_counter()
        _, _, tot = run()
        first = time.perf_counter() - t0
        status = Status(int(tot.status))
        if status == Status.OK:
            return config, nbrs, run, first
        if status & ~growable:
            raise RuntimeError(f"{k}-step rollout ended with status {status!r}")
        grow = driver.regrowth(config, status, int(tot.candidates), int(tot.contacts),
                               nbrs.cutoff, lambda c=config: nb.required_cutoff(c, state))
        config = grow.config
        if grow.relist:
            nbrs = nb.grow(config, state, nbrs, grow.need_cutoff)
    raise RuntimeError(f"{k}-step rollout still ends with status {status!r} after "
                       f"{tries} regrowths")


def timed(fn) -> float:
    """Seconds of one call of the thunk ``fn`` (which blocks on its result)."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def median_time(fn, repeats: int, warmup: bool = True) -> float:
    """Median seconds of ``repeats`` calls of ``fn`` (after one untimed call that
    compiles, unless ``warmup`` is False). ``fn`` must block on its result."""
    if warmup:
        fn()
    return statistics.median(timed(fn) for _ in range(repeats))


def side_by_side(runners, repeats: int):
    """Compile each runner, then time them interleaved.

    Returns:
      (medians in s, every time, the first (compiling) call's seconds), per runner.
    """
    compile_s = [timed(r) for r in runners]
    times = [[] for _ in runners]
    for _ in range(repeats):
        for i, r in enumerate(runners):
            times[i].append(timed(r))
    return [statistics.median(t) for t in times], times, compile_s


def enable_compile_cache():
    """JAX's persistent compilation cache for the benchmarks (outside the repo).

    Compiling the jaxcoh step takes 1-4 minutes on the shared 2-core CPU box; a rerun
    of the same program (same config, sizes and float width) then loads it instead.
    Timings are taken after compilation either way; ``compile_s`` in the JSON is a
    cache load when the program was compiled before. ``JAXCOH_BENCH_CACHE=""`` turns
    it off. Returns the cache path (or None).
    """
    import jax

    path = os.environ.get("JAXCOH_BENCH_CACHE",
                          os.path.join(os.path.expanduser("~"), ".cache", "jaxcoh",
                                       "jax-bench"))
    if path:
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    return path or None


def each_case(dims, sizes, measure, line, quiet: bool) -> list[dict]:
    """``measure(dim, n)`` for every dimension and size, in that order: each row
    printed to stderr as JSON as it comes, and ``line(row)`` after "dim=... N=...: "
    on stdout unless ``quiet`` (``--json``). Returns the rows."""
    cases = []
    for dim in dims:
        for n in sizes:
            row = measure(dim, n)
            cases.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
            if not quiet:
                print(f"dim={dim} N={n}: {line(row)}", flush=True)
    return cases


def machine_info(**extra) -> dict:
    """CPU, cores, load, JAX backend and devices, versions, float width (+ extra)."""
    import jax

    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = (float("nan"),) * 3
    return dict(
        cpu=cpu,
        cores=os.cpu_count(),
        loadavg=[round(x, 2) for x in load],
        backend=jax.default_backend(),
        devices=[str(d) for d in jax.devices()],
        jax=jax.__version__,
        python=platform.python_version(),
        float=("float64" if jax.config.jax_enable_x64 else "float32"),
        **extra,
    )

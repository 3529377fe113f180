"""Smoluchowski kernels and the coagulation observables (docs/physics.md 14)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcoh as jc
from jaxcoh import coagulation as cg
from jaxcoh.params import BOLTZMANN
from jaxcoh.simulate import rollout


def test_kernels_closed_forms():
    p = jc.Params.tio2(dim=3)
    kt = BOLTZMANN * float(p.temperature)
    mu = float(p.fluid_viscosity)
    # equal spheres without slip: 8 kT / (3 mu), independent of size
    for d in (0.2e-6, 1e-6, 5e-6):
        assert cg.brownian_kernel(p, d) == pytest.approx(8 * kt / (3 * mu), rel=1e-12)
    # a primary meeting a volume-merged doublet: +1.3 % (docs/physics.md 14)
    d = 0.5e-6
    ratio = cg.brownian_kernel(p, d, d * 2 ** (1 / 3)) / cg.brownian_kernel(p, d)
    assert ratio == pytest.approx(1.013, abs=5e-4)
    # slip raises D by C_c
    from jaxcoh import fluid

    cc = float(fluid.cunningham(d, float(p.mean_free_path)))
    assert cg.diffusion_coefficient(p, d, True) == pytest.approx(
        cc * cg.diffusion_coefficient(p, d), rel=1e-12)
    assert cg.shear_kernel(2.0, 1e-6) == pytest.approx(32 / 3 * 2.0 * 1e-18)
    assert cg.sedimentation_kernel(1e-6, 2e-6, [0, -1e-3, 0], [0, -4e-3, 0]) == \
        pytest.approx(math.pi * 9e-12 * 3e-3)
    # monodisperse solution halves at t = 2 / (K n0)
    assert cg.monodisperse_count(100, 2e-17, 1e-15, 2 / (2e-17 * 1e17)) == \
        pytest.approx(50)


def test_observables_on_frames():
    """Count, merges located in a region, rate per volume, size distribution."""
    alive = np.array([[1, 1, 1, 1], [1, 0, 1, 1], [1, 0, 1, 0]], bool)
    n_prim = np.array([[1, 1, 1, 1], [2, 0, 1, 1], [2, 0, 2, 0]])
    pos = np.zeros((3, 4, 3)) + 0.5
    pos[:, 2] = 2.0  # slot 2 outside the unit cube
    frames = dict(time=np.array([0.0, 1.0, 2.0]), alive=alive, n_primary=n_prim,
                  position=pos, merges=np.array([0, 1, 2]))
    assert cg.agglomerate_count(frames).tolist() == [4, 3, 2]
    region = (np.zeros(3), np.ones(3))
    assert cg.merge_events(frames).tolist() == [1, 1]
    assert cg.merge_events(frames, region).tolist() == [1, 0]
    t, rate = cg.collision_rate(frames, volume=2.0)
    assert t.tolist() == [0.5, 1.5] and rate.tolist() == [0.5, 0.5]
    values, counts = cg.size_distribution(frames)
    assert values.tolist() == [2] and counts.tolist() == [2]
    batched = {k: np.stack([v, v]) for k, v in frames.items()}
    assert cg.agglomerate_count(batched).tolist() == [8, 6, 4]
    # rates against a kernel: (1/2) K n^2 V t within one population, K n1 n2 V t
    # (kernel, volume, duration, n1[, n2])
    assert cg.expected_collisions(2.0, 3.0, 5.0, 7.0) == pytest.approx(735.0)
    assert cg.expected_collisions(2.0, 3.0, 5.0, 7.0, 11.0) == pytest.approx(2310.0)
    r = cg.rate_ratio([60, 40], 2.0, 1.0, 1.0, 10.0)
    assert r["ratio"] == pytest.approx(1.0) and r["error"] == pytest.approx(0.1)
    res = cg.compare(frames, kernel=1.0, volume=4.0)
    assert res["theory"][0] == 4 and res["t_half"] == pytest.approx(2.0)


A = 0.25e-6  # primary radius (m)
# the hot loops are compiled at XLA's full backend optimisation (numerics unchanged;
# the suite's default -O0 runs them ~2.5x slower)
FAST = {"xla_backend_optimization_level": 3}


def _brownian_boxes(sigma, bridge=True, n=125, boxes=16, phi=2e-3, frac=1.0, record=40):
    """16 independent boxes of 125 equal spheres (uniform random, non-overlapping)
    in a viscous fluid (mu = 1e-3 Pa s: ballistic length 2e-10 m << d, the continuum
    regime; tau = 6e-8 s << dt, the diffusive regime), no gravity, restitution 0
    (every contact sticks), one box after another (``lax.map``), over ``frac`` of
    the halving time. dt is set by
    the relative Brownian step per component, sqrt(4 D dt) = sigma * d: the run has
    1 / (6 phi sigma^2) frac steps (2080 at sigma = 0.2)."""
    vol = n * 4 / 3 * math.pi * A**3 / phi
    side = vol ** (1 / 3)
    p = jc.Params.tio2(dim=3, gravity=np.zeros(3), fluid_viscosity=1e-3,
                       fluid_density=0.0, restitution=0.0)
    d = float(cg.diffusion_coefficient(p, 2 * A))
    dt = (sigma * 2 * A) ** 2 / (4 * d)
    k = float(cg.brownian_kernel(p, 2 * A))
    t_half = 2 * vol / (k * n)
    n_steps = int(frac * t_half / dt / record) * record
    cfg = jc.Config(dim=3, box=(side,) * 3, dt=dt, capacity=n, drag="stokes",
                    brownian=True, brownian_bridge=bridge)
    states = []
    for b in range(boxes):
        rng = np.random.default_rng(b)
        pos = np.zeros((0, 3))
        while len(pos) < n:
            q = rng.uniform(A * 1.0001, side - A * 1.0001, 3)
            if not len(pos) or np.min(np.linalg.norm(pos - q, axis=1)) > 2.0001 * A:
                pos = np.vstack([pos, q])
        states.append(jc.init_state(cfg, p, pos, A, seed=b))
    st = jax.tree.map(lambda *x: jnp.stack(x), *states)
    nbrs = jc.allocate(cfg, states[0])
    step = jc.make_step(cfg)
    obs = lambda s, t: dict(alive=s.alive, time=s.time, status=t.status)  # noqa: E731
    f = jax.jit(lambda s: jax.lax.map(lambda b: rollout(
        step, p, b, nbrs, n_steps, record, obs, checkpoint=False)[3], s),
                compiler_options=FAST)
    fr = jax.tree.map(np.asarray, f(st))
    assert int(np.bitwise_or.reduce(fr["status"], axis=None)) == 0
    t = fr["time"][0]
    count = cg.agglomerate_count(fr)
    return p, t, count, n * boxes, vol * boxes, t_half


def test_brownian_coagulation_follows_smoluchowski():
    """Equal sticking spheres at volume fraction 0.2 %, over the first halving of N.

    Cost: 16 boxes x 125 spheres (2000; ~1000 merges over the halving, count error
    ~3 %), 920 steps at sigma = sqrt(4 D dt) / d = 0.3 with the Brownian-bridge
    contacts: ~45 s on two cores. Physics at this volume fraction: Smoluchowski's
    transient R / sqrt(pi D12 t) raises the merges over the first halving by ~8 %
    over the constant-kernel N0 / (1 + K n0 t / 2) (docs/physics.md 14 takes that as
    holding to a few percent: it does not at 0.2 %), so the count is compared with
    the transient solution (Smoluchowski 1917; Friedlander, ch. 7): within 5 % at
    every frame past 0.1 t_half (measured: within 1.8 %; 1094 merges against 1077).
    """
    p, t, count, n0, vol, t_half = _brownian_boxes(0.3)
    theory = cg.monodisperse_count_transient(p, 2 * A, n0, vol, t)
    assert t[-1] > 0.95 * t_half and theory[-1] < 0.52 * n0
    late = t > 0.1 * t_half
    ratio = count[late] / theory[late]
    assert np.all(np.abs(ratio - 1) < 0.05), ratio


def test_brownian_rate_converges_as_dt_shrinks():
    """The stepped Brownian collision rate against dt, over half the halving time.

    Without the bridge contacts a step misses the contacts its end points do not
    show, so the rate converges from below: merges over the theory's at sigma = 0.5
    < at 0.25 < 1 (measured 0.784, 0.937). With them the coarse step is already
    converged: sigma = 0.5 within 5 % of the theory (measured 1.032) where the plain
    step is more than 15 % low. Cost: 16 x 125 spheres, 160 + 660 + 160
    steps, three compilations: ~45-60 s on two cores.
    """
    ratio = {}  # merges over the theory's at the run's last frame
    for sigma, bridge in ((0.5, False), (0.25, False), (0.5, True)):
        p, t, count, n0, vol, t_half = _brownian_boxes(sigma, bridge, frac=0.5,
                                                       record=10)
        theory = n0 - cg.monodisperse_count_transient(p, 2 * A, n0, vol, t[-1])
        ratio[sigma, bridge] = (n0 - count[-1]) / theory
    assert ratio[0.5, False] < ratio[0.25, False] < 1, ratio
    assert ratio[0.5, False] < 0.85, ratio
    assert abs(ratio[0.5, True] - 1) < 0.05, ratio


# ------------------------------------------------ orthokinetic and sedimentation rates
# Both tests count the merges of sticking pairs (restitution 0: every contact
# sticks) between straight-line paths, in many small independent boxes advanced one
# after another (``lax.map``, so each box's neighbour list rebuilds only when
# needed), and compare with (1/2) K n^2 V t or K n1 n2 V t.
#
# Choices common to both:
# * volume fraction 0.2 %: a non-overlapping random start raises the pair density at
#   contact by ~2.5 phi = 0.5 % (hard-sphere g(2a)), below the count error;
# * the per-particle collision probability over the window is ~3 %, so secondary
#   collisions (merged bodies meeting again, fewer bodies left) change the count by
#   less than 1 % (to first order -0.28 p for shear);
# * walls: only merges located (at the frame after the event) in an inner region
#   are counted, with margins larger than any partner's travel, so every counted
#   pair had all its partners available; the concentration is the number over the
#   volume accessible to centres (a random start is uniform there);
# * the relative travel per step of a colliding pair is at most 0.4 (r_i + r_j):
#   the step's time-of-impact search (a quadratic gap model refined by two Newton
#   steps) accepts some grazing non-contacts at larger steps (+1.6 % of the events
#   at 0.5 (r_i + r_j), +0.04 % at 0.2, a few 0.1 % here);
# * the hot loop is compiled at XLA's full backend optimisation (numerics unchanged;
#   the suite's default -O0 runs it ~2.5x slower).


def _place(n_boxes, radii, box, seed):
    """Non-overlapping uniform random centres, one (n, 3) set per box (host).

    Candidates are drawn uniformly over the centre-accessible volume; a candidate
    overlapping any earlier one is dropped (at 0.2 % volume fraction ~1 % are), the
    first ``len(radii)`` kept of each radius are used, in the order of ``radii``.
    """
    rng = np.random.default_rng(seed)
    radii = np.asarray(radii, float)
    box = np.asarray(box, float)
    kinds, need = np.unique(radii, return_counts=True)
    out = []
    for _ in range(n_boxes):
        r = np.repeat(kinds[::-1], (need[::-1] * 1.1 + 8).astype(int))  # big first
        x = rng.uniform(r[:, None], box - r[:, None])
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)
        hit = np.triu(d < 1.0001 * (r[:, None] + r[None]), k=1).any(axis=0)
        pos = np.zeros((len(radii), 3))
        for k, m in zip(kinds, need, strict=True):
            good = np.nonzero(~hit & (r == k))[0]
            assert len(good) >= m
            pos[radii == k] = x[good[:m]]
        out.append(pos)
    return np.stack(out)


def _run_boxes(cfg, p, positions, radii, velocities, n_steps, record, cutoff, skin):
    """Advance every box ``n_steps`` (``lax.map``); frames with the start prepended."""
    st0 = jc.init_state(cfg, p, positions[0], radii, velocity=velocities[0])
    st = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(positions),) + x.shape), st0)
    st = st.replace(position=jnp.asarray(positions), velocity=jnp.asarray(velocities))
    nbrs = jc.allocate(cfg, st0, cutoff=cutoff, skin=skin, capacity_multiplier=2.0)
    step = jc.make_step(cfg)

    def obs(s, t):
        return dict(alive=s.alive, n_primary=s.n_primary, position=s.position,
                    radius=s.radius, time=s.time, status=t.status, merges=t.merges)

    def one(s):
        # the list built for box 0 is rebuilt for this box by its first update
        return rollout(step, p, s, nbrs, n_steps, record, obs, checkpoint=False)[3]

    f = jax.jit(lambda s: jax.lax.map(one, s), compiler_options=FAST)
    fr = jax.tree.map(np.asarray, f(st))
    assert int(np.bitwise_or.reduce(fr["status"].ravel())) == 0
    counted = ("status", "merges")
    first = obs(st, jc.StepInfo(**{
        f.name: (jnp.zeros(len(positions), jnp.int32) if f.name in counted else None)
        for f in dataclasses.fields(jc.StepInfo)}))
    return {k: np.concatenate([np.asarray(first[k])[:, None], fr[k]], axis=1)
            for k in fr}


def test_shear_collision_rate_is_half_kg_n2():
    """Uniform shear u = (G y', 0, 0): rate (1/2) K_G n^2 with K_G = (32/3) G a^3.

    1 um TiO2 spheres in air, G = 10 1/s: Stokes number G tau_p = 5e-4 (tracers);
    gravity off and initial velocity equal to the flow, so every path is a straight
    line at constant x-velocity G y' (the exact drag flight keeps it) until a merge.
    Flat boxes, H = 12 a high (|y'| <= 5 a: small absolute speeds, so a small
    neighbour list), 100 a deep, ~447 a long, 256 spheres each (0.2 %); the flow is
    ramped to zero over 10 a next to the x walls so no sphere reaches them. Strain
    G t = 6 in 15 steps (relative travel per step <= 0.4 (2a)): collision probability
    per sphere (8/pi) phi G t = 3 %. Counted region: pair centres 2 a from the y and
    z walls (a partner differs by less than 2 a in y and z), and 3 a + 6 x 5 a + 10 a
    from the x walls (any partner's travel plus the ramp). 850 boxes (seed 0) give
    2590 counted merges (expected 2571, ratio 1.008): Poisson error 2.0 % (with
    1200 boxes: 3608 against 3629, ratio 0.994 +- 0.017). Checks: ratio within 5 %,
    and the rate in the first third of the window alone within 3 of its Poisson
    errors (y' = y - H/2).
    """
    a, g_rate, phi, n = 1e-6, 10.0, 2e-3, 256
    h, lz = 12 * a, 100 * a
    lx = n * 4 / 3 * math.pi * a**3 / phi / (h * lz)
    box = np.array([lx, h, lz])
    ramp, y0 = 10 * a, h / 2
    strain, steps, boxes = 6.0, 15, 850

    def flow(x, t):
        w = jnp.clip((x[0] - 2 * a) / ramp, 0.0, 1.0) * jnp.clip(
            (lx - 2 * a - x[0]) / ramp, 0.0, 1.0)
        return jnp.zeros_like(x).at[0].set(g_rate * (x[1] - y0) * w)

    p = jc.Params.tio2(dim=3, gravity=np.zeros(3), fluid_density=0.0, restitution=0.0)
    dt = strain / g_rate / steps
    cfg = jc.Config(dim=3, box=tuple(box), dt=dt, capacity=n, drag="stokes",
                    flow=flow, faxen=False, n_rounds=2, wall_rounds=1,
                    projection_iterations=2, pair_capacity=128)
    pos = _place(boxes, np.full(n, a), box, seed=0)
    vel = np.zeros_like(pos)
    vel[..., 0] = np.asarray(jax.vmap(jax.vmap(lambda q: flow(q, 0.0)))(
        jnp.asarray(pos)))[..., 0]
    fr = _run_boxes(cfg, p, pos, a, vel, steps, 5, cutoff=12 * a, skin=10 * a)
    mx = 2 * a + ramp + strain * (y0 - a) + 3 * a
    lo = np.array([mx, 2 * a, 2 * a])
    region = (lo, box - lo)
    n_conc = n / np.prod(box - 2 * a)
    v_in = np.prod(box - 2 * lo)
    k_g = cg.shear_kernel(g_rate, a)
    assert k_g == pytest.approx(32 / 3 * g_rate * a**3)
    per_frame = cg.merge_events(fr, region)
    res = cg.rate_ratio(per_frame, k_g, v_in * boxes, steps * dt, n_conc)
    first = cg.rate_ratio(per_frame[0], k_g, v_in * boxes, 5 * dt, n_conc)
    print("shear:", res, "first third:", first)
    assert res["error"] < 0.022
    assert abs(res["ratio"] - 1) < 0.05, res
    assert abs(first["ratio"] - 1) < 3 * first["error"], first


def test_differential_sedimentation_rate_is_ks_n1_n2():
    """Two sizes settling: rate K_S n1 n2 between species, K_S = pi (a1+a2)^2 |v1-v2|.

    TiO2 spheres of 1 and 2 um radius in air with buoyancy, Stokes drag, gravity on,
    no hydrodynamic interaction (collision efficiency 1). Each starts at its own
    terminal velocity in an updraft of the mean of the two (so the species move at
    -+ dv/2: small absolute speeds and margins); the exact drag flight keeps them on
    straight vertical lines. Equal species never meet, so every first merge is a
    1-2 pair (merged radius (a1^3 + a2^3)^(1/3)); only those are counted. Cubic
    boxes of 128 + 128 spheres (0.2 %), dv t = 4.4 (a1 + a2) in 11 steps (0.4
    (a1 + a2) per step): collision probability of a large sphere n2 K_S t = 2 %.
    Counted region: merged centres 4 a1 from the side walls (a 1-2 pair's members
    lie within 0.9 (a1 + a2) of it) and dv t + (a1 + a2) + a1 from the floor and
    ceiling (the partners' travel). 1400 boxes (seed 1) give 2240 counted merges
    (expected 2297, ratio 0.975): Poisson error 2.1 %. Checks: ratio within 5 %;
    merges in the region that are not a single 1-2 pair (secondary) are under 3 %
    of the counted ones (measured 36).
    """
    a2, a1, phi, half = 1e-6, 2e-6, 2e-3, 128
    radii = np.concatenate([np.full(half, a1), np.full(half, a2)])
    side = (half * 4 / 3 * math.pi * (a1**3 + a2**3) / phi) ** (1 / 3)
    box = np.full(3, side)
    p = jc.Params.tio2(dim=3, restitution=0.0)
    from jaxcoh import fluid

    vt1 = np.asarray(fluid.terminal_velocity_stokes(p, jnp.asarray(a1)))
    vt2 = np.asarray(fluid.terminal_velocity_stokes(p, jnp.asarray(a2)))
    updraft = -0.5 * (vt1 + vt2)
    p = p.replace(fluid_velocity=jnp.asarray(updraft))
    dv = float(np.linalg.norm(vt1 - vt2))
    big_r = a1 + a2
    steps, boxes = 11, 1400
    dt = 0.4 * big_r / dv
    cfg = jc.Config(dim=3, box=tuple(box), dt=dt, capacity=2 * half, drag="stokes",
                    n_rounds=2, wall_rounds=1, projection_iterations=2,
                    pair_capacity=128)
    pos = _place(boxes, radii, box, seed=1)
    vel = np.where((radii == a1)[None, :, None], updraft + vt1, updraft + vt2)
    vel = np.broadcast_to(vel, pos.shape).copy()
    fr = _run_boxes(cfg, p, pos, radii, vel, steps, steps, cutoff=8 * a1,
                    skin=6 * a1)
    t_total = steps * dt
    my = dv * t_total + big_r + a1
    lo = np.array([4 * a1, my, 4 * a1])
    inside = cg._region_mask(fr["position"][:, -1], (lo, box - lo))
    grew = fr["n_primary"][:, -1] > fr["n_primary"][:, 0]
    r12 = (a1**3 + a2**3) ** (1 / 3)
    pair12 = grew & fr["alive"][:, -1] & np.isclose(fr["radius"][:, -1], r12,
                                                    rtol=1e-9)
    # merges located in the region that are not a single 1-2 pair (secondary)
    others = int(np.sum(grew & fr["alive"][:, -1] & inside & ~pair12))
    # centre-accessible volume of each species (a random start is uniform there)
    n1 = half / np.prod(box - 2 * a1)
    n2 = half / np.prod(box - 2 * a2)
    v_in = np.prod(box - 2 * lo)
    k_s = cg.sedimentation_kernel(a1, a2, vt1, vt2)
    assert k_s == pytest.approx(math.pi * big_r**2 * dv)
    res = cg.rate_ratio(np.sum(pair12 & inside), k_s, v_in * boxes, t_total, n1, n2)
    print("sedimentation:", res, "other merges in the region:", others)
    assert res["error"] < 0.022
    assert abs(res["ratio"] - 1) < 0.05, res
    assert others < 0.03 * res["events"]


def test_brownian_case_runs_from_the_cli_with_its_figure(tmp_path):
    """The built-in ``brownian`` case, shortened to 100 steps (of its 2000), through
    ``jaxcoh run``: the run saves, its figures include the count against
    Smoluchowski (``coagulation.png``), and spheres have merged."""
    from jaxcoh import cli, io, scenarios

    text = scenarios._cases_dir().joinpath("brownian.toml").read_text()
    assert "duration = 0.08 " in text
    case = tmp_path / "brownian_short.toml"
    case.write_text(text.replace("duration = 0.08 ", "duration = 0.004 ")
                    .replace("chunk_steps = 200 ", "chunk_steps = 100 "))
    out = tmp_path / "run"
    assert cli.main(["run", str(case), "--out", str(out), "--quiet"]) == 0
    png = (out / "coagulation.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    count = cg.agglomerate_count(io.load_run(out).frames)
    assert count[0] == 200 and count[-1] < count[0]

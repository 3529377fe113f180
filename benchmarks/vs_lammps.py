"""jaxcoh vs LAMMPS granular JKR on the same cohesive TiO2 box, each at its own dt.

The physical case (both codes): N 1-um TiO2 spheres (rho = 4230 kg/m^3, E = 230 GPa,
nu = 0.27, mu_f = 0.3) on a jittered lattice at 5 % volume fraction in a closed cube,
Gaussian velocities of rms 0.1 m/s per component, gravity -z, Stokes drag in still
air, cohesion from A = 1.5e-19 J, D_c = 0.4 nm (LAMMPS: JKR, gamma = A/(24 pi D_c^2),
see LAMMPS_NOTES.md), non-cohesive walls, e = 0.9.

Time steps:
* LAMMPS: 0.0158 t_c(1 m/s) = 3.6e-11 s, the dt scan of LAMMPS_NOTES.md (a) (1 %
  restitution at v >= 0.1 m/s); ``--lammps-scan`` reruns that scan (minutes).
* jaxcoh: of the dts of a ladder whose results agree with a 10x smaller dt on
  (1) binary head-on collisions (rebound ratio at 1 and 0.2 m/s within 1 %, stick at
  0.05 m/s), (2) the settling velocity of a lone particle after 5 tau_p (1 %),
  (3) the N = 1000 box over 50 us: pair collisions, merges (10 %: chaotic
  trajectories, counts are statistical) and the mean vertical velocity at the end
  (5 % of the Stokes settling speed g tau_p, or 3 standard errors of the difference
  where the survivors' residual random velocities make the mean noisier than that),
  the two largest (up to the first that fails) are timed and the faster in simulated
  time per wall second is jaxcoh's dt (a larger dt means more candidate pairs and
  events a step: the largest is not always the fastest).

Throughput: both timed after setup/compilation on the same start state (LAMMPS: the
notes' ``run_box``, single process; jaxcoh: a jitted scan of k steps, median of
repeats). ``ratio`` = jaxcoh / LAMMPS simulated seconds per wall second.

Model check (one case): a head-on sticking test at 0.02 / 0.1 / 1 m/s in both codes,
and a deposited bed (216 spheres falling at 0.03 m/s onto the floor): bed height and
solid fraction. jaxcoh's bed runs with ``merge=False`` (stuck pairs stay two spheres,
made perfectly inelastic in the normal direction) so that a bed, not one agglomerate,
forms; its floor is a plain (non-cohesive) wall and its side walls are walls where
LAMMPS is periodic: documented differences, see the README.

Usage::

  python benchmarks/vs_lammps.py --json          # N = 1e3, 1e4, 1e5
  python benchmarks/vs_lammps.py --json --quick  # N = 1e3, 1e4; short runs

Prints ``{"cases": [{"N", "lammps_dt", "jaxcoh_dt", "lammps_psps", "jaxcoh_psps",
"lammps_sim_s_per_wall_s", "jaxcoh_sim_s_per_wall_s", "ratio"}], ...}``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

import jaxcoh as jc  # noqa: E402
from benchmarks import common  # noqa: E402
from benchmarks import lammps_case as lc  # noqa: E402
from benchmarks import throughput as tp  # noqa: E402
from jaxcoh import simulate  # noqa: E402

R = 0.5 * lc.DIAMETER
SPEED = 0.1


def log(msg):
    print(msg, file=sys.stderr, flush=True)


_RUNNERS = {}


def run(config, params, state, n_steps, chunk_steps, record_every):
    """``simulate.run`` with one compiled Runner per (config, chunk) (it compiles a
    fresh Runner per call otherwise: ~1 min per call on the loaded 2-core box)."""
    key = (config, chunk_steps, record_every)
    if key not in _RUNNERS:
        _RUNNERS[key] = simulate.Runner(config, chunk_steps, record_every)
    return simulate.run(config, params, state, n_steps, nbrs=common.allocate(config, state),
                        chunk_steps=chunk_steps, record_every=record_every,
                        progress=False, runner=_RUNNERS[key])


def params3(**kw):
    base = dict(gravity=np.array([0.0, 0.0, -lc.GRAVITY]))
    base.update(kw)
    return jc.Params.tio2(3, **base)


def box_case(n, dt, seed=0, **config_kw):
    """The LAMMPS box for jaxcoh: N 1 um spheres at 5 % volume fraction, gravity."""
    return common.tio2_box(3, n, dt=dt, fraction=0.05, speed=SPEED, seed=seed,
                           params=params3(), **config_kw)


# ------------------------------------------------------------------ jaxcoh accuracy


def _binary(dt, v):
    """Head-on pair, no gravity, no drag: (rebound ratio, merged).

    The box grows with dt so that the rebounding pair cannot reach a wall within the
    4 steps (at dt = 1e-5 s and 1 m/s it travels ~20 um); it depends on dt only, so
    the coarse run of one rung and the fine run of the next share a compiled step.
    """
    box = max(20e-6, 8 * 1.0 * dt + 10e-6)  # 1.0 m/s: the fastest binary speed
    config = jc.Config(dim=3, box=(box,) * 3, dt=dt, capacity=2, drag="none")
    params = params3(gravity=np.zeros(3))
    gap = 0.3 * v * dt + 1e-9  # first touch inside the first step, off the grid
    pos = np.array([[box / 2 - R - gap / 2, box / 2, box / 2],
                    [box / 2 + R + gap / 2, box / 2, box / 2]])
    vel = np.array([[v / 2, 0, 0], [-v / 2, 0, 0]])
    state = jc.init_state(config, params, pos, R, velocity=vel)
    n_steps = 4
    res = run(config, params, state, n_steps, n_steps, n_steps)
    s = res.state
    alive = np.asarray(s.alive)
    if alive.sum() < 2:
        return 0.0, True
    vx = np.asarray(s.velocity)[:, 0]
    return float((vx[1] - vx[0]) / v), False


def _settling(dt):
    """A lone particle from rest under gravity + Stokes drag: vz after 5 tau_p."""
    tau = lc.DENSITY * lc.DIAMETER**2 / (18 * lc.AIR_VISCOSITY)
    config = jc.Config(dim=3, box=(20e-6, 20e-6, 200e-6), dt=dt, capacity=1,
                       drag="stokes")
    params = params3()
    state = jc.init_state(config, params, np.array([[10e-6, 10e-6, 150e-6]]), R)
    n = max(1, int(round(5 * tau / dt)))
    res = run(config, params, state, n, n, n)
    return float(np.asarray(res.state.velocity)[0, 2]), n * dt


def _box_outcome(dt, n=1000, t_end=5e-5):
    config, params, state = box_case(n, dt)
    steps = max(1, int(round(t_end / dt)))
    chunk = min(steps, 100)
    steps = int(math.ceil(steps / chunk) * chunk)
    res = run(config, params, state, steps, chunk, chunk)
    s = res.state
    alive = np.asarray(s.alive)
    vz_all = np.asarray(s.velocity)[alive, 2]
    vz = float(np.mean(vz_all))
    return dict(pair_collisions=int(res.totals.pair_collisions),
                merges=int(res.totals.merges), mean_vz=vz, steps=steps,
                wall_collisions=int(res.totals.wall_collisions),
                n_alive=int(alive.sum()),
                vz_std_err=float(np.std(vz_all) / math.sqrt(max(1, alive.sum()))),
                status=int(res.totals.status))


def jaxcoh_dt_scan(ladder, quick=False):
    """The dts of ``ladder``, smallest first, that agree with dt/10 on all three
    checks (up to the first that does not): ``(accepted, rows)``."""
    tau = lc.DENSITY * lc.DIAMETER**2 / (18 * lc.AIR_VISCOSITY)
    v_settle = lc.GRAVITY * tau * (1 - 1.2 / lc.DENSITY)
    rows, accepted = [], []
    for dt in sorted(ladder):
        fine, coarse = dt / 10, dt
        row = dict(dt=dt)
        ok = True
        for v in (1.0, 0.2, 0.05):
            ec, mc = _binary(coarse, v)
            ef, mf = _binary(fine, v)
            row[f"binary_{v}"] = dict(coarse=ec, fine=ef, merged=[mc, mf])
            ok &= (mc == mf) and (mc or abs(ec - ef) <= 0.01 * abs(ef))
        # cheap (a 1-slot config); the direct test of the drag integrator
        sc, _ = _settling(coarse)
        sf, _ = _settling(fine)
        row["settling_vz"] = dict(coarse=sc, fine=sf, stokes=-v_settle)
        ok &= abs(sc - sf) <= 0.01 * abs(sf)
        bc, bf = _box_outcome(coarse), _box_outcome(fine)
        row["box"] = dict(coarse=bc, fine=bf, stokes_vz=-v_settle)
        for key in ("pair_collisions", "merges"):
            ok &= abs(bc[key] - bf[key]) <= 0.1 * max(bf[key], 10)
        # The box is chaotic: coarse and fine trajectories decorrelate, so the mean vz
        # of ~600 survivors carries the sampling noise of their residual random
        # velocities (rms ~2e-3 m/s after 50 us = 4 tau_p, i.e. a standard error
        # ~1e-4 m/s, the size of the Stokes speed itself). Agreement: within 5 % of
        # the Stokes speed or 3 standard errors of the difference, whichever is larger.
        se = math.hypot(bc["vz_std_err"], bf["vz_std_err"])
        row["box"]["vz_tolerance"] = max(0.05 * v_settle, 3 * se)
        ok &= abs(bc["mean_vz"] - bf["mean_vz"]) <= max(0.05 * v_settle, 3 * se)
        row["ok"] = bool(ok)
        rows.append(row)
        log(f"jaxcoh dt={dt:.1e}: ok={ok} {row}")
        if not ok:
            break
        accepted.append(dt)
    return accepted, rows


# ------------------------------------------------------------------ throughput


def jaxcoh_box_runner(n, dt, k):
    """(compiled k-step thunk, compile s) for the jaxcoh box of N particles at dt."""
    config, params, state = box_case(n, dt)
    nbrs = common.allocate(config, state)
    _, _, run, first = common.fitted_rollout_runner(config, params, state, nbrs, k)
    return run, first


def box_speeds(n, lammps_dt, lsteps, jaxcoh_dt, k, repeats):
    """Both codes on the N box, timed interleaved (LAMMPS run, jaxcoh run, ...) so
    that the load of the shared machine hits both alike; medians of ``repeats``."""
    run, comp = jaxcoh_box_runner(n, jaxcoh_dt, k)
    lam, jts = [], []
    for _ in range(repeats):
        lam.append(lc.run_box(n, lammps_dt, lsteps))
        jts.append(common.timed(run))
    t = statistics.median(jts)
    lam_wall = statistics.median([r["wall_s"] for r in lam])
    _, _, tot = run()
    jx = dict(wall_s=t, steps=k, psps=n * k / t, sim_s_per_wall_s=k * jaxcoh_dt / t,
              compile_s=comp, status=int(tot.status),
              pair_collisions=int(tot.pair_collisions), merges=int(tot.merges),
              times=jts)
    lm = dict(wall_s=lam_wall, steps=lsteps, psps=n * lsteps / lam_wall,
              sim_s_per_wall_s=lsteps * lammps_dt / lam_wall,
              times=[r["wall_s"] for r in lam], contacts_end=lam[-1]["contacts_end"],
              setup_s=statistics.median([r["setup_s"] for r in lam]))
    return lm, jx


# ------------------------------------------------------------------ model check


def jaxcoh_bed(dt=1e-7, n_side=6, n_layers=6, volume_fraction=0.4, v_deposit=0.03,
               seed=0, t_end=4e-4):
    """The LAMMPS_NOTES (c) deposit with jaxcoh (walls for the periodic sides)."""
    rng = np.random.default_rng(seed)
    n = n_side * n_side * n_layers
    d = lc.DIAMETER
    a = d * (math.pi / (6.0 * volume_fraction)) ** (1.0 / 3.0)
    lx = n_side * a
    idx = np.array(np.unravel_index(np.arange(n), (n_side, n_side, n_layers))).T
    pos = (idx + 0.5) * a + rng.uniform(-0.5, 0.5, (n, 3)) * (a - d) * 0.999
    pos[:, 2] += 0.02 * d
    vel = np.zeros((n, 3))
    vel[:, 2] = -v_deposit
    vel += rng.normal(0.0, 0.1 * v_deposit, (n, 3))
    zhi = (n_layers + 3) * a + 2 * d
    config = jc.Config(dim=3, box=(lx, lx, zhi), dt=dt, capacity=n, drag="none",
                       merge=False)
    params = params3()
    state = jc.init_state(config, params, pos, R, velocity=vel)
    steps = int(round(t_end / dt))
    t0 = time.perf_counter()
    res = run(config, params, state, steps, 500, 500)
    wall = time.perf_counter() - t0
    x = np.asarray(res.state.position)
    v = np.asarray(res.state.velocity)
    top = x[:, 2] + R
    cells = np.floor(x[:, :2] / d).astype(int)
    keys = cells[:, 0] * 10_000 + cells[:, 1]
    bed_height = float(np.mean([top[keys == k].max() for k in np.unique(keys)]))
    below = x[:, 2] < 0.8 * bed_height
    solid = float(below.sum() * math.pi * d**3 / 6 / (lx * lx * 0.8 * bed_height))
    ke0 = 0.5 * np.sum(vel**2)
    return dict(n=n, bed_height=bed_height, bed_top=float(top.max()),
                solid_fraction=solid, ke_ratio=float(0.5 * np.sum(v**2) / ke0),
                steps=steps, dt=dt, wall_s=wall,
                pair_collisions=int(res.totals.pair_collisions),
                max_overlap=float(res.totals.max_overlap))


def sticking_check(speeds=(0.02, 0.1, 1.0)):
    rows = []
    for v in speeds:
        e_jc, merged = _binary(1e-7, v)
        lam = lc.binary_collision(0.01 * lc.hertz_contact_time(v), v)
        rows.append(dict(v=v, jaxcoh_stick=merged, jaxcoh_e=e_jc,
                         lammps_stick=bool(lam["stuck"]),
                         lammps_e=lam["restitution"]))
        log(f"sticking v={v}: {rows[-1]}")
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--json", action="store_true")
    p.add_argument("--lammps-scan", action="store_true",
                   help="rerun the LAMMPS dt scan (slow) instead of the notes' dt")
    p.add_argument("--no-bed", action="store_true", help="skip the bed comparison")
    p.add_argument("--repeats", type=int, default=None)
    args = p.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 5)
    t_start = time.perf_counter()
    out = dict(machine=tp.machine_info(), quick=args.quick)

    eta, e1 = lc.calibrate_damping()
    lc.ETA_N0 = eta
    out["lammps_eta_n0"], out["lammps_e_at_1mps"] = eta, e1
    if args.lammps_scan:
        best, _ = lc.dt_scan(0.1)
        lammps_dt = (best or 0.002) * lc.hertz_contact_time(0.1)
    else:
        lammps_dt = lc.DEFAULT_DT_OVER_TC * lc.hertz_contact_time(1.0)
    out["lammps_dt_source"] = ("dt_scan rerun" if args.lammps_scan else
                               "LAMMPS_NOTES.md dt scan: 0.01 t_c(0.1 m/s)")

    ladder = [1e-6, 3e-6, 1e-5] if args.quick else [1e-7, 1e-6, 3e-6, 1e-5]
    accepted, scan = jaxcoh_dt_scan(ladder, args.quick)
    out["jaxcoh_dt_scan"] = scan
    if not accepted:
        accepted = [min(ladder) / 10]
        out["jaxcoh_dt_note"] = "no ladder dt passed; using the smallest / 10"
    # A jaxcoh step costs more at a larger dt (more candidate pairs, more events a
    # step), so the largest accurate dt need not be the fastest in simulated time: the
    # two largest accepted are timed and the faster is jaxcoh's dt.
    timed_dts = accepted[-2:]

    sizes = [(1000, 5000), (10_000, 500)] if args.quick else \
        [(1000, 20_000), (10_000, 2000), (100_000, 200)]
    cases = []
    for n, lsteps in sizes:
        k = int(max(5, min(100, 2e5 // n)))
        tried = []
        for dt in timed_dts:
            lam, jx = box_speeds(n, lammps_dt, lsteps, dt, k, repeats)
            tried.append((jx["sim_s_per_wall_s"], dt, lam, jx))
        _, jaxcoh_dt, lam, jx = max(tried, key=lambda t: t[0])
        row = dict(N=n, lammps_dt=lammps_dt, jaxcoh_dt=jaxcoh_dt,
                   lammps_psps=lam["psps"], jaxcoh_psps=jx["psps"],
                   lammps_sim_s_per_wall_s=lam["sim_s_per_wall_s"],
                   jaxcoh_sim_s_per_wall_s=jx["sim_s_per_wall_s"],
                   ratio=jx["sim_s_per_wall_s"] / lam["sim_s_per_wall_s"],
                   psps_ratio=jx["psps"] / lam["psps"],
                   lammps_steps=lsteps, lammps_wall_s=lam["wall_s"],
                   lammps_times=lam["times"], lammps_setup_s=lam["setup_s"],
                   lammps_contacts_end=lam["contacts_end"],
                   lammps_sim_time_s=lsteps * lammps_dt,
                   jaxcoh_steps=k, jaxcoh_wall_s=jx["wall_s"], jaxcoh_times=jx["times"],
                   jaxcoh_sim_time_s=k * jaxcoh_dt,
                   jaxcoh_compile_s=jx["compile_s"], jaxcoh_status=jx["status"],
                   jaxcoh_pair_collisions=jx["pair_collisions"],
                   jaxcoh_merges=jx["merges"], repeats=repeats,
                   jaxcoh_dt_timed={f"{dt:g}": dict(sim_s_per_wall_s=j["sim_s_per_wall_s"],
                                                    psps=j["psps"], status=j["status"])
                                    for _, dt, _, j in tried},
                   timing="interleaved LAMMPS/jaxcoh runs, medians")
        cases.append(row)
        log(f"N={n}: {row}")
    out["cases"] = cases
    out["sticking"] = sticking_check()
    if not args.no_bed:
        out["jaxcoh_bed"] = jaxcoh_bed()
        log(f"jaxcoh bed: {out['jaxcoh_bed']}")
        # cheap (~20-40 s single core): rerun in quick mode too
        bed = lc.settled_bed(lc.BED_DT_OVER_TC * lc.hertz_contact_time(1.0))
        out["lammps_bed"] = {k: v for k, v in bed.items() if k != "ke_history"}
        log(f"lammps bed: {out['lammps_bed']}")
        # the LAMMPS box has no contacts in its short timed window; the bed's
        # particle-steps/s is the contact-rich LAMMPS rate (at the bed's coarser dt)
        bed_psps = out["lammps_bed"].get("particle_steps_per_s")
        if bed_psps:
            for c in cases:
                c["ratio_at_lammps_bed_psps"] = c["jaxcoh_sim_s_per_wall_s"] / (
                    bed_psps / c["N"] * c["lammps_dt"])
    out["wall_s"] = time.perf_counter() - t_start
    if args.json:
        print(json.dumps(out, default=float))
    return out


if __name__ == "__main__":
    main()

"""LAMMPS soft-sphere (JKR) baseline for the jaxcoh benchmark.

What it models: TiO2-like 1 um spheres (rho = 4230 kg/m^3, E = 230 GPa, nu = 0.27) in SI
units, ``pair_style granular`` with the ``jkr`` normal model, ``damping viscoelastic``,
``tangential mindlin`` (k_t from E and nu, x_gamma_t = 1, mu = 0.3), walls by ``fix
wall/gran`` (``hertz/material``, i.e. no adhesion at walls, as in the seed paper, unless
asked), gravity (``fix gravity``, -z) and optional Stokes drag in still air
(``fix viscous`` with gamma = 3 pi mu D).

Adhesion. jaxcoh's cohesion is set by the Hamaker constant A and the contact distance
D_c (docs/physics.md 4.2).  The matching JKR input is the thermodynamic work of adhesion of
two flat surfaces at contact separation D_c (Israelachvili)::

    w = A / (12 pi D_c^2)  = 0.02487 J/m^2   (A = 1.5e-19 J, D_c = 0.4 nm)

LAMMPS' ``jkr`` argument gamma is the surface energy *per surface*: its JKR relation is
delta = a^2/R - 2 sqrt(pi gamma a / E*) and its pull-off force 3 pi gamma R*, which are
the textbook JKR forms (pull-off (3/2) pi w R*) with w = 2 gamma.  So we pass
``gamma = w / 2 = A / (24 pi D_c^2) = 0.01243 J/m^2``.  With this choice the DMT
pull-off 4 pi gamma R* equals the Hamaker contact force F_vdW = A R*/(6 D_c^2) that
jaxcoh uses, and the JKR pull-off is 3/4 of it.

Restitution.  LAMMPS refuses ``damping coeff_restitution`` with ``jkr``, so the
viscoelastic prefactor eta_n0 is calibrated (``calibrate_damping``) until a head-on
binary collision at 1 m/s, where adhesion barely matters, rebounds with e_eff = 0.9.
The viscoelastic model makes e_eff speed dependent, which ``restitution_curve`` reports.

The LAMMPS Python module is used in-process.  The PyPI wheel
(``pip install "lammps[mpi]"``) links ``libmpi.so.12`` from the venv's ``lib`` folder,
which is not on the loader path; this module preloads it with ctypes (equivalent to
``LD_LIBRARY_PATH=$VENV/lib``).

Run ``python -m benchmarks.lammps_case`` from the repository root (``--quick`` for a
short pass); results are summarised in ``benchmarks/LAMMPS_NOTES.md``.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import sys
import tempfile
import time

import numpy as np

# --- material and adhesion (SI) ---
DIAMETER = 1e-6
DENSITY = 4230.0
YOUNGS = 230e9
POISSON = 0.27
FRICTION = 0.3
HAMAKER = 1.5e-19
CONTACT_DISTANCE = 0.4e-9
AIR_VISCOSITY = 1.81e-5
GRAVITY = 9.81

WORK_OF_ADHESION = HAMAKER / (12.0 * math.pi * CONTACT_DISTANCE**2)  # w, J/m^2
GAMMA_LAMMPS = 0.5 * WORK_OF_ADHESION  # LAMMPS jkr "surface energy" gamma = w / 2
E_STAR = YOUNGS / (2.0 * (1.0 - POISSON**2))  # identical spheres
HERTZ_TC = 2.868266

#: eta_n0 of ``damping viscoelastic`` (1/(s m)): the result of calibrate_damping()
#: (e_eff = 0.900 at 1 m/s head-on, dt = t_c/100); main() recalibrates, overwrites it.
ETA_N0 = 7.8615e15


def sphere_mass(d=DIAMETER, rho=DENSITY):
    return rho * math.pi * d**3 / 6.0


def hertz_contact_time(v, d=DIAMETER, rho=DENSITY, e_star=E_STAR, wall=False):
    """Hertz contact time t_c = 2.868 (m*^2/(R* E*^2 v))^(1/5) (docs/physics.md 4.2).

    Pair of identical spheres by default; ``wall=True``: sphere on a rigid wall
    (m* = m, R* = r, E* = E/(1-nu^2)).
    """
    m = sphere_mass(d, rho)
    if wall:
        m_eff, r_eff, es = m, d / 2, 2.0 * e_star
    else:
        m_eff, r_eff, es = m / 2, d / 4, e_star
    return HERTZ_TC * (m_eff**2 / (r_eff * es**2 * v)) ** 0.2


def kh_restitution(v, e=0.9, d=DIAMETER, rho=DENSITY):
    """jaxcoh / K&H hard-sphere rebound ratio e - J_c/(m* v) (docs/physics.md 4.1-4.2).

    Returns the rebound ratio, or 0 where J_c >= e m* v (agglomerate).
    """
    m_eff = sphere_mass(d, rho) / 2
    r_eff = d / 4
    f_vdw = HAMAKER * r_eff / (6.0 * CONTACT_DISTANCE**2)
    j_c = f_vdw * HERTZ_TC * m_eff**0.4 * r_eff**-0.2 * E_STAR**-0.4 * v**-0.2
    return max(e - j_c / (m_eff * v), 0.0)


# --- LAMMPS plumbing ---


def _preload_mpi():
    lib = os.path.join(sys.prefix, "lib", "libmpi.so.12")
    if os.path.exists(lib):
        ctypes.CDLL(lib, mode=ctypes.RTLD_GLOBAL)


def new_lammps():
    """A fresh in-process LAMMPS instance with log and screen output off."""
    _preload_mpi()
    from lammps import lammps

    return lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite"])


def contact_model(eta_n0=None, cohesive=True, friction=FRICTION):
    """The granular model string shared by pair_coeff and fix wall/gran.

    ``eta_n0=None`` means the module's current ETA_N0 (set by calibrate_damping in
    main).
    """
    if eta_n0 is None:
        eta_n0 = ETA_N0
    normal = (
        f"jkr {YOUNGS} {eta_n0} {POISSON} {GAMMA_LAMMPS}"
        if cohesive
        else f"hertz/material {YOUNGS} {eta_n0} {POISSON}"
    )
    return f"{normal} tangential mindlin NULL 1.0 {friction} damping viscoelastic"


def _setup(lmp, lo, hi, periodic=(False, False, False), skin=1e-7):
    bnd = " ".join("p" if p else "f" for p in periodic)
    lmp.commands_string(
        f"""
        units si
        atom_style sphere
        atom_modify map array
        dimension 3
        boundary {bnd}
        newton off
        comm_modify vel yes
        region box block {lo[0]} {hi[0]} {lo[1]} {hi[1]} {lo[2]} {hi[2]} units box
        create_box 1 box
        neighbor {skin} bin
        neigh_modify delay 0 every 1 check yes
        """
    )


def _walls(lmp, lo, hi, model, axes="xyz"):
    for k, ax in enumerate("xyz"):
        if ax in axes:
            lmp.command(
                f"fix wall_{ax} all wall/gran granular {model} "
                f"{ax}plane {lo[k]} {hi[k]}"
            )


# --- (a) binary collision and dt scan ---


def binary_collision(
    dt, v_impact, *, eta_n0=None, target="particle", max_contact_times=60, gap=1e-9
):
    """Head-on collision of two 1 um TiO2 spheres (or one sphere and a JKR wall).

    The pair starts ``gap`` (1 nm) apart with relative speed v_impact (no gravity, no
    drag) and is advanced until it separates with zero contact force (rebound) or for
    ``max_contact_times`` Hertz contact times after impact (then: stuck).

    Args:
      dt: time step (s).
      v_impact: approach speed (m/s).
      eta_n0: viscoelastic damping prefactor (1/(s m)).
      target: "particle" (two spheres) or "wall" (sphere on a cohesive jkr wall).
      max_contact_times: how long to wait for release, in Hertz contact times.
      gap: initial surface gap (m); varying it shifts where the first touch falls
        on the step grid.

    Returns:
      dict: ``restitution`` (rebound speed / impact speed, 0 when stuck),
      ``stuck`` (bool), ``v_after`` (m/s, separating > 0), ``contact_time`` (s, first
      touch to release, resolved to 0.1 t_c), ``t_c_hertz`` (s), ``steps``.
    """
    lmp = new_lammps()
    r = DIAMETER / 2
    box = 4 * DIAMETER
    _setup(lmp, (-box, -box, -box), (box, box, box))
    if target == "particle":
        x1, x2 = -(r + gap / 2), r + gap / 2
        lmp.command(f"create_atoms 1 single {x1} 0 0 units box")
        lmp.command(f"create_atoms 1 single {x2} 0 0 units box")
    elif target == "wall":
        lmp.command(f"create_atoms 1 single {-box + r + gap} 0 0 units box")
        lmp.command(
            f"fix wall all wall/gran granular {contact_model(eta_n0)} "
            f"xplane {-box} NULL"
        )
    else:
        raise ValueError(f"target must be 'particle' or 'wall', got {target!r}")
    lmp.commands_string(
        f"""
        set group all diameter {DIAMETER}
        set group all density {DENSITY}
        pair_style granular
        pair_coeff * * {contact_model(eta_n0)}
        fix nve all nve/sphere
        timestep {dt}
        thermo 0
        """
    )
    if target == "particle":
        lmp.command(f"set atom 1 vx {v_impact / 2}")
        lmp.command(f"set atom 2 vx {-v_impact / 2}")
        lmp.command("variable vsep equal vx[2]-vx[1]")
        lmp.command(f"variable gap equal x[2]-x[1]-{DIAMETER}")
    else:
        lmp.command(f"set atom 1 vx {-v_impact}")
        lmp.command("variable vsep equal vx[1]")
        lmp.command(f"variable gap equal x[1]-{-box + r}")
    lmp.command("variable fabs equal abs(fx[1])")
    t_c = hertz_contact_time(v_impact, wall=(target == "wall"))
    chunk = max(1, int(round(0.1 * t_c / dt)))
    t_touch = gap / v_impact
    t_end = t_touch + max_contact_times * t_c
    steps = 0
    lmp.command("run 0")
    touched_at = None
    result = None
    while steps * dt < t_end:
        lmp.command(f"run {chunk} pre no post no")
        steps += chunk
        vsep = lmp.extract_variable("vsep")
        fabs = lmp.extract_variable("fabs")
        g = lmp.extract_variable("gap")
        if touched_at is None and (g <= 0.0 or fabs > 0.0):
            touched_at = steps * dt
        if touched_at is not None and vsep > 0.0 and fabs == 0.0 and g > 0.0:
            result = dict(
                restitution=vsep / v_impact,
                stuck=False,
                v_after=vsep,
                contact_time=steps * dt - touched_at,
            )
            break
    if result is None:
        result = dict(
            restitution=0.0,
            stuck=True,
            v_after=lmp.extract_variable("vsep"),
            contact_time=float("nan"),
        )
    lmp.close()
    result.update(t_c_hertz=t_c, steps=steps, dt=dt, v_impact=v_impact)
    return result


def calibrate_damping(e_target=0.9, v_ref=1.0, dt_frac=0.01, tol=2e-4):
    """eta_n0 giving e_eff = e_target for a head-on pair at v_ref (log bisection)."""
    dt = dt_frac * hertz_contact_time(v_ref)
    lo, hi = 1e13, 1e18
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        e = binary_collision(dt, v_ref, eta_n0=mid)["restitution"]
        if abs(e - e_target) < tol:
            return mid, e
        if e > e_target:
            lo = mid
        else:
            hi = mid
    return mid, e


def dt_scan(
    v_impact,
    fractions=(1.0, 0.5, 0.3, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002),
    *,
    eta_n0=None,
    rtol=0.01,
    n_phase=3,
):
    """Compare outcomes at dt = frac t_c and dt/10 for each fraction.

    The outcome at a coarse dt depends on where the first touch falls between two steps,
    so each coarse run is repeated with ``n_phase`` initial gaps shifted by
    dt v / n_phase, and the worst deviation is kept.

    Returns:
      (largest fraction such that it and all smaller ones agree within rtol, rows)
    """
    t_c = hertz_contact_time(v_impact)
    rows = []
    for frac in fractions:
        dt = frac * t_c
        fine = binary_collision(0.1 * dt, v_impact, eta_n0=eta_n0)
        worst, e_coarse, stuck_coarse = 0.0, [], []
        for k in range(n_phase):
            a = binary_collision(
                dt, v_impact, eta_n0=eta_n0, gap=1e-9 + k * dt * v_impact / n_phase
            )
            e_coarse.append(a["restitution"])
            stuck_coarse.append(a["stuck"])
            if a["stuck"] != fine["stuck"]:
                rel = float("inf")
            elif fine["stuck"]:
                rel = 0.0
            else:
                rel = abs(a["restitution"] - fine["restitution"]) / fine["restitution"]
            worst = max(worst, rel)
        rows.append(
            dict(
                frac=frac,
                dt=dt,
                e_coarse=e_coarse,
                e_fine=fine["restitution"],
                stuck_coarse=stuck_coarse,
                stuck_fine=fine["stuck"],
                rel=worst,
                ok=worst <= rtol,
            )
        )
    best = None
    for row in sorted(rows, key=lambda r: r["frac"]):
        if not row["ok"]:
            break
        best = row["frac"]
    return best, rows


def critical_velocity(dt_frac, *, eta_n0=None, lo=1e-3, hi=1.0, n_iter=14):
    """Largest head-on approach speed that sticks (bisection on the stuck outcome)."""
    for _ in range(n_iter):
        mid = math.sqrt(lo * hi)
        if binary_collision(dt_frac * hertz_contact_time(mid), mid, eta_n0=eta_n0)[
            "stuck"
        ]:
            lo = mid
        else:
            hi = mid
    return math.sqrt(lo * hi)


def restitution_curve(speeds, dt_frac, *, eta_n0=None):
    """e_eff(v) from LAMMPS next to the K&H hard-sphere prediction used by jaxcoh."""
    out = []
    for v in speeds:
        res = binary_collision(dt_frac * hertz_contact_time(v), v, eta_n0=eta_n0)
        out.append(
            dict(
                v=v,
                e_lammps=res["restitution"],
                stuck=res["stuck"],
                e_kh=kh_restitution(v),
                contact_time=res["contact_time"],
                t_c_hertz=res["t_c_hertz"],
            )
        )
    return out


# --- (b) box throughput ---


def _write_data(
    path, pos, vel, box_len, diameter=DIAMETER, box_lo=(0.0, 0.0, 0.0), box_hi=None
):
    n = len(pos)
    hi = box_hi if box_hi is not None else (box_len,) * 3
    with open(path, "w") as fh:
        fh.write("jaxcoh benchmark\n\n")
        fh.write(f"{n} atoms\n1 atom types\n\n")
        for k, ax in enumerate("xyz"):
            fh.write(f"{box_lo[k]:.10e} {hi[k]:.10e} {ax}lo {ax}hi\n")
        fh.write("\nAtoms # sphere\n\n")
        ids = np.arange(1, n + 1)
        arr = np.column_stack(
            [ids, np.ones(n), np.full(n, diameter), np.full(n, DENSITY), pos]
        )
        np.savetxt(fh, arr, fmt=["%d", "%d", "%.6e", "%.6e", "%.12e", "%.12e", "%.12e"])
        fh.write("\nVelocities\n\n")
        arr = np.column_stack([ids, vel, np.zeros((n, 3))])
        np.savetxt(fh, arr, fmt=["%d"] + ["%.8e"] * 6)


def run_box(
    N, dt, n_steps, *, volume_fraction=0.05, speed=0.1, drag=True, seed=0, eta_n0=None
):
    """Throughput of a closed box of N cohesive 1 um spheres under gravity.

    Random non-overlapping start (jittered lattice at ``volume_fraction``), Gaussian
    velocities of rms ``speed`` per component, six hertz/material walls, JKR pair
    contacts, gravity -z, Stokes drag (still air) when ``drag``.  Single process.

    Returns:
      dict: ``wall_s`` (the timed ``run``), ``setup_s`` (read_data and the first
      neighbour build), ``particle_steps_per_s``, ``sim_s_per_wall_s``, ``N``,
      ``dt``, ``n_steps``, ``neighbor_builds``, ``contacts_end`` (pairs in contact at
      the end).
    """
    rng = np.random.default_rng(seed)
    from benchmarks import common

    box_len = common.box_side(3, N, volume_fraction, DIAMETER)
    pos = common.jittered_lattice(N, 3, DIAMETER, box_len, rng)
    vel = rng.normal(0.0, speed, size=(N, 3))
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "box.data")
        _write_data(data, pos, vel, box_len)
        t0 = time.perf_counter()
        lmp = new_lammps()
        lmp.commands_string(
            f"""
            units si
            atom_style sphere
            atom_modify map array
            boundary f f f
            newton off
            comm_modify vel yes
            read_data {data}
            neighbor {0.1 * DIAMETER} bin
            neigh_modify delay 0 every 1 check yes
            pair_style granular
            pair_coeff * * {contact_model(eta_n0)}
            fix nve all nve/sphere
            fix grav all gravity {GRAVITY} vector 0 0 -1
            timestep {dt}
            thermo 0
            compute cnum all contact/atom
            compute csum all reduce sum c_cnum
            """
        )
        if drag:
            lmp.command(
                f"fix drag all viscous {3 * math.pi * AIR_VISCOSITY * DIAMETER}"
            )
        _walls(
            lmp, (0.0, 0.0, 0.0), (box_len,) * 3, contact_model(eta_n0, cohesive=False)
        )
        lmp.command("run 0")
        setup = time.perf_counter() - t0
        t0 = time.perf_counter()
        lmp.command(f"run {n_steps} pre no post no")
        wall = time.perf_counter() - t0
        lmp.command("run 0 post no")
        contacts = lmp.numpy.extract_compute("csum", 0, 0)  # global scalar
        n_builds = (
            lmp.get_thermo("nbuild") if hasattr(lmp, "get_thermo") else float("nan")
        )
        lmp.close()
    return dict(
        N=N,
        dt=dt,
        n_steps=n_steps,
        wall_s=wall,
        setup_s=setup,
        particle_steps_per_s=N * n_steps / wall,
        sim_s_per_wall_s=n_steps * dt / wall,
        neighbor_builds=n_builds,
        contacts_end=float(contacts) / 2,
        box_len=box_len,
    )


# --- (c) settled bed ---


def settled_bed(
    dt,
    *,
    n_side=6,
    n_layers=6,
    volume_fraction=0.4,
    v_deposit=0.03,
    max_steps=300_000,
    ke_stop=1e-2,
    probe_speeds=(0.02, 1.0),
    n_probes=4,
    eta_n0=None,
    drag=False,
    seed=0,
):
    """Deposit a cohesive bed on a cohesive floor, then fire slow and fast probes at it.

    Particles start on a jittered lattice (``volume_fraction``) over an n_side x n_side
    periodic floor, all moving down at ``v_deposit`` (plus 10 % noise) under gravity
    (and Stokes drag in still air if ``drag``; off by default because tau_p = 13 us
    would stop the deposit before it lands).  Falling 6 um under gravity alone takes
    ~1 ms, ~5e6 steps at this dt (and the bond is 1e6 times the weight), so deposition
    is driven by the initial speed, below the sticking speed; the run stops when the
    kinetic energy has dropped below ``ke_stop`` of its start (or after max_steps);
    what is left is contact vibration.
    Then probes are placed 5 nm above the local bed surface at random (x, y) and shot
    straight down at each of ``probe_speeds``; a probe sticks if it is still in contact
    with the bed after 40 Hertz contact times and not moving away from it.

    Returns:
      dict with ``bed_height`` (m, mean top-layer surface), ``bed_top`` (max z + r),
      ``solid_fraction`` (below 0.8 bed_height), ``settle_steps``, ``settle_wall_s``,
      ``particle_steps_per_s`` (dense, contact-rich), ``probes`` (list of dicts).
    """
    rng = np.random.default_rng(seed)
    n = n_side * n_side * n_layers
    a = DIAMETER * (math.pi / (6.0 * volume_fraction)) ** (1.0 / 3.0)
    lx = n_side * a
    idx = np.array(np.unravel_index(np.arange(n), (n_side, n_side, n_layers))).T
    pos = (idx + 0.5) * a + rng.uniform(-0.5, 0.5, size=(n, 3)) * (a - DIAMETER) * 0.999
    pos[:, 2] += 0.02 * DIAMETER
    vel = np.zeros((n, 3))
    vel[:, 2] = -v_deposit
    vel += rng.normal(0.0, 0.1 * v_deposit, size=(n, 3))
    zhi = (n_layers + 3) * a + 2 * DIAMETER
    result = {}
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "bed.data")
        _write_data(data, pos, vel, lx, box_hi=(lx, lx, zhi))
        lmp = new_lammps()
        lmp.commands_string(
            f"""
            units si
            atom_style sphere
            atom_modify map array
            boundary p p f
            newton off
            comm_modify vel yes
            read_data {data}
            neighbor {0.1 * DIAMETER} bin
            neigh_modify delay 0 every 1 check yes
            pair_style granular
            pair_coeff * * {contact_model(eta_n0)}
            fix nve all nve/sphere
            fix grav all gravity {GRAVITY} vector 0 0 -1
            fix floor all wall/gran granular {contact_model(eta_n0)} zplane 0.0 NULL
            timestep {dt}
            thermo 0
            compute ke all ke
            compute cnum all contact/atom
            variable ke equal c_ke
            """
        )
        if drag:
            lmp.command(
                f"fix drag all viscous {3 * math.pi * AIR_VISCOSITY * DIAMETER}"
            )
        lmp.command("run 0")
        ke0 = lmp.extract_variable("ke")
        steps = 0
        chunk = 5000
        ke_hist = []
        t0 = time.perf_counter()
        while steps < max_steps:
            lmp.command(f"run {chunk} pre no post no")
            steps += chunk
            ke_hist.append(lmp.extract_variable("ke") / ke0)
            if ke_hist[-1] < ke_stop:
                break
        settle_wall = time.perf_counter() - t0
        lmp.command("run 0 post no")
        x = np.array(lmp.numpy.extract_atom("x")[:n], dtype=float)
        ncont = np.array(lmp.numpy.extract_compute("cnum", 1, 1)[:n], dtype=float)
        r = DIAMETER / 2
        top = x[:, 2] + r
        # bed surface: mean of the highest particle top in each column of width d
        cells = np.floor(x[:, :2] / DIAMETER).astype(int)
        keys = cells[:, 0] * 10_000 + cells[:, 1]
        col_top = [top[keys == k].max() for k in np.unique(keys)]
        bed_height = float(np.mean(col_top))
        below = x[:, 2] < 0.8 * bed_height
        solid = float(
            below.sum() * math.pi * DIAMETER**3 / 6 / (lx * lx * 0.8 * bed_height)
        )
        result.update(
            n=n,
            bed_height=bed_height,
            bed_top=float(top.max()),
            solid_fraction=solid,
            mean_contacts=float(ncont.mean()),
            settle_steps=steps,
            settle_wall_s=settle_wall,
            particle_steps_per_s=n * steps / settle_wall,
            ke_ratio=lmp.extract_variable("ke") / ke0,
            box_xy=lx,
            ke_history=ke_hist,
            chunk=chunk,
        )
        lmp.command("write_data " + os.path.join(tmp, "bed_settled.data") + " nocoeff")
        lmp.close()

        probes = []
        for v in probe_speeds:
            for _ in range(n_probes):
                px, py = rng.uniform(0, lx, size=2)
                dxy = x[:, :2] - np.array([px, py])
                dxy -= lx * np.round(dxy / lx)
                rho2 = (dxy**2).sum(axis=1)
                near = rho2 < DIAMETER**2
                z_touch = (
                    float((x[near, 2] + np.sqrt(DIAMETER**2 - rho2[near])).max())
                    if near.any()
                    else r
                )
                pz = z_touch + 5e-9
                probes.append(
                    _probe(
                        os.path.join(tmp, "bed_settled.data"),
                        n,
                        px,
                        py,
                        pz,
                        v,
                        dt,
                        eta_n0,
                        drag,
                    )
                )
        result["probes"] = probes
    return result


def _probe(data, n, px, py, pz, v, dt, eta_n0, drag):
    """One probe sphere shot at the settled bed (state re-read from ``data``).

    The bed's tangential contact history is not carried over by write_data/read_data;
    its JKR contacts are (settled JKR contacts have positive overlap).
    """
    lmp = new_lammps()
    lmp.commands_string(
        f"""
        units si
        atom_style sphere
        atom_modify map array
        boundary p p f
        newton off
        read_data {data}
        neighbor {0.1 * DIAMETER} bin
        neigh_modify delay 0 every 1 check yes
        comm_modify vel yes
        pair_style granular
        pair_coeff * * {contact_model(eta_n0)}
        create_atoms 1 single {px} {py} {pz} units box
        set atom {n + 1} diameter {DIAMETER}
        set atom {n + 1} density {DENSITY}
        set atom {n + 1} vz {-v}
        group probe id {n + 1}
        fix nve all nve/sphere
        fix grav all gravity {GRAVITY} vector 0 0 -1
        fix floor all wall/gran granular {contact_model(eta_n0)} zplane 0.0 NULL
        timestep {dt}
        thermo 0
        compute cnum all contact/atom
        variable vz equal vz[{n + 1}]
        variable z equal z[{n + 1}]
        """
    )
    if drag:
        lmp.command(f"fix drag all viscous {3 * math.pi * AIR_VISCOSITY * DIAMETER}")
    t_c = hertz_contact_time(v)
    steps = int(round((5e-9 / v + 40 * t_c) / dt))
    lmp.command(f"run {steps}")
    nlocal = int(lmp.extract_global("nlocal"))
    cn = np.array(lmp.numpy.extract_compute("cnum", 1, 1)[:nlocal], dtype=float)
    ids = np.array(lmp.numpy.extract_atom("id")[:nlocal], dtype=int)
    contacts = float(cn[ids == n + 1][0])
    vz = lmp.extract_variable("vz")
    z = lmp.extract_variable("z")
    lmp.close()
    return dict(
        v=v,
        stuck=contacts > 0 and vz <= 0.01 * v,
        contacts=contacts,
        vz_after=vz,
        rise=z - pz,
        e_kh=kh_restitution(v),
    )


# --- driver ---

#: approach speeds of the dt scan (m/s)
SCAN_SPEEDS = (1.0, 0.3, 0.1, 0.045)
#: dt / t_c(1 m/s) used when the scan is skipped (what the scan found; LAMMPS_NOTES.md)
DEFAULT_DT_OVER_TC = 0.0158
#: bed deposition dt / t_c(1 m/s): coarse (1 % restitution only for v >= 1 m/s), since
#: the bed needs ~1e5 steps; at this dt binary collisions at 0.02-0.035 m/s still stick,
#: as with a 10x smaller dt (LAMMPS_NOTES.md)
BED_DT_OVER_TC = 0.1


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="short pass (skips N = 1e5)")
    p.add_argument(
        "--part",
        choices=["all", "calib", "scan", "box", "bed"],
        default="all",
        help="calib: only the damping calibration (always run first)",
    )
    p.add_argument("--out", default=None, help="write results as JSON here")
    args = p.parse_args(argv)
    global ETA_N0
    res = {"gamma_lammps": GAMMA_LAMMPS, "work_of_adhesion": WORK_OF_ADHESION}
    # the calibration is cheap (< 1 s) and every other part depends on it: always run
    t0 = time.perf_counter()
    ETA_N0, e = calibrate_damping()
    res["eta_n0"], res["e_at_1mps"] = ETA_N0, e
    print(
        f"calibrated eta_n0 = {ETA_N0:.4e} 1/(s m): e_eff(1 m/s) = {e:.4f} "
        f"({time.perf_counter() - t0:.1f} s)",
        flush=True,
    )
    if args.part in ("all", "scan"):
        scans = {}
        for v in SCAN_SPEEDS:
            best, rows = dt_scan(v)
            scans[v] = best
            res[f"dt_scan_v{v}"] = dict(best=best, t_c=hertz_contact_time(v), rows=rows)
            print(
                f"dt scan at v = {v} m/s (t_c = {hertz_contact_time(v):.3e} s): "
                f"largest dt/t_c within 1 % = {best}",
                flush=True,
            )
            for row in rows:
                print(
                    f"    dt/t_c={row['frac']:<5} e_coarse="
                    + ",".join(f"{e:.4f}" for e in row["e_coarse"])
                    + f" e_fine={row['e_fine']:.4f} stuck={row['stuck_coarse']}/"
                    f"{row['stuck_fine']} worst_rel={row['rel']:.4f} ok={row['ok']}",
                    flush=True,
                )
        # box dt: strictest of the speeds >= 0.1 m/s (the box's rms speed); the scan
        # just above the sticking speed is reported, not imposed (needs ~5x smaller dt)
        dt = min(
            (b or 0.002) * hertz_contact_time(v) for v, b in scans.items() if v >= 0.1
        )
        res["dt"] = dt
        res["dt_over_tc_1mps"] = dt / hertz_contact_time(1.0)
        print(
            f"chosen dt = {dt:.4e} s = {res['dt_over_tc_1mps']:.4f} t_c(1 m/s)",
            flush=True,
        )
        vc = critical_velocity(0.002)
        res["v_crit_lammps"] = vc
        print(
            f"LAMMPS JKR sticking speed (head-on): {vc:.4f} m/s "
            "(K&H hard sphere / jaxcoh: 0.134 m/s)",
            flush=True,
        )
        curve = restitution_curve(
            [0.5 * vc, 0.9 * vc, 1.1 * vc, 2 * vc, 0.134, 0.2, 0.5, 1.0, 3.0], 0.002
        )
        res["restitution_curve"] = curve
        for row in curve:
            print(
                f"    v={row['v']:.4f} e_lammps={row['e_lammps']:.4f} "
                f"stuck={row['stuck']} e_KH={row['e_kh']:.4f} "
                f"contact={row['contact_time']:.3e} s "
                f"t_c_hertz={row['t_c_hertz']:.3e} s",
                flush=True,
            )
    dt = res.get("dt", DEFAULT_DT_OVER_TC * hertz_contact_time(1.0))
    if args.part in ("all", "box"):
        sizes = [(1000, 20_000), (10_000, 2000)] + (
            [] if args.quick else [(100_000, 200)]
        )
        res["box"] = []
        for n, steps in sizes:
            out = run_box(n, dt, steps)
            res["box"].append(out)
            print(
                f"box N={n}: {out['wall_s']:.2f} s for {steps} steps, "
                f"{out['particle_steps_per_s']:.3e} particle-steps/s, "
                f"{out['sim_s_per_wall_s']:.3e} sim s / wall s "
                f"(setup {out['setup_s']:.2f} s, contacts {out['contacts_end']:.0f})",
                flush=True,
            )
    if args.part in ("all", "bed"):
        bed = settled_bed(BED_DT_OVER_TC * hertz_contact_time(1.0))
        res["bed"] = bed
        skip = ("probes", "ke_history")
        print({k: v for k, v in bed.items() if k not in skip}, flush=True)
        for pr in bed["probes"]:
            print("   probe", pr, flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(res, fh, indent=1, default=float)
    return res


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    main()

"""Reference NumPy implementation of the seed paper's algorithm, as the paper states it.

This is the *baseline* the jaxcoh benchmark compares against: Posada & Garcia's
Lagrangian hard-sphere model with Kosinski-Hoffmann cohesion, written the way the
paper's MATLAB code would be: a plain time loop, and inside it an all-pairs
``for i: for j > i`` loop that handles every collision sequentially in index order.
Nothing that the paper does pairwise is vectorised; per-particle free flight uses NumPy
array arithmetic.

Per time step (seed Sec. 3; equation numbers S1..S13 are the seed's):

1. **Free flight, BBO equation (S1), explicit central difference.**  Gravity,
   buoyancy and Stokes drag with f(Re) = 1 (docs/physics.md 2.1)::

       dv/dt = (1 - rho_f/rho_p) g + (u - v)/tau_p,   tau_p = rho_p D^2 / (18 mu)

   in leapfrog (central-difference) form, velocities living at half steps::

       v^{k+1/2} = v^{k-1/2} + dt a(v^{k-1/2}),   x^{k+1} = x^k + dt v^{k+1/2}

   The drag is evaluated at the lagged velocity, so the scheme is explicit and, as
   docs/physics.md 2.2 warns, unstable for dt > 2 tau_p.  This is deliberate: it is
   the paper's integrator.
2. **Walls** (seed Sec. 2.2): a centre closer to a wall than its radius is clamped
   back to ``wall + r`` and, if it moves into the wall, receives the hard-sphere wall
   impulse (docs/physics.md 3, limit m2 -> inf) with restitution and Coulomb
   friction; no cohesion at walls.
3. **Particle pairs** (seed Sec. 2.2-2.4): for i in index order, for j > i: overlap
   test ``|x_j - x_i| < r_i + r_j`` at the end of the step.  An overlapping pair that
   is approaching (v_n > 0) collides: the Kosinski-Hoffmann cohesive impulse J_c
   (consistent form, docs/physics.md 4.2) is computed; if ``J_c >= e m* v_n`` (K&H
   criterion, Sec. 4.1) the pair merges into one agglomerate (Sec. 6), otherwise the
   hard-sphere impulse with restitution, friction (sticking or sliding, spin
   included, Sec. 3 / 4.1) and cohesion is applied.  Velocities are updated at once,
   so later pairs in the same step see them.

Conventions are those of docs/physics.md 1: n points from particle 1 (= i) to
particle 2 (= j), G = v1 - v2, v_n = n.G > 0 on approach, J is the impulse on
particle 1.  In 2-D the particles are still spheres (mass (4/3) pi rho r^3,
I = (2/5) m r^2) moving in a plane, and the spin is a scalar (the z component).

Choices the paper leaves open (documented, not hidden):

* An overlapping pair that is already separating (v_n <= 0) is skipped: applying the
  impulse to it would pull the particles together.  Overlaps are not resolved by
  moving positions (the paper gives no rule); a merged agglomerate overlapping a wall
  is clamped the next step.
* ``n_collisions`` counts every particle-particle collision handled, merges included;
  ``n_merges`` counts the subset that agglomerated.  Wall impacts are counted
  separately (``n_wall_collisions``).
* With ``hamaker = 0`` there is no cohesion and never a merge (the criterion is
  ``J_c > 0 and J_c >= e m* v_n``).
* J_c uses v_n clamped to >= ``V_MIN`` (1e-9 m/s), see docs/physics.md 4.2.

Run ``python benchmarks/reference_seed.py --demo`` for a tiny demo, and
``python benchmarks/reference_seed.py --json [--quick]`` for the cost-per-step benchmark
against jaxcoh on the same case (``{"cases": [{"N", "seed_s_per_step",
"jaxcoh_s_per_step", "speedup"}], "exponent_seed", "exponent_jaxcoh"}``).
"""

from __future__ import annotations

import math
import time

import numpy as np

#: Hertz contact-time constant, t_c = HERTZ_TC (m*^2 / (R* E*^2 v))^(1/5), docs/physics.md
#: 4.2: 2 int_0^1 dx / sqrt(1 - x^(5/2)) (15/16)^(2/5) = 2.868266.  docs/physics.md rounds
#: it to 2.868; its worked example 10.10 (J_c = 1.41284e-16 N s) uses the full value.
HERTZ_TC = 2.868266
#: Floor on the approach speed inside J_c (J_c ~ v_n^(-1/5) diverges at 0).
V_MIN = 1e-9

__all__ = [
    "simulate_seed",
    "time_per_step",
    "cohesive_impulse",
    "pair_collision",
    "wall_collision",
    "merge_pair",
    "jittered_lattice",
]


# --------------------------------------------------------------------------------------
# small geometry helpers (2-D: spin is a scalar z component)
# --------------------------------------------------------------------------------------


def _spin_cross(w, n):
    """omega x n for a spin vector (3-D) or scalar z spin (2-D)."""
    if n.shape[0] == 2:
        return np.array([-w * n[1], w * n[0]])
    return np.cross(w, n)


def _cross(a, b):
    """a x b; in 2-D the scalar z component."""
    if a.shape[0] == 2:
        return a[0] * b[1] - a[1] * b[0]
    return np.cross(a, b)


def _sphere_mass(radius, density):
    return density * (4.0 / 3.0) * math.pi * radius**3


# --------------------------------------------------------------------------------------
# collision laws (one pair at a time)
# --------------------------------------------------------------------------------------


def cohesive_impulse(v_n, m_eff, r_eff, e_eff, hamaker, contact_distance):
    """Kosinski-Hoffmann cohesive impulse, consistent form (docs/physics.md 4.2).

    J_c = F_vdW t_c with F_vdW = A R*/(6 D_c^2) and
    t_c = 2.868 (m*^2/(R* E*^2 v_n))^(1/5); written with separate fractional powers so
    that nothing underflows for micron particles.

    Args:
      v_n: approach speed (m/s), clamped to >= V_MIN.
      m_eff: reduced mass m* (kg).
      r_eff: reduced radius R* (m).
      e_eff: effective modulus E* (Pa), Hertz convention.
      hamaker: Hamaker constant A (J).
      contact_distance: D_c (m).

    Returns:
      J_c in N s (magnitude; attractive).
    """
    if hamaker == 0.0:
        return 0.0
    v = max(v_n, V_MIN)
    f_vdw = hamaker * r_eff / (6.0 * contact_distance**2)
    t_c = HERTZ_TC * m_eff**0.4 * r_eff**-0.2 * e_eff**-0.4 * v**-0.2
    return f_vdw * t_c


def _friction_impulse(g_c, n, v_n, m_eff, load, f, e):
    """Tangential impulse on particle 1 (sticking or sliding), docs/physics.md 3 / 4.1.

    ``load`` is the Coulomb load P = (1+e) m* v_n + J_c.
    """
    g_ct = g_c - np.dot(n, g_c) * n
    g_ct_norm = math.sqrt(np.dot(g_ct, g_ct))
    if g_ct_norm == 0.0:
        return np.zeros_like(n), False
    t = g_ct / g_ct_norm
    stick_impulse = (2.0 / 7.0) * m_eff * g_ct_norm
    if stick_impulse <= f * load:
        return -stick_impulse * t, True
    return -f * load * t, False


def wall_collision(v, w, r, m, n, e, f):
    """Hard-sphere impulse of a sphere on a wall (docs/physics.md 3, m2 -> inf).

    Args:
      v: velocity (d,), w: spin ((3,) or scalar in 2-D), r: radius, m: mass,
      n: unit vector from the centre towards the wall, e: restitution, f: friction.

    Returns:
      (v_new, w_new, sticking) -- no cohesion at walls (seed).
    """
    v_n = float(np.dot(n, v))
    g_c = v + r * _spin_cross(w, n)
    j = -(1.0 + e) * m * v_n * n
    j_t, stick = _friction_impulse(g_c, n, v_n, m, (1.0 + e) * m * v_n, f, e)
    j = j + j_t
    inertia = 0.4 * m * r * r
    return v + j / m, w + (r / inertia) * _cross(n, j), stick


def pair_collision(v1, v2, w1, w2, r1, r2, m1, m2, n, e, f, j_c):
    """Hard-sphere impulse with restitution, friction and cohesion (docs/physics.md 3, 4.1).

    J = (J_c - (1+e) m* v_n) n + J_t, J on particle 1, -J on particle 2; the Coulomb
    bound uses the load P = (1+e) m* v_n + J_c (the seed's S4-S7 convention).

    Returns:
      (v1, v2, w1, w2, sticking)
    """
    m_eff = m1 * m2 / (m1 + m2)
    g = v1 - v2
    v_n = float(np.dot(n, g))
    g_c = g + r1 * _spin_cross(w1, n) + r2 * _spin_cross(w2, n)
    load = (1.0 + e) * m_eff * v_n + j_c
    j_t, stick = _friction_impulse(g_c, n, v_n, m_eff, load, f, e)
    j = (j_c - (1.0 + e) * m_eff * v_n) * n + j_t
    i1 = 0.4 * m1 * r1 * r1
    i2 = 0.4 * m2 * r2 * r2
    nxj = _cross(n, j)
    return (
        v1 + j / m1,
        v2 - j / m2,
        w1 + (r1 / i1) * nxj,
        w2 + (r2 / i2) * nxj,
        stick,
    )


def merge_pair(x1, x2, v1, v2, w1, w2, r1, r2, m1, m2):
    """Merge two particles into a compact agglomerate (docs/physics.md 6, seed S13).

    Mass sum, momentum conserved, centre of mass, volume-conserving diameter, angular
    momentum about the new centre conserved.

    Returns:
      (x, v, w, r, m)
    """
    m = m1 + m2
    x = (m1 * x1 + m2 * x2) / m
    v = (m1 * v1 + m2 * v2) / m
    r = (r1**3 + r2**3) ** (1.0 / 3.0)
    ang = (
        0.4 * m1 * r1 * r1 * w1
        + 0.4 * m2 * r2 * r2 * w2
        + m1 * _cross(x1 - x, v1 - v)
        + m2 * _cross(x2 - x, v2 - v)
    )
    w = ang / (0.4 * m * r * r)
    return x, v, w, r, m


# --------------------------------------------------------------------------------------
# the simulation
# --------------------------------------------------------------------------------------


def _box_bounds(box, dim):
    b = np.asarray(box, dtype=float)
    if b.shape == (dim,):
        return np.zeros(dim), b
    if b.shape == (2, dim):
        return b[0].copy(), b[1].copy()
    raise ValueError(f"box must have shape ({dim},) or (2, {dim}), got {b.shape}")


def simulate_seed(
    position,
    velocity,
    radius,
    density,
    *,
    box,
    dt,
    n_steps,
    e=0.9,
    f=0.3,
    hamaker=1.5e-19,
    contact_distance=0.4e-9,
    youngs_modulus=230e9,
    poisson=0.27,
    fluid_viscosity=1.81e-5,
    fluid_density=1.2,
    gravity=None,
    fluid_velocity=None,
    spin=None,
    record_every=None,
):
    """Run the paper's algorithm (all pairs, sequential, overlap detection) for n_steps.

    Args:
      position: (N, d) initial centres (m), d = 2 or 3.
      velocity: (N, d) initial velocities (m/s).
      radius: (N,) radii (m).
      density: particle density (kg/m^3), scalar or (N,).
      box: wall positions: (d,) lengths (box [0, L]^d) or (2, d) lower/upper corners
      (m).
      dt: time step (s).
      n_steps: number of steps.
      e: restitution coefficient (particle-particle and wall).
      f: Coulomb friction coefficient.
      hamaker: Hamaker constant A (J); 0 switches cohesion (and merging) off.
      contact_distance: D_c (m).
      youngs_modulus: E (Pa); E* = E / (2 (1 - nu^2)) for identical material.
      poisson: Poisson ratio nu.
      fluid_viscosity: mu (Pa s).
      fluid_density: rho_f (kg/m^3), enters as buoyancy (1 - rho_f/rho_p) g.
      gravity: (d,) gravity vector (m/s^2); default (0, -9.81[, 0]) (y up).
      fluid_velocity: (d,) uniform air velocity (m/s); default 0.
      spin: optional initial angular velocity, (N, 3) in 3-D or (N,) in 2-D (rad/s).
      record_every: if given, also return positions every that many steps.

    Returns:
      dict with ``position`` (N, d), ``velocity`` (N, d), ``alive`` (N,) bool,
      ``radius`` (N,), ``n_collisions`` (int, particle-particle, merges included),
      ``n_merges`` (int), plus ``spin``, ``mass``, ``n_primary``, ``n_wall_collisions``,
      ``time`` and, with ``record_every``, ``trajectory`` (n_frames, N, d).  Dead
      (absorbed) slots keep their last values with ``alive`` False; absorbed particle j
      goes into the lower-index particle i.
    """
    x = np.array(position, dtype=float)
    v = np.array(velocity, dtype=float)
    n_part, dim = x.shape
    if dim not in (2, 3):
        raise ValueError(f"dimension must be 2 or 3, got {dim}")
    r = np.array(radius, dtype=float).reshape(n_part)
    rho = np.broadcast_to(np.asarray(density, dtype=float), (n_part,)).copy()
    m = _sphere_mass(r, rho)
    if spin is None:
        w = np.zeros((n_part, 3)) if dim == 3 else np.zeros(n_part)
    else:
        w = np.array(spin, dtype=float).copy()
    g = np.zeros(dim) if gravity is None else np.asarray(gravity, dtype=float)
    if gravity is None:
        g[1] = -9.81
    u = (
        np.zeros(dim)
        if fluid_velocity is None
        else np.asarray(fluid_velocity, dtype=float)
    )
    lo, hi = _box_bounds(box, dim)
    e_star = youngs_modulus / (2.0 * (1.0 - poisson**2))
    alive = np.ones(n_part, dtype=bool)
    n_primary = np.ones(n_part, dtype=int)
    n_coll = n_merge = n_wall = 0
    frames = []

    for step in range(n_steps):
        # 1. free flight: BBO (gravity + buoyancy + Stokes drag), explicit central
        # difference
        tau = rho * (2.0 * r) ** 2 / (18.0 * fluid_viscosity)
        acc = (1.0 - fluid_density / rho)[:, None] * g + (u - v) / tau[:, None]
        acc[~alive] = 0.0
        v = v + dt * acc
        x = x + dt * v * alive[:, None]

        # 2. walls: clamp the position onto the wall, hard-sphere wall impulse, no
        # cohesion
        for i in range(n_part):
            if not alive[i]:
                continue
            for k in range(dim):
                for side, wall in ((-1.0, lo[k]), (1.0, hi[k])):
                    if (side < 0 and x[i, k] - r[i] < wall) or (
                        side > 0 and x[i, k] + r[i] > wall
                    ):
                        x[i, k] = wall - side * r[i]
                        n = np.zeros(dim)
                        n[k] = side  # from the centre towards the wall
                        if np.dot(n, v[i]) > 0.0:
                            v[i], w[i], _ = wall_collision(
                                v[i], w[i], r[i], m[i], n, e, f
                            )
                            n_wall += 1

        # 3. particle pairs: every particle against every other, in index order
        for i in range(n_part):
            if not alive[i]:
                continue
            for j in range(i + 1, n_part):
                if not alive[j]:
                    continue
                dx = x[j] - x[i]
                dist2 = float(np.dot(dx, dx))
                contact = r[i] + r[j]
                if dist2 >= contact * contact or dist2 == 0.0:
                    continue
                n = dx / math.sqrt(dist2)
                v_n = float(np.dot(n, v[i] - v[j]))
                if v_n <= 0.0:
                    continue  # overlapping but already separating
                n_coll += 1
                m_eff = m[i] * m[j] / (m[i] + m[j])
                r_eff = r[i] * r[j] / (r[i] + r[j])
                j_c = cohesive_impulse(
                    v_n, m_eff, r_eff, e_star, hamaker, contact_distance
                )
                if j_c > 0.0 and j_c >= e * m_eff * v_n:
                    x[i], v[i], w[i], r[i], m[i] = merge_pair(
                        x[i], x[j], v[i], v[j], w[i], w[j], r[i], r[j], m[i], m[j]
                    )
                    rho[i] = m[i] / ((4.0 / 3.0) * math.pi * r[i] ** 3)
                    n_primary[i] += n_primary[j]
                    n_primary[j] = 0
                    alive[j] = False
                    m[j] = 0.0
                    n_merge += 1
                else:
                    v[i], v[j], w[i], w[j], _ = pair_collision(
                        v[i], v[j], w[i], w[j], r[i], r[j], m[i], m[j], n, e, f, j_c
                    )

        if record_every and (step + 1) % record_every == 0:
            frames.append(x.copy())

    out = {
        "position": x,
        "velocity": v,
        "alive": alive,
        "radius": r,
        "n_collisions": n_coll,
        "n_merges": n_merge,
        "spin": w,
        "mass": m,
        "n_primary": n_primary,
        "n_wall_collisions": n_wall,
        "time": n_steps * dt,
    }
    if record_every:
        out["trajectory"] = np.array(frames)
    return out


# --------------------------------------------------------------------------------------
# benchmark helpers
# --------------------------------------------------------------------------------------


def jittered_lattice(n, dim, diameter, volume_fraction, rng):
    """N non-overlapping spheres in a cube (square) at the given volume (area) fraction
    (:func:`benchmarks.common.jittered_lattice` in the box that fraction gives).

    Returns:
      (positions (n, d), box length L)
    """
    from benchmarks import common

    box = common.box_side(dim, n, volume_fraction, diameter)
    return common.jittered_lattice(n, dim, diameter, box, rng), box


def time_per_step(
    N,
    *,
    dim=3,
    n_steps=2,
    diameter=1e-6,
    density=4230.0,
    volume_fraction=0.05,
    speed=0.05,
    dt=None,
    seed=0,
    **kwargs,
):
    """Wall-clock seconds per step of ``simulate_seed`` for N particles.

    Random non-overlapping start (jittered lattice at ``volume_fraction``) with Gaussian
    velocities of rms ``speed`` per component, TiO2 defaults.  ``dt`` defaults to 0.2
    tau_p (stable for the explicit drag update).  Extra keyword arguments go to
    ``simulate_seed``.

    Returns:
      float, seconds per step (mean over ``n_steps``).
    """
    rng = np.random.default_rng(seed)
    pos, box = jittered_lattice(N, dim, diameter, volume_fraction, rng)
    vel = rng.normal(0.0, speed, size=(N, dim))
    rad = np.full(N, 0.5 * diameter)
    if dt is None:
        dt = (
            0.2
            * density
            * diameter**2
            / (18.0 * kwargs.get("fluid_viscosity", 1.81e-5))
        )
    t0 = time.perf_counter()
    simulate_seed(
        pos, vel, rad, density, box=np.full(dim, box), dt=dt, n_steps=n_steps, **kwargs
    )
    return (time.perf_counter() - t0) / n_steps


# --------------------------------------------------------------------------------------
# demo
# --------------------------------------------------------------------------------------


def _demo():
    np.set_printoptions(precision=5, suppress=False)
    d = 1e-6
    rho = 4230.0
    m = _sphere_mass(d / 2, rho)
    e_star = 230e9 / (2.0 * (1.0 - 0.27**2))
    j_c = cohesive_impulse(0.1, m / 2, d / 4, e_star, 1.5e-19, 0.4e-9)
    print(
        "docs/physics.md 10.10 check: m =",
        f"{m:.5e}",
        "J_c(0.1 m/s) =",
        f"{j_c:.5e}",
        "(expected 2.21482e-15, 1.41284e-16)",
    )
    vw, ww, stick = wall_collision(
        np.array([1.0, -2.0, 0.0]),
        np.zeros(3),
        0.5,
        1.0,
        np.array([0.0, -1.0, 0.0]),
        0.9,
        0.3,
    )
    print(
        "docs/physics.md 10.8 wall check: v+ =",
        vw,
        "w+ =",
        ww,
        "stick =",
        stick,
        "(expected (5/7, 1.8, 0), (0, 0, -10/7), True)",
    )

    # two 1 um TiO2 particles head-on at 0.05 m/s each (v_n = 0.1 m/s) -> they merge
    tau = rho * d**2 / (18 * 1.81e-5)
    dt = 0.1 * tau
    box = np.full(3, 20e-6)
    pos = np.array([[9.0e-6, 10e-6, 10e-6], [11.0e-6, 10e-6, 10e-6]])
    vel = np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    out = simulate_seed(
        pos,
        vel,
        np.full(2, d / 2),
        rho,
        box=box,
        dt=dt,
        n_steps=200,
        gravity=np.zeros(3),
    )
    print("\nhead-on 1 um pair, v_n = 0.1 m/s (below v_crit = 0.134 m/s):")
    print(
        "  n_collisions",
        out["n_collisions"],
        "n_merges",
        out["n_merges"],
        "alive",
        out["alive"],
        "radius",
        out["radius"],
    )

    # the same at 1 m/s approach: rebound
    vel = np.array([[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0]])
    out = simulate_seed(
        pos,
        vel,
        np.full(2, d / 2),
        rho,
        box=box,
        dt=0.01 * tau,
        n_steps=10,
        gravity=np.zeros(3),
        fluid_viscosity=1e-30,
    )
    print(
        "head-on pair, v_n = 1 m/s, no drag: n_collisions",
        out["n_collisions"],
        "n_merges",
        out["n_merges"],
        "v_x",
        out["velocity"][:, 0],
    )

    # seed Hypothesis-3-like 2-D box: 10 particles of 2 cm, Stokes drag, cohesion
    rng = np.random.default_rng(1)
    pos2, _ = jittered_lattice(10, 2, 0.04, 0.05, rng)
    pos2 = pos2 * (2.0 / pos2.max()) * 0.9
    vel2 = rng.normal(0.0, 0.5, size=(10, 2))
    out = simulate_seed(
        pos2,
        vel2,
        np.full(10, 0.01),
        1.6 * 1.2,
        box=[2.0, 2.0],
        dt=1e-3,
        n_steps=2000,
        fluid_velocity=[0.002, 0.0],
        contact_distance=0.02e-9,
    )
    print("\n2-D box, 10 x 2 cm particles, 2 s:")
    print(
        "  n_collisions",
        out["n_collisions"],
        "n_merges",
        out["n_merges"],
        "walls",
        out["n_wall_collisions"],
        "alive",
        int(out["alive"].sum()),
    )

    for n in (50, 100, 200):
        print(f"time_per_step(N={n}, 3-D): {time_per_step(n, n_steps=2):.4f} s")


# --------------------------------------------------------------------------------------
# benchmark against jaxcoh (CLI)
# --------------------------------------------------------------------------------------


def seed_case(N, *, dim=3, diameter=1e-6, density=4230.0, volume_fraction=0.05,
              speed=0.05, seed=0, fluid_viscosity=1.81e-5):
    """The case ``time_per_step`` times: positions, velocities, radii, box, dt."""
    rng = np.random.default_rng(seed)
    pos, box = jittered_lattice(N, dim, diameter, volume_fraction, rng)
    vel = rng.normal(0.0, speed, size=(N, dim))
    rad = np.full(N, 0.5 * diameter)
    dt = 0.2 * density * diameter**2 / (18.0 * fluid_viscosity)
    return pos, vel, rad, box, dt


#: The least wall time (s) one timing of :func:`jaxcoh_time_per_step` spans.
MIN_TIMED_S = 0.25


def jaxcoh_case(N, *, dim=3, seed=0, **case_kw):
    """``(config, params, state, nbrs)`` of :func:`seed_case` for jaxcoh: Stokes drag
    (the seed's f(Re) = 1), gravity, cohesion, the benchmarks' list."""
    import jaxcoh as jc
    from benchmarks import common

    pos, vel, rad, box, dt = seed_case(N, dim=dim, seed=seed, **case_kw)
    config = jc.Config(dim=dim, box=(box,) * dim, dt=dt, capacity=N, drag="stokes")
    params = jc.Params.tio2(dim)
    state = jc.init_state(config, params, pos, rad, velocity=vel)
    return config, params, state, common.allocate(config, state)


def jaxcoh_time_per_step(N, *, dim=3, repeats=3, k=None, seed=0, **case_kw):
    """Seconds per jaxcoh step on the same particles, box and dt as ``time_per_step``.

    Stokes drag (the seed's f(Re) = 1), gravity, cohesion; a jitted ``lax.scan`` of k
    steps, median of ``repeats`` timings after compilation, each timing as many calls
    as last at least :data:`MIN_TIMED_S` together (a 30-step scan of 1e3 bodies is
    ~30 ms, where this box's noise is 2x). Returns (s/step, compile s, info: steps
    per call, calls per timing, status bits, candidate and buffer sizes of the last
    call).
    """
    from benchmarks import common

    config, params, state, nbrs = jaxcoh_case(N, dim=dim, seed=seed, **case_kw)
    k = k or int(max(4, min(100, 2e5 // N)))
    run = common.rollout_runner(config, params, state, nbrs, k)
    compile_s = common.timed(run)
    calls = max(1, math.ceil(MIN_TIMED_S / common.timed(run)))

    def timing():
        for _ in range(calls):
            out = run()
        return out

    per_step = common.median_time(timing, repeats, warmup=False) / (k * calls)
    tot = run()[2]
    # a set overflow bit means part of the work was dropped: the timing is then a
    # lower bound (simulate.run would regrow the buffers and repeat the chunk)
    info = dict(k=k, calls=calls, status=int(tot.status),
                candidates_max=int(tot.candidates), pair_capacity=config.pairs,
                neighbor_buffer=int(nbrs.idx.shape[1]),
                pair_collisions=int(tot.pair_collisions), merges=int(tot.merges))
    return per_step, compile_s, info


def _slope(ns, ts):
    """Least-squares slope of log t against log N."""
    logn = np.log(np.asarray(ns, float))
    return float(np.polyfit(logn, np.log(np.asarray(ts)), 1)[0])


def benchmark(quick=False, scaling=None, repeats=3, log=print, sizes=None,
              scaling_steps=10):
    """Cost per step of the seed loop and of jaxcoh on the same 3-D case.

    Both sides are measured directly (no extrapolation): the seed loop for 1 step at
    N >= 1000 and 2 below, jaxcoh as the median of ``repeats`` k-step scans.
    ``scaling``: extra jaxcoh-only sizes for its exponent (full mode: 1e3 .. 1e6),
    each the same ``scaling_steps`` steps from the same kind of start, so that every
    size pays the same start transient and list rebuilds (a k that fell with N, 2
    steps at 1e5, timed the first steps alone there: no rebuild yet); a size whose
    neighbour list jax-md cannot build is reported as refused, never extrapolated.
    ``sizes``: the side-by-side sizes (default: up to 2000 in quick mode, 5000 in
    full mode).
    """
    if sizes is None:
        sizes = [100, 200, 500, 1000, 2000] if quick else \
            [100, 200, 500, 1000, 2000, 5000]
    if scaling is None:
        scaling = [] if quick else [1000, 10_000, 100_000, 1_000_000]
    cases = []
    for n in sizes:
        t_jc, comp, info = jaxcoh_time_per_step(n, repeats=repeats)
        seed_steps = 2 if n < 1000 else 1
        t_seed = time_per_step(n, n_steps=seed_steps)
        cases.append(dict(N=n, seed_s_per_step=t_seed, jaxcoh_s_per_step=t_jc,
                          speedup=t_seed / t_jc, seed_steps_timed=seed_steps,
                          jaxcoh_compile_s=comp, jaxcoh=info))
        log(f"N={n}: seed {t_seed:.4g} s/step, jaxcoh {t_jc:.4g} s/step, "
            f"speed-up {t_seed / t_jc:.4g}")
    ns = [c["N"] for c in cases]
    fit = len(ns) >= 2
    out = dict(
        cases=cases,
        exponent_seed=_slope(ns, [c["seed_s_per_step"] for c in cases]) if fit
        else None,
        exponent_jaxcoh=_slope(ns, [c["jaxcoh_s_per_step"] for c in cases]) if fit
        else None,
        exponent_range=[min(ns), max(ns)] if ns else None,
        case="3-D, 1 um TiO2, 5 % volume fraction, rms 0.05 m/s, dt = 0.2 tau_p "
             "(2.6 us), Stokes drag, gravity, cohesion; seed: float64 NumPy loop; "
             "jaxcoh: JAX default float (see 'float')",
    )
    big = [c for c in cases if c["N"] >= 1000]
    if len(big) >= 2:
        nb = [c["N"] for c in big]
        out["exponent_seed_ge_1e3"] = _slope(nb, [c["seed_s_per_step"] for c in big])
        out["exponent_jaxcoh_ge_1e3"] = _slope(nb,
                                               [c["jaxcoh_s_per_step"] for c in big])
        out["exponent_range_ge_1e3"] = [min(nb), max(nb)]
    if scaling:
        import jaxcoh as jc

        rows, refused = [], []
        for n in scaling:
            try:
                t_jc, comp, info = jaxcoh_time_per_step(n, repeats=repeats,
                                                        k=scaling_steps)
            except jc.ConfigError as err:  # a list jax-md cannot build (int32 indices)
                refused.append(dict(N=n, error=str(err)))
                log(f"jaxcoh scaling N={n}: refused: {err}")
                continue
            rows.append(dict(N=n, jaxcoh_s_per_step=t_jc, jaxcoh_compile_s=comp,
                             jaxcoh=info))
            log(f"jaxcoh scaling N={n}: {t_jc:.4g} s/step {info}")
        out["jaxcoh_scaling"] = rows
        out["jaxcoh_scaling_refused"] = refused
        out["scaling_steps"] = scaling_steps
        ns, ts = [r["N"] for r in rows], [r["jaxcoh_s_per_step"] for r in rows]
        if len(rows) >= 2:
            out["exponent_jaxcoh_scaling"] = _slope(ns, ts)
            # each pair of neighbouring sizes: the local slope the target bounds
            out["local_slopes"] = [
                dict(N=[ns[k], ns[k + 1]], slope=_slope(ns[k:k + 2], ts[k:k + 2]))
                for k in range(len(ns) - 1)]
        out["scaling_range"] = [min(scaling), max(scaling)]
    return out


def main(argv=None):
    import argparse
    import json
    import os
    import sys

    p = argparse.ArgumentParser(description="seed algorithm vs jaxcoh: cost per step")
    p.add_argument("--quick", action="store_true", help="N <= 2000 (< 2 min)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--demo", action="store_true", help="the small physics demo")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--sizes", default=None,
                   help="comma list of N for the side-by-side cases")
    p.add_argument("--scaling", default=None,
                   help="comma list of N for jaxcoh-only scaling ('' for none)")
    p.add_argument("--scaling-steps", type=int, default=10,
                   help="steps per timed call at every scaling size")
    args = p.parse_args(argv)
    if args.demo:
        _demo()
        return None
    import jax

    def log(msg):
        print(msg, file=sys.stderr if args.json else sys.stdout, flush=True)

    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from benchmarks import throughput as tp  # the persistent compile cache, machine

    def ints(text):
        return [int(float(x)) for x in text.split(",") if x.strip()]

    sizes = ints(args.sizes) if args.sizes is not None else None
    scaling = ints(args.scaling) if args.scaling is not None else None
    t0 = time.perf_counter()
    out = benchmark(quick=args.quick, repeats=args.repeats, log=log, sizes=sizes,
                    scaling=scaling, scaling_steps=args.scaling_steps)
    out["machine"] = tp.machine_info()
    out["float"] = "float64" if jax.config.jax_enable_x64 else "float32"
    out["quick"] = args.quick
    out["wall_s"] = time.perf_counter() - t0
    if args.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    import os
    import sys

    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    main()

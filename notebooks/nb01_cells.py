# Cells of notebooks/01_paper_hypotheses.ipynb (written by notebooks/build.py).
# "## " starts a markdown cell, everything else is code; cells are split on "# %%".
CELLS = r'''
# %% md
# 01 — The seed paper's three hypotheses and seven figures

Posada & García (the seed paper, `shared/seed/`) validate their Lagrangian model with three
hypotheses and Figs. 1–7. Each figure is reproduced here twice, side by side:

* **paper settings**: the paper's time steps (0.1 s; 0.5 s for hypothesis 3), its contact
  distance D_c = 0.02 nm (`jc.Params.seed`), its cohesive impulse as printed
  (`cohesion="seed_literal"`, eq. 10) and its agglomeration test stacked on top
  (`criterion="zhou_li"`, β > 1, eq. 12), Stokes drag;
* **converged settings**: a time step small enough that the results stop changing (the
  convergence is shown below) and the physical D_c = 0.4 nm (docs/physics.md 4.3), same model
  switches otherwise, so that only dt and D_c differ.

All three hypotheses share one compiled step program per time step (a 2 m × 2 m box with
10 particle slots; hypothesis 1 uses 3 of them), so the notebook compiles once per dt.
`JAXCOH_NOTEBOOK_QUICK=1` shrinks it to a smoke test (two time steps, short runs); the stored
outputs come from a full run. `VALIDATION.md` collects the claims and the numbers.

# %%
from _setup import QUICK, T0, jax, np, plt   # quick switch, float64, compile cache, figures
import time
import jaxcoh as jc
from jaxcoh import scenarios, simulate

G = 9.81
E_REST = 0.9
DT_PAPER = 0.1                        # hypotheses 1 and 2
DT_PAPER_H3 = 0.1 if QUICK else 0.5   # hypothesis 3 ("a 0.5 time step")
DT_FINE = 0.05 if QUICK else 1e-3     # converged (see the convergence section)
DT_SCAN = [0.1, 0.05] if QUICK else [0.5, 0.1, 0.03, 0.01, 3e-3, 1e-3]
T_H1, T_H2, T_H3 = (1.0, 1.0, 0.5) if QUICK else (3.0, 5.0, 2.0)
DC_PAPER, DC_PHYS = 0.02e-9, 0.4e-9
CAP = 10

# One Config family for everything: the hypothesis 2 case (Stokes drag, seed-literal J_c,
# Zhou-Li beta), 10 slots, a neighbour cutoff covering the whole box (no regrowth).
BASE = scenarios.make_config(scenarios.load_case("hypothesis2"), n_particles=CAP)
# 16 wall-only rounds: at the paper's dt = 0.5 s a sphere bouncing on the floor makes
# up to a dozen impacts in one step (each resolved at its time of impact; the rounds
# stop as soon as one finds nothing, so they cost nothing at small dt). With the
# default 2, the step's last round makes the remaining slow impacts plastic.
BASE = BASE.replace(capacity=CAP, cutoff=3.0, wall_rounds=16)
print(BASE)
_RUNNERS = {}

def record_every(dt):
    return max(1, int(round(0.01 / dt)))

def runner(dt):
    if dt not in _RUNNERS:
        rec = record_every(dt)
        _RUNNERS[dt] = simulate.Runner(BASE.replace(dt=dt), chunk_steps=10 * rec,
                                       record_every=rec)
    return _RUNNERS[dt]

def params(dc=DC_PAPER, **kw):
    kw.setdefault("fluid_velocity", [0.002, 0.0])
    return jc.Params.seed(2, contact_distance=dc, **kw)

def simulate_case(pos, radius, vel, dt, T, p, seed=0):
    """Run particles (pos, radius, vel) for T seconds at time step dt; frames cut at T."""
    r = runner(dt)
    state = jc.init_state(r.config, p, np.asarray(pos, float), np.asarray(radius, float),
                          velocity=np.asarray(vel, float), seed=seed)
    n = int(np.ceil(T / dt - 1e-9))
    res = simulate.run(r.config, p, state, n_steps=n, runner=r,
                       chunk_steps=r.chunk_steps, record_every=r.record_every)
    f = {k: np.asarray(v) for k, v in res.frames.items()}
    # prepend the initial frame
    f0 = dict(time=np.array([0.0]), position=np.asarray(state.position)[None],
              velocity=np.asarray(state.velocity)[None],
              radius=np.asarray(state.radius)[None], alive=np.asarray(state.alive)[None],
              n_primary=np.asarray(state.n_primary)[None], collisions=np.array([0]),
              wall_collisions=np.array([0]), pair_resting=np.array([0]),
              wall_resting=np.array([0]), merges=np.array([0]),
              cohesive_impulse=np.zeros((1, CAP)))
    keep = f["time"] <= T + 1e-9
    return {k: np.concatenate([f0[k], f[k][keep]]) for k in f0}

# %% md
## Hypothesis 1 — "the model identifies the forces that act on the particles" (Fig. 1)

One particle falls from 1.8, 1.4 and 1.0 m in a 2 × 2 m box for 3 s (three drops side by
side in one run, far apart). The paper's density ratio "ρ_p = 1.6 ρ_g" is read literally
(ρ_p = 1.6 × 1.2 = 1.92 kg/m³: a 2 cm ball barely denser than air, so buoyancy and Stokes
drag matter), and also as the engine's built-in case does (rutile TiO2, 4230 kg/m³, drag
negligible: τ_p ≈ 5000 s), which is compared with the closed form of docs/physics.md 10.4:
bounce heights h_n = e^{2n} h_0, first impact at t_0 = √(2h_0/g), rest at
T_∞ = t_0 (1+e)/(1−e) ≈ 8.6–11.5 s.

# %%
H0 = np.array([1.8, 1.4, 1.0])
R1 = 0.01
POS1 = np.stack([[0.5, 1.0, 1.5], H0], axis=1)
V1 = np.zeros((3, 2))
RHO_LIT = 1.6 * 1.2

def h1(dt, rho):
    return simulate_case(POS1, R1, V1, dt, T_H1, params(particle_density=rho,
                                                           fluid_velocity=[0.0, 0.0]))

h1_runs = {
    ("paper", "1.6 rho_f"): h1(DT_PAPER, RHO_LIT),
    ("converged", "1.6 rho_f"): h1(DT_FINE, RHO_LIT),
    ("paper", "TiO2"): h1(DT_PAPER, 4230.0),
    ("converged", "TiO2"): h1(DT_FINE, 4230.0),
}

def bounce_closed_form(h0, t, e=E_REST, r=R1):
    """Height of the centre, drag-free bounce (floor contact at y = r)."""
    h = h0 - r
    t0 = np.sqrt(2 * h / G)
    y = np.empty_like(t)
    v = np.sqrt(2 * G * h)
    start, vk = t0, e * v
    y[:] = h0 - 0.5 * G * t**2
    while start < t[-1] and vk > 1e-6:
        flight = 2 * vk / G
        m = (t >= start) & (t < start + flight)
        s = t[m] - start
        y[m] = r + vk * s - 0.5 * G * s**2
        start, vk = start + flight, e * vk
    y[t >= start] = np.where(t[t >= start] >= t0, r, y[t >= start])
    return y

fig, axes = plt.subplots(1, 4, figsize=(15, 3.4), sharey=True)
for ax, (key, f) in zip(axes, h1_runs.items()):
    t = f["time"]
    for k in range(3):
        ax.plot(t, f["position"][:, k, 1], label=f"H0 = {H0[k]} m")
        if key[1] == "TiO2":
            tt = np.linspace(0, T_H1, 600)
            ax.plot(tt, bounce_closed_form(H0[k], tt), "k:", lw=0.8)
    ax.set_title(f"{key[0]} (dt = {DT_PAPER if key[0] == 'paper' else DT_FINE} s), "
                 f"rho_p = {key[1]}")
    ax.set_xlabel("t (s)")
axes[0].set_ylabel("height y (m)"); axes[0].legend(fontsize=7)
fig.suptitle("Fig. 1: height of one particle dropped from three heights "
             "(dotted: drag-free closed form, docs/physics.md 10.4)")
plt.show()

def rest_time(f, k, v_tol=0.05, y_tol=2e-3):
    """First time after which particle k stays on the floor and slower than v_tol."""
    y = f["position"][:, k, 1] - f["radius"][:, k]
    sp = np.linalg.norm(f["velocity"][:, k], axis=1)
    moving = (y > y_tol) | (sp > v_tol)
    if moving[-1]:
        return np.inf
    idx = np.nonzero(moving)[0]
    return f["time"][idx[-1] + 1] if len(idx) else 0.0

def apexes(f, k):
    y = f["position"][:, k, 1]
    i = np.nonzero((y[1:-1] > y[:-2]) & (y[1:-1] >= y[2:]) & (y[1:-1] > R1 + 1e-3))[0] + 1
    return y[i]

H1_SUMMARY = {}
for key, f in h1_runs.items():
    H1_SUMMARY[key] = dict(
        rest=[rest_time(f, k) for k in range(3)],
        impacts=[int(np.sum(np.diff(np.sign(f["velocity"][:, k, 1])) > 0)) for k in range(3)],
        apex=[apexes(f, k)[:3].round(3).tolist() for k in range(3)])
    print(key, H1_SUMMARY[key])
print("closed form (TiO2, no drag): h1..h3 =",
      [(h * E_REST ** (2 * np.arange(1, 4))).round(3).tolist() for h in H0 - R1],
      "+ r; T_inf =", ((np.sqrt(2 * (H0 - R1) / G)) * (1 + E_REST) / (1 - E_REST)).round(2))

# %% md
## Hypothesis 2 — "the particle-wall collisions affect the trajectory" (Figs. 2–4)

Ten particles at random positions, diameters 0.02, 0.03 and 0.04 m, an air current of
0.002 m/s along x, rutile TiO2 (the paper gives no density for this test). Random initial
velocities of 1 m/s rms make the particles reach the side walls within the run (the paper
shows lateral wall hits but does not say what drives them; an air current of 2 mm/s moves a
2 cm TiO2 ball by nothing measurable: τ_p ≈ 5000 s).

# %%
rng = np.random.default_rng(2)
D2 = np.array([0.04, 0.03, 0.02] * 3 + [0.04])
R2 = D2 / 2
POS2 = []
while len(POS2) < len(R2):
    r = R2[len(POS2)]
    p = np.array([rng.uniform(0.1, 1.9), rng.uniform(0.6, 1.9)])
    if all(np.linalg.norm(p - q) > r + s + 0.05 for q, s in zip(POS2, R2)):
        POS2.append(p)
POS2 = np.array(POS2)
V2 = rng.normal(0.0, 1.0, size=(len(R2), 2))

h2_runs = {"paper": simulate_case(POS2, R2, V2, DT_PAPER, T_H2, params(DC_PAPER)),
           "converged": simulate_case(POS2, R2, V2, DT_FINE, T_H2, params(DC_PHYS))}

def lateral_hits(f, k, box=2.0):
    """(vx before, vx after) at every sign change of vx next to a side wall."""
    vx, x, r = f["velocity"][:, k, 0], f["position"][:, k, 0], f["radius"][:, k]
    out = []
    for i in np.nonzero(np.sign(vx[1:]) != np.sign(vx[:-1]))[0]:
        near = min(x[i + 1] - r[i + 1], box - x[i + 1] - r[i + 1]) < 0.05 + abs(vx[i]) * (
            f["time"][i + 1] - f["time"][i])
        if near and abs(vx[i]) > 1e-3:
            out.append((vx[i], vx[i + 1]))
    return out

fig, axes = plt.subplots(3, 2, figsize=(10, 13))
H2_SUMMARY = {}
for col, (name, f) in enumerate(h2_runs.items()):
    alive = f["alive"][-1]
    for row, d in enumerate([0.04, 0.03, 0.02]):
        ax = axes[row, col]
        for k in np.nonzero(np.isclose(D2, d))[0]:
            ax.plot(f["position"][:, k, 0], f["position"][:, k, 1], lw=0.8)
            ax.plot(*f["position"][0, k], "o", ms=3)
        ax.set_xlim(0, 2); ax.set_ylim(0, 2); ax.set_aspect("equal")
        ax.set_title(f"Fig. {2 + row}: d = {d} m, {name} "
                     f"(dt = {DT_PAPER if name == 'paper' else DT_FINE} s)")
    hits = [h for k in range(len(R2)) for h in lateral_hits(f, k)]
    rest = {d: [rest_time(f, k) for k in np.nonzero(np.isclose(D2, d))[0]]
            for d in (0.04, 0.03, 0.02)}
    H2_SUMMARY[name] = dict(
        lateral_hits=len(hits),
        reversed=int(sum(np.sign(a) != np.sign(b) for a, b in hits)),
        wall_collisions=int(f["wall_collisions"][-1]),
        pair_collisions=int(f["collisions"][-1]), merges=int(f["merges"][-1]),
        rest_by_d={d: np.round(v, 2).tolist() for d, v in rest.items()},
        final_speed_by_d={d: float(np.mean(np.linalg.norm(
            f["velocity"][-1, np.isclose(D2, d)], axis=1))) for d in (0.04, 0.03, 0.02)})
    print(name, H2_SUMMARY[name])
plt.show()

# %% md
## Hypothesis 3 — "particle-particle collisions and cohesion affect the velocity" (Figs. 5–7)

Ten particles at y/H = 0.01 (centres 2 cm above the floor: one row lying on it), diameters
0.02–0.04 m, random velocities with a mean speed of ~0.5 m/s, 2 s. Three runs: the paper's
(dt = 0.5 s, D_c = 0.02 nm), the converged dt with the paper's D_c, and the converged dt with
the physical D_c = 0.4 nm, so that the effect of each change is visible on its own.

# %%
rng = np.random.default_rng(3)
R3 = rng.choice([0.01, 0.015, 0.02], size=CAP)
gaps = rng.uniform(0.005, 0.06, size=CAP)
X3 = 0.05 + np.cumsum(2 * R3 + gaps) - R3 - gaps
X3 = X3 * (1.9 / (X3[-1] + R3[-1]))
POS3 = np.stack([X3, np.maximum(0.02, R3 + 1e-4)], axis=1)
V3 = rng.normal(0.0, 0.35, size=(CAP, 2)); V3[:, 1] = np.abs(V3[:, 1])
print("mean initial speed", np.linalg.norm(V3, axis=1).mean().round(3), "m/s")

h3_cases = {"paper (dt %.3g s, D_c 0.02 nm)" % DT_PAPER_H3: (DT_PAPER_H3, DC_PAPER),
            "dt %.3g s, D_c 0.02 nm" % DT_FINE: (DT_FINE, DC_PAPER),
            "converged (dt %.3g s, D_c 0.4 nm)" % DT_FINE: (DT_FINE, DC_PHYS)}
h3_runs = {name: simulate_case(POS3, R3, V3, dt, T_H3, params(dc))
           for name, (dt, dc) in h3_cases.items()}

def contacts_per_slot(f):
    """Pair contacts of each slot: frames in which its cumulative J_c grew."""
    return np.sum(np.diff(f["cohesive_impulse"], axis=0) != 0, axis=0)

fig, axes = plt.subplots(1, 3, figsize=(15, 3.6))
H3_SUMMARY = {}
for ax, (name, f) in zip(axes, h3_runs.items()):
    alive = f["alive"]
    vx = f["velocity"][..., 0]
    speed = np.linalg.norm(f["velocity"], axis=-1)
    nc = contacts_per_slot(f)
    hi = nc > np.median(nc) if np.any(nc > np.median(nc)) else nc >= np.median(nc)
    sel_hi = alive & hi[None, :]
    sel_lo = alive & ~hi[None, :]
    bins = np.linspace(-1.5, 1.5, 31)
    ax.hist(vx[sel_lo], bins=bins, alpha=0.6, density=True,
            label=f"fewer collisions (<= {np.median(nc):.0f} contacts)")
    ax.hist(vx[sel_hi], bins=bins, alpha=0.6, density=True, label="more collisions")
    ax.set_title("Fig. 5: " + name); ax.set_xlabel("v_x (m/s)"); ax.legend(fontsize=7)
    H3_SUMMARY[name] = dict(mean_speed=float(speed[alive].mean()),
                            std_vx=float(vx[alive].std()),
                            mean_speed_hi=float(speed[sel_hi].mean()) if sel_hi.any() else np.nan,
                            mean_speed_lo=float(speed[sel_lo].mean()) if sel_lo.any() else np.nan)
axes[0].set_ylabel("probability density")
plt.show()

fig, axes = plt.subplots(1, 3, figsize=(15, 3.4))
for ax, (name, f) in zip(axes, h3_runs.items()):
    nc = contacts_per_slot(f)
    k = int(np.argmax(nc))
    jc_k = f["cohesive_impulse"][:, k]
    # J_c acts against the separation of the pair: an attractive (negative) impulse
    ax.step(f["time"], -jc_k, where="post", label=f"slot {k}")
    first = f["time"][np.argmax(jc_k != 0)] if np.any(jc_k != 0) else np.nan
    H3_SUMMARY[name].update(slot=k, first_contact=float(first),
                            cum_cohesive_impulse=float(-jc_k[-1]))
    ax.set_title("Fig. 6: " + name); ax.set_xlabel("t (s)")
    ax.set_ylabel("cumulative cohesive impulse (N s), attractive < 0")
    ax.legend(fontsize=7)
plt.show()

fig, axes = plt.subplots(1, 3, figsize=(15, 3.4))
for ax, (name, f) in zip(axes, h3_runs.items()):
    # impacts: pair events less the resting contacts (bodies lying against each other)
    impacts = f["collisions"] - f["pair_resting"]
    ax.step(f["time"], impacts, where="post", label="particle-particle impacts")
    ax.step(f["time"], f["merges"], where="post", label="agglomerations")
    c, m = int(impacts[-1]), int(f["merges"][-1])
    H3_SUMMARY[name].update(collisions=c, merges=m, ratio=m / c if c else np.nan,
                            resting_pair_contacts=int(f["pair_resting"][-1]),
                            wall_impacts=int(f["wall_collisions"][-1]
                                             - f["wall_resting"][-1]),
                            resting_wall_contacts=int(f["wall_resting"][-1]),
                            bodies_left=int(f["alive"][-1].sum()))
    ax.set_title(f"Fig. 7: {name}\nmerges : impacts = {m} : {c}")
    ax.set_xlabel("t (s)"); ax.legend(fontsize=7)
axes[0].set_ylabel("accumulated number")
plt.show()
for name, s in H3_SUMMARY.items():
    print(name, {k: (float(f'{v:.4g}') if isinstance(v, float) else v) for k, v in s.items()})

# %% md
## Convergence in dt

The hypothesis 1 drop (TiO2 reading, 3 s) and the hypothesis 3 layer (D_c = 0.4 nm, 2 s) are
rerun at every time step of the scan. Hypothesis 1 is measured against the closed form;
hypothesis 3 against the finest dt (counts of collisions, final kinetic energy).

# %%
conv = []
for dt in DT_SCAN:
    f1 = simulate_case(POS1, R1, V1, dt, T_H1, params(particle_density=4230.0,
                                                      fluid_velocity=[0.0, 0.0]))
    t = f1["time"]
    err = max(np.max(np.abs(f1["position"][:, k, 1] - bounce_closed_form(H0[k], t)))
              for k in range(3))
    f3 = simulate_case(POS3, R3, V3, dt, T_H3, params(DC_PHYS))
    ke = 0.5 * np.sum((4 / 3) * np.pi * f3["radius"][-1] ** 3 * 4230.0 *
                      np.sum(f3["velocity"][-1] ** 2, axis=-1) * f3["alive"][-1])
    conv.append(dict(dt=dt, h1_max_err=float(err),
                     h3_collisions=int(f3["collisions"][-1] - f3["pair_resting"][-1]),
                     h3_wall=int(f3["wall_collisions"][-1] - f3["wall_resting"][-1]),
                     h3_resting_pair=int(f3["pair_resting"][-1]),
                     h3_resting_wall=int(f3["wall_resting"][-1]),
                     h3_merges=int(f3["merges"][-1]), h3_final_ke=float(ke)))
    print(conv[-1])

fig, axes = plt.subplots(1, 3, figsize=(14, 3.3))
dts = np.array([c["dt"] for c in conv])
axes[0].loglog(dts, [max(c["h1_max_err"], 1e-12) for c in conv], "o-")
axes[0].set_title("H1: max |y - closed form| (m)")
axes[1].semilogx(dts, [c["h3_collisions"] for c in conv], "o-", label="pair")
axes[1].semilogx(dts, [c["h3_wall"] for c in conv], "s-", label="wall")
axes[1].set_title("H3: impacts in 2 s (resting contacts apart)"); axes[1].legend()
axes[2].semilogx(dts, [c["h3_final_ke"] for c in conv], "o-")
axes[2].set_title("H3: final kinetic energy (J)")
for ax in axes:
    ax.set_xlabel("dt (s)"); ax.invert_xaxis()
plt.show()
print(f"notebook wall time {time.perf_counter() - T0:.0f} s")
'''

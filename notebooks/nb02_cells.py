# Cells of notebooks/02_ensembles.ipynb (written by notebooks/build.py).
CELLS = r'''
# %% md
# 02 — Ensemble sweep: agglomeration rate against the Hamaker constant and the air speed

A batch of simulations of the same micron TiO2 cloud (a reduced `demo` case: lognormal
sizes, median 4 µm, random velocity fluctuations of 0.05 m/s rms, physical D_c = 0.4 nm,
consistent J_c, K&H impulse criterion), one member per (A, U) pair, run as one vectorised
program with `jaxcoh.ensemble` (`sweep` builds the batched parameters; every member starts
from the same initial state, so differences come from the parameters only; a second seed
per pair gives the spread). Changing A or U is a parameter change: one compiled program for
the whole grid. The agglomeration rate is merges per unit time over the run.

Critical sticking speed (docs/physics.md 11): v_crit ∝ A^{5/6}, so a larger Hamaker constant
sticks faster collisions; the air current carries the cloud into the right-hand wall,
where particles pile up and meet at low speed.
`JAXCOH_NOTEBOOK_QUICK=1` shrinks the cloud, the grid and the run.

# %%
from _setup import QUICK, T0, jax, np, plt   # quick switch, float64, compile cache, figures
import time
from jaxcoh import ensemble, scenarios

N = 16 if QUICK else 40
SIDE = 120e-6 if QUICK else 200e-6
N_STEPS = 100 if QUICK else 300
HAMAKER = [0.5e-19, 4.5e-19] if QUICK else [0.5e-19, 1.5e-19, 4.5e-19]
AIR = [0.0, 0.005] if QUICK else [0.0, 0.003, 0.01]
SEEDS = [1] if QUICK else [1, 2]

case = scenarios.load_case("demo").override(
    box={"size": [SIDE, SIDE]}, particles={"n": N},
    time={"dt": 1e-4, "record_every": 10, "chunk_steps": 100})
config, p0, s0 = scenarios.build(case)
print(config.capacity, "slots; box", SIDE, "m; dt", config.dt, "s;", N_STEPS, "steps")

# %%
grid = [(a, u, seed) for a in HAMAKER for u in AIR for seed in SEEDS]
batch = ensemble.sweep(p0, hamaker=[g[0] for g in grid],
                       fluid_velocity=[[g[1], 0.0] for g in grid])
states = []
for a, u, seed in grid:
    _, _, s = scenarios.build(case.override(case={"seed": seed}))
    states.append(s)
states = ensemble.stack(states)
t = time.perf_counter()
res = ensemble.run(config, batch, states, n_steps=N_STEPS, chunk_steps=100,
                   record_every=10)
print(f"{len(grid)} members, {res.steps} steps each, {time.perf_counter() - t:.0f} s; "
      f"reallocations: {len(res.reallocations)}")

# %%
fr = res.frames
T = float(np.asarray(fr["time"])[0, -1])
merges = np.asarray(fr["merges"])[:, -1]
coll = np.asarray(fr["collisions"])[:, -1]
rate = merges / T
table = {}
for i, (a, u, seed) in enumerate(grid):
    table.setdefault((a, u), []).append((rate[i], merges[i], coll[i]))
print(f"{'A (J)':>9} {'U (m/s)':>8} {'rate (1/s)':>12} {'merges':>7} {'collisions':>10}")
for (a, u), rows in table.items():
    r = np.array(rows)
    print(f"{a:9.2e} {u:8.3f} {r[:, 0].mean():12.1f} {r[:, 1].mean():7.1f} "
          f"{r[:, 2].mean():10.1f}")

fig, axes = plt.subplots(1, 3, figsize=(15, 3.6))
R = np.array([[np.mean([x[0] for x in table[(a, u)]]) for u in AIR] for a in HAMAKER])
im = axes[0].imshow(R, origin="lower", aspect="auto", cmap="viridis")
axes[0].set_xticks(range(len(AIR)), [f"{u:g}" for u in AIR])
axes[0].set_yticks(range(len(HAMAKER)), [f"{a:.2g}" for a in HAMAKER])
axes[0].set_xlabel("air speed U (m/s)"); axes[0].set_ylabel("Hamaker constant A (J)")
fig.colorbar(im, ax=axes[0], label="agglomeration rate (merges / s)")
for j, u in enumerate(AIR):
    m = [np.mean([x[0] for x in table[(a, u)]]) for a in HAMAKER]
    s = [np.std([x[0] for x in table[(a, u)]]) for a in HAMAKER]
    axes[1].errorbar(HAMAKER, m, yerr=s, marker="o", capsize=3, label=f"U = {u:g} m/s")
axes[1].set_xscale("log"); axes[1].set_xlabel("A (J)"); axes[1].set_ylabel("merges / s")
axes[1].legend(fontsize=7); axes[1].set_title("rate vs Hamaker constant")
st = ensemble.count_statistics(fr, "n_bodies")
for i, (a, u, seed) in enumerate(grid):
    if seed == SEEDS[0]:
        axes[2].plot(np.asarray(fr["time"])[i] * 1e3, np.asarray(fr["n_bodies"])[i],
                     lw=0.8, label=f"A={a:.1g}, U={u:g}")
axes[2].set_xlabel("t (ms)"); axes[2].set_ylabel("bodies (free + agglomerates)")
axes[2].legend(fontsize=6, ncol=2)
plt.show()

sens_a = ensemble.sensitivity(np.log([g[0] for g in grid]), np.log1p(rate))
print("d ln(1 + rate) / d ln A over the batch:", round(float(sens_a["slope"]), 3),
      "+-", round(float(sens_a["stderr"]), 3) if np.isfinite(sens_a["stderr"]) else "n/a")

# %% md
## Brownian coagulation of sub-micron TiO2 in still air (docs/physics.md 14)

The built-in `brownian` case (`jaxcoh run brownian` writes the same comparison as
`coagulation.png`): 200 equal 0.5 µm spheres at volume fraction 0.2 %, no air current, no
gravity, Cunningham slip, every contact sticks. Several boxes (one seed each: placement and
noise) run side by side (`lax.map`, so each box rebuilds its neighbour list only when it
needs to), and the total count is compared with Smoluchowski: the constant kernel
N₀/(1 + K_B n₀ t/2), and his transient solution (the term R/√(π D₁₂ t), which at 0.2 %
adds ~8 % to the merges of the first halving). The Brownian-bridge contacts
(`Config.brownian_bridge`, on by default) make the stepped rate converged at this dt (a
relative Brownian step of 0.2 diameters). Quick mode: 2 boxes, a quarter of the run.

# %%
import jaxcoh as jc
from jaxcoh import coagulation
from jaxcoh.simulate import rollout

bcase = scenarios.load_case("brownian")
B_SEEDS = [1, 2] if QUICK else list(range(1, 9))
cases = [bcase.override(case={"seed": s}) for s in B_SEEDS]
built = [scenarios.build(c) for c in cases]
bcfg, bp = built[0][0], built[0][1]
bstates = jax.tree.map(lambda *x: jax.numpy.stack(x), *[b[2] for b in built])
b_steps = bcase.n_steps // 4 if QUICK else bcase.n_steps
d_b = 2 * float(built[0][2].radius[0])
# cutoff: 2 r plus twice the largest in-step reach, which the thermal slope sets here
# (allocate's default sizes it from the initial velocities only; `jaxcoh run` regrows it)
bnbrs = jc.allocate(bcfg, built[0][2], cutoff=6 * d_b)
bstep = jc.make_step(bcfg)
bobs = lambda s, t: dict(alive=s.alive, time=s.time, status=t.status)
brun = jax.jit(lambda s: jax.lax.map(lambda b: rollout(
    bstep, bp, b, bnbrs, b_steps, 20, bobs, checkpoint=False)[3], s))
bfr = jax.tree.map(np.asarray, brun(bstates))
assert int(np.bitwise_or.reduce(bfr["status"], axis=None)) == 0
t_b = np.concatenate([[0.0], bfr["time"][0]])
count = np.concatenate([[len(B_SEEDS) * int(built[0][2].n_alive)],
                        coagulation.agglomerate_count(bfr)])
vol_b = len(B_SEEDS) * float(np.prod(bcfg.box))
k_b = coagulation.brownian_kernel(bp, d_b, cunningham=bcfg.cunningham)
plain = coagulation.monodisperse_count(count[0], k_b, vol_b, t_b)
trans = coagulation.monodisperse_count_transient(bp, d_b, count[0], vol_b, t_b,
                                                 cunningham=bcfg.cunningham)
fig, ax = plt.subplots(figsize=(6, 3.6))
ax.plot(t_b * 1e3, count, "k.", ms=3, label=f"jaxcoh ({len(B_SEEDS)} boxes)")
ax.plot(t_b * 1e3, plain, "C0-", label="N0 / (1 + K_B n0 t / 2)")
ax.plot(t_b * 1e3, trans, "C1--", label="with Smoluchowski's transient")
ax.set_xlabel("t (ms)"); ax.set_ylabel("agglomerates (all boxes)"); ax.legend(fontsize=8)
ax.set_title("Brownian coagulation, 0.5 um TiO2, phi = 0.2 %")
plt.show()
print(f"K_B = {k_b:.3e} m^3/s; merges {count[0] - count[-1]} against "
      f"{count[0] - trans[-1]:.0f} (transient) and {count[0] - plain[-1]:.0f} "
      f"(constant kernel) at t = {t_b[-1] * 1e3:.0f} ms; count / transient at the end "
      f"{count[-1] / trans[-1]:.3f}")
print(f"notebook wall time {time.perf_counter() - T0:.0f} s")
'''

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

Critical sticking speed (PHYSICS.md 11): v_crit ∝ A^{5/6}, so a larger Hamaker constant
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
print(f"notebook wall time {time.perf_counter() - T0:.0f} s")
'''

# Cells of notebooks/03_calibration.ipynb (written by notebooks/build.py).
CELLS = r'''
# %% md
# 03 — Calibration of e and A/D_c² from rebound data, with the uncertainty report

Data: `calibration/data/rebound_pair.csv` (written by `calibration/make_data.py` if missing):
12 head-on impacts of two 1 µm TiO2 spheres at 0.25–2.5 m/s, rebound speed with Gaussian
noise σ = 0.01 m/s, synthetic with a known truth e = 0.83, κ = A/D_c² = 0.9375 N/m.
The model is the engine itself (`jaxcoh.calibrate.rebound_problem`: one short simulation per
impact speed, vmapped), v_n⁺ = e v_n − J_c/m*, J_c ∝ κ v_n^{−1/5} (PHYSICS.md 4, 12).

1. fit e and κ (`calibrate.fit`, Adam from a wrong start, then Levenberg–Marquardt polish),
   Gauss–Newton 95 % intervals and correlations (`calibrate.uncertainty`);
2. fit e, A and D_c: the data determine only A/D_c² (the 2 : 1 ridge in ln A : ln D_c,
   PHYSICS.md 12); the report says so instead of returning a point on the ridge.

`JAXCOH_NOTEBOOK_QUICK=1` runs fewer optimiser steps.

# %%
import os, sys, time
from pathlib import Path
QUICK = os.environ.get("JAXCOH_NOTEBOOK_QUICK", "0") == "1"
print("QUICK =", QUICK)
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_backend_optimization_level=0").strip()
import jax
jax.config.update("jax_enable_x64", True)
if os.environ.get("JAXCOH_JAX_CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.environ["JAXCOH_JAX_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
import numpy as np
import matplotlib.pyplot as plt
%matplotlib inline
plt.rcParams.update({"figure.dpi": 72, "font.size": 9})
import jaxcoh as jc
from jaxcoh import calibrate as cal
T0 = time.perf_counter()
ROOT = Path.cwd().parent if Path.cwd().name == "notebooks" else Path.cwd()
CAL = ROOT / "calibration"
DATA = CAL / "data" / "rebound_pair.csv"
if not DATA.exists():
    sys.path.insert(0, str(CAL))
    import make_data
    make_data.main()
meta, cols = cal.read_table(DATA)
print({k: v for k, v in meta.items() if k != "units"})
for k in ("impact_speed", "rebound_speed", "sigma"):
    print(f"{k:>14}:", np.round(cols[k], 4))
TRUTH = dict(restitution=0.83, cohesion_strength=1.5e-19 / 0.4e-9**2)
MAX_STEPS = 40 if QUICK else 300

# %%
case = jc.load_case(str(CAL / "cases" / "rebound.toml"))
config, start, state = jc.build(case)
print("start: e =", float(start.restitution), " kappa =",
      float(start.cohesion_strength), "N/m")
problem = cal.problem_from_table(meta, cols, config, start, state, source=str(DATA))
t = time.perf_counter()
res = cal.fit(problem, start, ["restitution", "kappa"], max_steps=MAX_STEPS,
              learning_rate=0.05, n_starts=1 if QUICK else 3, polish=5)
print(f"fit in {time.perf_counter() - t:.0f} s")
print(res.report())

# %%
u = res.uncertainty
print(f"{'':14}{'estimate':>12}{'95% low':>12}{'95% high':>12}{'truth':>10}")
for lab, est, lo, hi in zip(u.labels, u.estimate, u.lower, u.upper):
    tr = TRUTH.get(lab, np.nan)
    print(f"{lab:14}{est:12.5g}{lo:12.5g}{hi:12.5g}{tr:10.4g}")
print("correlation:\n", np.round(u.correlation, 3))

v = np.asarray(cols["impact_speed"]); y = np.asarray(cols["rebound_speed"])
fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
axes[0].errorbar(v, y, yerr=cols["sigma"], fmt="o", ms=3, label="data (σ = 0.01 m/s)")
axes[0].plot(v, np.asarray(problem.predict(res.params)), "-", label="fitted engine")
axes[0].plot(v, np.asarray(problem.predict(start)), ":", label="start")
axes[0].plot(v, 0.83 * v, "k--", lw=0.8, label="e v (no cohesion, truth e)")
axes[0].set_xscale("log"); axes[0].set_xlabel("impact speed (m/s)")
axes[0].set_ylabel("rebound speed (m/s)"); axes[0].legend(fontsize=7)
h = np.asarray(res.history)
for k in range(h.shape[0]):
    axes[1].semilogy(h[k], lw=0.8, label=f"start {k}")
axes[1].set_xlabel("Adam iteration"); axes[1].set_ylabel("loss"); axes[1].legend(fontsize=7)
plt.show()

# %% md
## e, A and D_c together: the ridge

# %%
t = time.perf_counter()
ridge = cal.fit(problem, start, ["restitution", "hamaker", "contact_distance"],
                max_steps=MAX_STEPS, learning_rate=0.05, n_starts=1, polish=5)
print(f"fit in {time.perf_counter() - t:.0f} s")
print(ridge.report())
print(f"notebook wall time {time.perf_counter() - T0:.0f} s")
'''

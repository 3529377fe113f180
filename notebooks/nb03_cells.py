# Cells of notebooks/03_calibration.ipynb (written by notebooks/build.py).
CELLS = r'''
# %% md
# 03 — Calibration of e and κ = A/D_c² from rebound data, with the uncertainty report

Data: `calibration/data/rebound_pair.csv` (written by `calibration/make_data.py` if missing):
12 head-on impacts of two 1 µm TiO2 spheres at 0.25–2.5 m/s, rebound speed with Gaussian
noise σ = 0.01 m/s, synthetic with a known truth e = 0.83, κ = A/D_c² = 1.5e-19 J / (0.4 nm)²
= 0.9375 N/m. The model is the engine itself (`jaxcoh.calibrate.rebound_problem`: one short
simulation per impact speed, vmapped): v_n⁺ = e v_n − J_c/m*, J_c ∝ κ v_n^{−1/5}
(docs/physics.md 4, 12).

1. fit e and κ directly (`free = ["restitution", "kappa"]`); 95 % intervals, correlations and
   the identifiability report from `calibrate.uncertainty` (Gauss–Newton at the optimum);
2. free e, A and D_c instead: the data determine only A/D_c² (the 2 : 1 ridge in
   ln A : ln D_c, docs/physics.md 12), and the report says so instead of returning a point on the
   ridge as a measurement; two fits from different D_c end at different (A, D_c) with the
   same A/D_c².

3. the same for a **JKR-shaped** curve (`calibration/data/rebound_pair_jkr.csv`), fitted
   with both cohesion laws side by side, with residual plots, and which to choose when.

**How the fit is run.** `calibrate.fit` defaults to Levenberg–Marquardt (optimistix's
`LevenbergMarquardt`: adaptive damping / trust region, lineax QR) on forward-mode
Jacobians of the weighted residuals, all starts at once (vmap). The solve, the Jacobian at
its end (the uncertainty report) and the engine's rollout inside it are one compiled
program; `converged` means the solver's Cauchy tolerances (rtol/atol) were met, and every
residual evaluation carries the engine's status (a bad model raises a typed error).
**Quick mode** (`JAXCOH_NOTEBOOK_QUICK=1`, the one `make test` runs) fits with 1 start;
**full mode** (the stored copy) uses 3 starts and also runs the optax route
(`method="adam"`, 300 iterations, then 5 LM iterations) from the same wrong start and two
random ones: both routes must end at the same optimum.

# %%
from _setup import QUICK, T0, jax, np, plt   # quick switch, float64, compile cache, figures
import sys, time
from pathlib import Path
import jax.numpy as jnp
import jaxcoh as jc
from jaxcoh import calibrate as cal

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
TRUTH = dict(restitution=0.83, cohesion_strength=1.5e-19 / 0.4e-9**2,
             hamaker=1.5e-19, contact_distance=0.4e-9)
ADAM_STEPS, ADAM_STARTS = 300, 3   # full mode only

# %%
case = jc.load_case(str(CAL / "cases" / "rebound.toml"))
config, start, state = jc.build(case)
print(f"start: e = {float(start.restitution)}, kappa = {float(start.cohesion_strength):.4g}"
      f" N/m (A = {float(start.hamaker):.3g} J, D_c = {float(start.contact_distance):.2g} m)")
problem = cal.problem_from_table(meta, cols, config, start, state, source=str(DATA))

STARTS = 1 if QUICK else 3

# %% md
## 1. e and κ = A/D_c² directly

# %%
FREE = ["restitution", "kappa"]
adam = None
if not QUICK:
    t = time.perf_counter()
    adam = cal.fit(problem, start, FREE, method="adam", max_steps=ADAM_STEPS,
                   learning_rate=0.05, n_starts=ADAM_STARTS, polish=5,
                   with_uncertainty=False)
    print(f"calibrate.fit (Adam, {ADAM_STARTS} starts x {ADAM_STEPS}, then 5 LM): "
          f"{time.perf_counter() - t:.0f} s, best loss {adam.loss:.6g}, {adam.estimate}")
t = time.perf_counter()
res = cal.fit(problem, start, FREE, n_starts=STARTS)
fitted, hist = res.params, res.history[res.best][np.isfinite(res.history[res.best])]
print(f"LM from the start: {time.perf_counter() - t:.0f} s (incl. compiling); "
      f"{res.stop_text()}")
if adam is not None:
    for lab in ("restitution", "cohesion_strength"):
        a, b = adam.estimate[lab], res.estimate[lab]
        print(f"  {lab}: Adam+LM {a:.8g}  LM {b:.8g}  (relative difference {a / b - 1:.1e})")
u = res.uncertainty   # Gauss-Newton at the optimum, from the fit's own Jacobian
print(u.report())

# %%
print(f"{'':18}{'estimate':>11}{'95% low':>11}{'95% high':>11}{'truth':>9}  truth inside")
for lab, est, lo, hi in zip(u.labels, u.estimate, u.lower, u.upper):
    tr = TRUTH[lab]
    print(f"{lab:18}{est:11.5g}{lo:11.5g}{hi:11.5g}{tr:9.4g}  {lo < tr < hi}")
inside = all(lo < TRUTH[lab] < hi for lab, lo, hi in zip(u.labels, u.lower, u.upper))
print("truth inside the 95 % intervals:", inside)
print("correlation matrix:\n", np.round(u.correlation, 3))
n, p = u.n_data, len(u.labels)
chi2 = float(np.sum(np.asarray(problem.residuals(fitted)) ** 2))
print(f"chi^2 = {chi2:.2f} for n - p = {n - p} degrees of freedom "
      f"(sigma known: the intervals use it, residual sd in sigma units "
      f"{np.sqrt(chi2 / (n - p)):.2f})")

v = np.asarray(cols["impact_speed"]); y = np.asarray(cols["rebound_speed"])
sig = np.asarray(cols["sigma"])
model = y + res.residuals * sig   # the fitted model, from the fit's residuals
fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
ax = axes[0]
ax.errorbar(v, y, yerr=sig, fmt="o", ms=3, label="data (σ = 0.01 m/s)")
ax.plot(v, model, "-", label=f"fitted engine (e = {u.estimate[0]:.4f}, "
        f"κ = {u.estimate[1]:.3f} N/m)")
ax.plot(v, TRUTH["restitution"] * v, "k--", lw=0.8, label="0.83 v (truth e, no cohesion)")
TICKS = [0.25, 0.5, 1.0, 2.5]
ax.set_xscale("log"); ax.set_yscale("log"); ax.set_xticks(TICKS, [str(t) for t in TICKS])
ax.minorticks_off()
ax.set_xlabel("impact speed (m/s)"); ax.set_ylabel("rebound speed (m/s)")
ax.legend(fontsize=7); ax.set_title("data vs fitted model")
ax = axes[1]
ax.axhline(0, color="k", lw=0.6)
ax.plot(v, (y - model) / sig, "o", ms=4)
ax.set_xscale("log"); ax.set_xticks(TICKS, [str(t) for t in TICKS]); ax.minorticks_off()
ax.set_xlabel("impact speed (m/s)"); ax.set_ylabel("(data − model) / σ"); ax.set_title(f"residuals, χ² = {chi2:.1f} (n − p = {n - p})")
ax = axes[2]
if adam is not None:
    for k, h in enumerate(adam.history):
        h = h[np.isfinite(h)]
        ax.semilogy(np.arange(len(h)), h, lw=2 if k == adam.best else 0.8,
                    label=f"calibrate.fit Adam, start {k}")
ax.semilogy(np.arange(1, len(hist) + 1), hist, "o-", ms=3, color="C3",
            label="LM (optimistix) from the start")
ax.set_xlabel("iteration"); ax.set_ylabel("loss 0.5 mean(r²)")
ax.legend(fontsize=7); ax.set_title("loss history")
fig.tight_layout()
plt.show()

# %% md
## 2. e, A and D_c freed together: the ridge

The rebound depends on A and D_c only through κ = A/D_c² (exactly: `cohesion` computes
ln κ from the ratio), so at the optimum above the information matrix for (logit e, ln A,
ln D_c) has one zero eigenvalue along d ln A : d ln D_c = 2 : 1. `calibrate.uncertainty`
reports that direction, marks A and D_c *not determined*, and gives the combination the
data do fix (A¹ D_c⁻², i.e. κ) with its interval. Two fits with all three free, started at
D_c = 0.4 nm and at D_c = 0.2 nm (A scaled to the same wrong starting κ), end on that ridge
at different points. (The correlation matrix of this report is that of a regularised
inverse, so A and D_c show the ridge as +1 between them and ~0 with e; the e–κ correlation
is the one of part 1.)

# %%
FREE3 = ["restitution", "hamaker", "contact_distance"]
u3 = None
ends = []
for dc in (0.4e-9, 0.2e-9):
    s = start.replace(contact_distance=jnp.asarray(dc, start.contact_distance.dtype),
                      hamaker=start.hamaker * (dc / start.contact_distance) ** 2)
    r3 = cal.fit(problem, s, FREE3)
    p3 = r3.params
    ends.append(p3)
    u3 = u3 or r3.uncertainty
    print(f"start D_c = {dc:.1e} m: {r3.stop_text()}, loss {r3.loss:.6g}; "
          f"e = {float(p3.restitution):.5f}, A = {float(p3.hamaker):.4g} J, "
          f"D_c = {float(p3.contact_distance):.4g} m, "
          f"A/D_c^2 = {float(p3.cohesion_strength):.5f} N/m")
print(u3.report())
kap = [d for d in u3.derived if d["name"] == "cohesion_strength"][0]
print(f"kappa from the (e, A, D_c) report: {kap['estimate']:.5f} "
      f"[{kap['lower']:.5f}, {kap['upper']:.5f}]; from the direct fit: "
      f"{u.estimate[1]:.5f} [{u.lower[1]:.5f}, {u.upper[1]:.5f}]")

fig, ax = plt.subplots(figsize=(4.8, 3.6))
dc = np.geomspace(0.1e-9, 1e-9, 50)
ax.loglog(dc * 1e9, u.estimate[1] * dc ** 2, "k-", lw=0.8, label="A = κ̂ D_c² (the ridge)")
ax.fill_between(dc * 1e9, u.lower[1] * dc ** 2, u.upper[1] * dc ** 2, color="0.85",
                label="95 % interval of κ")
for k, p3 in enumerate(ends):
    ax.loglog(float(p3.contact_distance) * 1e9, float(p3.hamaker), "o", color=f"C{k}",
              label=f"fit from D_c = {(0.4, 0.2)[k]} nm")
ax.loglog(0.4, 1.5e-19, "k*", ms=9, label="truth (A 1.5e-19 J, D_c 0.4 nm)")
ax.set_xlabel("D_c (nm)"); ax.set_ylabel("A (J)"); ax.legend(fontsize=7)
ax.set_title("e, A, D_c free: only A/D_c² is measured")
fig.tight_layout()
plt.show()

# %% md
## 3. A JKR-shaped curve, both cohesion laws

`calibration/data/rebound_pair_jkr.csv`: 12 head-on impacts of two 1 µm spheres from just
above the JKR sticking speed (0.0415 m/s at the truth) to 0.5 m/s, made with the
energy-based JKR law (`cohesion = "jkr"`, docs/physics.md 15: stick when ½ m* v² ≤ W_adh,
else v⁺ = e √(v² − v_crit²)), σ = 0.002 m/s. The same table is fitted with the JKR law and
with the linear impulse law (`"consistent"`, v⁺ = e v − J_c/m*); left the data and both
fits, right the residuals of each in units of σ.

# %%
from jaxcoh import agglomerate
DATA_J = CAL / "data" / "rebound_pair_jkr.csv"
if not DATA_J.exists():
    sys.path.insert(0, str(CAL))
    import make_data
    make_data.main(["rebound_pair_jkr.csv"])
meta_j, cols_j = cal.read_table(DATA_J)
vj, yj, sj = (np.asarray(cols_j[k]) for k in ("impact_speed", "rebound_speed", "sigma"))
m1 = jc.state.sphere_mass(0.5e-6, 4230.0)
fits = {}
for law in ("jkr", "consistent"):
    cfg_l, start_l, state_l = jc.build(case.override(model={"cohesion": law}))
    pr_l = cal.problem_from_table(meta_j, cols_j, cfg_l, start_l, state_l, str(DATA_J))
    t = time.perf_counter()
    r_l = cal.fit(pr_l, start_l, FREE, n_starts=STARTS)
    vc_l = agglomerate.critical_velocity(cfg_l, r_l.params, m1, m1, 0.5e-6, 0.5e-6)
    chi2_l = float(np.sum(r_l.residuals ** 2))
    fits[law] = (r_l, vc_l, chi2_l)
    print(f"{law:>10}: e = {r_l.estimate['restitution']:.4f}, κ = "
          f"{r_l.estimate['cohesion_strength']:.4g} N/m, v_crit = {vc_l:.4g} m/s, "
          f"χ² = {chi2_l:.1f} (n − p = {vj.size - 2}); {time.perf_counter() - t:.0f} s; "
          f"{r_l.stop_text()}")
vc_true = agglomerate.critical_velocity(jc.Config(cohesion="jkr"), jc.Params.tio2(2, restitution=0.83),
                                        m1, m1, 0.5e-6, 0.5e-6)
print(f"truth: v_crit = {vc_true:.4g} m/s (JKR law at e = 0.83, κ = 0.9375 N/m)")
fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
axes[0].errorbar(vj, yj, yerr=sj, fmt="o", ms=3, color="k", label="data (JKR-shaped)")
for (law, (r_l, vc_l, chi2_l)), col in zip(fits.items(), ("C0", "C3")):
    model_l = yj + r_l.residuals * sj
    axes[0].plot(vj, model_l, "-", color=col, label=f"{law} fit: v_crit {vc_l:.3g} m/s")
    axes[0].axvline(vc_l, color=col, ls=":", lw=0.8)
    axes[1].plot(vj, -r_l.residuals, "o-", ms=4, color=col, label=f"{law}: χ² = {chi2_l:.0f}")
axes[0].set_xscale("log"); axes[0].set_xlabel("impact speed (m/s)")
axes[0].set_ylabel("rebound speed (m/s)"); axes[0].legend(fontsize=7)
axes[0].set_title("one JKR-shaped curve, two laws")
axes[1].axhline(0, color="k", lw=0.6); axes[1].set_xscale("log")
axes[1].set_xlabel("impact speed (m/s)"); axes[1].set_ylabel("(data − model) / σ")
axes[1].legend(fontsize=7); axes[1].set_title("residuals")
fig.tight_layout()
plt.show()

# %% md
**Which law when.** Both depend on A and D_c only through κ = A/D_c² (same ridge report)
and give v_crit ∝ κ^{5/6} E*^{−1/3}. The impulse law (`"consistent"`) is the seed paper's
model: choose it to reproduce the paper, or for rebound ratios that rise gradually above
v_crit. The JKR law (`"jkr"`) is the energy balance of an elastic-adhesive contact: choose
it for measured micro-particle rebounds and for comparison with soft-sphere JKR DEM, whose
curves rise as √(v² − v_crit²) just above v_crit. Fitted to such a curve the linear law
cannot bend: its residuals form an arc and the v_crit (hence the κ) it returns is off.

# %%
print(f"notebook wall time {time.perf_counter() - T0:.0f} s")
'''

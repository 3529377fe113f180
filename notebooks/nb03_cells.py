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

**How the fit is run.** `calibrate.fit` compiles its whole optimiser (the Adam loop, all
starts, and every Levenberg–Marquardt polish step unrolled) into one XLA program around the
engine's step; on this 2-core machine under load that takes minutes. The Levenberg–Marquardt
loop below (`lm`, a few lines of numpy) instead calls the problem's compiled model and its
forward-mode Jacobian, the same two programs `calibrate.uncertainty` calls, so a fit costs
two compilations per set of free parameters and then a fraction of a second per iteration.
**Quick mode** (`JAXCOH_NOTEBOOK_QUICK=1`, the one `make test` runs) uses only that.
**Full mode** (the stored copy) also runs `calibrate.fit` (Adam, 3 starts, 300 iterations,
learning rate 0.05 decaying 100×) from the same wrong start and two random ones, and
polishes its best end with `lm`: the two routes must end at the same optimum.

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


def lm(problem, base, free, max_iter=30, mu=1e-3, rtol=1e-12):
    """Levenberg-Marquardt on the weighted residuals, in calibrate's unconstrained
    coordinates (logit e, ln kappa, ...). Returns (fitted Params, z, loss history)."""
    par = cal.Parametrization.create(free, base)

    def res(z):
        return problem.residuals(par.to_params(z, base))

    z = jnp.asarray(par.to_z(base))
    r = np.asarray(res(z))
    hist = [0.5 * np.mean(r * r)]
    for _ in range(max_iter):
        J = np.asarray(jax.jacfwd(res)(z))
        a, g = J.T @ J, J.T @ r
        while mu < 1e10:   # raise the damping until the step lowers the loss
            dz = np.linalg.solve(a + mu * np.diag(np.diag(a) + 1e-30), -g)
            r_new = np.asarray(res(z + dz))
            if 0.5 * np.mean(r_new * r_new) < hist[-1]:
                z, r, mu = z + dz, r_new, max(mu / 10, 1e-12)
                break
            mu *= 10
        hist.append(0.5 * np.mean(r * r))
        if hist[-2] - hist[-1] <= rtol * hist[-1]:
            break
    return par.to_params(z, base), np.asarray(z), np.asarray(hist)

# %% md
## 1. e and κ = A/D_c² directly

# %%
FREE = ["restitution", "kappa"]
adam = None
if not QUICK:
    t = time.perf_counter()
    adam = cal.fit(problem, start, FREE, max_steps=ADAM_STEPS, learning_rate=0.05,
                   n_starts=ADAM_STARTS, polish=0, with_uncertainty=False)
    print(f"calibrate.fit (Adam, {ADAM_STARTS} starts x {ADAM_STEPS}): "
          f"{time.perf_counter() - t:.0f} s, best loss {adam.loss:.6g}, {adam.estimate}")
    print("  final loss per start:", np.round(adam.losses, 4), "(start 0 is the case's "
          "values; the others are random around it)")
t = time.perf_counter()
fitted, z_hat, hist = lm(problem, start, FREE)
print(f"lm from the start: {len(hist) - 1} iterations, {time.perf_counter() - t:.0f} s "
      f"(incl. compiling), loss {hist[0]:.4g} -> {hist[-1]:.6g}")
if adam is not None:
    polished, _, hist_polish = lm(problem, adam.params, FREE)
    print(f"lm from Adam's best: loss {hist_polish[0]:.6g} -> {hist_polish[-1]:.6g}")
    for lab in ("restitution", "cohesion_strength"):
        a, b = float(getattr(polished, lab)), float(getattr(fitted, lab))
        print(f"  {lab}: Adam+lm {a:.8g}  lm {b:.8g}  (relative difference {a / b - 1:.1e})")
t = time.perf_counter()
u = cal.uncertainty(problem, fitted, FREE)
print(f"uncertainty: {time.perf_counter() - t:.1f} s")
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
model = np.asarray(problem.predict(fitted))
fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
ax = axes[0]
ax.errorbar(v, y, yerr=sig, fmt="o", ms=3, label="data (σ = 0.01 m/s)")
ax.plot(v, model, "-", label=f"fitted engine (e = {u.estimate[0]:.4f}, "
        f"κ = {u.estimate[1]:.3f} N/m)")
par2 = cal.Parametrization.create(FREE, start)   # (same argument types as in the fit)
ax.plot(v, np.asarray(problem.predict(par2.to_params(par2.to_z(start), start))), ":",
        label=f"start (e {float(start.restitution):.2f}, κ {float(start.cohesion_strength):.2f})")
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
    n_adam = int(np.sum(np.isfinite(adam.history[adam.best])))
    ax.semilogy(n_adam - 1 + np.arange(len(hist_polish)), hist_polish, "ks-", ms=3,
                label="lm polish of Adam's best")
ax.semilogy(np.arange(len(hist)), hist, "o-", ms=3, color="C3", label="lm from the start")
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
t = time.perf_counter()
u3 = cal.uncertainty(problem, fitted, FREE3)
print(f"uncertainty with e, A, D_c free: {time.perf_counter() - t:.0f} s")
print(u3.report())
ends = []
for dc in (0.4e-9, 0.2e-9):
    s = start.replace(contact_distance=jnp.asarray(dc, start.contact_distance.dtype),
                      hamaker=start.hamaker * (dc / start.contact_distance) ** 2)
    p3, z3, h3 = lm(problem, s, FREE3)
    ends.append(p3)
    print(f"start D_c = {dc:.1e} m: {len(h3) - 1} lm iterations, loss {h3[-1]:.6g}; "
          f"e = {float(p3.restitution):.5f}, A = {float(p3.hamaker):.4g} J, "
          f"D_c = {float(p3.contact_distance):.4g} m, "
          f"A/D_c^2 = {float(p3.cohesion_strength):.5f} N/m")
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
print(f"notebook wall time {time.perf_counter() - T0:.0f} s")
'''

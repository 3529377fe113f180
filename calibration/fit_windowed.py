"""Fit e and cohesion on a dense agglomerating run where full-horizon gradients fail.

    python calibration/fit_windowed.py          # N = 1000 (~20 min on 2 busy CPU cores)
    python calibration/fit_windowed.py --quick  # N = 256 (minutes, mostly compile)

The system: a 2-D cohesive granular gas in vacuum (10 um TiO2 spheres, area fraction
0.15, 0.03 m/s random velocities, no drag, no gravity): inelastic collisions cool it,
and collisions slower than v_crit (~0.02 m/s) stick, so agglomerates grow.

Truth: e = 0.9, kappa = A / D_c^2 = 0.9375 N/m. Data (noise-free; a synthetic
high-speed-camera record that tracks bodies): the states at the starts of ``k``
windows of ``w`` steps (one window every ``w + gap`` steps) and, at the window ends,
every body's velocity, whether its slot is alive and its number of primaries. The
same data are fitted with two losses, both from e 30 % low and kappa 30 % high
(Levenberg-Marquardt steps, identical for both):

* full horizon: one run from the first observed state through all windows, velocities
  compared at every window end; its Jacobian grows exponentially with the collisions
  per particle (chaos) and its gradient is no longer the slope of its own loss;
* windowed (multiple shooting, :func:`jaxcoh.calibrate.windowed_problem`): each window
  restarts from its observed start state, so the gradient sees the events of one
  short window only.

Both compare only *matched* bodies (``observable="velocity_matched"``, alive in model
and data with the same ``n_primary``), so a stick decision that differs between model
and data removes the two bodies from the comparison instead of comparing a merged body
with two separate ones. For reference the script also fits the windowed loss with
``observable="velocity"`` (all slots, dead slots zero).

Gradients and Jacobians are forward-mode AD (``jax.jacfwd``); the gradient of
0.5 mean(r^2) is J^T r / n. Writes ``calibration/out/windowed[_quick].json`` and
``.png`` and prints the JSON summary.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxcoh as jc  # noqa: E402
from jaxcoh import calibrate as cal  # noqa: E402
from jaxcoh import initial  # noqa: E402
from jaxcoh.simulate import rollout  # noqa: E402

DAMPING = (1e-6, 1e-3, 1e-1, 1.0)


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def gas(n: int, seed: int = 0, dt: float = 1e-4):
    d = 10e-6
    side = float(np.sqrt(n * np.pi * (d / 2) ** 2 / 0.15))
    # Agglomerates grow: a generous cutoff (6 diameters) and pair buffer.
    config = jc.Config(dim=2, box=(side, side), dt=dt, capacity=n, drag="none",
                       n_rounds=3, wall_rounds=1, cutoff=6 * d, pair_capacity=4 * n)
    params = jc.Params.tio2(2, gravity=np.zeros(2), fluid_viscosity=0.0,
                            fluid_density=0.0, restitution=0.9)
    rng = np.random.default_rng(seed)
    r = np.full(n, d / 2)
    box = np.array([side, side])
    pos = initial.place(r, box, rng, "lattice", region=(np.zeros(2), box), gap=0.0)
    vel = rng.normal(0.0, 0.03, (n, 2))
    return config, params, jc.init_state(config, params, pos, r, velocity=vel)


class Loss:
    """Residuals, loss, forward-mode Jacobian (one compile), LM steps of a Problem."""

    def __init__(self, problem, par, base):
        self.problem, self.par, self.base = problem, par, base

        def res(z):
            return problem.residuals(par.to_params(z, base))

        self.res = res
        self.jac = jax.jit(lambda z: (res(z), jax.jacfwd(res)(z)))

    def __call__(self, z):
        r = np.asarray(self.res(jnp.asarray(z)))
        return 0.5 * float(np.mean(r * r))

    def matched(self, z):
        m = self.problem.mask
        if m is None:
            return None
        return int(np.sum(np.asarray(m(self.par.to_params(jnp.asarray(z), self.base)))))

    def probe(self, z, h=(1e-3, 1e-5)):
        """Loss, AD gradient, central differences and Jacobian norm at z."""
        r, jac = (np.asarray(a) for a in self.jac(jnp.asarray(z)))
        n = r.size
        grad = jac.T @ r / n
        fd = {}
        for hh in h:
            col = []
            for k in range(z.size):
                dz = np.zeros(z.size)
                dz[k] = hh
                col.append((self(z + dz) - self(z - dz)) / (2 * hh))
            fd[f"{hh:g}"] = col
        return dict(loss=0.5 * float(np.mean(r * r)), grad=grad.tolist(), fd_slope=fd,
                    jacobian_norm=float(np.linalg.norm(jac)),
                    jacobian_norm_by_column=np.linalg.norm(jac, axis=0).tolist()), jac

    def lm(self, z, steps):
        """Levenberg-Marquardt: the best of a few dampings per step (never worse)."""
        path = [z.copy()]
        losses = [self(z)]
        accepted = 0
        for _ in range(steps):
            r, jac = (np.asarray(a) for a in self.jac(jnp.asarray(z)))
            jtj, g = jac.T @ jac, jac.T @ r
            diag = np.diag(jtj) + 1e-30
            best_z, best_l = z, losses[-1]
            for mu in DAMPING:
                try:
                    zn = z + np.linalg.solve(jtj + mu * np.diag(diag), -g)
                except np.linalg.LinAlgError:
                    continue
                ln = self(zn)
                if np.isfinite(ln) and ln < best_l:
                    best_z, best_l = zn, ln
            accepted += int(best_l < losses[-1])
            z = best_z
            path.append(z.copy())
            losses.append(best_l)
            if best_l < 1e-30:
                break
        return z, path, losses, accepted


def demo(n=1000, windows=8, window=4, gap=21, lm_steps=8, seed=0, off_e=0.7,
         off_kappa=1.3, scan=11, out=None, figure=None):
    t_start = time.perf_counter()
    timing = {}
    config, truth, state = gas(n, seed)
    nbrs = jc.allocate(config, state)
    step = jc.make_step(config)
    period = window + gap  # windows start every `period` steps

    # One run from the first state: the states at the window starts and ends. The
    # truth run makes the data; the same compiled run is the full-horizon model.
    @jax.jit
    def full_run(p):
        def one(s, _):
            s1, _, t1, _ = rollout(step, p, s, nbrs, window)
            s2, _, t2, _ = rollout(step, p, s1, nbrs, gap)
            return s2, (s, s1, t1.merges + t2.merges, t1.pair_collisions +
                        t2.pair_collisions, t1.status | t2.status)
        return jax.lax.scan(one, state, None, length=windows)[1]

    t0 = time.perf_counter()
    starts, ends, merges, colls, status = full_run(truth)
    cal._check_status(status, "true run")
    timing["true_run_with_compile_s"] = time.perf_counter() - t0
    log(f"true run: {int(np.sum(colls))} collisions, {int(np.sum(merges))} merges "
        f"({timing['true_run_with_compile_s']:.0f} s)")
    v_obs = jnp.where(ends.alive[..., None], ends.velocity, 0.0)
    kappa_true, e_true = float(truth.cohesion_strength), float(truth.restitution)
    par = cal.Parametrization.create(["e", "kappa"], truth)
    z_true = np.asarray(par.to_z(truth))
    start = truth.replace(restitution=jnp.asarray(off_e * e_true),
                          hamaker=off_kappa * truth.hamaker)
    z0 = np.asarray(par.to_z(start))

    # Windowed problem (multiple shooting), matched bodies only.
    t0 = time.perf_counter()
    win = cal.windowed_problem(config, truth, starts, window, ends, "velocity_matched",
                               nbrs=nbrs)
    # The same windows, all slots compared (dead slots zero): for reference.
    plain = cal.windowed_problem(config, truth, starts, window,
                                 v_obs.reshape(windows, -1), "velocity", nbrs=nbrs)
    timing["windowed_setup_s"] = time.perf_counter() - t0

    # Full horizon: the model run from the first observed state only.
    def full_out(p):
        _, e, _, _, _ = full_run(p)
        return cal.matched_velocity(e.velocity, e.alive, e.n_primary, v_obs,
                                    ends.alive, ends.n_primary)

    full = cal.Problem(lambda p: jnp.ravel(full_out(p)[0]),
                       np.repeat(np.arange(windows, dtype=float), n * 2),
                       np.asarray(v_obs).ravel(), None, "full horizon",
                       mask=lambda p: jnp.repeat(jnp.ravel(full_out(p)[1]), 2))

    summary = dict(N=n, windows=windows, window_steps=window, gap_steps=gap,
                   steps=windows * period, dt=config.dt,
                   pair_collisions=int(np.sum(colls)), merges=int(np.sum(merges)),
                   collisions_per_particle=2 * int(np.sum(colls)) / n,
                   merges_in_windows=int(np.sum(starts.alive) - np.sum(ends.alive)),
                   alive_at_last_window_end=int(np.sum(ends.alive[-1])),
                   max_n_primary=int(np.max(ends.n_primary)),
                   truth=dict(restitution=e_true, cohesion_strength=kappa_true),
                   start=dict(restitution=off_e * e_true,
                              cohesion_strength=off_kappa * kappa_true),
                   free=par.labels, coordinates=["logit e", "ln kappa"],
                   velocity_scale=float(np.sqrt(np.mean(np.square(v_obs)))))
    losses = {"windowed": Loss(win, par, truth), "full_horizon": Loss(full, par, truth),
              "windowed_unmatched": Loss(plain, par, truth)}
    jac_rows = {}
    for name, lo in losses.items():
        t0 = time.perf_counter()
        info, jac = lo.probe(z0)
        info.update(loss_at_truth=lo(z_true), matched_at_start=lo.matched(z0),
                    matched_at_truth=lo.matched(z_true), data_points=int(jac.shape[0]))
        # Jacobian norm of each window end's residuals (growth with time).
        info["jacobian_norm_by_window"] = [
            float(np.linalg.norm(b)) for b in np.split(jac, windows, axis=0)]
        jac_rows[name] = info["jacobian_norm_by_window"]
        summary[name] = info
        timing[f"{name}_probe_with_compile_s"] = time.perf_counter() - t0
        log(f"{name}: {json.dumps(info)[:400]} "
            f"({timing[name + '_probe_with_compile_s']:.0f} s)")

    # Fits: the same Levenberg-Marquardt steps on each loss, from 30 % off.
    for name, lo in losses.items():
        t0 = time.perf_counter()
        z, path, hist, accepted = lo.lm(z0, lm_steps)
        vals = [np.asarray(par.values(jnp.asarray(p))).tolist() for p in path]
        e_fit, k_fit = vals[-1]
        summary[name].update(
            restitution_fit=e_fit, cohesion_strength_fit=k_fit,
            rel_error=dict(restitution=e_fit / e_true - 1.0,
                           cohesion_strength=k_fit / kappa_true - 1.0),
            path=vals, loss_path=hist, steps_accepted=accepted,
            matched_at_fit=lo.matched(z))
        timing[f"{name}_fit_s"] = time.perf_counter() - t0
        log(f"{name} fit: e {e_fit:.6g}, kappa {k_fit:.6g}, loss {hist[-1]:.3g}, "
            f"{accepted} steps accepted ({timing[name + '_fit_s']:.0f} s)")

    # Both losses along kappa (e at the truth): smooth bowl vs chaos.
    t0 = time.perf_counter()
    factors = np.linspace(0.6, 1.4, scan) if scan else np.zeros(0)
    summary["scan"] = dict(kappa_factor=factors.tolist(), **{
        name: [lo(np.array([z_true[0], z_true[1] + np.log(f)])) for f in factors]
        for name, lo in losses.items()})
    timing["scan_s"] = time.perf_counter() - t0
    summary["timing"] = timing
    summary["wall_s"] = time.perf_counter() - t_start
    summary["device"] = str(jax.devices()[0].platform)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(summary, indent=1))
    if figure:
        plot(summary, figure)
    return summary


def plot(s, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    labels = {"windowed": "windowed, matched bodies", "full_horizon": "full horizon",
              "windowed_unmatched": "windowed, all slots (unmatched)"}
    f = np.asarray(s["scan"]["kappa_factor"])
    w = np.arange(1, s["windows"] + 1) * (s["window_steps"] + s["gap_steps"]) - \
        s["gap_steps"]
    truth = np.array([s["truth"]["restitution"], s["truth"]["cohesion_strength"]])
    for (name, lab), col in zip(labels.items(), ("C0", "C3", "C2"), strict=True):
        if name not in s:
            continue
        if f.size:
            y = np.asarray(s["scan"][name])
            ax[0].plot(f, y / max(y.max(), 1e-300), "o-", ms=3, color=col, label=lab)
        ax[1].semilogy(w, s[name]["jacobian_norm_by_window"], "o-", color=col,
                       label=lab)
        err = np.abs(np.asarray(s[name]["path"]) / truth - 1.0)
        ax[2].semilogy(np.maximum(err[:, 0], 1e-16), "o-", color=col, label=f"{lab}: e")
        ax[2].semilogy(np.maximum(err[:, 1], 1e-16), "s--", color=col,
                       label=f"{lab}: kappa")
    ax[0].set_xlabel("kappa / kappa_true (e at the truth)")
    ax[0].set_ylabel("loss / max")
    ax[0].set_title("loss along kappa")
    ax[1].set_xlabel("step of the window end")
    ax[1].set_ylabel("|d r / d(logit e, ln kappa)| of that window")
    ax[1].set_title(f"Jacobian norm, N = {s['N']}")
    ax[2].set_xlabel("Levenberg-Marquardt step")
    ax[2].set_ylabel("relative error")
    ax[2].set_title("fit from e -30 %, kappa +30 %")
    for a in ax:
        a.legend(fontsize=7)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N = 256")
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--replot", action="store_true",
                    help="only redraw the figure from the saved JSON")
    args = ap.parse_args(argv)
    name = "windowed_quick" if args.quick else "windowed"
    here = Path(__file__).parent / "out"
    if args.replot:
        plot(json.loads((here / f"{name}.json").read_text()), here / f"{name}.png")
        return 0
    kw = dict(n=256, lm_steps=8, scan=7) if args.quick else {}
    if args.n:
        kw["n"] = args.n
    s = demo(out=here / f"{name}.json", figure=here / f"{name}.png", **kw)
    print(json.dumps(s, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

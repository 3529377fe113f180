"""Fit cohesion on a dense agglomerating run where the full-horizon gradient fails.

    python calibration/fit_windowed.py            # N = 1000 particles (minutes on a CPU)
    python calibration/fit_windowed.py --quick    # N = 48 (the test's version)

The system: a 2-D cohesive granular gas in vacuum (10 um TiO2 spheres, area fraction
0.15, 0.03 m/s random velocities, no drag, no gravity): inelastic collisions cool it,
and collisions slower than v_crit (~0.02 m/s) stick, so agglomerates grow.

Truth: e = 0.9, kappa = A / D_c^2 = 0.9375 N/m. Data: the velocities observed at the
ends of ``k`` windows of ``w`` steps, with the states at the window starts (noise-free;
a synthetic high-speed-camera record). Two losses of the same data, fitted from
kappa 30 % too high:

* full horizon: run from the first observed state through all windows and compare the
  velocities at every window end; its Jacobian grows with the collisions per particle
  (chaos), and its gradient disagrees with the finite-difference slope of the same loss;
* windowed (multiple shooting, :func:`jaxcoh.calibrate.windowed_problem`): each window
  restarts from its observed start state, so the gradient only sees the events of one
  window.

Prints a JSON summary (and writes it to ``calibration/out/windowed.json``).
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


def demo(n=1000, windows=4, window=10, gap=40, lm_steps=6, seed=0, out=None):
    t_start = time.perf_counter()
    config, truth, state = gas(n, seed)
    nbrs = jc.allocate(config, state)
    step = jc.make_step(config)
    period = window + gap  # windows start every `period` steps

    # Synthetic observation: the true run, states every `period` steps (window
    # starts) and `window` steps later (window ends).
    def observe(s, tot):
        return s

    @jax.jit
    def true_run(p, s):
        def one(s, _):
            s1, _, t1, _ = rollout(step, p, s, nbrs, window)
            s2, _, t2, _ = rollout(step, p, s1, nbrs, gap)
            return s2, (s, s1, t1.merges + t2.merges, t1.pair_collisions +
                        t2.pair_collisions, t1.status | t2.status)
        return jax.lax.scan(one, s, None, length=windows)[1]

    starts, ends, merges, colls, status = true_run(truth, state)
    cal._check_status(status, "true run")
    v_obs = jnp.where(ends.alive[..., None], ends.velocity, 0.0).reshape(windows, -1)
    n_merges = int(np.sum(merges))
    n_coll = int(np.sum(colls))

    kappa_true = float(truth.cohesion_strength)
    start = truth.replace(hamaker=truth.hamaker * 1.3)
    par = cal.Parametrization.create(["kappa"], truth)
    scale = float(np.sqrt(np.mean(np.square(v_obs))))

    # Windowed problem (multiple shooting).
    win = cal.windowed_problem(config, truth, starts, window, v_obs, "velocity",
                               nbrs=nbrs)

    # Full horizon: one run from the first state, velocities at every window end.
    def full_predict(p):
        def one(s, _):
            s1, _, _, _ = rollout(step, p, s, nbrs, window)
            s2, _, _, _ = rollout(step, p, s1, nbrs, gap)
            return s2, jnp.where(s1.alive[:, None], s1.velocity, 0.0).ravel()
        return jax.lax.scan(one, state, None, length=windows)[1].ravel()

    full = cal.Problem(jax.jit(full_predict), np.arange(v_obs.size, dtype=float),
                       np.asarray(v_obs).ravel(), None, "full horizon")

    def loss_of(problem):
        def f(z):
            r = problem.residuals(par.to_params(z, truth))
            return 0.5 * jnp.mean(r * r)
        return jax.jit(f), jax.jit(jax.grad(f))

    z0 = par.to_z(start)
    h = 1e-3
    summary = dict(N=n, windows=windows, window_steps=window, steps=windows * period,
                   pair_collisions=n_coll, merges=n_merges,
                   collisions_per_particle=2 * n_coll / n, kappa_true=kappa_true,
                   kappa_start=float(start.cohesion_strength))
    for name, prob in (("windowed", win), ("full_horizon", full)):
        f, g = loss_of(prob)
        grad = float(g(z0)[0])
        fd = float((f(z0 + h) - f(z0 - h)) / (2 * h))
        jac = np.asarray(jax.jacfwd(lambda z, prob=prob: prob.residuals(
            par.to_params(z, truth)))(z0))
        summary[name] = dict(loss_start=float(f(z0)), grad=grad, fd_slope=fd,
                             jacobian_norm=float(np.linalg.norm(jac)))

    # Fits: the same Levenberg-Marquardt steps on each loss, from 30 % off.
    for name, prob in (("windowed", win), ("full_horizon", full)):
        f, _ = loss_of(prob)

        def res(z, prob=prob):
            return prob.residuals(par.to_params(z, truth))

        z = z0
        path = [float(np.exp(z[0]))]
        for _ in range(lm_steps):
            z = cal._lm_step(res, f, z)
            path.append(float(np.exp(z[0])))
        k = path[-1]
        summary[name].update(kappa_fit=k, rel_error=abs(k / kappa_true - 1.0),
                             kappa_path=path, loss_end=float(f(z)))
    summary["velocity_scale"] = scale
    summary["wall_s"] = time.perf_counter() - t_start
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(summary, indent=1))
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N = 48 (the test's size)")
    ap.add_argument("--n", type=int, default=None)
    args = ap.parse_args(argv)
    n = args.n or (48 if args.quick else 1000)
    out = Path(__file__).parent / "out" / ("windowed_quick.json" if args.quick
                                           else "windowed.json")
    s = demo(n=n, out=out)
    print(json.dumps(s, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Fitting: Levenberg-Marquardt for tables (default), optax for gradient descent.

* ``method="lm"`` (default): optimistix's :class:`optimistix.LevenbergMarquardt`
  (adaptive damping / trust region, lineax QR for the damped Gauss-Newton step) on
  forward-mode Jacobians of the weighted residuals, all starts at once (``vmap`` over
  the solver loop). The whole solve, and the Jacobian at its end (for the uncertainty
  report), is one compiled program: the model's rollout is compiled once per fit.
  ``converged`` is true exactly when the solver's Cauchy tolerances are met (step in
  z and change of the residuals both below ``atol + rtol |.|``, optimistix's
  ``cauchy_termination``) with result ``successful``.
* ``method="adam"`` / ``"lbfgs"``: optax, for many parameters or noisy (ensemble)
  losses; ``converged`` means the loss, gradient-norm or relative-change tolerance
  stopped the loop.

Every residual evaluation carries the model's step status (aux of the residual
function). A trial point whose run overflows, goes non-finite or leaves the box has
its residuals set to NaN, so the solver rejects it; the status of every accepted
point is OR-ed and checked on the host after the solve, and a fit whose accepted
model is bad raises the typed error (:func:`jaxcoh.calibration.problems.check_status`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optax
import optimistix as optx

from jaxcoh import tangents
from jaxcoh.calibration.problems import ERROR_BITS, FAST_COMPILE, check_status
from jaxcoh.calibration.transforms import Parametrization
from jaxcoh.errors import ConfigError
from jaxcoh.params import Params

METHODS = ("lm", "adam", "lbfgs")
#: optimistix result codes by index (``optimistix.RESULTS``).
RESULT_NAMES = {int(np.asarray(item._value)): name
                for name, item in optx.RESULTS._name_to_item.items()}


@dataclasses.dataclass
class FitResult:
    """What :func:`fit` returns.

    Attributes:
      params: the best fitted :class:`Params`.
      estimate: dict name -> fitted value (natural units; vectors as lists).
      z: best unconstrained vector; z_starts: (n_starts, p) starts; z_all: ends.
      loss: best loss 0.5 mean(r^2); losses: (n_starts,) final losses.
      history: (n_starts, max_steps) loss per iteration (NaN after the stop).
      n_iter: (n_starts,) iterations used; converged: (n_starts,) the method's
        tolerances met.
      best: index of the best start. parametrization: the free parameters.
      uncertainty: :class:`Uncertainty` at the optimum (None if not computed).
      method: ``"lm"``, ``"adam"`` or ``"lbfgs"``.
      tolerances: the stopping rule (dict, for the report).
      result: (n_starts,) solver result names (``"successful"``,
        ``"nonlinear_max_steps_reached"``, ...).
      status: OR of the step status bits of every accepted model evaluation.
      jacobian, residuals: at the best optimum (LM; reused by the uncertainty).
      wall_s: seconds the solve took (compile included).
    """

    params: Params
    estimate: dict
    z: np.ndarray
    z_starts: np.ndarray
    z_all: np.ndarray
    loss: float
    losses: np.ndarray
    history: np.ndarray
    n_iter: np.ndarray
    converged: np.ndarray
    best: int
    parametrization: Parametrization
    uncertainty: object | None = None
    method: str = "lm"
    tolerances: dict = dataclasses.field(default_factory=dict)
    result: list = dataclasses.field(default_factory=list)
    status: int = 0
    jacobian: np.ndarray | None = None
    residuals: np.ndarray | None = None
    wall_s: float = 0.0

    def stop_text(self) -> str:
        """Which stopping rule ended the best start, in words."""
        k = self.best
        tol = ", ".join(f"{a} {b:g}" for a, b in self.tolerances.items())
        res = self.result[k] if self.result else ""
        met = "tolerances met" if self.converged[k] else "tolerances NOT met"
        return (f"{self.method}: {met} ({tol}) after {int(self.n_iter[k])} iterations"
                + (f", result {res}" if res else ""))

    def report(self) -> str:
        head = (f"fit: loss {self.loss:.4g}, best of {len(self.losses)} starts; "
                f"converged: {bool(self.converged[self.best])} [{self.stop_text()}]")
        if self.uncertainty is None:
            return head + "\n" + "\n".join(f"  {k} = {v}" for k, v in
                                           self.estimate.items())
        return head + "\n" + self.uncertainty.report()


def _optimizer(name: str, learning_rate: float, max_steps: int):
    if name == "adam":
        sched = optax.exponential_decay(learning_rate, transition_steps=max_steps,
                                        decay_rate=1e-2)
        return optax.adam(sched)
    if name == "lbfgs":
        return optax.lbfgs()
    raise ConfigError(f"method={name!r}: one of {METHODS}")


def _starts(par, params, starts, n_starts, spread, seed):
    if starts is not None:
        return jnp.stack([par.to_z(s) for s in starts])
    if not (isinstance(n_starts, int) and n_starts >= 1):
        raise ConfigError(f"n_starts={n_starts!r}: must be an int >= 1")
    zc = par.to_z(params)
    noise = jax.random.normal(jax.random.PRNGKey(seed), (n_starts - 1, par.size),
                              zc.dtype)
    return jnp.concatenate([zc[None], zc[None] + spread * noise])


def fit(problem, params: Params, free: Sequence[str], *, method: str | None = None,
        optimizer: str | None = None, max_steps: int | None = None,
        rtol: float | None = None, atol: float = 1e-10, learning_rate: float = 0.05,
        tol: float = 1e-14, gtol: float = 1e-10, n_starts: int = 1,
        spread: float = 0.3, starts=None, seed: int = 0, polish: int = 0,
        with_uncertainty: bool = True, compiler_options: dict | None = None
        ) -> FitResult:
    """Fit the free parameters to ``problem``: 0.5 mean(r^2) over the unconstrained z.

    Args:
      problem: a :class:`Problem` or :func:`combine` of several.
      params: base parameters; the free ones are the (first) starting point.
      free: names to fit (``Params`` fields, ``cohesion_strength``/``kappa``, aliases).
      method: ``"lm"`` (default; ``optimizer`` is an alias), ``"adam"`` (learning
        rate decaying 100x over ``max_steps``) or ``"lbfgs"`` (optax.lbfgs).
      max_steps: iteration cap (default 100 for LM, 500 for optax).
      rtol, atol: LM's Cauchy tolerances (default rtol 1e-8); for optax ``rtol > 0``
        also stops on a relative loss change below it (default 0: off).
      tol, gtol: optax stops when the loss is below ``tol`` or the gradient norm
        below ``gtol``.
      n_starts: starts: the given point plus ``n_starts - 1`` random ones,
        ``z + spread * N(0, 1)`` (``spread`` in unconstrained units, ~30 % for logs).
      starts: explicit list of starting :class:`Params` (overrides n_starts).
      polish: after an optax method, that many LM iterations from every end (0: none).
      with_uncertainty: also return the Gauss-Newton uncertainty report (its
        Jacobian comes out of the same compiled solve).
      compiler_options: XLA options of the solve (default :data:`FAST_COMPILE`).

    Returns:
      :class:`FitResult` (with :func:`uncertainty` at the best optimum).

    Raises:
      SimulationError, NeighborListOverflow: the model at an accepted point reports
        a bad status (typed error, the status bits named).
    """
    method = method or optimizer or "lm"
    if method not in METHODS:
        raise ConfigError(f"method={method!r}: one of {METHODS}")
    if max_steps is not None and not (isinstance(max_steps, int) and max_steps >= 1):
        raise ConfigError(f"max_steps={max_steps!r}: must be an int >= 1")
    par = Parametrization.create(free, params)
    z0 = _starts(par, params, starts, n_starts, spread, seed)
    opts = FAST_COMPILE if compiler_options is None else compiler_options
    t0 = time.perf_counter()
    single = z0.shape[0] == 1
    key = (par, method, max_steps, rtol, atol, learning_rate, tol, gtol, polish,
           with_uncertainty, single, tuple(sorted(opts.items())))

    def build():
        if method == "lm":
            run = _lm(problem, par, max_steps or 100, 1e-8 if rtol is None else rtol,
                      atol, with_uncertainty)
        else:
            run = _optax(problem, par, method, max_steps or 500, learning_rate, tol,
                         gtol, rtol or 0.0, polish, atol)
        if single:
            # One start: no vmap. Batched, the model's conditionals (idle collision
            # rounds, merges, resting solvers) become selects that run every branch.
            def batched(z, p):
                return jax.tree.map(lambda a: a[None], run(z[0], p))
        else:
            batched = jax.vmap(run, in_axes=(0, None))
        return jax.jit(batched, compiler_options=opts)

    out = _cached_solve(problem, key, build)(z0, params)
    z_all, losses, hist, n_iter, done, codes, status, jac, res = (
        np.asarray(a) for a in jax.block_until_ready(out))
    wall = time.perf_counter() - t0
    status = int(np.bitwise_or.reduce(status.astype(np.int64).ravel()))
    losses = np.where(np.isfinite(losses), losses, np.inf)
    best = int(np.argmin(losses))
    what = f"fit of {list(par.labels)}"
    if not np.isfinite(losses[best]):
        check_status(status, what)
        raise ConfigError(f"{what}: every start ended with a non-finite loss "
                          f"(starts {np.asarray(par.values(z0[0])).tolist()}...)")
    check_status(status, what)
    z_best = jnp.asarray(z_all[best])
    fitted = par.to_params(z_best, params)
    names = [RESULT_NAMES.get(int(c), str(int(c))) for c in codes]
    tolerances = (dict(rtol=1e-8 if rtol is None else rtol, atol=atol,
                       max_steps=max_steps or 100) if method == "lm" else
                  dict(tol=tol, gtol=gtol, rtol=rtol or 0.0, max_steps=max_steps or 500))
    result = FitResult(
        params=fitted, estimate=_estimate(par, z_best), z=np.asarray(z_best),
        z_starts=np.asarray(z0), z_all=z_all, loss=float(losses[best]), losses=losses,
        history=hist, n_iter=n_iter, converged=done.astype(bool), best=best,
        parametrization=par, method=method, tolerances=tolerances, result=names,
        status=status, jacobian=jac[best], residuals=res[best], wall_s=wall)
    if with_uncertainty:
        from jaxcoh.calibration.identifiability import uncertainty

        result.uncertainty = uncertainty(problem, fitted, par.names,
                                         jacobian=result.jacobian,
                                         residuals=result.residuals)
    return result


def _cached_solve(problem, key, build):
    """The jitted solve of ``key`` for ``problem``, built once and kept on the
    problem (it lives as long as the problem does): a refit with the same free names
    and options (other starts, other base values: they are arguments of the solve,
    not constants in it) compiles nothing."""
    solves = getattr(problem, "_fit_solves", None)
    if solves is None:
        solves = {}
        try:
            object.__setattr__(problem, "_fit_solves", solves)
        except (AttributeError, TypeError):  # no attribute dict: no cache
            return build()
    if key not in solves:
        solves[key] = build()
    return solves[key]


def _residual_fn(problem, par):
    """``fn(z, params) -> (r, status)``, ``params`` the base (optimistix's args); r is
    NaN where the model's status is bad."""
    def fn(z, args):
        r, status = problem.residuals_and_status(par.to_params(z, args))
        status = jnp.asarray(status, jnp.int32)
        bad = (status & int(ERROR_BITS)) != 0
        return jnp.where(bad, jnp.nan, r), status

    return fn


def _value_and_jacfwd(fn):
    """Jitted ``(z, args) -> (value, aux, d value / dz)`` of ``fn(z, args) -> (value,
    aux)``: the p tangents pushed through the model with the value (``jax.jacfwd``).

    Jitted, and nested in the solve's program: a solver traces its function at several
    sites (shape evaluations, init, linearisation, line-search points); a jitted
    function is traced once per signature, where a plain one would trace the rollout
    and its tangents at every site."""
    @jax.jit
    def value_jac(z, args):
        def g(y):
            val, aux = fn(y, args)
            return val, (val, aux)

        jac, (val, aux) = jax.jacfwd(g, has_aux=True)(z)
        return val, aux, jac

    return value_jac


def _jacobian_fn(fn):
    """``fn`` with the forward-mode Jacobian computed with the residuals (one pass:
    the p tangents pushed through the model together, ``jax.jacfwd``) and a custom
    VJP ``ct @ J``. The solver's Jacobian (``jac="bwd"``: ``jax.jacrev``) is then a
    matrix product, so the model (rollout) appears once in the compiled solve instead
    of once per linearisation, materialisation and final Jacobian. A custom VJP, not a
    custom JVP: its forward runs on the primal trace, where a custom JVP's rule is
    traced under partial evaluation, which walks the whole nested Jacobian program
    (1.4-3.5 s per linearisation, all of whose inputs are known)."""
    with_jac = _value_and_jacfwd(fn)

    @jax.custom_vjp
    def core(z, args):
        r, status, _ = with_jac(z, args)
        return r, status

    def core_fwd(z, args):
        r, status, jac = with_jac(z, args)
        return (r, status), jac

    def core_bwd(jac, cts):  # args (the base parameters) are not fitted
        return cts[0] @ jac, None

    core.defvjp(core_fwd, core_bwd)
    return core


def _lm_loop(fn, z, args, max_steps, rtol, atol, with_jacobian=True):
    """optimistix LM driven step by step (as ``optimistix.least_squares`` does), so
    that the loss history and the status of every accepted point are kept.

    Returns ``(z, loss, history, n_iter, converged, result, status, jac, r)``.
    """
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=lx.QR())
    options = dict(jac="bwd")  # jax.jacrev of _jacobian_fn's custom VJP
    tags = frozenset()
    f_struct, aux_struct = jax.eval_shape(lambda: fn(z, args))
    state = solver.init(fn, z, args, options, f_struct, aux_struct, tags)
    dyn0, static = eqx.partition(state, eqx.is_array)
    hist0 = jnp.full((max_steps,), jnp.nan, z.dtype)

    def terminate(y, st):
        done, result = solver.terminate(fn, y, args, options, st, tags)
        result = optx.RESULTS.where(jnp.all(jnp.isfinite(y)), result,
                                    optx.RESULTS.nonfinite)
        return done, result

    done0, res0 = terminate(z, state)
    c0 = (z, jnp.zeros((), jnp.int32), dyn0, hist0, jnp.zeros((), jnp.int32), done0,
          res0)
    # Under vmap (several starts) every carry batched from the start: the loop's
    # body (the solver and the model's tangents) is batched once, not once per
    # carry found batched (jaxcoh.tangents.batch_like).
    c0 = tangents.batch_like(c0, z)

    def cond(c):
        _, k, _, _, _, done, result = c
        return (k < max_steps) & ~done & (result == optx.RESULTS.successful)

    def body(c):
        y, k, dyn, hist, status, _, _ = c
        st = eqx.combine(static, dyn)
        y, st, _ = solver.step(fn, y, args, options, st, tags)
        done, result = terminate(y, st)
        r = st.f_info.residual
        hist = hist.at[k].set(0.5 * jnp.mean(r * r))
        status = status | st.aux
        dyn, _ = eqx.partition(st, eqx.is_array)
        return y, k + 1, dyn, hist, status, done, result

    y, k, dyn, hist, status, done, result = jax.lax.while_loop(cond, body, c0)
    st = eqx.combine(static, dyn)
    r = st.f_info.residual
    # The Jacobian at the end from the solver's own linearisation (no new rollout).
    jac = (st.f_info.jac.as_matrix() if with_jacobian else
           jnp.zeros((r.size, y.size), r.dtype))
    ok = done & (result == optx.RESULTS.successful)
    result = optx.RESULTS.where((result == optx.RESULTS.successful) & ~done,
                                optx.RESULTS.nonlinear_max_steps_reached, result)
    return (y, 0.5 * jnp.mean(r * r), hist, k, ok, result._value, status | st.aux,
            jac, r)


def _lm(problem, par, max_steps, rtol, atol, with_jacobian):
    fn = _jacobian_fn(_residual_fn(problem, par))
    return lambda z, params: _lm_loop(fn, z, params, max_steps, rtol, atol,
                                      with_jacobian)


#: Up to this many free parameters the optax fits take their gradients in forward
#: mode (``jax.jacfwd``: p tangents, no transposition), as the LM Jacobians are.
FORWARD_GRAD_MAX = 4


def _forward_grad(loss_fn):
    """``loss_fn`` whose reverse-mode gradient is computed in forward mode: a custom
    VJP that pushes the p tangents through the model with the value (one nested jit,
    traced once). For a few parameters that is as fast to run as reverse mode and
    several times faster to trace and compile (no partial evaluation or transpose
    of the rollout; optax's line search differentiates the loss at several sites)."""
    value_grad = _value_and_jacfwd(loss_fn)

    @jax.custom_vjp
    def loss(z, args):
        val, status, _ = value_grad(z, args)
        return val, status

    def fwd(z, args):
        val, status, g = value_grad(z, args)
        return (val, status), g

    def bwd(g, cts):  # the base parameters (args) are not fitted: zero cotangent
        return cts[0] * g, None

    loss.defvjp(fwd, bwd)
    return loss


def _optax(problem, par, method, max_steps, learning_rate, tol, gtol, rtol, polish,
           atol):
    fn = _residual_fn(problem, par)

    def loss_fn(z, args):
        r, status = fn(z, args)
        return 0.5 * jnp.mean(r * r), status

    forward = par.size <= FORWARD_GRAD_MAX
    if forward:
        loss_fn = _forward_grad(loss_fn)
    # With a forward-mode gradient and no LM polish, the loop's evaluation is the
    # end's too: residuals, status and Jacobian in one pass of the model, the loss
    # and its gradient J^T r / n from them, and one more evaluation after the last
    # update gives the end's residuals and Jacobian. One call site of the model
    # instead of two (each site is compiled apart).
    one_site = forward and not polish
    value_jac = _value_and_jacfwd(fn)
    opt = _optimizer(method, learning_rate, max_steps)

    def run_one(z, params):
        def value_only(y):
            return loss_fn(y, params)[0]

        def evaluate(y):
            if one_site:
                r, st, jac = value_jac(y, params)
                val = 0.5 * jnp.mean(r * r)
                return val, st, jac.T @ r / r.size, r, jac
            (val, st), g = jax.value_and_grad(loss_fn, has_aux=True)(y, params)
            return val, st, g, None, None

        state = opt.init(z)
        hist = jnp.full((max_steps,), jnp.nan, z.dtype)
        n_eval = max_steps + 1 if one_site else max_steps

        def cond(c):
            k, stop = c[0], c[4]
            return (k < n_eval) & ~stop

        def body(c):
            k, z, state, prev, _, done, hist, status, r, jac = c
            val, st, g, r_new, jac_new = evaluate(z)
            gnorm = jnp.sqrt(jnp.sum(g * g))
            met = (val <= tol) | (gnorm <= gtol)
            if rtol > 0:
                met = met | ((k > 5) & (jnp.abs(prev - val) <= rtol * jnp.abs(val)))
            last = k >= max_steps  # the end's evaluation (one-site loop only)
            done = jnp.where(last, done, met)
            stop = last | met | ~jnp.isfinite(val)

            def update(state):
                if method == "lbfgs":
                    return opt.update(g, state, z, value=val, grad=g,
                                      value_fn=value_only)
                return opt.update(g, state, z)

            upd, state = jax.lax.cond(stop, lambda s: (jnp.zeros_like(z), s), update,
                                      state)
            z_new = jnp.where(stop, z, optax.apply_updates(z, upd))
            hist = jnp.where(last, hist, hist.at[jnp.minimum(k, max_steps - 1)].set(val))
            if one_site:
                r, jac = r_new, jac_new
            return (k + 1, z_new, state, val, stop, done, hist, status | st, r, jac)

        r0 = jac0 = None
        if one_site:
            r_aval = jax.eval_shape(fn, z, params)[0]
            r0 = jnp.zeros(r_aval.shape, r_aval.dtype)
            jac0 = jnp.zeros(r_aval.shape + z.shape, r_aval.dtype)
        c0 = (jnp.zeros((), jnp.int32), z, state, jnp.asarray(jnp.inf, z.dtype),
              jnp.zeros((), bool), jnp.zeros((), bool), hist, jnp.zeros((), jnp.int32),
              r0, jac0)
        c0 = tangents.batch_like(c0, z)  # one batching of the body (as in _lm_loop)
        k, z, _, val, stop, done, hist, status, r, jac = jax.lax.while_loop(cond, body,
                                                                           c0)
        k = jnp.minimum(k, max_steps)
        code = jnp.asarray(optx.RESULTS.successful._value)
        if polish:  # LM from the optax end: its tolerances decide convergence
            _, st = loss_fn(z, params)
            z, val, _, _, converged, code, st2, jac, r = _lm_loop(
                _jacobian_fn(fn), z, params, polish, 1e-8, atol)
            return z, val, hist, k, converged, code, status | st | st2, jac, r
        if not one_site:
            # The end's residuals, status and Jacobian in one pass of the model.
            r, st, jac = value_jac(z, params)
            val = 0.5 * jnp.mean(r * r)
            status = status | st
        converged = done & jnp.isfinite(val)
        return z, val, hist, k, converged, code, status, jac, r

    return run_one


def _estimate(par: Parametrization, z) -> dict:
    vals = np.asarray(par.values(z))
    out, i = {}, 0
    for n, s in zip(par.names, par.sizes, strict=True):
        out[n] = float(vals[i]) if s == 1 else vals[i:i + s].tolist()
        i += s
    return out

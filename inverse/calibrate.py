r"""Gradient-based calibration: an optax loop over bounded parameters.

Given ``loss_fn(theta) -> (loss, flags)`` with theta a dict of scalars, fit in the
unconstrained variables z (theta = T(z), :mod:`inverse.transforms`):

    z_{k+1} = z_k + optax_update(grad_z L(T(z_k))),

with ``value_and_grad`` jit-compiled once (the parameters are traced, so nothing
recompiles inside the loop; a later fit of a calibration file's loss with the same
transforms reuses it, :func:`_objective`).  L-BFGS's line search evaluates the loss and gradient at
each trial step by calling that compiled program from the update (the update program
holds no simulation of its own); the loop takes its evaluation of the step it accepts
rather than evaluating that point again, and a trial whose run trips a guard is a step
too long (its loss +inf to the line search).  L-BFGS's first step has unit length in z
(:func:`lbfgs`).  Stop rule, checked in this order after each
evaluation:

* a guard flag, or a non-finite loss or gradient (``'flags'``);
* ``loss <= target`` (``'target'``);
* ``|grad_z L| <= gtol`` (``'gradient'``);
* ``|L_k - L_{k-1}| <= rtol * |L_{k-1}|`` for ``patience`` iterations in a row
  (``'stalled'``);
* the iteration budget (``'budget'``).

The result is the iterate with the lowest loss evaluated (not necessarily the last:
Adam can overshoot a narrow valley and climb out again), with its iteration; ``history``
holds (iteration, loss, theta, |grad|) per iteration; :func:`report` formats the result.
"""
from __future__ import annotations

import functools
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .forward import MODES, forward_mode
from .programs import compile_hoisted
from .transforms import Transform, identity

__all__ = ["Fit", "StartError", "calibrate", "report", "OPTIMIZERS", "optimizer", "lbfgs",
           "unit_first_step", "clear_caches"]

#: sqrt of the sum of squares over a pytree (optax.tree.norm; global_norm before 0.2.5)
_global_norm = getattr(getattr(optax, "tree", None), "norm", None) or optax.global_norm


class _FirstStepState(NamedTuple):
    count: jax.Array


def unit_first_step() -> optax.GradientTransformation:
    """d_0 -> d_0 / |d_0| at the first update, identity after it.

    Placed after ``optax.scale_by_lbfgs``: with no curvature pairs yet, optax's first
    L-BFGS direction is min(1, 1/|g|) g, which for |g| << 1 is a step of length |g|,
    and the zoom line search then doubles it trial by trial (about ten trials, each a
    whole run and its gradient, at |g| = 1.7e-4 on the Sod twin).  A first step of unit
    length in the fitted variables z is L-BFGS-B's choice (stp = 1/|d| at the first
    iteration; Byrd, Lu, Nocedal & Zhu 1995, as in scipy); from the second iteration
    on, the curvature pairs scale the step."""
    def init(params):
        del params
        return _FirstStepState(count=jnp.zeros([], jnp.int32))

    def update(updates, state, params=None):
        del params
        norm = _global_norm(updates)
        first = (state.count == 0) & (norm > 0)
        scale = jnp.where(first, 1.0 / jnp.where(first, norm, 1.0), 1.0)
        updates = jax.tree_util.tree_map(lambda u: (u * scale).astype(u.dtype), updates)
        return updates, _FirstStepState(count=state.count + 1)

    return optax.GradientTransformation(init, update)


def lbfgs(learning_rate: float = 1.0, memory_size: int = 10,
          max_linesearch_steps: int = 20) -> optax.GradientTransformationExtraArgs:
    """optax's L-BFGS (``optax.lbfgs``: its preconditioner, a step of -learning_rate
    times it, its zoom line search) with a first step of unit length in z
    (:func:`unit_first_step`).  Loss-and-gradient evaluations to the stop, against
    ``optax.lbfgs()`` (measured 12-20): the Sod twin at 1/10 resolution, alpha and beta
    from 1 and 2, 25 -> 14 to t = 0.03 (13 -> 8 iterations) and 28 -> 12 to t = 0.01;
    the Riemann fit at that size 33 -> 21 (the same fitted values);
    cases/calibrate_tg_initial_velocity.toml 9 -> 7."""
    return optax.chain(
        optax.scale_by_lbfgs(memory_size=memory_size),
        unit_first_step(),
        optax.scale_by_learning_rate(learning_rate),
        optax.scale_by_zoom_linesearch(max_linesearch_steps=max_linesearch_steps,
                                       initial_guess_strategy="one"))


#: optax optimisers by name: (learning_rate) -> GradientTransformation
OPTIMIZERS = {"adam": optax.adam, "sgd": optax.sgd, "adamw": optax.adamw,
              "rmsprop": optax.rmsprop, "adabelief": optax.adabelief,
              # L-BFGS with the zoom line search, a unit first step times learning_rate
              "lbfgs": lbfgs}


def optimizer(name: str, learning_rate: float):
    """The optax optimiser ``name`` (:data:`OPTIMIZERS`) at ``learning_rate`` (> 0: at 0
    the fit never moves, below it climbs the loss)."""
    if name not in OPTIMIZERS:
        raise KeyError(f"unknown optimizer {name!r}; known: {', '.join(OPTIMIZERS)}")
    if not (learning_rate > 0 and math.isfinite(learning_rate)):
        raise ValueError(f"learning_rate must be positive and finite, got {learning_rate!r}")
    return OPTIMIZERS[name](learning_rate)


class StartError(ValueError):
    """A start the fit cannot move: next to its bound, d theta / dz ~ 0."""


@dataclass
class Fit:
    theta: dict  # the best iterate's values (lowest loss)
    loss: float  # its loss
    iterations: int  # iterations run (optimiser steps taken)
    reason: str
    initial_loss: float
    history: list = field(default_factory=list)
    compile_s: float = 0.0
    run_s: float = 0.0
    best_iteration: int = 0  # the iteration theta and loss come from
    gradient: str = "reverse"  # how the loss was differentiated (inverse.forward)
    #: reason 'flags': the iterate that failed (iteration, loss, grad_norm, the guard
    #: flags and the parameters' values), which history (good iterates only) leaves out
    failed: dict | None = None

    def as_dict(self) -> dict:
        return dict(theta=self.theta, loss=self.loss, iterations=self.iterations,
                    best_iteration=self.best_iteration, reason=self.reason,
                    initial_loss=self.initial_loss, compile_s=self.compile_s,
                    run_s=self.run_s, history=self.history, gradient=self.gradient,
                    failed=self.failed)


def _progress(log, every: int, seconds: float, budget: int):
    """show(k, loss, theta, gnorm, last=False): a line every ``every`` iterations, or
    sooner once ``seconds`` have passed since the last line (an iteration of a long fit
    takes minutes), and always for the last iteration."""
    shown = {"t": time.perf_counter(), "k": -1}

    def show(k, loss, theta, gnorm, last=False):
        now = time.perf_counter()
        if not log or shown["k"] == k or not (
                k % every == 0 or now - shown["t"] >= seconds or last):
            return
        per = (now - shown["t0"]) / k if k and "t0" in shown else math.nan
        vals = "  ".join(f"{n} {v:.6g}" for n, v in theta.items())
        rate = f"  ({per:.3g} s/iteration)" if math.isfinite(per) else ""
        log(f"iter {k:>4d}/{budget}  loss {loss:.6e}  |grad| {gnorm:.3e}  {vals}{rate}")
        shown.update(t=now, k=k)
        shown.setdefault("t0", now)  # the loop's timing starts after the first evaluation
    return show


def calibrate(loss_fn: Callable, theta0: dict, *, transforms: dict | None = None,
              opt=None, iterations: int = 200, target: float = 0.0, rtol: float = 0.0,
              patience: int = 5, gtol: float = 0.0, log: Callable | None = None,
              log_every: int = 10, log_seconds: float = 2.0,
              interrupted: Callable[[], bool] | None = None,
              gradient: str | None = None) -> Fit:
    """Minimise ``loss_fn(theta)[0]`` from ``theta0`` (see the module docstring).

    ``gradient``: 'reverse' (``jax.grad`` through the run, as the model's checkpoint
    scheme stores it) or 'forward' (one ``jax.jvp`` per fitted scalar, nothing stored:
    :mod:`inverse.forward`; the faster one for a single constant).  None (default): the
    mode ``loss_fn.gradient`` names (a calibration file's ``Problem.loss_fn`` carries
    its ``[case] gradient``), else 'reverse'.  ``Fit.gradient`` records the one used.

    ``loss_fn.memoise = True`` (a calibration file's ``Problem.loss_fn`` carries it: what
    it reads is fixed when the file is loaded): a later fit of the same function with the
    same transforms and start dtypes reuses this fit's compiled value-and-grad
    (:func:`_objective`).  Leave it unset on a loss that reads data you change between
    fits: the compiled program holds what the function read when it was traced.

    Progress goes to ``log``: iteration 0, every ``log_every``-th, any iteration that
    ends ``log_seconds`` after the last line, and the last one.  ``interrupted()`` is
    asked after every iteration; when true the fit ends there (reason 'interrupted')
    with the best iterate so far (``jaxsph calibrate`` on SIGINT / SIGTERM)."""
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, not {iterations}")
    if gradient is None:
        gradient = getattr(loss_fn, "gradient", "reverse")
    if gradient not in MODES:
        raise ValueError(f"gradient={gradient!r}; choose one of {MODES}")
    names = list(theta0)
    tr = {n: (transforms or {}).get(n) or _IDENTITY for n in names}
    dtype = jnp.result_type(float)
    z = {n: tr[n].inverse(jnp.asarray(theta0[n], dtype)) for n in names}
    for n in names:  # a start next to a bound: d theta/dz ~ 0 (float32: z = +-inf); the
        # slope's sign is the transform's (an upper bound alone: theta = hi - softplus(z))
        slope = abs(float(jax.grad(lambda v: tr[n].forward(v))(z[n])))
        if math.isnan(float(z[n])) or not math.isfinite(float(theta0[n])):
            raise StartError(f"{n}: the initial value {theta0[n]!r} is outside its bounds "
                             f"(the transform has no inverse there)")
        if not (math.isfinite(float(z[n])) and slope > 1e-6 * max(1.0, abs(theta0[n]))):
            raise StartError(f"{n}: the initial value {theta0[n]!r} is too close to its bound "
                             f"for {jnp.dtype(dtype).name} (d {n}/dz = {slope:.3g}: the fit "
                             f"could not move it); start further inside")
    opt = opt or optax.adam(0.05)
    if log is None:
        log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    show = _progress(log, log_every, log_seconds, iterations)

    def theta_of(z):
        return _theta(tr, names, z)

    t0 = time.perf_counter()
    key = (loss_fn, tuple(names), tuple(tr[n] for n in names), gradient,
           tuple((jnp.shape(z[n]), jnp.result_type(z[n]).name,
                  bool(getattr(z[n], "weak_type", False))) for n in names))
    memo = bool(getattr(loss_fn, "memoise", False))
    if memo:
        try:
            hash(key)
        except TypeError:  # an unhashable loss_fn (or transform): compiled for this fit only
            memo = False
    vg = _objective(*key) if memo else _objective.__wrapped__(*key)
    upd = jax.jit(lambda g, s, z, v: _apply(opt, g, s, z, v, _on_host(vg)))
    state = opt.init(z)
    compile_s = time.perf_counter() - t0
    # the update is compiled ahead of time, at its first use (a fit that stops at
    # iteration 0 never compiles it): L-BFGS's state starts with weak-typed leaves that
    # its first two updates make strong, and a lazily jitted update compiled again for
    # each (two more compilations of the line search's whole simulation: 2 x 12 s on the
    # small Sod twin); the compiled update takes either
    upd_c = None
    t1 = time.perf_counter()
    history, reason, stall, failed = [], "budget", 0, None
    best = None
    prev = None
    init_loss = math.nan
    reuse, ahead = None, None  # the line search's value and gradient at the new z
    for k in range(iterations + 1):
        (loss, flags), g = ahead if ahead is not None else vg(z)
        loss = float(loss)
        gnorm = float(_global_norm(g))
        theta = {n: float(v) for n, v in theta_of(z).items()}
        if k == 0:
            init_loss = loss
        bad = [w for w, b in (("guard flags " + _flag_names(int(flags)), int(flags)),
                              (f"loss {loss}", not math.isfinite(loss)),
                              (f"|grad| {gnorm}", not math.isfinite(gnorm))) if b]
        if bad:
            reason = "flags"
            failed = dict(iteration=k, loss=loss, grad_norm=gnorm, flags=int(flags),
                          **theta)
            at = ", ".join(f"{n} = {v:.6g}" for n, v in theta.items())
            from jaxsph.simulate import DT_LIMIT, H_RANGE
            where = (" (a run of the case with these values stops with the step, time "
                     "and particles)" if int(flags) & ~(H_RANGE | DT_LIMIT) else "")
            if int(flags) & DT_LIMIT:  # a run of its own would pick its own dt
                where += ("; every iterate runs the scene's dt, set for its own constants: "
                          "lower time.cfl (or time.dt), or bound the parameter that "
                          "tightens the limit")
            log(f"calibrate: {'; '.join(bad)} at iteration {k} ({at}); keeping the best "
                f"iterate before it{where}")
            break
        history.append(dict(iteration=k, loss=loss, grad_norm=gnorm, **theta))
        if best is None or loss < best[1]:
            best = (theta, loss, k)
        show(k, loss, theta, gnorm)
        if loss <= target:
            reason = "target"
            break
        if gnorm <= gtol:
            reason = "gradient"
            break
        if prev is not None and rtol > 0 and abs(loss - prev) <= rtol * abs(prev):
            stall += 1
            if stall >= patience:
                reason = "stalled"
                break
        else:
            stall = 0
        prev = loss
        if k == iterations:
            break
        if interrupted is not None and interrupted():
            reason = "interrupted"
            break
        if upd_c is None:
            t_c = time.perf_counter()
            upd_c = upd.lower(z, state, z, 0.0).compile()
            compile_s += time.perf_counter() - t_c
            t1 += time.perf_counter() - t_c  # run_s: iterations only
        z, state = upd_c(g, state, z, loss)
        ahead, reuse = _line_search_result(state, z, vg, reuse)
    if history:
        h = history[-1]
        show(h["iteration"], h["loss"], {n: h[n] for n in names}, h["grad_norm"], last=True)
    theta, loss, k_best = best if best else ({n: float(v) for n, v in theta0.items()},
                                             math.nan, 0)
    k = history[-1]["iteration"] if history else 0
    return Fit(theta=theta, loss=loss, iterations=k, reason=reason, initial_loss=init_loss,
               history=history, compile_s=compile_s, run_s=time.perf_counter() - t1,
               best_iteration=k_best, gradient=gradient, failed=failed)


_IDENTITY = identity()  # one object, so that fits without a transform share a key


def _theta(tr, names, z):
    """theta = T(z), parameter by parameter."""
    return {n: tr[n].forward(z[n]) for n in names}


@functools.lru_cache(maxsize=8)
def _objective(loss_fn, names, transforms, gradient, avals):
    """jit(value_and_grad(L(T(z))), has_aux) compiled for z of the given (shape, dtype,
    weak type)s.  Memoised on its arguments for a ``loss_fn`` with ``memoise = True``
    (see :func:`calibrate`): fits of the same loss with the same transforms (another
    optimiser, learning rate or budget, notebook 06's L-BFGS then Adam) compile the run
    and its gradient once.  The 8 latest are held (with their loss functions and what
    those hold: the model, the reference data); :func:`clear_caches` forgets them."""
    tr = dict(zip(names, transforms))

    def objective(z):
        loss, flags = loss_fn(_theta(tr, names, z))
        return loss, flags

    if gradient == "forward":  # grad (and L-BFGS's line search) by jvp, see forward.py
        objective = forward_mode(objective)
    z = {n: jax.ShapeDtypeStruct(shape, dt, weak_type=weak)
         for n, (shape, dt, weak) in zip(names, avals)}
    # the scene's arrays (state, list, reference) as arguments: as constants XLA folded
    # the first right-hand side at compile time (inverse.programs)
    return compile_hoisted(jax.value_and_grad(objective, has_aux=True), z)


def clear_caches():
    """Forget the compiled objectives of earlier fits (:func:`_objective`) and jaxsph's
    memoised programs (:func:`jaxsph.simulate.clear_caches`)."""
    from jaxsph.simulate import clear_caches as clear_jaxsph
    _objective.cache_clear()
    clear_jaxsph()


def _flag_names(flags: int) -> str:
    """The guard flags' names (:data:`jaxsph.simulate.FLAGS`), or '0'."""
    from jaxsph.simulate import describe_flags
    return f"{flags} ({describe_flags(flags)})" if flags else "0"


def _on_host(vg):
    """The line search's ``value_fn``: z -> the loss, with its gradient as the jvp rule
    (d L = grad . dz), both from one call of the compiled ``vg`` through
    ``jax.pure_callback``; +inf (gradient 0) where a guard fired, so that a trial step
    that breaks the run is too long (a finite loss from a broken state could be
    accepted).

    The update program thus holds no simulation.  Traced into it, the loss and its
    gradient were compiled once more for each branch of the zoom line search's
    ``lax.cond`` (the small Sod twin's compiles, t = 0.03: 44 s, now 18 s), and each
    trial ran that copy rather than ``vg``.  The trials are the same points, evaluated by the
    same compiled program as the loop's own evaluations."""
    (loss_aval, _), grad_aval = vg.out_info

    def host(z):
        (loss, flags), g = vg(z)
        ok = int(flags) == 0
        return (np.asarray(loss if ok else np.inf, loss_aval.dtype),
                jax.tree_util.tree_map(lambda a, t: np.asarray(a, t.dtype) if ok
                                       else np.zeros(t.shape, t.dtype), g, grad_aval))

    def call(z):
        out = (jax.ShapeDtypeStruct((), loss_aval.dtype),
               jax.tree_util.tree_map(lambda t: jax.ShapeDtypeStruct(t.shape, t.dtype),
                                      grad_aval))
        return jax.pure_callback(host, out, z)

    @jax.custom_jvp
    def value_fn(z):
        return call(z)[0]

    @value_fn.defjvp
    def _jvp(primals, tangents):
        (z,), (dz,) = primals, tangents
        loss, g = call(z)
        slope = sum(jnp.sum(a * b) for a, b in zip(jax.tree_util.tree_leaves(g),
                                                   jax.tree_util.tree_leaves(dz)))
        return loss, jnp.asarray(slope, loss.dtype)

    return value_fn


def _line_search_result(state, z, vg, reuse):
    """((loss, flags), grad) at ``z`` as the line search left them in the optimiser's
    state (optax.tree.get(state, 'value' / 'grad'), as optax.value_and_grad_from_state
    reads them), or None where the loop must evaluate ``vg(z)`` itself; and whether to
    go on reusing them.  L-BFGS evaluates the loss and gradient at the point it accepts,
    so the loop's own evaluation there doubled the cost of an iteration.  The first time,
    the state's values are checked against ``vg(z)`` (an optimiser whose chain changes
    the step after its line search would leave values of another point); a non-finite
    value (a guard fired: :func:`_on_host`) is evaluated again for its flags."""
    if reuse is False:
        return None, False
    try:
        value, grad = optax.tree.get(state, "value"), optax.tree.get(state, "grad")
    except KeyError:  # several 'value' leaves (two line searches in a chain): evaluate
        return None, False
    if value is None or grad is None:
        return None, False
    if reuse is None:  # check once
        (loss, flags), g = vg(z)
        same = (jax.tree_util.tree_structure(grad) == jax.tree_util.tree_structure(g)
                and abs(float(value) - float(loss)) <= 1e-9 * abs(float(loss))
                and float(_global_norm(jax.tree_util.tree_map(jnp.subtract, grad, g)))
                <= 1e-6 * float(_global_norm(g)))
        return ((loss, flags), g), bool(same)
    if not math.isfinite(float(value)):
        return None, True
    return ((value, 0), grad), True


def _apply(opt, g, state, z, value, value_fn):
    """One optimiser step; line-search optimisers (L-BFGS) also get value/value_fn."""
    try:
        updates, state = opt.update(g, state, z, value=value, grad=g, value_fn=value_fn)
    except TypeError:
        updates, state = opt.update(g, state, z)
    return optax.apply_updates(z, updates), state


def _at_bound(v: float, bounds, history, name) -> bool:
    """Whether ``v`` is within 1e-3 of the bounded interval's width of a bound (with one
    bound: 1e-3 of its size, or of the start's distance from it where that is larger;
    the start is ``history[0]``).  An absolute 1e-3 * max(1, |b|) called mu = 0.0015
    'at its bound' 0.001."""
    lo, hi = bounds
    ends = [b for b in (lo, hi) if b is not None and math.isfinite(b)]
    if not ends:
        return False
    if len(ends) == 2:
        tol = 1e-3 * (hi - lo)
    else:
        start = history[0].get(name) if history else None
        far = abs(start - ends[0]) if start is not None else 0.0
        tol = 1e-3 * max(abs(ends[0]), far)
    return any(abs(v - b) <= tol for b in ends)


def report(fit: Fit, *, reference: dict | None = None, bounds: dict | None = None) -> str:
    """A table of the fitted values (with the reference, e.g. a twin's truth)."""
    if not fit.history and fit.reason == "flags":  # nothing was fitted: no row is a fit
        at = ", ".join(f"{n} = {v:.6g}" for n, v in fit.theta.items())
        return (f"no fit: the start ({at}) already fails (guard flags or a non-finite loss "
                f"or gradient; the log line above says which); compile {fit.compile_s:.1f} s")
    lines = [f"{'parameter':<12} {'fitted':>12}" + (f" {'truth':>12} {'error':>9}"
                                                   if reference else "")]
    for n, v in fit.theta.items():
        row = f"{n:<12} {v:>12.6g}"
        if reference and n in reference:
            r = reference[n]
            # relative error; against a truth of 0, the absolute error
            row += (f" {r:>12.6g} {abs(v - r) / abs(r):>8.2%}" if r else
                    f" {r:>12.6g} {abs(v):>8.2g} (absolute)")
        if bounds and n in bounds and _at_bound(v, bounds[n], fit.history, n):
            row += "  (at its bound)"
        lines.append(row)
    at = (f" (the lowest, at iteration {fit.best_iteration})"
          if fit.best_iteration != fit.iterations else "")
    lines.append(f"loss {fit.loss:.6e}{at} (initial {fit.initial_loss:.6e}) after "
                 f"{fit.iterations} iterations; stop: {fit.reason}; compile "
                 f"{fit.compile_s:.1f} s, loop {fit.run_s:.1f} s")
    return "\n".join(lines)

"""Calibration: the twin experiment, the loop's stop rules and compile-once, transforms,
losses, and calibration-file errors (one line, exit 2)."""
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from helpers import jaxsph_main
from inverse import calibrate, losses, problem, transforms

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TWIN = os.path.join(ROOT, "cases", "calibrate_sod_twin.toml")
TINY_SOD = ["block.0.dx=0.00625", "block.1.dx=0.05", "block.2.dx=0.00625", "block.3.dx=0.05"]


def _set_args(sets):
    """``--set K=V`` for each of ``sets``, as jaxsph calibrate takes them."""
    return [a for kv in sets for a in ("--set", kv)]



def _fit(pb):
    return calibrate.calibrate(pb.loss_fn, pb.theta0, transforms=pb.transforms,
                               opt=calibrate.optimizer(pb.optimizer, pb.learning_rate),
                               iterations=pb.iterations, log=lambda m: None, **pb.stop)


def test_twin_recovers_alpha_beta_small_tube():
    """cases/calibrate_sod_twin.toml on a 1/10-resolution tube (90 fluid particles) to t = 0.03 (the case's
    size is the slow test below): truth alpha 0.6, beta 1.4 within 2%, <= 200 iterations.
    Stored steps (checkpoint 'none', the same gradient as the file's 'nested'), as in
    notebooks/06_calibration.ipynb: the suite then compiles this fit's programs once
    (the run's XLA cache), 14 to 20 s of the two."""
    pb = problem.load(TWIN, {"case.set": TINY_SOD, "case.t_end": 0.03,
                             "case.checkpoint": "none"})
    fit = _fit(pb)
    assert fit.iterations <= 200
    for k, v in pb.truth.items():
        assert abs(fit.theta[k] / v - 1) < 0.02, (k, fit.theta[k], fit.iterations)


@pytest.mark.slow
def test_twin_recovers_alpha_beta_case_size():
    pb = problem.load(TWIN)
    fit = _fit(pb)
    assert fit.iterations <= 200
    for k, v in pb.truth.items():
        assert abs(fit.theta[k] / v - 1) < 0.02, (k, fit.theta[k], fit.iterations)


@pytest.mark.parametrize("name,lr", [("adam", 0.1), ("lbfgs", 1.0)])
def test_loop_compiles_once_and_stops(name, lr):
    """The loss and the update compile once each, for Adam and for L-BFGS (whose state
    changes weak types in its first two updates: a lazily jitted update compiled three
    times, each time with the line search's whole simulation)."""
    target = {"a": 2.5, "b": 0.3}

    def loss_fn(th):
        return (th["a"] - target["a"]) ** 2 + 10 * (th["b"] - target["b"]) ** 2, jnp.uint8(0)

    tr = {"a": transforms.for_bounds(0.0, 10.0), "b": transforms.for_bounds(0.0)}
    msgs = []
    import logging
    h = logging.Handler()
    h.emit = lambda rec: msgs.append(rec.getMessage())
    log = logging.getLogger("jax")
    log.addHandler(h)
    try:
        with jax.log_compiles(True):
            fit = calibrate.calibrate(loss_fn, {"a": 1.0, "b": 1.0}, transforms=tr,
                                      opt=calibrate.optimizer(name, lr), iterations=400,
                                      target=1e-10, log=lambda m: None)
    finally:
        log.removeHandler(h)
    assert fit.reason == "target" and fit.iterations < 400
    assert fit.theta["a"] == pytest.approx(2.5, abs=1e-4)
    assert fit.theta["b"] == pytest.approx(0.3, abs=1e-4)
    n_objective = sum("objective" in m and "Compiling" in m for m in msgs)
    n_update = sum("<lambda>" in m and "Compiling" in m for m in msgs)
    assert n_objective == 1 and n_update == 1, msgs
    assert len(fit.history) == fit.iterations + 1


def _counted_rosenbrock(calls):
    """Rosenbrock's valley in (a, b), each execution of the loss counted (forward
    evaluations: the loop's own and the line search's trials alike)."""
    def loss_fn(th):
        jax.debug.callback(lambda: calls.append(1))
        a, b = th["a"], th["b"]
        return (1.0 - a) ** 2 + 10.0 * (b - a ** 2) ** 2, jnp.uint8(0)
    return loss_fn


def test_lbfgs_takes_the_line_searchs_evaluation_of_the_point_it_accepts(monkeypatch):
    """L-BFGS's line search evaluates the loss and gradient at the step it accepts; the
    loop takes those instead of evaluating the same point again.  Against the loop that
    evaluates every iterate itself: the same iterates, losses and gradient norms (to
    round-off: two compiled programs), and one loss execution fewer per iteration after
    the first (whose values are checked against the loop's own evaluation)."""
    runs = {}
    for name in ("reuse", "evaluate"):
        if name == "evaluate":
            monkeypatch.setattr(calibrate, "_line_search_result",
                                lambda state, z, vg, reuse: (None, False))
        calls = []
        fit = calibrate.calibrate(_counted_rosenbrock(calls), {"a": -1.0, "b": 1.5},
                                  opt=calibrate.optimizer("lbfgs", 1.0), iterations=12,
                                  log=lambda m: None)
        jax.effects_barrier()
        runs[name] = (fit, len(calls))
    (fr, nr), (fe, ne) = runs["reuse"], runs["evaluate"]
    assert fr.iterations == fe.iterations == 12
    assert fr.history[-1]["loss"] < 0.05 * fr.history[0]["loss"]  # down the valley
    for a, b in zip(fr.history, fe.history):
        for k in ("loss", "grad_norm", "a", "b"):
            assert a[k] == pytest.approx(b[k], rel=1e-9, abs=1e-12), (a["iteration"], k)
    assert ne - nr == fr.iterations - 1, (ne, nr)


def test_lbfgs_first_step_has_unit_length():
    """unit_first_step scales the first update to length 1 and leaves later ones alone;
    in lbfgs(lr), the first trial step the line search gets is -lr g / |g|."""
    t = calibrate.unit_first_step()
    g = {"a": jnp.asarray(3e-4), "b": jnp.asarray(-4e-4)}
    state = t.init(g)
    u, state = t.update(g, state)
    assert float(u["a"]) == pytest.approx(0.6) and float(u["b"]) == pytest.approx(-0.8)
    u, state = t.update(g, state)
    assert float(u["a"]) == 3e-4 and float(u["b"]) == -4e-4
    seen = []

    def value_fn(z):
        jax.debug.callback(lambda a, b: seen.append((float(a), float(b))), z["a"], z["b"])
        return jnp.sum(jnp.stack([v for v in z.values()]) ** 2)

    z = {"a": jnp.asarray(0.0), "b": jnp.asarray(0.0)}
    opt = calibrate.lbfgs(0.5)
    opt.update(g, opt.init(z), z, value=jnp.asarray(0.0), grad=g, value_fn=value_fn)
    jax.effects_barrier()
    assert seen[0] == pytest.approx((-0.3, 0.4))


def test_a_fit_with_a_small_gradient_does_not_double_its_first_step():
    """L = 1e-4 ((a - 2)^2 + (b - 1)^2) from (0, 0), |g| = 4.5e-4: optax's first L-BFGS
    step is g itself (min(1, 1/|g|) g), and its line search doubles it about ten times
    before the curvature condition holds, a loss and gradient each time (each a whole
    run in a real fit).  A unit first step is accepted at its first trial."""
    def loss_for(calls):
        def loss_fn(th):
            jax.debug.callback(lambda: calls.append(1))
            return 1e-4 * ((th["a"] - 2.0) ** 2 + (th["b"] - 1.0) ** 2), jnp.uint8(0)
        return loss_fn

    counts = {}
    for name, opt in (("optax", optax.lbfgs()), ("jaxsph", calibrate.optimizer("lbfgs", 1.0))):
        calls = []
        fit = calibrate.calibrate(loss_for(calls), {"a": 0.0, "b": 0.0}, opt=opt,
                                  iterations=1, log=lambda m: None)
        jax.effects_barrier()
        counts[name] = len(calls)  # the first evaluation, the trials, the reuse check
        assert fit.history[-1]["loss"] < fit.history[0]["loss"]
    assert counts["jaxsph"] == 3, counts
    assert counts["optax"] >= 8, counts


def test_the_line_search_runs_the_compiled_loss_and_traces_it_once():
    """L-BFGS's update program calls the compiled value-and-grad for its trials
    (calibrate._on_host) instead of holding a traced copy of the loss: the loss is traced
    once in the whole fit (before, twice more, once per branch of the zoom line search's
    lax.cond, and a real loss is a whole simulation: 44 -> 18 s of compilation for the
    small Sod twin), and the fit takes the same iterates as a loop that evaluates every
    iterate itself."""
    traced = []

    def loss_fn(th):
        traced.append(1)
        a, b = th["a"], th["b"]
        return (1.0 - a) ** 2 + 10.0 * (b - a ** 2) ** 2, jnp.uint8(0)

    fit = calibrate.calibrate(loss_fn, {"a": -1.0, "b": 1.5},
                              opt=calibrate.optimizer("lbfgs", 1.0), iterations=30,
                              target=1e-12, log=lambda m: None)
    assert len(traced) == 1, len(traced)
    assert fit.reason == "target"
    assert fit.theta["a"] == pytest.approx(1.0, abs=1e-5)
    assert fit.theta["b"] == pytest.approx(1.0, abs=1e-5)


def test_fits_of_the_same_loss_compile_it_once():
    """A second fit of a loss marked ``memoise = True`` (as a calibration file's is) with
    the same transforms (another optimiser, as notebook 06 fits L-BFGS then Adam) reuses
    the first one's compiled value-and-grad: the loss is traced once for both, and the
    second reports (almost) no compile time (the small Sod twin: Adam after L-BFGS
    9.6 -> 3.5 s, compile 6.5 -> 0.1 s).  Other transforms or another loss function
    are other programs, and an unmarked loss, which may read data changed between fits,
    is traced for every fit."""
    from inverse.transforms import bounded
    traced = []

    def loss_fn(th):
        traced.append(1)
        return (th["a"] - 2.0) ** 2, jnp.uint8(0)

    loss_fn.memoise = True
    tr = {"a": bounded(-5.0, 5.0)}
    fits = [calibrate.calibrate(loss_fn, {"a": 0.0}, transforms=tr, opt=opt, iterations=40,
                                target=1e-14, log=lambda m: None)
            for opt in (calibrate.optimizer("lbfgs", 1.0), optax.adam(0.1))]
    assert len(traced) == 1, len(traced)
    assert fits[0].reason == "target" and fits[0].theta["a"] == pytest.approx(2.0, abs=1e-6)
    assert fits[1].history[0]["loss"] == pytest.approx(4.0, rel=1e-12)  # its own start
    assert fits[1].theta["a"] > 1.0  # and its own iterates: Adam at 0.1 per step in z
    calibrate.calibrate(loss_fn, {"a": 0.0}, transforms={"a": bounded(-6.0, 6.0)},
                        iterations=1, log=lambda m: None)
    assert len(traced) == 2, len(traced)
    again = lambda th: loss_fn(th)  # noqa: E731
    again.memoise = True
    calibrate.calibrate(again, {"a": 0.0}, transforms=tr, iterations=1, log=lambda m: None)
    assert len(traced) == 3, len(traced)
    # unmarked: a loss reading a target that changes between fits sees the new one
    target = [2.0]

    def reads_target(th):
        traced.append(1)
        return (th["a"] - target[0]) ** 2, jnp.uint8(0)

    for t in (2.0, 3.0):
        target[0] = t
        f = calibrate.calibrate(reads_target, {"a": 0.0}, transforms=tr, iterations=0,
                                log=lambda m: None)
        assert f.history[0]["loss"] == pytest.approx(t ** 2, rel=1e-12)
    assert len(traced) == 5, len(traced)


def test_a_chain_with_two_line_searches_evaluates_its_iterates_itself():
    """Two 'value' leaves in the optimiser state (optax.tree.get raises KeyError): the
    loop does not guess which is the iterate's, it evaluates the loss itself."""
    opt = optax.chain(optax.lbfgs(), optax.scale_by_zoom_linesearch(5))
    fit = calibrate.calibrate(lambda th: ((th["a"] - 2.0) ** 2, jnp.uint8(0)), {"a": 0.0},
                              opt=opt, iterations=5, target=1e-20, log=lambda m: None)
    assert fit.reason == "target" and fit.theta["a"] == pytest.approx(2.0, abs=1e-9)


def test_a_line_search_trial_that_trips_a_guard_is_too_long():
    """A trial step whose run raises a guard flag is a step too long for the line search
    (its loss +inf), not a point to accept: the fit of (a - 2)^2 with a guard above
    a = 1.8 goes on below 1.8 to its budget.  Before, the line search took the flagged
    minimum a = 2 at its second step, and the fit stopped there ('flags', keeping a = 1)."""
    def loss_fn(th):
        a = th["a"]
        return (a - 2.0) ** 2, (a > 1.8).astype(jnp.uint8)

    fit = calibrate.calibrate(loss_fn, {"a": 0.0}, opt=calibrate.optimizer("lbfgs", 1.0),
                              iterations=6, log=lambda m: None)
    assert fit.reason == "budget", fit.reason
    assert all(h["a"] <= 1.8 for h in fit.history)
    assert fit.theta["a"] > 1.5 and fit.loss < 0.25

@pytest.mark.parametrize("lower, upper, start, best", [(None, 1.5, 0.0, 1.0),
                                                      (0.5, None, 3.0, 1.0),
                                                      (None, 1.5, 1.4999, 1.0)])
def test_a_start_inside_a_single_bound_fits(lower, upper, start, best):
    """A start inside an upper bound alone (theta = upper - softplus(z), whose slope is
    negative) is a start like any other: the fit of (a - 1)^2 reaches a = 1.  Before,
    the start check read the negative slope as 'too close to its bound' and refused it."""
    fit = calibrate.calibrate(lambda th: ((th["a"] - 1.0) ** 2, jnp.uint8(0)), {"a": start},
                              transforms={"a": transforms.for_bounds(lower, upper)},
                              opt=calibrate.optimizer("lbfgs", 1.0), iterations=30,
                              target=1e-16, log=lambda m: None)
    assert fit.reason == "target", fit.reason
    assert fit.theta["a"] == pytest.approx(best, abs=1e-6)


def test_transforms_round_trip_and_respect_bounds():
    for t, vals in [(transforms.bounded(0.1, 3.0), [0.2, 1.0, 2.9]),
                    (transforms.positive(0.5), [0.6, 5.0]), (transforms.identity(), [-1.0, 2.0]),
                    (transforms.for_bounds(None, 2.0), [-3.0, 1.9])]:
        for v in vals:
            assert float(t.forward(t.inverse(jnp.asarray(v)))) == pytest.approx(v, rel=1e-10)
    b = transforms.bounded(0.1, 3.0)
    z = jnp.linspace(-50, 50, 11)
    th = b.forward(z)
    assert bool(jnp.all((th >= 0.1) & (th <= 3.0)))
    with pytest.raises(ValueError):
        transforms.bounded(1.0, 1.0)


def test_losses():
    p, r = jnp.array([1.0, 2.0, 5.0]), jnp.array([1.0, 1.0, 1.0])
    assert float(losses.get("l2")(p, r)) == pytest.approx((0 + 1 + 16) / 3)
    assert float(losses.get("l1")(p, r)) == pytest.approx((0 + 1 + 4) / 3)
    assert float(losses.get("huber", delta=1.0)(p, r)) == pytest.approx((0 + 0.5 + 3.5) / 3)
    with pytest.raises(KeyError, match="l2"):
        losses.get("l3")
    # (3,) against (3, 1) broadcast to 9 residuals, each prediction against every value
    with pytest.raises(ValueError, match=r"prediction shape \(3,\) differs from the "
                                         r"reference's \(3, 1\)"):
        losses.l2()(p, r[:, None])
    for bad in (lambda: losses.huber(delta=0.0), lambda: losses.l1(scale=-1.0)):
        with pytest.raises(ValueError, match="must be positive"):
            bad()


@pytest.mark.parametrize("lr", [0.0, -0.1, math.inf])
def test_an_optimizer_that_cannot_descend_is_refused(lr):
    """At learning rate 0 a fit never moves; below 0 it climbs (the CLI refused both, the
    API took them); at inf its first step is NaN."""
    with pytest.raises(ValueError, match=f"learning_rate must be positive and finite, got {lr}"):
        calibrate.optimizer("adam", lr)
    with pytest.raises(KeyError, match="unknown optimizer 'adma'"):
        calibrate.optimizer("adma", 0.1)


def test_set_overrides_follow_the_files_case_set(tmp_path):
    """``jaxsph calibrate FILE --set block.0.dx=...`` changes the scene after the file's own
    [case] set: the left block at half the resolution has half its particles."""
    f = tmp_path / "c.toml"
    f.write_text(f'[case]\nfile = "{ROOT}/cases/sod_shock_tube_1d.toml"\n'
                 f'set = {json.dumps(TINY_SOD)}\nt_end = 0.002\n'
                 '[parameters]\nalpha = { initial = 1.0 }\n[reference]\ntwin = { alpha = 0.5 }\n'
                 '[observable]\npoints = { lo = -0.4, hi = 0.4, n = 5 }\n')
    base = problem.load(f)
    coarse = problem.load(f, sets=["block.0.dx=0.0125"])
    def n_left(pb):  # fluid of the left block, (-0.5, 0)
        x = np.asarray(pb.model.scene.state.x[:, 0])
        return int(np.sum((x > -0.5) & (x < 0.0)))

    assert n_left(coarse) == n_left(base) // 2 > 0
    r = subprocess.run([sys.executable, "-m", "jaxsph.cli", "calibrate", str(f), "--set",
                        "block.0.nope=1"], capture_output=True, text=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": ROOT})
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "nope" in r.stderr, r.stderr
    # the scene's own file and key, once (was "case.file: case: <scene>: ...")
    assert f"c.toml: [case]: {ROOT}/cases/sod_shock_tube_1d.toml: block[0].nope" in r.stderr


def test_a_constant_fitted_without_bounds_stays_where_the_model_is_physical(tmp_path):
    """alpha with no bounds is fitted as alpha = softplus(z) (> 0, a scene file's rule):
    however far the optimiser steps z, alpha is not negative (anti-dissipation).  With an
    upper bound alone, the interval is (0, upper)."""
    f = tmp_path / "c.toml"
    f.write_text(f'[case]\nfile = "{ROOT}/cases/sod_shock_tube_1d.toml"\n'
                 f'set = {json.dumps(TINY_SOD)}\nt_end = 0.002\n'
                 '[parameters]\nalpha = { initial = 1.0 }\nbeta = { initial = 2.0, upper = 3.0 }\n'
                 '[reference]\ntwin = { alpha = 0.5, beta = 1.0 }\n'
                 '[observable]\npoints = { lo = -0.4, hi = 0.4, n = 5 }\n')
    pb = problem.load(f)
    for name, hi in (("alpha", None), ("beta", 3.0)):
        tr = pb.transforms[name]
        assert pb.bounds[name] == (0.0, hi)
        assert float(tr.forward(tr.inverse(pb.theta0[name]))) == pytest.approx(pb.theta0[name])
        for z in (-30.0, -5.0, 0.0, 30.0):
            theta = float(tr.forward(z))
            assert theta > 0.0 and (hi is None or theta < hi)


BAD = [
    ('[parameters]\nalpah = { initial = 1.0 }', "unknown parameter (did you mean 'alpha'?)"),
    ('[parameters]\nalpha = { initial = 1.0, lower = 2.0, upper = 0.5 }',
     "bounds: lower 2.0 must be below upper 0.5"),
    ('[parameters]\nalpha = { initial = 1.0 }\n[reference]\ncsv = "nope.csv"',
     "no such reference file"),
    # the gamma-law tube never reads c0: its gradient would be zero
    ('[parameters]\nc0 = { initial = 1.0 }\n[reference]\ntwin = { c0 = 2.0 }',
     "parameters: c0: not read by this scene's compiled step"),
    # outside the values a scene file accepts (jaxsph.state.PARAM_DOMAINS)
    ('[parameters]\nalpha = { initial = 1.0, lower = -1.0 }',
     "parameters.alpha: lower: alpha must be >= 0 (as in a scene file)"),
    ('[parameters]\nbeta = { initial = -0.5 }', "parameters.beta: initial: beta must be >= 0"),
    ('[parameters]\nbeta = { initial = 0.0 }', "initial value 0 is on beta's limit 0"),
    # a 1D tube has no floor for a surge front to run along
    ('[parameters]\nalpha = { initial = 1.0 }\n[reference]\ntwin = { alpha = 0.5 }\n'
     '[observable]\ntype = "front"\ntimes = { lo = 0.0, hi = 0.002, n = 3 }',
     "observable.type: the surge front needs a floor below the fluid (dim >= 2)"),
]
#: settings the loader would not read (each did nothing before: a typo ran 100
#: iterations, a bound was dropped, a probe took its points as times, vy read vx in 1D)
TWIN_A = '[parameters]\nalpha = { initial = 1.0 }\n[reference]\ntwin = { alpha = 0.6 }\n'
PTS = '[observable]\npoints = { lo = -0.4, hi = 0.4, n = 5 }\n'
IGNORED = [
    (TWIN_A + '[optimizer]\niteration = 2',
     "optimizer.iteration: unknown key (did you mean 'iterations'?)"),
    ('[parameters]\nalpha = { initial = 1.0, lowr = 0.05 }',
     "parameters.alpha.lowr: unknown key (did you mean 'lower'?)"),
    (TWIN_A + '[output]\nhistroy = "h.json"', "output.histroy: unknown key"),
    ('[parameters]\nalpha = { initial = 1.0 }\n[reference]\ntwin = { alpha = 0.6, c0 = 3.0 }\n'
     + PTS,
     "reference.twin: c0: not read by this scene's compiled step"),
    ('[parameters]\nalpha = { initial = 1.0 }\n[reference]\ntwin = { alpha = -0.6 }\n' + PTS,
     "reference.twin.alpha: alpha must be >= 0"),
    (TWIN_A + '[observable]\nfield = ["rho", "vy"]\npoints = { lo = -0.4, hi = 0.4, n = 5 }',
     "observable.field: 'vy' needs a scene of at least 2 dimensions; this one is 1D"),
    (TWIN_A + '[observable]\ntype = "probe"\npoint = [0.0]\ntimes = { lo = 0.001, hi = 0.002, '
     'n = 2 }\npoints = { lo = 0.001, hi = 0.002, n = 2 }',
     "observable.points: a probe observable does not read 'points' (only profile do)"),
    (TWIN_A + PTS + '[loss]\ntype = "huber"\ndelta = 0.0', "loss.delta: must be positive"),
    (TWIN_A + PTS + '[loss]\ntype = "l2"\ndelta = 0.1', "loss.delta: the l2 loss has no 'delta'"),
]
#: the tube's 4-row end walls hold variable h up to h_factor 2.0 (the scene file refuses 2.2)
BAD += [('[parameters]\nh_factor = { initial = 2.0, upper = 2.2 }',
         "parameters.h_factor: upper: h_factor 2.2 needs 5 rows of dummy particles"),
        ('[parameters]\nalpha = { initial = 1.0 }\n[reference]\ntwin = { alpha = 0.6, '
         'h_factor = 2.6 }\n[observable]\npoints = { lo = -0.4, hi = 0.4, n = 5 }',
         "reference.twin.h_factor: h_factor 2.6 needs 6 rows of dummy particles")]
#: a constant-h Taylor-Green scene: h_factor above h_max/dx (1.3) would miss pairs
TG_BAD = [
    ('[parameters]\nh_factor = { initial = 1.4 }', "parameters.h_factor: initial: "
     "h_factor 1.4 gives h = 0.14, above the h_max 0.13"),
    ('[parameters]\nh_factor = { initial = 1.2, lower = 1.0, upper = 1.6 }',
     "parameters.h_factor: upper: h_factor 1.6"),
    # a lower bound whose kernel support misses dx: the fit could reach it (unchecked)
    ('[parameters]\nh_factor = { initial = 1.2, lower = 0.3, upper = 1.3 }',
     "parameters.h_factor: lower: h_factor 0.3 gives a kernel support kappa h = 0.09"),
    # a 1D grid in 2D used to be paired into n/2 points (x, y) without a word
    ('[parameters]\nh_factor = { initial = 1.2 }\n[reference]\ntwin = { h_factor = 1.25 }\n'
     '[observable]\nfield = "vx"\npoints = { lo = 0.1, hi = 0.9, n = 10 }',
     "observable.points: {lo, hi, n} spans one axis; in 2D give the points as a list of [x, y]"),
]


@pytest.mark.parametrize("body,message", BAD + TG_BAD + IGNORED,
                         ids=["name", "bounds", "csv", "unread", "negative_lower",
                              "negative_initial", "initial_on_limit", "front_1d", "h_walls", "twin_h_walls",
                              "h_initial",
                              "h_upper", "h_lower_support", "grid_2d", "key_typo", "bound_typo", "output_typo",
                              "twin_unread", "twin_negative", "vy_in_1d", "probe_points",
                              "huber_delta", "l2_delta"])
def test_bad_calibration_file_one_line_exit_2(tmp_path, capsys, body, message):
    """Each refused in ``jaxsph calibrate`` (its main, in this process; the command in a
    process of its own: test_set_overrides_follow_the_files_case_set)."""
    f = tmp_path / "c.toml"
    if body in dict(TG_BAD):
        case = (f'[case]\nfile = "{ROOT}/cases/taylor_green_2d.toml"\n'
                'set = ["block.0.dx=0.1"]\nt_end = 0.002\n')
    else:
        case = (f'[case]\nfile = "{ROOT}/cases/sod_shock_tube_1d.toml"\n'
                f'set = {json.dumps(TINY_SOD)}\nt_end = 0.002\n')
    f.write_text(f'{case}{body}\n')
    rc, _, err = jaxsph_main(capsys, "calibrate", str(f))
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxsph: error: "), err
    assert message in lines[0]


#: values that ran, or gave a traceback (user testing, 12-24)
NONSENSE = [
    ('[parameters]\nalpha = { initial = 0.0, perturb = { field = "v", shape = ["0"] } }',
     "parameters.alpha: 'alpha' is a model constant"),  # it also set the AV alpha (to 0)
    (TWIN_A + '[observable]\npoints = { lo = nan, hi = 0.2, n = 5 }',
     "observable.points.lo: must be finite, got nan"),
    ('[parameters]\nalpha = { initial = 1.0 }\n[reference]\ncsv = "nope.csv"\n'
     'scale = [nan, 1.0]', "reference.scale: give two non-zero numbers"),
    (TWIN_A + '[observable]\nfield = 5\npoints = { lo = -0.4, hi = 0.4, n = 5 }',
     "observable.field: give a field name or a list of them, got 5"),
    ('[parameters]\nalpha = { initial = 1.0 }\n[reference]\ncsv = 5',
     "reference.csv: give the CSV file's path as a string, got 5"),
    ('[parameters]\nalpha = { initial = 1.0 }\n[reference]\ncsv = "."', "is a directory"),
    ('[parameters]\nA = { initial = 0.0, perturb = { field = "v", shape = [] } }',
     "parameters.A: perturb.shape needs 1 component(s) for 'v'"),
    ('[parameters]\nA = { initial = 0.0, perturb = { field = "rho", shape = ["x", "x*x"] } }',
     "parameters.A: perturb.shape needs 1 component(s) for 'rho'"),
    ('[parameters]\nalpha = { initial = 1.0, lower = nan }', "lower must be a number, got nan"),
    ('[parameters]\nalpha = { initial = true }', "initial must be a number, got True"),
    (TWIN_A + PTS + '[loss]\ntype = "l2"\nscale = inf', "loss.scale: must be finite, got inf"),
    (TWIN_A + PTS + '[optimizer]\nrtol = -0.5', "optimizer.rtol: must be >= 0, got -0.5"),
    (TWIN_A + '[observable]\ntype = "probe"\npoint = [true]\ntimes = [0.002]',
     "observable.point: give the probe's 1 coordinates, got [True]"),
    (TWIN_A + PTS + '[optimizer]\ntarget = nan', "optimizer.target: must be finite, got nan"),
    ('[parameters]\nalpha = { initial = 1.0 }\n[reference]\ntwin = { alpha = 1.0 }\n' + PTS,
     "reference.twin: the twin's values {'alpha': 1.0} are the fit's start"),
]


@pytest.mark.parametrize("body,message", NONSENSE, ids=[
    "perturb_named_alpha", "nan_point", "nan_scale", "field_number", "csv_number",
    "csv_directory", "perturb_no_shape", "perturb_two_for_rho", "nan_lower", "bool_initial",
    "inf_loss_scale", "negative_rtol", "probe_point_bool", "nan_target", "twin_is_start"])
def test_nonsense_in_a_calibration_file_is_refused(tmp_path, capsys, body, message):
    test_bad_calibration_file_one_line_exit_2(tmp_path, capsys, body, message)


def test_nonsense_outside_the_table_is_refused(tmp_path, capsys):
    """A [case] t_end of inf (plan_steps' OverflowError), parameters = 5, a one-column or
    non-UTF-8 CSV and a directory as the file gave tracebacks; a zero front tau a NaN
    twin and a fit against it; an infinite upper bound read '(at its bound)'."""
    from inverse.problem import CalibrationError, loads
    with pytest.raises(CalibrationError, match="case.t_end: must be finite, got inf"):
        problem.load(TWIN, {"case.set": TINY_SOD, "case.t_end": math.inf})
    with pytest.raises(CalibrationError, match=r"parameters: must be a table \[parameters\]"):
        loads("parameters = 5\n")
    for name, data in (("one.csv", "x\n0.1\n0.2\n".encode()),
                       ("latin.csv", "x,T \xb0C\n0.1,1\n".encode("latin-1"))):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(CalibrationError, match="one column|cannot read"):
            problem.read_csv(tmp_path / name)
    with pytest.raises(CalibrationError, match="is a directory, not a calibration file"):
        problem.load(tmp_path)
    front = os.path.join(ROOT, "cases", "calibrate_dam_break_front.toml")
    with pytest.raises(CalibrationError, match="observable.tau: must be a positive length"):
        problem.load(front, {"observable.tau": 0.0})
    with pytest.raises(CalibrationError, match="observable.floor: 10 is outside the domain"):
        problem.load(front, {"observable.floor": 10.0})
    fit = calibrate.Fit(theta={"a": 0.5}, loss=0.0, iterations=1, reason="target",
                        initial_loss=1.0, history=[], compile_s=0.0, run_s=0.0)
    assert "(at its bound)" not in calibrate.report(fit, bounds={"a": (0.05, math.inf)})
    assert "(at its bound)" in calibrate.report(fit, bounds={"a": (0.05, 0.5)})
    # small constants: 1.5e-3 is not at a bound of 1e-3 (an absolute 1e-3 said it was),
    # nor 5e-4 in [1e-4, 1e-2]; 1.00001e-3 is
    for v, b in ((1.5e-3, (1e-3, 0.1)), (5e-4, (1e-4, 1e-2)), (1.5e-3, (1e-3, None))):
        small = dataclasses.replace(fit, theta={"mu": v}, history=[{"mu": 0.01}])
        assert "(at its bound)" not in calibrate.report(small, bounds={"mu": b}), (v, b)
    small = dataclasses.replace(fit, theta={"mu": 1.00001e-3}, history=[{"mu": 0.01}])
    assert "(at its bound)" in calibrate.report(small, bounds={"mu": (1e-3, None)})
    with pytest.raises(calibrate.StartError, match="5.0 is outside its bounds"):
        calibrate.calibrate(lambda th: ((th["a"] - 0.5) ** 2, jnp.zeros((), jnp.uint8)),
                            {"a": 5.0}, transforms={"a": transforms.bounded(0.0, 1.0)},
                            iterations=1, log=lambda m: None)
    with pytest.raises(ValueError, match="scale must be positive and finite"):
        losses.l2(scale=math.inf)


def test_a_start_that_fails_reports_no_fit():
    """A start that trips the guards was listed as 'fitted' beside a NaN loss."""
    loss = lambda th: ((th["a"] - 3.0) ** 2, jnp.asarray(2, jnp.uint8))  # noqa: E731
    fit = calibrate.calibrate(loss, {"a": 80.0}, iterations=3, log=lambda m: None)
    assert fit.reason == "flags" and not fit.history
    assert calibrate.report(fit).startswith("no fit: the start (a = 80) already fails")


def test_progress_lines_every_n_iterations_after_a_pause_and_at_the_end():
    """Iteration 0, every log_every-th, and the last (the budget's, here 15) always; with
    log_seconds = 0 (every iteration of a fit whose iterations take minutes) each one."""
    loss = lambda th: ((th["a"] - 3.0) ** 2, jnp.zeros((), jnp.uint8))  # noqa: E731
    for seconds, expect in ((1e9, [0, 10, 15]), (0.0, list(range(16)))):
        lines = []
        fit = calibrate.calibrate(loss, {"a": 1.0}, opt=calibrate.optimizer("sgd", 0.01),
                                  iterations=15, log=lines.append, log_seconds=seconds)
        assert fit.reason == "budget" and fit.iterations == 15
        assert [int(ln.split()[1].split("/")[0]) for ln in lines] == expect, lines
        assert all(ln.split()[1].endswith("/15") for ln in lines)
    with pytest.raises(ValueError, match="iterations must be >= 0"):
        calibrate.calibrate(loss, {"a": 1.0}, iterations=-1)


def test_cli_refuses_before_the_fit_what_would_fail_or_mislead_after_it(tmp_path, capsys):
    """A history path in a missing directory (found after a 34-minute fit before), a
    negative budget (ran, printed loss nan, exit 0), and --set time.t_end on a file whose
    [case] t_end sets the run's length (accepted, ignored, and it changed dt): one line,
    exit 2, nothing compiled.  --t-end is the way to shorten the run."""
    f = tmp_path / "c.toml"
    f.write_text(f'[case]\nfile = "{ROOT}/cases/sod_shock_tube_1d.toml"\n'
                 f'set = {json.dumps(TINY_SOD)}\nt_end = 0.002\n'
                 '[parameters]\nalpha = { initial = 1.0 }\n[reference]\ntwin = { alpha = 0.5 }\n'
                 '[observable]\npoints = { lo = -0.4, hi = 0.4, n = 5 }\n')
    missing = tmp_path / "nodir" / "h.json"
    earlier = tmp_path / "h.json"
    earlier.write_text("an earlier fit's history")
    for args, why in (
            (["--history", str(missing)], f"{missing}: cannot write output: directory "
                                          f"{missing.parent} does not exist"),
            # was overwritten without a word
            (["--history", str(earlier)], f"{earlier}: output file exists; pass --overwrite "
                                          "to replace it"),
            # was written as JSON under any name
            (["--history", str(tmp_path / "h.txt")], "h.txt: this output is written as JSON "
                                                     "or HDF5: give a file name ending in "
                                                     ".json or .h5 or .hdf5"),
            (["--iterations", "-1"], "--iterations must be >= 0, got -1"),
            (["--set", "time.t_end=0.001"], "case.t_end: the run's length is [case] t_end "
                                            "(or --t-end) here, not the scene's time.t_end: "
                                            "drop --set time.t_end")):
        rc, _, err = jaxsph_main(capsys, "calibrate", str(f), *args)
        assert rc == 2 and len(err.strip().splitlines()) == 1, err
        assert why in err and "iter " not in err, err
    assert earlier.read_text() == "an earlier fit's history"
    # the file's own [output] history too, before anything is loaded or run (it was
    # refused after the twin reference had run: minutes for a dam break)
    g = tmp_path / "g.toml"
    g.write_text(f.read_text() + f'[output]\nhistory = "{earlier}"\n[loss]\ntype = "l3"\n')
    rc, _, err = jaxsph_main(capsys, "calibrate", str(g))
    assert rc == 2 and err.splitlines() == [
        f"jaxsph: error: {g}: output.history: {earlier}: output file exists; pass "
        f"--overwrite to replace it"]
    rc, _, err = jaxsph_main(capsys, "calibrate", str(f), "--t-end", "0.001", "--iterations",
                             "0", "--history", str(earlier), "--overwrite")
    assert rc == 0, err
    hist = json.loads(earlier.read_text())
    assert hist["iterations"] == 0 and len(hist["history"]) == 1
    # the HDF5 history holds the same record (it lacked the initial loss, the iteration
    # counts, the twin's truth and the timings)
    rc, _, err = jaxsph_main(capsys, "calibrate", str(f), "--t-end", "0.001", "--iterations",
                             "0", "--history", str(tmp_path / "h.h5"))
    assert rc == 0, err
    import h5py
    with h5py.File(tmp_path / "h.h5") as h:
        for k in ("loss", "reason", "iterations", "best_iteration", "initial_loss"):
            assert h.attrs[k] == hist[k], k
        assert h.attrs["truth_alpha"] == hist["truth"]["alpha"] == 0.5
        assert h.attrs["fitted_alpha"] == hist["theta"]["alpha"]
        assert list(h.attrs["parameters"]) == hist["parameters"] == ["alpha"]
        assert h.attrs["compile_s"] > 0 and h.attrs["run_s"] > 0
        assert h.attrs["gradient"] == hist["gradient"] == "forward"  # one constant
        np.testing.assert_array_equal(h["history/loss"][:], [e["loss"] for e in hist["history"]])
    pb = problem.load(f, {"case.t_end": 0.001})
    assert pb.model.n_steps * float(pb.model.scene.params.dt) == pytest.approx(0.001)
    assert f"{pb.model.n_steps} steps" in err.splitlines()[0]
    assert err.splitlines()[0].endswith("forward-mode gradient (one jvp per fitted constant)")


def test_a_json_history_is_strict_json_after_a_non_finite_loss(tmp_path):
    """A fit whose first loss is NaN has NaN initial and best losses: the JSON history
    writes them as null (it wrote a bare NaN, which strict JSON readers refuse)."""
    from types import SimpleNamespace
    from inverse.cli import _write_history
    loss = lambda th: (jnp.nan * th["a"], jnp.zeros((), jnp.uint8))  # noqa: E731
    fit = calibrate.calibrate(loss, {"a": 1.0}, iterations=3, log=lambda m: None)
    assert fit.reason == "flags" and math.isnan(fit.initial_loss)
    path = tmp_path / "h.json"
    _write_history(str(path), fit, SimpleNamespace(path="c.toml", truth=None, names=("a",)))
    d = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"bare {c}"))
    assert d["initial_loss"] is None and d["loss"] is None and d["reason"] == "flags"


def test_the_fit_is_the_lowest_loss_evaluated_not_the_last():
    """Adam at a large rate overshoots (a - 3)^2 and climbs back out: the result is the
    best iterate of the history, with its iteration, and the report says so."""
    loss = lambda th: ((th["a"] - 3.0) ** 2, jnp.zeros((), jnp.uint8))  # noqa: E731
    fit = calibrate.calibrate(loss, {"a": 0.0}, opt=calibrate.optimizer("adam", 1.0),
                              iterations=8, log=lambda m: None)
    losses_ = [h["loss"] for h in fit.history]
    k = int(np.argmin(losses_))
    assert k != len(losses_) - 1, losses_  # the case is one where the last is not the best
    assert fit.loss == losses_[k] and fit.best_iteration == k and fit.iterations == 8
    assert fit.theta["a"] == fit.history[k]["a"]
    assert f"(the lowest, at iteration {k})" in calibrate.report(fit)


def test_a_non_finite_gradient_stops_the_fit_where_it_appears():
    """A finite loss with a NaN gradient (0 x the infinite slope of sqrt|a - 1| at a = 1)
    stops at that iteration as 'flags', and says which, instead of stepping to NaN."""
    loss = lambda th: ((th["a"] - 3.0) ** 2 + 0.0 * jnp.sqrt(jnp.abs(th["a"] - 1.0)),  # noqa
                       jnp.zeros((), jnp.uint8))
    lines = []
    fit = calibrate.calibrate(loss, {"a": 1.0}, iterations=5, log=lines.append)
    assert fit.reason == "flags" and not fit.history
    assert any("|grad| nan at iteration 0" in ln for ln in lines), lines


def test_a_fit_stopped_by_guard_flags_names_the_iterate_that_tripped_them(tmp_path):
    """The run 'blows up' (flags 2, non-finite) for a > 2 on the way to 3: the log line,
    fit.failed and the history file give that iterate's value (they gave only the flags,
    and the history only the good iterates before it)."""
    from types import SimpleNamespace
    from inverse.cli import _write_history
    loss = lambda th: ((th["a"] - 3.0) ** 2,  # noqa: E731
                       jnp.where(th["a"] > 2.0, 2, 0).astype(jnp.uint8))
    lines = []
    fit = calibrate.calibrate(loss, {"a": 0.0}, opt=calibrate.optimizer("adam", 0.7),
                              iterations=10, log=lines.append)
    assert fit.reason == "flags" and fit.failed["flags"] == 2
    a = fit.failed["a"]
    assert a > 2.0 and all(h["a"] <= 2.0 for h in fit.history)
    assert fit.failed["iteration"] == fit.history[-1]["iteration"] + 1
    assert any(f"at iteration {fit.failed['iteration']} (a = {a:.6g})" in ln
               for ln in lines), lines
    path = tmp_path / "h.json"
    _write_history(str(path), fit, SimpleNamespace(path="c.toml", truth=None, names=("a",)))
    assert json.loads(path.read_text())["failed"]["a"] == pytest.approx(a)
    import h5py
    _write_history(str(tmp_path / "h.h5"), fit, SimpleNamespace(path="c.toml", truth=None,
                                                                names=("a",)))
    with h5py.File(tmp_path / "h.h5") as f:
        assert f.attrs["failed_a"] == pytest.approx(a) and f.attrs["failed_flags"] == 2


def test_an_iterate_above_its_time_step_limit_is_flagged(tmp_path, capsys):
    """Every iterate runs the scene's dt (set for alpha 1, beta 2). With alpha 6, beta 20
    the tube's flow tightens the viscous limit below it (1.5x, the sweep test's member):
    the run sets DT_LIMIT, where ``jaxsph run`` at that dt stops on its re-check; it ran
    on unflagged. With time.allow_dt_above_limit it is not flagged; a twin there is
    refused with what to change."""
    from jaxsph.scene import load as load_scene
    from jaxsph.simulate import DT_LIMIT, Simulation, SimulationError
    sets = TINY_SOD
    pb = problem.load(TWIN, {"case.set": sets, "case.t_end": 0.02, "case.checkpoint": "none"})
    predict = jax.jit(pb.predict)
    assert int(predict({"alpha": 1.0, "beta": 2.0})[1]) == 0
    assert int(predict({"alpha": 6.0, "beta": 20.0})[1]) == DT_LIMIT
    sc = pb.model.scene
    p = dataclasses.replace(sc.params, alpha=jnp.asarray(6.0, sc.params.alpha.dtype),
                            beta=jnp.asarray(20.0, sc.params.alpha.dtype))
    sim = Simulation(sc.cfg, sc.state, p, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, check_dt=True, log=lambda m: None)
    with pytest.raises(SimulationError, match="time-step limit"):
        sim.run()
    allowed = problem.load(TWIN, {"case.set": sets + ["time.allow_dt_above_limit=true"],
                                  "case.t_end": 0.02, "case.checkpoint": "none"})
    assert int(jax.jit(allowed.predict)({"alpha": 6.0, "beta": 20.0})[1]) == 0
    assert load_scene(os.path.join(ROOT, "cases", "sod_shock_tube_1d.toml"), sets).dt == \
        pytest.approx(float(sc.dt), rel=1e-12)  # the model's dt is the scene's
    text = open(TWIN).read().replace('file = "sod_shock_tube_1d.toml"',
                                     f'file = "{ROOT}/cases/sod_shock_tube_1d.toml"')
    assert "twin = { alpha = 0.6, beta = 1.4 }" in text
    f = tmp_path / "c.toml"
    f.write_text(text.replace("twin = { alpha = 0.6, beta = 1.4 }",
                              "twin = { alpha = 6.0, beta = 20.0 }")
                 .replace("upper = 4.0", "upper = 8.0").replace("upper = 6.0", "upper = 30.0"))
    rc, _, err = jaxsph_main(capsys, "calibrate", str(f), "--set", sets[0], "--set", sets[1],
                             "--set", sets[2], "--set", sets[3], "--t-end", "0.02")
    assert rc == 2 and "guard flags 256 (dt above a time-step limit of the flow)" in err, err
    assert "lower time.cfl (or time.dt) in [case] set" in err, err


def test_a_riemann_x0_outside_the_fluid_is_refused(tmp_path, capsys):
    """x0 = 5 beyond the tube (-0.5 to 0.5) made the 'exact' reference one state
    everywhere, and the fit ran against it."""
    case = os.path.join(ROOT, "cases", "calibrate_sod_riemann.toml")
    text = open(case).read().replace('file = "sod_shock_tube_1d.toml"',
                                     f'file = "{ROOT}/cases/sod_shock_tube_1d.toml"')
    assert "gamma = 1.4, x0 = 0.0 }" in text
    f = tmp_path / "c.toml"
    f.write_text(text.replace("gamma = 1.4, x0 = 0.0 }", "gamma = 1.4, x0 = 5.0 }"))
    rc, _, err = jaxsph_main(capsys, "calibrate", str(f))
    assert rc == 2 and "reference.riemann.x0: x0 = 5 is not inside the fluid" in err, err


@pytest.mark.parametrize("old,new,sets,message", [
    ("gamma = 1.4, x0", "gamma = 1.67, x0", [],
     "reference.riemann.gamma: gamma = 1.67, but the scene's gas has gamma = 1.4"),
    ("left = [1.0, 0.0, 1.0]", "left = [2.0, 0.0, 3.0]", [],
     "reference.riemann.left: the left state [rho, u, p] = [2.0, 0.0, 3.0] is not the "
     "scene's: 792 of its 792 fluid particles left of x0 = 0 (beyond 2 kappa h) differ, "
     "the first at x = -0.499688 with [1.0, 0.0, 1.0]"),
    # a short coarse tube: 2 kappa h_max (the coarse walls' 0.6) left nothing to check,
    # and a wrong left state ran; each particle's own 2 kappa h leaves 72 of 80
    ("left = [1.0, 0.0, 1.0]", "left = [2.0, 0.0, 3.0]", _set_args(TINY_SOD),
     "reference.riemann.left: the left state [rho, u, p] = [2.0, 0.0, 3.0] is not the "
     "scene's: 72 of its 72 fluid particles left of x0 = 0 (beyond 2 kappa h) differ"),
    # a side too coarse to hold a particle beyond 2 kappa h: refused, not passed unchecked
    ("", "", _set_args(TINY_SOD[:1] + ["block.1.dx=0.125"] + TINY_SOD[2:]),
     "reference.riemann.right: the right state cannot be checked against the scene: no "
     "fluid particle right of x0 = 0 lies beyond 2 kappa h of it (2 kappa h = 1 there, "
     "the farthest particle at 0.4375)"),
    ("right = [0.125, 0.0, 0.1]", "right = [0.125, 0.5, 0.1]", [],
     "reference.riemann.right: the right state [rho, u, p] = [0.125, 0.5, 0.1] is not"),
    # the diaphragm misplaced: a median per side still saw the left state left of 0.3
    ("x0 = 0.0 }", "x0 = 0.3 }", [],
     "reference.riemann.left: the left state [rho, u, p] = [1.0, 0.0, 1.0] is not the "
     "scene's: 52 of its 852 fluid particles left of x0 = 0.3"),
    # gamma fitted: the scene's is the start, the reference must say the truth's
    ("beta = { initial = 2.0, lower = 0.05, upper = 6.0 }\n\n[reference]\nriemann = { "
     "left = [1.0, 0.0, 1.0], right = [0.125, 0.0, 0.1], gamma = 1.4, x0 = 0.0 }",
     "gamma = { initial = 1.6, lower = 1.1, upper = 2.0 }\n\n[reference]\nriemann = { "
     "left = [1.0, 0.0, 1.0], right = [0.125, 0.0, 0.1], x0 = 0.0 }", [],
     "reference.riemann.gamma: gamma is fitted, so the scene's gamma is only its start"),
    # the scene's gas changed, the file's gamma left as it was
    ("", "", ["--set", "eos.gamma=1.6667"],
     "reference.riemann.gamma: gamma = 1.4, but the scene's gas has gamma = 1.6667"),
], ids=["gamma", "left", "left-coarse", "unchecked", "right", "x0", "gamma-fitted",
        "scene-gamma"])
def test_a_riemann_reference_of_another_problem_is_refused(tmp_path, capsys, old, new,
                                                           sets, message):
    """The exact solution's states and gamma were never compared with the scene's: a
    reference for gamma 1.67, or for a left state rho 2, p 3, fitted the Sod tube with
    exit 0 (an audit, 12-24)."""
    case = os.path.join(ROOT, "cases", "calibrate_sod_riemann.toml")
    text = open(case).read().replace('file = "sod_shock_tube_1d.toml"',
                                     f'file = "{ROOT}/cases/sod_shock_tube_1d.toml"')
    assert old in text
    f = tmp_path / "c.toml"
    f.write_text(text.replace(old, new) if old else text)
    rc, _, err = jaxsph_main(capsys, "calibrate", str(f), *sets)
    assert rc == 2 and message in err, err


def test_a_riemann_reference_for_a_gas_that_is_not_gamma_law_is_refused():
    """The exact solution was sampled for gamma = 1.4 whatever the scene's EOS (an
    audit, 12-24): the isothermal tube (ideal_gas, p = (rho - rho0) R_u T / M) fitted
    against the gamma-law gas's solution without a word."""
    text = (f'[case]\nfile = "{ROOT}/cases/isothermal_shock_tube_1d.toml"\n'
            "[parameters]\nalpha = { initial = 1.0 }\n[reference]\nriemann = { "
            "left = [1.0, 0.0, 1.0], right = [0.125, 0.0, 0.125] }\n[observable]\n"
            'type = "profile"\nfield = ["rho"]\npoints = { lo = -0.4, hi = 0.4, n = 9 }\n')
    with pytest.raises(problem.CalibrationError) as e:
        problem.loads(text, file="c.toml", base=ROOT)
    assert ("c.toml: reference.riemann: the exact Riemann solution (jaxsph.exact.riemann) "
            "is a gamma-law gas's, p = (gamma - 1) rho e; the scene's EOS is 'ideal_gas': "
            "the exact solution would be another problem's (jaxsph.exact.isothermal.sample"
            in str(e.value)), str(e.value)


def test_a_riemann_gamma_defaults_to_the_scenes():
    """Without gamma the exact solution takes the scene's (it took 1.4 whatever the gas):
    the reference of a gamma = 5/3 tube is that gas's solution."""
    from jaxsph.exact import sample
    case = os.path.join(ROOT, "cases", "calibrate_sod_riemann.toml")
    raw = open(case).read()
    text = raw.replace('file = "sod_shock_tube_1d.toml"',
                       f'file = "{ROOT}/cases/sod_shock_tube_1d.toml"').replace(
        "gamma = 1.4, x0", "x0")
    pb = problem.loads(text, file="c.toml", base=ROOT, sets=["eos.gamma=1.6666667"] + TINY_SOD)
    x = np.linspace(-0.4, 0.4, 161)
    sol = sample((1.0, 0.0, 1.0), (0.125, 0.0, 0.1), x, 0.2, gamma=1.6666667, x0=0.0)
    np.testing.assert_allclose(pb.reference, np.concatenate([sol["rho"], sol["u"]]),
                               rtol=1e-6)


def test_a_twin_that_outruns_the_skin_is_refused_with_what_to_change(tmp_path, capsys):
    """A = 3 throws the Taylor-Green particles past half the skin within a block. jaxsph
    run would shorten its blocks; a fit's run is traced with them fixed, so the refusal
    now says which setting to change (it gave only the flag's name)."""
    case = os.path.join(ROOT, "cases", "calibrate_tg_initial_velocity.toml")
    text = open(case).read().replace('file = "taylor_green_2d.toml"',
                                     f'file = "{ROOT}/cases/taylor_green_2d.toml"')
    f = tmp_path / "c.toml"
    f.write_text(text.replace("twin = { A = 0.1 }", "twin = { A = 3.0 }")
                 .replace("lower = -0.5, upper = 0.5", "lower = -5.0, upper = 5.0"))
    rc, _, err = jaxsph_main(capsys, "calibrate", str(f))
    # and 3x the velocities put dt above the flow's limit (DT_LIMIT, 256)
    assert rc == 2 and "reference.twin: the twin run tripped guard flags 260 (particle moved " \
                       "more than half the skin within a block, dt above a time-step limit " \
                       "of the flow)" in err, err
    assert "set a smaller sph.rebuild_every or a larger sph.skin in [case] set" in err


def test_a_start_that_rounds_onto_its_bound_is_refused():
    """A start 1e-9 (relative) below the upper bound 4: d theta/dz ~ 1e-9, so the fit could
    not move it; in float32 (a process of its own) 3.9999999 even rounds onto the bound,
    z = inf, and the fit stopped at once with reason 'gradient'.  Both refused."""
    loss = lambda th: ((th["a"] - 1.0) ** 2, jnp.zeros((), jnp.uint8))  # noqa: E731
    with pytest.raises(ValueError, match="a: the initial value .* too close to its bound"):
        calibrate.calibrate(loss, {"a": 4.0 - 4e-9},
                            transforms={"a": transforms.bounded(0.05, 4.0)},
                            iterations=5, log=lambda m: None)
    fit = calibrate.calibrate(loss, {"a": 3.9}, transforms={"a": transforms.bounded(0.05, 4.0)},
                              iterations=5, log=lambda m: None)
    assert fit.loss < fit.initial_loss  # a start inside still moves
    code = ("import jax.numpy as jnp\nfrom inverse import calibrate, transforms\n"
            "loss = lambda th: ((th['a'] - 1.0) ** 2, jnp.zeros((), jnp.uint8))\n"
            "try:\n    calibrate.calibrate(loss, {'a': 3.9999999}, transforms={'a': "
            "transforms.bounded(0.05, 4.0)}, iterations=5, log=lambda m: None)\n"
            "except ValueError as e:\n    print(e)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": ROOT, "JAX_ENABLE_X64": "0"})
    assert "too close to its bound for float32" in r.stdout, (r.stdout, r.stderr)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_the_fit_with_its_history_and_report(tmp_path, signum):
    """Ctrl-C (or SIGTERM) during a long fit: the fit ends after the iteration in
    progress, prints the report of the best iterate so far, writes the history (reason
    'interrupted') and exits 128 + signal.  Before, it died with a KeyboardInterrupt
    traceback (SIGTERM: silently) and no history, after 140 iterations in the audit."""
    f = tmp_path / "c.toml"
    f.write_text(f'[case]\nfile = "{ROOT}/cases/sod_shock_tube_1d.toml"\n'
                 f'set = {json.dumps(TINY_SOD)}\nt_end = 0.002\n' + TWIN_A + PTS +
                 '[optimizer]\niterations = 100000\n')
    hist = tmp_path / "h.json"
    p = subprocess.Popen([sys.executable, "-m", "jaxsph.cli", "calibrate", str(f),
                          "--history", str(hist)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": ROOT})
    lines = []
    for line in p.stderr:  # wait for iteration 10's progress line, then signal
        lines.append(line)
        if line.startswith("iter   10/"):
            p.send_signal(signum)
            break
    out, err = p.communicate(timeout=120)
    err = "".join(lines) + err
    assert p.returncode == 128 + signum, err
    assert f"stopped by {signal.Signals(signum).name} after iteration" in err
    assert "Traceback" not in err and "stop: interrupted" in out, err
    h = json.loads(hist.read_text())
    assert h["reason"] == "interrupted" and 10 <= h["iterations"] < 100000
    assert len(h["history"]) == h["iterations"] + 1


CSV_OK = "x,rho\n-0.2,1.0\n0.0,0.6\n0.2,0.2\n"
INPUT = [  # (calibration body, reference CSV text, message); tracebacks or silent before
    ('[reference]\ncsv = "r.csv"', "x,rho\n", "reference.csv: ", "no data rows"),
    ('[reference]\ncsv = "r.csv"', "x,rho\n-0.2,1.0\n0.0,nan\n", "reference.csv: ",
     "data row 2: rho is nan"),
    ('[reference]\ncsv = "r.csv"\nscale = 2.0', CSV_OK, "reference.scale: ",
     "give two non-zero numbers"),
    ('[reference]\ncsv = "r.csv"\nscale = [1.0, 0.0]', CSV_OK, "reference.scale: ",
     "give two non-zero numbers"),
    ('[reference]\ncsv = "r.csv"\ncolumns = ["x"]', CSV_OK, "reference.columns: ",
     "give two column names"),
    # one column as coordinate and value: a fit of the column against itself, run
    ('[reference]\ncsv = "r.csv"\ncolumns = ["x", "x"]', CSV_OK, "reference.columns: ",
     "the coordinate and the value are one column ('x')"),
    ('[reference]\ntwin = { alpha = 0.6 }\n' + PTS + '[output]\nhistory = 5', None,
     "output.history: ", "expected str"),
    ('[reference]\ntwin = { alpha = 0.6 }\n[observable]\ntype = "probe"\npoint = [0.0, 1.0]\n'
     'times = { lo = 0.002, hi = 0.002, n = 1 }', None, "observable.point: ",
     "give the probe's 1 coordinates"),
    ('[reference]\ntwin = { alpha = 0.6 }\n[observable]\npoints = { lo = 5.0, hi = 6.0, n = 3 }',
     None, "observable.points: ", "point [5.0] is outside the domain"),
    # a CSV holds one value per row: two fields gave a loss error under 'parameters.',
    # after compiling
    ('[reference]\ncsv = "r.csv"\n[observable]\nfield = ["rho", "vx"]', CSV_OK, "reference.csv: ",
     "the reference holds 3 values (one per row), the profile observable gives 6"),
]
RIEMANN = '[reference]\nriemann = { %s }\n' + PTS
#: 12-22 audit: tracebacks (KeyError, ValueError, IndexError, AttributeError) or keys
#: that did nothing
INPUT += [
    (RIEMANN % "right = [0.125, 0, 0.1]", None, "reference.riemann.left: ",
     "give the left state as [rho, u, p], got None"),
    (RIEMANN % "left = [1, 0], right = [0.125, 0, 0.1]", None, "reference.riemann.left: ",
     "give the left state as [rho, u, p], got [1, 0]"),
    (RIEMANN % 'left = [1, 0, "p"], right = [0.125, 0, 0.1]', None,
     "reference.riemann.left: ", "expected a number, got 'p'"),
    (RIEMANN % "left = [1, 0, -1], right = [0.125, 0, 0.1]", None, "reference.riemann: ",
     "left state needs rho >= 0 and p >= 0"),
    ('[reference]\nriemann = { left = [1, 0, 1], right = [0.125, 0, 0.1] }\n[observable]\n'
     'type = "probe"\npoint = [0.0]\ntimes = { lo = 0.002, hi = 0.002, n = 1 }', None,
     "reference.riemann: ", "the exact Riemann solution is a 1D profile at t_end; this is "
     "a 1D probe"),
    ('[reference]\ntwin = { alpha = "x" }\n' + PTS, None, "reference.twin.alpha: ",
     "expected a number, got 'x'"),
    ('[reference]\ntwin = { alpha = 0.6 }\n[observable]\npoints = { lo = "a", hi = 0.4, n = 5 }',
     None, "observable.points.lo: ", "expected a number, got 'a'"),
    ('[reference]\ntwin = { alpha = 0.6 }\n[observable]\npoints = { lo = -0.4, hi = 0.4, n = 5, '
     'm = 2 }', None, "observable.points.m: ", "unknown key"),
    ('[reference]\ncsv = "r.csv"\n' + PTS, CSV_OK, "observable.points: ",
     "the CSV's coordinate column gives the points here"),
    ('[reference]\ntwin = { alpha = 0.6 }\ncolumns = ["x", "rho"]\n' + PTS, None,
     "reference.columns: ", "a twin reference has none"),
    ('[reference]\nriemann = { left = [1, 0, 1], right = [0.125, 0, 0.1] }\nscale = [1.0, 2.0]\n'
     + PTS, None, "reference.scale: ", "a riemann reference has none"),
    ('[reference]\ntwin = { alpha = 0.6 }\n[observable]\nfield = []\n'
     'points = { lo = -0.4, hi = 0.4, n = 5 }', None, "observable.field: ",
     "give at least one field"),  # a ValueError traceback when the loss was traced
    ('[reference]\ntwin = { }\n' + PTS, None, "reference.twin: ",
     "give the twin's parameter values"),  # the fit 'reached its target' at iteration 0
    ('[reference]\ntwin = { alpha = 0.6 }\n[observable]\npoints = { lo = -0.4, hi = 0.4, n = 1 }',
     None, "observable.points: ", "n = 1: give n >= 2 points from lo to hi"),
    # body lines before the first header continue [parameters]
    # a twin that fails: its flags named, not only their bit mask (34)
    ('A = { initial = 0.0, perturb = { field = "rho", shape = "1" } }\n[reference]\n'
     'twin = { alpha = 0.6, A = -2.0 }\n' + PTS, None, "reference.twin: ",
     "non-finite value or non-positive density"),
    ('A = { initial = 0.0, perturb = 1 }\n[reference]\ntwin = { alpha = 0.6 }\n' + PTS, None,
     "parameters.A.perturb: ", "must be a table, got 1"),
    ('A = { initial = 0.0, perturb = { field = "v", shape = "x", amplitude = 3 } }\n'
     '[reference]\ntwin = { alpha = 0.6 }\n' + PTS, None, "parameters.A.perturb.amplitude: ",
     "unknown key"),
]


@pytest.mark.parametrize("body,csv,key,message", INPUT,
                         ids=["csv_empty", "csv_nan", "scale_scalar", "scale_zero",
                              "columns_one", "columns_same", "history_number", "probe_point_dim",
                              "points_outside", "csv_two_fields", "riemann_no_left",
                              "riemann_pair", "riemann_string", "riemann_negative_p",
                              "riemann_probe", "twin_string", "points_string",
                              "points_extra_key", "csv_and_points", "twin_columns",
                              "riemann_scale", "field_empty", "twin_empty", "points_n1",
                              "twin_fails", "perturb_number", "perturb_extra_key"])
def test_bad_reference_or_observable_input_is_named(tmp_path, body, csv, key, message):
    """The audit's inputs that gave a traceback (empty CSV, scale = 2.0, one column, a
    number as the history, a 2D probe point in 1D) or a fit of nothing (a NaN in the
    reference, a zero scale, profile points outside the domain, where the
    interpolation is 0 whatever the parameters): each is now one error naming the key."""
    if csv is not None:
        (tmp_path / "r.csv").write_text(csv)
    text = (f'[case]\nfile = "{ROOT}/cases/sod_shock_tube_1d.toml"\n'
            f'set = {json.dumps(TINY_SOD)}\nt_end = 0.002\n'
            '[parameters]\nalpha = { initial = 1.0 }\n' + body + '\n')
    with pytest.raises(problem.CalibrationError) as e:
        problem.loads(text, file="c.toml", base=tmp_path)
    assert f"c.toml: {key}" in str(e.value) and message in str(e.value), str(e.value)


@pytest.mark.parametrize("name, lr", [("lbfgs", 1.0), ("adam", 0.05)])
def test_the_files_default_learning_rate_is_the_optimizers_own(name, lr):
    """Without learning_rate, lbfgs takes inverse.calibrate.lbfgs's unit first step (the
    file gave it 0.05 of one, 20 times shorter than the README's 'the line search picks
    the step'); the gradient optimisers keep 0.05."""
    text = (f'[case]\nfile = "{ROOT}/cases/sod_shock_tube_1d.toml"\n'
            f'set = {json.dumps(TINY_SOD)}\nt_end = 0.002\n'
            '[parameters]\nalpha = { initial = 1.0 }\n[reference]\ntwin = { alpha = 0.6 }\n'
            + PTS + f'[optimizer]\nname = "{name}"\n')
    assert problem.loads(text, file="c.toml").learning_rate == lr


@pytest.mark.parametrize("case,body,key,message", [
    # the front reads no field (it was validated, then ignored)
    ("dam", '[observable]\ntype = "front"\nfield = "vx"\ntimes = [0.05, 0.1]',
     "observable.field: ", "a front observable does not read 'field' (only profile and "
     "probe do)"),
    ("dam", '[observable]\ntype = "front"\nfloor = "abc"\ntimes = [0.05, 0.1]',
     "observable.floor: ", "expected a number, got 'abc'"),  # a ValueError traceback before
    # one coordinate column against (x, y) points: 17 Ghia rows failed to reshape (an even
    # count would have paired consecutive y values into points)
    ("tg", f'[reference]\ncsv = "{ROOT}/cases/reference/ghia_1982_re100_u_vertical_centreline.csv"',
     "reference.csv: ", "a CSV reference gives one coordinate per row"),
])
def test_bad_2d_observable_input_is_named(case, body, key, message):
    """The 2D refusals of the 12-22 audit: a key the front never read, a non-numeric
    front setting, and a CSV profile in 2D."""
    scene, sets = {"dam": ("dam_break_2d.toml", ["block.0.dx=0.01143", "block.1.dx=0.01143"]),
                   "tg": ("taylor_green_2d.toml", ["block.0.dx=0.1"])}[case]
    text = (f'[case]\nfile = "{ROOT}/cases/{scene}"\nset = {json.dumps(sets)}\n'
            f't_end = 0.1\nn_frames = 2\n[parameters]\n'
            f'{"alpha = { initial = 0.1 }" if case == "dam" else "mu = { initial = 0.02 }"}\n'
            + ("" if "[reference]" in body else '[reference]\ntwin = { alpha = 0.2 }\n')
            + body + "\n")
    with pytest.raises(problem.CalibrationError) as e:
        problem.loads(text, file="c.toml")
    assert f"c.toml: {key}" in str(e.value) and message in str(e.value), str(e.value)


@pytest.mark.parametrize("spec,message", [
    ("alpha=0.5:1.5:1", "N = 1 would run LO = 0.5 alone and drop HI = 1.5"),
    ("alpha=1:1:3", "LO = HI = 1: the 3 members would be the same run"),
    ("alpha=1,0.5,1", "1 is given twice")])
def test_a_sweep_spec_that_drops_or_repeats_members_is_refused(spec, message):
    from inverse import sweep
    with pytest.raises(sweep.SweepError, match=message):
        sweep.parse_param(spec)


def test_compile_hoisted_passes_the_closed_over_arrays_as_arguments():
    """inverse.programs: a function's closed-over arrays become arguments of the compiled
    program (a fit's state and reference were folded as constants: 1.4 to 2.6 s of XLA
    constant folding per program for the Sod tube's first summation density).  The
    result is jit's; the same program run with other arrays follows them, which a folded
    constant would not."""
    import jax
    import jax.numpy as jnp

    from inverse.programs import Hoisted, compile_hoisted
    data = jnp.linspace(0.0, 1.0, 1000)

    def f(z):
        return jnp.sum(jnp.sin(data) * z), {"top": jnp.max(data) + z}

    h = compile_hoisted(f, 2.0)
    got, want = h(3.0), jax.jit(f)(3.0)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-6)
    np.testing.assert_allclose(got[1]["top"], want[1]["top"], rtol=1e-6)
    assert [np.shape(a) for a in h.arrays] == [(1000,)]
    other = Hoisted(h.compiled, [2.0 * data])(3.0)
    np.testing.assert_allclose(other[0], jnp.sum(jnp.sin(2.0 * data) * 3.0), rtol=1e-6)
    np.testing.assert_allclose(other[1]["top"], 5.0, rtol=1e-6)


def test_a_twin_past_the_bounds_a_shape_that_is_not_finite_and_ragged_csvs_are_named(
        tmp_path):
    """An audit (12-24): a twin outside the fit's own bounds was fitted (it can never be
    reached); a perturbation shape log(x - 2) was blamed on the twin run ('non-finite
    value'); a short CSV row gave numpy's 'inhomogeneous shape' message, naming no row;
    a spreadsheet's byte-order mark read as part of the first column's name."""
    from inverse.problem import CalibrationError
    with pytest.raises(CalibrationError, match=r"reference.twin.alpha: 5 is outside the "
                                               r"fit's bounds for alpha \[0.05, 4\]"):
        problem.load(TWIN, {"case.set": TINY_SOD, "case.t_end": 0.03,
                            "reference.twin": {"alpha": 5.0, "beta": 1.4}})
    tg = os.path.join(ROOT, "cases", "calibrate_tg_initial_velocity.toml")
    text = open(tg).read()
    assert 'shape = ["0", "sin(2*pi*x)"]' in text
    text = text.replace('shape = ["0", "sin(2*pi*x)"]', 'shape = ["0", "log(x - 0.5)"]')
    with pytest.raises(CalibrationError, match=r"parameters.A.perturb.shape: not finite at "
                                               r"\d+ fluid particle\(s\), the first at x = "):
        problem.loads(text, file="c.toml", base=os.path.join(ROOT, "cases"))
    ragged = tmp_path / "ragged.csv"
    ragged.write_text("# a probe\nT,Z\n0.1,1.0\n0.2\n")
    with pytest.raises(CalibrationError, match=r"data row 2 has 1 values, the header 2 "
                                               r"columns: '0.2'"):
        problem.read_csv(ragged)
    words = tmp_path / "words.csv"
    words.write_text("T,Z\n0.1,one\n")
    with pytest.raises(CalibrationError, match=r"data row 1 is not numeric"):
        problem.read_csv(words)
    bom = tmp_path / "bom.csv"
    bom.write_text("\ufeffT,Z\n0.1,1.0\n0.2,2.0\n", encoding="utf-8")
    t, z = problem.read_csv(bom, ["T", "Z"])
    np.testing.assert_array_equal(t, [0.1, 0.2])
    np.testing.assert_array_equal(z, [1.0, 2.0])


def test_a_float32_scenes_perturbation_takes_a_float64_theta():
    """The fit's theta is float64 where x64 is on (as in these tests); a float32 scene's
    perturbation is added in the field's dtype, as its model constants are.  Before, the
    perturbed v became float64 and the scan refused its carry (TypeError); a Python
    float worked."""
    pb = problem.load(os.path.join(ROOT, "cases", "calibrate_tg_initial_velocity.toml"),
                      {"case.set": ["block.0.dx=0.1"]})  # the scene's own dtype, float32
    assert pb.model.scene.state.v.dtype == jnp.float32
    loss = jax.jit(pb.loss_fn)
    got, flags = loss({"A": jnp.asarray(0.05, jnp.float64)})
    want, _ = loss({"A": 0.05})
    assert int(flags) == 0 and got.dtype == jnp.float32 and float(got) == float(want)


@pytest.mark.parametrize("option,message", [
    (["--iterations", "-3"], "jaxsph: error: --iterations must be >= 0, got -3"),
    (["--t-end", "-1"], "jaxsph: error: --t-end must be positive and finite, got -1"),
])
def test_a_bad_command_line_override_is_blamed_on_the_option(capsys, option, message):
    """--iterations -3 was reported as the file's key 'optimizer.iterations', which the
    file does not hold wrong."""
    rc, _, err = jaxsph_main(capsys, "calibrate",
                             os.path.join(ROOT, "cases", "calibrate_sod_twin.toml"), *option)
    assert rc == 2 and err.strip() == message, err

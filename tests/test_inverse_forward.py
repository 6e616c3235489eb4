"""Forward-mode gradients (inverse.forward): the same gradient as reverse mode, a fit
that takes the same path, a memory that does not grow with the run, and the calibration
file's choice of mode."""
import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from inverse import calibrate, forward, problem
from inverse.model import make_model
from jaxsph.scene import load

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOD = os.path.join(ROOT, "cases", "sod_shock_tube_1d.toml")
TWIN = os.path.join(ROOT, "cases", "calibrate_sod_twin.toml")
TINY_SOD = ["block.0.dx=0.00625", "block.1.dx=0.05", "block.2.dx=0.00625", "block.3.dx=0.05"]


def _tube_loss(t_end=0.01, checkpoint="block"):
    """(loss(theta) -> (loss, flags), theta0): the tiny tube's final density profile
    against a fixed profile, as a function of alpha, beta and gamma (float64)."""
    sc = load(SOD, TINY_SOD)
    m = make_model(sc, t_end=t_end, n_frames=1, checkpoint=checkpoint)
    st = m.scene.state
    target = jnp.linspace(0.2, 1.0, st.n)

    def loss(theta):
        prm = dataclasses.replace(m.scene.params, **theta)
        traj, flags = m.run(m.scene.initial_state(prm), prm)
        rho = traj.states.rho[-1]
        return jnp.mean((rho - target) ** 2), flags

    return loss, m


def test_forward_mode_gradient_equals_reverse_mode():
    """d loss / d (alpha, beta, gamma) over ~30 steps with neighbour updates: forward mode
    (one jvp per constant, vmapped) and reverse mode (``jax.grad``, block checkpoints)
    agree to 1e-10.  (One constant, a single jvp: the L-BFGS test below.)"""
    loss, m = _tube_loss()
    assert m.n_steps >= 20
    names = ("alpha", "beta", "gamma")
    theta = {n: jnp.asarray(v) for n, v in zip(names, (0.8, 1.7, 1.45))}
    (val_f, fl_f), g_f = jax.jit(lambda t: forward.value_and_jacfwd(loss, t))(theta)
    (val_r, fl_r), g_r = jax.jit(jax.value_and_grad(loss, has_aux=True))(theta)
    assert int(fl_f) == int(fl_r) == 0
    assert float(val_f) == pytest.approx(float(val_r), rel=1e-14)
    for n in names:
        assert float(g_r[n]) != 0.0
        assert float(g_f[n]) == pytest.approx(float(g_r[n]), rel=1e-10), n
    # and jax.grad of the wrapped loss is that forward-mode gradient
    g_w = jax.jit(jax.grad(lambda t: forward.forward_mode(loss)(t)[0]))(theta)
    for n in names:
        assert float(g_w[n]) == pytest.approx(float(g_f[n]), rel=1e-14), n


# slow (37 s: four gradient programs compiled for their memory analysis alone); the
# memory against T is what benchmarks/gradients.py reports ('forward' scheme)
@pytest.mark.slow
def test_forward_mode_memory_does_not_grow_with_the_run():
    """XLA's compiled temp memory from T to 4T steps: reverse mode with per-step
    checkpoints stores every added step's carry; forward mode grows by less than 5% of
    that (it stores no step)."""
    def temp(t_end, mode):
        loss, m = _tube_loss(t_end, checkpoint="step")
        theta = {"alpha": jnp.asarray(0.8)}
        f = (lambda t: forward.value_and_jacfwd(loss, t)) if mode == "forward" else \
            jax.value_and_grad(loss, has_aux=True)
        return m.n_steps, jax.jit(f).lower(theta).compile().memory_analysis().temp_size_in_bytes

    (n1, f1), (n4, f4) = temp(0.02, "forward"), temp(0.08, "forward")
    (_, r1), (_, r4) = temp(0.02, "reverse"), temp(0.08, "reverse")
    assert n4 >= 3.5 * n1
    # reverse mode stores each added step's carry; forward mode adds (next to) nothing
    assert r4 - r1 > 0.2 * r1, (r1, r4)
    assert f4 - f1 <= 0.05 * (r4 - r1), (f1, f4, r1, r4)


@pytest.mark.parametrize("names", [("alpha",), ("alpha", "beta")])
def test_a_fit_in_forward_mode_takes_the_reverse_mode_path(names):
    """The small twin's alpha (beta at its truth), or both, by L-BFGS, whose line search
    differentiates through the wrapped loss too: iterations 0 to 4 give the same
    iterates, losses and gradient norms in both modes (one constant: a single jvp; two:
    both tangents vmapped over one primal run, the default for two since 12-24)."""
    pb = problem.load(TWIN, {"case.set": TINY_SOD, "case.t_end": 0.01})
    theta0 = {n: pb.theta0[n] for n in names}
    fixed = {n: v for n, v in pb.truth.items() if n not in names}
    loss = lambda th: pb.loss_fn({**fixed, **th})  # noqa: E731  (the others at the truth)
    fits = {mode: calibrate.calibrate(loss, theta0,
                                      transforms={n: pb.transforms[n] for n in names},
                                      opt=calibrate.optimizer("lbfgs", 1.0), iterations=4,
                                      log=lambda m: None, gradient=mode)
            for mode in ("reverse", "forward")}
    hr, hf = fits["reverse"].history, fits["forward"].history
    assert [h["iteration"] for h in hr] == [h["iteration"] for h in hf] == [0, 1, 2, 3, 4]
    assert hr[-1]["loss"] < 0.5 * hr[0]["loss"]
    assert (fits["reverse"].gradient, fits["forward"].gradient) == ("reverse", "forward")
    for a, b in zip(hr, hf):
        for k in ("loss", "grad_norm", *names):
            assert b[k] == pytest.approx(a[k], rel=1e-8, abs=1e-300), (a["iteration"], k)
    with pytest.raises(ValueError, match="gradient='backward'"):
        calibrate.calibrate(pb.loss_fn, pb.theta0, gradient="backward")


def test_calibrate_takes_the_mode_the_loss_carries():
    """calibrate() called as before (no gradient=) uses the mode a loss names, as a
    calibration file's Problem.loss_fn does (test_the_file_picks_the_mode), and reverse
    mode for a plain loss; Fit.gradient (the history's 'gradient') says which."""
    def loss(th):
        return (th["a"] - 2.0) ** 2, jnp.uint8(0)

    assert calibrate.calibrate(loss, {"a": 1.0}, iterations=0, log=lambda m: None).gradient \
        == "reverse"
    loss.gradient = "forward"
    fit = calibrate.calibrate(loss, {"a": 1.0}, iterations=1, log=lambda m: None)
    assert fit.gradient == fit.as_dict()["gradient"] == "forward"
    assert fit.history[0]["grad_norm"] == pytest.approx(2.0)  # |dL/da| at a = 1


def test_a_float32_loss_of_float64_constants_fits_in_forward_mode():
    """With x64 on, the fitted constants are float64 while a float32 scene's loss is
    float32: the forward-mode gradient comes back float64, as jax.grad's does (float32
    tangents made the compiled optimiser update refuse them), and equals it."""
    sc = load(os.path.join(ROOT, "cases", "taylor_green_2d.toml"), ["block.0.dx=0.1"])
    assert sc.cfg.dtype == "float32"
    m = make_model(sc, t_end=0.01, n_frames=1)

    def loss(theta):
        prm = dataclasses.replace(m.scene.params, mu=theta["mu"].astype(jnp.float32))
        traj, flags = m.run(m.scene.state, prm)
        return jnp.sum(traj.states.v[-1] ** 2), flags

    theta = {"mu": jnp.asarray(0.02, jnp.float64)}
    (_, _), g_f = jax.jit(lambda t: forward.value_and_jacfwd(loss, t))(theta)
    g_r = jax.jit(jax.grad(lambda t: loss(t)[0]))(theta)
    g_w = jax.jit(jax.grad(lambda t: forward.forward_mode(loss)(t)[0]))(theta)
    assert g_r["mu"].dtype == g_f["mu"].dtype == g_w["mu"].dtype == jnp.float64
    assert float(g_f["mu"]) == pytest.approx(float(g_r["mu"]), rel=1e-4)
    fit = calibrate.calibrate(loss, {"mu": 0.02}, opt=calibrate.optimizer("adam", 1e-3),
                              iterations=2, log=lambda m: None, gradient="forward")
    assert fit.reason == "budget" and len(fit.history) == 3


def _write(tmp_path, case_extra="", params='alpha = { initial = 1.0, lower = 0.05 }'):
    f = tmp_path / "c.toml"
    f.write_text(f'[case]\nfile = "{SOD}"\nset = {TINY_SOD!r}\nt_end = 0.005\n{case_extra}'
                 f'[parameters]\n{params}\n[reference]\ntwin = {{ alpha = 0.6 }}\n'
                 '[observable]\nfield = "rho"\npoints = { lo = -0.3, hi = 0.3, n = 5 }\n')
    return f


@pytest.mark.parametrize("case_extra,params,mode", [
    ("", "alpha = { initial = 1.0, lower = 0.05 }", "forward"),  # one constant
    ("", "alpha = 1.0\nbeta = 2.0", "forward"),  # two
    ("", "alpha = 1.0\nbeta = 2.0\ngamma = 1.4", "reverse"),  # three
    ('checkpoint = "nested"\n', "alpha = 1.0", "reverse"),  # a scheme named: reverse mode
    ('gradient = "forward"\n', "alpha = 1.0\nbeta = 2.0", "forward"),  # asked for
    ('gradient = "reverse"\n', "alpha = 1.0", "reverse"),
])
def test_the_file_picks_the_mode(tmp_path, case_extra, params, mode):
    pb = problem.load(_write(tmp_path, case_extra, params))
    assert pb.gradient == pb.loss_fn.gradient == mode


@pytest.mark.parametrize("case_extra,match", [
    ('gradient = "forwards"\n', r"case.gradient: unknown mode 'forwards' \(did you mean "
                                r"'forward'\?\)"),
    ('gradient = "forward"\ncheckpoint = "step"\n', r"case.checkpoint: a checkpoint scheme "
                                                    r"is how reverse mode stores the run"),
])
def test_a_mode_that_cannot_apply_is_refused(tmp_path, case_extra, match):
    with pytest.raises(problem.CalibrationError, match=match):
        problem.load(_write(tmp_path, case_extra))


def test_pick_is_forward_up_to_two_constants():
    assert [forward.pick(n) for n in (1, 2, 3, 5)] == ["forward", "forward", "reverse",
                                                       "reverse"]
    np.testing.assert_equal(forward.MODES, ("reverse", "forward"))

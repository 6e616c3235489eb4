"""The calibration demonstrations under cases/ (slow: each runs a full fit)."""
import os

import pytest

from inverse import calibrate, problem

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _fit(name, overrides=None):
    pb = problem.load(os.path.join(ROOT, "cases", name), overrides)
    fit = calibrate.calibrate(pb.loss_fn, pb.theta0, transforms=pb.transforms,
                              opt=calibrate.optimizer(pb.optimizer, pb.learning_rate),
                              iterations=pb.iterations, log=lambda m: None, **pb.stop)
    return pb, fit


@pytest.mark.slow
def test_riemann_fit_beats_textbook_defaults():
    pb, fit = _fit("calibrate_sod_riemann.toml")
    assert fit.reason != "flags"
    # initial = alpha 1, beta 2 (the textbook values): measured 2.18e-4 -> 9.97e-5 (0.46x)
    assert fit.loss <= 0.6 * fit.initial_loss
    assert fit.theta["alpha"] < 0.5  # far less viscosity than the textbook's (0.211)
    print(calibrate.report(fit))


@pytest.mark.slow
def test_dam_break_front_fit_lowers_the_misfit():
    pb, fit = _fit("calibrate_dam_break_front.toml")
    assert fit.reason != "flags"
    # measured 1.06e-2 -> 3.24e-3 (0.31x), alpha 0.1 -> 0.0606
    assert fit.loss <= 0.5 * fit.initial_loss
    assert 0.03 < fit.theta["alpha"] < 0.09
    print(calibrate.report(fit))


@pytest.mark.slow
def test_initial_velocity_perturbation_recovered():
    pb, fit = _fit("calibrate_tg_initial_velocity.toml")
    assert fit.theta["A"] == pytest.approx(pb.truth["A"], rel=1e-3)

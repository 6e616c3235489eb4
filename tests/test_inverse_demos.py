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
    assert fit.loss < fit.initial_loss  # initial = alpha 1, beta 2
    print(calibrate.report(fit))


@pytest.mark.slow
def test_dam_break_front_fit_lowers_the_misfit():
    pb, fit = _fit("calibrate_dam_break_front.toml")
    assert fit.reason != "flags"
    assert fit.loss < fit.initial_loss
    print(calibrate.report(fit))


@pytest.mark.slow
def test_initial_velocity_perturbation_recovered():
    pb, fit = _fit("calibrate_tg_initial_velocity.toml")
    assert fit.theta["A"] == pytest.approx(pb.truth["A"], rel=1e-3)

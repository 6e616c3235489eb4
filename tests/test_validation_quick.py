"""The validation report's quick versions, with its tolerances asserted.

Each case is a function in ``benchmarks/validate.py`` (the same runs and metrics as the
full report, shorter); a row with a tolerance must pass.  The tolerances are the
issue's targets, not fitted to the results:

* Sod (900 particles, h = 2 m/rho): L1(rho) <= 1.5e-3 (measured 1.33e-3).
* Sod, Liu & Liu set-up (400 particles): L1(rho) <= 0.011 (measured 1.07e-2).
* Isothermal tube (the ideal-gas EOS, 900 particles): L1(rho) <= 3e-3 against the exact
  isothermal solution (measured 2.22e-3; a new case, its target set at its first run,
  twice Sod's at the same resolution).
* Poiseuille and Couette, 40 across, Adami walls: max error <= 1% of the peak velocity
  at t = 0.0225, 0.045, 0.1125, 0.225 s.
* Taylor-Green: u_max within 1% up to t = 0.1 without regularisation; within 5% at
  t = 1 with shifting.
* Hydrostatic tank: bottom pressure within 1% of the Tait column in balance (second
  half of a 0.5 s run; 0.02% measured, 1 s, the full validation); the fluid
  no closer than 0.8 dx to the wall particles in any frame.
* Dam break 2D: mean |Z - Z_MM| <= 0.15 over T in [0.5, 3] with the front ahead
  (measured 0.082; gravity 10% too strong gives 0.20), and <= 0.08 after the best time
  shift in [0, 0.15] (tightened from 0.35 and [0, 0.3], which a gravity 20% too strong
  passed).
"""
import importlib.util
import os

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
_spec = importlib.util.spec_from_file_location(
    "validate", os.path.join(HERE, "..", "benchmarks", "validate.py"))
validate = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(validate)

QUICK = ["sod", "sod_liu_liu", "isothermal", "poiseuille", "couette", "taylor_green",
         "taylor_green_shifting", "hydrostatic", "dam_break_2d"]


@pytest.mark.parametrize("name", QUICK)
def test_quick_validation(name):
    rows = validate.REGISTRY[name](True, None)
    assert rows, name
    checked = [r for r in rows if r["passed"] is not None]
    assert checked, f"{name}: no row with a tolerance"
    bad = [r for r in checked if not r["passed"]]
    assert not bad, validate.table(bad)

"""Slow validation runs (python -m pytest -m slow): the report's full versions."""
import pytest

from test_validation_quick import validate


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sod_3600", "poiseuille", "couette", "taylor_green_shifting",
                                  "hydrostatic", "cavity", "dam_break_3d"])
def test_full_validation(name):
    """Sod: first-order convergence to L1(rho) <= 4e-4 at 3,600 particles (and
    <= 1.5e-3 at 900 in the quick test); the channel flows to t = 1 s; Taylor-Green
    with shifting within 10% at t = 2; the tank to 1 s; Ghia RMS <= 0.03 at t = 10;
    the 3D dam break against Martin & Moyce."""
    rows = validate.REGISTRY[name](False, None)
    checked = [r for r in rows if r["passed"] is not None]
    assert checked
    bad = [r for r in checked if not r["passed"]]
    assert not bad, validate.table(bad)

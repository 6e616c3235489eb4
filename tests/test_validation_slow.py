"""Slow validation runs (python -m pytest -m slow)."""
import numpy as np
import pytest

from jaxsph.exact import sample
from test_validation_quick import _run


@pytest.mark.slow
def test_sod_converges_at_first_order():
    """Standard Sod, variable h = 2 m/rho, leapfrog: 900 -> 3,600 particles.  Targets
    L1(rho) <= 1.5e-3 at 900 and <= 4e-4 at 3,600 (first order: error / 4)."""
    errs = []
    for dxl in (0.000625, 0.00015625):
        _, frames = _run("cases/sod_shock_tube_1d.toml",
                         [f"block.0.dx={dxl}", f"block.1.dx={8 * dxl}", f"block.2.dx={dxl}",
                          f"block.3.dx={8 * dxl}", "block.2.lo=[-0.525]",
                          "time.output_every=0.2"])
        t, s, aux = frames[-1]
        x = np.asarray(s.x)[:, 0]
        f = (np.asarray(s.kind) == 0) & (np.abs(x) < 0.35)
        ex = sample((1.0, 0.0, 1.0), (0.125, 0.0, 0.1), x[f], t)
        errs.append(float(np.mean(np.abs(np.asarray(aux.rho)[f] - ex["rho"]))))
    assert errs[0] <= 1.5e-3 and errs[1] <= 4e-4, errs

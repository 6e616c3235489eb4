"""Negative pressure: the tensile instability and the two measures against it.

``cases/tensile_instability_2d.toml``: still water in uniform tension (rho = 0.98 rho0,
p = -0.13 B) in a periodic box with a 1% velocity perturbation.  Clumping is measured
with :func:`jaxsph.validation.clumping`: the share of particles whose nearest neighbour
is closer than dx/2, and the closest pair over dx (1 and 0 on the initial lattice).

What the solver does about it: nothing by default (the file shows the instability);
a Tait background pressure (``eos.p_background``, making p > 0 everywhere) or particle
shifting (``effects.shifting``) prevents it.  Each case must finish with finite fields,
mass exactly conserved and total momentum |sum m v| / (M U) below 1e-6 (periodic:
momentum is conserved up to round-off; U = 0.01 the perturbation's amplitude).
"""
import os

import numpy as np
import pytest

from jaxsph.validation import clumping

from helpers import run_case

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CASE = os.path.join(ROOT, "cases", "tensile_instability_2d.toml")
QUICK = ["block.0.dx=0.04"]  # 25 x 25


def _run(overrides):
    sc, sim, frames = run_case(CASE, overrides, check_dt=True)
    assert frames[-1][0] == pytest.approx(2.0)
    m0 = np.sum(np.asarray(frames[0][1].m))
    out = []
    for t, s, a in frames:
        x, v, m = np.asarray(s.x), np.asarray(s.v), np.asarray(s.m)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(v))
        assert np.sum(m) == m0
        p = np.abs(np.sum(m[:, None] * v, axis=0)).max() / (m0 * 0.01)
        assert p < 1e-6, (t, p)
        out.append(clumping(x, sc.cfg.dx, box=(1.0, 1.0)))
    return out


@pytest.mark.parametrize("dx", [0.04, pytest.param(0.02, marks=pytest.mark.slow)])
def test_tension_clumps_particles(dx):
    """No measure: measured at 25 x 25 9.3% of the particles paired by t = 0.5, 13% at
    t = 1 (closest pair 0.11 dx); at 50 x 50 12.4% from t = 0.5 (closest 0.06 dx).  The
    test asserts the instability is there (> 5% paired, a pair closer than dx/4), so a
    change that hides or cures it shows up here."""
    c = _run([f"block.0.dx={dx}"])
    assert c[0]["fraction"] == 0 and c[0]["min"] > 0.999
    assert max(ci["fraction"] for ci in c) > 0.05
    assert min(ci["min"] for ci in c) < 0.25


@pytest.mark.parametrize("measure", ["eos.p_background=2.0",
                                     'effects.shifting={form="sun",A=0.1}'])
@pytest.mark.parametrize("dx", [0.04, pytest.param(0.02, marks=pytest.mark.slow)])
def test_measures_prevent_clumping(measure, dx):
    """A background pressure p_b = 2 > 0.13 B (so p > 0 everywhere: the pair force is
    repulsive), or delta-plus shifting (A = 0.1): measured closest pair 0.999 dx and
    0.99 dx at both resolutions, no particle paired.  Bound: no neighbour closer than
    0.9 dx at any frame."""
    c = _run([f"block.0.dx={dx}", measure])
    assert all(ci["fraction"] == 0 for ci in c)
    assert min(ci["min"] for ci in c) > 0.9


def test_compression_does_not_clump():
    """The same lattice in compression (rho = 1.02 rho0, p > 0): it stays a lattice
    (measured closest pair 0.999 dx), so the clumping above is the tension's."""
    c = _run(QUICK + ["block.0.density=1.02"])
    assert min(ci["min"] for ci in c) > 0.95

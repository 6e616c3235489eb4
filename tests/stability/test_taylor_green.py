"""Taylor-Green to t = 5 (``cases/taylor_green_2d_shifting.toml``: Re = 100, periodic,
Tait c0 = 10 U, quintic spline h = 1.3 dx, delta-plus shifting A = 0.1).

Bounds at every frame: finite fields, mass exact, total momentum |sum m v| / (M U) <
1e-6 (periodic: zero up to round-off), kinetic energy never above its start (the
flow only decays), no clumping (closest pair > 0.7 dx), and u_max within the stated
tolerance of the exact decay U exp(-8 pi^2 t / Re).

What keeps it stable: the shifting.  Without it the pressure, negative in the vortex
cores (p = -rho0 U^2/4 (cos 4 pi x + cos 4 pi y)), lets the lattice squeeze along the
stagnation lines: at 25 x 25, 31% of the particles have a neighbour closer than dx/2
by t = 0.5 (closest pair 0.05 dx) and u_max is 36% below the exact value at t = 1
(``cases/taylor_green_2d.toml`` is accurate only to t ~ 0.1).  A background pressure
does not help here (p_b = 1: 15% paired at t = 1; p_b = 10: u_max 68% low at t = 1).
"""
import math
import os

import numpy as np
import pytest

from jaxsph.validation import clumping

from helpers import run_case

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SHIFTED = os.path.join(ROOT, "cases", "taylor_green_2d_shifting.toml")
PLAIN = os.path.join(ROOT, "cases", "taylor_green_2d.toml")


def _run(path, overrides):
    sc, sim, frames = run_case(path, overrides, check_dt=True)
    m0 = np.sum(np.asarray(frames[0][1].m))
    ke0 = None
    rows = []
    for t, s, a in frames:
        x, v, m = np.asarray(s.x), np.asarray(s.v), np.asarray(s.m)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(v))
        assert np.sum(m) == m0
        assert np.abs(np.sum(m[:, None] * v, axis=0)).max() / m0 < 1e-6, t
        ke = 0.5 * np.sum(m * np.sum(v**2, axis=1))
        ke0 = ke if ke0 is None else ke0
        assert ke <= ke0 * (1 + 1e-6), t
        ratio = np.abs(v).max() / math.exp(-8 * math.pi**2 * t / 100.0)
        rows.append((t, ratio, clumping(x, sc.cfg.dx, box=(1.0, 1.0))))
    return rows


def test_taylor_green_to_t5_quick():
    """25 x 25 to t = 5 (3,960 steps).  Measured: u_max / exact 1.160 at t = 5 (the
    coarse lattice under-dissipates: the decay rate is 3% low), closest pair 0.84 dx,
    |sum m v| / M < 7e-8.  Tolerance 25% on u_max."""
    rows = _run(SHIFTED, ["block.0.dx=0.04", "time.t_end=5.0", "time.output_every=0.25"])
    assert rows[-1][0] == pytest.approx(5.0)
    assert max(abs(r - 1) for _, r, _ in rows) < 0.25
    assert min(c["min"] for _, _, c in rows) > 0.7


@pytest.mark.slow
def test_taylor_green_to_t5():
    """50 x 50 to t = 5 (7,860 steps, 40 to 50 s).  Measured: u_max / exact 1.021 at t = 2,
    1.054 at t = 5 (KE 9.5% high: the decay rate is 1.9% low), closest pair 0.82 dx,
    |sum m v| / M < 5e-8.  Tolerance 10% on u_max (the validation's t = 2 bound)."""
    rows = _run(SHIFTED, ["time.t_end=5.0", "time.output_every=0.25"])
    assert rows[-1][0] == pytest.approx(5.0)
    assert max(abs(r - 1) for _, r, _ in rows) < 0.10
    assert min(c["min"] for _, _, c in rows) > 0.7


def test_without_shifting_the_lattice_clumps():
    """The measure above, measured: no shifting, 25 x 25 to t = 1 (cfl 0.8: the
    squeezed lattice raises c above the start's).  Asserted: more than 20% of the
    particles paired below dx/2 and u_max more than 20% below the exact value, so a
    change that cures it (or hides it) shows up here."""
    rows = _run(PLAIN, ["block.0.dx=0.04", "time.t_end=1.0", "time.output_every=0.25",
                        "time.cfl=0.8"])
    assert max(c["fraction"] for _, _, c in rows) > 0.2
    assert rows[-1][1] < 0.8

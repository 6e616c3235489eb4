"""A dam break run on past the impact on the far wall and the overturning wave, to
T* = t sqrt(g / a) = 8, and the same with low viscosity (alpha = 0.01).

Cases: ``cases/dam_break_2d_long.toml`` and ``cases/dam_break_2d_low_viscosity.toml``
(Martin & Moyce column a x 2a, tank 5a x 6a, Adami dummy walls, cubic spline,
h = 1.3 dx, continuity density, leapfrog, cfl 0.5).  The quick tests run them at a/10
(the alpha = 0.1 one with -m slow), the slow ones at the files' a/20.  Each run must finish (no guard fired: finite fields,
no wall crossing, no particle out of the domain, density in [0.5, 2] rho0), conserve
mass exactly, and keep these bounds at every frame:

* mechanical energy E = sum m (|v|^2 / 2 + g y) never above its start by more than
  0.5% (the flow only dissipates; the elastic energy of the weakly compressible water
  is ~1e-4 of E; a gain means a spurious pressure field is feeding the flow);
* density within U_R / c0 = 0.2 of rho0, U_R = 2 sqrt(g H) Ritter's front speed (the
  collapse varies it by ~1% at Mach 0.1; the impact on the far wall is a water
  hammer, p - p0 <= rho0 c0 U_R, so |rho - rho0| <= rho0 U_R / c0);
* every particle inside the tank (x in [0, 5a], y >= 0, up to the wall face's half
  spacing) and no faster than 1.5 times Ritter's front speed 2 sqrt(g H), H = 2a (the
  ideal dam-break front; the run-up jets at the impact reach about 1.1 times it).
"""
import math
import os

import numpy as np
import pytest

from jaxsph.simulate import SimulationError
from jaxsph import walls

from helpers import run_case

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
LONG = os.path.join(ROOT, "cases", "dam_break_2d_long.toml")
LOW = os.path.join(ROOT, "cases", "dam_break_2d_low_viscosity.toml")
A, G, RHO0 = 0.05715, 9.81, 1000.0
T_END = 8.0 * math.sqrt(A / G)
QUICK = ["block.0.dx=0.005715", "block.1.dx=0.005715"]  # a/10


def _energy(s, fluid):
    v, y, m = np.asarray(s.v)[fluid], np.asarray(s.x)[fluid, 1], np.asarray(s.m)[fluid]
    return float(np.sum(m * (0.5 * np.sum(v**2, axis=1) + G * y)))


def _check(sc, sim, frames):
    """The bounds of the module docstring; returns the measured extremes."""
    assert frames[-1][0] == pytest.approx(sc.t_end) and sc.t_end == pytest.approx(T_END, 1e-3)
    fluid = np.asarray(sc.state.kind) == 0
    dx = float(np.min(np.abs(np.diff(np.unique(np.asarray(sc.state.x)[fluid, 0])))))
    e0 = _energy(frames[0][1], fluid)
    m0 = np.sum(np.asarray(frames[0][1].m))
    worst = dict(e_gain=-1.0, rho_dev=0.0, v_ratio=0.0)
    for t, s, a in frames:
        x, v, rho = np.asarray(s.x), np.asarray(s.v), np.asarray(a.rho)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(v)) and np.all(np.isfinite(rho))
        assert np.sum(np.asarray(s.m)) == m0  # no code path may change a mass
        assert not np.any(np.asarray(walls.crossing_mask(s.x, s.kind, sc.cfg)))
        xf = x[fluid]
        assert xf[:, 0].min() > -0.5 * dx and xf[:, 0].max() < 5 * A + 0.5 * dx, t
        assert xf[:, 1].min() > -0.5 * dx, t
        worst["e_gain"] = max(worst["e_gain"], _energy(s, fluid) / e0 - 1)
        worst["rho_dev"] = max(worst["rho_dev"], np.max(np.abs(rho[fluid] / RHO0 - 1)))
        worst["v_ratio"] = max(worst["v_ratio"], np.max(np.linalg.norm(v[fluid], axis=1))
                               / (2 * math.sqrt(G * 2 * A)))
    assert sim.stats.crossings == 0
    assert worst["e_gain"] < 0.005, worst
    assert worst["rho_dev"] < 0.2, worst  # U_R / c0 = 2 sqrt(gH) / 10 sqrt(gH)
    assert worst["v_ratio"] < 1.5, worst
    # the flow did happen: the front reached the far wall (within 1.5 dx of it) no
    # sooner than Ritter's ideal front could (T* = sqrt(2): 4a at 2 sqrt(2 g a)) and by
    # T* = 3.2 (Martin & Moyce's front, extrapolated from its last points, arrives at
    # T* ~ 2.85; frames are 0.13 apart); and energy was dissipated
    arrive = [t * math.sqrt(G / A) for t, s, _ in frames
              if np.asarray(s.x)[fluid, 0].max() >= 5 * A - 1.5 * dx]
    assert arrive and math.sqrt(2.0) <= arrive[0] <= 3.2, arrive[:1]
    assert _energy(frames[-1][1], fluid) / e0 < 0.9
    print(f"{sc.name}: {sc.n_particles} particles, {sim.stats.steps} steps, front at the wall "
          f"at T* {arrive[0]:.2f}, "
          f"E/E0 max {1 + worst['e_gain']:.4f}, end {_energy(frames[-1][1], fluid) / e0:.3f}; "
          f"max |rho/rho0 - 1| {worst['rho_dev']:.4f}; max |v| / (2 sqrt(g H)) "
          f"{worst['v_ratio']:.3f}")
    return worst


@pytest.mark.slow
def test_dam_break_to_t8_quick():
    """a/10 (728 particles, 7,686 steps; 27 s in the suite, so with -m slow: the default
    run keeps the harder low-viscosity run below to T* = 8 under the same bounds, and
    the validation's dam break against Martin & Moyce to T* = 3).  Measured: E/E0 at most 1.0023 (the start's
    elastic energy; 0.254 at T* = 8), max |rho/rho0 - 1| 0.071 (at the impact), max
    |v| 0.89 of Ritter's front speed.  What keeps it stable: cfl 0.5 (at the default 0.9 the impact drives
    dt 1.24x over the viscous limit and the re-check stops the run at t = 0.229 s,
    T* = 3.0, at a/20), the Adami walls (pressure extrapolated from the fluid, so the
    wall holds the impact without a gap), and the 6a-high tank (the run-up jet on the
    far wall climbs past 3a)."""
    sc, sim, frames = run_case(LONG, QUICK, check_dt=True)
    _check(sc, sim, frames)


def test_low_viscosity_dam_break_quick():
    """alpha = 0.01 with delta-SPH density diffusion (Fourtakas' form), a/10, to T* = 8
    (7,320 steps).  Measured: E/E0 at most 1.0021, 0.509 at T* = 8 (alpha = 0.1: 0.254),
    max |rho/rho0 - 1| 0.082 (the impact on the far wall), max |v| 1.12 of Ritter's front
    speed (the thinner jets of the less viscous flow).  With Molteni's form: 1.0021,
    0.520, 0.054, 1.13."""
    sc, sim, frames = run_case(LOW, QUICK, check_dt=True)
    _check(sc, sim, frames)


def test_low_viscosity_without_density_diffusion_stops_at_the_impact():
    """The measure above, measured: alpha = 0.01 without delta-SPH.  The density field
    fills with particle-scale noise (E rises 0.7% above E0 by T* = 0.8: the noise's
    pressure work), and at the impact on the far wall a particle is pushed into the
    wall at t = 0.251 s (T* = 3.29) at a/10, t = 0.250 s at a/20.  The crossing guard
    stops the run there, naming the particle inside the wall's particle rows."""
    with pytest.raises(SimulationError) as e:
        run_case(LOW, QUICK + ["effects.density_diffusion=false", "time.t_end=0.3"],
                 check_dt=True)
    err = e.value
    assert err.quantity == "fluid particle crossed a wall"
    assert 0.2 < err.time < 0.3 and len(err.particles) >= 1
    assert f"#{err.particles[0]} at [" in str(err)
    assert "The last good frame is in the output." in str(err)


@pytest.mark.slow
def test_dam_break_to_t8():
    """a/20 (1,838 particles, 15,250 steps, 70 s).  Measured: E/E0 at most 1.0021 (0.313
    at T* = 8), max |rho/rho0 - 1| 0.073 (the impact), max |v| 1.12 of Ritter's front
    speed."""
    sc, sim, frames = run_case(LONG, check_dt=True)
    _check(sc, sim, frames)


@pytest.mark.slow
def test_low_viscosity_dam_break():
    """a/20, alpha = 0.01 with delta-SPH (Fourtakas' form), 14,518 steps (32 s).
    Measured: E/E0 at most 1.0023, 0.661 at T* = 8 (half the loss of alpha = 0.1), max
    |rho/rho0 - 1| 0.058 (the impact), max |v| 1.33 of Ritter's front speed.  With
    Molteni's form: 1.0023, 0.668, 0.091, 1.36."""
    sc, sim, frames = run_case(LOW, check_dt=True)
    _check(sc, sim, frames)

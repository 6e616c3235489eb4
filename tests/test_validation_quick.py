"""Shock tube and Taylor-Green against their exact solutions (quick versions)."""
import numpy as np
import pytest

from jaxsph.exact import sample, taylor_green_umax
from jaxsph.scene import load
from jaxsph.simulate import Simulation


def _run(path, overrides=(), t_end=None):
    sc = load(path, overrides, t_end=t_end)
    frames = []
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    sim.run(writer=lambda s, aux, t, step: frames.append((t, s, aux)))
    return sc, frames


def test_sod_density_l1():
    """Sod at 900 particles, variable h = 2 m/rho, leapfrog: L1(rho) within |x| < 0.35.
    Tolerance 1.5e-3 (issue target; measured 1.33e-3).  The exact solution is the
    project's Riemann solver (p* = 0.30313, u* = 0.92745, tested in test_exact)."""
    sc, frames = _run("cases/sod_shock_tube_1d.toml")
    t, s, aux = frames[-1]
    assert t == pytest.approx(0.2)
    x = np.asarray(s.x)[:, 0]
    f = (np.asarray(s.kind) == 0) & (np.abs(x) < 0.35)
    ex = sample((1.0, 0.0, 1.0), (0.125, 0.0, 0.1), x[f], t, gamma=1.4)
    l1_rho = np.mean(np.abs(np.asarray(aux.rho)[f] - ex["rho"]))
    l1_u = np.mean(np.abs(np.asarray(s.v)[f, 0] - ex["u"]))
    assert l1_rho < 1.5e-3, l1_rho
    assert l1_u < 4e-3, l1_u
    assert np.all(np.asarray(s.u) > 0)


def test_taylor_green_umax_early():
    """Re = 100, 50x50, quintic spline h = 1.3 dx: u_max within 1% of exp(-8 pi^2 t/Re)
    up to t = 0.1 (without any particle regularisation)."""
    sc, frames = _run("cases/taylor_green_2d.toml", ["time.output_every=0.02"], t_end=0.1)
    for t, s, aux in frames[1:]:
        umax = np.max(np.linalg.norm(np.asarray(s.v), axis=1))
        assert abs(umax / taylor_green_umax(t) - 1.0) < 0.01, (t, umax)

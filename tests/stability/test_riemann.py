"""Riemann problems beyond Sod against the exact solution (:mod:`jaxsph.exact.riemann`).

Numerics as ``cases/sod_shock_tube_1d.toml``: variable h = 2 m/rho, summation density,
leapfrog, the asymmetric energy equation, Monaghan viscosity alpha = 1, beta = 2, float64.
Both scenes are periodic (a mirror problem at x = +-1 that stays apart from ours up to
t_end), so total mass, momentum and energy are closed: mass is a sum of constant
particle masses (exact), energy drifts only by the time integration.
"""
import os

import numpy as np
import pytest

from jaxsph.exact import sample
from jaxsph.exact.riemann import star_state
from jaxsph.scene import load
from jaxsph.cli import main
from jaxsph.simulate import Simulation, SimulationError
from jaxsph.smoothing import SYMMETRISATIONS
from jaxsph import output

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
STRONG = os.path.join(ROOT, "cases", "strong_shock_1d.toml")
RARE = os.path.join(ROOT, "cases", "rarefaction_collision_1d.toml")
G = 1.4


def _run(path, overrides=(), **kw):
    sc = load(path, overrides)
    frames = []
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None, **kw)
    sim.run(writer=lambda s, aux, t, step: frames.append((t, s, aux)))
    return sc, frames


def _energy(s):
    v = np.asarray(s.v)[:, 0]
    return float(np.sum(np.asarray(s.m) * (np.asarray(s.u) + 0.5 * v**2)))


def _closed_and_positive(frames, drift):
    (_, s0, _), (_, s1, a1) = frames[0], frames[-1]
    assert np.all(np.isfinite(np.asarray(s1.x))) and np.all(np.isfinite(np.asarray(s1.v)))
    assert np.sum(np.asarray(s1.m)) == np.sum(np.asarray(s0.m))  # exactly
    assert np.min(np.asarray(a1.rho)) > 0 and np.min(np.asarray(s1.u)) > 0
    e0, e1 = _energy(s0), _energy(s1)
    assert abs(e1 - e0) / e0 < drift, (e1 - e0) / e0


def _median(a, mask):
    assert mask.sum() >= 5, mask.sum()
    return float(np.median(np.asarray(a)[mask]))


def _strong_shock_checks(frames, l1_tol, star_tol):
    t, s, a = frames[-1]
    x, rho, v = np.asarray(s.x)[:, 0], np.asarray(a.rho), np.asarray(s.v)[:, 0]
    p = np.asarray(a.p)
    f = np.abs(x) < 0.6
    ex = sample((1.0, 0.0, 1000.0), (1.0, 0.0, 0.01), x[f], t, gamma=G)
    l1 = np.mean(np.abs(rho[f] - ex["rho"]))
    p_star, u_star = star_state((1.0, 0.0, 1000.0), (1.0, 0.0, 0.01), G)
    rho_r = sample((1.0, 0.0, 1000.0), (1.0, 0.0, 0.01), [u_star * t * 1.05], t, gamma=G)["rho"][0]
    rho_l = sample((1.0, 0.0, 1000.0), (1.0, 0.0, 0.01), [u_star * t * 0.95], t, gamma=G)["rho"][0]
    # plateaus: the middle of contact..shock and of tail..contact (away from the smeared
    # edges); shock speed and tail speed from Toro sec. 4.5
    s_shock = 0.0 + np.sqrt(G * 0.01) * np.sqrt((G + 1) / (2 * G) * p_star / 0.01 + (G - 1) / (2 * G))
    c_star_l = np.sqrt(G * 1000.0) * (p_star / 1000.0) ** ((G - 1) / (2 * G))
    tail, con, sh = (u_star - c_star_l) * t, u_star * t, s_shock * t
    right = (x > con + 0.3 * (sh - con)) & (x < sh - 0.3 * (sh - con))
    left = (x > tail + 0.2 * (con - tail)) & (x < con - 0.2 * (con - tail))
    assert l1 / rho_r < l1_tol, l1 / rho_r
    assert abs(_median(rho, right) / rho_r - 1) < star_tol
    assert abs(_median(rho, left) / rho_l - 1) < star_tol
    assert abs(_median(p, right) / p_star - 1) < star_tol
    assert abs(_median(p, left) / p_star - 1) < star_tol
    assert abs(_median(v, right) / u_star - 1) < star_tol
    return l1


def test_strong_shock_quick():
    """Toro test 3 (p 1000 | 0.01, rho 1 | 1) at 400 particles, t = 0.01.

    Measured: L1(rho) over |x| < 0.6 = 2.0% of the shocked density rho*R = 5.999 (0.84%
    at 800 particles), plateaus rho*R 5.980 (exact 5.999), rho*L 0.5734 (0.5751),
    p* 461.3 / 459.0 (460.9), u* 19.598 (19.597), |dE/E| = 2.9e-7, min u = 0.025
    (the cold gas, exact).  Tolerances: L1 < 3% of rho*R, plateaus within 2%, drift
    < 1e-5.  What keeps it stable: the asymmetric energy equation (the symmetric one
    drives the first cold particle's u negative in the first step, see below), the
    beta = 2 viscosity term (the post-shock oscillations of the 1e5 pressure ratio),
    variable h (the 6-fold compression keeps ~2 h/dx neighbours each side) and
    dt at cfl 0.3 (cfl 0.5 puts dt 1.46 times above the Monaghan limit of the shocked
    gas, whose h is 6 times smaller; see test_dt_recheck_stops_the_strong_shock).
    """
    sc, frames = _run(STRONG, ["block.0.dx=0.005", "block.1.dx=0.005"], check_dt=True)
    assert frames[-1][0] == pytest.approx(0.01)
    _closed_and_positive(frames, 1e-5)
    _strong_shock_checks(frames, 0.03, 0.02)


@pytest.mark.slow
def test_strong_shock_800():
    """As the quick test at 800 particles: measured L1(rho) 0.84% of rho*R, plateaus
    within 0.05% (rho*R 5.9984, rho*L 0.57487), |dE/E| 3.4e-8.  Tolerance 1.2% (first
    order from the 2.0% at 400)."""
    sc, frames = _run(STRONG, check_dt=True)
    _closed_and_positive(frames, 1e-5)
    _strong_shock_checks(frames, 0.012, 0.005)


@pytest.mark.parametrize("dx", [0.005, 0.0025])
def test_symmetric_energy_fails_on_the_strong_shock(dx):
    """The measure above, measured: with the symmetric energy equation
    du_i = 1/2 sum m_j (p_i/rho_i^2 + p_j/rho_j^2 + Pi_ij) v_ij . grad W, the cold
    particle next to the 1e5 pressure jump (and its mirror at the seam) gets the hot
    neighbour's p_j/rho_j^2 work and u < 0 in the first step at 400 and at 800
    particles.  The guard (--debug: flags read every step) stops at step 1 naming them.
    """
    sc = load(STRONG, ['effects.energy.form="symmetric"', "time.t_end=0.0001",
                       "time.output_every=0.0001", f"block.0.dx={dx}", f"block.1.dx={dx}"])
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None, debug=True)
    with pytest.raises(SimulationError) as e:
        sim.run()
    n = sc.n_particles
    assert e.value.step == 1 and e.value.quantity == "negative internal energy"
    assert list(e.value.particles) == [n // 2, n - 1]  # first cold particle, and mirror
    assert f"#{n // 2} at [" in str(e.value) and "step 1 (t = " in str(e.value)


def test_dt_recheck_stops_the_strong_shock(tmp_path, capsys):
    """At cfl 0.5 (dt from the initial state) dt exceeds the Monaghan limit once the
    shocked gas forms: with time.adapt_dt = false the run stops with the numbers, keeping
    the frames before."""
    out = tmp_path / "s.h5"
    rc = main(["run", STRONG, "--out", str(out), "--quiet", "--set", "time.cfl=0.5",
               "--set", "time.adapt_dt=false",
               "--set", "block.0.dx=0.005", "--set", "block.1.dx=0.005"])
    err = [ln for ln in capsys.readouterr().err.strip().splitlines()
           if not ln.lstrip().startswith(("/", "self.search"))]  # a RuntimeWarning if shown
    assert rc == 2 and len(err) == 1 and err[0].startswith("jaxsph: error: "), err
    assert "is above the cfl_viscous time-step limit" in err[0]
    assert "of the current flow, set by particle #" in err[0] and "c = " in err[0]
    assert "set time.allow_dt_above_limit = true" in err[0]
    # the advice's numbers: a time.cfl (dt is automatic here) whose dt meets the limit;
    # a factor on the old cfl, measured against the dt lowered to whole steps a frame,
    # could give the same dt again (a review, 12-24)
    import re
    dt, limit, cfl, basis = (float(v) for v in re.search(
        r"dt = ([0-9.e+-]+) is above the cfl_viscous time-step limit ([0-9.e+-]+) .*"
        r"set time.cfl = ([0-9.e+-]+) or lower \(dt = cfl x ([0-9.e+-]+), the smallest",
        err[0]).groups())
    sets = ["block.0.dx=0.005", "block.1.dx=0.005"]
    assert basis == pytest.approx(min(load(STRONG, sets).limits.values()), rel=1e-3)
    assert cfl <= limit / basis and cfl == pytest.approx(limit / basis, rel=1e-2)
    assert load(STRONG, sets + [f"time.cfl={cfl}"]).dt <= limit
    # a given dt: the advice is a time.dt, rounded down
    main(["run", STRONG, "--out", str(tmp_path / "s3.h5"), "--quiet", "--unset", "time.cfl",
          "--set", f"time.dt={dt!r}", *(a for x in sets for a in ("--set", x))])
    given = capsys.readouterr().err
    found = re.search(r"time-step limit ([0-9.e+-]+) of .* lower time.dt to ([0-9.e+-]+) "
                      r"or less", given)
    assert found and "time.cfl" not in given, given
    limit, advised = (float(v) for v in found.groups())
    assert advised <= limit and advised == pytest.approx(limit, rel=1e-3)
    d = output.read(out)
    assert len(d["time"]) >= 2 and np.all(np.isfinite(d["position"]))
    # the scene may allow it
    out2 = tmp_path / "s2.h5"
    assert main(["run", STRONG, "--out", str(out2), "--quiet", "--t-end", "0.002",
                 "--set", "time.cfl=0.5", "--set", "time.allow_dt_above_limit=true",
                 "--set", "block.0.dx=0.005", "--set", "block.1.dx=0.005"]) == 0


def _rare_collision_checks(frames, tol):
    t, s, a = frames[-1]
    x, rho, v, u = (np.asarray(s.x)[:, 0], np.asarray(a.rho), np.asarray(s.v)[:, 0],
                    np.asarray(s.u))
    p = np.asarray(a.p)
    inner = np.abs(x) < 0.6
    ex = sample((1.0, -2.0, 0.4), (1.0, 2.0, 0.4), x[inner], t, gamma=G)
    l1_rare = np.mean(np.abs(rho[inner] - ex["rho"]))
    xs = np.where(x > 0, x - 1.0, x + 1.0)  # distance from the collision point
    ex2 = sample((1.0, 2.0, 0.4), (1.0, -2.0, 0.4), xs[~inner], t, gamma=G)
    l1_coll = np.mean(np.abs(rho[~inner] - ex2["rho"]))
    p_star, _ = star_state((1.0, 2.0, 0.4), (1.0, -2.0, 0.4), G)
    rho_star = sample((1.0, 2.0, 0.4), (1.0, -2.0, 0.4), [0.01], t, gamma=G)["rho"][0]
    plateau = (np.abs(xs) > 0.02) & (np.abs(xs) < 0.07)  # clear of the wall heating
    assert l1_rare < tol["rare"], l1_rare
    assert l1_coll < tol["coll"], l1_coll
    assert abs(_median(rho, plateau) / rho_star - 1) < tol["star"]
    assert abs(_median(p, plateau) / p_star - 1) < tol["star"]
    assert np.max(np.abs(v[plateau])) < 0.05 * 2.0
    # the near vacuum: the centre is the lowest density, positive, below 0.1
    assert 0 < np.min(rho[inner]) < 0.1
    return l1_rare, l1_coll


@pytest.mark.slow
def test_double_rarefaction_and_collision():
    """Toro test 2 (u = -2 | +2, p = 0.4, rho = 1) at x = 0 and the colliding streams
    (u = +2 | -2) at x = +-1, 800 particles, t = 0.15 (130 s on 2 shared cores: the
    cut-off is built for h = 50 h0, so every particle sees ~400 candidates).

    Measured: L1(rho) 0.0029 on |x| < 0.6 (rarefactions), 0.035 on the collision side;
    collision plateau rho 4.2567 (exact 4.2562), p 5.6287 (5.6284); min rho 0.041
    (exact 0.0219: the two particles nearest the centre separate, h grows 24-fold);
    |dE/E| 2.0e-5; min u 0.33.  The collision point shows wall heating (u up to 6.2
    against e* = 3.31 over ~4 particles), excluded from the plateau.  What keeps it
    stable: variable h with a cut-off that lets h grow (with the default h_max of
    1.5 h0 the rarefied particles hit the cap within a few steps and the run stops on
    the h-range flag), the asymmetric energy equation (u positive as p -> 0).
    """
    sc, frames = _run(RARE, check_dt=True)
    _closed_and_positive(frames, 1e-4)
    _rare_collision_checks(frames, {"rare": 0.005, "coll": 0.05, "star": 0.005})


#: measured L1(rho) of the rarefaction side above its 0.01 bound (stable all the same)
_ROUGH = {"max": "L1(rho) on the rarefaction side 0.0106 > 0.01",
          "min": "L1(rho) on the rarefaction side 0.0120 > 0.01"}


@pytest.mark.slow
@pytest.mark.parametrize("symm", [
    pytest.param(s, marks=pytest.mark.xfail(strict=True, reason=_ROUGH[s])) if s in _ROUGH
    else s for s in sorted(SYMMETRISATIONS)])
def test_variable_h_strong_compression_each_symmetrisation(symm):
    """The colliding streams compress the gas 4.26-fold (h shrinks as much): each pairwise
    symmetrisation of h_ij must keep the run finite, positive and the star state within
    2% at 400 particles (h_max 40 h0 so the periodic box stays 2 cut-offs wide).

    Measured (400 particles): every option is stable, with the star state within 0.3%
    (rho*, p*) and min u >= 0.33.  L1(rho) rarefaction / collision side: mean 0.0057 /
    0.067, harmonic 0.0065 / 0.066, kernel_average 0.0073 / 0.074, max 0.0106 / 0.070,
    min 0.0120 / 0.076.  The non-smooth max and min miss the rarefaction bound of 0.01
    (strict xfail: the test fails if they come to meet it).  What keeps it stable: the
    room for h to grow (h_max 40 h0; with the default 1.5 h0 the rarefied particles reach
    the cap within a few steps and the h-range guard stops the run, see
    test_double_rarefaction_and_collision) and variable h itself (the 4.26-fold
    compression leaves constant-h particles with 4x the neighbours)."""
    sc, frames = _run(RARE, [f'sph.symmetrisation="{symm}"', "block.0.dx=0.005",
                             "block.1.dx=0.005", "sph.h_max_factor=40.0"], check_dt=True)
    _closed_and_positive(frames, 1e-4)
    _rare_collision_checks(frames, {"rare": 0.01, "coll": 0.1, "star": 0.02})


def test_an_automatic_dt_is_lowered_where_the_flow_tightens_its_limit(tmp_path, capsys):
    """The run of the test above with time.adapt_dt at its default: the frame that ends
    with dt above the limit is run again from its start with dt = time.cfl x that limit
    (whole steps a frame), and the run goes on; the frames keep their times, every
    written frame meets its limit, and a resume after the lowering takes the same steps
    as the run that did not stop (bit for bit)."""
    import re
    sets = [a for x in ("time.cfl=0.5", "block.0.dx=0.005", "block.1.dx=0.005")
            for a in ("--set", x)]
    whole = tmp_path / "whole.h5"
    assert main(["run", STRONG, "--out", str(whole), "--t-end", "0.003", *sets]) == 0
    err = capsys.readouterr().err
    lowered = re.search(r"t = ([0-9.e+-]+): dt ([0-9.e+-]+) went past the (\w+) time-step "
                        r"limit ([0-9.e+-]+) in the frame from step (\d+); running it again "
                        r"with dt ([0-9.e+-]+) \(time.cfl 0.5 x the limit, (\d+) steps a "
                        r"frame\)", err)
    assert lowered, err
    t, dt0, crit, limit, step, dt1, spf = lowered.groups()
    spf0 = load(STRONG, sets[1::2]).steps_per_frame
    assert crit == "cfl_viscous" and float(dt0) > float(limit)
    assert float(dt1) <= 0.5 * float(limit) * (1 + 1e-3)
    assert float(dt1) == pytest.approx(0.001 / int(spf), rel=1e-3)
    ratio = float(re.search(r"largest dt / time-step limit ([0-9.]+); dt lowered 1 time",
                            err).group(1))
    assert ratio <= 1.0
    d = output.read(whole)
    np.testing.assert_allclose(d["time"], [0.0, 0.001, 0.002, 0.003], rtol=0, atol=1e-15)
    assert np.diff(d["step"]).tolist() == [spf0, int(spf), int(spf)]
    assert int(step) == spf0 and np.all(np.isfinite(d["position"]))
    # stop after the lowering, resume: the same last frame as the run through
    part = tmp_path / "part.h5"
    assert main(["run", STRONG, "--out", str(part), "--t-end", "0.002", "--quiet", *sets]) == 0
    assert main(["run", STRONG, "--resume", str(part), "--t-end", "0.003", "--quiet",
                 *sets]) == 0
    r = output.read(part)
    assert r["step"].tolist() == d["step"].tolist()
    np.testing.assert_array_equal(r["time"], d["time"])
    for key in ("position", "velocity", "density", "energy"):
        np.testing.assert_array_equal(r[key][-1], d[key][-1], err_msg=key)
    # a resume keeps the stored dt and frame length: another t_end can move t_end /
    # n_frames by an ulp (0.00225 / 3 is 0.00075 less one), and t_frame / spf with it,
    # past what the scene's own dt repairs (cli._with_file_dt; a review, 12-24)
    from jaxsph.cli import _resume_dict
    from jaxsph.output import read_checkpoint
    ck = read_checkpoint(part)
    attrs = ck["attrs"]
    sc = load(STRONG, sets[1::2])
    t_frame = float(np.nextafter(attrs["t_frame"], 0.0))
    sim = Simulation(sc.cfg, sc.state, sc.params.replace(dt=t_frame / sc.steps_per_frame),
                     t_frame=t_frame, n_frames=1, steps_per_frame=sc.steps_per_frame,
                     resume=_resume_dict(ck), check_dt=True, adapt_cfl=0.5,
                     log=lambda m: None)
    assert t_frame / attrs["steps_per_frame"] != attrs["dt"]
    assert (sim.dt, sim.t_frame, sim.spf) == (attrs["dt"], attrs["t_frame"],
                                              attrs["steps_per_frame"])
    assert float(sim.params.dt) == attrs["dt"]

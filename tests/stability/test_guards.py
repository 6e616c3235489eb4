"""Run-time guards that stop a run with the step, time, quantity and particles: the
density range, a particle leaving the domain, a constant h above the cut-off's h_max, a
particle too fast for the neighbour list's skin and a neighbour list that keeps
overflowing as particles collapse (:mod:`jaxsph.simulate`)."""
import math
import os
import re

import numpy as np
import pytest

from jaxsph.neighbours import cutoff
from jaxsph.scene import loads
from jaxsph.simulate import Simulation, SimulationError

from helpers import run_case

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DAM = os.path.join(ROOT, "cases", "dam_break_2d.toml")

#: a 10 x 10 patch of still water in a free 2D domain, falling under gravity
FALLING = """
[scene]
name = "falling"
dim = 2
dtype = "float64"
[domain]
lo = [0.0, 0.0]
hi = [1.0, 1.0]
[sph]
density = "continuity"
integrator = "leapfrog"
[eos]
type = "tait"
rho0 = 1000.0
c0 = 20.0
[effects]
gravity = [0.0, -9.81]
[[block]]
name = "blob"
lo = [0.45, 0.45]
hi = [0.55, 0.55]
dx = 0.01
density = 1000.0
[time]
t_end = 0.5
output_every = 0.05
"""


def test_density_range_stops_the_run():
    """The dam break at a/10 with guards.density_range = [990, 1010]: the collapse
    starts within (1000.2 .. 1009.5) and the impact compresses past 1010; the run stops
    at the first step out of range, naming particles and their densities."""
    with pytest.raises(SimulationError) as e:
        run_case(DAM, ["block.0.dx=0.005715", "block.1.dx=0.005715",
                       "guards.density_range=[990.0, 1010.0]"])
    err = e.value
    assert err.quantity == "fluid density outside the scene's guards.density_range"
    assert len(err.particles) >= 1 and err.step > 0 and err.time > 0
    msg = str(err)
    assert f"#{err.particles[0]} at [" in msg and "range [990, 1010])" in msg
    rho = float(msg.split("(rho = ")[1].split(",")[0])
    # as printed: with the hydrostatic column in balance (12-24) the first density out
    # of range was 1010.0003, which five digits printed as 'rho = 1010'
    assert rho < 990.0 or rho > 1010.0


def test_default_density_range_for_tait():
    sc = loads(FALLING)
    assert sc.cfg.density_range == (500.0, 2000.0)
    sc = loads(FALLING, overrides=["guards.density_range=[]"])
    assert sc.cfg.density_range == ()


def test_particle_leaving_the_domain_stops_the_run():
    """A free-falling patch (no walls) leaves through the bottom: the guard fires when
    its lowest particle passes lo - r_cut (beyond the cell list's box).  Free fall from
    y0 = 0.455 gives t = sqrt(2 (y0 + r_cut) / g); the uniform patch feels no pressure
    gradient (rho = rho0 everywhere), so the time is exact up to dt."""
    sc = loads(FALLING)
    rc = cutoff(sc.cfg)
    t_exit = math.sqrt(2 * (0.455 + rc) / 9.81)
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    with pytest.raises(SimulationError) as e:
        sim.run()
    err = e.value
    assert err.quantity.startswith("fluid particle left the domain")
    assert err.time == pytest.approx(t_exit, abs=2 * sc.dt)
    assert len(err.particles) == 10  # the bottom row, all at once
    assert "#0 at [" in str(err)


def test_constant_h_above_the_cut_offs_h_max_is_refused_or_flagged():
    """With constant h the neighbour cut-off is built for h_max = h_max_factor * h; a
    larger h_factor set afterwards (a sweep, a fit, the Python API) would silently miss
    the pairs between kappa h_max and kappa h.  A Simulation refuses it up front; inside a
    compiled rollout (where h_factor is traced) every step raises H_RANGE."""
    import dataclasses

    import jax.numpy as jnp

    from inverse.model import make_model
    from jaxsph.scene import load
    from jaxsph.simulate import H_RANGE, h_factor_limit

    sc = load(os.path.join(ROOT, "cases", "taylor_green_2d.toml"), ["block.0.dx=0.1"])
    limit = h_factor_limit(sc.cfg)
    assert limit == pytest.approx(float(sc.params.h_factor))  # h_max_factor 1 by default
    over = dataclasses.replace(sc.params, h_factor=jnp.asarray(1.1 * limit, jnp.float32))
    with pytest.raises(SimulationError, match="h_max_factor"):
        Simulation(sc.cfg, sc.state, over, t_frame=sc.t_frame, n_frames=1,
                   steps_per_frame=sc.steps_per_frame)
    model = make_model(sc, t_end=0.01, n_frames=1, checkpoint="none")
    _, flags = model.run(model.scene.state, dataclasses.replace(model.scene.params,
                                                                h_factor=over.h_factor))
    assert int(flags) & H_RANGE
    _, flags = model.run(model.scene.state, model.scene.params)  # at the limit: clean
    assert int(flags) == 0
    # the other end: kappa h_factor <= 1 (quintic spline, kappa 3) reaches no neighbour,
    # every SPH sum the particle alone (a fit without a lower bound could go there)
    lone = dataclasses.replace(sc.params, h_factor=jnp.asarray(0.33, jnp.float32))
    with pytest.raises(SimulationError, match="no particle would reach a neighbour"):
        Simulation(sc.cfg, sc.state, lone, t_frame=sc.t_frame, n_frames=1,
                   steps_per_frame=sc.steps_per_frame)
    for hf, flagged in ((0.33, True), (0.34, False)):
        _, flags = model.run(model.scene.state, dataclasses.replace(
            model.scene.params, h_factor=jnp.asarray(hf, jnp.float32)))
        assert bool(int(flags) & H_RANGE) == flagged, hf


def test_a_particle_too_fast_for_the_skin_is_named():
    """Liu & Liu's tube with the default skin (0.3 h_max) instead of its own 0.5, at
    dt = 0.9x the initial limit.  With blocks of one step the list is rebuilt past skin/4,
    so a particle may move skin/4 per step; one behind the shock moves more, and the run
    stops with the step, the time and that particle.  Checked independently: the failing
    step is recomputed from the state before it with a skin so wide that nothing trips,
    and the named particle is the one that moves most in it, by more than skin/4."""
    liu = os.path.join(ROOT, "cases", "sod_liu_liu_1d.toml")
    sets = ["time.cfl=0.9", "sph.skin=0.3"]
    with pytest.raises(SimulationError) as e:
        run_case(liu, sets)
    err = e.value
    assert err.quantity == "skin" and len(err.particles) == 1 and err.step > 1
    assert f"particle #{err.particles[0]} " in str(err) and "raise sph.skin" in str(err)
    from jaxsph.scene import load
    full = load(liu, sets)
    dt = full.t_frame / full.steps_per_frame
    assert err.time == pytest.approx(err.step * dt)
    t_before = (err.step - 1) * dt  # run to the state before the failing step
    sc, sim, frames = run_case(liu, sets + [f"time.t_end={t_before}",
                                            f"time.output_every={t_before}"])
    assert sc.steps_per_frame == err.step - 1
    assert sc.t_frame / sc.steps_per_frame == pytest.approx(dt)
    before = frames[-1][1]
    wide = Simulation(sc.cfg.replace(skin=sc.cfg.h_max), before, sc.params, t_frame=dt,
                      n_frames=1, steps_per_frame=1, log=lambda m: None)
    after = wide.run()
    moved = np.abs(np.asarray(after.x - before.x)[:, 0]) * (np.asarray(after.kind) == 0)
    assert int(np.argmax(moved)) == err.particles[0]
    assert moved.max() > 0.25 * sc.cfg.skin


def test_the_first_guard_to_fire_is_the_one_reported():
    """Sod with continuity density: at step 24 the first low-density particle's h passes
    h_max (the README's accuracy section), and later in the same chunk particles fly past
    half the skin.  The run used to halve its blocks three times on the skin flag, then
    blame the skin for a particle that had moved 1/13 of the allowance; it now reports
    what --debug (one step per call) reports: the h guard, at step 24, particle #800."""
    from jaxsph.scene import load
    sc = load(os.path.join(ROOT, "cases", "sod_shock_tube_1d.toml"),
              ["sph.density=\"continuity\""], t_end=0.01)
    errors, logs = [], []
    for debug in (False, True):
        sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame,
                         n_frames=sc.n_frames, steps_per_frame=sc.steps_per_frame,
                         log=logs.append, debug=debug)
        with pytest.raises(SimulationError) as e:
            sim.run()
        errors.append(e.value)
    plain, debug = errors
    assert plain.step == debug.step == 24
    assert "smoothing length above h_max" in plain.quantity and plain.quantity == debug.quantity
    assert plain.particles == debug.particles == (800,)
    assert not any("rebuilding the neighbour list" in m for m in logs), logs



SHIFTED_TANK = """
[scene]
name = "tank"
dim = 2
[domain]
lo = [0.0, 0.0]
hi = [0.1, 0.2]
[sph]
kernel = "cubic_spline"
density = "continuity"
integrator = "leapfrog"
[eos]
type = "tait"
rho0 = 1000.0
c0 = 10.0
[effects]
gravity = [0.0, -9.81]
shifting = true
[[block]]
name = "water"
lo = [0.0, 0.0]
hi = [0.1, 0.1]
dx = 0.01
hydrostatic = { surface = 0.1, g = 9.81 }
[[block]]
name = "walls"
kind = "wall"
shape = "frame"
lo = [0.0, 0.0]
hi = [0.1, 0.2]
dx = 0.01
wall_pressure = "adami"
density = 1000.0
[time]
t_end = 0.01
"""


def test_a_skin_stop_caused_by_shifting_says_so():
    """Sun shifting at a free surface moves the top row by D grad C, 10^4 times |v| dt in
    the first step, whatever dt is: the skin stop names the shifting, not just dt."""
    sc = loads(SHIFTED_TANK)
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    with pytest.raises(SimulationError, match="particle shifting .*form 'sun'.* not meant "
                                              "for free surfaces"):
        sim.run()


EXPLODING = """
[scene]
name = "exploding"
dim = 2
dtype = "float64"
[domain]
lo = [-1.0, -1.0]
hi = [1.0, 1.0]
[sph]
density = "continuity"
integrator = "euler"
skin = 20.0
[eos]
type = "tait"
rho0 = 1.0
c0 = 1.0
[[block]]
lo = [-0.5, -0.5]
hi = [0.5, 0.5]
dx = 0.1
density = 1.0
velocity = ["20*x", "20*y"]
[guards]
density_range = []
[time]
t_end = 0.2
dt = 0.05
allow_dt_above_limit = true
output_every = 0.05
"""


def test_a_negative_density_is_named_with_its_value():
    """A patch expanding at 20 x its size per unit time, one explicit Euler step of 0.05:
    continuity drives rho_i = 1 + dt sum_j m_j v_ij . grad W_ij below zero at the patch's
    edge.  The message names each particle with its density, which must be the Euler
    step's rho_i computed here from the right-hand side (it used to say only "non-finite
    value")."""
    import re

    from jaxsph import neighbours
    from jaxsph.rhs import make_rhs
    sc = loads(EXPLODING)
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    with pytest.raises(SimulationError) as e:
        sim.run()
    err, msg = e.value, str(e.value)
    assert err.step == 1 and "non-positive density" in err.quantity
    idx = neighbours.make(sc.cfg, warn=False).allocate(sc.state.x).idx
    rates, _ = make_rhs(sc.cfg)(sc.state, sc.params, idx)
    rho1 = np.asarray(sc.state.rho) + float(sc.params.dt) * np.asarray(rates.drho)
    found = re.findall(r"#(\d+) at \[[^]]*\] \(rho = (-?[0-9.e+-]+) <= 0\)", msg)
    assert [int(i) for i, _ in found] == list(err.particles), msg
    for i, r in found:
        assert float(r) == pytest.approx(rho1[int(i)], rel=1e-4) and rho1[int(i)] <= 0
    assert int(np.sum(rho1 <= 0)) == int(re.search(r"(\d+) particle\(s\)", msg).group(1))


#: a 20 x 20 patch moving homologously towards its centre (v = -(x - x_c)), with a sound
#: speed too low (0.05, against |v| up to 0.28) to stop it and the density guard off: every
#: particle reaches the centre at t = 1, so the neighbour count grows as 1 / (1 - t)^2
COLLAPSE = """
[scene]
name = "collapse"
dim = 2
[domain]
lo = [0.0, 0.0]
hi = [1.0, 1.0]
[sph]
density = "continuity"
integrator = "leapfrog"
neighbour_format = "{fmt}"
rebuild_every = 3
[eos]
type = "linear"
rho0 = 1.0
c0 = 0.05
[[block]]
name = "blob"
lo = [0.3, 0.3]
hi = [0.7, 0.7]
dx = 0.02
density = 1.0
velocity = ["-(x-0.5)", "-(y-0.5)"]
[guards]
density_range = []
[time]
t_end = {t_end}
dt = {dt}
allow_dt_above_limit = true
output_every = {every}
"""


def _collapse(t_end, fmt="dense", dt=0.002, every=0.05, **kw):
    sc = loads(COLLAPSE.format(t_end=t_end, fmt=fmt, dt=repr(dt), every=repr(every)),
               file="collapse.toml")
    msgs = []
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=msgs.append, **kw)
    return sc, sim, msgs


def test_a_growing_neighbour_list_is_re_allocated_and_the_run_goes_on():
    """Up to t = 0.3 the collapsing patch needs 2.5x its initial neighbours (60 of 24,
    measured): a growth within the ceiling (4x for a liquid EOS), so the list is
    re-allocated (each time said, with the step) and the run ends."""
    sc, sim, msgs = _collapse(0.3)
    sim.run()
    assert 2 <= sim.stats.reallocations <= 4, msgs
    assert all(" overflowed at step " in m and "re-running the frame" in m for m in msgs), msgs
    assert sim.initial_occupancy == 24 and sim.stats.capacity <= 4 * 24


# the sparse list's ceiling is slow (22 s); its growth and overflow flags have default
# tests of their own (tests/test_neighbours.py)
@pytest.mark.parametrize("fmt", ["dense", pytest.param("sparse", marks=pytest.mark.slow)])
def test_a_collapse_stops_at_the_neighbour_ceiling_naming_the_particles(fmt):
    """The patch left to collapse: the list may grow to 4x its initial need and no
    further, and the first block where a particle needs more stops the run, at t = 0.48
    (dense, measured; 100 neighbours > 96) and 0.53 (sparse, all pairs past 4x), after
    at most 4 re-allocations.  The old rule (1.5x more per overflow, a stop after 8) let
    this run finish with 387 neighbours a particle (and re-ran a 1600-particle frame
    collapsing within itself 8 times, 90 s, for "particles are clumping" alone).  The message
    names the step, time, the most crowded particles and their counts against the
    capacity, and what to change; checked independently for dense: the same scene run
    with the ceiling raised, up to that step, has that particle with that count."""
    sc, sim, msgs = _collapse(1.0, fmt)
    with pytest.raises(SimulationError) as e:
        sim.run()
    err, msg = e.value, str(e.value)
    dt = sc.t_frame / sc.steps_per_frame
    assert err.quantity == "neighbours" and len(err.particles) == 5
    assert err.time == pytest.approx(err.step * dt) and 0.4 < err.time < 0.6
    assert sim.stats.reallocations <= 4, msgs
    assert msg.startswith(f"run stopped at step {err.step} (t = ")
    assert "particles are clumping" in msg and "the capacity is at its ceiling, 4x" in msg
    assert f"The most crowded: #{err.particles[0]} at [" in msg
    assert "guards.density_range is off" in msg and "max_neighbour_growth" in msg
    if fmt == "sparse":
        m = re.search(r"the list needs (\d+) pairs against a capacity of (\d+), ", msg)
        assert m, msg
        pairs, cap = int(m.group(1)), int(m.group(2))
        assert cap == sim.stats.capacity <= 4 * sim.initial_occupancy < pairs
        return
    m = re.search(rf"particle #{err.particles[0]} needs (\d+) neighbours against a "
                  r"capacity of (\d+) per particle", msg)
    assert m, msg
    count, cap = int(m.group(1)), int(m.group(2))
    assert cap == sim.stats.capacity <= 4 * 24 < count
    # the same run, the ceiling raised, stopped at that step: that particle, that count
    from jaxsph import neighbours
    t = err.step * dt
    sc2, wide, _ = _collapse(t, dt=dt, every=t, max_neighbour_growth=100.0)
    assert sc2.steps_per_frame == err.step and sc2.n_frames == 1
    state = wide.run()
    rows = neighbours.row_counts(wide.search.allocate(state.x), state.n)
    assert int(rows.max()) == count and int(rows[err.particles[0]]) == count


def test_the_growth_bound_is_a_scene_key(tmp_path, capsys):
    """guards.max_neighbour_growth reaches `jaxsph run`: the collapse to t = 0.3 (2.5x
    its initial need, which the default 4x lets finish) stops at a bound of 2x; values
    below 1 are refused at load."""
    from jaxsph.cli import main
    text = COLLAPSE.format(t_end=0.3, fmt="dense", dt="0.002", every="0.05").replace(
        "density_range = []", "density_range = []\nmax_neighbour_growth = 2.0")
    path = tmp_path / "collapse.toml"
    path.write_text(text)
    rc = main(["run", str(path), "--out", str(tmp_path / "c.h5"), "--quiet"])
    err = capsys.readouterr().err
    assert rc != 0 and "the capacity is at its ceiling, 2x the initial need" in err, err
    path.write_text(text.replace("max_neighbour_growth = 2.0", "max_neighbour_growth = 0.5"))
    assert main(["info", str(path)]) == 2
    assert "guards.max_neighbour_growth: 0.5 is below 1" in capsys.readouterr().err


def test_a_resumed_run_keeps_the_growth_bounds_reference(tmp_path, capsys):
    """The clumping bound is measured from the first frame's need, also across a resume:
    the collapse run to t = 0.3 under a bound of 3x (it needs 2.5x there), then resumed
    to t = 0.45, stops at the same step, with the same reference (24), as the
    uninterrupted run to t = 0.45.  Before the checkpoint kept the reference, the resume
    measured it from the resumed list (60) and allowed 3x that."""
    from jaxsph.cli import main
    text = COLLAPSE.format(t_end=0.3, fmt="dense", dt="0.002", every="0.05").replace(
        "density_range = []", "density_range = []\nmax_neighbour_growth = 3.0")
    path = tmp_path / "collapse.toml"
    path.write_text(text)

    def stop(argv):
        rc = main(argv + ["--quiet"])
        err = capsys.readouterr().err
        m = re.search(r"run stopped at step (\d+) .*the largest initial count \((\d+)\); "
                      r"the capacity is at its ceiling, 3x", err, re.S)
        assert rc != 0 and m, err
        return int(m.group(1)), int(m.group(2))

    whole = stop(["run", str(path), "--out", str(tmp_path / "whole.h5"), "--t-end", "0.45"])
    part = tmp_path / "part.h5"
    assert main(["run", str(path), "--out", str(part), "--quiet"]) == 0
    capsys.readouterr()
    assert stop(["run", str(path), "--resume", str(part), "--t-end", "0.45"]) == whole
    assert whole[1] == 24


def test_a_report_replays_the_frame_to_the_failing_step_exactly():
    """A report's particles are taken from the frame replayed up to the bad step
    (Simulation._replay, one stoppable program).  Against plain steps with the list
    updated at every block start (periodic wrap included): the state after step s equals
    them to 1e-12 for s inside the first block, at a block's end, one past it and at the
    frame's end, and differs from the state one step later by far more."""
    import jax
    from jaxsph.simulate import _wrap_periodic, make_step
    from jaxsph.scene import load
    sc = load(os.path.join(ROOT, "cases", "taylor_green_2d.toml"),
              ["block.0.dx=0.1", 'scene.dtype="float64"', "time.output_every=0.05",
               "sph.rebuild_every=4",  # a drift of 2: particles cross the periodic x = 1
               'block.0.velocity=["2 - cos(2*pi*x)*sin(2*pi*y)", "sin(2*pi*x)*cos(2*pi*y)"]'],
              t_end=0.05)
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=1,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    k, spf = sim.cfg.rebuild_every, sim.spf
    assert k == 4 and spf >= 3 * k
    step, wrap = jax.jit(make_step(sim.cfg)[1]), _wrap_periodic(sim.cfg)
    carry, nbrs, plain, folded = sim.carry, sim.nbrs, [], 0
    for i in range(spf):
        if i % k == 0:  # a block start: positions folded into the box, the list updated
            x = np.asarray(carry.state.x)
            carry = wrap(carry)
            folded += int(np.sum(np.asarray(carry.state.x) != x))
            nbrs = sim.search.update(carry.state.x, nbrs)
        carry = step(carry, nbrs.idx, sim.params)
        plain.append(np.asarray(carry.state.x))
    assert folded > 0  # the replay's block starts must fold them as the run does
    for s in (2, k, k + 1, spf):
        got = np.asarray(sim._replay(0, s).x)
        np.testing.assert_allclose(got, plain[s - 1], rtol=0, atol=1e-12)
        if s < spf:
            assert np.max(np.abs(got - plain[s])) > 1e-9


def test_the_h_range_flag_names_a_walls_r0_only_where_the_scene_has_repulsive_walls():
    """H_RANGE is shared by three causes (_param_flags); with the configuration, the words
    drop the repulsive walls' r0 where the scene has none."""
    from jaxsph.scene import load
    from jaxsph.simulate import H_RANGE, describe_flags
    plain = load("cases/sod_shock_tube_1d.toml").cfg
    assert "r0" in describe_flags(H_RANGE)
    assert "r0" not in describe_flags(H_RANGE, plain)
    assert describe_flags(H_RANGE, plain).startswith("smoothing length above h_max")
    from test_walls import REPULSIVE_FLOOR, TANK
    walled = loads(TANK.format(effects="", vy=0.0, walls=REPULSIVE_FLOOR), file="w.toml").cfg
    assert describe_flags(H_RANGE, walled) == describe_flags(H_RANGE)

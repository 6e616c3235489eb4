"""Vmapped sweeps against sequential runs, per-member flags, HDF5 layout, sharding."""
import dataclasses
import os
import re
import signal
import subprocess
import sys

import h5py
import numpy as np
import pytest

from helpers import jaxsph_main
from inverse import sweep
from jaxsph.cli import main
from jaxsph.scene import load
from jaxsph.simulate import OVERFLOW, Simulation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TG = os.path.join(ROOT, "cases", "taylor_green_2d.toml")
SMALL = ["block.0.dx=0.1", 'scene.dtype="float64"', "time.output_every=0.01"]


def _jaxsph(*args):
    """``jaxsph ARGS`` in a process of its own, as a user runs it."""
    return subprocess.run([sys.executable, "-m", "jaxsph.cli", *args], capture_output=True,
                          text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": ROOT})


def _sequential_ke(mu):
    sc = load(TG, SMALL + [f"effects.physical_viscosity.mu={mu}"], t_end=0.02)
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    s = sim.run()
    return 0.5 * float(np.sum(np.asarray(s.m) * np.sum(np.asarray(s.v) ** 2, 1)))


def test_vmapped_members_match_sequential_runs():
    sc = load(TG, SMALL, t_end=0.02)
    mus = np.array([0.005, 0.02, 0.05])
    r = sweep.run_sweep(sc, {"mu": mus})
    assert r.flags.tolist() == [0, 0, 0] and not r.wall_crossing.any()
    assert r.frames["position"].shape == (3, sc.n_frames + 1, sc.n_particles, 2)
    for i, mu in [(0, mus[0]), (2, mus[2])]:
        assert r.summary[i] == pytest.approx(_sequential_ke(mu), rel=1e-10)
    assert r.summary[0] > r.summary[1] > r.summary[2]  # more viscosity, less energy



def test_a_members_frames_are_the_fields_its_run_writes():
    """Density and pressure of every frame, the first too, are those a Simulation of
    the member writes (the Sod tube's summation density re-summed at the frame's
    positions, its pressure from that density), and max_density reads that density.
    Before, the sweep wrote the carry's density and pressure, a step behind the
    positions, and at the first frame the scene's given density: 0.311 for 0.194 at
    x = 0.025 on this tube (a user's comparison of the two files)."""
    sc = load(os.path.join(ROOT, "cases", "sod_shock_tube_1d.toml"),
              ["block.0.dx=0.00625", "block.1.dx=0.05", "block.2.dx=0.00625",
               "block.3.dx=0.05", 'scene.dtype="float64"', "time.output_every=0.025"],
              t_end=0.05)
    assert sc.cfg.density == "summation" and sc.n_frames == 2
    alphas = np.array([0.5, 1.0])
    r = sweep.run_sweep(sc, {"alpha": alphas}, fit_dt=False, observable="max_density")
    assert r.flags.tolist() == [0, 0]
    fluid = np.asarray(sc.state.kind) == 0
    for i, a in enumerate(alphas):
        p = dataclasses.replace(sc.params, alpha=np.float64(a))
        got = []
        Simulation(sc.cfg, sc.state, p, t_frame=sc.t_frame, n_frames=sc.n_frames,
                   steps_per_frame=sc.steps_per_frame, log=lambda m: None).run(
            writer=lambda s, aux, t, step: got.append((np.asarray(s.x), np.asarray(aux.rho),
                                                       np.asarray(aux.p))))
        assert len(got) == 3
        for k, (x, rho, pr) in enumerate(got):
            np.testing.assert_allclose(r.frames["position"][i, k], x, rtol=0, atol=1e-12)
            np.testing.assert_allclose(r.frames["density"][i, k], rho, rtol=1e-10)
            np.testing.assert_allclose(r.frames["pressure"][i, k], pr, rtol=1e-10, atol=1e-12)
        assert r.summary[i] == pytest.approx(np.max(got[-1][1][fluid]), rel=1e-12)


def test_members_sharing_neighbour_lists_match_their_own_runs():
    """A cell-list case (Taylor-Green, N = 400, float64): the members' chunk rebuilds
    their lists as one shared build (the members stay within skin/8 of each other), and
    each member's state equals a run of that member alone, with lists of its own, to
    1e-10."""
    import jax
    import jax.numpy as jnp
    from jaxsph import neighbours
    from jaxsph.simulate import initial_carry, make_chunk
    sc = load(TG, ["block.0.dx=0.05", 'scene.dtype="float64"', "time.output_every=0.02"],
              t_end=0.02)
    cfg = sc.cfg
    assert neighbours.uses_cell_list(cfg)
    search = neighbours.make(cfg, warn=False)
    nb = neighbours.allocate_with_room(search, sc.state.x, 1.25)
    n_blocks = sc.steps_per_frame // cfg.rebuild_every
    assert n_blocks >= 3  # several rebuilds
    mus = np.array([0.005, 0.02, 0.05])
    params = [dataclasses.replace(sc.params, mu=jnp.asarray(mu)) for mu in mus]
    stack = lambda ts: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ts)  # noqa: E731
    one = jax.jit(make_chunk(cfg, search, n_blocks))
    alone = [one(initial_carry(cfg, sc.state, p, nb.idx), nb, p, 0) for p in params]
    carry = stack([initial_carry(cfg, sc.state, p, nb.idx) for p in params])
    nbs = stack([nb] * 3)
    c, nbs, flags, _ = jax.jit(make_chunk(cfg, search, n_blocks, members=True))(
        carry, nbs, stack(params), 0)
    assert np.asarray(flags).tolist() == [0, 0, 0]
    ref = np.asarray(nbs.reference_position)  # the last build's positions: ...
    assert not np.array_equal(np.asarray(nb.reference_position), ref[0])  # rebuilt ...
    assert all(np.array_equal(ref[0], ref[k]) for k in (1, 2))  # ... once, shared
    assert not np.array_equal(np.asarray(c.state.x[0]), np.asarray(c.state.x[2]))
    for k in range(3):
        for name in ("x", "v", "rho"):
            np.testing.assert_allclose(np.asarray(getattr(c.state, name)[k]),
                                       np.asarray(getattr(alone[k][0].state, name)),
                                       rtol=1e-10, atol=1e-12, err_msg=name)
    assert not np.allclose(np.asarray(c.state.v[0]), np.asarray(c.state.v[2]), rtol=1e-6)


@pytest.mark.parametrize("batch", [1, 2])
def test_member_batches_match_sequential_runs(batch):
    """Members run in vmapped batches one after another (lax.map) give each member's own
    run: 5 members in batches of 1 or 2 (padded to 5 or 6)."""
    sc = load(TG, SMALL, t_end=0.02)
    mus = np.array([0.005, 0.01, 0.02, 0.03, 0.05])
    r = sweep.run_sweep(sc, {"mu": mus}, member_batch=batch)
    assert r.member_batch == batch and r.summary.shape == (5,)
    assert r.frames["position"].shape == (5, sc.n_frames + 1, sc.n_particles, 2)
    for i in (0, 3, 4):  # first, inside the last full batch, the padded last one
        assert r.summary[i] == pytest.approx(_sequential_ke(mus[i]), rel=1e-10)
    with pytest.raises(sweep.SweepError, match="member-batch"):
        sweep.run_sweep(sc, {"mu": mus}, member_batch=-1)


def test_automatic_member_batch():
    """All members at once on an accelerator; on a CPU as many as fit the pair-slot
    budget, at least one."""
    budget = sweep.CPU_BATCH_PAIR_SLOTS
    assert sweep.member_batch_size(32, 10 ** 6, "gpu") == 32
    assert sweep.member_batch_size(32, budget // 8, "cpu") == 8
    assert sweep.member_batch_size(32, budget // 100, "cpu") == 32
    assert sweep.member_batch_size(32, 2 * budget, "cpu") == 1
    assert sweep.member_batch_size(32, budget // 29, "cpu") == 16  # balanced, no padding
    assert sweep.member_batch_size(30, budget // 8, "cpu") == 8    # 4 batches, 2 padded


def test_grid_parse_and_errors():
    vals = sweep.grid([sweep.parse_param("alpha=0.1:2.0:3"), sweep.parse_param("beta=1,2")])
    assert len(vals["alpha"]) == 6 and sorted(set(vals["beta"])) == [1.0, 2.0]
    np.testing.assert_allclose(sorted(set(vals["alpha"])), [0.1, 1.05, 2.0])
    with pytest.raises(sweep.SweepError, match="did you mean 'alpha'"):
        sweep.parse_param("alpah=0:1:2")
    with pytest.raises(sweep.SweepError, match="NAME=LO:HI:N"):
        sweep.parse_param("alpha")
    # each malformed range says what is wrong with it, in the command's own terms
    for text, why in (("mu=0.01:0.02", "has 2 fields, not 3"),
                      ("mu=0.01:0.02:x", "N = 'x' is not a whole number"),
                      ("mu=0.01:0.02:0", "N must be >= 1, got 0"),
                      # linspace from inf: numpy's warnings, then 'got nan'
                      ("mu=inf:1:3", "mu must be finite, got inf"),
                      ("mu=1:-inf:3", "mu must be finite, got -inf"),
                      ("mu=0.01,abc", "has a value that is not a number"),
                      ("gravity=0,1", "gravity: a vector; a sweep varies scalar constants"),
                      ("dt=1e-4,2e-4", "dt: the members share the scene's dt")):
        with pytest.raises(sweep.SweepError, match=why):
            sweep.parse_param(text)




def _simulation_ke(sc, **values):
    import dataclasses
    import jax.numpy as jnp
    p = dataclasses.replace(sc.params, **{k: jnp.asarray(v, sc.params.alpha.dtype)
                                          for k, v in values.items()})
    sim = Simulation(sc.cfg, sc.state, p, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    s = sim.run()
    fluid = np.asarray(s.kind) == 0
    return 0.5 * float(np.sum((np.asarray(s.m) * np.sum(np.asarray(s.v) ** 2, 1))[fluid]))


def test_an_overflowing_list_grows_and_the_frame_runs_again():
    """Dam break with no spare neighbour room: a member's list overflows in the second
    frame; the sweep grows the shared capacity, runs that frame again, and each member
    ends as its own Simulation (which grows its list the same way) does."""
    sc = load(os.path.join(ROOT, "cases", "dam_break_2d.toml"),
              ['scene.dtype="float64"', "time.output_every=0.025"], t_end=0.05)
    alphas = np.array([0.05, 0.3])
    msgs = []
    r = sweep.run_sweep(sc, {"alpha": alphas}, capacity_factor=1.0, log=msgs.append,
                        fit_dt=False)  # the scene's dt, as the Simulations run
    assert r.reallocations >= 1 and any("overflowed" in m for m in msgs), msgs
    assert r.flags.tolist() == [0, 0]
    for i, a in enumerate(alphas):
        assert r.summary[i] == pytest.approx(_simulation_ke(sc, alpha=a), rel=1e-10)


# slow (37 s): 21 programs, one per growth; the default run keeps a sweep's growth
# (test_an_overflowing_list_grows_and_the_frame_runs_again) and a run's stop at the ceiling
# (stability/test_guards.py, the dense list)
@pytest.mark.slow
def test_a_collapsing_member_is_flagged_at_the_growth_ceiling():
    """The collapsing patch of the guard tests (c0 = 0.05) beside one that pressure
    holds (c0 = 0.3), to t = 0.6: the shared capacity grows to 4x the initial need (24)
    and no further, the collapsing member is flagged as overflowing and the other runs
    on, as its own Simulation does (the ceiling is reached at t = 0.5).  Before the
    ceiling, the same sweep to t = 0.8 grew the list 6 times, to every particle (400 a
    row), and reported the collapse clean."""
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from stability.test_guards import COLLAPSE
    from jaxsph.scene import loads
    text = COLLAPSE.format(t_end=0.6, fmt="dense", dt="0.002", every="0.1")
    sc = loads(text.replace("dim = 2", 'dim = 2\ndtype = "float64"'), file="collapse.toml")
    msgs = []
    r = sweep.run_sweep(sc, {"c0": np.array([0.05, 0.3])}, log=msgs.append)
    assert r.flags.tolist() == [OVERFLOW, 0], msgs
    assert r.capacity == 4 * 24 and r.reallocations <= 4, msgs
    assert any("at its ceiling, 4x the initial need (24" in m for m in msgs), msgs
    assert r.summary[1] == pytest.approx(_simulation_ke(sc, c0=0.3), rel=1e-10)


def test_a_particle_past_half_the_skin_halves_the_blocks():
    """Blocks of 16 steps between neighbour checks are too long for this flow: the
    sweep halves them (16 -> 8 -> 4) and runs the frame again, as a Simulation does."""
    sc = load(TG, ["block.0.dx=0.1", 'scene.dtype="float64"', "time.output_every=0.05",
                   "sph.rebuild_every=24"], t_end=0.1)
    assert sc.cfg.rebuild_every == 16
    mus = np.array([0.005, 0.05])
    r = sweep.run_sweep(sc, {"mu": mus})
    assert r.rebuild_every < 16 and r.flags.tolist() == [0, 0]
    for i, mu in enumerate(mus):
        assert r.summary[i] == pytest.approx(_simulation_ke(sc, mu=mu), rel=1e-10)


def test_a_parameter_the_scene_does_not_read_is_refused():
    """Taylor-Green has no artificial viscosity: an alpha sweep would be 32 equal runs."""
    sc = load(TG, SMALL, t_end=0.02)
    with pytest.raises(sweep.SweepError, match="alpha: not read by this scene's compiled "
                                               "step .*physical_viscosity"):
        sweep.run_sweep(sc, {"mu": np.array([0.01, 0.02]), "alpha": np.array([0.5, 1.0])})


def test_a_refused_sweep_prints_no_header(capsys):
    """The refusal is the only line: the header ('jaxsph: sweep ...: 2 members ...') came
    above it, as if the sweep had started."""
    rc, _, err = jaxsph_main(capsys, "sweep", TG, "--param", "alpha=0.5,1", "--t-end", "0.02",
                             "--set", "block.0.dx=0.1")
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "alpha: not read by this scene's compiled step" in err


def test_an_h_factor_beyond_the_cut_off_is_refused():
    """Constant h: the cut-off holds h_factor <= 1.3 for this scene (h_max_factor 1); 1.5
    would miss pairs, so the sweep stops before it runs, and says what to raise."""
    sc = load(TG, SMALL, t_end=0.02)
    with pytest.raises(sweep.SweepError, match=r"h_factor 1.5 .*h_factor <= 1.3.*h_max_factor"):
        sweep.run_sweep(sc, {"h_factor": np.array([1.2, 1.5])})
    # room up to 1.56 (at dx = 0.05: the periodic box must hold twice the larger support)
    sc = load(TG, ["block.0.dx=0.05", "time.output_every=0.01", "sph.h_max_factor=1.2"],
              t_end=0.01)
    r = sweep.run_sweep(sc, {"h_factor": np.array([1.2, 1.5])}, keep_frames=False)
    assert r.flags.tolist() == [0, 0]


SOD = os.path.join(ROOT, "cases", "sod_shock_tube_1d.toml")


def test_an_h_factor_whose_support_misses_dx_is_refused():
    """The smallest member counts too: h_factor 0.3 (kappa h = 0.6 dx, no neighbour) beside
    1.3 ran with each SPH sum holding the particle alone (only the largest was checked)."""
    sc = load(TG, ["block.0.dx=0.1"], t_end=0.002)
    with pytest.raises(sweep.SweepError, match=r"--param h_factor 0.3 gives a kernel support"):
        sweep.run_sweep(sc, {"h_factor": np.array([0.3, 1.3])}, keep_frames=False)


def test_an_h_factor_its_dummy_walls_cannot_hold_is_refused():
    """Variable h: the tube's 4-row end walls fill kappa h_factor dx up to h_factor 2.0;
    the scene file refuses 2.2, and a sweep member or a fit's bound at 2.2 is refused the
    same way (they ran, with the wall's kernel support cut short)."""
    from jaxsph.scene import SceneError
    tiny = ["block.0.dx=0.00625", "block.1.dx=0.05", "block.2.dx=0.00625", "block.3.dx=0.05"]
    with pytest.raises(SceneError, match="4 rows of dummy particles"):
        load(SOD, tiny + ["sph.h_factor=2.2"])
    sc = load(SOD, tiny, t_end=1e-3)
    assert sc.h_factor_problem(2.0) is None
    with pytest.raises(sweep.SweepError, match=r"--param h_factor 2.2 needs 5 rows of dummy "
                                               r"particles in block\[2\] \('left_end'\)"):
        sweep.run_sweep(sc, {"h_factor": np.array([2.0, 2.2])}, keep_frames=False)


def test_a_surge_front_where_it_means_nothing_is_refused(capsys):
    """The front is the fluid's largest x near the floor: Taylor-Green wraps x and the
    tube is 1D (x is also the vertical).  Both refuse it, on the command line before it
    announces the sweep; the dam break, with a floor and walls, reports it."""
    sc = load(TG, SMALL, t_end=0.02)
    with pytest.raises(sweep.SweepError, match="--observable front: .*periodic x axis"):
        sweep.run_sweep(sc, {"mu": np.array([0.01, 0.02])}, observable="front")
    rc, _, err = jaxsph_main(capsys, "sweep", SOD, "--param", "alpha=0.5,1", "--observable",
                             "front", "--out", os.devnull)
    assert rc == 2 and err.splitlines() == [
        "jaxsph: error: --observable front: the surge front needs a floor below the fluid "
        "(dim >= 2); this scene is 1D, where x is also the vertical axis"], err
    dam = load(os.path.join(ROOT, "cases", "dam_break_2d.toml"),
               ["block.0.dx=0.005715", "block.1.dx=0.005715",
                "time.output_every=0.002"], t_end=0.002)
    r = sweep.run_sweep(dam, {"alpha": np.array([0.05, 0.1])}, observable="front",
                        keep_frames=False)
    x_fluid = np.asarray(dam.state.x)[np.asarray(dam.state.kind) == 0, 0]
    # 2 ms in, the front has hardly moved from the column's toe
    assert r.summary == pytest.approx(x_fluid.max() - dam.cfg.lo[0], abs=2 * dam.cfg.dx)


def test_the_front_stands_on_the_fluids_floor_where_the_domain_reaches_below_it():
    """The hydrostatic tank's domain starts 1.5 dx below its floor, to hold the wall
    particles. The front's floor and origin come from the fluid's initial bottom and back
    (inverse.observables.front_defaults with the initial state), so the resting column's
    front is its width; from the domain's lo every fluid particle was above the band and
    the front read -0.608 m for a 0.1 m column."""
    tank = load(os.path.join(ROOT, "cases", "hydrostatic_tank_2d.toml"),
                ["time.output_every=0.002"], t_end=0.002)
    assert tank.cfg.lo[-1] < 0.0
    r = sweep.run_sweep(tank, {"c0": np.array([20.0, 30.0])}, observable="front",
                        keep_frames=False)
    x = np.asarray(tank.state.x)[np.asarray(tank.state.kind) == 0, 0]
    width = x.max() - x.min() + tank.cfg.dx  # the column at rest: back to front
    assert r.summary == pytest.approx([width - 0.5 * tank.cfg.dx] * 2, abs=0.25 * tank.cfg.dx)


@pytest.mark.parametrize("case,key,name,bad", [
    (SOD, "effects.artificial_viscosity.alpha", "alpha", -1.0),
    (SOD, "effects.artificial_viscosity.beta", "beta", -0.5),
    (SOD, "sph.h_factor", "h_factor", 0.0),
    (SOD, "eos.gamma", "gamma", 0.0),
    (TG, "eos.c0", "c0", -10.0),
    (TG, "effects.physical_viscosity.mu", "mu", 0.0),
    (TG, "eos.p_background", "p_background", -1.0),
], ids=["alpha", "beta", "h_factor", "gamma", "c0", "mu", "p_background"])
def test_a_member_value_no_scene_file_accepts_is_refused(capsys, case, key, name, bad):
    """A scene file refuses alpha = -1 (anti-dissipation), c0 = -10, mu = 0, ...; a sweep
    member with that value is refused the same way, before anything runs, instead of
    running a model that is not one (jaxsph.state.PARAM_DOMAINS)."""
    from jaxsph.scene import SceneError
    with pytest.raises(SceneError, match=f"{key}: must be"):
        load(case, [f"{key}={bad}"])
    sc = load(case, SMALL[:1] if case == TG else [], t_end=1e-3)
    good = float(np.asarray(getattr(sc.params, name)))
    with pytest.raises(sweep.SweepError, match=f"--param {name} must be .*got {bad:g}"):
        sweep.run_sweep(sc, {name: np.array([good, bad])}, keep_frames=False)
    if name == "alpha":  # the command line says so before it announces the sweep
        rc, _, err = jaxsph_main(capsys, "sweep", case, "--param", f"alpha={good},{bad}",
                                 "--out", os.devnull)
        assert rc == 2 and err.splitlines() == [
            f"jaxsph: error: --param alpha must be >= 0, got {bad:g}, which no scene file "
            "would accept"], err


def test_the_dt_advice_holds_where_the_frame_sets_dt():
    """Frames of 0.0005 shorter than cfl x the limit (0.0033): dt is the frame, one step
    each. A c0 = 100 member runs 1.54x over its own limit; the advised cfl brings every
    member within it. cfl / 1.54, the earlier advice, left dt where it was, and a rerun
    with it advised a smaller cfl again."""
    sets = ["block.0.dx=0.1", "time.output_every=0.0005"]
    sc = load(TG, sets, t_end=0.01)
    assert sc.steps_per_frame == 1 and sc.dt < 0.5 * min(sc.limits.values())
    c0 = {"c0": np.array([10.0, 100.0])}
    r = sweep.run_sweep(sc, c0, keep_frames=False, fit_dt=False)  # the scene's dt
    assert r.dt_ratio[1] > 1.5
    fix = sweep.dt_advice(r, sc).split("--set ")[1].split(" ")[0]
    assert fix.startswith("time.cfl=")
    held = sweep.run_sweep(load(TG, sets + [fix], t_end=0.01), c0, keep_frames=False,
                           fit_dt=False)
    assert np.all(held.dt_ratio <= 1.0 + sweep.DT_TOLERANCE), (fix, held.dt_ratio)


def test_an_automatic_dt_is_lowered_to_the_strictest_members_limit():
    """A c0 = 100 member in a scene set for c0 = 10: the shared automatic dt is the one
    a run of that member alone picks (cfl x its limit, whole steps a frame), so that
    member's run is that single run, and no member starts above its limit."""
    sets = SMALL
    sc = load(TG, sets, t_end=0.02)
    r = sweep.run_sweep(sc, {"c0": np.array([10.0, 100.0])}, keep_frames=False)
    alone = load(TG, sets + ["eos.c0=100"], t_end=0.02)
    assert alone.dt < 0.5 * sc.dt
    assert r.dt == pytest.approx(alone.dt, rel=1e-12)
    assert np.all(r.dt_ratio <= 1.0 + sweep.DT_TOLERANCE), r.dt_ratio
    sim = Simulation(alone.cfg, alone.state, alone.params, t_frame=alone.t_frame,
                     n_frames=alone.n_frames, steps_per_frame=alone.steps_per_frame,
                     log=lambda m: None)
    s = sim.run()
    ke = 0.5 * float(np.sum(np.asarray(s.m) * np.sum(np.asarray(s.v) ** 2, 1)))
    assert r.summary[1] == pytest.approx(ke, rel=1e-10)
    # a basis for the advice: the strictest member's limit, not the scene's
    assert r.dt_basis == pytest.approx(min(alone.limits.values()), rel=1e-9)


def test_a_given_dt_above_a_members_limit_is_refused_unless_allowed():
    """time.dt between the c0 = 10 and c0 = 100 limits: refused, naming the member, as
    ``jaxsph run`` refuses it for that member alone; allowed, it runs at that dt and
    the member is reported above its limit."""
    sets = SMALL + ["time.dt=0.002"]
    c0 = {"c0": np.array([10.0, 100.0])}
    with pytest.raises(sweep.SweepError, match=r"member 1 \(c0 = 100\).*allow_dt_above"):
        sweep.run_sweep(load(TG, sets, t_end=0.02), c0, keep_frames=False)
    with pytest.raises(Exception, match="above the"):
        load(TG, sets + ["eos.c0=100"], t_end=0.02)
    sc = load(TG, sets + ["time.allow_dt_above_limit=true"], t_end=0.02)
    r = sweep.run_sweep(sc, c0, keep_frames=False)
    assert r.dt == sc.dt and r.dt_ratio[0] <= 1.0 < r.dt_ratio[1]


def test_a_member_gone_non_finite_keeps_its_dt_ratio_for_the_advice():
    """At the scene's dt a c0 = 80 member starts 6.9x above its limit and goes NaN; its
    ratio stays the one it had (the advice crashed on a NaN maximum)."""
    sc = load(TG, ["block.0.dx=0.1", "time.output_every=0.05"], t_end=0.1)
    r = sweep.run_sweep(sc, {"c0": np.array([10.0, 20.0, 80.0])}, keep_frames=False,
                        fit_dt=False)
    assert not np.isfinite(r.summary[2]) and r.flags[2]
    assert np.all(np.isfinite(r.dt_ratio)) and r.dt_ratio[2] > 5.0
    assert "up to 6.9" in sweep.dt_advice(r, sc)


def test_members_report_dt_against_their_own_time_step_limit():
    """Members share the scene's dt (``fit_dt=False``: set for alpha 1, beta 2); one with
    alpha 6, beta 20 runs above its own viscous limit (1.5x) and says so.  The ratio is the one a Simulation with
    check_dt measures for that member (max over frames, here also the initial state)."""
    import dataclasses

    import jax.numpy as jnp

    from jaxsph import timestep
    tiny = ["block.0.dx=0.00625", "block.1.dx=0.05", "block.2.dx=0.00625", "block.3.dx=0.05",
            "time.output_every=0.01"]
    sc = load(os.path.join(ROOT, "cases", "sod_shock_tube_1d.toml"), tiny, t_end=0.02)
    r = sweep.run_sweep(sc, {"alpha": np.array([1.0, 6.0]), "beta": np.array([2.0, 20.0])},
                        fit_dt=False)
    assert r.dt_ratio[0] <= 1.0 < r.dt_ratio[1]
    assert "time-step limit" in sweep.member_flags(r, 1) and sweep.member_flags(r, 0) == "ok"
    # and what would hold them all: dt over the worst ratio (the tube's dt is cfl 0.5 x
    # its limit); the advice run keeps both members within their limits
    advice = sweep.dt_advice(r, sc)
    assert advice.startswith("1 member(s) ran above their own time-step limit")
    fix = advice.split("--set ")[1].split(" ")[0]
    cfl = float(fix.split("=")[1])
    lim = min(sc.limits.values())  # the advised cfl x the limit is dt over the worst ratio
    assert fix.startswith("time.cfl=") and cfl <= 0.5 / r.dt_ratio[1]
    assert 0.999 * sc.dt / r.dt_ratio[1] <= cfl * lim <= sc.dt / r.dt_ratio[1]
    assert sweep.dt_advice(dataclasses.replace(r, dt_ratio=r.dt_ratio[:1]), sc) is None
    held = sweep.run_sweep(load(os.path.join(ROOT, "cases", "sod_shock_tube_1d.toml"),
                                tiny + [fix], t_end=0.02),
                           {"alpha": np.array([1.0, 6.0]), "beta": np.array([2.0, 20.0])},
                           keep_frames=False, fit_dt=False)
    assert np.all(held.dt_ratio <= 1.0 + sweep.DT_TOLERANCE), held.dt_ratio
    p = dataclasses.replace(sc.params, alpha=jnp.asarray(6.0), beta=jnp.asarray(20.0))
    sim = Simulation(sc.cfg, sc.state, p, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, check_dt=True, dt_tolerance=10.0,
                     log=lambda m: None)
    c = sim.carry
    first = float(sc.params.dt) / min(timestep.limits(c.state, p, c.rates, c.aux,
                                                      sc.cfg).values())
    sim.run()
    assert r.dt_ratio[1] == pytest.approx(max(first, sim.stats.max_dt_ratio), rel=1e-9)


def test_the_files_config_is_the_run_the_members_made(tmp_path, capsys):
    """A c0 = 10, 30 sweep lowers dt (3x); the file's config held the scene's dt and
    steps, so a member run from it was another run. Now its dt, steps and attributes are
    the sweep's, and the c0 = 30 member run from it ends with the sweep's velocities."""
    from jaxsph.scene import loads
    out = tmp_path / "s.h5"
    rc, _, err = jaxsph_main(capsys, "sweep", TG, "--param", "c0=10,30", "--t-end", "0.02",
                             "--out", str(out), *sum([["--set", s] for s in SMALL], []))
    assert rc == 0 and "sweep: dt lowered from" in err, err
    scene_dt = load(TG, SMALL, t_end=0.02).dt
    with h5py.File(out) as f:
        config, v = f.attrs["config"], f["velocity"][1, -1]
        dt, spf = float(f.attrs["dt"]), int(f.attrs["steps_per_frame"])
    assert dt < 0.5 * scene_dt and spf == round(0.01 / dt)
    sc = loads(config, overrides=["eos.c0=30.0"])
    assert sc.dt == pytest.approx(dt, rel=1e-12) and sc.steps_per_frame == spf
    s = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                   steps_per_frame=sc.steps_per_frame, log=lambda m: None).run()
    np.testing.assert_allclose(np.asarray(s.v), v, rtol=1e-9, atol=1e-12)


def test_wall_crossing_flag():
    import dataclasses
    import jax.numpy as jnp
    sc = load(os.path.join(ROOT, "cases", "dam_break_2d.toml"), ["block.0.dx=0.005715", "block.1.dx=0.005715"])
    s = sc.state
    assert not bool(sweep._wall_crossing(s, sc.cfg))
    i = int(np.flatnonzero(np.asarray(s.kind) == 0)[0])
    s2 = dataclasses.replace(s, x=s.x.at[i, 0].set(-0.01))
    assert bool(sweep._wall_crossing(s2, sc.cfg))


def test_cli_sweep_splits_the_cpu_into_devices_with_the_same_results(tmp_path, capsys):
    """``jaxsph sweep --cpu-devices 2`` (a process of its own, as a user runs it) shards
    the members over two CPU devices; every stored field equals the one-device run's
    bit for bit (members are independent: no cross-device arithmetic; in this case the
    batches also rebuild their lists at the same steps, which a split need not do).
    The one-device run is ``--cpu-devices 1`` in this process (its one CPU device)."""
    runs = {}
    for k in (2, 1):
        out = tmp_path / f"s{k}.h5"
        args = ("sweep", TG, "--param", "mu=0.005:0.05:5", "--t-end", "0.02", "--out",
                str(out), "--cpu-devices", str(k), *sum([["--set", s] for s in SMALL], []))
        if k == 1:
            rc, _, err = jaxsph_main(capsys, *args)
        else:
            r = _jaxsph(*args)
            rc, err = r.returncode, r.stderr
        assert rc == 0, err
        assert f"5 members on {k} device(s)" in err
        with h5py.File(out) as f:
            runs[k] = {key: f[key][:] for key in ("position", "velocity", "density", "flags",
                                                  "summary/kinetic_energy")}
    for key, a in runs[1].items():
        np.testing.assert_array_equal(runs[2][key], a, err_msg=key)
    rc, _, err = jaxsph_main(capsys, "sweep", TG, "--param", "mu=0:1:2", "--cpu-devices", "-1")
    assert rc == 2 and err.strip() == (
        "jaxsph: error: the CPU device count must be >= 0 (0: one per core), not -1")


def test_cli_sweep_writes_member_axis(tmp_path, capsys):
    out = tmp_path / "s.h5"
    rc = main(["sweep", TG, "--param", "mu=0.01:0.03:2", "--param", "c0=8,10", "--t-end", "0.02",
               "--out", str(out), "--quiet"] + sum([["--set", s] for s in SMALL], []))
    assert rc == 0
    table = capsys.readouterr().out
    assert "kinetic_energy" in table and len(table.strip().splitlines()) == 5
    with h5py.File(out) as f:
        assert f["params/mu"].shape == (4,) and f["summary/kinetic_energy"].shape == (4,)
        assert f["position"].shape[0] == 4 and f["position"].shape[1] == f["time"].shape[0]
        # mass and kind as in jaxsph run's file: the kinetic energy from the file alone
        m, fluid, v = f["mass"][:], f["kind"][:] == 0, f["velocity"][:, -1]
        ke = 0.5 * np.sum((m * np.sum(v ** 2, -1))[:, fluid], -1)
        np.testing.assert_allclose(ke, f["summary/kinetic_energy"][:], rtol=1e-12)
        assert f["flags"][:].tolist() == [0, 0, 0, 0]
    rc, _, err = jaxsph_main(capsys, "sweep", TG, "--param", "alpah=0:1:2")
    assert rc == 2
    assert err.strip().splitlines() == [
        "jaxsph: error: --param: unknown parameter 'alpah' (did you mean 'alpha'?); known: "
        "h_factor, alpha, beta, phi_factor, c0, rho0, gamma, mu, gas_rt_m, wall_D, wall_r0, shift_A, delta, p_background"]


SHARDED = r"""
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
from inverse import sweep
from jaxsph.scene import load
sc = load({tg!r}, {small!r}, t_end=0.02)
assert len(jax.devices()) == 4, jax.devices()
vals = {{"mu": np.linspace(0.005, 0.05, 6)}}   # 6 members, padded to 8 over 4 devices
r4 = sweep.run_sweep(sc, vals)
r1 = sweep.run_sweep(sc, vals, devices=jax.devices()[:1])
assert r4.devices == 4 and r1.devices == 1
np.testing.assert_allclose(r4.summary, r1.summary, rtol=1e-12)
assert r4.summary.shape == (6,)
print("SHARDED-OK")
"""


def test_member_axis_sharded_over_four_cpu_devices(tmp_path):
    """Same summaries on 4 devices as on 1; and every compiled program of the sharded
    sweep is free of cross-device collectives (each device runs its own members: the
    flat pair gathers of jaxsph.pairs under a plain jit of the sharded vmap made XLA
    all-gather every member's fields, 7 all-gathers per right-hand side)."""
    code = SHARDED.format(tg=TG, small=SMALL)
    dump = tmp_path / "hlo"
    env = {**os.environ, "PYTHONPATH": ROOT,
           "XLA_FLAGS": f"--xla_force_host_platform_device_count=4 --xla_dump_to={dump} "
                        "--xla_dump_hlo_as_text"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "SHARDED-OK" in r.stdout
    texts = [f.read_text() for f in dump.glob("*after_optimizations.txt")]
    assert texts
    sharded = [t for t in texts if "num_partitions=4" in t]
    assert sharded, "no 4-device program was compiled"
    for op in ("all-gather(", "all-reduce(", "all-to-all(", "collective-permute("):
        assert not any(op in t for t in sharded), op


def test_cli_sweep_refuses_an_unwritable_output_before_it_runs(tmp_path, capsys):
    """--out in a missing directory: one line, exit 2, before the sweep is announced (it
    used to run every member, then lose them all to a traceback from h5py)."""
    out = tmp_path / "nodir" / "s.h5"
    rc, _, err = jaxsph_main(capsys, "sweep", TG, "--param", "mu=0.01,0.02", "--t-end", "0.02",
                             "--out", out, *sum([["--set", s] for s in SMALL], []))
    assert rc == 2 and err.splitlines() == [
        f"jaxsph: error: {out}: cannot write output: directory {out.parent} does not exist"]
    # a name another format goes under (the file was HDF5 under 'm.json')
    out = tmp_path / "m.json"
    assert main(["sweep", TG, "--param", "mu=0.01,0.02", "--out", str(out)]) == 2
    assert not out.exists()


def test_a_signal_ends_the_sweep_with_the_frames_done(tmp_path):
    """SIGINT during a 40-frame sweep: it ends after the frame in progress, writes the
    file with the frames done (time, positions and summary at that frame) and exits 130.
    Before, the audit's sweep died with a KeyboardInterrupt traceback after 5 of 10
    frames, and no file."""
    out = tmp_path / "s.h5"
    p = subprocess.Popen([sys.executable, "-m", "jaxsph.cli", "sweep", SOD, "--param",
                          "alpha=0.5:1.5:4", "--t-end", "0.2", "--set",
                          "time.output_every=0.005", "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": ROOT})
    lines = []
    for line in p.stderr:  # the first frame done, then the signal
        lines.append(line)
        if line.startswith("sweep: frame 1/40"):
            p.send_signal(signal.SIGINT)
            break
    stdout, err = p.communicate(timeout=300)
    err = "".join(lines) + err
    assert p.returncode == 130 and "Traceback" not in err, err
    # each frame's progress line: time, flags, rate, elapsed and what is left
    assert re.fullmatch(r"sweep: frame 1/40 \(t 0\.005\), 0 member\(s\) flagged, [0-9.,e+]+ "
                        r"member-steps/s, elapsed \d+:\d\d, ETA \d+:\d\d\n", lines[-1]), lines[-1]
    assert "jaxsph: stopped by SIGINT after frame" in err and "kinetic_energy" in stdout
    with h5py.File(out) as f:
        frames = f["time"].shape[0]
        assert 2 <= frames < 41 and f["position"].shape[:2] == (4, frames)
        assert f["time"][-1] == pytest.approx((frames - 1) * 0.005)
        m, v = f["mass"][:], f["velocity"][:, -1]
        np.testing.assert_allclose(0.5 * np.sum(m * np.sum(v ** 2, -1), -1),
                                   f["summary/kinetic_energy"][:], rtol=1e-10)


def test_each_member_is_dated_where_a_single_run_stops(monkeypatch):
    """Particles thrown at a floor cross it; each member's first flagged step is the step
    a single run with the member's constants stops at (its SimulationError), and the
    table and the file say it (the sweep kept only a flags bit before).  The frame-end
    test of the wall boxes is switched off here (its own test is
    test_wall_crossing_flag): the steps' CROSSING guard alone must mark the members, as
    it must for a particle that has left the wall's box again by the frame's end."""
    import dataclasses
    import sys

    import jax.numpy as jnp
    sys.path.insert(0, os.path.dirname(__file__))
    from test_walls import FRAME, TANK

    from jaxsph.scene import loads
    from jaxsph.simulate import SimulationError
    sc = loads(TANK.format(effects="", vy=-10.0, walls=FRAME.format(layers=3, extra="")),
               file="thrown.toml")
    # the sweep's programs are memoised: built afresh with the frame-end test off, and
    # forgotten after, so that no other test gets them
    monkeypatch.setattr(sweep, "_wall_crossing", lambda s, cfg: jnp.zeros((), bool))
    sweep._programs.cache_clear()
    try:
        r = sweep.run_sweep(sc, {"c0": np.array([10.0, 12.0])}, keep_frames=False)
    finally:
        sweep._programs.cache_clear()
    for i, c0 in enumerate((10.0, 12.0)):
        prm = dataclasses.replace(sc.params, c0=jnp.asarray(c0, sc.params.c0.dtype))
        sim = Simulation(sc.cfg, sc.state, prm, t_frame=sc.t_frame, n_frames=sc.n_frames,
                         steps_per_frame=sc.steps_per_frame, log=lambda m: None,
                         check_dt=False)
        with pytest.raises(SimulationError, match="crossed a wall") as e:
            sim.run()
        assert r.first_bad[i] == e.value.step
        assert f"from step {e.value.step} (t = {e.value.time:.6g}): " in sweep.member_flags(r, i)
    # the steps' CROSSING guard counts as a wall crossing (the frame-end test alone missed
    # a particle that had left the wall's box again by then)
    from jaxsph.simulate import CROSSING
    assert np.all((r.flags & CROSSING) != 0) and r.wall_crossing.all()


def test_a_member_gone_non_finite_does_not_rerun_the_frame(tmp_path, capsys):
    """c0 = 100 runs at the dt of c0 = 10 (--scene-dt; 7x its limit), crowds and goes NaN; NaN
    positions overflow any cell list. The sweep re-ran the frame 8 times for it (72 s for
    30 steps, six times at an unchanged capacity, for the NaN member's cell list) and
    exited 0. Now its list grows while it crowds, up to the ceiling (as a single run's
    would), never again at the ceiling; the member is flagged from its first bad step,
    the other runs on, and the exit status is 1."""
    case = os.path.join(ROOT, "cases", "tensile_instability_2d.toml")
    out = tmp_path / "s.h5"
    rc, table, err = jaxsph_main(capsys, "sweep", case, "--t-end", "0.03", "--set",
                                 "block.0.dx=0.04", "--set", "time.output_every=0.03",
                                 "--param", "c0=10,100", "--out", str(out), "--scene-dt")
    assert rc == 1 and "cell lists' room (capacity" not in err, err
    assert "1 of 2 member(s) flagged (1)" in err
    with h5py.File(out) as f:
        # 30 -> 45 -> 68 -> 96, the ceiling: 4x the initial need (24)
        assert f.attrs["reallocations"] <= 3 and f.attrs["capacity"] <= 4 * 24
        step, t, flags = f["first_flagged_step"][:], f["first_flagged_time"][:], f["flags"][:]
        assert step[0] == -1 and np.isnan(t[0]) and flags[0] == 0
        assert 0 < step[1] <= 30 and flags[1] & 2  # NONFINITE
        dt = float(f["time"][-1]) / 30
        assert t[1] == pytest.approx(step[1] * dt, rel=1e-6)  # dt in float32
    assert table.splitlines()[1].endswith("ok")


def test_a_wall_r0_past_the_first_fluid_row_is_refused_as_the_scene_file_refuses_it():
    """A repulsive floor 0.025 below the first fluid row: a member r0 of 0.03 would kick
    the row off the wall at the first step, as the scene file's check says. It ran (an
    audit: a swept r0 of 1.5x the gap, kinetic energy 1,100x the other member's, no
    flag); a fit's bound or twin there is refused the same way (Scene.value_problem)."""
    import sys
    sys.path.insert(0, os.path.dirname(__file__))
    from test_walls import REPULSIVE_FLOOR, TANK

    from jaxsph.scene import loads
    sc = loads(TANK.format(effects="", vy=0.0, walls=REPULSIVE_FLOOR), file="walls.toml")
    assert sc.value_problem("wall_r0", 0.025) is None
    why = sc.value_problem("wall_r0", 0.03)
    assert why and "reaches past the first fluid row, 0.025 from the particles of " \
                   "block[1]" in why, why
    with pytest.raises(sweep.SweepError, match=r"wall_r0 = 0.03 reaches past the first "
                                               r"fluid row"):
        sweep.run_sweep(sc, {"wall_r0": np.array([0.02, 0.03])}, keep_frames=False)


@pytest.mark.parametrize("case", ["sod_shock_tube_1d", "taylor_green_2d"])
def test_a_swept_h_factors_member_runs_at_the_sweeps_cut_off(case):
    """The members of an h_factor sweep share the scene's h_max; the scene file at a
    member's h_factor derives another (0.12 for the Sod tube's 1.6 against the sweep's
    0.15, and its run ended 1.3e-4 away from the member: variable h is capped at
    h_max).  member_h_max_factor gives the sph.h_max_factor that keeps the sweep's."""
    path = os.path.join(ROOT, "cases", case + ".toml")
    sc = load(path)
    # constant h: a member above the scene's h_factor would pass h_max (refused)
    above = 1.1 if sc.cfg.smoothing == "variable" else 0.9
    for a in (0.8 * float(sc.params.h_factor), above * float(sc.params.h_factor)):
        own = load(path, [f"sph.h_factor={a!r}",
                          f"sph.h_max_factor={sweep.member_h_max_factor(sc, a)!r}"])
        # to float64 rounding in either dtype (the file's h_factor, not the float32 params')
        assert own.cfg.h_max == pytest.approx(sc.cfg.h_max, rel=1e-15)
    a = 0.8 * float(sc.params.h_factor)  # the file alone: a cut-off of its own
    assert load(path, [f"sph.h_factor={a!r}"]).cfg.h_max == pytest.approx(0.8 * sc.cfg.h_max)

"""The initial state as a function of the constants (jaxsph.initial): against the scene
file loaded with those constants, exact at the scene's own, and its derivative against
central differences.  Then the two users of it: a sweep member and a calibration start
from the state their own constants give."""
import dataclasses
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from inverse import problem, sweep
from jaxsph import initial
from jaxsph.scene import SceneError, load
from jaxsph.simulate import Simulation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TANK = os.path.join(ROOT, "cases", "hydrostatic_tank_2d.toml")
SOD = os.path.join(ROOT, "cases", "sod_shock_tube_1d.toml")
TINY_SOD = ["block.0.dx=0.00625", "block.1.dx=0.05", "block.2.dx=0.00625", "block.3.dx=0.05"]
F64 = ['scene.dtype="float64"']


def _with(sc, **values):
    return dataclasses.replace(sc.params, **{k: jnp.asarray(v, sc.params.c0.dtype)
                                             for k, v in values.items()})


def _close(a, b, rtol):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300))) <= rtol


@pytest.mark.parametrize("case,sets,changes,keys,rtol", [
    # a hydrostatic block: rho and m follow c0 (float32 default: round-off 1e-6)
    (TANK, [], {"c0": 15.0}, {"eos.c0": 15.0}, 1e-6),
    (TANK, F64, {"c0": 15.0, "gamma": 5.0}, {"eos.c0": 15.0, "eos.gamma": 5.0}, 1e-13),
    # a gamma-law block given its pressure: u = p / ((gamma - 1) rho); variable h
    (SOD, TINY_SOD, {"gamma": 1.6, "h_factor": 1.8}, {"eos.gamma": 1.6, "sph.h_factor": 1.8},
     1e-13),
], ids=["tank_c0_f32", "tank_c0_gamma_f64", "sod_gamma_h"])
def test_the_state_is_the_scene_files_with_those_constants(case, sets, changes, keys, rtol):
    sc = load(case, sets)
    other = load(case, sets + [f"{k}={v}" for k, v in keys.items()])
    st = sc.initial_state(_with(sc, **changes))
    moved = []
    for k in ("rho", "m", "u", "h"):
        a, want, was = getattr(st, k), getattr(other.state, k), getattr(sc.state, k)
        if want is None:
            assert a is None
            continue
        assert _close(a, want, rtol), k
        if not _close(was, want, 1e-4):
            moved.append(k)  # the constants really change it (the test can fail)
        # at the scene's own constants: the scene's state, bit for bit
        assert np.array_equal(np.asarray(getattr(sc.initial_state(sc.params), k)),
                              np.asarray(was)), k
    assert moved == (["rho", "m"] if case == TANK else ["u", "h"])
    assert initial.reads(sc.recipe, sc.cfg) == (
        {"rho0", "c0", "gamma"} if case == TANK else {"gamma", "h_factor"})
    # a script's own state (here a velocity) is kept; the constants act on it
    kick = dataclasses.replace(sc, state=dataclasses.replace(sc.state, v=sc.state.v + 0.01))
    st = kick.initial_state(_with(sc, **changes))
    assert np.array_equal(np.asarray(st.v), np.asarray(kick.state.v))
    assert _close(st.rho, other.state.rho, rtol)
    tg = load(os.path.join(ROOT, "cases", "taylor_green_2d.toml"))  # nothing to follow
    assert initial.reads(tg.recipe, tg.cfg) == frozenset()


@pytest.mark.parametrize("case,sets,name,field", [
    (TANK, F64, "c0", "rho"), (TANK, F64, "rho0", "m"),
    (SOD, TINY_SOD, "gamma", "u"), (SOD, TINY_SOD, "h_factor", "h"),
])
def test_its_derivative_matches_central_differences(case, sets, name, field):
    sc = load(case, sets)
    w = np.random.default_rng(0).normal(size=sc.n_particles)

    def f(v):
        return jnp.sum(w * getattr(sc.initial_state(_with(sc, **{name: v})), field))

    v0 = float(getattr(sc.params, name))
    eps = 1e-6 * v0
    fj = jax.jit(f)  # one program each (eagerly, every op of the state compiled alone)
    fd = (fj(v0 + eps) - fj(v0 - eps)) / (2 * eps)
    ad = jax.jit(jax.grad(f))(jnp.asarray(v0))
    assert abs(float(fd)) > 0
    assert float(ad) == pytest.approx(float(fd), rel=1e-6)


def test_a_gamma_law_gamma_of_one_is_refused_everywhere():
    """gamma = 1 makes p = (gamma - 1) rho u zero for any u (and u = p / 0 from a block's
    pressure): a scene file, a sweep member and a fit's bound are refused alike."""
    with pytest.raises(SceneError, match=r"eos.gamma: gamma must be > 1, got 1 with the "
                                         r"'gamma_law' EOS"):
        load(SOD, TINY_SOD + ["eos.gamma=1.0"])
    load(TANK, ["eos.gamma=1.0"])  # Tait with gamma = 1 is a model (p linear in rho)
    sc = load(SOD, TINY_SOD, t_end=1e-3)
    with pytest.raises(sweep.SweepError, match="--param gamma must be > 1, got 1"):
        sweep.run_sweep(sc, {"gamma": np.array([1.4, 1.0])}, keep_frames=False)


def test_sweep_members_start_from_the_state_their_constants_give():
    """A c0 sweep of the hydrostatic tank: each member equals a run of the scene file
    with that c0 (its own hydrostatic density and masses) at the sweep's dt, to 1e-10.
    Before, every member started from the scene's density, built for its own c0: at
    1.5 c0 that is 0.52% too dense at the bottom: out of hydrostatic balance."""
    sets = F64 + ["time.output_every=0.005"]
    sc = load(TANK, sets, t_end=0.005)
    c0 = float(sc.params.c0)
    r = sweep.run_sweep(sc, {"c0": np.array([c0, 1.5 * c0])})
    assert r.flags.tolist() == [0, 0] and r.mass.shape == (2, sc.n_particles)
    assert r.dt < sc.dt
    # masses the members share are written once, as jaxsph run's (N,)
    assert sweep._masses(np.ones((3, 4)), 2).shape == (4,)
    for i, c in enumerate((c0, 1.5 * c0)):
        own = load(TANK, sets + [f"eos.c0={c!r}"], t_end=0.005)
        np.testing.assert_allclose(r.mass[i], np.asarray(own.state.m), rtol=1e-14)
        # the sweep's dt: lowered to the 1.5 c0 member's limit (fit_dt)
        sim = Simulation(r.cfg, own.state, dataclasses.replace(own.params, dt=r.dt),
                         t_frame=sc.t_frame, n_frames=sc.n_frames,
                         steps_per_frame=round(sc.t_frame / r.dt), log=lambda m: None)
        s = sim.run()
        # the fields jaxsph run writes (the Adami walls' density extrapolated)
        aux = sim.aux(s)
        np.testing.assert_allclose(r.frames["density"][i, -1], np.asarray(aux.rho), rtol=1e-10)
        np.testing.assert_allclose(r.frames["pressure"][i, -1], np.asarray(aux.p), rtol=1e-10,
                                   atol=1e-8)
        np.testing.assert_allclose(r.frames["velocity"][i, -1], np.asarray(s.v), atol=1e-10)


def test_a_fitted_gamma_starts_from_the_blocks_pressures(tmp_path):
    """Fitting gamma on the shock tube: the model's pressure one step in is still the
    blocks' p = 1 and 0.1 away from the diaphragm (to the interpolation's 1e-3), for any
    gamma (u follows gamma).
    Before, u was the scene's, and gamma = 1.6 gave p = 1.5 and 0.15."""
    f = tmp_path / "c.toml"
    f.write_text(f'[case]\nfile = "{SOD}"\nset = {TINY_SOD!r}\nt_end = 0.0001\n'
                 '[parameters]\ngamma = { initial = 1.4, upper = 2.0 }\n'
                 '[reference]\ntwin = { gamma = 1.6 }\n'
                 '[observable]\nfield = "p"\npoints = [-0.3, -0.2, 0.3, 0.35]\n')
    pb = problem.load(f)
    assert pb.bounds["gamma"] == (1.0, 2.0)  # gamma-law: the fit stays above 1
    for g in (1.4, 1.6, 1.9):
        values, flags = pb.predict({"gamma": g})
        assert int(flags) == 0
        np.testing.assert_allclose(np.ravel(values), [1.0, 1.0, 0.1, 0.1], rtol=1e-3)
    for body, message in [
            ("gamma = { initial = 1.0 }", "initial: gamma must be > 1, got 1"),
            ("gamma = { initial = 1.4, lower = 0.5 }",
             "lower: gamma must be > 1 (as in a scene file with the 'gamma_law' EOS)")]:
        f.write_text(f'[case]\nfile = "{SOD}"\nset = {TINY_SOD!r}\nt_end = 0.0001\n'
                     f'[parameters]\n{body}\n[reference]\ntwin = {{ gamma = 1.6 }}\n'
                     '[observable]\nfield = "p"\npoints = [-0.3, 0.3]\n')
        with pytest.raises(problem.CalibrationError, match=re.escape(message)):
            problem.load(f)


def test_a_fits_gradient_through_the_initial_state_matches_central_differences(tmp_path,
                                                                               monkeypatch):
    """d loss / d gamma of a calibration (the tube's density and pressure profiles after
    ~20 steps): gamma acts through the EOS and through u0 = p / ((gamma - 1) rho), and
    the reverse-mode gradient equals central differences of the loss to 1e-5 (float64,
    step 1e-6 relative)."""
    f = tmp_path / "c.toml"
    f.write_text(f'[case]\nfile = "{SOD}"\nset = {TINY_SOD!r}\nt_end = 0.01\n'
                 '[parameters]\ngamma = { initial = 1.4, upper = 2.0 }\n'
                 '[reference]\ntwin = { gamma = 1.6 }\n[observable]\nfield = ["rho", "p"]\n'
                 'points = { lo = -0.3, hi = 0.3, n = 13 }\n')
    pb = problem.load(f)
    assert pb.model.n_steps >= 20
    loss = jax.jit(lambda g: pb.loss_fn({"gamma": g})[0])
    g0, eps = 1.45, 1.45e-6
    ad = float(jax.jit(jax.grad(loss))(jnp.asarray(g0)))
    fd = (float(loss(g0 + eps)) - float(loss(g0 - eps))) / (2 * eps)
    assert ad < 0  # gamma below the twin's 1.6: the loss falls towards it
    assert ad == pytest.approx(fd, rel=1e-5)
    # the u0 dependence is a real part of it: with the state held at the scene's u0 the
    # gradient is another (the FD check alone would pass either way)
    from jaxsph.scene import Scene
    monkeypatch.setattr(Scene, "initial_state", lambda self, params=None: self.state)
    held = problem.load(f)
    ad_held = float(jax.jit(jax.grad(lambda g: held.loss_fn({"gamma": g})[0]))(jnp.asarray(g0)))
    assert abs(ad_held - ad) > 0.1 * abs(ad), (ad, ad_held)


@pytest.mark.parametrize("text,numpy", [
    ("1.0 if x < 0.5 else 0.125", lambda x, y: np.where(x < 0.5, 1.0, 0.125)),
    ("(x < 0.5) and (y < 0.5)", lambda x, y: (x < 0.5) & (y < 0.5)),
    ("x < 0.25 or y > 0.75", lambda x, y: (x < 0.25) | (y > 0.75)),
    ("not x < 0.5", lambda x, y: ~(x < 0.5)),
    ("0.25 < x < 0.75", lambda x, y: (0.25 < x) & (x < 0.75)),
    ("2.0 if 0.25 < x <= 0.75 and not y > 0.5 else -x",
     lambda x, y: np.where((0.25 < x) & (x <= 0.75) & ~(y > 0.5), 2.0, -x)),
])
def test_conditions_in_initial_fields_hold_per_particle(text, numpy):
    """The README's 'comparisons, and/or, a if cond else b': a condition on the
    coordinates failed ('the truth value of an array ... is ambiguous'); each now holds
    particle by particle, as NumPy's where / logical operators give it."""
    tg = os.path.join(ROOT, "cases", "taylor_green_2d.toml")
    sc = load(tg, ["block.0.dx=0.1", F64[0], f'block.0.velocity=["{text}", "0"]'])
    x, y = np.asarray(sc.state.x).T
    np.testing.assert_array_equal(np.asarray(sc.state.v)[:, 0], numpy(x, y).astype(float))

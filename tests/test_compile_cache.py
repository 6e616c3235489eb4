"""A loop of runs of one configuration compiles once (the program builders are
memoised on the static configuration; the parameters stay traced)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import scene, simulate
from jaxsph.simulate import Simulation

COMPILE = "/jax/core/compile/backend_compile_duration"


def _run(sc, mu):
    p = dataclasses.replace(sc.params, mu=jnp.asarray(mu, sc.params.mu.dtype))
    sim = Simulation(sc.cfg, sc.state, p, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None)
    s = sim.run()
    return sim, s, sim.aux(s)


def _compiles(fn):
    """(fn(), number of XLA backend compilations it ran)."""
    seen = []
    listener = lambda event, secs, **kw: seen.append(event) if event == COMPILE else None  # noqa
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        out = fn()
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    return out, len(seen)


@pytest.fixture
def tg():
    return scene.load("cases/taylor_green_2d.toml", ["block.0.dx=0.05", "time.output_every=0.02"],
                      t_end=0.04)


def test_a_second_run_of_a_configuration_compiles_nothing(tg):
    sim_a, s_a, _ = _run(tg, 0.01)
    assert sim_a.stats.steps > 0
    (sim_b, s_b, aux_b), n = _compiles(lambda: _run(tg, 0.04))
    assert n == 0, f"{n} XLA compilation(s) for a run whose configuration was compiled"
    # the parameter is still an input: a viscosity 4x larger loses more kinetic energy
    ke = lambda s: float(jnp.sum(s.m * jnp.sum(s.v ** 2, axis=1)))  # noqa: E731
    assert ke(s_b) < ke(s_a) * (1 - 1e-3)
    # a run from freshly built programs (the memo cleared, so XLA compiles again) gives
    # the same run bit for bit: nothing of run A leaks into run B through the memo
    simulate.clear_caches()
    (sim_c, s_c, aux_c), n_fresh = _compiles(lambda: _run(tg, 0.04))
    assert n_fresh > 0
    for a, b in [(s_b.x, s_c.x), (s_b.v, s_c.v), (s_b.rho, s_c.rho), (aux_b.p, aux_c.p)]:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_grown_neighbour_list_gets_its_own_program(tg):
    """A run that re-allocates its list (capacity multiplier x1.5) gets a new search, so
    programs of its own; the run after it, back on the original multiplier, still finds
    the original programs and compiles nothing."""
    sim, _, _ = _run(tg, 0.01)
    search = sim.search
    sim._grow(sim.carry.state)
    assert sim.search is not search
    _, n = _compiles(lambda: _run(tg, 0.02))
    assert n == 0


def test_a_second_sweep_of_a_case_compiles_nothing(tg):
    from inverse import sweep
    a = sweep.run_sweep(tg, {"mu": np.array([0.01, 0.02, 0.03])}, keep_frames=False)
    b, n = _compiles(lambda: sweep.run_sweep(tg, {"mu": np.array([0.04, 0.02, 0.05])},
                                             keep_frames=False))
    assert n == 0, f"{n} XLA compilation(s) for a sweep whose programs were compiled"
    # member 1 has the same mu in both sweeps; the others differ (more viscosity, less KE)
    assert b.summary[1] == a.summary[1]
    assert b.summary[0] < a.summary[0] and b.summary[2] < a.summary[2]
    sweep.clear_caches()
    _, n_fresh = _compiles(lambda: sweep.run_sweep(tg, {"mu": np.array([0.04, 0.02, 0.05])},
                                                   keep_frames=False))
    assert n_fresh > 0

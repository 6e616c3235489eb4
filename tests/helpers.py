"""Shared builders for tests: small states and configurations."""
import numpy as np
import jax
import jax.numpy as jnp

from jaxsph.state import Config, Params, State
from jaxsph import neighbours


def random_cloud(n=12, dim=2, seed=0, spread=1.0, dtype=jnp.float64, energy=False,
                 lo=None):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, spread, (n, dim))
    v = rng.normal(0.0, 0.3, (n, dim))
    rho = rng.uniform(0.9, 1.1, n)
    m = rng.uniform(0.8, 1.2, n) * 0.01
    u = rng.uniform(1.0, 2.0, n) if energy else None
    return State(x=jnp.asarray(x, dtype), v=jnp.asarray(v, dtype), rho=jnp.asarray(rho, dtype),
                 m=jnp.asarray(m, dtype), kind=jnp.zeros(n, jnp.int32),
                 u=None if u is None else jnp.asarray(u, dtype))


def cfg_for(dim=2, lo=-1.0, hi=2.0, h=0.4, **kw):
    base = dict(dim=dim, lo=(lo,) * dim, hi=(hi,) * dim, periodic=(False,) * dim,
                dx=h / 1.3, h_max=h, skin=0.0, dtype="float64")
    base.update(kw)
    return Config(**base)


def jit_rhs(cfg):
    """``make_rhs(cfg)`` as one compiled program.  Called eagerly, the right-hand side
    runs op by op, which on a scene-sized state costs more than compiling it once (the
    dam break's output-field test: 10.8 -> 7.8 s); on the few-particle clouds of
    test_terms the eager ops, cached across tests, cost about the same."""
    from jaxsph.rhs import make_rhs
    return jax.jit(make_rhs(cfg))


def neighbour_idx(state, cfg):
    search = neighbours.make(cfg, warn=False)
    return search.allocate(state.x).idx


def run_case(path, overrides=(), **kw):
    """Load a scene, run it with the guards on, return (scene, simulation, frames);
    frames are (t, state, aux) after each output interval, the initial state first."""
    from jaxsph.scene import load
    from jaxsph.simulate import Simulation
    sc = load(path, overrides)
    frames = []
    sim = Simulation(sc.cfg, sc.state, sc.params, t_frame=sc.t_frame, n_frames=sc.n_frames,
                     steps_per_frame=sc.steps_per_frame, log=lambda m: None, **kw)
    sim.run(writer=lambda s, aux, t, step: frames.append((t, s, aux)))
    return sc, sim, frames


def jaxsph_main(capsys, *args):
    """``jaxsph ARGS`` through :func:`jaxsph.cli.main` in this process: (exit status,
    stdout, stderr).  Refusals are checked this way: a process of its own costs about
    3.5 s, mostly importing jax.  Each command keeps tests that start it as a user does
    (exit status, no traceback, signals), in a process of its own."""
    from jaxsph.cli import main
    capsys.readouterr()  # what the test printed before is not the command's
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err

"""The dependence pass that tells a sweep or a fit which parameters a scene reads."""
import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from jaxsph import dependence, neighbours
from jaxsph.scene import load
from jaxsph.simulate import make_step

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_inputs_read_through_calls_and_scan_feedback():
    inner = jax.jit(lambda x, y: 2.0 * x)  # y enters the call but is not read in it

    def f(a, b, c, d):
        def body(carry, _):
            c1, c2 = carry
            return (c2, c1 + d), None  # d reaches c1 only on the second iteration
        (c1, _), _ = lax.scan(body, (0.0, 0.0), None, length=3)
        return inner(a, b) + c1

    assert dependence.inputs_read(f, 1.0, 2.0, 3.0, 4.0) == [True, False, False, True]
    # the fixed point does not spill: c1 never meets d, whatever the length
    g = lambda d, e: lax.scan(lambda k, _: ((2.0 * k[0], k[1] + d), None),  # noqa: E731
                              (e, 0.0), None, length=5)[0][0]
    assert dependence.inputs_read(g, 1.0, 2.0) == [False, True]



def test_inputs_read_through_while_and_cond():
    def f(a, b, c, d, e):
        # the trip count reads d; the body reads a; e is carried but never combined
        _, x, y = lax.while_loop(lambda k: k[0] < d, lambda k: (k[0] + 1, k[1] * a, k[2]),
                                 (0.0, b, e))
        return lax.cond(c > 0, lambda z: z + 1.0, lambda z: 2.0 * z, x)

    assert dependence.inputs_read(f, 1.0, 2.0, 3.0, 3.0, 4.0) == [True, True, True, True,
                                                                  False]


CASES = {"sod_shock_tube_1d": ({"alpha", "beta", "gamma"}, {"c0", "mu", "rho0"}),
         "taylor_green_2d": ({"mu", "c0"}, {"alpha", "beta", "gravity"}),
         "dam_break_2d": ({"alpha", "gravity", "c0"}, {"mu", "shift_A"})}


@pytest.mark.parametrize("case", sorted(CASES))
def test_params_read_is_what_changes_the_step(case):
    """Every field reported unread leaves one step (initial rates included) bit for bit
    unchanged when it is changed; every field reported read changes it."""
    sc = load(os.path.join(ROOT, "cases", f"{case}.toml"))
    cfg, st, prm = sc.cfg, sc.state, sc.params
    idx = neighbours.make(cfg, warn=False).allocate(st.x).idx
    read = dependence.params_read(cfg, st, prm, idx)
    must_read, must_not = CASES[case]
    assert must_read <= read and not (must_not & read), sorted(read)
    init, step, _ = make_step(cfg)
    run = jax.jit(lambda p: step(init(st, p, idx), idx, p))
    base = jax.tree_util.tree_leaves(run(prm))
    for f in dataclasses.fields(prm):
        p = dataclasses.replace(prm, **{f.name: 1.1 * getattr(prm, f.name) + 0.01})
        out = jax.tree_util.tree_leaves(run(p))
        same = all(np.array_equal(a, b) for a, b in zip(base, out))
        assert same == (f.name not in read), (f.name, same)


def test_not_read_and_its_message():
    sc = load(os.path.join(ROOT, "cases", "taylor_green_2d.toml"), ["block.0.dx=0.1"])
    idx = neighbours.make(sc.cfg, warn=False).allocate(sc.state.x).idx
    assert dependence.not_read(["mu", "alpha", "beta"], sc.cfg, sc.state, sc.params,
                               idx) == ["alpha", "beta"]
    msg = dependence.explain(["alpha", "beta"], sc.cfg)
    assert "alpha, beta" in msg and "physical_viscosity" in msg and "tait" in msg

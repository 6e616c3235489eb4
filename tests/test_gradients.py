"""jax.grad through a rollout (with neighbour-list updates) against central differences."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import neighbours, simulate
from jaxsph.state import Config, Params, State


def _setup():
    rng = np.random.default_rng(1)
    n_side = 12
    dx = 1.0 / n_side
    g = (np.arange(n_side) + 0.5) * dx
    x = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    x = x + rng.uniform(-0.1, 0.1, x.shape) * dx
    n = len(x)
    v = np.stack([np.sin(2 * np.pi * x[:, 1]), 0.3 * np.cos(2 * np.pi * x[:, 0])], 1)
    st = State(x=jnp.asarray(x), v=jnp.asarray(v), rho=jnp.ones(n), m=jnp.full(n, dx * dx),
               kind=jnp.zeros(n, jnp.int32), u=jnp.full(n, 1.5))
    h = 1.3 * dx
    cfg = Config(dim=2, lo=(0.0, 0.0), hi=(1.0, 1.0), periodic=(True, True), dx=dx,
                 h_max=1.1 * h, effects=("pressure", "artificial_viscosity", "energy"),
                 density="summation", eos="gamma_law", integrator="leapfrog",
                 skin=0.3 * h, rebuild_every=5, dtype="float64")
    prm = Params.create(2, jnp.float64, h_factor=1.3, alpha=1.0, beta=2.0, gamma=1.4, dt=2e-3)
    return st, cfg, prm


@pytest.fixture(scope="module")
def rollout_loss():
    """(prm, loss(params) -> KE compiled, (KE, flags, d KE / d params) at prm): one
    reverse pass gives the derivative for every constant, so the parameters' tests share
    one gradient evaluation and one forward program."""
    st, cfg, prm = _setup()
    search = neighbours.make(cfg, warn=False)
    nbrs = search.allocate(st.x)
    roll = simulate.make_rollout(cfg, search, 50, checkpoint="block")

    def loss(p):
        carry, flags = roll(st, p, nbrs)
        ke = 0.5 * jnp.sum(carry.state.m[:, None] * carry.state.v ** 2)
        return ke, flags

    (val, flags), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(prm)
    return prm, jax.jit(lambda p: loss(p)[0]), (val, flags, grads)


@pytest.mark.parametrize("name", ["alpha", "beta", "h_factor", "gamma"])
def test_grad_matches_central_differences(name, rollout_loss):
    prm, f, (val, flags, grads) = rollout_loss
    assert int(flags) == 0
    g = getattr(grads, name)
    v0 = getattr(prm, name)
    eps = 1e-5 * float(v0)
    at = lambda a: dataclasses.replace(prm, **{name: jnp.asarray(a, v0.dtype)})  # noqa: E731
    fd = (f(at(v0 + eps)) - f(at(v0 - eps))) / (2 * eps)
    assert float(g) == pytest.approx(float(fd), rel=2e-5, abs=1e-12 * abs(float(val)))

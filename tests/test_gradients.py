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


@pytest.fixture(scope="module", params=["mass", "cell"])
def tank_rollout(request):
    """The hydrostatic tank (coarse: 10 x 10 fluid particles, Adami walls keeping their
    mass, or their cell's volume: then their weight rho_w V_w reads c0, rho0 and g too) with
    Fourtakas' density diffusion, 40 steps (rebuilds included), float64; loss: a fixed
    random linear functional of the final fluid state.  alpha = 0 (the term compiled,
    inactive): with the case's alpha = 0.1, pairs of the randomly moving fluid cross
    the Pi_ij switch within +-eps, and the rho0 difference converged to the exact AD
    value only as eps shrank (rel. error 7.7e-4, 7.3e-5, 3.4e-9 at eps 1e-5, 1e-6, 1e-7;
    either diffusion form); at alpha = 0, 9e-10 at 1e-5."""
    import os

    from jaxsph.scene import load
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                        "cases", "hydrostatic_tank_2d.toml")
    sc = load(path, ["block.0.dx=0.01", "block.1.dx=0.01", 'scene.dtype="float64"',
                     "effects.density_diffusion.form=fourtakas", "sph.rebuild_every=5",
                     f"block.1.wall_volume={request.param}"])
    cfg, st, prm = sc.cfg, sc.state, sc.params
    # a small random velocity: at rest the Pi_ij switch sits at v_ij . x_ij = 0
    rng = np.random.default_rng(3)
    fluid = np.asarray(st.kind) == 0
    v = np.where(fluid[:, None], 1e-2 * rng.standard_normal(st.v.shape), 0.0)
    st = dataclasses.replace(st, v=jnp.asarray(v))
    prm = dataclasses.replace(prm, alpha=jnp.zeros_like(prm.alpha))
    search = neighbours.make(cfg, warn=False)
    nbrs = search.allocate(st.x)
    roll = simulate.make_rollout(cfg, search, 40, checkpoint="nested")
    w = [jnp.asarray(rng.standard_normal(a.shape) * (fluid if a.ndim == 1 else fluid[:, None]))
         for a in (st.x, st.v, st.rho)]

    def loss(p):
        carry, flags = roll(st, p, nbrs)
        s = carry.state
        return (jnp.sum(w[0] * s.x) + jnp.sum(w[1] * s.v) + 1e-3 * jnp.sum(w[2] * s.rho),
                flags)

    (val, flags), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(prm)
    return prm, jax.jit(lambda p: loss(p)[0]), (val, flags, grads)


@pytest.mark.parametrize("name", ["delta", "c0", "rho0", "gravity"])
def test_grad_through_the_hydrostatic_density_diffusion_matches_central_differences(
        name, tank_rollout):
    """d L / d delta, c0, rho0 and g_y through Fourtakas' rho^H_ji = rho(p(rho0) +
    rho0 g . x_ji) - rho0 (it reads all of them) and the rest of the tank's step."""
    prm, f, (val, flags, grads) = tank_rollout
    assert int(flags) == 0
    g, v0 = getattr(grads, name), getattr(prm, name)
    if name == "gravity":  # its y component
        g, basis = g[1], jnp.asarray([0.0, 1.0])
        eps = 1e-6 * abs(float(v0[1]))
        at = lambda d: dataclasses.replace(prm, gravity=v0 + d * basis)  # noqa: E731
        fd = (f(at(eps)) - f(at(-eps))) / (2 * eps)
    else:
        eps = 1e-6 * float(v0)
        at = lambda a: dataclasses.replace(prm, **{name: jnp.asarray(a, v0.dtype)})  # noqa: E731
        fd = (f(at(v0 + eps)) - f(at(v0 - eps))) / (2 * eps)
    assert float(g) == pytest.approx(float(fd), rel=1e-5, abs=1e-12 * abs(float(val)))


@pytest.mark.parametrize("n", range(1, 13))
def test_nested_scan_is_the_plain_scan_with_only_its_last_group_stored(n):
    """``simulate._nested_scan``: the value and gradient of ``lax.scan`` for every block
    count n, with n // g - 1 remat'ed groups of g = round(sqrt(n)) blocks and the rest (the
    last group and the n % g left over) stored, not recomputed."""
    import math
    from jax import lax

    def body(c, _):
        return jnp.sin(c) * 1.1 + 0.3 * c ** 2, None

    def plain(c0):
        return jnp.sum(lax.scan(body, c0, None, length=n)[0])

    def nested(c0):
        return jnp.sum(simulate._nested_scan(body, c0, n))

    c0 = jnp.linspace(0.1, 0.5, 3)
    assert float(nested(c0)) == pytest.approx(float(plain(c0)), rel=1e-14)
    np.testing.assert_allclose(jax.grad(nested)(c0), jax.grad(plain)(c0), rtol=1e-13)

    g = round(math.sqrt(n))
    scans = [e for e in jax.make_jaxpr(nested)(c0).jaxpr.eqns if e.primitive.name == "scan"]
    remat = [e for e in scans
             if any(q.primitive.name in ("checkpoint", "remat", "remat2")
                    for q in e.params["jaxpr"].jaxpr.eqns)]
    stored = [e for e in scans if e not in remat]
    assert [e.params["length"] for e in remat] == ([n // g - 1] if n // g > 1 else [])
    assert [e.params["length"] for e in stored] == [n - (n // g - 1) * g]

"""Conservation: mass exactly, linear momentum to round-off in a periodic box."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph import neighbours, simulate
from jaxsph.state import Config, Params, State


def _periodic_state(n_side=16, seed=0, energy=False):
    rng = np.random.default_rng(seed)
    dx = 1.0 / n_side
    g = (np.arange(n_side) + 0.5) * dx
    x = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    x = x + rng.uniform(-0.2, 0.2, x.shape) * dx
    n = len(x)
    v = rng.normal(0, 0.2, (n, 2))
    return State(x=jnp.asarray(x), v=jnp.asarray(v), rho=jnp.asarray(rng.uniform(0.98, 1.02, n)),
                 m=jnp.asarray(rng.uniform(0.9, 1.1, n) * dx * dx), kind=jnp.zeros(n, jnp.int32),
                 u=jnp.asarray(rng.uniform(1, 2, n)) if energy else None), dx


@pytest.mark.parametrize("integrator", ["euler", "leapfrog", "predictor_corrector"])
@pytest.mark.parametrize("density,effects,eos", [
    ("continuity", ("continuity", "pressure", "artificial_viscosity", "physical_viscosity"), "tait"),
    ("summation", ("pressure", "artificial_viscosity", "energy"), "gamma_law"),
])
def test_mass_and_momentum(integrator, density, effects, eos):
    st, dx = _periodic_state(energy=eos == "gamma_law")
    h = 1.3 * dx
    cfg = Config(dim=2, lo=(0.0, 0.0), hi=(1.0, 1.0), periodic=(True, True), dx=dx, h_max=h,
                 effects=effects, density=density, eos=eos, integrator=integrator,
                 skin=0.4 * h, rebuild_every=5, dtype="float64")
    prm = Params.create(2, jnp.float64, h_factor=1.3, c0=5.0, rho0=1.0, mu=0.01,
                        gamma=1.4 if eos == "gamma_law" else 7.0, dt=2e-4)
    search = neighbours.make(cfg, warn=False)
    nbrs = search.allocate(st.x, capacity=None)
    roll = jax.jit(simulate.make_rollout(cfg, search, 100, checkpoint="none"))
    carry, flags = roll(st, prm, nbrs)
    assert int(flags) == 0
    s = carry.state
    p0 = np.sum(np.asarray(st.m)[:, None] * np.asarray(st.v), axis=0)
    p1 = np.sum(np.asarray(s.m)[:, None] * np.asarray(s.v), axis=0)
    scale = np.sum(np.asarray(st.m) * np.linalg.norm(np.asarray(st.v), axis=1))
    assert np.all(np.abs(p1 - p0) < 1e-13 * scale * 100), (p0, p1)
    np.testing.assert_array_equal(np.asarray(s.m), np.asarray(st.m))  # no code path changes m
    if eos == "gamma_law":  # total energy: kinetic + internal
        # measured against the kinetic energy the viscosity turned into heat (30% of it
        # here), not against E, which is 98% internal energy: |dE| / |dKE| = 2.3e-3
        # (Euler, first order in dt) and 2e-6 (leapfrog, predictor-corrector); without
        # the viscous heating it is 0.93
        ke = lambda q: float(np.sum(np.asarray(q.m) * 0.5 * np.sum(np.asarray(q.v) ** 2, 1)))  # noqa: E731
        e = lambda q: ke(q) + float(np.sum(np.asarray(q.m) * np.asarray(q.u)))  # noqa: E731
        d_ke = ke(s) - ke(st)
        assert d_ke < -0.2 * ke(st)
        tol = {"euler": 1e-2, "leapfrog": 1e-4, "predictor_corrector": 1e-4}[integrator]
        assert abs(e(s) - e(st)) / abs(d_ke) < tol

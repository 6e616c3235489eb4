"""The time-step criteria against hand-computed values (Monaghan 1989 / Monaghan & Kos
1999; Morris, Fox & Zhu 1997): each limit is the minimum over the fluid particles where
its criterion applies, and ``limits`` agrees with ``limiting_particles``."""
from types import SimpleNamespace as NS

import numpy as np
import pytest

from jaxsph import timestep


def _case(c, a, *, mu_max=0.0, effects=("pressure", "artificial_viscosity"), mu=0.0,
          kind=None, alpha=1.0, beta=1.0):
    n = len(c)
    state = NS(kind=np.zeros(n, int) if kind is None else np.asarray(kind))
    params = NS(alpha=alpha, beta=beta, mu=mu)
    rates = NS(dv=np.column_stack([np.asarray(a, float), np.zeros(n)]))
    aux = NS(h=np.full(n, 0.13), c=np.asarray(c, float), rho=np.full(n, 1000.0),
             mu_max=mu_max)
    return state, params, rates, aux, NS(effects=effects)


def test_a_cold_particle_does_not_switch_off_the_viscous_criterion():
    """c = (1, 2, 0), no mu_ij: the third particle has no dt_cv of its own, the others
    still do: 0.25 h / (c + 0.6 alpha c) at c = 2 is 0.25 x 0.13 / 3.2 (was inf, which let
    the scene take a 10x larger dt from the force criterion alone)."""
    args = _case([1.0, 2.0, 0.0], [0.0, 0.0, 0.0])
    lim = timestep.limits(*args)
    assert lim["cfl_viscous"] == pytest.approx(0.25 * 0.13 / 3.2, rel=1e-12)
    assert lim["force"] == lim["morris"] == float("inf")
    worst = timestep.limiting_particles(*args)["cfl_viscous"]
    assert worst[1] == 1 and worst[2]["c"] == 2.0


def test_each_criterion_by_hand():
    """force 0.4 sqrt(h / |a|) at the largest |a|; cfl_viscous 0.25 h / (c + 0.6 (alpha c
    + beta max mu_ij)) with alpha != beta (alpha and beta swapped: 0.25 x 0.13 / 44.9
    instead of / 29.6); Morris 0.125 rho h^2 / mu; a wall particle (kind 1)
    with a larger |a| does not count."""
    args = _case([10.0, 20.0, 5.0], [4.0, 9.0, 100.0], mu_max=3.0, mu=1e-3,
                 effects=("pressure", "artificial_viscosity", "physical_viscosity"),
                 kind=[0, 0, 1], alpha=0.5, beta=2.0)
    lim = timestep.limits(*args)
    assert lim["force"] == pytest.approx(0.4 * np.sqrt(0.13 / 9.0), rel=1e-12)
    assert lim["cfl_viscous"] == pytest.approx(
        0.25 * 0.13 / (20.0 + 0.6 * (0.5 * 20.0 + 2.0 * 3.0)), rel=1e-12)
    assert lim["morris"] == pytest.approx(0.125 * 1000.0 * 0.13**2 / 1e-3, rel=1e-12)
    per = timestep.limiting_particles(*args)
    assert {k: v[0] for k, v in per.items()} == lim
    assert per["force"][1] == 1


def test_without_artificial_viscosity_alpha_and_beta_do_not_count():
    args = _case([10.0, 20.0], [1.0, 1.0], mu_max=3.0, effects=("pressure",))
    assert timestep.limits(*args)["cfl_viscous"] == pytest.approx(0.25 * 0.13 / 20.0)


def test_member_limits_are_each_members_smallest_limit():
    """``member_limits`` (a sweep's members stacked on a leading axis, one pass) gives
    each member the minimum of its own ``limits``: members with different alpha, beta,
    mu (one of them 0: no Morris limit) and max mu_ij, a wall particle with the largest
    acceleration that does not count, and a member whose smallest limit is each
    criterion in turn."""
    cases = [_case([10.0, 20.0, 5.0], [4.0, 9.0, 100.0], mu_max=3.0, mu=1e-3,
                   effects=("pressure", "artificial_viscosity", "physical_viscosity"),
                   kind=[0, 0, 1], alpha=0.5, beta=2.0),
             _case([1.0, 2.0, 0.0], [1e4, 1e6, 0.0], mu_max=0.0, mu=0.0,
                   effects=("pressure", "artificial_viscosity", "physical_viscosity"),
                   kind=[0, 1, 0], alpha=2.0, beta=0.1),
             _case([10.0, 20.0, 5.0], [4.0, 9.0, 100.0], mu_max=3.0, mu=1e-3,
                   effects=("pressure", "artificial_viscosity", "physical_viscosity"),
                   kind=[0, 0, 1], alpha=3.0, beta=0.2),
             _case([1.0, 1.0, 1.0], [0.0, 0.0, 0.0], mu_max=1.0, mu=1000.0,
                   effects=("pressure", "artificial_viscosity", "physical_viscosity"),
                   kind=[0, 0, 1], alpha=1.0, beta=1.0)]
    want = [min(timestep.limits(*c).values()) for c in cases]
    assert [min(timestep.limits(*c), key=timestep.limits(*c).get) for c in cases] == [
        "cfl_viscous", "force", "cfl_viscous", "morris"]
    stack = lambda *xs: np.stack([np.asarray(x) for x in xs])  # noqa: E731
    st, p, rates, aux = (NS(**{k: stack(*(getattr(c[i], k) for c in cases))
                               for k in vars(cases[0][i])}) for i in range(4))
    got = timestep.member_limits(st, p, rates, aux, cases[0][4])
    np.testing.assert_allclose(got, want, rtol=1e-12)

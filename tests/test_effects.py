"""The compiled step holds the terms the scene names and no others (named scopes)."""
import jax
import jax.numpy as jnp
import pytest

from jaxsph import neighbours
from jaxsph.rhs import TERMS, make_rhs
from jaxsph.scene import loads
from jaxsph.simulate import make_step

BASE = """
[scene]
dim = 2
[domain]
lo = [0.0, 0.0]
hi = [1.0, 1.0]
periodic = [true, true]
[sph]
density = "{density}"
[eos]
type = "{eos}"
c0 = 10.0
rho0 = 1.0
[effects]
{effects}
[[block]]
lo = [0.0, 0.0]
hi = [1.0, 1.0]
dx = 0.1
density = 1.0
{extra}
[time]
t_end = 0.01
dt = 1e-4
"""


try:
    from jax.extend.core import jaxprs_in_params as _jaxprs_in
except ImportError:  # older jax
    _jaxprs_in = jax.core.jaxprs_in_params


def _scopes(jaxpr):
    names = set()
    for eqn in jaxpr.eqns:
        names.update(str(eqn.source_info.name_stack).split("/"))
        for sub in _jaxprs_in(eqn.params):
            names |= _scopes(sub)
    return names


def _scene(effects, density="summation", eos="tait", extra=""):
    text = BASE.format(effects=effects, density=density, eos=eos, extra=extra)
    if eos == "gamma_law":  # it reads gamma only (c0 and rho0 would be refused)
        text = text.replace("c0 = 10.0\nrho0 = 1.0\n", "")
    return loads(text)


CASES = {
    "nothing": ("", "summation", "tait", ""),
    "gravity": ("gravity = [0.0, -9.81]", "summation", "tait", ""),
    "artificial_viscosity": ("artificial_viscosity = { alpha = 1.0, beta = 1.0 }", "summation", "tait", ""),
    "physical_viscosity": ("physical_viscosity = { mu = 0.01 }", "continuity", "tait", ""),
    "energy": ("energy = {}\nartificial_viscosity = {}", "summation", "gamma_law", "pressure = 1.0"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_only_named_terms_are_compiled(name):
    sc = _scene(*CASES[name])
    search = neighbours.make(sc.cfg, warn=False)
    idx = search.allocate(sc.state.x).idx
    _, step, rhs = make_step(sc.cfg)
    jaxpr = jax.make_jaxpr(lambda s: rhs(s, sc.params, idx))(sc.state).jaxpr
    scopes = _scopes(jaxpr)
    for term in TERMS:
        assert (term in scopes) == (term in sc.cfg.effects), (term, sorted(scopes))
    assert "pressure" in scopes


def test_energy_equation_only_with_an_eos_that_needs_it():
    from jaxsph.scene import SceneError
    with pytest.raises(SceneError, match="only used with an EOS"):
        _scene("energy = {}", eos="tait")
    with pytest.raises(SceneError, match="needs the internal energy"):
        _scene("", eos="gamma_law", extra="pressure = 1.0")

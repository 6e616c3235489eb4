"""The initial state as a function of the model constants.

A scene file fixes some of its initial state through the constants, not only through
its blocks' numbers:

* a hydrostatic block (Tait): rho = rho0 [1 + (gamma - 1) g (surface - y) / c0^2]^(1/(gamma-1)),
  the column in balance (dp/dy = -rho g), and the mass m = rho dx^d follows;
* a gamma-law block given its pressure: u = p / ((gamma - 1) rho);
* variable smoothing: h = h_factor (m / rho)^(1/d).

A sweep member or a fitted iterate with another c0, rho0, gamma or h_factor must start
from the state the scene file would give with those constants, else it starts out of
balance or with another initial pressure.  Measured: the hydrostatic tank at 2 c0,
started from the state built for c0, reached max|v| = 0.09 sqrt(g H) within 0.05 s;
from its own state 0.0016 sqrt(g H).

:func:`recipe` keeps what the loader used; :func:`initial_state` rebuilds the
state from it for any :class:`~jaxsph.state.Params`, traced: ``jax.grad`` and
``jax.vmap`` see the dependence.  At the scene's own constants it returns the scene's
state exactly: each field is the scene's value plus f(params) - f(scene params).

Symbols: ``rho`` density, ``m`` mass, ``u`` specific internal energy, ``h`` smoothing
length, ``depth`` = max(surface - y, 0), ``g`` the block's gravity, ``vol`` = dx^d.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .exact.flows import tait_column_density
from .state import Config, Params, State

__all__ = ["Recipe", "recipe", "initial_state", "depends", "reads"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Recipe:
    """What the loader built the params-dependent fields from (arrays of shape (N,)).

    Attributes:
      state: the scene's initial state.
      params: the scene's Params (the state's constants).
      hydro: 1 where the particle's block is hydrostatic, else 0.
      depth, g: max(surface - y, 0) and the block's g (0 outside hydrostatic blocks).
      rho0, c0, gamma: the block's own hydrostatic constants; NaN where it takes the
        scene's [eos] value (the Params leaf).
      vol: dx^d of the particle's block.
      p: the block's initial pressure where u follows from it, else NaN.
    """

    state: State
    params: Params
    hydro: jax.Array
    depth: jax.Array
    g: jax.Array
    rho0: jax.Array
    c0: jax.Array
    gamma: jax.Array
    vol: jax.Array
    p: jax.Array


def recipe(blocks, state: State, params: Params, dim: int, needs_energy: bool) -> Recipe:
    """The :class:`Recipe` of the loader's blocks (``jaxsph.scene.Block``)."""
    f = state.rho.dtype

    def per_particle(fn):
        return jnp.asarray(np.concatenate([np.broadcast_to(np.asarray(fn(b), float), len(b.x))
                                           for b in blocks]), f)

    nan = float("nan")

    def hyd(b, k):  # the block's own hydrostatic constant k, NaN: the scene's [eos]
        own = None if b.hydrostatic is None else b.hydrostatic[k]
        return nan if own is None else own

    return Recipe(
        state=state, params=params,
        hydro=per_particle(lambda b: float(b.hydrostatic is not None)),
        depth=per_particle(lambda b: 0.0 if b.hydrostatic is None
                           else np.maximum(b.hydrostatic[0] - b.x[:, -1], 0.0)),
        g=per_particle(lambda b: 0.0 if b.hydrostatic is None else b.hydrostatic[1]),
        rho0=per_particle(lambda b: hyd(b, 2)), c0=per_particle(lambda b: hyd(b, 3)),
        gamma=per_particle(lambda b: hyd(b, 4)),
        vol=per_particle(lambda b: b.dx ** dim),
        p=per_particle(lambda b: b.p if needs_energy and b.u is None and b.p is not None
                       else nan))


def _fields(r: Recipe, prm: Params, cfg: Config):
    """(rho, m, u, h) as the loader computes them, for the constants ``prm``."""
    st = r.state
    own = lambda a, leaf: jnp.where(jnp.isnan(a), leaf, a)  # noqa: E731
    rho0, c0, gam = own(r.rho0, prm.rho0), own(r.c0, prm.c0), own(r.gamma, prm.gamma)
    # dp/dy = -rho g with the Tait EOS (jaxsph.exact.hydrostatic_density_tait)
    rho_h = tait_column_density(r.depth, rho0, r.g, c0, gam, jnp)
    rho = jnp.where(r.hydro > 0, rho_h, st.rho)
    m = jnp.where(r.hydro > 0, rho * r.vol, st.m)
    u = st.u
    if u is not None:
        given = ~jnp.isnan(r.p)
        u = jnp.where(given, jnp.where(given, r.p, 0.0) / ((prm.gamma - 1.0) * rho), u)
    h = st.h
    if h is not None and cfg.smoothing == "variable":
        h = prm.h_factor * (m / rho) ** (1.0 / cfg.dim)
    return rho, m, u, h


def initial_state(r: Recipe, params: Params, cfg: Config) -> State:
    """The scene's initial state with the constants ``params`` (see the module)."""
    new, old = _fields(r, params, cfg), _fields(r, r.params, cfg)
    rho, m, u, h = (None if a is None else s + (a - b)
                    for a, b, s in zip(new, old, (r.state.rho, r.state.m, r.state.u,
                                                  r.state.h)))
    return dataclasses.replace(r.state, rho=rho, m=m, u=u, h=h)


def depends(r: Recipe, cfg: Config) -> dict:
    """The Params leaves the initial state depends on in this scene, each with the
    fields it sets (``jaxsph info``'s 'initial' line)."""
    out = {}
    hydro = np.asarray(r.hydro) > 0
    for name in ("c0", "rho0", "gamma"):  # a hydrostatic block's own value overrides
        if np.any(np.isnan(np.asarray(getattr(r, name))[hydro])):
            out[name] = "hydrostatic density and mass"
    if r.state.u is not None and np.any(~np.isnan(np.asarray(r.p))):
        out["gamma"] = "u = p / ((gamma - 1) rho) from the blocks' pressure"
    if r.state.h is not None and cfg.smoothing == "variable":
        out["h_factor"] = "variable h"
    return out


def reads(r: Recipe, cfg: Config) -> frozenset:
    """The Params leaves the initial state depends on in this scene."""
    return frozenset(depends(r, cfg))

"""Time integrators behind one interface (optax style: a NamedTuple of pure functions).

``integrator.init(state, f) -> Carry`` and ``integrator.step(carry, f, dt) -> Carry``,
with ``f(state) -> (Rates, Aux)`` the right-hand side for the current neighbour list.
``Carry`` holds the state, the last rates and the last auxiliary fields.

* ``euler`` -- the explicit scheme of the lecture notes (Sobieski 2024, 'Dyskretyzacja
  czasu'): rho^{n+1} = rho^n + dt drho/dt, v^{n+1} = v^n + dt dv/dt,
  x^{n+1} = x^n + dt v^{n+1} (positions from the new velocity).  One evaluation.
  For the (rho, v) pair this is forward Euler: the acoustic mode of weakly-compressible
  SPH grows by sqrt(1 + (omega dt)^2) per step unless viscosity damps it (the 2D dam
  break with alpha = 0.1 blows up by t = 0.02 s); use leapfrog there.
* ``leapfrog`` -- kick-drift-kick (Verlet 1967; Springel 2005 sec. 5): half kick with
  the rates of step n, full drift, rates at the drifted state (velocity predicted to
  v^n + dt a^n for velocity-dependent terms), second half kick.  The rates are carried
  to the next step, so one evaluation per step.  Second order for smooth flows.
* ``predictor_corrector`` -- Monaghan 1989 (J. Comput. Phys. 82): predict to
  n+1/2 with the rates at n, correct to n+1/2 with the rates there, then
  y^{n+1} = 2 y^{n+1/2} - y^n.  Two evaluations per step.

With summation density the density is not integrated: it is the summed density of the
last evaluation.  Only fluid particles move (kind 0); other kinds keep x and v.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from . import walls
from .state import FLUID, Config

__all__ = ["Carry", "Integrator", "INTEGRATORS", "get"]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Carry:
    state: object
    rates: object
    aux: object


class Integrator(NamedTuple):
    init: Callable
    step: Callable
    evaluations: int  # right-hand-side evaluations per step


def _fields(s, r, aux, dt, cfg: Config, base=None):
    """v, rho, u of ``base`` (default s) advanced by dt with rates r (positions untouched)."""
    b = s if base is None else base
    v = b.v + dt * r.dv
    if cfg.density == "continuity":
        rho = b.rho + dt * r.drho
    else:
        rho = aux.rho
    u = b.u + dt * r.du if r.du is not None else b.u
    h = aux.h if cfg.smoothing == "variable" else b.h
    return v, rho, u, h


def _shifted(x, r):
    """Positions plus the particle-shifting displacement of the rates, if any."""
    return x if r.shift is None else x + r.shift


def _fix_walls(new, old, cfg):
    """Non-fluid particles keep their position and their prescribed velocity; walls
    that keep their cell's volume keep their density rho_w^0, its reference
    (:func:`jaxsph.walls.wall_masses`; a summation density would replace it)."""
    if not cfg.has_walls:
        return new
    moving = (old.kind == FLUID)[:, None]
    new = replace(new, x=jnp.where(moving, new.x, old.x), v=jnp.where(moving, new.v, old.v))
    kept = walls.cell_volume_codes(cfg)
    if kept and cfg.density != "continuity":  # (continuity: their d rho/dt is 0)
        new = replace(new, rho=jnp.where(walls.is_code(old.kind, kept), old.rho, new.rho))
    return new


def euler(cfg: Config) -> Integrator:
    def init(state, f):
        r, aux = f(state)
        return Carry(state, r, aux)

    def step(carry, f, dt):
        s = carry.state
        r, aux = f(s)
        v, rho, u, h = _fields(s, r, aux, dt, cfg)
        new = replace(s, v=v, x=_shifted(s.x + dt * v, r), rho=rho, u=u, h=h)
        return Carry(_fix_walls(new, s, cfg), r, aux)

    return Integrator(init, step, 1)


def leapfrog(cfg: Config) -> Integrator:
    def init(state, f):
        r, aux = f(state)
        rho = aux.rho if cfg.density != "continuity" else state.rho
        h = aux.h if cfg.smoothing == "variable" else state.h
        return Carry(_fix_walls(replace(state, rho=rho, h=h), state, cfg), r, aux)

    def step(carry, f, dt):
        s, r = carry.state, carry.rates
        half = 0.5 * dt
        vh = s.v + half * r.dv
        rhoh = s.rho + half * r.drho if cfg.density == "continuity" else s.rho
        uh = s.u + half * r.du if r.du is not None else s.u
        x1 = _shifted(s.x + dt * vh, r)
        pred = replace(s, x=x1, v=vh + half * r.dv,
                       rho=rhoh + half * r.drho if cfg.density == "continuity" else s.rho,
                       u=uh + half * r.du if r.du is not None else s.u)
        pred = _fix_walls(pred, s, cfg)
        r1, aux1 = f(pred)
        mid = replace(s, v=vh, rho=rhoh, u=uh)
        v, rho, u, h = _fields(mid, r1, aux1, half, cfg)
        new = replace(s, x=x1, v=v, rho=rho, u=u, h=h)
        return Carry(_fix_walls(new, s, cfg), r1, aux1)

    return Integrator(init, step, 1)


def predictor_corrector(cfg: Config) -> Integrator:
    def init(state, f):
        r, aux = f(state)
        return Carry(state, r, aux)

    def step(carry, f, dt):
        s = carry.state
        half = 0.5 * dt
        r0, aux0 = f(s)
        v, rho, u, h = _fields(s, r0, aux0, half, cfg)
        pred = _fix_walls(replace(s, v=v, x=s.x + half * s.v, rho=rho, u=u, h=h), s, cfg)
        r1, aux1 = f(pred)
        v, rho, u, h = _fields(pred, r1, aux1, half, cfg, base=s)
        mid = replace(s, v=v, x=s.x + half * v, rho=rho, u=u, h=h)
        twice = lambda a, b: None if a is None else 2.0 * a - b
        new = replace(s, x=_shifted(2.0 * mid.x - s.x, r0), v=2.0 * mid.v - s.v,
                      rho=2.0 * mid.rho - s.rho if cfg.density == "continuity" else aux1.rho,
                      u=twice(mid.u, s.u), h=mid.h)
        return Carry(_fix_walls(new, s, cfg), r1, aux1)

    return Integrator(init, step, 2)


INTEGRATORS = {"euler": euler, "leapfrog": leapfrog, "predictor_corrector": predictor_corrector}


def get(cfg: Config) -> Integrator:
    try:
        return INTEGRATORS[cfg.integrator](cfg)
    except KeyError:
        raise KeyError(f"unknown integrator {cfg.integrator!r}; known: "
                       f"{', '.join(INTEGRATORS)}") from None

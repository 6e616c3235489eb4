"""The right-hand side, composed from the terms a scene names and nothing else.

``make_rhs(cfg)`` returns ``rhs(state, params, idx) -> (Rates, Aux)``.  One pass over
the pairs computes W_ij and grad W_ij once; every term in ``cfg.effects`` adds its
share inside ``jax.named_scope(term_name)`` (so a test can read from the jaxpr what was
compiled), and each output field is summed onto particles once.

Terms (``TERMS``; the scene's ``[effects]`` names them):

=======================  ==========================================================
``pressure``             pressure gradient (:mod:`jaxsph.pressure`)
``artificial_viscosity`` Monaghan Pi_ij (:mod:`jaxsph.viscosity`)
``physical_viscosity``   Morris et al. 1997 laminar viscosity (:mod:`jaxsph.viscosity`)
``gravity``              body force (:mod:`jaxsph.body_force`)
``energy``               energy equation (:mod:`jaxsph.energy`)
``continuity``           continuity density rate (:mod:`jaxsph.density`), added by the
                         scene when ``density = 'continuity'``
=======================  ==========================================================
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import jax
import jax.numpy as jnp

from . import body_force, density, energy, eos as eos_mod, kernels, pressure, viscosity
from .pairs import Pairs
from .smoothing import pair_kernel, particle_h
from .state import Config, Params, State
from .terms import Context

__all__ = ["TERMS", "Rates", "Aux", "make_rhs"]

TERMS = {
    "pressure": pressure.pressure,
    "artificial_viscosity": viscosity.artificial,
    "physical_viscosity": viscosity.morris,
    "gravity": body_force.gravity,
    "energy": energy.energy,
    "continuity": density.continuity,
}


def _pytree(cls):
    from dataclasses import fields
    return jax.tree_util.register_dataclass(
        cls, data_fields=[f.name for f in fields(cls)], meta_fields=[])


@_pytree
@dataclass(frozen=True)
class Rates:
    """Time derivatives: dv/dt (N, d); d rho/dt and du/dt (N,) or None."""

    dv: jax.Array
    drho: Optional[jax.Array] = None
    du: Optional[jax.Array] = None


@_pytree
@dataclass(frozen=True)
class Aux:
    """Fields computed along the way: density (summed or carried), pressure, sound
    speed, smoothing length per particle, and max mu_ij (time-step criterion)."""

    rho: jax.Array
    p: jax.Array
    c: jax.Array
    h: jax.Array
    mu_max: jax.Array


def _density_and_kernel(pairs, state, params, cfg, kern):
    """rho, h, W_ij, F_ij (+ F_i, F_j, Omega with grad-h) for this step."""
    m, zero = state.m, jnp.zeros_like(state.m)
    if cfg.grad_h:
        h0 = state.h if state.h is not None else particle_h(m, state.rho, params, cfg)
        h, rho, omega, w_i, f_i = density.solve_h_and_density(pairs, kern, m, h0, params, cfg)
        # the kernel of j's own h seen from i: W(r_ij, h_j); symmetric uses average both
        hj = pairs.at_j(h)
        w_j = kern.w(pairs.r, hj, cfg.dim)
        rs = jnp.where(pairs.r > 0, pairs.r, 1.0)
        f_j = jnp.where(pairs.r > 0, kern.dw_dr(rs, hj, cfg.dim) / rs, 0.0)
        return rho, h, 0.5 * (w_i + w_j), 0.5 * (f_i + f_j), f_i, f_j, omega
    # h from the density at hand (lagged by one step for summation density), capped at
    # the h_max the neighbour cut-off was built for (a fluid particle at the cap is flagged)
    h = particle_h(m, state.rho, params, cfg)
    if cfg.smoothing == "variable":
        h = jnp.minimum(h, cfg.h_max)
    hi = pairs.at_i(h) if cfg.smoothing == "variable" else h
    hj = pairs.at_j(h) if cfg.smoothing == "variable" else h
    w, f = pair_kernel(kern, pairs.r, hi, hj, cfg)
    if cfg.density in density.SUMMATIONS:
        w_self = kern.w(zero, h, cfg.dim)
        rho = density.SUMMATIONS[cfg.density](pairs, m, state.rho, w, w_self)
    else:
        rho = state.rho
    return rho, h, w, f, None, None, None


def make_rhs(cfg: Config):
    """rhs(state, params, idx) -> (Rates, Aux) for the static configuration ``cfg``."""
    kern = kernels.get(cfg.kernel)
    eos = eos_mod.get(cfg.eos)
    unknown = [e for e in cfg.effects if e not in TERMS]
    if unknown:
        raise KeyError(f"unknown effects {unknown}; known: {', '.join(TERMS)}")
    terms = [(name, TERMS[name]) for name in cfg.effects]

    def rhs(state: State, params: Params, idx) -> tuple[Rates, Aux]:
        with jax.named_scope("pairs"):
            pairs = Pairs.build(state.x, idx, cfg)
        with jax.named_scope("density"):
            rho, h, w, f, f_i, f_j, omega = _density_and_kernel(pairs, state, params, cfg, kern)
        with jax.named_scope("eos"):
            p = eos.pressure(rho, state.u, params)
            c = eos.sound_speed(rho, state.u, params)
        ctx = Context(pairs=pairs, cfg=cfg, params=params, state=state, rho=rho, p=p, c=c,
                      h=h, W=w, F=f, F_i=f_i, F_j=f_j, omega=omega)
        cx = cv = crho = cu = None
        accel = None
        for name, term in terms:
            with jax.named_scope(name):
                out = term(ctx)
            cx = _add(cx, out.x)
            cv = _add(cv, out.v)
            crho = _add(crho, out.rho)
            cu = _add(cu, out.u)
            accel = _add(accel, out.accel)
        with jax.named_scope("reduce"):
            comps = []
            for k in range(cfg.dim):
                q = None
                if cx is not None:
                    q = cx * pairs.dx[k]
                if cv is not None:
                    q = _add(q, cv * ctx.dv[k])
                comps.append(pairs.sum(q) if q is not None else jnp.zeros_like(state.m))
            dv = jnp.stack(comps, axis=1)
            if accel is not None:
                dv = dv + accel
            drho = pairs.sum(crho) if crho is not None else None
            du = pairs.sum(cu) if cu is not None else None
        mu_max = (jnp.max(jnp.abs(ctx.shared["mu_ij"])) if "mu_ij" in ctx.shared
                  else jnp.zeros((), state.m.dtype))
        hp = h if cfg.smoothing == "variable" else jnp.full_like(state.m, h)
        return Rates(dv, drho, du), Aux(rho, p, c, hp, mu_max)

    return rhs


def _add(a, b):
    if a is None:
        return b
    if b is None:
        return a
    return a + b

"""Time-step criteria (Sobieski 2024, 'Dyskretyzacja czasu').

Symbols: ``h_i`` smoothing length, ``f_i`` = |dv_i/dt| acceleration per unit mass,
``c_i`` sound speed, ``mu_ij`` the artificial-viscosity mu, ``alpha, beta`` its
constants, ``mu`` dynamic viscosity, ``rho`` density.

* Monaghan (Monaghan 1989; Monaghan & Kos 1999):
      dt_f  = min_i sqrt(h_i / f_i)                        (body and pressure forces)
      dt_cv = min_i h_i / (c_i + 0.6 (alpha c_i + beta max_j mu_ij))
          (evaluated with the largest mu_ij over all pairs, max_ij, for every i: at most
          the per-particle form, so a little more restrictive; 7% on a shear test)
      dt    = min(0.4 dt_f, 0.25 dt_cv)
* Morris, Fox & Zhu 1997 (viscous diffusion): dt = 0.125 rho h^2 / mu.

``limits`` evaluates them for a state; the run uses the smallest, times the scene's ``time.cfl``.
``limiting_particles`` gives the same limits with the particle that sets each one, for
the run-time re-check (:class:`jaxsph.simulate.Simulation`, ``check_dt``);
``member_limits`` the smallest limit of each member of a sweep (a leading member axis),
in one pass over all of them.
"""
from __future__ import annotations

import contextlib

import jax.numpy as jnp
import numpy as np

__all__ = ["limits", "limiting_particles", "member_limits", "CRITERIA"]

CRITERIA = ("force", "cfl_viscous", "morris")


def limits(state, params, rates, aux, cfg) -> dict:
    """{'force': 0.4 dt_f, 'cfl_viscous': 0.25 dt_cv, 'morris': 0.125 rho h^2/mu} (floats;
    inf where a criterion does not apply).  Only fluid particles count, and each minimum
    is over the particles where its criterion applies (a cold particle with c = 0 and no
    mu_ij has no dt_cv of its own, but the others still do)."""
    return {name: lim for name, (lim, _, _) in
            limiting_particles(state, params, rates, aux, cfg).items()}


def _per_particle(h, a, c, rho, alpha, beta, mu_max, mu, xp=np):
    """Each criterion's dt limit per particle (inf where it does not apply) and the
    quantity behind it, as (limits array, {name: array}) pairs keyed by criterion.
    The constants are scalars, or (M, 1) columns against (M, N) fields (members);
    ``xp``: NumPy on the host, or jax.numpy inside a compiled program."""
    quiet = np.errstate(divide="ignore", invalid="ignore") if xp is np else \
        contextlib.nullcontext()
    with quiet:
        force = xp.where(a > 0, 0.4 * xp.sqrt(h / xp.where(a > 0, a, 1.0)), xp.inf)
        den = c + 0.6 * (alpha * c + beta * mu_max)
        cv = xp.where(den > 0, 0.25 * h / xp.where(den > 0, den, 1.0), xp.inf)
        morris = xp.where(mu > 0, 0.125 * rho * h**2 / xp.where(mu > 0, mu, 1.0), xp.inf)
    return {"force": (force, {"|dv/dt|": a, "h": h}),
            "cfl_viscous": (cv, {"c": c, "h": h,
                                 "max mu_ij": xp.broadcast_to(mu_max, xp.shape(h))}),
            "morris": (morris, {"rho": rho, "h": h})}


def member_limits(state, params, rates, aux, cfg, xp=np):
    """(M,): each member's smallest limit (the minimum of :func:`limits`' values) for
    fields with a leading member axis, all members in one pass (a sweep's per-frame
    re-check: a loop over 32 members took 5 ms a frame at N = 100).  ``xp=jax.numpy``
    computes it inside a compiled program (a sweep's frame), on the device."""
    fluid = xp.asarray(state.kind) == 0  # (M, N)
    col = lambda v: xp.reshape(xp.asarray(v), (-1, 1))  # noqa: E731  (M,) -> (M, 1)
    av = "artificial_viscosity" in cfg.effects
    per = _per_particle(xp.asarray(aux.h), xp.linalg.norm(xp.asarray(rates.dv), axis=-1),
                        xp.asarray(aux.c), xp.asarray(aux.rho),
                        col(params.alpha) if av else 0.0, col(params.beta) if av else 0.0,
                        col(aux.mu_max),
                        col(params.mu) if "physical_viscosity" in cfg.effects else 0.0, xp)
    lims = [xp.min(xp.where(fluid, lim, xp.inf), axis=-1, initial=xp.inf)
            for lim, _ in per.values()]
    return xp.min(xp.stack(lims), axis=0)


def limiting_particles(state, params, rates, aux, cfg) -> dict:
    """{criterion: (limit, particle index, {quantity: value})}: the same limits as
    :func:`limits`, with the (fluid) particle that sets each one and the numbers
    behind it (acceleration and h; sound speed, h and max mu_ij; density and h)."""
    fluid = np.flatnonzero(np.asarray(state.kind) == 0)
    av = "artificial_viscosity" in cfg.effects
    mu = float(params.mu) if "physical_viscosity" in cfg.effects else 0.0
    per = _per_particle(np.asarray(aux.h)[fluid],
                        np.linalg.norm(np.asarray(rates.dv), axis=1)[fluid],
                        np.asarray(aux.c)[fluid], np.asarray(aux.rho)[fluid],
                        float(params.alpha) if av else 0.0, float(params.beta) if av else 0.0,
                        float(aux.mu_max), mu)
    out = {}
    for name, (lim, qty) in per.items():
        if lim.size == 0 or not np.any(np.isfinite(lim)):
            out[name] = (float("inf"), None, {})
            continue
        k = int(np.argmin(lim))
        out[name] = (float(lim[k]), int(fluid[k]), {q: float(v[k]) for q, v in qty.items()})
    return out

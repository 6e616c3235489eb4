"""Pressure-gradient term of the momentum equation.

Symbols: ``m_j`` mass, ``p`` pressure, ``rho`` density, ``grad_i W_ij = F_ij x_ij``,
``Omega`` the grad-h factor.  From the lecture notes (Sobieski 2024, 'Rownanie pedu'):

* ``over_rho_squared`` (Monaghan 1992, Ann. Rev. Astron. Astrophys. 30, eq. 3.3):
      dv_i/dt = - sum_j m_j (p_i/rho_i^2 + p_j/rho_j^2) grad_i W_ij
* ``over_rho_product`` (e.g. Liu & Liu 2003, eq. 4.42; Colagrossi & Landrini 2003):
      dv_i/dt = - sum_j m_j (p_i + p_j)/(rho_i rho_j) grad_i W_ij
* with grad-h terms (Price 2012, eq. 3.12), each particle's own h:
      dv_i/dt = - sum_j m_j [p_i/(Omega_i rho_i^2) grad_i W_ij(h_i)
                              + p_j/(Omega_j rho_j^2) grad_i W_ij(h_j)]

The per-particle factors (p/rho^2, 1/rho) are gathered (``terms.PARTICLE_FIELDS``).
"""
from __future__ import annotations

from .terms import Contribution

__all__ = ["pressure", "FORMS"]


def _over_rho_squared(ctx):
    return ctx.i("p_rho2") + ctx.j("p_rho2")  # p_i/rho_i^2 + p_j/rho_j^2


def _over_rho_product(ctx):
    return (ctx.i("p") + ctx.j("p")) * ctx.i("inv_rho") * ctx.j("inv_rho")


FORMS = {"over_rho_squared": _over_rho_squared, "over_rho_product": _over_rho_product}


def pressure(ctx) -> Contribution:
    mj = ctx.j("m")
    if ctx.cfg.grad_h:
        ai, aj = ctx.i("p_omega_rho2"), ctx.j("p_omega_rho2")
        return Contribution(x=-mj * (ai * ctx.F_i + aj * ctx.F_j))
    return Contribution(x=-mj * FORMS[ctx.cfg.pressure_gradient](ctx) * ctx.F)

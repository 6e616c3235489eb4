"""Viscosity: Monaghan artificial viscosity and a physical (laminar) viscosity.

Artificial viscosity (Monaghan & Gingold 1983; Monaghan 1992; Sobieski 2024,
'Sztuczna lepkosc'), with v_ij = v_i - v_j, x_ij = x_i - x_j:

    mu_ij = h_ij v_ij.x_ij / (r_ij^2 + phi^2),   phi = phi_factor h_ij (0.1 h_ij),
    Pi_ij = (-alpha c_ij mu_ij + beta mu_ij^2) / rho_ij   if v_ij.x_ij < 0, else 0,
    dv_i/dt = - sum_j m_j Pi_ij grad_i W_ij,

with the means h_ij = (h_i+h_j)/2, c_ij = (c_i+c_j)/2, rho_ij = (rho_i+rho_j)/2.
(The notes write the term as + sum_j m_j Pi_ij grad_i W_ij with this same Pi_ij, which
would accelerate approaching pairs towards each other, and on their time-integration page
Pi_ij = -(alpha c_ij mu_ij + beta mu_ij^2)/rho_ij. Both are sign slips: Monaghan's
- sum_j m_j Pi_ij grad_i W_ij with Pi_ij >= 0 on approaching pairs, used here, is the
dissipative one.)

Physical viscosity (Morris, Fox & Zhu 1997, J. Comput. Phys. 136, eq. 8), dynamic
viscosity mu (``Params.mu``), the same for every particle:

    dv_i/dt = sum_j m_j (mu_i + mu_j) x_ij.grad_i W_ij / (rho_i rho_j (r_ij^2 + eta^2)) v_ij,
    eta^2 = 0.01 h_ij^2.

Written dv_i/dt = sum_j K_ij v_ij (K_ij <= 0, m_i K_ij symmetric), the force takes
kinetic energy out at the rate 1/2 sum_ij m_i K_ij |v_ij|^2; the energy equation puts it
back as heat, du_i/dt = -1/2 sum_j K_ij |v_ij|^2 (:mod:`jaxsph.energy`).
"""
from __future__ import annotations

import jax.numpy as jnp

from .terms import Contribution

__all__ = ["monaghan_pi", "morris_coefficient", "artificial", "morris"]


def monaghan_pi(ctx):
    """Pi_ij and mu_ij for every pair (computed once, shared with the energy equation)."""
    if "Pi" in ctx.shared:
        return ctx.shared["Pi"], ctx.shared["mu_ij"]
    prm = ctx.params
    hij = ctx.h_mean
    vr = ctx.vr
    phi = prm.phi_factor * hij
    mu = hij * vr / (ctx.pairs.r2 + phi * phi)
    cij = 0.5 * (ctx.i("c") + ctx.j("c"))
    rhoij = 0.5 * (ctx.i("rho") + ctx.j("rho"))
    pi = jnp.where(vr < 0, (-prm.alpha * cij * mu + prm.beta * mu * mu) / rhoij, 0.0)
    ctx.shared["Pi"], ctx.shared["mu_ij"] = pi, jnp.where((vr < 0) & ctx.pairs.mask, mu, 0.0)
    return pi, ctx.shared["mu_ij"]


def artificial(ctx) -> Contribution:
    pi, _ = monaghan_pi(ctx)
    return Contribution(x=-ctx.j("m") * pi * ctx.F)


def morris_coefficient(ctx):
    """K_ij = m_j (mu_i + mu_j) x_ij.grad_i W_ij / (rho_i rho_j (r_ij^2 + eta^2)) for every
    pair (computed once, shared with the energy equation's viscous heating)."""
    if "K_visc" not in ctx.shared:
        hij = ctx.h_mean
        r2 = ctx.pairs.r2
        # m_j / (rho_i rho_j) = V_j / rho_i, gathered per particle (terms.PARTICLE_FIELDS)
        ctx.shared["K_visc"] = (ctx.j("vol") * ctx.i("inv_rho") * 2.0 * ctx.params.mu
                                * ctx.F * r2 / (r2 + 0.01 * hij * hij))
    return ctx.shared["K_visc"]


def morris(ctx) -> Contribution:
    return Contribution(v=morris_coefficient(ctx))

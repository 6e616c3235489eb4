"""Energy equation for gas dynamics: pressure work plus artificial-viscosity heating.

Symbols: ``u`` specific internal energy, ``v_ij = v_i - v_j``, ``grad_i W_ij = F x_ij``,
``Pi_ij`` Monaghan's artificial viscosity (0 when that term is off).

* ``asymmetric`` (default; Monaghan 1992, eq. 2.23 with the viscous part halved):
      du_i/dt = sum_j m_j (p_i/rho_i^2 + Pi_ij/2) v_ij . grad_i W_ij
  Summed over i with the momentum equation it conserves the total energy exactly as the
  symmetric form does, and a cold particle's u only changes through its own pressure,
  so u stays positive in strong shocks.
* ``symmetric`` (Monaghan 1992, eq. 2.21; Liu & Liu 2003, eq. 4.58):
      du_i/dt = 1/2 sum_j m_j (p_i/rho_i^2 + p_j/rho_j^2 + Pi_ij) v_ij . grad_i W_ij
  A prototype drove a cold particle's u negative within two steps of a 1e5
  pressure-ratio shock tube with this form.
* with grad-h terms (Price 2012, eq. 3.13): the pressure part uses
  p_i/(Omega_i rho_i^2) grad_i W_ij(h_i).
Compiled only when the EOS needs internal energy.
"""
from __future__ import annotations

from .terms import Contribution
from .viscosity import monaghan_pi

__all__ = ["energy", "FORMS"]


def _pi(ctx):
    if "artificial_viscosity" in ctx.cfg.effects:
        return monaghan_pi(ctx)[0]
    return 0.0


def _asymmetric(ctx):
    mj, vr = ctx.j("m"), ctx.vr
    if ctx.cfg.grad_h:
        pw = ctx.i("p_omega_rho2") * ctx.F_i
        return mj * (pw + 0.5 * _pi(ctx) * ctx.F) * vr
    return mj * (ctx.i("p_rho2") + 0.5 * _pi(ctx)) * ctx.F * vr


def _symmetric(ctx):
    mj, vr = ctx.j("m"), ctx.vr
    if ctx.cfg.grad_h:
        pw = ctx.i("p_omega_rho2") * ctx.F_i + ctx.j("p_omega_rho2") * ctx.F_j
        return 0.5 * mj * (pw + _pi(ctx) * ctx.F) * vr
    return 0.5 * mj * (ctx.i("p_rho2") + ctx.j("p_rho2") + _pi(ctx)) * ctx.F * vr


FORMS = {"asymmetric": _asymmetric, "symmetric": _symmetric}


def energy(ctx) -> Contribution:
    return Contribution(u=FORMS[ctx.cfg.energy_form](ctx))

"""Energy equation for gas dynamics: pressure work plus viscous heating.

Symbols: ``u`` specific internal energy, ``v_ij = v_i - v_j``, ``grad_i W_ij = F x_ij``,
``Pi_ij`` Monaghan's artificial viscosity (0 when that term is off), ``K_ij`` the
physical viscosity's pair coefficient, dv_i/dt = sum_j K_ij v_ij
(:func:`jaxsph.viscosity.morris_coefficient`; 0 when that term is off).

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
* with ``pressure_gradient = "over_rho_product"`` the pressure work is that form's
  own (Liu & Liu 2003, sec. 4.4), p_i/(rho_i rho_j) (asymmetric) or
  (p_i + p_j)/(2 rho_i rho_j) (symmetric) in place of p_i/rho_i^2 (resp. the mean of
  p/rho^2): only the work that matches the momentum equation's pressure force conserves
  the total energy (with the p/rho^2 work a gas cloud lost 1.5% of its kinetic-to-internal
  exchange).
* with ``physical_viscosity`` (either form): its heating
      du_i/dt += -1/2 sum_j K_ij |v_ij|^2,
  the kinetic energy the Morris force takes out (1/2 sum_ij m_i K_ij |v_ij|^2, as
  m_i K_ij is symmetric), so the total energy is conserved with it too.  Without it a
  gas Taylor-Green vortex lost the whole of its viscous dissipation from KE + U.
Compiled only when the EOS needs internal energy.
"""
from __future__ import annotations

from . import pressure
from .terms import Contribution
from .viscosity import monaghan_pi, morris_coefficient

__all__ = ["energy", "FORMS"]


def _pi(ctx):
    if "artificial_viscosity" in ctx.cfg.effects:
        return monaghan_pi(ctx)[0]
    return 0.0


#: i's own part of each pressure-gradient form's pair factor (the asymmetric work):
#: p_i/rho_i^2, or p_i/(rho_i rho_j); the symmetric work is half the whole factor
#: (:data:`jaxsph.pressure.FORMS`)
OWN_WORK = {"over_rho_squared": lambda ctx: ctx.i("p_rho2"),
            "over_rho_product": lambda ctx: ctx.i("p") * ctx.i("inv_rho") * ctx.j("inv_rho")}


def _asymmetric(ctx):
    mj, vr = ctx.j("m"), ctx.vr
    if ctx.cfg.grad_h:
        pw = ctx.i("p_omega_rho2") * ctx.F_i
        return mj * (pw + 0.5 * _pi(ctx) * ctx.F) * vr
    return mj * (OWN_WORK[ctx.cfg.pressure_gradient](ctx) + 0.5 * _pi(ctx)) * ctx.F * vr


def _symmetric(ctx):
    mj, vr = ctx.j("m"), ctx.vr
    if ctx.cfg.grad_h:
        pw = ctx.i("p_omega_rho2") * ctx.F_i + ctx.j("p_omega_rho2") * ctx.F_j
        return 0.5 * mj * (pw + _pi(ctx) * ctx.F) * vr
    work = pressure.FORMS[ctx.cfg.pressure_gradient](ctx)
    return 0.5 * mj * (work + _pi(ctx)) * ctx.F * vr


FORMS = {"asymmetric": _asymmetric, "symmetric": _symmetric}


def viscous_heating(ctx):
    """-1/2 K_ij |v_ij|^2 per pair (the physical viscosity's heat), with the velocities
    the viscous term uses (extrapolated wall velocities where modelled)."""
    return -0.5 * morris_coefficient(ctx) * sum(d * d for d in ctx.dv_visc)


def energy(ctx) -> Contribution:
    du = FORMS[ctx.cfg.energy_form](ctx)
    if "physical_viscosity" in ctx.cfg.effects:
        du = du + viscous_heating(ctx)
    return Contribution(u=du)

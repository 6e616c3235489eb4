r"""Closed-form reference flows for validating SPH runs (pure NumPy, float64).

All functions broadcast their array arguments with NumPy rules.

References
----------
* G. I. Taylor and A. E. Green, "Mechanism of the production of small eddies from
  large ones", Proc. R. Soc. Lond. A 158 (1937) 499-521.
* J. P. Morris, P. J. Fox and Y. Zhu, "Modeling low Reynolds number incompressible
  flows using SPH", J. Comput. Phys. 136 (1997) 214-226, eqs. (21)-(22).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "taylor_green_velocity",
    "taylor_green_pressure",
    "taylor_green_umax",
    "taylor_green_kinetic_energy_ratio",
    "poiseuille_velocity",
    "couette_velocity",
    "hydrostatic_pressure",
]


# --------------------------------------------------------------------------- #
# Taylor-Green vortex
# --------------------------------------------------------------------------- #
def _tg_decay(t, U, Re, L):
    """F(t) = exp(-8 pi^2 nu t / L^2) with nu = U L / Re."""
    nu = U * L / Re
    return np.exp(-8.0 * np.pi**2 * nu * np.asarray(t, dtype=np.float64) / L**2)


def taylor_green_velocity(x, y, t, U=1.0, Re=100.0, L=1.0):
    r"""Velocity ``(u, v)`` of the decaying 2D Taylor-Green vortex on a periodic ``L x L`` box.

    .. math::
        u = -U \cos(2\pi x/L)\,\sin(2\pi y/L)\,F(t),\qquad
        v = \phantom{-}U \sin(2\pi x/L)\,\cos(2\pi y/L)\,F(t),

    with :math:`F(t) = \exp(-8\pi^2 \nu t / L^2)` and :math:`\nu = U L/\mathrm{Re}`. For
    ``L = U = 1`` this is :math:`F = \exp(-8\pi^2 t/\mathrm{Re})`. The field is an exact
    solution of the incompressible Navier-Stokes equations (Taylor & Green 1937), with
    the pressure from :func:`taylor_green_pressure`.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    k = 2.0 * np.pi / L
    F = _tg_decay(t, U, Re, L)
    u = -U * np.cos(k * x) * np.sin(k * y) * F
    v = U * np.sin(k * x) * np.cos(k * y) * F
    return u, v


def taylor_green_pressure(x, y, t, U=1.0, Re=100.0, L=1.0, rho=1.0):
    r"""Pressure of the Taylor-Green vortex (defined up to a constant; here its mean is zero).

    .. math::
        p = -\frac{\rho U^2}{4}\left[\cos(4\pi x/L) + \cos(4\pi y/L)\right] F(t)^2 .
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    k2 = 4.0 * np.pi / L
    F = _tg_decay(t, U, Re, L)
    return -0.25 * rho * U**2 * (np.cos(k2 * x) + np.cos(k2 * y)) * F**2


def taylor_green_umax(t, U=1.0, Re=100.0, L=1.0):
    r"""Largest speed in the Taylor-Green field at time ``t``: :math:`U F(t)`.

    This is the usual SPH decay diagnostic, :math:`\max|\mathbf u| = U e^{-8\pi^2\nu t/L^2}`.
    """
    return U * _tg_decay(t, U, Re, L)


def taylor_green_kinetic_energy_ratio(t, Re=100.0, L=1.0, U=1.0):
    r"""Kinetic energy ratio :math:`E_k(t)/E_k(0) = F(t)^2 = e^{-16\pi^2\nu t/L^2}`.

    ``nu = U L / Re``. The default ``U = 1`` gives :math:`e^{-16\pi^2 t/(\mathrm{Re}\,L)}`.
    """
    return _tg_decay(t, U, Re, L) ** 2


# --------------------------------------------------------------------------- #
# Start-up channel flows (Morris, Fox & Zhu 1997)
# --------------------------------------------------------------------------- #
def poiseuille_velocity(y, t, L, nu, F, n_terms=200):
    r"""Start-up of plane Poiseuille flow driven by a body force, from rest.

    Plates sit at ``y = 0`` and ``y = L``. Kinematic viscosity is ``nu``, and the body
    force per unit mass ``F`` acts along +x. The fluid is at rest at ``t = 0``. The flow
    solves :math:`\partial_t v = \nu\,\partial_y^2 v + F` with :math:`v(0,t) = v(L,t) = 0`:

    .. math::
        v_x(y,t) = \frac{F}{2\nu}\,y\,(L - y)
          - \sum_{n=0}^{N-1} \frac{4 F L^2}{\nu \pi^3 (2n+1)^3}
            \sin\!\Big(\frac{\pi y (2n+1)}{L}\Big)
            \exp\!\Big(-\frac{(2n+1)^2 \pi^2 \nu t}{L^2}\Big),

    with ``N = n_terms``. This is Morris, Fox & Zhu (1997), J. Comput. Phys. 136, eq. (21),
    in the sign convention where the steady profile :math:`F y (L-y)/(2\nu)` is positive
    for ``F > 0``. The printed equation has ``y (y - L)`` and ``+ sum``, which is the
    same solution for a force along -x. At ``t = 0`` the sum cancels the parabola (its
    sine series), up to a truncation error of about :math:`1/N^2` of the peak.
    """
    y = np.asarray(y, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    y, t = np.broadcast_arrays(y, t)
    m = 2.0 * np.arange(n_terms, dtype=np.float64) + 1.0  # odd wavenumbers 2n+1
    coef = 4.0 * F * L**2 / (nu * np.pi**3 * m**3)
    series = np.sum(
        coef
        * np.sin(np.pi * y[..., None] * m / L)
        * np.exp(-(m**2) * np.pi**2 * nu * t[..., None] / L**2),
        axis=-1,
    )
    return F / (2.0 * nu) * y * (L - y) - series


def couette_velocity(y, t, L, nu, v0, n_terms=200):
    r"""Start-up Couette flow: the plate at ``y = 0`` is at rest, and the plate at ``y = L`` moves at ``v0`` from ``t = 0``.

    The flow solves :math:`\partial_t v = \nu\,\partial_y^2 v`, with :math:`v(0,t) = 0`,
    :math:`v(L,t) = v_0` and :math:`v(y,0) = 0` for :math:`y < L`
    (Morris, Fox & Zhu 1997, eq. (22)):

    .. math::
        v_x(y,t) = \frac{v_0\,y}{L}
          + \sum_{n=1}^{N} \frac{2 v_0}{n\pi}(-1)^n
            \sin\!\Big(\frac{n\pi y}{L}\Big)
            \exp\!\Big(-\frac{\nu n^2\pi^2 t}{L^2}\Big),

    with ``N = n_terms``. The series converges like :math:`1/n`, so near ``t = 0`` the
    truncated sum shows Gibbs oscillations of size about :math:`v_0/N`. For
    :math:`\nu t/L^2 \gtrsim 10^{-3}` the error is negligible.
    """
    y = np.asarray(y, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    y, t = np.broadcast_arrays(y, t)
    n = np.arange(1, n_terms + 1, dtype=np.float64)
    coef = 2.0 * v0 / (n * np.pi) * np.where(n % 2 == 0, 1.0, -1.0)
    series = np.sum(
        coef
        * np.sin(n * np.pi * y[..., None] / L)
        * np.exp(-nu * n**2 * np.pi**2 * t[..., None] / L**2),
        axis=-1,
    )
    return v0 * y / L + series


# --------------------------------------------------------------------------- #
# Hydrostatics
# --------------------------------------------------------------------------- #
def hydrostatic_pressure(y, H, rho0, g):
    r"""Hydrostatic pressure in a still liquid column with its free surface at ``y = H``.

    .. math::  p(y) = \rho_0\, g\, (H - y),

    Here ``g > 0`` is the magnitude of gravity, which acts along -y. The gauge pressure is
    zero at the surface. It is the weakly-compressible SPH still-water (dam-at-rest)
    reference.
    """
    return rho0 * g * (H - np.asarray(y, dtype=np.float64))


def hydrostatic_density_tait(y, H, rho0, g, c0, gamma):
    r"""Density of a still Tait liquid column, free surface at ``y = H``, in exact balance.

    dp/dy = -rho g with p = B [(rho/rho0)^gamma - 1], B = c0^2 rho0 / gamma, gives
    dp/drho = c0^2 (rho/rho0)^(gamma-1), so rho^(gamma-2) drho/dy = -rho0^(gamma-1) g / c0^2
    and, with rho = rho0 at the surface,

    .. math::  \rho(y) = \rho_0 \left[1 + (\gamma - 1)\, g\, (H - y) / c_0^2\right]^{1/(\gamma-1)}.

    ``g > 0`` acts along -y.  Setting p = rho0 g (H - y) in the EOS instead (the linear
    profile of :func:`hydrostatic_pressure`) gives the same density to
    (g (H - y) / c0^2)^2 / 2: 5e-5 at the floor of a tank with c0 = 10 sqrt(g H).
    """
    d = np.maximum(H - np.asarray(y, dtype=np.float64), 0.0)
    return tait_column_density(d, rho0, g, c0, gamma)


def tait_column_density(depth, rho0, g, c0, gamma, xp=np):
    """rho0 [1 + (gamma - 1) g depth / c0^2]^(1/(gamma - 1)) at ``depth`` below the
    surface, as exp(log1p(e x) / e) with e = gamma - 1, x = g depth / c0^2 (rho0 exp(x)
    at gamma = 1).  ``xp``: numpy, or jax.numpy for the traced initial state
    (:mod:`jaxsph.initial`), which differentiates through it."""
    e, x = gamma - 1.0, g * depth / c0**2
    small = xp.abs(e) < 1e-6
    e_safe = xp.where(small, 1.0, e)
    return rho0 * xp.exp(xp.where(small, x, xp.log1p(e_safe * x) / e_safe))


def hydrostatic_pressure_tait(y, H, rho0, g, c0, gamma):
    r"""Pressure of the column of :func:`hydrostatic_density_tait`:

    .. math::  p(y) = B \left(\left[1 + (\gamma - 1)\, g\, (H - y) / c_0^2\right]^{\gamma/(\gamma-1)}
               - 1\right) = \rho_0 g (H - y) \left(1 + \frac{g (H - y)}{2 c_0^2} + \dots\right).

    The weakly compressible column weighs more than rho0 g (H - y): at c0 = 10 sqrt(g H)
    its floor's pressure is 0.5% above the linear profile (the density, 1% above rho0
    there, is what the pressure holds up).
    """
    B = c0**2 * rho0 / gamma
    rho = hydrostatic_density_tait(y, H, rho0, g, c0, gamma)
    return B * ((rho / rho0) ** gamma - 1.0)

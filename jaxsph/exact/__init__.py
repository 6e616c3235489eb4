"""Analytic reference solutions (pure NumPy) for validating SPH runs.

* :mod:`jaxsph.exact.riemann`: exact ideal-gas Riemann solver (Toro ch. 4), with vacuum.
* :mod:`jaxsph.exact.isothermal`: exact isothermal Riemann solver (p = a^2 rho + const,
  the ``ideal_gas`` EOS).
* :mod:`jaxsph.exact.flows`: Taylor-Green vortex, start-up Poiseuille and Couette flows
  (Morris, Fox & Zhu 1997), hydrostatic pressure.
"""

from .flows import (
    couette_velocity,
    hydrostatic_density_tait,
    hydrostatic_pressure,
    hydrostatic_pressure_tait,
    poiseuille_velocity,
    taylor_green_kinetic_energy_ratio,
    taylor_green_pressure,
    taylor_green_umax,
    taylor_green_velocity,
)
from . import isothermal
from .riemann import sample, star_state

__all__ = [
    "isothermal",
    "star_state",
    "sample",
    "taylor_green_velocity",
    "taylor_green_pressure",
    "taylor_green_umax",
    "taylor_green_kinetic_energy_ratio",
    "poiseuille_velocity",
    "couette_velocity",
    "hydrostatic_pressure",
    "hydrostatic_pressure_tait",
    "hydrostatic_density_tait",
]

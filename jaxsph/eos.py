"""Equations of state p(rho, u) and their sound speeds c(rho, u).

Symbols: ``rho`` density, ``rho0`` reference density, ``u`` specific internal energy,
``gamma`` polytropic exponent, ``c0`` reference sound speed, ``R_u T / M`` the gas
constant term (``Params.gas_rt_m``).  Equations from the lecture notes (Sobieski 2024,
'Rownanie stanu'):

* ``ideal_gas``:  p = rho0 (rho/rho0 - 1) R_u T / M = (rho - rho0) R_u T / M  (relative
  ideal gas, isothermal); c^2 = dp/drho = R_u T / M.  The notes write
  p = (rho/rho0 - 1) R_u T / M, which is in m^2/s^2, not Pa (R_u T / M is in J/kg); the
  factor rho0 makes p a pressure and c^2 = R_u T / M its sound speed (the two agree with
  the notes' form at rho0 = 1).
* ``gamma_law``:  p = (gamma - 1) rho u           (needs the energy equation);
  c = sqrt(gamma p / rho) = sqrt(gamma (gamma - 1) u).
* ``tait``:       p = B [(rho/rho0)^gamma - 1] + p_b,  B = c0^2 rho0 / gamma  (Monaghan
  1994, after Batchelor 1967; gamma = 7 for water); c = c0 (rho/rho0)^((gamma-1)/2).
  The background pressure p_b (``Params.p_background``, 0 by default) keeps p > 0 where
  the flow's own pressure is negative (the tensile instability clumps particles there).
* ``linear``:     p = c0^2 rho; c = c0 (the notes' 'p = c^2 rho').
"""
from __future__ import annotations

from types import MappingProxyType
from typing import Callable, Mapping, NamedTuple, Optional

import jax.numpy as jnp

__all__ = ["EquationOfState", "EOS", "WEAKLY_COMPRESSIBLE", "get", "sound_speed_rule",
           "domain", "domain_error"]

#: the EOSs of a weakly compressible liquid (a reference density and sound speed c0;
#: the density stays within a few percent of rho0); the others are gases
WEAKLY_COMPRESSIBLE = ("tait", "linear")


class EquationOfState(NamedTuple):
    pressure: Callable  # (rho, u, params) -> p
    sound_speed: Callable  # (rho, u, params) -> c
    needs_energy: bool
    reference: str
    density: Optional[Callable] = None  # (p, u, params) -> rho, the inverse (wall pressure)
    #: constants whose physical range is narrower with this EOS than
    #: :data:`jaxsph.state.PARAM_DOMAINS` says (name -> domain)
    domains: Mapping[str, str] = MappingProxyType({})


def _ideal_p(rho, u, prm):
    return (rho - prm.rho0) * prm.gas_rt_m


def _ideal_c(rho, u, prm):
    return jnp.sqrt(prm.gas_rt_m) * jnp.ones_like(rho)


def _gamma_p(rho, u, prm):
    return (prm.gamma - 1.0) * rho * u


def _gamma_c(rho, u, prm):
    return jnp.sqrt(jnp.maximum(prm.gamma * (prm.gamma - 1.0) * u, 0.0))


def _tait_p(rho, u, prm):
    b = prm.c0**2 * prm.rho0 / prm.gamma
    return b * ((rho / prm.rho0) ** prm.gamma - 1.0) + prm.p_background


def _tait_c(rho, u, prm):
    return prm.c0 * (rho / prm.rho0) ** (0.5 * (prm.gamma - 1.0))


def _tait_rho(p, u, prm):
    b = prm.c0**2 * prm.rho0 / prm.gamma
    return prm.rho0 * jnp.maximum(1.0 + (p - prm.p_background) / b, 1e-6) ** (1.0 / prm.gamma)


def _ideal_rho(p, u, prm):
    return prm.rho0 * jnp.maximum(1.0 + p / (prm.rho0 * prm.gas_rt_m), 1e-6)


def _linear_rho(p, u, prm):
    return p / prm.c0**2


def _linear_p(rho, u, prm):
    return prm.c0**2 * rho


def _linear_c(rho, u, prm):
    return prm.c0 * jnp.ones_like(rho)


EOS: dict[str, EquationOfState] = {
    "ideal_gas": EquationOfState(_ideal_p, _ideal_c, False, "relative ideal gas (Sobieski 2024)",
                                   _ideal_rho),
    # gamma = 1 gives p = 0 and c = 0 for any u (and u = p / 0 from a block's pressure)
    "gamma_law": EquationOfState(_gamma_p, _gamma_c, True, "p = (gamma-1) rho u (Monaghan 1992)",
                                 domains={"gamma": "above_one"}),
    "tait": EquationOfState(_tait_p, _tait_c, False, "Tait / Cole (Monaghan 1994, Batchelor 1967)",
                              _tait_rho),
    "linear": EquationOfState(_linear_p, _linear_c, False, "p = c^2 rho (Sobieski 2024)",
                                _linear_rho),
}


def get(name: str) -> EquationOfState:
    try:
        return EOS[name]
    except KeyError:
        raise KeyError(f"unknown EOS {name!r}; known: {', '.join(EOS)}") from None


def domain(eos_name: str, name: str) -> Optional[str]:
    """Where the constant ``name`` is physical with the EOS ``eos_name``: its
    :data:`jaxsph.state.PARAM_DOMAINS` entry, narrowed by the EOS's ``domains``."""
    from .state import PARAM_DOMAINS
    return EOS[eos_name].domains.get(name, PARAM_DOMAINS.get(name))


def domain_error(eos_name: str, name: str, value) -> Optional[str]:
    """Why ``value`` is outside :func:`domain` (``eos_name``, ``name``), or None."""
    from .state import domain_error as _domain_error
    return _domain_error(name, value, domain(eos_name, name))


def sound_speed_rule(rule: str, *, v_max: float | None = None, g: float | None = None,
                     depth: float | None = None, factor: float = 10.0) -> float:
    """The notes' rules of thumb for c0 in weakly-compressible SPH.

    ``'velocity'``: c0 = factor * v_max;  ``'depth'``: c0 = factor * sqrt(g H).
    With factor = 10 the density varies by about 1% (Mach 0.1).
    """
    if rule == "velocity":
        if not v_max or v_max <= 0:
            raise ValueError("sound-speed rule 'velocity' needs v_max > 0")
        return factor * v_max
    if rule == "depth":
        if not g or not depth or g <= 0 or depth <= 0:
            raise ValueError("sound-speed rule 'depth' needs gravity and a depth H > 0")
        return factor * (g * depth) ** 0.5
    raise ValueError(f"unknown sound-speed rule {rule!r}; known: velocity, depth")

"""Smoothing kernels W(r, h) with their radial derivatives and supports.

Every kernel is written as

    W(r, h) = sigma_d / h^d * f(q),        q = r / h,
    dW/dr   = sigma_d / h^(d+1) * f'(q),

with W = 0 for q >= kappa (the support radius is kappa * h).  ``sigma_d`` makes
``int W dV = 1`` in d = 1, 2, 3 dimensions; the lecture notes (Sobieski 2024, tables of
alpha_d) print it as alpha_d = sigma_d / h^d.

Symbols: ``r`` pair distance |x_i - x_j|, ``h`` smoothing length, ``q = r/h``,
``kappa`` support factor, ``d`` spatial dimension.

Kernels (name: f(q), kappa, reference):

* ``gaussian``: exp(-q^2); kappa = 3 (Gingold & Monaghan 1977).  The Gaussian has
  infinite support in theory; here it is truncated at q = 3 and ``sigma_d`` is the exact
  constant of the truncated kernel, so the truncated kernel still integrates to 1
  (the untruncated constants 1/pi^(d/2) would give 0.99998, 0.99988, 0.99956 in 1D/2D/3D).
  W jumps by about 1.2e-4 W(0) at the cut-off, and grad W has no term for that jump:
  the first moment -(1/d) int r dW/dr dV falls short of 1 by 4.2e-4, 1.1e-3 and
  2.5e-3 in 1D/2D/3D, so an SPH gradient of a linear field reads that much low.
* ``bell``: (1 + 3q)(1 - q)^3; kappa = 1 (Lucy 1977).
* ``cubic_spline``: 2/3 - q^2 + q^3/2 on [0,1), (2-q)^3/6 on [1,2); kappa = 2
  (Monaghan & Lattanzio 1985).
* ``quadratic``: 3/16 q^2 - 3/4 q + 3/4; kappa = 2 (Johnson, Stryk & Beissel 1996).
  Its slope at q = 0 is not zero; the pair code never evaluates grad W at r = 0.
* ``quintic``: (1 - q/2)^4 (2q + 1); kappa = 2 (Wendland 1995, C2; the same form is used
  in 1D, 2D and 3D as in the notes).
* ``quintic_spline``: (3-q)^5 - 6(2-q)^5 + 15(1-q)^5 (each term only where positive);
  kappa = 3 (Morris, Fox & Zhu 1997).  Its 3D constant is often printed as
  3/(359 pi h^3), which integrates to 1.0028; the exact value 1/(120 pi h^3) is used.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import jax.numpy as jnp

__all__ = ["Kernel", "KERNELS", "get", "W", "dW_dr"]


@dataclass(frozen=True)
class Kernel:
    """A radial kernel: shape ``f(q)``, its slope ``df(q)``, support ``kappa``, ``sigma[d]``."""

    name: str
    f: Callable
    df: Callable
    kappa: float
    sigma: tuple  # (sigma_1, sigma_2, sigma_3)
    reference: str

    def norm(self, dim: int, h):
        """alpha_d = sigma_d / h^d."""
        return self.sigma[dim - 1] / h**dim

    def w(self, r, h, dim: int):
        """W(r, h) in ``dim`` dimensions."""
        return self.norm(dim, h) * self.f(r / h)

    def dw_dr(self, r, h, dim: int):
        """dW/dr (a negative number inside the support)."""
        return self.norm(dim, h) / h * self.df(r / h)

    def dw_dh(self, r, h, dim: int):
        """dW/dh = -(d f(q) + q f'(q)) sigma_d / h^(d+1), for the grad-h terms."""
        q = r / h
        return -self.norm(dim, h) / h * (dim * self.f(q) + q * self.df(q))


def _pos(x):
    return jnp.maximum(x, 0.0)


# --- Gaussian, truncated at q = 3 -----------------------------------------------------
_QG = 3.0
_G_MASS = (
    math.sqrt(math.pi) * math.erf(_QG),
    math.pi * (1.0 - math.exp(-_QG**2)),
    math.pi**1.5 * (math.erf(_QG) - 2.0 * _QG / math.sqrt(math.pi) * math.exp(-_QG**2)),
)


def _gauss_f(q):
    return jnp.where(q < _QG, jnp.exp(-q * q), 0.0)


def _gauss_df(q):
    return jnp.where(q < _QG, -2.0 * q * jnp.exp(-q * q), 0.0)


# --- Lucy bell-shaped -----------------------------------------------------------------
def _bell_f(q):
    s = _pos(1.0 - q)
    return (1.0 + 3.0 * q) * s**3


def _bell_df(q):
    s = _pos(1.0 - q)
    return -12.0 * q * s**2


# --- cubic spline ---------------------------------------------------------------------
def _cubic_f(q):
    return (_pos(2.0 - q) ** 3 - 4.0 * _pos(1.0 - q) ** 3) / 6.0


def _cubic_df(q):
    return (-3.0 * _pos(2.0 - q) ** 2 + 12.0 * _pos(1.0 - q) ** 2) / 6.0


# --- quadratic (Johnson et al. 1996) ----------------------------------------------------
def _quad_f(q):
    return jnp.where(q < 2.0, 0.1875 * q * q - 0.75 * q + 0.75, 0.0)


def _quad_df(q):
    return jnp.where(q < 2.0, 0.375 * q - 0.75, 0.0)


# --- quintic (Wendland C2) -------------------------------------------------------------
def _wendland_f(q):
    s = _pos(1.0 - 0.5 * q)
    return s**4 * (2.0 * q + 1.0)


def _wendland_df(q):
    s = _pos(1.0 - 0.5 * q)
    return -5.0 * q * s**3


# --- quintic spline (Morris et al. 1997) -------------------------------------------------
def _qspline_f(q):
    return _pos(3.0 - q) ** 5 - 6.0 * _pos(2.0 - q) ** 5 + 15.0 * _pos(1.0 - q) ** 5


def _qspline_df(q):
    return -5.0 * _pos(3.0 - q) ** 4 + 30.0 * _pos(2.0 - q) ** 4 - 75.0 * _pos(1.0 - q) ** 4


KERNELS: dict[str, Kernel] = {
    k.name: k
    for k in (
        Kernel("gaussian", _gauss_f, _gauss_df, _QG, tuple(1.0 / m for m in _G_MASS),
               "Gingold & Monaghan 1977 (truncated at 3h, renormalised)"),
        Kernel("bell", _bell_f, _bell_df, 1.0,
               (5.0 / 4.0, 5.0 / math.pi, 105.0 / (16.0 * math.pi)), "Lucy 1977"),
        Kernel("cubic_spline", _cubic_f, _cubic_df, 2.0,
               (1.0, 15.0 / (7.0 * math.pi), 3.0 / (2.0 * math.pi)),
               "Monaghan & Lattanzio 1985"),
        Kernel("quadratic", _quad_f, _quad_df, 2.0,
               (1.0, 2.0 / math.pi, 5.0 / (4.0 * math.pi)), "Johnson, Stryk & Beissel 1996"),
        Kernel("quintic", _wendland_f, _wendland_df, 2.0,
               (3.0 / 4.0, 7.0 / (4.0 * math.pi), 21.0 / (16.0 * math.pi)),
               "Wendland 1995 (C2)"),
        Kernel("quintic_spline", _qspline_f, _qspline_df, 3.0,
               (1.0 / 120.0, 7.0 / (478.0 * math.pi), 1.0 / (120.0 * math.pi)),
               "Morris, Fox & Zhu 1997 (3D constant exact: 1/(120 pi), not 3/(359 pi))"),
    )
}

#: The rounded textbook constant of the 3D quintic spline, kept to document the difference.
QUINTIC_SPLINE_3D_ROUNDED = 3.0 / (359.0 * math.pi)


def get(name: str) -> Kernel:
    """Look a kernel up by name; an unknown name lists the known ones."""
    try:
        return KERNELS[name]
    except KeyError:
        raise KeyError(f"unknown kernel {name!r}; known kernels: {', '.join(KERNELS)}") from None


def W(name: str, r, h, dim: int):
    """W(r, h) of the named kernel."""
    return get(name).w(r, h, dim)


def dW_dr(name: str, r, h, dim: int):
    """dW/dr of the named kernel."""
    return get(name).dw_dr(r, h, dim)

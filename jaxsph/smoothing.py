"""Smoothing length: constant or variable h, pairwise symmetrisation, grad-h terms.

Symbols: ``h`` smoothing length, ``a`` = ``Params.h_factor``, ``dx`` initial spacing,
``d`` dimension, ``m`` mass, ``rho`` density, ``Omega`` the grad-h factor.

* constant:  h = a dx                              (Sobieski 2024, 'Dlugosc wygladzania')
* variable:  h_i = h0 (rho0 / rho_i)^(1/d), written per particle as
  h_i = a (m_i / rho_i)^(1/d), which is the same law with h0 = a dx0 at rho0 = m/dx0^d.
* pairwise symmetrisation (Sobieski 2024): W_ij = W(r_ij, h_ij) with h_ij the arithmetic
  mean, harmonic mean, min or max of h_i and h_j, or W_ij = [W(h_i) + W(h_j)] / 2
  ('kernel_average').
* grad-h (Springel & Hernquist 2002; Price 2012, J. Comput. Phys. 231, eq. 3.8):
  with rho_i = sum_j m_j W(r_ij, h_i) and h_i = a (m_i/rho_i)^(1/d) solved together,
  Omega_i = 1 - (dh_i/drho_i) sum_j m_j dW_ij(h_i)/dh_i,  dh_i/drho_i = -h_i/(d rho_i).
"""
from __future__ import annotations

import jax.numpy as jnp

__all__ = ["SYMMETRISATIONS", "particle_h", "pair_kernel"]

SYMMETRISATIONS = {
    "mean": lambda hi, hj: 0.5 * (hi + hj),
    "harmonic": lambda hi, hj: 2.0 * hi * hj / (hi + hj),
    "min": jnp.minimum,
    "max": jnp.maximum,
    "kernel_average": None,  # average of the two kernels, see pair_kernel
}


def particle_h(m, rho, params, cfg):
    """h per particle (variable) or a scalar h (constant)."""
    if cfg.smoothing == "constant":
        return params.h_factor * cfg.dx
    return params.h_factor * (m / rho) ** (1.0 / cfg.dim)


def _w_and_f(kern, r, h, dim):
    """W and F = (1/r) dW/dr, so that grad_i W_ij = F x_ij (F := 0 at r = 0)."""
    w = kern.w(r, h, dim)
    rs = jnp.where(r > 0, r, 1.0)
    f = jnp.where(r > 0, kern.dw_dr(rs, h, dim) / rs, 0.0)
    return w, f


def pair_kernel(kern, r, hi, hj, cfg):
    """Symmetrised W_ij and F_ij for the pairs; hi, hj are per-pair (or scalar) h."""
    if cfg.smoothing == "constant":
        return _w_and_f(kern, r, hi, cfg.dim)
    if cfg.symmetrisation == "kernel_average":
        wi, fi = _w_and_f(kern, r, hi, cfg.dim)
        wj, fj = _w_and_f(kern, r, hj, cfg.dim)
        return 0.5 * (wi + wj), 0.5 * (fi + fj)
    return _w_and_f(kern, r, SYMMETRISATIONS[cfg.symmetrisation](hi, hj), cfg.dim)


def own_kernel(kern, r, h, cfg):
    """W(r_ij, h_i), F(r_ij, h_i) and dW/dh(r_ij, h_i) with i's own h (grad-h terms)."""
    w, f = _w_and_f(kern, r, h, cfg.dim)
    return w, f, kern.dw_dh(r, h, cfg.dim)

"""Density: summation, normalised summation, continuity (Sobieski 2024, 'Gestosc').

Symbols: ``m_j`` mass, ``W_ij`` symmetrised kernel, ``v_ij = v_i - v_j``,
``grad_i W_ij = F_ij x_ij``.  Self contributions m_i W(0, h_i) are included.

* ``summation``:            rho_i = sum_j m_j W_ij                 (Monaghan 1992, eq. 2.7)
* ``normalised_summation``: rho_i = sum_j m_j W_ij / sum_j (m_j/rho~_j) W_ij, the summation
  density rho~ divided by its discrete normalisation sum_j V_j W_ij (a Shepard
  correction: Randles & Libersky 1996; the Shepard filter of Colagrossi & Landrini 2003,
  sec. 3.2, applied to rho~), with V_j = m_j/rho~_j from the *current* summation density
  rho~_j = sum_k m_k W_jk.  In a full support (a uniform lattice) it is rho~; at a free
  surface it recovers part of the missing support (the 2D hydrostatic tank: 9% mean
  pressure error against 29% for plain summation).  The notes print m_j/rho_i in the
  denominator, which makes the ratio rho_i identically.  With rho_j of the previous step
  (as Liu & Liu 2003, eq. 4.28, is often coded) the ratio is a weighted harmonic mean of
  the previous densities: a uniform density never changes however the particles move, so
  a rarefaction keeps rho = 1 (Sod: L1(rho) 0.18 against 0.004) and the tank collapses.
* ``continuity``:           d rho_i/dt = sum_j m_j v_ij . grad_i W_ij   (Monaghan 1992, 2.10)
* ``density_diffusion`` (delta-SPH; Molteni & Colagrossi 2009, Comput. Phys. Commun.
  180, eq. 8), added to the continuity equation, delta = ``Params.delta`` (0.1):

      d rho_i/dt += 2 delta h c0 sum_j (rho_j - rho_i) x_ji . grad_i W_ij / r_ij^2 V_j
                  = 2 delta h c0 sum_j (rho_i - rho_j) F_ij m_j / rho_j.

  It damps the high-frequency pressure noise of weakly-compressible SPH.  Without the
  correction of Antuono et al. 2012 it also diffuses a hydrostatic density gradient, so
  it is meant for flows without gravity.
"""
from __future__ import annotations

import jax.numpy as jnp

from .smoothing import own_kernel
from .terms import Contribution

__all__ = ["kernel_sum", "summation", "normalised_summation", "continuity", "diffusion",
           "SUMMATIONS",
           "solve_h_and_density"]


def kernel_sum(pairs, q, W, w_self, images=None):
    """sum_j q_j W_ij + q_i W(0, h_i) onto the pairs' receivers, plus sum_j q_j W_ij over
    the ghost images of i's neighbours (``images(q)``, or None).  ``w_self`` is W(0, h)
    per particle."""
    s = pairs.sum(pairs.at_j(q) * W) + pairs.own(q) * pairs.own(w_self)
    return s if images is None else s + images(q)


def summation(sum_w, m):
    """rho_i = sum_j m_j W_ij (self term included).  ``sum_w(q)``: the per-particle
    array sum_j q_j W_ij (:func:`kernel_sum` over every particle's pairs)."""
    return sum_w(m)


def normalised_summation(sum_w, m):
    """rho~_i / sum_j (m_j/rho~_j) W_ij with rho~ the summation density: two passes, the
    second needs rho~ at every neighbour."""
    rho_t = sum_w(m)
    return rho_t / sum_w(m / rho_t)


SUMMATIONS = {"summation": summation, "normalised_summation": normalised_summation}


def continuity(ctx) -> Contribution:
    return Contribution(rho=ctx.j("m") * ctx.F * ctx.vr)


def diffusion(ctx) -> Contribution:
    coef = 2.0 * ctx.params.delta * ctx.h_mean * ctx.params.c0
    return Contribution(rho=coef * (ctx.i("rho") - ctx.j("rho")) * ctx.F * ctx.j("vol"))


def solve_h_and_density(pairs, kern, m, h0, params, cfg):
    """Solve rho_i = sum_j m_j W(r_ij, h_i) with h_i = a (m_i/rho_i)^(1/d) by Newton steps.

    Newton on f(h) = rho_sum(h) - rho_h(h), rho_h = m (a/h)^d (Price 2012, sec. 3.1),
    from the previous h (a good guess: h changes little per step).  Returns
    h, rho, Omega, W(r_ij, h_i), F(r_ij, h_i).
    """
    d = cfg.dim
    a = params.h_factor
    mj = pairs.at_j(m)
    zero = jnp.zeros_like(m)

    def sums(h):
        hi = pairs.at_i(h)
        w, f, dwdh = own_kernel(kern, pairs.r, hi, cfg)
        w0 = kern.w(zero, h, d)
        dw0 = kern.dw_dh(zero, h, d)
        return (pairs.sum(mj * w) + m * w0, pairs.sum(mj * dwdh) + m * dw0, w, f)

    h = h0
    for _ in range(cfg.newton_iterations):
        rho_s, drho_dh, _, _ = sums(h)
        rho_h = m * (a / h) ** d
        fval = rho_s - rho_h
        dfdh = drho_dh + d * rho_h / h
        h = jnp.minimum(jnp.clip(h - fval / dfdh, 0.7 * h, 1.3 * h), cfg.h_max)
    rho, drho_dh, w, f = sums(h)
    omega = 1.0 + h / (d * rho) * drho_dh
    return h, rho, omega, w, f


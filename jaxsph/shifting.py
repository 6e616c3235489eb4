"""Particle shifting: a regularisation that keeps the particle distribution uniform.

Lind, Xu, Stansby & Rogers 2012 (J. Comput. Phys. 231, eqs. 13-15), with the
tensile-instability term of their eq. 19: after each step fluid particle i moves by

    delta r_i = -D grad C_i,        D = A h |v_i| dt,
    grad C_i  = sum_j (m_j / rho_j) [1 + R (W_ij / W(dx))^n] grad_i W_ij,

A = ``Params.shift_A`` (2 by default), R = 0.2, n = 4, dx the initial spacing.  The
sum runs over fluid, dummy-wall and ghost-image neighbours, so particles are not pushed
into walls.  Fields are not re-interpolated to the shifted position (the correction is
second order in delta r).  Not for free surfaces: there grad C is large and points out
of the fluid, and shifting would spread the surface (Lind et al. 2012 sec. 3.3).

Without it, weakly-compressible SPH started from a lattice lines particles up along the
streamlines of a Taylor-Green vortex; the disorder of those lines dissipates kinetic
energy far faster than viscosity does.
"""
from __future__ import annotations

import jax.numpy as jnp

from . import kernels
from .state import FLUID
from .terms import Contribution

__all__ = ["shifting", "displacement", "R", "N"]

R, N = 0.2, 4


def shifting(ctx) -> Contribution:
    kern = kernels.get(ctx.cfg.kernel)
    w_dp = kern.w(jnp.asarray(ctx.cfg.dx, ctx.W.dtype), ctx.h_mean, ctx.cfg.dim)
    vol = ctx.j("m") / ctx.j("rho")
    return Contribution(shift=vol * (1.0 + R * (ctx.W / w_dp) ** N) * ctx.F)


def displacement(grad_c, state, h, params, cfg):
    """delta r = -A h |v| dt grad C on fluid particles, zero elsewhere."""
    speed = jnp.sqrt(jnp.sum(state.v**2, axis=1))
    d = params.shift_A * h * speed * params.dt
    return jnp.where((state.kind == FLUID)[:, None], -d[:, None] * grad_c, 0.0)

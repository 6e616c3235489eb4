"""Body force per unit mass (gravity): dv_i/dt += g  (Sobieski 2024, the source term f)."""
from __future__ import annotations

import jax.numpy as jnp

from .terms import Contribution

__all__ = ["gravity"]


def gravity(ctx) -> Contribution:
    n = ctx.pairs.own(ctx.m).shape[0]  # the receivers: all particles, or a tile's rows
    return Contribution(accel=jnp.broadcast_to(ctx.params.gravity, (n, ctx.cfg.dim)))

r"""Misfit functions ``loss(pred, ref) -> scalar`` over matching arrays.

With residuals :math:`r_k = (p_k - d_k)/s` (``scale`` s, default 1), over K entries:

* ``l2``: :math:`\frac1K \sum_k r_k^2` (mean squared error).
* ``l1``: :math:`\frac1K \sum_k |r_k|` (robust to outliers; its gradient is
  sign(r_k), undefined at r_k = 0).
* ``huber``: :math:`\frac1K \sum_k H_\delta(r_k)`, :math:`H_\delta(r) = r^2/2` for
  :math:`|r| \le \delta`, :math:`\delta(|r| - \delta/2)` otherwise (Huber 1964):
  quadratic near the fit, linear for outliers; C1.
"""
from __future__ import annotations

from typing import Callable

import jax.numpy as jnp

__all__ = ["LOSSES", "get", "l2", "l1", "huber"]


def _residuals(pred, ref, scale):
    """(pred - ref) / scale, refusing shapes that differ: (3,) against (3, 1) would
    broadcast to 9 residuals, each prediction against every reference value."""
    if jnp.shape(pred) != jnp.shape(ref):
        raise ValueError(f"prediction shape {jnp.shape(pred)} differs from the reference's "
                         f"{jnp.shape(ref)}")
    return (pred - ref) / scale


def _positive(name, v):
    if not (v > 0 and v < float("inf")):  # an infinite scale makes every loss 0
        raise ValueError(f"{name} must be positive and finite, got {v!r}")


def l2(scale: float = 1.0) -> Callable:
    _positive("scale", scale)
    return lambda pred, ref: jnp.mean(_residuals(pred, ref, scale) ** 2)


def l1(scale: float = 1.0) -> Callable:
    _positive("scale", scale)
    return lambda pred, ref: jnp.mean(jnp.abs(_residuals(pred, ref, scale)))


def huber(scale: float = 1.0, delta: float = 1.0) -> Callable:
    _positive("scale", scale)
    _positive("delta", delta)

    def loss(pred, ref):
        r = jnp.abs(_residuals(pred, ref, scale))
        return jnp.mean(jnp.where(r <= delta, 0.5 * r ** 2, delta * (r - 0.5 * delta)))

    return loss


#: loss factories by name
LOSSES = {"l2": l2, "l1": l1, "huber": huber}


def get(name: str, **kw) -> Callable:
    try:
        return LOSSES[name](**kw)
    except KeyError:
        raise KeyError(f"unknown loss {name!r}; known: {', '.join(LOSSES)}") from None

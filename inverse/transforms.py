r"""Parameter transforms: fit in an unconstrained variable z, use theta = forward(z).

A transform is a pair of pure functions (optax style, a NamedTuple):
``forward(z) -> theta`` and ``inverse(theta) -> z``.

* ``identity``: theta = z.
* ``positive``: theta = lo + softplus(z), softplus(z) = log(1 + e^z) (theta > lo, default
  lo = 0).
* ``bounded``: theta = lo + (hi - lo) sigmoid(z) (lo < theta < hi).

:func:`for_bounds` picks one from optional bounds.  The optimiser then takes steps in
z; near a bound d theta/dz -> 0, so a parameter that wants to leave its interval stalls
there (the report shows it next to the bound).
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Transform", "identity", "positive", "bounded", "for_bounds", "TRANSFORMS"]


class Transform(NamedTuple):
    forward: Callable
    inverse: Callable
    name: str


def identity() -> Transform:
    return Transform(lambda z: z, lambda t: t, "identity")


def positive(lo: float = 0.0) -> Transform:
    def inverse(t):
        y = t - lo
        return y + jnp.log(-jnp.expm1(-y))  # softplus^-1(y) = log(e^y - 1)

    return Transform(lambda z: lo + jax.nn.softplus(z), inverse, "positive")


def bounded(lo: float, hi: float) -> Transform:
    if not hi > lo:
        raise ValueError(f"bounds need lower < upper, got {lo} and {hi}")

    def inverse(t):
        s = (t - lo) / (hi - lo)
        return jnp.log(s) - jnp.log1p(-s)

    return Transform(lambda z: lo + (hi - lo) * jax.nn.sigmoid(z), inverse, "bounded")


def for_bounds(lower=None, upper=None) -> Transform:
    """bounded(lower, upper), positive(lower) or identity(), by which bounds are given
    (an upper bound alone is mirrored: theta = upper - softplus(z))."""
    lo = None if lower is None or lower == -math.inf else float(lower)
    hi = None if upper is None or upper == math.inf else float(upper)
    if lo is not None and hi is not None:
        return bounded(lo, hi)
    if lo is not None:
        return positive(lo)
    if hi is not None:
        p = positive(0.0)
        return Transform(lambda z: hi - p.forward(z), lambda t: p.inverse(hi - t), "below")
    return identity()


TRANSFORMS = {"identity": identity, "positive": positive, "bounded": bounded}

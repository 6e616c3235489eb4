r"""Forward-mode gradients of a loss of a few constants.

Reverse mode gives the whole gradient of a scalar loss in one backward pass, but it must
revisit every step of the run backwards: it stores or recomputes the steps (the
``checkpoint`` schemes of :func:`jaxsph.simulate.make_chunk`). Forward mode pushes one
tangent through the run alongside the run itself, with nothing stored:

    dL/dtheta_k = jvp(L, theta, e_k),     k = 1 .. n,

so the gradient of n constants costs about n tangent passes, at the memory of the forward
run whatever the run's length (Griewank & Walther 2008, ch. 3; diffrax's ``ForwardMode``
adjoint makes the same trade). On the 2-core CPU (``benchmarks/gradients.py``, N = 2,500,
float32) one constant took 2.6x to 2.7x the forward run at 0.021 GiB for any T,
against 3.4x to 3.8x (``step``, memory linear in T) and 4.4x to 4.5x (``nested``,
sqrt(T)) in reverse mode (N = 10,000: 2.5x to 3.0x at 0.083 GiB, against 3.9x to 4.6x
and 4.2x to 5.8x); since 12-23 ``nested`` takes 3.9x to 4.3x, and with the pair passes
in tiles one constant takes 1.9x at N = 10,000 (0.023 GiB; README, 'Gradient cost').
The tangents of several constants share one primal run (vmapped over the basis), so two
cost less than twice one; measured 12-24 (paired rounds, median of 3; ``nested`` for
reverse mode):

=====================================  ========  =========  ===========  =========
case                                   1 const.  2 const.   3 const.     reverse
=====================================  ========  =========  ===========  =========
Taylor-Green N = 2,500, T = 300        2.35x     3.05x      4.87x        3.60x
Taylor-Green N = 10,000, T = 99        1.87x     2.59x      4.24x        3.56x
Sod tube (float64, 980), T = 297       4.11x     7.26x      16.31x       9.05x
=====================================  ========  =========  ===========  =========

So forward mode is the faster one up to two constants (:data:`FORWARD_UP_TO`), and
reverse mode from three on.

:func:`forward_mode` wraps a loss so that ``jax.grad`` (and so every optax optimiser, the
L-BFGS line search included) gets its gradient this way.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

__all__ = ["value_and_jacfwd", "forward_mode", "MODES", "pick", "FORWARD_UP_TO"]

#: how a fit differentiates its loss: 'reverse' (jax.grad through the checkpointed run)
#: or 'forward' (one jvp per fitted constant, :func:`forward_mode`)
MODES = ("reverse", "forward")


def value_and_jacfwd(f: Callable, z):
    """((loss, aux), dloss/dz) of ``f(z) -> (loss, aux)`` by forward mode: one ``jax.jvp``
    per scalar in the pytree ``z`` (vmapped over the basis when there are several; the
    run itself is computed once)."""
    flat, unravel = ravel_pytree(z)

    def along(t):
        return jax.jvp(lambda q: f(unravel(q)), (flat,), (t,), has_aux=True)

    if flat.size == 1:
        loss, dloss, aux = along(jnp.ones_like(flat))
        dloss = dloss[None]
    else:
        loss, dloss, aux = jax.vmap(along, out_axes=(None, 0, None))(
            jnp.eye(flat.size, dtype=flat.dtype))
    # in z's dtype, as jax.grad gives it (a float32 loss of float64 constants: float32
    # tangents, which a compiled optimiser update for float64 gradients refuses)
    return (loss, aux), unravel(dloss.astype(flat.dtype))


def forward_mode(f: Callable) -> Callable:
    """``f(z) -> (loss, aux)`` whose reverse-mode derivative is computed in forward mode
    (:func:`value_and_jacfwd`): ``jax.grad``/``jax.value_and_grad`` of the loss give the
    same gradient as of ``f``, without storing or recomputing the run's steps.  ``aux``
    (calibrate's guard flags) is not differentiated: its cotangent is dropped.  The
    result can be differentiated once, in reverse mode (no ``jax.jvp`` of it)."""

    @jax.custom_vjp
    def g(z):
        return f(z)

    def fwd(z):  # (output, residual): the residual is the gradient itself
        return value_and_jacfwd(f, z)

    def bwd(grad, ct):
        return (jax.tree.map(lambda d: (ct[0] * d).astype(d.dtype), grad),)

    g.defvjp(fwd, bwd)
    return g


#: fits of at most this many scalars take forward mode by default (module docstring)
FORWARD_UP_TO = 2


def pick(n_constants: int) -> str:
    """The faster mode for a fit of ``n_constants`` scalars (measured, module docstring):
    forward up to :data:`FORWARD_UP_TO`, reverse for more."""
    return "forward" if n_constants <= FORWARD_UP_TO else "reverse"

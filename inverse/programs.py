"""Compiled programs whose closed-over arrays are arguments, not constants.

A fit's loss closes over the scene: its initial state, neighbour list and reference data.
Under ``jax.jit`` those arrays are compile-time constants, and XLA folds whatever depends
on them alone: the first right-hand side's summation density of the 980-particle Sod
tube took 1.4 to 2.6 s of constant folding per program (with XLA's "Constant folding an
instruction is taking > 1s" alarms on stderr), for a value the run computes in
microseconds.  :func:`compile_hoisted` traces the function once, passes its array
constants as arguments of the compiled program, and binds them back, so a caller sees
the same ``f(*args)``.  (``jax.closure_convert`` hoists only traced values, not the
concrete arrays of a closure.)  The sweep passes its state and list as arguments for
the same reason (:mod:`inverse.sweep`).
"""
from __future__ import annotations

import jax
import numpy as np

__all__ = ["compile_hoisted", "Hoisted"]


class Hoisted:
    """A compiled program and the arrays hoisted out of its function: ``self(*args)``
    runs ``compiled(args, arrays)``; ``out_info`` is the compiled program's."""

    def __init__(self, compiled, arrays):
        self.compiled, self.arrays = compiled, arrays

    @property
    def out_info(self):
        return self.compiled.out_info

    def __call__(self, *args):
        return self.compiled(args, self.arrays)


def compile_hoisted(fn, *example_args, min_size: int = 2) -> Hoisted:
    """``fn`` compiled for the shapes of ``example_args`` (arrays or
    ``jax.ShapeDtypeStruct``), with every array constant of its top-level trace holding
    at least ``min_size`` elements passed as an argument instead of folded into the
    program (those closed over inside an inner ``jax.jit`` stay in it; scan, checkpoint
    and custom_jvp / custom_vjp bodies hoist theirs).  The arrays go to the device once."""
    closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*example_args)
    out_tree = jax.tree_util.tree_structure(out_shape)
    consts = list(closed.consts)
    big = [k for k, c in enumerate(consts) if np.size(c) >= min_size]

    def run(args, arrays):
        cs = list(consts)
        for k, a in zip(big, arrays):
            cs[k] = a
        out = jax.core.eval_jaxpr(closed.jaxpr, cs, *jax.tree_util.tree_leaves(args))
        return jax.tree_util.tree_unflatten(out_tree, out)

    # jit's name for it (logs, jax.log_compiles): the function's own
    run.__name__ = run.__qualname__ = getattr(fn, "__name__", "run")
    arrays = [jax.device_put(consts[k]) for k in big]
    return Hoisted(jax.jit(run).lower(example_args, arrays).compile(), arrays)

"""Which parameters a scene's compiled step reads: a dependence pass over its jaxpr.

A scene compiles only the terms it names (``cfg.effects``), so some :class:`Params`
leaves never enter its equations: alpha and beta without ``artificial_viscosity``, mu
without ``physical_viscosity``, c0 under the ideal-gas EOS, ...  Sweeping or fitting
such a parameter changes nothing (identical members, a zero gradient), which is a
mistake in the input, not a result.  :func:`params_read` finds them from the traced
step itself, so it cannot drift from the code: an output depends on an input when a
chain of equations links them: through calls such as ``jit`` and ``custom_jvp``
exactly, through ``scan`` and ``while`` loops to their fixed point (a while loop's
outputs also depend on what its condition reads), through ``cond`` by branch (and on
the branch index); any other higher-order primitive counts as reading all its inputs.
"""
from __future__ import annotations

from functools import reduce
from operator import or_

import jax
from jax.extend import core as jcore

__all__ = ["inputs_read", "params_read", "not_read", "explain"]

#: primitives whose sub-jaxpr maps the equation's inputs to its outputs one to one
_CALLS = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr",
          "core_call": "call_jaxpr", "remat": "jaxpr", "checkpoint": "jaxpr",
          "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr",
          "custom_vjp_call_jaxpr": "fun_jaxpr", "custom_vmap_call": "call_jaxpr"}


def _open(j):
    return j.jaxpr if hasattr(j, "consts") else j


def _deps(jaxpr, in_deps):
    """Bit masks of the inputs each output of ``jaxpr`` depends on (``in_deps`` per invar)."""
    env = dict(zip(jaxpr.invars, in_deps))
    read = lambda a: 0 if isinstance(a, jcore.Literal) else env.get(a, 0)  # noqa: E731
    for eqn in jaxpr.eqns:
        ins = [read(a) for a in eqn.invars]
        name = eqn.primitive.name
        sub = eqn.params.get(_CALLS.get(name, ""))
        if sub is not None and len(_open(sub).invars) == len(ins):
            outs = _deps(_open(sub), ins)
        elif name == "scan":
            outs = _scan_deps(eqn, ins)
        elif name == "while":
            outs = _while_deps(eqn, ins)
        elif name == "cond":  # operand 0 picks the branch: every output depends on it
            outs = [ins[0] | reduce(or_, o, 0) for o in zip(
                *[_deps(_open(b), ins[1:]) for b in eqn.params["branches"]])]
        else:  # plain primitives (and any other control flow): every output on every input
            outs = [reduce(or_, ins, 0)] * len(eqn.outvars)
        env.update(zip(eqn.outvars, outs))
    return [read(v) for v in jaxpr.outvars]


def _scan_deps(eqn, ins):
    """A scan's outputs: its body's dependences, with the carry fed back to a fixed point."""
    body = _open(eqn.params["jaxpr"])
    nc, nk = eqn.params["num_consts"], eqn.params["num_carry"]
    carry = ins[nc:nc + nk]
    while True:
        outs = _deps(body, ins[:nc] + carry + ins[nc + nk:])
        grown = [c | o for c, o in zip(carry, outs[:nk])]
        if grown == carry:
            return outs
        carry = grown


def _while_deps(eqn, ins):
    """A while loop's carry to its fixed point; the trip count depends on what the
    condition reads, so every output depends on that too."""
    p = eqn.params
    nc, nb = p["cond_nconsts"], p["body_nconsts"]
    cconst, bconst, carry = ins[:nc], ins[nc:nc + nb], ins[nc + nb:]
    while True:
        grown = [c | o for c, o in zip(carry, _deps(_open(p["body_jaxpr"]), bconst + carry))]
        if grown == carry:
            break
        carry = grown
    trips = reduce(or_, _deps(_open(p["cond_jaxpr"]), cconst + carry), 0)
    return [c | trips for c in carry]


def inputs_read(fn, *args) -> list[bool]:
    """Per flattened leaf of ``args``: does some output of ``fn(*args)`` depend on it?
    (Traced with :func:`jax.make_jaxpr`; nothing is compiled or run.)"""
    closed = jax.make_jaxpr(fn)(*args)
    n = len(closed.jaxpr.invars)
    outs = _deps(closed.jaxpr, [1 << k for k in range(n)])
    used = reduce(or_, outs, 0)
    return [bool(used >> k & 1) for k in range(n)]


def params_read(cfg, state, params, idx) -> frozenset:
    """The names of the ``params`` fields that one compiled step of ``cfg`` reads (its
    initial rates included): what a sweep or a fit of that field can change."""
    from .simulate import make_step
    init, step, _ = make_step(cfg)
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    used = inputs_read(lambda p: step(init(state, p, idx), idx, p), params)
    return frozenset(path[0].name for (path, _), u in zip(leaves, used) if u)


def not_read(names, cfg, state, params, idx) -> list:
    """Those of ``names`` (Params fields) that the compiled step of ``cfg`` never reads."""
    read = params_read(cfg, state, params, idx)
    return [n for n in names if n not in read]


def explain(names, cfg) -> str:
    """'alpha, beta: not read by this scene's compiled step (effects: ...; eos: ...)'."""
    return (f"{', '.join(names)}: not read by this scene's compiled step (effects: "
            f"{', '.join(cfg.effects)}; eos: {cfg.eos}), so changing "
            f"{'it' if len(names) == 1 else 'them'} changes nothing")

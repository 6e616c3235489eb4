"""Initial-field expressions in scene files, evaluated safely with NumPy.

A field may be a number or a string such as ``"-cos(2*pi*x)*sin(2*pi*y)"``: an
arithmetic expression in the coordinates ``x, y, z`` with the functions below.  The
expression is parsed with :mod:`ast` and only numbers, those names, arithmetic
(``+ - * / // % **``), comparisons, ``and``/``or``/``not``, ``a if cond else b`` and calls
of the listed functions are accepted; conditions hold per particle (``a if x < 0.5 else b``
is ``where(x < 0.5, a, b)``).
"""
from __future__ import annotations

import ast

import numpy as np

__all__ = ["evaluate", "ExpressionError", "FUNCTIONS"]

FUNCTIONS = {name: getattr(np, name) for name in (
    "sin", "cos", "tan", "exp", "log", "sqrt", "abs", "tanh", "sinh", "cosh", "arctan",
    "arctan2", "minimum", "maximum", "where", "sign", "floor")}
#: positional arguments each function takes (the others take one); a second argument of
#: a one-argument ufunc would be NumPy's ``out=``, which wrote into the coordinates
ARITY = {"arctan2": 2, "minimum": 2, "maximum": 2, "where": 3}
CONSTANTS = {"pi": np.pi, "e": np.e}
_NODES = (ast.Expression, ast.BinOp, ast.UnaryOp, ast.Call, ast.Name, ast.Load,
          ast.Constant, ast.Compare, ast.operator, ast.unaryop, ast.cmpop, ast.IfExp,
          ast.BoolOp, ast.boolop)


class ExpressionError(ValueError):
    pass


def _call(name, *args):
    return ast.Call(func=ast.Name(id=name, ctx=ast.Load()), args=list(args), keywords=[])


class _Elementwise(ast.NodeTransformer):
    """Python's ``a if c else b``, ``and``, ``or``, ``not`` and chained comparisons ask
    one truth value of a whole array (NumPy refuses: 'the truth value of an array ... is
    ambiguous'); per particle they are ``where``, ``logical_and``, ... ."""

    def visit_IfExp(self, node):
        self.generic_visit(node)
        return _call("_where", node.test, node.body, node.orelse)

    def visit_BoolOp(self, node):
        self.generic_visit(node)
        name = "_and" if isinstance(node.op, ast.And) else "_or"
        out = node.values[0]
        for v in node.values[1:]:
            out = _call(name, out, v)
        return out

    def visit_UnaryOp(self, node):
        self.generic_visit(node)
        return _call("_not", node.operand) if isinstance(node.op, ast.Not) else node

    def visit_Compare(self, node):  # 0 < x < 1 is (0 < x) and (x < 1)
        self.generic_visit(node)
        if len(node.ops) == 1:
            return node
        left, out = node.left, None
        for op, right in zip(node.ops, node.comparators):
            c = ast.Compare(left=left, ops=[op], comparators=[right])
            out = c if out is None else _call("_and", out, c)
            left = right
        return out


_ELEMENTWISE = {"_where": np.where, "_and": np.logical_and, "_or": np.logical_or,
                "_not": np.logical_not}


def evaluate(text: str, coords: dict) -> np.ndarray:
    """Evaluate ``text`` with the coordinate arrays ``coords`` ({'x': ..., 'y': ...})."""
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as e:
        raise ExpressionError(f"cannot parse expression {text!r}: {e.msg}") from None
    names = {**FUNCTIONS, **CONSTANTS, **coords}
    for node in ast.walk(tree):
        if not isinstance(node, _NODES):
            raise ExpressionError(f"{type(node).__name__} is not allowed in {text!r}")
        if isinstance(node, ast.Name) and node.id not in names:
            raise ExpressionError(f"unknown name {node.id!r} in {text!r}; allowed: "
                                  f"{', '.join(sorted(names))}")
        if isinstance(node, ast.Call):
            if not (isinstance(node.func, ast.Name) and node.func.id in FUNCTIONS):
                raise ExpressionError(f"only the functions {', '.join(FUNCTIONS)} may be "
                                      f"called in {text!r}")
            want = ARITY.get(node.func.id, 1)
            if len(node.args) != want:
                raise ExpressionError(f"{node.func.id}() takes {want} argument(s), got "
                                      f"{len(node.args)} in {text!r}")
        if isinstance(node, ast.Constant):
            if isinstance(node.value, (str, bytes)) or node.value is None:
                raise ExpressionError(f"{node.value!r} is not a number in {text!r}")
            try:  # float arithmetic: 10**10**10 overflows to an error, not a huge integer
                node.value = float(node.value)
            except (OverflowError, TypeError):
                raise ExpressionError(f"{node.value!r} is not a float in {text!r}") from None
    n = len(next(iter(coords.values())))
    tree = ast.fix_missing_locations(_Elementwise().visit(tree))
    try:
        with np.errstate(all="ignore"):  # inf/nan are reported by the caller
            val = eval(compile(tree, "<scene>", "eval"), {"__builtins__": {}},  # noqa: S307
                       {**names, **_ELEMENTWISE})
    except (ArithmeticError, TypeError, ValueError) as e:
        raise ExpressionError(f"cannot evaluate {text!r}: {e}") from None
    return np.broadcast_to(np.asarray(val, dtype=np.float64), (n,)).copy()

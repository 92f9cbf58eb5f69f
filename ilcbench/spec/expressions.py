"""A restricted evaluator for reference expressions in ``t``: never ``eval``.

Allowed: numbers, the names ``t``, ``pi``, ``e``, the arithmetic operators ``+ - * / ** %``,
unary minus, and calls to the numpy functions in ``FUNCTIONS``. Anything else (attribute
access, subscripts, lambdas, comprehensions, other names) is rejected before evaluation.
"""

from __future__ import annotations

import ast
import operator

import numpy as np

FUNCTIONS = {
    name: getattr(np, name)
    for name in ("sin", "cos", "tan", "arcsin", "arccos", "arctan", "sinh", "cosh", "tanh",
                 "exp", "log", "log10", "sqrt", "abs", "sign", "minimum", "maximum", "heaviside")
} | {"asin": np.arcsin, "acos": np.arccos, "atan": np.arctan, "min": np.minimum,
     "max": np.maximum, "where": np.where, "clip": np.clip}
CONSTANTS = {"pi": np.float64(np.pi), "e": np.float64(np.e)}
BINARY = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
          ast.Div: operator.truediv, ast.Pow: operator.pow, ast.Mod: operator.mod}
COMPARE = {ast.Lt: operator.lt, ast.LtE: operator.le, ast.Gt: operator.gt, ast.GtE: operator.ge}
MAX_LENGTH = 2000
CHUNK = 1 << 13     # samples evaluated at a time: each operation's temporary stays in cache
MAX_DEPTH = 60                      # nesting of operators and calls
ARITY = {"where": 3, "clip": 3}     # the others are numpy ufuncs: their .nin says


class ExpressionError(ValueError):
    pass


def compile_expression(text: str):
    """Parse ``text`` once; return a function of a numpy array ``t``."""
    if not isinstance(text, str):
        text = str(text)
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"expression longer than {MAX_LENGTH} characters")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"cannot parse expression {text[:60]!r}: {exc.msg}") from None
    except (ValueError, RecursionError, MemoryError) as exc:   # 5000-digit literals, nesting
        raise ExpressionError(f"cannot parse expression {text[:60]!r}: "
                              f"{type(exc).__name__}") from None
    _check(tree.body)

    def evaluate(t):
        """The expression at every time in ``t``, CHUNK samples at a time (not one fresh
        array of megabytes per operation)."""
        t = np.asarray(t, dtype=float)
        flat = t.ravel()
        out = np.empty(flat.shape)
        try:
            with np.errstate(all="ignore"):
                for start in range(0, max(flat.size, 1), CHUNK):
                    part = flat[start:start + CHUNK]
                    out[start:start + CHUNK] = np.broadcast_to(
                        np.asarray(_eval(tree.body, part), dtype=float), part.shape)
            return out.reshape(t.shape)
        except (ArithmeticError, ValueError, TypeError) as exc:
            raise ExpressionError(f"cannot evaluate {text[:60]!r}: {exc}") from None

    evaluate.text = text
    return evaluate


def _check(node, depth: int = 0) -> None:  # noqa: C901
    if depth > MAX_DEPTH:
        raise ExpressionError(f"expression nested more than {MAX_DEPTH} levels deep")
    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool) or not isinstance(node.value, int | float):
            raise ExpressionError(f"only numbers are allowed as constants, not "
                                  f"{str(node.value)[:40]!r}")
        if isinstance(node.value, int) and abs(node.value) > 10**300:
            raise ExpressionError("an integer constant of more than 300 digits")
    elif isinstance(node, ast.Name):
        if node.id != "t" and node.id not in CONSTANTS:
            raise ExpressionError(f"unknown name '{node.id}': use t, pi, e or a function "
                                  f"({', '.join(sorted(FUNCTIONS))})")
    elif isinstance(node, ast.BinOp):
        if type(node.op) not in BINARY:
            raise ExpressionError(f"operator {type(node.op).__name__} is not allowed")
        _check(node.left, depth + 1)
        _check(node.right, depth + 1)
    elif isinstance(node, ast.UnaryOp):
        if not isinstance(node.op, ast.USub | ast.UAdd):
            raise ExpressionError(f"operator {type(node.op).__name__} is not allowed")
        _check(node.operand, depth + 1)
    elif isinstance(node, ast.Compare):
        if len(node.ops) != 1 or type(node.ops[0]) not in COMPARE:
            raise ExpressionError("only single comparisons <, <=, >, >= are allowed")
        _check(node.left, depth + 1)
        _check(node.comparators[0], depth + 1)
    elif isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            raise ExpressionError("only calls to " + ", ".join(sorted(FUNCTIONS)) + " are allowed")
        if node.keywords or any(isinstance(a, ast.Starred) for a in node.args):
            raise ExpressionError("keyword and starred arguments are not allowed")
        name = node.func.id
        wanted = ARITY.get(name, getattr(FUNCTIONS[name], "nin", None))
        if wanted is not None and len(node.args) != wanted:
            raise ExpressionError(f"{name}() takes {wanted} argument(s), got {len(node.args)}")
        for arg in node.args:
            _check(arg, depth + 1)
    else:
        raise ExpressionError(f"{type(node).__name__} is not allowed in an expression")


def _eval(node, t):
    if isinstance(node, ast.Constant):
        return np.float64(node.value)       # numpy arithmetic: 1/0 is inf, not an exception
    if isinstance(node, ast.Name):
        return t if node.id == "t" else CONSTANTS[node.id]
    if isinstance(node, ast.BinOp):
        left, right = _eval(node.left, t), _eval(node.right, t)
        if isinstance(node.op, ast.Pow) and np.max(np.abs(right)) > 1e3:
            raise ExpressionError("exponent too large")
        return BINARY[type(node.op)](left, right)
    if isinstance(node, ast.UnaryOp):
        value = _eval(node.operand, t)
        return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, ast.Compare):
        return np.asarray(COMPARE[type(node.ops[0])](_eval(node.left, t),
                                                     _eval(node.comparators[0], t)), float)
    if isinstance(node, ast.Call):
        return FUNCTIONS[node.func.id](*[_eval(a, t) for a in node.args])
    raise ExpressionError(f"{type(node).__name__} is not allowed")  # unreachable after _check

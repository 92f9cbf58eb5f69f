"""Named quantities of a run, and the objectives and constraints ``ilcbench tune`` builds
from them.

A quantity is computed from a run's e_l^max sequence (``max_error`` of metrics.csv) and its
summary; every quantity is minimised:

==========================  ===========================================================
``e0``                      e_0^max, the error of the first trial (Delchev's "initial error")
``e_final``                 the error of the last trial
``e_peak``                  the largest error of any trial
``peak_ratio``              e_peak / e0 (1 when the error never exceeds the first one)
``tail``                    the largest of the last three errors: a run stalled in a
                            2-cycle (see the literal Delchev reading) scores its upper branch
``monotone_violation``      the largest rise e_{l+1} - e_l beyond the monotone tolerance, in
                            units of e0 (0 for a monotone run, as summary.json's ``monotone``)
``iterations_to(TOL)``      the first iteration l with e_l^max <= TOL; a run that never gets
                            there scores trials + log10(e_final / TOL), so that closer is better
==========================  ===========================================================

A constraint is ``monotone`` (``monotone_violation <= 0``) or ``QUANTITY OP VALUE`` with OP
one of ``<=``, ``<``, ``>=``, ``>``; its *violation* is <= 0 exactly when it holds (Optuna's
convention for ``constraints_func``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from ..errors import UsageError

_CALL = re.compile(r"^\s*iterations_to\s*\(\s*([^)]*)\)\s*$")
_TEST = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*(?:\s*\([^)]*\))?)\s*(<=|>=|<|>)\s*(\S+)\s*$")
NAMES = ("e0", "e_final", "e_peak", "peak_ratio", "tail", "monotone_violation",
         "iterations_to(TOL)")


def _e0(e, s):
    return e[0]


def _tail(e, s):
    return float(np.max(e[-3:]))


def _peak_ratio(e, s):
    return float(np.max(e) / e[0]) if e[0] > 0 else math.inf


def _violation(e, s):
    tol = s.get("monotone_tolerance", 1e-6)
    if len(e) < 2 or not e[0] > 0:
        return 0.0
    rises = (e[1:] - e[:-1]) / e[0] - tol
    return float(max(0.0, np.max(rises)))


QUANTITIES = {"e0": _e0, "e_final": lambda e, s: e[-1], "e_peak": lambda e, s: np.max(e),
              "peak_ratio": _peak_ratio, "tail": _tail, "monotone_violation": _violation}


@dataclass(frozen=True)
class Quantity:
    """One named quantity (``text`` as the user wrote it, normalised)."""

    text: str
    tolerance: float | None = None          # for iterations_to(TOL)

    def __call__(self, errors, summary: dict | None = None) -> float:
        e = np.asarray(errors, float)
        if e.size == 0:
            return math.inf
        if not np.all(np.isfinite(e)):
            return math.inf
        if self.tolerance is not None:
            hit = np.nonzero(e <= self.tolerance)[0]
            if hit.size:
                return float(hit[0])
            return float(len(e) + math.log10(max(e[-1], self.tolerance) / self.tolerance))
        return float(QUANTITIES[self.text](e, summary or {}))


def parse_quantity(text: str) -> Quantity:
    text = str(text).strip()
    call = _CALL.match(text)
    if call:
        try:
            tol = float(call.group(1))
        except ValueError:
            tol = math.nan
        if not (math.isfinite(tol) and tol > 0):
            raise UsageError(f"'{text}': iterations_to(TOL) needs a positive number TOL, "
                             f"e.g. iterations_to(1e-6)")
        return Quantity(f"iterations_to({tol:g})", tol)
    if text in QUANTITIES:
        return Quantity(text)
    import difflib

    close = difflib.get_close_matches(text, list(QUANTITIES) + ["iterations_to(1e-6)"], 1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    raise UsageError(f"'{text}': not a quantity of a run{hint}; choose from "
                     f"{', '.join(NAMES)}")


@dataclass(frozen=True)
class Constraint:
    """``quantity op bound``; ``violation`` <= 0 exactly when it holds."""

    quantity: Quantity
    op: str
    bound: float
    text: str

    def violation(self, errors, summary: dict | None = None) -> float:
        value = self.quantity(errors, summary)
        if math.isnan(value):
            return math.inf
        gap = value - self.bound if self.op in ("<=", "<") else self.bound - value
        if self.op in ("<", ">") and gap == 0:
            return math.ulp(self.bound) or 5e-324      # the bound itself fails a strict test
        return float(gap)

    def holds(self, errors, summary: dict | None = None) -> bool:
        return self.violation(errors, summary) <= 0


def parse_constraint(text: str) -> Constraint:
    text = str(text).strip()
    if text == "monotone":
        return Constraint(Quantity("monotone_violation"), "<=", 0.0, "monotone")
    match = _TEST.match(text)
    if not match:
        raise UsageError(f"'{text}': a test is 'monotone' or QUANTITY OP VALUE, e.g. "
                         f"'peak_ratio<=1' or 'e0<=0.061'")
    name, op, value = match.groups()
    try:
        bound = float(value)
    except ValueError:
        raise UsageError(f"'{text}': '{value}' is not a number") from None
    if math.isnan(bound):
        raise UsageError(f"'{text}': the bound is not a number")
    quantity = parse_quantity(name)
    return Constraint(quantity, op, bound, f"{quantity.text}{op}{value}")


def parse_tests(text: str) -> list[Constraint]:
    """``monotone, e_final<=1e-5``: tests separated by commas."""
    tests = [parse_constraint(t) for t in str(text).split(",") if t.strip()]
    if not tests:
        raise UsageError(f"'{text}': no tests")
    return tests


__all__ = ["Constraint", "Quantity", "QUANTITIES", "parse_constraint", "parse_quantity",
           "parse_tests"]

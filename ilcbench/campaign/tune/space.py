"""The search space of a tuning study: one :class:`Param` per tuned key (``KEY=RANGE``:
``a:b`` uniform, ``log(a,b)`` log-uniform, or a list of values ``a,b,c`` / ``linspace(...)``
as in a sweep), and the stages of Delchev's stepwise procedure (``--stage "KEYS: TESTS"``).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

import yaml

from ...errors import UsageError
from ..objectives import Constraint, parse_tests

_LOG = re.compile(r"^\s*log\s*\(\s*([^,]+),\s*([^)]+)\)\s*$")


@dataclass
class Param:
    """One tuned gain: a float range (``a:b``, ``log(a,b)``) or a list of values."""

    key: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: list | None = None

    @property
    def text(self) -> str:
        if self.choices is not None:
            return ",".join(json.dumps(c) for c in self.choices)
        return f"log({self.low:g},{self.high:g})" if self.log else f"{self.low:g}:{self.high:g}"

    def distribution(self):
        from optuna.distributions import CategoricalDistribution, FloatDistribution

        if self.choices is not None:
            return CategoricalDistribution(self.choices)
        return FloatDistribution(self.low, self.high, log=self.log)

    @property
    def start(self):
        """Where the stepwise procedure starts: the low end (Delchev: all gains zero)."""
        return self.choices[0] if self.choices is not None else self.low

    def steps(self) -> list:
        """The stepwise procedure's steps above the start: the listed values, or doubling from
        the low end of the range (from 1 when it is 0; from high/8 when high < 1)."""
        if self.choices is not None:
            return list(self.choices[1:])
        step = self.low if self.low > 0 else (1.0 if self.high >= 1 else self.high / 8)
        out = []
        while step <= self.high * (1 + 1e-12) and len(out) < 64:
            if step > self.low:
                out.append(float(step))
            step *= 2
        return out

    def contains(self, value) -> bool:
        if self.choices is not None:
            return value in self.choices
        return isinstance(value, int | float) and self.low <= value <= self.high


def parse_param(text: str) -> Param:
    from ..sweep import parse_values

    key, sep, rng = str(text).partition("=")
    key, rng = key.strip(), rng.strip()
    if not sep or not key or not rng:
        raise UsageError(f"'{text}': expected KEY=RANGE, e.g. feedback.kp=0:8, "
                         f"law.gains.lv=log(0.1,10) or law.gains.lp=1,2,4,8")
    log = _LOG.match(rng)
    if log or (":" in rng and "," not in rng and "(" not in rng):
        parts = log.groups() if log else rng.split(":")
        try:
            low, high = (float(yaml.safe_load(p)) for p in parts)
        except (TypeError, ValueError, yaml.YAMLError):
            raise UsageError(f"'{text}': the range's ends must be numbers") from None
        if len(parts) != 2 or not (math.isfinite(low) and math.isfinite(high)) or low >= high:
            raise UsageError(f"'{text}': a range a:b needs finite numbers a < b")
        if log and low <= 0:
            raise UsageError(f"'{text}': log(a,b) needs 0 < a < b")
        return Param(key, low, high, bool(log))
    values = parse_values(rng)
    if not all(isinstance(v, int | float | str | bool) for v in values):
        raise UsageError(f"'{text}': a tuned value is a number, a string or true/false; tune "
                         f"a vector gain by its parts or list whole specs in a sweep")
    if len(values) > 1000:
        raise UsageError(f"'{text}': {len(values)} values; a tuned key may have at most 1000")
    if len(set(map(json.dumps, values))) != len(values):
        raise UsageError(f"'{text}': a value is listed twice")
    return Param(key, choices=values)


@dataclass
class Stage:
    keys: list[str]
    tests: list[Constraint]            # the stage is done when a design passes all of them
    within: list[Constraint]           # a gain that never passes keeps its best step among
    text: str                          # the steps meeting these (and every --constraint)


def parse_stage(text: str, space: dict[str, Param]) -> Stage:
    """``KEY,KEY: TEST, TEST [; CONSTRAINT, ...]``."""
    keys_text, sep, rest = str(text).partition(":")
    keys = [k.strip() for k in keys_text.split(",") if k.strip()]
    if not sep or not keys:
        raise UsageError(f"--stage '{text}': expected 'KEY,KEY: TEST, TEST [; CONSTRAINT]', "
                         f"e.g. 'feedback.kp,feedback.kv: e0<=0.061'")
    for k in keys:
        if k not in space:
            raise UsageError(f"--stage '{text}': '{k}' is not a tuned key (tuned: "
                             f"{', '.join(space)})")
    tests_text, _, within_text = rest.partition(";")
    within = parse_tests(within_text) if within_text.strip() else []
    return Stage(keys, parse_tests(tests_text), within, text.strip())



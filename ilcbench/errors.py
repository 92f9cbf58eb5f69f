"""User-facing errors: printed as messages by the CLI, never as tracebacks.

Components (plants, laws, references, feedback) report what is wrong with their part of a
spec as :class:`Invalid` problems located *relative to their section*; ``build`` prefixes the
section and turns them into ``file:line: field: message`` lines. Nobody parses messages back.
"""

from __future__ import annotations

from dataclasses import dataclass


class IlcbenchError(Exception):
    """Base class for errors caused by what the user asked for (exit code 2)."""

    exit_code = 2


class SpecError(IlcbenchError):
    """One or more problems in a spec. Each problem is one line ``file:line: field: message``."""

    partial = None      # (spec, source, failed sections): what validated, for later checks

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


class UsageError(IlcbenchError):
    """A command-line mistake that is not inside a spec (bad directory, bad sweep value...)."""


class EnvironmentFailure(IlcbenchError):
    """The machine refused (full disk, unwritable directory, damaged result file): exit 1."""

    exit_code = 1


@dataclass(frozen=True)
class Problem:
    """One problem: where (a path of keys and indices) and what."""

    loc: tuple
    message: str


class Invalid(Exception):
    """Raised by a component with every problem it found in its own section."""

    def __init__(self, *problems: Problem | tuple):
        self.problems = [p if isinstance(p, Problem) else Problem(tuple(p[0]), p[1])
                         for p in problems]
        super().__init__("; ".join(p.message for p in self.problems))

    @classmethod
    def at(cls, loc, message: str) -> Invalid:
        return cls(Problem(tuple(loc) if isinstance(loc, tuple | list) else (loc,), message))

    def within(self, *prefix) -> list[Problem]:
        return [Problem(tuple(prefix) + p.loc, p.message) for p in self.problems]

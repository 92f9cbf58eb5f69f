"""User-facing errors: printed as messages by the CLI, never as tracebacks."""

from __future__ import annotations


class IlcbenchError(Exception):
    """Base class for errors caused by what the user asked for (exit code 2)."""

    exit_code = 2


class SpecError(IlcbenchError):
    """One or more problems in a spec. Each problem is one line ``file:line: field: message``."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


class UsageError(IlcbenchError):
    """A command-line mistake that is not inside a spec (bad directory, bad sweep value...)."""

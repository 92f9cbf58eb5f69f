"""Per-process memos: what a worker computes once and reuses for every run of a sweep (a
reference table, a convergence condition, a new trials.h5's bytes)."""

from __future__ import annotations


def _nbytes(value) -> int:
    """The bytes of the arrays (or bytes) in ``value``, a tuple of them, or 0."""
    if isinstance(value, tuple | list):
        return sum(_nbytes(v) for v in value)
    if isinstance(value, bytes | bytearray):
        return len(value)
    return int(getattr(value, "nbytes", 0))


class Memo(dict):
    """A dict that keeps at most ``size`` entries and, with ``max_bytes``, at most that many
    bytes of arrays, forgetting the oldest first; a value larger than ``max_bytes`` is not
    kept (a long-lived process that meets many large grids keeps its memory)."""

    def __init__(self, size: int, max_bytes: int | None = None):
        super().__init__()
        self.size, self.max_bytes = size, max_bytes

    def __setitem__(self, key, value) -> None:
        if self.max_bytes is not None and _nbytes(value) > self.max_bytes:
            self.pop(key, None)              # nor an older value under the same key
            return
        super().__setitem__(key, value)      # a replaced entry keeps its place
        while len(self) > self.size or self.max_bytes is not None and \
                _nbytes(list(self.values())) > self.max_bytes:
            del self[next(k for k in self if k != key)]

"""Per-process memos: what a worker computes once and reuses for every run of a sweep (a
reference table, a convergence condition, a new trials.h5's bytes)."""

from __future__ import annotations


class Memo(dict):
    """A dict that keeps at most ``size`` entries, forgetting the oldest first."""

    def __init__(self, size: int):
        super().__init__()
        self.size = size

    def __setitem__(self, key, value) -> None:
        if key not in self and len(self) >= self.size:
            del self[next(iter(self))]
        super().__setitem__(key, value)

"""Memos: per process, what a worker computes once and reuses for every run of a sweep (a
reference table, a convergence condition, a new trials.h5's bytes); on disk, what every
later process can reuse (:func:`on_disk`: a sampled plant's matrices)."""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path


def cache_base() -> Path:
    """ilcbench's cache directory: ``$ILCBENCH_CACHE``, else ``$XDG_CACHE_HOME/ilcbench``
    (``~/.cache/ilcbench``)."""
    return Path(os.environ.get("ILCBENCH_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "ilcbench"))


def write_whole(path, data: bytes) -> bool:
    """``data`` into ``path`` whole or not at all (written beside it, renamed over it: a
    concurrent writer of the same cache entry leaves one whole file); False where the
    directory cannot be written, which for a cache only means computing again."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_bytes(data)
        os.replace(tmp, path)
        return True
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass
        return False


def on_disk(namespace: str, key, compute, sources=()) -> dict:
    """``compute()`` (a dict of float arrays) memoised in ``cache_base()/namespace``, keyed
    by ``key`` (JSON data) and the text of the ``sources`` files that compute it: a later
    process reads the arrays back instead of computing them (and importing what that
    needs). A missing, damaged or unwritable cache file only means computing again."""
    import numpy as np

    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode())
    for source in sources:
        digest.update(Path(source).read_bytes())
    path = cache_base() / namespace / f"{digest.hexdigest()[:24]}.npz"
    try:
        with np.load(path, allow_pickle=False) as stored:
            return {name: stored[name] for name in stored.files}
    except Exception:  # noqa: BLE001 - absent or damaged: computed again, below
        pass
    value = compute()
    arrays = io.BytesIO()
    np.savez(arrays, **value)
    write_whole(path, arrays.getvalue())
    return value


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

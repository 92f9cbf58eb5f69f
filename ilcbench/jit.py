"""How ilcbench compiles: one decorator for kernel functions, one cache directory per source.

Kernel functions (plant dynamics, feedback laws, engine helpers) are inlined into the trial
kernel at numba-IR level (``inline="always"``) and use numpy's error model (no Python
division checks): together about 3x faster per stage than plain ``@njit`` on the 2-link arm.

Inlining has a cost: numba keys a cached ``simulate`` by the *types* of its function
arguments, not by the source of the functions inlined into it, so editing a plant would
leave stale machine code in the cache. The cache therefore lives in a directory named by a
hash of ilcbench's own sources (``~/.cache/ilcbench/numba-<hash>``, or ``$ILCBENCH_CACHE``),
set before numba is imported, and plugin plants run an uncached copy of the kernel.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def _source_hash() -> str:
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parent.rglob("*.py")):
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def configure_cache() -> None:
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    base = os.environ.get("ILCBENCH_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "ilcbench")
    os.environ["NUMBA_CACHE_DIR"] = os.path.join(base, f"numba-{_source_hash()}")


configure_cache()

from numba import njit  # noqa: E402  (after the cache directory is set)

kernel = njit(cache=True, inline="always", error_model="numpy")
"""Decorator for functions the trial kernel calls."""

compiled = njit(cache=True, error_model="numpy")
"""Decorator for compiled entry points called from Python."""

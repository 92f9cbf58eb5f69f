"""How ilcbench compiles: one decorator for kernel functions, one cache directory per source.

Kernel functions (plant dynamics, feedback laws, engine helpers) are inlined into the trial
kernel at numba-IR level (``inline="always"``) and use numpy's error model (no Python
division checks): together about 3x faster per stage than plain ``@njit`` on the 2-link arm.

Inlining has a cost: numba keys a cached ``simulate`` by the *types* of its function
arguments, not by the source of the functions inlined into it, so editing a plant would
leave stale machine code in the cache. The cache therefore lives in a directory named by a
hash of the sources that are compiled (the modules that import this one, and this one), so
that editing ``cli.py`` recompiles nothing: ``~/.cache/ilcbench/numba-<hash>``, or
``$ILCBENCH_CACHE/numba-<hash>``. A plugin's functions (a plant, feedback or law outside
the package) are covered by a hash of their own files instead, in the name of the kernel
they are specialised into (:func:`specialise`): an edited plugin compiles again.

The global state this module sets, on import: ``numba.config.CACHE_DIR``, unless
``NUMBA_CACHE_DIR`` is set in the environment (then numba's own setting wins); it then keeps
the caches of the :data:`KEEP_CACHES` most recently used other versions beside it and removes
older ones (:func:`prune_caches`). And it trims numba's start-up to what loading cached
machine code needs (:mod:`ilcbench.numba_start`: about 0.5 s of every run's start;
``ILCBENCH_NUMBA_PATCHES=0`` leaves numba stock). It changes no environment variable.

The trial kernel is a template specialised per (plant, feedback) pair by :func:`specialise`,
which binds their functions as globals: passing them as arguments would make numba's cache
key depend on their addresses, so a cached kernel would never be found again.

:func:`with_item` and :func:`state_pair` let one kernel keep a small state in an array or
in a tuple: a tuple's size is known to the compiler, so it stays in registers (a discrete
linear plant's one-pass trial in the compiled blocks, 1.7x faster than with arrays).
:func:`borrowed` gives a hot loop views of its arrays that numba does not reference-count
(atomic operations around every inlined call and every call's array arguments: a fifth of
a robot's trial).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from .numba_start import cached_runtime, exact_array_typeof, lazy_registries

PACKAGE = Path(__file__).parent


def kernel_sources(package: Path = PACKAGE) -> list[Path]:
    """The package's files whose code numba compiles: this module and those importing it."""
    marks = ("from ..jit import", "from .jit import", "from ilcbench.jit import")
    return [p for p in sorted(package.rglob("*.py"))
            if p.name == "jit.py" and p.parent == package
            or any(m in p.read_text(encoding="utf-8") for m in marks)]


def source_hash(package: Path = PACKAGE) -> str:
    """A hash of the kernel sources' content (:func:`content_hash`), memoised under the
    package's place and its files' sizes and modification times (what numba's own cache
    trusts of a source file): reading and hashing every file took 20-30 ms of each
    process's start (measured), a stat of each takes 1-4 ms."""
    from .memo import cache_base, write_whole

    stamp = hashlib.sha256(repr([str(package)] + [
        (p.relative_to(package).as_posix(), s.st_size, s.st_mtime_ns)
        for p in sorted(package.rglob("*.py")) for s in (p.stat(),)]).encode()).hexdigest()
    memo = cache_base() / "source-hash"
    try:
        known, value = memo.read_text(encoding="ascii").split()
        if known == stamp:
            return value
    except (OSError, ValueError):
        pass
    value = content_hash(package)
    write_whole(memo, f"{stamp} {value}\n".encode("ascii"))
    return value


def content_hash(package: Path = PACKAGE) -> str:
    """A hash of the kernel sources' names and bytes."""
    digest = hashlib.sha256()
    for path in kernel_sources(package):
        digest.update(path.relative_to(package).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def cache_dir() -> str:
    from .memo import cache_base

    return os.path.join(cache_base(), f"numba-{source_hash()}")


KEEP_CACHES = 6      # compiled caches of other ilcbench versions kept beside this one's


def prune_caches(current: str, keep: int = KEEP_CACHES) -> None:
    """Mark ``current`` as just used (its time) and remove all but the ``keep`` most
    recently used other ``numba-*`` caches beside it: every version of ilcbench (every
    edit of a kernel's source) compiles into a directory of its own, 5-10 MB each, which
    would otherwise pile up for ever. A version whose cache is removed compiles again."""
    import shutil

    try:
        os.makedirs(current, exist_ok=True)
        os.utime(current)
        others = [e for e in os.scandir(os.path.dirname(current)) if e.is_dir() and
                  e.name.startswith("numba-") and e.path != os.path.normpath(current)]
    except OSError:
        return
    if len(others) <= keep:
        return
    others.sort(key=lambda e: e.stat().st_mtime, reverse=True)
    for stale in others[keep:]:
        shutil.rmtree(stale.path, ignore_errors=True)


import types  # noqa: E402

import numba  # noqa: E402
import numba.extending  # noqa: E402
import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

lazy_registries()
cached_runtime()
exact_array_typeof()

if "NUMBA_CACHE_DIR" not in os.environ:
    numba.config.CACHE_DIR = cache_dir()
    prune_caches(numba.config.CACHE_DIR)

kernel = njit(cache=True, inline="always", error_model="numpy")
"""Decorator for leaf functions the trial kernel calls (plant dynamics, helpers)."""

inlined = njit(inline="always", error_model="numpy")
"""Decorator for kernel functions that take other kernel functions as arguments (mechanical
dynamics, feedback laws). Never cached on their own: numba keys such a cache entry by the
argument functions' addresses, so it would miss in every new process and grow the cache."""



def with_item(x, i, v):
    """x with x[i] = v: an array written in place (and returned), a tuple rebuilt, so that
    a kernel is written once for a state in an array (any size) or in a tuple (its size
    known to the compiler: kept in registers)."""
    if isinstance(x, tuple):
        return x[:i] + (v,) + x[i + 1:]
    x[i] = v
    return x


@numba.extending.overload(with_item, inline="always")
def _with_item(x, i, v):
    if isinstance(x, numba.types.Array):
        def write(x, i, v):
            x[i] = v
            return x
        return write
    if isinstance(x, numba.types.UniTuple):
        from numba.cpython.unsafe.tuple import tuple_setitem

        def rebuild(x, i, v):
            return tuple_setitem(x, i, v)
        return rebuild
    return None


def state_pair(x0):
    """(the state, a spare) to start a trial from x0 with :func:`with_item`: for an array a
    copy and an empty array (the two swap each step), for a tuple x0 twice."""
    if isinstance(x0, tuple):
        return x0, x0
    return x0.copy(), np.empty_like(x0)


@numba.extending.overload(state_pair, inline="always")
def _state_pair(x0):
    if isinstance(x0, numba.types.Array):
        return lambda x0: (x0.copy(), np.empty_like(x0))
    if isinstance(x0, numba.types.UniTuple):
        return lambda x0: (x0, x0)
    return None


@numba.extending.intrinsic
def borrowed(typingctx, value):
    """``value`` with its arrays (at any depth of tuples) as views numba does not
    reference-count; anything else as it is. Their owners must outlive the views: the
    caller's arguments do, a kernel's own arrays need :func:`keep_alive`; a view is never
    returned from a kernel (nothing would own its memory).

    Numba keeps an atomic increment/decrement pair around every inlined call that writes
    an array in a loop, and one per array argument of every call: in a robot's trial a
    fifth of its time, in a compiled block of a small plant's iterations a sixth (measured
    with perf: NRT_incref and NRT_decref; a Delchev trial 1.49 ms, borrowed 1.20, the same
    bits)."""
    from numba.core import cgutils

    def array_view(context, builder, ty, val):
        cls = context.make_array(ty)
        src, out = cls(context, builder, value=val), cls(context, builder)
        for field in ("data", "shape", "strides", "itemsize", "nitems"):
            setattr(out, field, getattr(src, field))
        out.meminfo = cgutils.get_null_value(out.meminfo.type)
        out.parent = cgutils.get_null_value(out.parent.type)
        return out._getvalue()

    def view(context, builder, ty, val):
        if isinstance(ty, numba.types.Array):
            return array_view(context, builder, ty, val)
        if isinstance(ty, numba.types.BaseTuple):
            items = [view(context, builder, t, builder.extract_value(val, i))
                     for i, t in enumerate(ty)]
            return context.make_tuple(builder, ty, items)
        if context.enable_nrt:       # returned as a new reference, as numba expects
            context.nrt.incref(builder, ty, val)
        return val

    def has_array(ty):
        return isinstance(ty, numba.types.Array) or \
            isinstance(ty, numba.types.BaseTuple) and any(has_array(t) for t in ty)

    if not has_array(value):
        return None
    return value(value), lambda context, builder, sig, args: view(context, builder, value,
                                                                  args[0])


@numba.extending.intrinsic
def keep_alive(typingctx, owner):
    """A use of ``owner`` that does nothing: numba frees a variable after its last use, so
    this keeps the owner of :func:`borrowed` views alive up to here."""
    return numba.types.none(owner), lambda context, builder, sig, args: \
        context.get_dummy_value()


_SPECIALISED: dict = {}


def specialise(template, **functions):
    """Compile ``template`` with ``functions`` bound as its *globals*, not its arguments.

    A compiled function that receives jitted functions as arguments cannot be cached across
    processes (the cache key holds their addresses). Binding them as globals of a copy of the
    template, under a name unique to the combination, gives a cache entry of its own per
    combination that a new process finds again. An ``int`` bound so is a compile-time
    constant (numba freezes globals): a loop over it has a trip count the compiler knows.
    The name holds a hash of a plugin function's files (:func:`source_stamp`), so an edited
    plugin is a new name (compiled again), not its old machine code; a function defined
    without a file (in ``__main__``, a notebook) is compiled each process, uncached.
    """
    key = (template,) + tuple(sorted(
        (k, v if isinstance(v, int) else id(v)) for k, v in functions.items()))
    if key not in _SPECIALISED:
        labels, stamps = [], []
        for k, v in sorted(functions.items()):
            if isinstance(v, int):
                labels.append(f"{k}={v}")
                continue
            stamp = source_stamp(v.py_func)
            stamps.append(stamp)
            labels.append(f"{k}={v.py_func.__module__}.{v.py_func.__qualname__}{stamp or ''}")
        digest = hashlib.sha256("|".join(labels).encode()).hexdigest()[:12]
        name = f"{template.__name__}__{digest}"
        env = dict(template.__globals__)
        env.update(functions)
        fn = types.FunctionType(template.__code__, env, name, template.__defaults__,
                                template.__closure__)
        fn.__qualname__ = name
        fn.__module__ = template.__module__
        fn.__doc__ = template.__doc__
        _SPECIALISED[key] = njit(cache=None not in stamps, error_model="numpy")(fn)
    return _SPECIALISED[key]


def source_stamp(fn) -> str | None:
    """What of ``fn``'s source a cached kernel's name must hold: "" for ilcbench's own
    functions (the cache directory's name hashes their files); for a plugin's, ``@`` and a
    hash of its module's file and of the files of the compiled functions that module
    imports (a plugin's helpers); None where a file is missing (nothing to hash: never
    cached)."""
    import sys

    name = fn.__module__ or ""
    if name.partition(".")[0] == __name__.partition(".")[0]:
        return ""
    module = sys.modules.get(name)
    files = {getattr(module, "__file__", None)}
    for value in vars(module).values() if module is not None else ():
        inner = getattr(value, "py_func", None)
        if isinstance(value, numba.core.dispatcher.Dispatcher) and inner is not None:
            owner = inner.__module__ or ""
            if owner.partition(".")[0] != __name__.partition(".")[0]:
                files.add(getattr(sys.modules.get(owner), "__file__", None))
    digest = hashlib.sha256()
    for path in sorted(files, key=str):
        try:
            digest.update(Path(path).read_bytes())
        except (OSError, TypeError):        # no file, or unreadable
            return None
    return "@" + digest.hexdigest()[:12]


def call(dispatcher, *args):
    """Call a compiled function; its first call (numba compiles it, or loads it from the
    cache) waits for Ctrl-C and SIGTERM: llvmlite runs ctypes callbacks then, and a
    KeyboardInterrupt raised inside one is swallowed ("Exception ignored"), so the interrupt
    would be lost."""
    if dispatcher.overloads:        # (``signatures`` builds a list: 2 us a call)
        return dispatcher(*args)
    from .interrupts import deferred_signals

    with deferred_signals():
        return dispatcher(*args)

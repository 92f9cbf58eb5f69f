"""numba's start-up, trimmed to what loading cached machine code needs.

A run loads its trial kernel from numba's cache; everything numba does on the way that the
loaded code does not need is start-up time of every run and every sweep worker. Each
function here changes one piece of numba's (or scipy's) start-up, checks the internals it
relies on first and leaves numba alone where they are not as expected; :mod:`ilcbench.jit`
applies them all on import. Nothing here changes what is compiled, so this module is not
one of the kernel sources whose hash names the compile cache (editing it recompiles
nothing).

- :func:`lazy_registries`: a cache load without numba's registries of implementations
  (0.3-0.5 s) and without importing the modules its environments came from (numba's
  array implementations, 60-80 ms, where a cached kernel allocates).
- :func:`cached_runtime`: numba's runtime (NRT) read back as machine code instead of
  compiled by LLVM in every process (50-55 ms of CPU compiled, 31-36 read back).
- :func:`exact_array_typeof`: the first call's typing of a plain ndarray without
  importing numpy.ma (23-27 ms of a run's imports).

(``blas_alone``, which loaded scipy's BLAS and LAPACK modules ahead of numba to spare it
scipy.linalg's Python API, is gone: with the registries loaded lazily a warm run never
reaches scipy's BLAS, so it only cost, 5-17 ms and scipy's OpenBLAS threads spinning.)

``ILCBENCH_NUMBA_PATCHES=0`` (or ``off``, ``no``, ``false``) in the environment applies
none of them: numba runs stock, everything works as before, a run only starts slower. A
comma-separated list of their names applies only those (to measure one, or to find one
that a new numba breaks). :data:`APPLIED` names those this process applied. pyproject.toml
bounds numba and llvmlite above at the newest versions these were tested on.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import sys

ENV = "ILCBENCH_NUMBA_PATCHES"
PATCHES: list[str] = []
"""The patches' names, in the order :mod:`ilcbench.jit` applies them."""
APPLIED: list[str] = []
"""The patches this process applied (one whose internals of numba were not as expected,
or that :data:`ENV` opts out of, is not)."""


def wanted(name: str, environ=None) -> bool:
    """Whether :data:`ENV` lets patch ``name`` apply: unset, empty or 1, all do; 0, off,
    no or false, none; a comma-separated list of names, those named."""
    value = (os.environ if environ is None else environ).get(ENV, "").strip().lower()
    if value in ("", "1", "on", "yes", "true"):
        return True
    if value in ("0", "off", "no", "false"):
        return False
    return name in {v.strip() for v in value.split(",")}


def _patch(change):
    """The patch ``change`` (True where it changed numba) applied unless :data:`ENV` opts
    out of it, and recorded in :data:`APPLIED`."""
    name = change.__name__
    PATCHES.append(name)

    @functools.wraps(change)
    def apply() -> None:
        if wanted(name) and change() and name not in APPLIED:
            APPLIED.append(name)
    return apply


@_patch
def lazy_registries() -> bool:
    """Load cached machine code without numba's registries of implementations.

    Before a cache load numba refreshes its typing and target contexts: it imports every
    implementation it has (arrays, linalg, random, typed containers: 0.3 s of a 0.5 s first
    call, measured) although machine code read back from the cache needs none of them,
    only the runtime (NRT). Compiling refreshes them anyway (``CompilerBase`` does, and a
    lowering that misses), so the cache load here initialises the runtime alone and a
    later compilation finds everything as before. Each function in the machine code has an
    environment (the globals and constants object-mode code reads), rebuilt on loading by
    importing the module it was compiled in: numba's array implementations (np.empty),
    60-90 ms, measured. Nopython code reads an environment's constants only, so one
    without constants is rebuilt without its module. A numba without these internals is
    left alone.
    """
    from numba.core import caching, environment
    from numba.core.runtime import nrt

    cache = caching.Cache
    if getattr(cache.load_overload, "lazy", False) or not all(
            hasattr(cache, a) for a in ("_load_overload", "_guard_against_spurious_io_errors")) \
            or not all(hasattr(environment, a) for a in ("_rebuild_env", "lookup_environment")):
        return False

    def load_overload(self, sig, target_context):
        nrt.rtsys.initialize(target_context)
        with self._guard_against_spurious_io_errors():
            return self._load_overload(sig, target_context)

    rebuild = environment._rebuild_env

    def rebuild_env(modname, consts, env_name):
        if consts or modname in sys.modules or environment.lookup_environment(env_name):
            return rebuild(modname, consts, env_name)
        env = environment.Environment({"__name__": modname})
        env.env_name = env_name
        environment.Environment._memo[env_name] = env
        return env

    load_overload.lazy = True
    cache.load_overload, environment._rebuild_env = load_overload, rebuild_env
    return True




RUNTIME_FILE: str | None = None
"""The file this process read numba's runtime back from (None: compiled, or not yet
needed)."""


@_patch
def cached_runtime() -> bool:
    """Read numba's runtime back as machine code instead of compiling it in every process.

    Before the first kernel runs, numba compiles its runtime (NRT: reference counts,
    allocation; a small LLVM module) with LLVM: 40-60 ms of every process's start
    (measured), always the same code. The first process keeps it beside the compiled
    kernels (``numba.config.CACHE_DIR``) as numba keeps a kernel: object code, with the
    module's bitcode for linking into later compilations. The file is named by numba's and
    llvmlite's versions, the target machine (CPU and features) and the module's text
    (which holds numba's debug options), and it starts with a hash of the rest: a missing,
    damaged or unreadable file only means compiling, as numba does, and writing it again.
    """
    from numba.core import codegen, config
    from numba.core.runtime import nrtdynmod

    if getattr(nrtdynmod.compile_nrt_functions, "cached", False) or \
            not hasattr(nrtdynmod, "create_nrt_module") or \
            not all(hasattr(codegen.CPUCodeLibrary, a) for a in (
                "enable_object_caching", "serialize_using_object_code")):
        return False

    def compile_nrt_functions(ctx):
        global RUNTIME_FILE
        module, library = nrtdynmod.create_nrt_module(ctx)
        generator = ctx.codegen()
        path = _runtime_path(config.CACHE_DIR, generator, module)
        state = _read_checked(path)
        if state is not None:
            try:
                loaded = generator.unserialize_library(pickle.loads(state))
                RUNTIME_FILE = path
                return loaded
            except Exception:  # noqa: BLE001 - not what was written: compiled below
                pass
        library.enable_object_caching()
        library.add_ir_module(module)
        library.finalize()
        if path is not None:
            _write_checked(path, pickle.dumps(library.serialize_using_object_code()))
        return library

    compile_nrt_functions.cached = True
    nrtdynmod.compile_nrt_functions = compile_nrt_functions
    return True


def _runtime_path(directory, generator, module) -> str | None:
    import llvmlite
    import numba

    if not directory:
        return None
    key = repr((numba.__version__, llvmlite.__version__, generator.magic_tuple(), str(module)))
    return os.path.join(directory, f"runtime-{hashlib.sha256(key.encode()).hexdigest()[:16]}"
                                   ".nrt")


def _read_checked(path) -> bytes | None:
    """A file's content after its leading SHA-256 hash, if the hash matches."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except (OSError, TypeError):
        return None
    digest, content = data[:32], data[32:]
    return content if hashlib.sha256(content).digest() == digest else None


def _write_checked(path, content: bytes) -> None:
    """``content`` behind its SHA-256 hash, whole or not at all."""
    from .memo import write_whole

    write_whole(path, hashlib.sha256(content).digest() + content)


@_patch
def exact_array_typeof() -> bool:
    """Type a plain ndarray at a compiled function's first call without importing numpy.ma.

    numba's typing of an array argument first asks whether it is a masked array, and
    ``np.ma`` imports numpy.ma: 20 ms of a process's first call (measured), for arrays that
    are exactly ``np.ndarray``. Those are typed here as numba types them (dtype, dimensions,
    layout, read-only); anything else, a subclass or a dtype numba refuses, by numba as
    before.
    """
    import numpy as np
    from numba.core import types
    from numba.core.typing import typeof as typing
    from numba.np import numpy_support

    numba_typeof = typing.typeof_impl.dispatch(np.ndarray)
    if getattr(numba_typeof, "exact", False) or numba_typeof.__module__ != typing.__name__ \
            or not all(hasattr(numpy_support, f) for f in ("from_dtype", "map_layout")):
        return False

    def typeof_array(val, c):
        if type(val) is not np.ndarray:
            return numba_typeof(val, c)
        try:
            dtype = numpy_support.from_dtype(val.dtype)
        except Exception:  # noqa: BLE001 - numba's own error for it
            return numba_typeof(val, c)
        return types.Array(dtype, val.ndim, numpy_support.map_layout(val),
                           readonly=not val.flags.writeable)

    typeof_array.exact = True
    typing.typeof_impl.register(np.ndarray)(typeof_array)
    return True

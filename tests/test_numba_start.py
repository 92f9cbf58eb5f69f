"""ilcbench.numba_start: numba's start-up trimmed, and everything still works: numba's BLAS
and LAPACK, a cached kernel loaded without numba's registries, its runtime read
back from the cache (and compiled again where the file is damaged), a plain array typed
without numpy.ma; with ILCBENCH_NUMBA_PATCHES=0 none of it, numba stock, the same numbers.

``make test`` runs this file again with the patches off (and tests/test_engine.py): the
tests of a patch skip there, the others run against stock numba."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from ilcbench import numba_start


def _env(**extra):
    return {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"} | extra


def patch(*names):
    """A test of these patches: skipped where the environment turns them off."""
    return pytest.mark.skipif(not all(numba_start.wanted(n) for n in names),
                              reason=f"{numba_start.ENV} turns {', '.join(names)} off")


@patch("lazy_registries")
def test_numba_finds_its_blas_and_lapack():
    """A compiled matrix product and solve work (numba's BLAS and LAPACK, which it finds
    in scipy, with its registries loaded lazily), and scipy.linalg works beside them."""
    code = ("import sys\nimport numpy as np\nimport ilcbench.jit\nfrom numba import njit\n"
            "f = njit(lambda a, b: (a @ b, np.linalg.solve(a, b)))\n"
            "p, s = f(2 * np.eye(3), np.ones((3, 3)))\n"
            "print(p[0, 0], s[0, 0])\n"
            "import scipy.linalg\nfrom scipy.linalg import cython_blas\n"
            "print(scipy.linalg.solve(2 * np.eye(2), np.ones(2))[0], cython_blas is "
            "sys.modules['scipy.linalg.cython_blas'])")
    env = _env()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, cwd=ROOT)
    assert out.stdout.split("\n")[:2] == ["2.0 0.5", "0.5 True"], out.stderr


@patch("lazy_registries", "exact_array_typeof")
def test_a_cached_kernel_loads_without_numba_registries_and_compiling_still_works():
    """lazy_registries: loading cached machine code (here ``error_stats`` and
    ``apply_sos``, cached by the first process) imports none of numba's implementation
    registries, nor the array implementations where np.empty was compiled, nor numpy.ma
    (exact_array_typeof), and gives the same numbers; a compilation afterwards in the same
    process (arrays, linalg, a typed dict: each needs the registries) finds them all."""
    code = ("import sys\nimport numpy as np\nfrom ilcbench.simulation.engine import "
            "error_stats\nfrom ilcbench.laws.filters import apply_sos\nout = np.empty(4)\n"
            "error_stats(np.array([[3.0], [-4.0]]), np.zeros(1, dtype=np.int64), out)\n"
            "x = np.arange(6.0).reshape(3, 2)\ndef same():\n    y = np.empty_like(x)\n"
            "    apply_sos(x, np.array([[1.0, 0, 0, 1, 0, 0]]), np.zeros((1, 2)), True, 0, 1, "
            "False, y)\n    return (y == x).all()\n"
            "print(out.tolist(), same(), sorted(m for m in ('numba.np.linalg', "
            "'numba.np.npyimpl', 'numba.typed.typeddict', 'numba.np.random.generator_methods', "
            "'numba.np.arrayobj', 'numpy.ma') if m in sys.modules))\n"
            "if sys.argv[1:] != ['compile']:\n    raise SystemExit\n"
            "from numba import njit, typed\n"
            "@njit\ndef f(a):\n    d = typed.Dict()\n    d[1] = np.linalg.solve(a, np.ones(2))"
            "[0]\n    return d[1] + np.sum(np.cos(a))\n"
            "print(f(2 * np.eye(2)), bool(error_stats.stats.cache_hits), same())")
    for then in ("", "compile"):     # the first may compile into the cache; the second
        out = subprocess.run([sys.executable, "-c", code, then], capture_output=True,
                             text=True, cwd=ROOT)     # loads it, then compiles something else
    lines = out.stdout.split("\n")
    assert lines[0] == "[4.0, 3.5355339059327378, 4.0, 3.5355339059327378] True []", \
        out.stderr
    value, hit, same = lines[1].split()
    assert abs(float(value) - (2.5 + 2 * math.cos(2.0))) < 1e-12 and hit == same == "True", \
        out.stderr
    from numba.core import caching

    import ilcbench.jit  # noqa: F401 - applies them
    from ilcbench import numba_start

    assert caching.Cache.load_overload.lazy       # applied once, on import
    numba_start.lazy_registries()
    assert caching.Cache.load_overload.lazy


RUNTIME_CODE = """
import numpy as np
import ilcbench.jit
from ilcbench import numba_start
from numba import njit
total = njit(lambda n: np.ones(n).sum())(3)      # allocates and frees: the runtime's work
twice = njit(lambda n: np.arange(n) * 2.0)(3)    # an array the runtime hands to Python
print(total, twice.tolist(), numba_start.RUNTIME_FILE is not None)
"""


@patch("cached_runtime")
def test_numbas_runtime_is_read_back_from_the_cache_and_compiled_where_damaged(tmp_path):
    """cached_runtime: the first process compiles numba's runtime and keeps it; the next
    reads it back and compiles (and runs) array code with it; a damaged file is noticed,
    compiled again and rewritten whole."""
    env = _env(ILCBENCH_CACHE=str(tmp_path))

    def run():
        out = subprocess.run([sys.executable, "-c", RUNTIME_CODE], capture_output=True,
                             text=True, env=env, cwd=ROOT)
        return out.stdout.strip() or out.stderr
    assert run() == "3.0 [0.0, 2.0, 4.0] False"           # compiled, and kept
    (kept,) = tmp_path.glob("numba-*/runtime-*.nrt")
    assert run() == "3.0 [0.0, 2.0, 4.0] True"            # read back
    good = kept.read_bytes()
    for damaged in (good[:-1] + bytes([good[-1] ^ 1]), good[:40], b""):
        kept.write_bytes(damaged)
        assert run() == "3.0 [0.0, 2.0, 4.0] False"       # noticed: compiled again
        assert kept.read_bytes() == good                   # and written whole
    assert run() == "3.0 [0.0, 2.0, 4.0] True"


@patch("exact_array_typeof")
def test_a_plain_array_is_typed_as_numba_types_it():
    """exact_array_typeof: every kind of plain ndarray gets numba's own type; a masked
    array, a subclass and a dtype numba refuses go to numba as before."""
    from numba.core import errors
    from numba.core.typing import typeof as typing

    import ilcbench.jit  # noqa: F401 - applies it

    assert getattr(typing.typeof_impl.dispatch(np.ndarray), "exact", False)
    context = typing._TypeofContext(typing.Purpose.argument)
    readonly = np.zeros(3)
    readonly.flags.writeable = False
    arrays = [np.zeros(3), np.zeros((2, 3), order="F"), np.zeros((4, 4))[:, ::2],
              np.zeros(()), np.arange(3, dtype=np.int32), np.zeros(2, complex),
              np.zeros(2, bool), readonly, np.zeros(2, "M8[s]"), np.array([object()]),
              np.zeros(3, dtype=[("a", "f8"), ("b", "i4")]), np.zeros((2, 3))[::-1]]
    for a in arrays:
        assert typing.typeof(a) == typing._typeof_ndarray(a, context), a

    class Sub(np.ndarray):
        pass
    sub = np.zeros(3).view(Sub)
    assert typing.typeof(sub) == typing._typeof_ndarray(sub, context)
    with pytest.raises(errors.NumbaTypeError, match="MaskedArray"):
        typing.typeof(np.ma.masked_array([1.0, 2.0]))
    with pytest.raises(errors.NumbaValueError, match="dtype"):
        typing.typeof(np.zeros(2, "V8"))


STOCK_CODE = """
import gc
import sys
import numpy as np
import ilcbench
res = ilcbench.simulate("configs/linear_discrete.yaml", ["iterations=5"], keep=False)
from numba.core import caching
from numba.core.dispatcher import Dispatcher
from numba.core.runtime import nrtdynmod
from numba.core.typing import typeof
from ilcbench import numba_start
ran = any(d.overloads for d in gc.get_objects() if isinstance(d, Dispatcher))
patched = [getattr(caching.Cache.load_overload, "lazy", False),
           getattr(nrtdynmod.compile_nrt_functions, "cached", False),
           getattr(typeof.typeof_impl.dispatch(np.ndarray), "exact", False),
           numba_start.RUNTIME_FILE is not None]
print(res.max_errors.tolist(), ran, numba_start.APPLIED, patched)
"""


def test_with_the_patches_off_numba_runs_stock_and_the_numbers_are_the_same():
    """ILCBENCH_NUMBA_PATCHES=0: a fresh process imports ilcbench and runs a compiled
    experiment with none of the patches applied (numba's own functions in place, no
    runtime read back) and gets the numbers a patched process gets."""
    def run(value):
        out = subprocess.run([sys.executable, "-c", STOCK_CODE], capture_output=True,
                             text=True, env=_env(ILCBENCH_NUMBA_PATCHES=value), cwd=ROOT)
        assert out.returncode == 0, out.stderr
        return out.stdout.strip()

    stock, patched = run("0"), run("1")
    errors = stock.split("]")[0] + "]"
    assert stock == f"{errors} True [] [False, False, False, False]"
    assert patched == (f"{errors} True ['lazy_registries', 'cached_runtime', "
                       "'exact_array_typeof'] [True, True, True, True]")


def test_this_process_applied_what_the_environment_asks():
    """The process running the tests: every patch its environment allows, or none (make
    test's run with the patches off)."""
    import ilcbench.jit  # noqa: F401 - applies them

    assert numba_start.APPLIED == [p for p in numba_start.PATCHES if numba_start.wanted(p)]


def test_the_environment_variable_reads_as_documented():
    def wanted(value):
        return [p for p in numba_start.PATCHES if numba_start.wanted(p, {numba_start.ENV:
                                                                       value})]
    assert numba_start.PATCHES == ["lazy_registries", "cached_runtime", "exact_array_typeof"]
    for on in ("", "1", "on", "yes", "true", " TRUE "):
        assert wanted(on) == numba_start.PATCHES
    for off in ("0", "off", "no", "false", "Off"):
        assert wanted(off) == []
    assert wanted("exact_array_typeof, lazy_registries") == ["lazy_registries",
                                                             "exact_array_typeof"]
    assert numba_start.wanted("cached_runtime", {}) is True

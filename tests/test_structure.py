"""The shape of the code: no import cycles, the compile cache keyed by the kernel sources
only, no global state changed on import, ``--help`` instant."""

from __future__ import annotations

import ast
import math
import os
import subprocess
import sys
from pathlib import Path

from conftest import ROOT

PACKAGE = ROOT / "ilcbench"


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Every import between ilcbench's modules, at module level or inside functions."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")
               if "data" not in p.relative_to(PACKAGE).parts}
    graph = {m: set() for m in modules}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")
                    anchor = anchor[: len(anchor) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                           for a in node.names]
            for target in targets:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    graph[name].add(target)
    return graph


def find_cycle(graph):
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_no_import_cycles():
    graph = import_graph()
    assert "ilcbench.spec.load" in graph
    assert "ilcbench.plants.base" in graph["ilcbench.plants.scara"]
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))


def test_the_cycle_finder_finds_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_compile_cache_is_keyed_by_the_kernel_sources_only():
    from ilcbench import jit

    names = {p.relative_to(PACKAGE).as_posix() for p in jit.kernel_sources()}
    assert {"simulation/engine.py", "jit.py", "feedback.py", "plants/scara.py", "plants/base.py",
            "laws/model_based.py", "laws/base.py"} <= names
    assert not names & {"cli.py", "api.py", "spec/load.py", "figures/report.py",
                        "campaign/sweep.py", "figures/plots.py"}


def test_importing_changes_no_environment_variable():
    code = ("import os, json; before = dict(os.environ); import ilcbench.api, ilcbench.jit, "
            "ilcbench.spec.load; print(json.dumps(dict(os.environ) == before))")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.stdout.strip() == "true", out.stderr


def test_help_does_not_import_heavy_libraries():
    code = ("import sys\nfrom ilcbench import cli\nsys.argv=['ilcbench','--help']\n"
            "try:\n    cli.main()\nexcept SystemExit:\n    pass\n"
            "print('HEAVY', [m for m in ('numba','scipy','h5py','matplotlib','numpy','pandas')"
            " if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert "HEAVY []" in out.stdout, out.stdout + out.stderr
    assert "ilcbench run configs/wang_anticipatory.yaml" in out.stdout


def test_numba_finds_its_blas_without_importing_scipy_linalg():
    """ilcbench.jit.blas_alone: a compiled matrix product and solve work (numba's BLAS and
    LAPACK) with scipy.linalg's Python API not imported, and importing it later works."""
    code = ("import sys\nimport numpy as np\nimport ilcbench.jit\nfrom numba import njit\n"
            "f = njit(lambda a, b: (a @ b, np.linalg.solve(a, b)))\n"
            "p, s = f(2 * np.eye(3), np.ones((3, 3)))\n"
            "print('scipy.linalg' in sys.modules, p[0, 0], s[0, 0])\n"
            "import scipy.linalg\nfrom scipy.linalg import cython_blas\n"
            "print(scipy.linalg.solve(2 * np.eye(2), np.ones(2))[0], cython_blas is "
            "sys.modules['scipy.linalg.cython_blas'])")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, cwd=ROOT)
    assert out.stdout.split("\n")[:2] == ["False 2.0 0.5", "0.5 True"], out.stderr


def test_a_cached_kernel_loads_without_numba_registries_and_compiling_still_works():
    """ilcbench.jit.lazy_registries: loading cached machine code (here ``error_stats`` and
    ``apply_sos``, cached by the first process) imports none of numba's implementation
    registries, nor the array implementations where np.empty was compiled, and gives the
    same numbers; a compilation afterwards in the same process (arrays, linalg,
    a typed dict: each needs the registries) finds them all."""
    code = ("import sys\nimport numpy as np\nfrom ilcbench.simulation.engine import "
            "error_stats\nfrom ilcbench.laws.filters import apply_sos\nout = np.empty(4)\n"
            "error_stats(np.array([[3.0], [-4.0]]), np.zeros(1, dtype=np.int64), out)\n"
            "x = np.arange(6.0).reshape(3, 2)\ndef same():\n    y = np.empty_like(x)\n"
            "    apply_sos(x, np.array([[1.0, 0, 0, 1, 0, 0]]), np.zeros((1, 2)), True, 0, 1, "
            "False, y)\n    return (y == x).all()\n"
            "print(out.tolist(), same(), sorted(m for m in ('numba.np.linalg', "
            "'numba.np.npyimpl', 'numba.typed.typeddict', 'numba.np.random.generator_methods', "
            "'numba.np.arrayobj') if m in sys.modules))\n"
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

    import ilcbench.jit

    assert caching.Cache.load_overload.lazy       # applied once, on import
    ilcbench.jit.lazy_registries()
    assert caching.Cache.load_overload.lazy


def test_a_plugin_kernel_is_cached_under_its_files_and_an_edit_compiles_again(tmp_path):
    """ilcbench.jit.source_stamp: a kernel specialised with a plugin's function is cached
    (a new process loads it) under a hash of the plugin's file and of the files of the
    compiled helpers it imports; editing either compiles again, with the new code."""
    helper = tmp_path / "stamp_helper.py"
    helper.write_text("from ilcbench.jit import kernel\n@kernel\ndef scale(x):\n"
                      "    return 2.0 * x\n")
    plugin = tmp_path / "stamp_plugin.py"
    plugin.write_text("from ilcbench.jit import kernel\nfrom stamp_helper import scale\n"
                      "K = 1.0\n@kernel\ndef inertia(x, p):\n    return (K * scale(p[0]),)\n")
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import numpy as np, stamp_plugin; "
            "from ilcbench.jit import specialise; from ilcbench.plants.base import inertia_rows; "
            "f = specialise(inertia_rows, inertia=stamp_plugin.inertia); out = np.empty((1, 1)); "
            "f(np.zeros((1, 2)), np.array([3.0]), out); "
            "print(out[0, 0], bool(f.stats.cache_hits))")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"} | {
        "ILCBENCH_CACHE": str(tmp_path / "cache")}

    def value_and_hit():
        out = subprocess.run([sys.executable, "-c", code, tmp_path], capture_output=True,
                             text=True, env=env, cwd=ROOT)
        return out.stdout.split() or out.stderr
    assert value_and_hit() == ["6.0", "False"]        # compiled, into the cache
    assert value_and_hit() == ["6.0", "True"]         # a new process loads it
    plugin.write_text(plugin.read_text().replace("K = 1.0", "K = 10.0"))
    assert value_and_hit() == ["60.0", "False"]       # the plugin edited: compiled again
    helper.write_text(helper.read_text().replace("2.0 * x", "3.0 * x"))
    assert value_and_hit() == ["90.0", "False"]       # its helper edited: compiled again
    assert value_and_hit() == ["90.0", "True"]


def test_a_function_without_a_file_is_never_cached():
    import types

    import numpy as np

    from ilcbench import jit
    from ilcbench.plants.base import inertia_rows

    namespace: dict = {}
    exec("def inertia(x, p):\n    return (p[0],)\n", namespace)     # no module at all
    assert jit.source_stamp(namespace["inertia"]) is None
    module = types.ModuleType("made_in_a_notebook")                 # a module, no file
    exec("def inertia(x, p):\n    return (p[0],)\n", module.__dict__)
    sys.modules[module.__name__] = module
    try:
        assert jit.source_stamp(module.inertia) is None
        f = jit.specialise(inertia_rows, inertia=jit.inlined(module.inertia))
        assert type(f._cache).__name__ == "NullCache"           # numba's "no cache"
        out = np.empty((1, 1))
        f(np.zeros((1, 2)), np.array([4.0]), out)
        assert out[0, 0] == 4.0
    finally:
        del sys.modules[module.__name__]
    assert jit.source_stamp(inertia_rows) == ""                     # ilcbench's own


def test_the_registries_name_what_their_modules_register():
    """``LAWS.ship`` and ``PLANTS.ship`` (kinds known before their modules are imported) list
    exactly what each module registers; a run of one plant and law imports only theirs."""
    code = ("import sys\nfrom ilcbench.runner import prepare\n"
            "prepare('configs/delchev_pdp.yaml')\n"
            "print(sorted(m for m in sys.modules if m.startswith(('ilcbench.laws.', "
            "'ilcbench.plants.'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT)
    assert out.stdout.split("\n")[0] == str(["ilcbench.laws.base", "ilcbench.laws.filters",
                                              "ilcbench.laws.model_based",
                                              "ilcbench.plants.base",
                                              "ilcbench.plants.scara"]), out.stderr
    import importlib
    import pkgutil

    import ilcbench.laws
    import ilcbench.plants

    for package in (ilcbench.laws, ilcbench.plants):
        registry = package.LAWS if package is ilcbench.laws else package.PLANTS
        for info in pkgutil.iter_modules(package.__path__):
            importlib.import_module(f"{package.__name__}.{info.name}")
        registered = {name: registry.get(name).__module__ for name in registry._items}
        assert registered == registry._shipped
        assert list(registry) == sorted(registered)


COMPLEXITY_OFFENDERS = {"campaign/sweep.py": 1, "simulation/engine.py": 1,
                        "simulation/experiment.py": 1, "spec/expressions.py": 1}


def test_the_complexity_gate_only_shrinks():
    """ruff's C901 (max-complexity 15, pyproject.toml) is waived only where it was waived when
    the gate came in: a new `# noqa: C901` fails here (split the function instead)."""
    found = {}
    for path in PACKAGE.rglob("*.py"):
        count = path.read_text().count("# noqa: C901")
        if count:
            found[path.relative_to(PACKAGE).as_posix()] = count
    assert all(found.get(k, 0) <= n for k, n in COMPLEXITY_OFFENDERS.items())
    assert set(found) <= set(COMPLEXITY_OFFENDERS), found


def test_old_compiled_caches_are_pruned_and_the_current_one_kept(tmp_path):
    """ilcbench.jit.prune_caches: the current cache marked as just used, the most recently
    used others kept, older ones removed, nothing else touched."""
    from ilcbench.jit import prune_caches

    for i in range(10):
        old = tmp_path / f"numba-{i:012x}"
        (old / "sub").mkdir(parents=True)
        (old / "sub" / "index.nbi").write_bytes(b"x")
        os.utime(old, (1000 + i, 1000 + i))
    (tmp_path / "sampled").mkdir()
    current = tmp_path / "numba-current"
    prune_caches(str(current), keep=3)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["numba-current", "sampled"] + [f"numba-{i:012x}" for i in (7, 8, 9)])
    assert current.stat().st_mtime > 2000
    prune_caches(str(current), keep=3)          # nothing more to do
    assert len(list(tmp_path.iterdir())) == 5

"""The shape of the code: no import cycles, the compile cache keyed by the kernel sources
only, no global state changed on import, ``--help`` instant."""

from __future__ import annotations

import ast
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


def test_the_source_hash_is_memoised_under_the_files_stat_and_follows_an_edit(tmp_path,
                                                                              monkeypatch):
    """ilcbench.jit.source_hash: the content hash, memoised on disk; an edit (size or
    modification time) or another place of the package hashes the content again, a
    damaged memo is ignored."""
    from ilcbench import jit

    monkeypatch.setenv("ILCBENCH_CACHE", str(tmp_path / "cache"))
    package = tmp_path / "pkg"
    (package / "plants").mkdir(parents=True)
    (package / "jit.py").write_text("KERNEL = 1\n")
    (package / "plants" / "arm.py").write_text("from ..jit import kernel\nK = 2\n")
    (package / "cli.py").write_text("import typer\n")
    first = jit.source_hash(package)
    assert first == jit.content_hash(package)
    assert jit.source_hash(package) == first
    memo = tmp_path / "cache" / "source-hash"
    assert memo.read_text().split()[1] == first
    (package / "plants" / "arm.py").write_text("from ..jit import kernel\nK = 3\n")
    edited = jit.source_hash(package)           # same size, a new modification time
    assert edited != first and edited == jit.content_hash(package)
    (package / "cli.py").write_text("import typer  # a comment\n")
    assert jit.source_hash(package) == edited   # not a kernel source: the same hash
    memo.write_text("damaged")
    assert jit.source_hash(package) == edited
    moved = tmp_path / "elsewhere"
    package.rename(moved)
    assert jit.source_hash(moved) == edited      # hashed again where it is now


def test_only_the_invoked_command_is_built():
    """ilcbench.cli: typer builds the command line names (in a group, its command); an
    option first, a misspelt or no command gets the whole app."""
    from ilcbench import cli

    def names(view):
        return ([c.callback.__name__ for c in view.registered_commands],
                [(g.name, [c.callback.__name__ for c in g.typer_instance.registered_commands])
                 for g in view.registered_groups])
    assert names(cli._only_the_command(cli.app, ["run", "spec.yaml", "-q"])) == (["run"], [])
    assert names(cli._only_the_command(cli.app, ["list"])) == (["list_"], [])
    assert names(cli._only_the_command(cli.app, ["session", "start", "x"])) == (
        [], [("session", ["session_start"])])
    whole = len(cli.app.registered_commands)
    for args in ([], ["--debug", "run"], ["rn"], ["-h"]):
        assert cli._only_the_command(cli.app, args) is cli.app
    session = cli._only_the_command(cli.app, ["session", "strt"])
    assert len(session.registered_commands) == 0 and len(
        session.registered_groups[0].typer_instance.registered_commands) > 1
    assert len(cli.app.registered_commands) == whole         # the app itself unchanged
    out = subprocess.run([sys.executable, "-m", "ilcbench", "session", "rehearse", "--help"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and "ilcbench session rehearse [OPTIONS]" in out.stdout, out.stderr


def test_a_runs_figure_helper_is_forked_before_the_parse_and_taken_or_closed():
    """ilcbench.cli._start_figures_early: `run` with figures forks the helper first thing;
    `--no-plots`, help and other commands do not; one the command never takes is closed."""
    from ilcbench import cli

    for args in (["run", "s.yaml", "--no-plots"], ["run", "-h"], ["sweep", "s.yaml"], []):
        cli._start_figures_early(args)
        assert "figures" not in cli._state, args
    cli._start_figures_early(["run", "s.yaml", "-q"])
    helper = cli._state.pop("figures")
    try:
        assert helper is None or helper.process.is_alive()
    finally:
        if helper is not None:
            helper.close()
    assert helper is None or not helper.process.is_alive()


def test_the_command_collects_garbage_less_often_and_importing_leaves_it_alone():
    """ilcbench.entry.fewer_collections: the command's young collections every 200,000
    objects (the older generations as they were); importing ilcbench changes nothing."""
    code = ("import gc; before = gc.get_threshold(); import ilcbench.api, ilcbench.cli, "
            "ilcbench.jit; same = gc.get_threshold() == before; from ilcbench import entry; "
            "entry.fewer_collections(); print(same, gc.get_threshold()[0], "
            "gc.get_threshold()[1:] == before[1:])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.split() == ["True", "200000", "True"], out.stderr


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

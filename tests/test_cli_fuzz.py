"""Property-based fuzzing of what a user types (issue 10): override paths and values,
reference expressions, sweep values and output paths. Invariant: exit 0, 1 or 2 with a
message; never an internal error, a traceback or a hang."""

from __future__ import annotations

import os
import time

import pytest
import yaml
from conftest import config
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from ilcbench.cli import app

# long fault and fuzz tests: `make test` runs them (CI too); `make test-fast` skips them
pytestmark = pytest.mark.slow

RUNNER = CliRunner()
# CI runs a fixed, derandomised set; ILCBENCH_FUZZ=N runs N fresh random examples per test
FRESH = int(os.environ.get("ILCBENCH_FUZZ", "0"))
SETTINGS = settings(deadline=None, derandomize=not FRESH, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture])


def examples(n: int) -> settings:
    return settings(SETTINGS, max_examples=FRESH or n)


pytestmark = pytest.mark.usefixtures("keep_signal_handlers")


def invoke(*args, codes=(0, 1, 2)):
    t0 = time.process_time()     # CPU time: a budget that a busy machine does not change
    result = RUNNER.invoke(app, [str(a) for a in args])
    elapsed = time.process_time() - t0
    out = result.output
    assert result.exit_code in codes, (args, result.exit_code, out[-800:], result.exception)
    assert "internal error" not in out and "Traceback" not in out, (args, out[-800:])
    if result.exit_code != 0:
        assert out.strip(), args                          # a failure always says why
    assert elapsed < 15, (args, elapsed)
    return result


def _paths(node, prefix=()):
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, prefix + (str(k),))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, prefix + (str(i),))
    return out


CONFIGS = ["wang_anticipatory", "delchev_pdp", "linear_discrete", "wang_scara"]
KEYS = sorted({".".join(p) for name in CONFIGS
               for p in _paths(yaml.safe_load(config(name).read_text()))})
HOSTILE = ["1e308", "-1e308", "1e-320", "1e400", ".nan", ".inf", "-.inf", "9" * 5000,
           "9" * 4000, "-" + "9" * 400, "[" * 60 + "]" * 60, "[1, [2, [3]]]", "{}", "[]", "",
           "null", "true", "~", "&a [*a]", "*x", "!!python/object:os.system", "'''",
           "\u0663", "\u00b2", "a\nb", "\x00", "0x1F", "1_000", "[[1e308, 1e308]]",
           "{kind: 'os:system'}", "{kind: 'json:loads'}", "{kind: '../x:y'}", "-1", "0",
           "2147483648", "1e9", "[1, 2, 3, 4, 5, 6, 7, 8, 9, 10]", "'" + "x" * 3000 + "'"]
VALUE = st.one_of(st.sampled_from(HOSTILE), st.text(max_size=30),
                  st.floats().map(repr), st.integers().map(str))
KEY = st.one_of(st.sampled_from(KEYS), st.text(min_size=0, max_size=20),
                st.lists(st.sampled_from(["law", "gains", "L", "0", "plant", "grid", "h", "T",
                                          "\u0663", "..", "", "kind", "x0", "N"]),
                         min_size=1, max_size=4).map(".".join))


@examples(400)
@given(cfg=st.sampled_from(CONFIGS), pairs=st.lists(st.tuples(KEY, VALUE), min_size=1,
                                                     max_size=3))
def test_any_override_validates_or_is_exit_2(cfg, pairs):
    invoke("validate", config(cfg), *[f"{k}={v}" for k, v in pairs], codes=(0, 2))


ATOMS = st.sampled_from(["t", "pi", "e", "1", "0", "2.5", "1e308", "1e-320", "9" * 400,
                         "-t", "(t)", "x", "__import__", "t.real", "[t]", "'a'"])
FUNCS = st.sampled_from(["sin", "cos", "exp", "log", "sqrt", "where", "clip", "max", "min",
                         "abs", "heaviside", "tanh", "getattr", "open"])
OPS = st.sampled_from(["+", "-", "*", "/", "**", "%", "<", ">=", "//", "@", " if ", ","])


@st.composite
def expressions(draw, depth=0):
    kind = draw(st.integers(0, 3 if depth < 4 else 0))
    if kind == 0:
        return draw(ATOMS)
    if kind == 1:
        return f"{draw(expressions(depth + 1))}{draw(OPS)}{draw(expressions(depth + 1))}"
    if kind == 2:
        args = draw(st.lists(expressions(depth + 1), min_size=0, max_size=4))
        return f"{draw(FUNCS)}({', '.join(args)})"
    return "(" * draw(st.integers(1, 300)) + "t" + ")" * draw(st.integers(1, 300))


@examples(400)
@given(expr=expressions())
def test_any_expression_validates_or_is_exit_2(expr):
    ref = yaml.safe_dump({"kind": "expression", "position": [expr]}, default_flow_style=True)
    invoke("validate", config("linear_discrete"), f"reference={ref.strip()}", codes=(0, 2))


SWEEP_VALUES = st.one_of(
    st.builds(lambda f, a: f"{f}({', '.join(a)})",
              st.sampled_from(["linspace", "logspace", "range", "arange", "linspace "]),
              st.lists(st.sampled_from(["0", "1", "-1", "1e9", "1e308", "1e-320", "x", ".nan",
                                        "2.5", "0.5", "100001", "3"]), max_size=4)),
    st.text(max_size=20), st.sampled_from(["1,2,x", "[1,2],[3", ",", "1,,2", "[[1, 2]]"]))


@examples(100)
@given(key=st.sampled_from(["iterations", "law.gains.L", "seed", "grid.h", "nokey",
                            "law.gains"]), values=SWEEP_VALUES)
def test_any_sweep_grid_dry_runs_or_is_exit_2(key, values):
    invoke("sweep", config("wang_discrete"), f"{key}={values}", "--dry-run", codes=(0, 2))


NAMES = st.one_of(st.text(min_size=1, max_size=12).filter(lambda s: "/" not in s and
                                                          "\x00" not in s),
                  st.sampled_from(["..", ".", "a" * 300, "-x", "x\ny", " ", "\u2603"]))


@examples(40)
@given(place=st.sampled_from(["tmp", "file", "dev", "proc", "nested"]), name=NAMES)
def test_any_output_path_runs_or_is_a_clear_error(tmp_path_factory, place, name):
    base = tmp_path_factory.mktemp("out")
    (base / "file").write_text("x")
    target = {"tmp": base / name, "file": base / "file" / name, "dev": f"/dev/null/{name}",
              "proc": f"/proc/self/{name}", "nested": base / name / "a" / name}[place]
    invoke("run", config("wang_discrete"), "iterations=0", "--no-plots", "-q", "--out", target)
    invoke("check", config("delchev_pdp"), "--plot-dir", target, codes=(0, 2))

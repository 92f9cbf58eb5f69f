"""Property test: mutate every shipped config; validation accepts it or raises SpecError.

Keys are removed, renamed (near misses and nonsense), retyped and perturbed, several at a
time. Whatever comes out, ``validate`` + ``build`` must either accept the spec or raise the
user-facing SpecError; any other exception is a bug a user would see as a traceback.
"""

from __future__ import annotations

import copy

import pytest
import yaml
from conftest import CONFIGS
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ilcbench.errors import SpecError
from ilcbench.simulation.experiment import build
from ilcbench.spec.load import Source, validate

# long fault and fuzz tests: `make test` runs them (CI too); `make test-fast` skips them
pytestmark = pytest.mark.slow

CONFIG_DATA = {p.stem: yaml.safe_load(p.read_text()) for p in sorted(CONFIGS.glob("*.yaml"))}

VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1, 1e-9, 1e9, 0.5, "", "abc", "1e3", "hold", "standard", "none",
                     [], {}, [1, 2], [[1, 2]], [[1], [2]], {"kind": "x"}, [[[1, 2]]]]),
    st.text(max_size=8), st.lists(st.floats(-10, 10), max_size=4))


def paths(node, prefix=()):
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += paths(v, prefix + (i,))
    return out


def parent_of(data, path):
    node = data
    for p in path[:-1]:
        node = node[p]
    return node


@st.composite
def mutated(draw):
    name = draw(st.sampled_from(sorted(CONFIG_DATA)))
    data = copy.deepcopy(CONFIG_DATA[name])
    for _ in range(draw(st.integers(1, 3))):
        all_paths = paths(data)
        if not all_paths:
            break
        path = draw(st.sampled_from(all_paths))
        parent, key = parent_of(data, path), path[-1]
        op = draw(st.sampled_from(["delete", "rename", "retype", "perturb", "add"]))
        if op == "delete":
            del parent[key]
        elif op == "rename" and isinstance(parent, dict):
            new = draw(st.one_of(st.text(min_size=1, max_size=10),
                                 st.just(str(key)[:-1] or "x"), st.just(str(key) + "s")))
            parent[new] = parent.pop(key)
        elif op == "perturb" and isinstance(parent[key], int | float) and \
                not isinstance(parent[key], bool):
            parent[key] = parent[key] * draw(st.sampled_from([-1, 0, 0.5, 2, 10, 1e-3, 7.3]))
        elif op == "add" and isinstance(parent[key], dict):
            parent[key][draw(st.text(min_size=1, max_size=8))] = copy.deepcopy(draw(VALUES))
        else:
            parent[key] = copy.deepcopy(draw(VALUES))
    return name, data


OUTCOMES = {"accepted": 0, "refused": 0}


@settings(max_examples=2500, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(mutated())
def test_mutated_specs_are_accepted_or_spec_errors(case):
    name, data = case
    source = Source(f"{name}.yaml")
    try:
        spec = validate(data, source)
        build(spec, source)
        OUTCOMES["accepted"] += 1
    except SpecError as exc:
        OUTCOMES["refused"] += 1
        assert exc.problems and all(isinstance(m, str) and m for m in exc.problems)
        assert all(m.startswith(f"{name}.yaml:") or m.startswith("override") for m in
                   exc.problems), exc.problems


def test_the_mutations_reach_both_outcomes():
    """Runs after the property test (file order): had the mutations been all harmless or
    all fatal, the property above would have tested one path only."""
    if OUTCOMES["accepted"] + OUTCOMES["refused"] == 0:
        pytest.skip("run together with the property test")
    assert OUTCOMES["accepted"] > 100 and OUTCOMES["refused"] > 100, OUTCOMES


if __name__ == "__main__":
    pytest.main([__file__, "-q"])

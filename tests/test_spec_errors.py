"""A bad spec exits 2 with one line per problem, `file:line: field: message`, no traceback."""

from __future__ import annotations

import re

import pytest
from conftest import cli, config, write_spec

from ilcbench.errors import SpecError
from ilcbench.spec.load import load

GOOD = config("wang_anticipatory").read_text()


def problems(tmp_path, text, *overrides):
    path = write_spec(tmp_path, text)
    with pytest.raises(SpecError) as info:
        from ilcbench import api

        api.prepare(path, list(overrides))
    return info.value.problems, path


def line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


def test_shipped_configs_are_valid():
    for path in sorted(config("x").parent.glob("*.yaml")):
        load(path)


def test_unknown_key_names_file_line_field_and_suggests(tmp_path):
    text = GOOD.replace("  saturation: 5.0", "  saturaton: 5.0")
    msgs, path = problems(tmp_path, text)
    assert msgs == [f"{path}:{line_of(text, 'saturaton')}: law.saturaton: unknown key "
                    f"'saturaton' (did you mean 'saturation'?); allowed: "
                    + ", ".join(__import__("ilcbench.laws.shifted", fromlist=["x"])
                                .SampledDataSpec.model_fields)]


def test_unknown_top_level_key(tmp_path):
    msgs, path = problems(tmp_path, GOOD.replace("iterations: 30", "iteratons: 30"))
    assert any(re.match(rf"{re.escape(str(path))}:\d+: iteratons: unknown key 'iteratons' "
                        r"\(did you mean 'iterations'\?\)", m) for m in msgs)
    assert any("iterations: required field is missing" in m for m in msgs)


def test_unknown_law_kind_suggests(tmp_path):
    text = GOOD.replace("kind: sampled_data", "kind: sampled_dta")
    msgs, path = problems(tmp_path, text)
    assert len(msgs) == 1
    assert msgs[0].startswith(f"{path}:{line_of(text, 'sampled_dta')}: law.kind: unknown "
                              f"learning law 'sampled_dta' (did you mean 'sampled_data'?)")


def test_wrong_type_reports_value(tmp_path):
    text = GOOD.replace("iterations: 30", "iterations: many")
    msgs, path = problems(tmp_path, text)
    assert msgs == [f"{path}:{line_of(text, 'iterations: many')}: iterations: Input should be "
                    f"a valid integer, unable to parse string as an integer (got 'many')"]


def test_all_problems_at_once(tmp_path):
    text = (GOOD.replace("T: 3.0", "T: -3.0").replace("iterations: 30", "iterations: x")
            .replace("kind: none", "kind: nothing"))
    msgs, _ = problems(tmp_path, text)
    fields = sorted(m.split(": ")[1] for m in msgs)
    assert fields == ["feedback.kind", "grid.T", "iterations"]


@pytest.mark.parametrize("schema_error", [
    ("iterations: 30", "iterations: x", "iterations"),             # a top-level field
    ("  saturation: 5.0", "  saturaton: 5.0", "law.saturaton"),    # a section
    ("kind: none", "kind: nothing", "feedback.kind")])             # a section's kind
def test_schema_and_plant_problems_come_in_one_pass(tmp_path, schema_error):
    """A schema error does not hide what the plant says about the other sections: an
    unknown tracked channel and a wrongly sized noise bound are named in the same pass,
    every line in the file's order."""
    old, new, field = schema_error
    text = GOOD.replace(old, new).replace("iterations: ", "metrics: {channels: [q9]}\n"
                                          "iterations: ")
    text = text.replace("noise:", "noise:\n  output: {bound: [0.1, 0.1, 0.1]}", 1) \
        if "noise:" in text else text + "noise: {output: {bound: [0.1, 0.1, 0.1]}}\n"
    msgs, _ = problems(tmp_path, text)
    fields = [m.split(": ")[1] for m in msgs]
    assert field in fields and "metrics.channels[0]" in fields
    assert "noise.output.bound" in fields
    lines = [int(m.split(":")[1]) for m in msgs]
    assert lines == sorted(lines)


def test_a_failed_plant_section_reports_no_guessed_plant_problems(tmp_path):
    text = GOOD.replace("  actual: standard", "  actual: standard\n  gravty: 1").replace(
        "iterations: ", "metrics: {channels: [q9]}\niterations: ")
    msgs, _ = problems(tmp_path, text)
    assert [m.split(": ")[1] for m in msgs] == ["plant.gravty"]


def test_semantic_problems_have_lines(tmp_path):
    text = GOOD.replace("L: [[2.0, 2.0]]", "L: [[2.0, 2.0, 1.0]]").replace(
        "  actual: standard", "  actual: standrd")
    msgs, path = problems(tmp_path, text)
    assert any(m.startswith(f"{path}:{line_of(text, 'standrd')}: plant.actual: unknown "
                            f"parameter set 'standrd' (did you mean 'standard'?)") for m in msgs)


def test_gain_shape_error(tmp_path):
    text = GOOD.replace("L: [[2.0, 2.0]]", "L: [[2.0, 2.0, 1.0]]")
    msgs, path = problems(tmp_path, text)
    assert msgs == [f"{path}:{line_of(text, 'L: [[2.0')}: law.gains.L: gain matrix must be "
                    f"1x2 (inputs x channels), got 1x3"]


def test_override_errors_name_the_override(tmp_path):
    path = write_spec(tmp_path, GOOD)
    with pytest.raises(SpecError) as info:
        load(path, ["law.saturation=abc"])
    assert info.value.problems[0].startswith("override 'law.saturation=abc': law.saturation:")
    with pytest.raises(SpecError) as info:
        load(path, ["nonsense"])
    assert "expected KEY=VALUE" in info.value.problems[0]


def test_overrides_apply_with_yaml_values(tmp_path):
    spec, _ = load(config("wang_anticipatory"), ["law.gains.L=[[1, 3]]", "iterations=4"])
    assert spec.iterations == 4 and spec.law.gains.L == [[1.0, 3.0]]


@pytest.mark.parametrize("content, expect", [
    ("", "the spec is empty"),
    ("name: [unclosed", "malformed YAML"),
    ("- a\n- b\n", "a spec is a mapping"),
    (b"\x00\x01binary", "not a text file"),
    ("name: a\nname: b\n", "duplicate key"),
])
def test_unreadable_specs(tmp_path, content, expect):
    path = tmp_path / "bad.yaml"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(SpecError) as info:
        load(path)
    assert expect in str(info.value)
    assert str(info.value).startswith(f"{path}:")


def test_yaml_is_loaded_safely(tmp_path):
    path = write_spec(tmp_path, GOOD.replace("name: wang_anticipatory",
                                             "name: !!python/object/apply:os.system ['true']"))
    with pytest.raises(SpecError, match="malformed YAML"):
        load(path)


def test_cli_bad_spec_exits_2_without_traceback(tmp_path):
    path = write_spec(tmp_path, GOOD.replace("kind: sampled_data", "kind: sampled_dta"))
    for command in ("run", "validate", "check"):
        proc = cli(command, path, "--out" if command == "run" else "", tmp_path / "o") \
            if command == "run" else cli(command, path)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr
        assert f"{path}:" in proc.stderr and "did you mean 'sampled_data'" in proc.stderr


def test_debug_shows_a_traceback_and_keeps_the_exit_code(tmp_path):
    path = write_spec(tmp_path, GOOD.replace("iterations: 30", "iterations: x"))
    proc = cli("--debug", "validate", path)
    assert proc.returncode == 2 and "Traceback" in proc.stderr

"""What a newcomer and a notebook user trip on (issue 23, in part): short reprs, YAML 1.1's
5e-4, and the warnings a run owes its user."""

from __future__ import annotations

from conftest import write_spec

from ilcbench import api
from ilcbench.campaign.sweep import parse_values
from ilcbench.spec.load import parse_yaml

UNSTABLE = """
name: unstable
plant: {kind: linear, time: discrete, A: 1.05, B: 1.0, C: 1.0}
reference: {kind: expression, position: ["sin(pi*t)**2"]}
grid: {T: 1.0, h: 0.05}
law: {kind: one_step, gains: {L: 0.2}}
iterations: 3
stop: {divergence: null}
"""


def test_reprs_are_short(tmp_path):
    res = api.simulate(write_spec(tmp_path, UNSTABLE))
    for text in (repr(res), str(res.condition), res._repr_html_(),
                 res.condition._repr_html_()):
        assert len(text) < 2000
    assert repr(res).startswith("<Result unstable: one_step on linear")
    assert "<table>" in res._repr_html_() and "verdict" in res.condition._repr_html_()


def test_yaml_floats_without_a_dot_are_numbers():
    assert parse_yaml("b: 5e-4", "x")[0] == {"b": 0.0005}
    assert parse_values("5e-4,5e-3") == [0.0005, 0.005]
    assert parse_values("1,2") == [1, 2] and parse_values("x,y") == ["x", "y"]


def test_an_unstable_open_loop_and_a_run_that_ends_worse_are_said(tmp_path):
    res = api.simulate(write_spec(tmp_path, UNSTABLE))
    assert any("open-loop unstable" in w for w in res.warnings)
    assert res.summary["ended_worse"]
    assert any("ended worse than it started" in w for w in res.warnings)


def test_json_schema_validates_every_shipped_config_and_rejects_misspellings(tmp_path):
    import json

    import jsonschema
    import yaml
    from conftest import cli, config

    out = cli("schema", "--out", str(tmp_path / "s.json"))
    assert out.returncode == 0
    schema = json.loads((tmp_path / "s.json").read_text())
    validator = jsonschema.Draft202012Validator(schema)
    for path in sorted(config("x").parent.glob("*.yaml")):
        spec = yaml.safe_load(path.read_text())
        assert not list(validator.iter_errors(spec)), path
    bad = yaml.safe_load(config("servo_two_mass").read_text())
    bad["law"]["lookahaed"] = 3
    assert not validator.is_valid(bad)
    bad = yaml.safe_load(config("servo_two_mass").read_text())
    bad["law"]["kind"] = "no_such_law"
    assert not validator.is_valid(bad)


def test_list_a_kind_shows_its_fields():
    from conftest import cli

    out = cli("list", "law", "q_filtered")
    assert out.returncode == 0
    for field in ("lookahead", "filter.ends", "filter.s.num", "saturation"):
        assert field in out.stdout
    assert "Butterworth cut-off frequency [Hz]" in out.stdout
    wrong = cli("list", "law", "q_filterd")
    assert wrong.returncode == 2 and "did you mean 'q_filtered'" in wrong.stderr


def test_a_replicated_sweep_prints_one_row_per_combination(tmp_path):
    from conftest import cli, config

    out = cli("sweep", str(config("wang_anticipatory_noisy")),
              "noise.output.bound=[5e-4,5e-3],[1e-3,1e-2]", "--replicates", "3", "--set",
              "iterations=2", "--workers", "1", "--out", str(tmp_path / "rep"))
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert "e_final median" in lines[0]
    assert [ln.split()[0] for ln in lines[1:3]] == ["bound=[0.0005,", "bound=[0.001,"]
    assert "'5e-4'" not in out.stdout and lines[3].startswith("sweep directory")


def test_a_shipped_config_named_from_another_directory_says_how_to_get_it(tmp_path):
    """``ilcbench validate configs/NAME.yaml`` outside a clone: exit 2, and the message names
    ``ilcbench examples``, after which the same command works as printed."""
    import subprocess
    import sys

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "ilcbench", *args], cwd=tmp_path,
                              capture_output=True, text=True)

    missing = cli("validate", "configs/wang_anticipatory.yaml")
    assert missing.returncode == 2
    assert "ilcbench examples ." in missing.stderr, missing.stderr
    assert "Traceback" not in missing.stderr
    assert "ilcbench examples" not in cli("validate", "configs/no_such.yaml").stderr
    assert cli("examples", ".").returncode == 0
    assert cli("validate", "configs/wang_anticipatory.yaml").returncode == 0

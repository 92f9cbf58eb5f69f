"""Defects found when ilcbench was tried as a new user would (issue 9 part 4), one test
each, and the README's commands as printed."""

from __future__ import annotations

import json
import os
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, cli, config

import ilcbench
from ilcbench import api
from ilcbench.campaign import sweep as sw
from ilcbench.errors import SpecError


def test_readme_grid_stall_sweep_plans_and_names_its_output(tmp_path):
    """Defect 1: the README's grid-stall command (a base spec that only the grid completes)
    used to exit 2; --dry-run validates every combination exactly as the sweep does."""
    args = [config("delchev_pdp"), "grid.N=range(6260,6310,5)", "law.interpolation=linear,hold",
            "--set", "grid.h=null"]
    proc = cli("sweep", *args, "--dry-run")
    assert proc.returncode == 0, proc.stderr
    assert "20 combination(s), each validated" in proc.stdout
    bad = cli("sweep", *args[:-2], "--dry-run")     # without grid.h=null: h and N both given
    assert bad.returncode == 2 and "give exactly one of 'h'" in bad.stderr
    small = cli("sweep", config("wang_discrete"), "grid.N=30,60", "--set", "grid.h=null",
                "--set", "iterations=1", "--workers", "1", cwd=tmp_path)
    assert small.returncode == 0, small.stderr
    assert list((tmp_path / "results" / "wang_discrete").glob("sweep-*/results.csv"))


def test_examples_command_copies_the_shipped_configs(tmp_path):
    """Defect 4: a pip-installed ilcbench ships its configs; `examples` copies them."""
    proc = cli("examples", tmp_path / "here")
    assert proc.returncode == 0, proc.stderr
    copied = sorted(p.name for p in (tmp_path / "here" / "configs").glob("*.yaml"))
    assert copied == sorted(p.name for p in (ROOT / "configs").glob("*.yaml"))
    assert (tmp_path / "here" / "examples" / "damped_pendulum.py").exists()
    run = cli("run", "configs/wang_discrete.yaml", "iterations=1", "--no-plots", "-q",
              cwd=tmp_path / "here")
    assert run.returncode == 0, run.stderr
    assert list((tmp_path / "here" / "results" / "wang_discrete").iterdir())
    listing = cli("list").stdout
    assert "shipped configs" in listing and "delchev_pdp_matched" in listing
    import ilcbench.shipped

    assert (ilcbench.shipped.DATA / "configs" / "wang_anticipatory.yaml").exists()


def test_warnings_are_printed_by_run_validate_and_sweep(tmp_path):
    """Defect 5: grid.h = 0.013 silently became N = 231; now every command says so."""
    warning = "warning: grid: T/h = 230.769 is not whole; using N = 231"
    for args in (["validate", config("wang_anticipatory"), "grid.h=0.013"],
                 ["run", config("wang_anticipatory"), "grid.h=0.013", "iterations=0",
                  "--no-plots", "--out", tmp_path / "r"],
                 ["sweep", config("wang_anticipatory"), "iterations=0,1", "--set",
                  "grid.h=0.013", "--dry-run"]):
        proc = cli(*args)
        assert proc.returncode == 0, proc.stderr
        assert warning in proc.stderr, (args[0], proc.stderr)
    quiet = cli("validate", config("delchev_pdp"))     # T = 2 pi, h = 1 ms: h moves 0.003 %
    assert quiet.returncode == 0 and "warning" not in quiet.stderr, quiet.stderr


def test_resume_needs_only_the_sweep_directory(tmp_path):
    """Defect 6: resume from another directory, without the SPEC it used to demand."""
    p = sw.plan(config("wang_discrete"), ["law.gains.L=[[1,2]],[[2,2]]"], ["iterations=1"],
                False)
    out = tmp_path / "sw"
    sw.run_sweep(p, out, workers=1)
    full = (out / "results.csv").read_text()
    import shutil

    shutil.rmtree(out / "runs" / sw.run_name(1, p.combos[1]))
    (out / "results.csv").unlink()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    proc = cli("sweep", "--resume", out, cwd=elsewhere)
    assert proc.returncode == 0, proc.stderr
    assert (out / "results.csv").read_text() == full
    assert (out / "base.yaml").read_text() == config("wang_discrete").read_text()


def test_a_misspelt_top_level_override_names_the_override(tmp_path):
    """Defect 7."""
    with pytest.raises(SpecError) as info:
        api.validate(config("wang_anticipatory"), ["lawx.gains=4"])
    assert info.value.problems == ["override 'lawx.gains=4': lawx: unknown key 'lawx' (did you "
                                   "mean 'law'?); allowed: " + info.value.problems[0]
                                   .split("allowed: ")[1]]


def test_monotone_means_no_rise_above_the_tolerance_times_e0():
    """Defect 8: a rise of exactly the tolerance is allowed; a hair more is not."""
    from ilcbench.simulation.metrics import summarize

    e0, tol = 2.0, 1e-3
    ok = summarize([e0, 1.0, 1.0 + tol * e0], "completed", tolerance=tol)
    assert ok["monotone"] and ok["first_nonmonotone"] is None
    assert ok["monotone_tolerance"] == tol
    bad = summarize([e0, 1.0, 1.0 + tol * e0 * 1.01], "completed", tolerance=tol)
    assert not bad["monotone"] and bad["first_nonmonotone"] == 2


def test_results_csv_keeps_integers_and_the_report_shows_cycling(tmp_path):
    """Defect 8: first_nonmonotone is an integer in results.csv (not 10.0); the sweep
    report has the cycling column the README's stall finding relies on."""
    p = sw.plan(config("wang_anticipatory"), ["law.gains.L=[[2,2]],[[4,4]]"],
                ["iterations=8"], False)
    sw.run_sweep(p, tmp_path / "s", workers=1)
    import csv

    with open(tmp_path / "s" / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    values = [r["first_nonmonotone"] for r in rows]
    assert values[0] == "6" and all(re.fullmatch(r"\d*", v) for v in values), values
    assert [r["seed"] for r in rows] == [str(s) for s in p.seeds]
    proc = cli("report", tmp_path / "s", "--out", tmp_path / "rep")
    assert proc.returncode == 0, proc.stderr
    assert "<th>cycling</th>" in (tmp_path / "rep" / "report.html").read_text()


def test_literal_delchev_escape_depends_on_fixed_step_rk4():
    """Defect 10: at 1 ms the literal reading escapes its 2-cycle after iteration 13; with
    the same model integrated four times finer the 2-cycle persists."""
    coarse = ilcbench.simulate(config("delchev_pdp"), ["iterations=25"], keep=False)
    fine = ilcbench.simulate(config("delchev_pdp"), ["iterations=25",
                                                     "integrator.substeps=4"], keep=False)
    assert not coarse.summary["cycling"] and coarse.summary["e_final"] < 1e-3
    assert fine.summary["cycling"] and fine.summary["e_final"] > 2e-3


def test_linear_transient_comment_tells_the_true_peak():
    """Defect 11: the transient-growth variant peaks near 1e78, not 1e4, and the config
    says how to follow it."""
    text = config("linear_discrete").read_text()
    command = re.search(r"#   ilcbench run (.*?)\n#\s+(.*?)\n", text)
    assert "stop.divergence=null" in command.group(2)
    overrides = shlex.split(command.group(1).rstrip("\\ ") + " " + command.group(2))[1:]
    res = ilcbench.simulate(config("linear_discrete"), overrides, keep=False)
    e = res.max_errors
    assert res.status == "completed" and 1e78 < e.max() < 1e79 and int(np.argmax(e)) == 76
    assert "2.2e78 at iteration 76" in text and e[-1] < 1e-6


def test_spec_yaml_of_a_run_with_a_newline_in_an_override_reruns(run):
    """A value with a newline lands in the header comment quoted, not raw."""
    a = run("wang_discrete", "iterations=1", 'description="two\nlines"')
    text = (a.path / "spec.yaml").read_text()
    assert '# override: "description=\\"two\\nlines\\""' in text
    b = run(a.path / "spec.yaml")
    assert list(b.max_errors) == list(a.max_errors)


PAGES = "\n".join(p.read_text() for p in [ROOT / "README.md", *sorted(ROOT.glob("docs/*.md"))])


def readme_commands() -> list[str]:
    """Every command line of the README's and the docs pages' sh blocks (``$C`` expanded),
    in order: commands shown without their output (tests/test_docs.py runs the console
    blocks and compares what they print)."""
    out, variables = [], {}
    for block in re.findall(r"```sh\n(.*?)```", PAGES, re.S):
        block = re.sub(r"\\\n\s*", " ", block)          # continuation lines
        for line in block.splitlines():
            line = line.strip().removeprefix("$ ")
            if "=" in line.split(" ")[0] and not line.startswith("ilcbench"):
                name, _, value = line.partition("=")
                variables[name] = value
                continue
            for name, value in variables.items():
                line = line.replace(f"${name}", value)
            if line.startswith("ilcbench "):
                out.append(line.split("  #")[0].strip())
    return out


EXPECTED = {"law.gains.L=abc": 2, "lawx.gains=4": 2, "stop.divergence=10": 1}


def _machine_log(session_dir: Path, path: Path) -> None:
    """The log a rig would write for the session's next input (its rehearsal machine)."""
    from ilcbench.machine import Session
    from ilcbench.machine.rehearse import Machine

    session = Session(session_dir)
    Machine(session.experiment).log(session.next_input()[1], path)


def test_readme_commands_run_as_printed(tmp_path):
    """Every ilcbench command the README prints, from the repository root: runs into a
    temporary --out, long studies shortened, sweeps as --dry-run (every combination is
    validated exactly as the real sweep would), with the exit codes the README shows."""
    commands = readme_commands()
    assert any(c.startswith("ilcbench sweep configs/delchev_pdp.yaml") for c in commands)
    ran = 0
    for n, command in enumerate(commands):
        words = shlex.split(command)
        if "bad.yaml" in command or words[1] in ("report",) or "--resume" in command:
            continue                                  # need files the README only imagines
        words = [w.replace("iterations=100000", "iterations=3") for w in words]
        if words[1] == "run" and "--out" not in words:
            words += ["--out", str(tmp_path / f"run{n}")]
        if words[1] == "run" and "--out" in words:
            k = words.index("--out")
            words[k + 1] = str(tmp_path / f"out{n}")
        if words[1] == "sweep":
            words.append("--dry-run")
        if words[1] == "tune":                        # a short study, into a temporary dir
            words = [w if w != "200" else "3" for w in words] + ["--out", str(tmp_path / f"t{n}")]
        if words[1] == "check":
            words += ["--plot-dir", str(tmp_path)]
        if words[1] == "session":                     # its directories, in the temporary one
            words = [str(tmp_path / w) if w.startswith("results/") else w for w in words]
            if words[2] == "record" and not (tmp_path / words[4]).exists():
                _machine_log(Path(words[3]), tmp_path / words[4])   # the rig's log
            words = [str(tmp_path / w) if w.endswith(".csv") else w for w in words]
        proc = cli(*words[1:], timeout=300)
        want = next((code for key, code in EXPECTED.items() if key in command), None)
        if words[1] == "check":
            assert proc.returncode in (0, 1), (command, proc.stderr)
        else:
            assert proc.returncode == (want or 0), (command, proc.stdout, proc.stderr)
        assert "internal error" not in proc.stderr and "Traceback" not in proc.stderr, command
        ran += 1
    assert ran >= 5, ran


def test_list_json_names_every_section():
    data = json.loads(cli("list", "--json").stdout)
    assert set(data) == {"plant", "reference", "law", "feedback", "config"}
    assert ilcbench.__version__


@pytest.mark.parametrize("command", ["run", "sweep", "tune", "validate", "check", "report",
                                     "list", "schema", "examples", "session start",
                                     "session record", "session rehearse"])
def test_help_examples_are_whole_commands_a_user_can_paste(command):
    """Help examples never wrap in the middle of a command: each is a block of lines
    at most 80 wide, continued with a backslash, that reads back as one command."""
    text = cli(*command.split(), "--help", env=os.environ | {"COLUMNS": "80"}).stdout
    blocks = re.findall(r"\n  [A-Z][^\n]*:\n((?:    [^\n]*\n)+)", text)
    assert blocks, text
    for block in blocks:
        lines = block.rstrip("\n").split("\n")
        assert all(len(line) <= 80 for line in lines), block
        assert all(line.endswith(" \\") for line in lines[:-1]), block
        words = shlex.split(block.replace("\\\n", " "))
        assert words[0] == "ilcbench" and words[1] == command.split()[0], block

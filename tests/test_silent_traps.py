"""Silent traps: runs that said "completed, satisfied" while what the user meant failed.

* a script calling ``api.sweep`` without ``if __name__ == "__main__":`` (every spawned
  worker re-imports it and dies) raised nothing, and every row read ``BrokenProcessPool``;
* a plant at rest tracking y_d(0) = 1 kept e^max = 1, "monotone, condition satisfied";
* a run whose error fell and then grew again ended "completed" without a word;
* "condition 1 (satisfied)" for 0.999999988, and "not monotone ..., condition ...
  (satisfied)" mixing the run's e^max with the condition's own norm;
* "has no feedback ... close a loop" for a plant whose own controller is unstable.
"""

from __future__ import annotations

import json
import subprocess
import sys

from conftest import ROOT, config, write_spec
from typer.testing import CliRunner

from ilcbench import api
from ilcbench.analysis import Condition
from ilcbench.cli import app

RUNNER = CliRunner()

# the linear example at rest at t = 0 while the reference starts at 1: y(0) = 0 always
STEP = """
name: step
plant:
  kind: linear
  time: discrete
  A: [[0.6, 0.1], [-0.1, 0.6]]
  B: [[0.2], [0.1]]
  C: [[1.0, 0.0]]
reference: {kind: expression, position: ["1 + 0*t"]}
grid: {T: 2.0, h: 0.01}
law: {kind: one_step, gains: {L: 3.0}}
iterations: 10
"""

SWEEP_SCRIPT = """
from ilcbench import api
sw = api.sweep({spec!r}, {{"law.gains.L": [1, 2]}}, fixed=["iterations=2"],
               out={out!r}, workers=2, plots=False)
print("returned", sw.status)
"""

GUARDED_SCRIPT = """
from ilcbench import api

if __name__ == "__main__":
    sw = api.sweep({spec!r}, {{"law.gains.L": [1, 2]}}, fixed=["iterations=2"],
                   out={out!r}, workers=2, plots=False)
    print("returned", sw.table["status"].tolist())
"""


def _script(tmp_path, text, name):
    path = tmp_path / name
    path.write_text(text.format(spec=str(config("linear_discrete")),
                                out=str(tmp_path / f"{name}-out")))
    return subprocess.run([sys.executable, str(path)], capture_output=True, text=True,
                          cwd=tmp_path, timeout=300)


def test_a_sweep_script_without_the_main_guard_fails_loudly(tmp_path):
    proc = _script(tmp_path, SWEEP_SCRIPT, "noguard.py")
    assert proc.returncode != 0, proc.stdout
    assert "returned" not in proc.stdout
    last = proc.stderr.strip().splitlines()
    text = "\n".join(last[-6:])
    assert "WorkersDied" in text and "died at start-up" in text
    assert f"{tmp_path / 'noguard.py'}:3:" in text          # the script and its call's line
    assert 'if __name__ == "__main__":' in text and "re-imports the main module" in text


def test_the_guarded_script_runs(tmp_path):
    proc = _script(tmp_path, GUARDED_SCRIPT, "guarded.py")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "returned ['completed', 'completed']" in proc.stdout


def test_the_readme_shows_the_guard_in_its_sweep_example():
    readme = (ROOT / "README.md").read_text()
    block = readme[readme.index("```python\nfrom ilcbench import api"):]
    block = block[:block.index("```", 10)]
    assert 'if __name__ == "__main__":' in block
    assert block.index('if __name__ == "__main__":') < block.index("api.sweep(")


def test_an_error_no_input_can_reach_is_said(tmp_path):
    spec = write_spec(tmp_path, STEP)
    r = RUNNER.invoke(app, ["run", str(spec), "--out", str(tmp_path / "run"), "-q",
                            "--no-plots"])
    assert r.exit_code == 0, r.output
    line = next(x for x in r.stdout.splitlines() if x.startswith("completed:"))
    assert "e_final = 1.0000e+00 (e_final_reachable = " in line
    assert "out of the input's reach" in line
    assert "warning: the error at t = 0 (1) is out of every input's reach" in r.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["unreachable_samples"] == 1 and summary["unreachable_dominates"]
    assert summary["e_final"] == 1.0 and summary["e_final_reachable"] < 1e-2
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    assert any("out of every input's reach" in w for w in meta["warnings"])
    # in memory too, and a reference that starts where the plant does draws no warning
    res = api.simulate(spec)
    assert res.summary["e_final_reachable"] == summary["e_final_reachable"]
    calm = api.simulate(spec, ['reference.position=["sin(pi*t)**2"]'])
    assert calm.summary["unreachable_samples"] == 1
    assert not calm.summary.get("unreachable_dominates")
    assert not any("reach" in w for w in calm.warnings)


def test_a_relative_degree_two_plant_leaves_two_samples_unreachable(tmp_path):
    spec = write_spec(tmp_path, STEP)           # C B = 0: y_1 is out of reach as well
    res = api.simulate(spec, ["plant.B=[[0.0], [0.1]]", "iterations=1"])
    assert res.summary["unreachable_samples"] == 2
    assert any("the first 2 samples (t < 0.02 s)" in w for w in res.warnings)


def test_a_run_that_grows_again_says_since_when(tmp_path):
    r = RUNNER.invoke(app, ["run", str(config("learning_transient")), "iterations=20",
                            "--out", str(tmp_path / "run"), "-q", "--no-plots"])
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["e_final"] < summary["e0"]            # what made it look fine
    assert summary["rising_since"] == 7
    assert "e^max not monotone (first rise at iteration 7, rising since iteration 7)" in \
        r.stdout
    # a run at its floor that only wiggles, and a converging one, are not rising
    from ilcbench.simulation.metrics import rising_since

    assert rising_since([1.0, 0.5, 0.2, 0.1, 0.1]) is None
    assert rising_since([1.0, 0.5, 0.2, 0.1, 0.11, 0.12]) is None       # two rises only
    assert rising_since([1.0, 0.5, 0.6, 0.7, 0.8]) == 2
    assert rising_since([1.0, 1.1, 1.2, 1.3]) == 1
    assert rising_since([1.0, 0.5, 0.5 + 1e-7, 0.5 + 2e-7, 0.5 + 3e-7]) is None  # tolerance


def test_a_sweep_row_that_grew_is_marked_in_the_table(tmp_path):
    r = RUNNER.invoke(app, ["sweep", str(config("linear_discrete")), "law.gains.L=3,4.5",
                            "--set", "iterations=12", "--workers", "1", "--no-plots",
                            "--out", str(tmp_path / "sw")])
    lines = r.stdout.splitlines()
    assert lines[0].split()[-2:] == ["monotone", "rising"], r.output
    grew = next(x for x in lines if x.startswith("L=4.5"))     # 47x e0, under the bound
    fine = next(x for x in lines if x.startswith("L=3"))
    assert grew.split()[1] == "completed" and grew.endswith("since 1"), r.output
    assert fine.endswith(" -")
    rows = (tmp_path / "sw" / "results.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert "rising_since" in header
    assert rows[2].split(",")[header.index("rising_since")] == "1"


def test_a_condition_prints_its_deciding_digits_and_what_it_is_about():
    c = Condition("lifted ||I - PQ||", "e_{i+1} = (I - PQ) e_i", "satisfied", 0.999999988)
    assert str(c) == "convergence condition lifted ||I - PQ|| = 0.999999988 < 1 (satisfied)"
    assert str(Condition("x", "", "violated", 1.0)) == "convergence condition x = 1 exactly " \
        "(violated)"
    assert str(Condition.not_applicable("no model")) == \
        "convergence condition: not applicable (no model)"


def test_the_run_line_keeps_the_two_monotones_apart(tmp_path):
    r = RUNNER.invoke(app, ["run", str(config("learning_transient")), "iterations=8",
                            "--out", str(tmp_path / "run"), "-q", "--no-plots"])
    line = next(x for x in r.stdout.splitlines() if x.startswith("completed:"))
    assert "e^max not monotone (first rise at iteration 7)" in line
    assert "; convergence condition lifted ||(1 - gamma) I - P Q|| = 1.23125 > 1 " \
           "(asymptotic only)" in line
    assert ", condition " not in line


def test_an_unstable_controller_is_named_not_a_missing_loop(tmp_path):
    r = RUNNER.invoke(app, ["validate", str(config("servo_two_mass")),
                            "plant.controller={num: [-0.081, -1.003, -3.0], "
                            "den: [0.001, 1.0, 0.0]}"])
    assert "the closed loop of the plant and its controller is unstable" in r.output
    assert "close a loop" not in r.output and "has no feedback" not in r.output

"""One set of safety gates for every input that reaches a machine: a session's next input,
a command plant's program and an FMU (``run``, ``sweep``; gates.apply and check_measured on
their own). A refused input must never reach the program or the FMU: the rig below and the
FMU record every input they are given."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import cli
from typer.testing import CliRunner

import ilcbench
from ilcbench import api
from ilcbench.cli import app
from ilcbench.errors import UsageError
from ilcbench.machine.gates import GateRefused, apply, check, check_measured, problems
from ilcbench.spec.model import Safety

H = 0.05


def _apply(safety, u, last=None, inputs=("u",), **kw):
    return apply(safety, np.asarray(u, float), last, H, list(inputs), ["y"], (1.0, None),
                 **kw)


# --- gates.apply ---------------------------------------------------------------------------

def test_the_rate_counts_the_step_from_rest_to_the_first_sample():
    """A learned input that starts at -3 V left rest (0) in one sample: 60/s against 20/s,
    though it is flat after (and the same as the input sent before)."""
    u = np.full((21, 1), -3.0)
    with pytest.raises(GateRefused, match=r"rate: u exceeds 20/s by 40 \(at t = 0, the step "
                                          r"from rest 0"):
        _apply(Safety(rate=20.0, clip=[]), u, u)
    gated = _apply(Safety(rate=20.0, clip=["rate"]), u, u)
    slopes = np.abs(np.diff(np.vstack([[0.0], gated.u]), axis=0)) / H
    assert slopes.max() <= 20.0 * (1 + 1e-12) and gated.u[0, 0] == pytest.approx(-1.0)
    assert gated.u[-1, 0] == -3.0 and gated.clipped
    # resting at -3 V, the same input passes untouched
    assert not _apply(Safety(rate=20.0, rest=-3.0, clip=[]), u, u).decisions


def test_a_ramp_faster_than_the_rate_is_refused_or_clipped():
    u = (56.0 * np.arange(21) * H)[:, None]            # 56/s from rest 0: u(0) = 0
    with pytest.raises(GateRefused, match="rate: u exceeds 20/s by 36"):
        _apply(Safety(rate=20.0, clip=[]), u, u)
    gated = _apply(Safety(rate=20.0), u, u)
    assert np.allclose(np.diff(gated.u[:, 0]), 20.0 * H)


def test_the_first_inputs_change_is_measured_from_rest():
    """Nothing sent before (u_last None): the change is from ``rest``."""
    u = np.full((21, 1), 0.5)
    with pytest.raises(GateRefused, match=r"change: u exceeds 0.2 by 0.3 .*from rest 0: "
                                          "nothing was sent before"):
        _apply(Safety(change=0.2), u, None)
    assert not _apply(Safety(change=0.2, rest=0.4), u, None).decisions
    gated = _apply(Safety(change=0.2, clip=["change"]), u, None)
    assert np.allclose(gated.u, 0.2)
    # with an input sent before, the change is from it
    assert not _apply(Safety(change=0.2), u, np.full((21, 1), 0.45)).decisions


def test_limits_per_channel_clip_and_refuse_each_its_own():
    u = np.tile([3.0, 3.0], (21, 1))
    both = ("a", "b")
    gated = _apply(Safety(amplitude={"a": 1.0, "b": 5.0}), u, u, inputs=both)
    assert np.all(gated.u[:, 0] == 1.0) and np.all(gated.u[:, 1] == 3.0)
    assert [d["channel"] for d in gated.decisions] == ["a"]
    v = np.tile([4.0, 2.5], (21, 1))              # a list in channel order; 'b' refuses
    with pytest.raises(GateRefused, match="amplitude: b exceeds 2 by 0.5"):
        _apply(Safety(amplitude=[5.0, 2.0], clip=[]), v, v, inputs=both)
    # the rate per channel: 'a' may move 100/s, 'b' 1/s
    ramp = np.tile((np.arange(21) * H)[:, None], (1, 2)) * 10.0
    gated = _apply(Safety(rate={"a": 100.0, "b": 1.0}), ramp, ramp, inputs=both)
    assert np.array_equal(gated.u[:, 0], ramp[:, 0])
    assert np.allclose(np.diff(gated.u[:, 1]), 1.0 * H)


def test_what_clipping_gives_is_gated_again():
    """The rate clipped, the input moves further from the last one sent than the change
    allows (the last one was not rate-feasible): refused, not sent."""
    last = np.where(np.arange(21) % 2, 1.0, 0.0)[:, None]      # a square wave
    with pytest.raises(GateRefused, match="change: the clipped input still exceeds 0.5"):
        _apply(Safety(rate=1.0, change=0.5, clip=["rate"]), last, last)


def test_the_growth_guard_refuses_unless_forced():
    u = np.zeros((21, 1))
    args = (u, u, H, ["u"], ["y"], (4.0, 1.0))
    with pytest.raises(GateRefused, match="growth guard: e\\^max grew 4x"):
        apply(Safety(growth=3.0), *args)
    assert apply(Safety(growth=3.0), *args, force=True).decisions[0]["action"] == "forced"
    assert not apply(Safety(growth=5.0), *args).decisions


def test_a_measured_output_above_plausible_is_not_believed():
    y = np.zeros((21, 2))
    safety = Safety(plausible={"p": 1.0})
    assert check_measured(safety, y, ["p", "q"]) == ""
    assert check_measured(Safety(), y + 1e9, ["p", "q"]) == ""
    y[7, 0], y[9, 0], y[3, 1] = 1.5, 4.0, 1e6           # q has no limit
    why = check_measured(safety, y, ["p", "q"], h=H)
    assert why.startswith("plausible: p = 1.5 at sample 7 (t = 0.35 s), above the "
                          "plausible limit 1 (peak |p| 4)"), why
    y[2, 0] = np.nan
    assert "p is nan at sample 2" in check_measured(safety, y, ["p", "q"])


def test_the_new_fields_are_checked_against_the_channels():
    found = problems(Safety(rest=[0.0, 1.0], plausible={"u": 2.0}, amplitude=0.5),
                     ["u"], ["y"], True)
    assert [loc for loc, _ in found] == [("rest",), ("plausible", "u")]
    found = problems(Safety(rest=1.0, amplitude=0.5), ["u"], ["y"], True)
    assert found == [(("rest",), "u rests at 1, beyond its amplitude limit 0.5")]
    with pytest.raises(UsageError, match="safety.plausible: expected one value or 1"):
        check(Safety(plausible=[1.0, 2.0]), ["u"], ["y"], False)
    with pytest.raises(UsageError, match="safety.output needs a model"):
        check(Safety(output=1.0), ["u"], ["y"], False)


# --- a command plant -----------------------------------------------------------------------

# the linear example plant as a rig script: it records every input it is given, one file
# per trial, before it runs it
RIG = """
import csv, json, os, sys, uuid
rows = list(csv.DictReader(open(sys.argv[1])))
gain = float(sys.argv[3])
os.makedirs("received", exist_ok=True)
with open(os.path.join("received", uuid.uuid4().hex + ".json"), "w") as f:
    json.dump([float(r["u"]) for r in rows], f)
x1 = x2 = 0.0
with open(sys.argv[2], "w") as f:
    f.write("time,u,y\\n")
    for r in rows:
        u = float(r["u"])
        f.write(f"{r['t']},{u!r},{x1!r}\\n")
        x1, x2 = 0.6 * x1 + 0.1 * x2 + gain * 0.2 * u, -0.1 * x1 + 0.6 * x2 + gain * 0.1 * u
"""
MODEL = ("{kind: linear, time: discrete, A: [[0.6, 0.1], [-0.1, 0.6]], B: [[0.2], [0.1]], "
         "C: [[1.0, 0.0]], outputs: [y], inputs: [u]}")


def _spec(tmp_path: Path, safety: str, law: str = "{kind: one_step, gains: {L: 3.0}}",
          gain: str = "1.0", iterations: int = 4) -> Path:
    (tmp_path / "rig.py").write_text(RIG)
    spec = tmp_path / "rig.yaml"
    spec.write_text(f"""name: rig
plant:
  kind: command
  inputs: [u]
  outputs: [y]
  run: ["{{python}}", rig.py, "{{input}}", "{{output}}", "{gain}"]
  model: {MODEL}
reference: {{kind: expression, position: ["sin(pi*t)**2"]}}
grid: {{T: 1.0, h: {H}}}
law: {law}
iterations: {iterations}
safety: {safety}
""")
    return spec


def _received(where: Path) -> list[np.ndarray]:
    return [np.array(json.loads(p.read_text())) for p in (where / "received").glob("*.json")]


def _run(spec: Path, out: Path, *args: str):
    r = CliRunner().invoke(app, ["run", str(spec), "--out", str(out), "--no-plots", "-q",
                                 *args])
    return r, ilcbench.load_result(out)


def test_a_command_plant_refused_input_never_reaches_the_program(tmp_path):
    """|u| = 3 learned against amplitude 0.3 (refusing): the run ends failed (exit 1) with
    the gate's reason at trial 1, trial 0 kept on disk, and the program never saw more
    than 0.3."""
    r, res = _run(_spec(tmp_path, "{amplitude: 0.3, clip: []}"), tmp_path / "r")
    assert r.exit_code == 1, r.output
    assert res.status == "failed" and "trial 1: the safety gates refused its input, which " \
        "was not sent: amplitude: u exceeds 0.3" in res.message, res.message
    assert "iterations 0..0 are kept" in res.message
    assert list(res.metrics["iteration"]) == [0]            # the completed trial, on disk
    assert res.trials["u"].shape[0] == 1
    got = _received(tmp_path)
    assert len(got) == 1 and max(np.abs(u).max() for u in got) <= 0.3


def test_a_command_plant_clipped_input_is_what_is_sent_learned_and_recorded(tmp_path):
    r, res = _run(_spec(tmp_path, "{amplitude: 0.3, rate: 20.0}"), tmp_path / "r")
    assert r.exit_code == 0, r.output
    got = _received(tmp_path)
    assert len(got) == 5 and max(np.abs(u).max() for u in got) <= 0.3
    for u in got:
        assert np.max(np.abs(np.diff(np.concatenate([[0.0], u])))) / H <= 20.0 * (1 + 1e-9)
    # the trajectories hold the input sent, the clipped one
    assert np.abs(res.trials["u"]).max() <= 0.3
    meta = json.loads((tmp_path / "r" / "meta.json").read_text())
    clips = [w for w in meta["warnings"] if w.startswith("safety: the amplitude gate")]
    assert len(clips) == 1 and "clipped the input of 4 trial(s) (trial 1, 2, 3, 4)" in clips[0]
    assert clips[0] in r.output                        # and said at the run's end
    assert "warning: safety: the amplitude gate" in r.output


def test_a_first_input_that_leaves_rest_too_fast_is_refused_before_it_is_sent(tmp_path):
    """u_0 = -3 V: the rate from rest at t = 0 (60/s against 20/s) refuses it, and the
    change from rest (3 against 1) as well; nothing reaches the program (exit 1)."""
    law = "{kind: one_step, gains: {L: 3.0}, u0: -3.0}"
    r, res = _run(_spec(tmp_path, "{rate: 20.0, clip: []}", law), tmp_path / "r")
    assert r.exit_code == 1 and "rate: u exceeds 20/s by 40 (at t = 0, the step from rest" \
        in res.message, res.message
    assert "no iteration ran" in res.message and _received(tmp_path) == []
    r, res = _run(_spec(tmp_path, "{change: 1.0}", law), tmp_path / "c")
    assert r.exit_code == 1 and "change: u exceeds 1 by 2" in res.message, res.message
    assert "from rest 0: nothing was sent before" in res.message and _received(tmp_path) == []
    r, res = _run(_spec(tmp_path, "{change: 1.0, rate: 20.0, rest: -3.0}", law,
                        iterations=0), tmp_path / "ok")
    assert r.exit_code == 0, res.message                    # resting at -3 V: it may


def test_the_growth_guard_and_the_output_gate_refuse_in_a_run(tmp_path):
    """The rig's gain is the model's negated: every update makes things worse; the growth
    guard ends the run before the input that would follow. With the true sign, the output
    gate's prediction (measured + the model's response to the change) refuses an input the
    model says overshoots."""
    r, res = _run(_spec(tmp_path, "{growth: 1.5}", gain="-1.0", iterations=8), tmp_path / "g")
    assert r.exit_code == 1 and "growth guard: e^max grew" in res.message, res.message
    e = res.max_errors
    assert e[-1] > 1.5 * e[-2]
    assert len(_received(tmp_path)) == len(e)             # the refused input: not sent
    (tmp_path / "o").mkdir()
    r, res = _run(_spec(tmp_path / "o", "{output: 1.05}", iterations=8), tmp_path / "or")
    assert r.exit_code == 1 and "output: the model predicts |y| up to" in res.message, \
        res.message
    assert len(_received(tmp_path / "o")) == len(res.max_errors)


def test_an_implausible_measured_output_ends_the_run_before_the_law_learns(tmp_path):
    """The rig reports 1000x what it does (a sensor's gain fault): trial 1's output is
    above plausible: failed (exit 1), trial 0 kept, the law never learned from trial 1."""
    r, res = _run(_spec(tmp_path, "{plausible: 5.0}", gain="1000.0"), tmp_path / "r")
    assert r.exit_code == 1, r.output
    assert "trial 1: its measured output is refused, not learned from: plausible: y = " \
        in res.message and "above the plausible limit 5" in res.message, res.message
    assert "at sample" in res.message and list(res.metrics["iteration"]) == [0]
    assert len(_received(tmp_path)) == 2                   # trial 2 was never learned


def test_a_sweep_of_a_command_plant_gates_every_run(tmp_path):
    """Each of the sweep's runs is gated: the gain that learns a large input fails with
    the gate's reason, the gentle one completes; no run's program saw more than 0.3."""
    spec = _spec(tmp_path, "{amplitude: 0.3, clip: []}")
    r = CliRunner().invoke(app, ["sweep", str(spec), "law.gains.L=0.05,3", "-j", "1",
                                 "--out", str(tmp_path / "s"), "--no-plots"])
    assert r.exit_code in (0, 1), r.output
    table = pd.read_csv(tmp_path / "s" / "results.csv")
    assert list(table["status"]) == ["completed", "failed"], table.to_dict()
    got = _received(tmp_path)
    assert len(got) == 5 + 1 and max(np.abs(u).max() for u in got) <= 0.3


def test_validate_names_a_bad_safety_field_of_a_command_plant(tmp_path):
    spec = _spec(tmp_path, "{amplitude: 0.3,\n  rest: [0, 1],\n  plausible: {u: 1}}")
    r = CliRunner().invoke(app, ["validate", str(spec)])
    assert r.exit_code == 2
    lines = [line for line in r.output.splitlines() if "safety" in line]
    assert any(line.startswith(f"{spec}:13: safety.rest: expected one value or 1")
               for line in lines), r.output
    assert any(line.startswith(f"{spec}:14: safety.plausible.u: 'u' is not a channel "
                               "(channels: y)") for line in lines), r.output
    r = CliRunner().invoke(app, ["validate", str(spec), "safety={rest: 2, amplitude: 1}"])
    assert r.exit_code == 2 and "safety.rest: u rests at 2, beyond its amplitude limit 1" \
        in r.output


def test_a_simulated_plant_ignores_the_section_and_validate_says_so(tmp_path):
    spec = _spec(tmp_path, "{amplitude: 0.3, clip: []}")
    simulated = f"plant={MODEL}"
    exp = api.validate(spec, [simulated])
    assert any("a simulated plant's trials are not gated" in w for w in exp.warnings)
    res = ilcbench.simulate(spec, [simulated])
    assert res.status == "completed" and np.abs(res.trials["u"]).max() > 1.0
    assert not any("gated" in w for w in api.validate(spec).warnings)     # command: gated


# --- an FMU plant --------------------------------------------------------------------------

SERVO_FMU = '''
from pythonfmu import Fmi2Causality, Fmi2Slave, Real

RECORD = {record!r}


class gated_servo(Fmi2Slave):
    """y'' = -7 y' - 25 y + 2.5 u (RK4, 20 substeps); every input it is given is recorded."""

    author = "ilcbench tests"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.force, self.pos, self.vel = 0.0, 0.0, 0.0
        self.register_variable(Real("force", causality=Fmi2Causality.input))
        self.register_variable(Real("pos", causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        with open(RECORD, "a") as f:
            f.write(repr(self.force) + "\\n")
        n = 20
        dt = step_size / n
        f = lambda y, v: (v, -7.0 * v - 25.0 * y + 2.5 * self.force)
        for _ in range(n):
            y, v = self.pos, self.vel
            k1 = f(y, v)
            k2 = f(y + dt / 2 * k1[0], v + dt / 2 * k1[1])
            k3 = f(y + dt / 2 * k2[0], v + dt / 2 * k2[1])
            k4 = f(y + dt * k3[0], v + dt * k3[1])
            self.pos = y + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            self.vel = v + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        return True
'''


@pytest.fixture(scope="module")
def servo_fmu(tmp_path_factory):
    """The servo FMU built offline with PythonFMU, and the file its inputs go to."""
    pytest.importorskip("fmpy")
    pytest.importorskip("pythonfmu")
    where = tmp_path_factory.mktemp("fmu")
    record = where / "inputs.txt"
    # a name of its own: PythonFMU's FMUs share one interpreter in a process, where another
    # test's "servo" may be imported already
    (where / "gated_servo.py").write_text(SERVO_FMU.format(record=str(record)))
    try:
        build = subprocess.run([str(Path(sys.executable).parent / "pythonfmu"), "build",
                                "-f", "gated_servo.py"], cwd=where, capture_output=True,
                               text=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"PythonFMU could not build an FMU here: {exc}")
    if build.returncode != 0 or not (where / "gated_servo.fmu").exists():
        pytest.skip(f"PythonFMU could not build an FMU here: {build.stderr[-300:]}")
    return where / "gated_servo.fmu", record


def _fmu_spec(tmp_path: Path, fmu: Path, safety: str) -> Path:
    spec = tmp_path / "fmu.yaml"
    spec.write_text(f"""name: servo_fmu
plant:
  kind: fmu
  path: {fmu}
  inputs: [u]
  outputs: [y]
  variables: {{u: force, y: pos}}
  model: {{kind: transfer_function, num: [2.5], den: [1.0, 7.0, 25.0], h: 0.01}}
reference: {{kind: expression, position: ["0.5*(1 - cos(pi*t))"]}}
grid: {{T: 2.0, h: 0.01}}
law: {{kind: inverse_model, alpha: 0.5, filter: {{cutoff: 5.0}}}}
iterations: 3
safety: {safety}
""")
    return spec


def _fmu_inputs(record: Path) -> np.ndarray:
    return np.array([float(v) for v in record.read_text().split()]) if record.exists() \
        else np.zeros(0)


def _run_apart(spec: Path, out: Path):
    """``ilcbench run`` in a process of its own, read back: an FMU exported by PythonFMU
    embeds an interpreter that one process can hold for one such FMU only."""
    cli("run", spec, "--out", out, "--no-plots", "-q")
    return ilcbench.load_result(out)


def test_an_fmu_plant_passes_the_same_gates(tmp_path, servo_fmu):
    """The FMU's learned input reaches 7.8 at trial 2: against amplitude 6 refusing, the
    run fails there and the FMU never gets more than 6; clipping, every trial runs on the
    clipped input, recorded as a warning. (What else binding the FMU may send it, a unit
    step, is below the limit.)"""
    fmu, record = servo_fmu
    record.unlink(missing_ok=True)
    res = _run_apart(_fmu_spec(tmp_path, fmu, "{amplitude: 6.0, clip: []}"), tmp_path / "r")
    assert res.status == "failed" and res.exit_code == 1, res.message
    assert "trial 2: the safety gates refused its input, which was not sent: amplitude: u " \
        "exceeds 6" in res.message and len(res.max_errors) == 2
    sent = _fmu_inputs(record)
    assert len(sent) and 1.5 < np.abs(sent).max() <= 6.0        # trial 1's input, not 2's
    record.unlink(missing_ok=True)
    res = _run_apart(_fmu_spec(tmp_path, fmu, "{amplitude: 6.0}"), tmp_path / "c")
    assert res.status == "completed", res.message
    sent = _fmu_inputs(record)
    assert np.abs(sent).max() == pytest.approx(6.0) and np.abs(res.trials["u"]).max() <= 6.0
    assert any(w.startswith("safety: the amplitude gate clipped") for w in res.warnings)
    r = cli("validate", _fmu_spec(tmp_path, fmu, "{rate: {force: 1}}"))
    assert r.returncode == 2 and "safety.rate.force: 'force' is not a channel" in r.stderr

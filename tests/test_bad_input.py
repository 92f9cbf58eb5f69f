"""Bad input gets a clear error: exit 2 with ``file:line: field: message`` where there is a
spec file (a bad log: exit 2 naming the file and the column), never an internal error, a
traceback or a run of something else than what was written."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import config
from typer.testing import CliRunner

from ilcbench.cli import app

STATE_SPACE = """name: ss
plant:
  kind: state_space
  A: [[0.0, 1.0], [-4.0, -1.0]]
  B: [[0.0], [1.0]]
  C: [[1.0, 0.0]]
  D: 0.0
  h: 0.05
reference:
  kind: expression
  position: ["sin(pi*t)**2"]
grid: {T: 1.0, h: 0.05}
law:
  kind: one_step
  gains: {L: 3.0}
iterations: 2
"""
LINEAR = config("linear_discrete").read_text()
TRANSFER = """name: tf
plant:
  kind: transfer_function
  num: [25.0]
  den: [1.0, 7.0, 25.0]
  h: 0.05
  loop: continuous
  controller:
    num: [2.0, 1.0]
    den: [0.1, 1.0]
reference:
  kind: expression
  position: ["sin(pi*t)**2"]
grid: {T: 1.0, h: 0.05}
law:
  kind: one_step
  gains: {L: 3.0}
iterations: 2
"""
FILTERED = LINEAR.replace("    L: 3.0\n", "    L: 3.0\n  filter:\n    cutoff: 5.0\n")


pytestmark = pytest.mark.usefixtures("keep_signal_handlers")


def invoke(*args):
    r = CliRunner().invoke(app, [str(a) for a in args])
    assert "internal error" not in r.output and "Traceback" not in r.output, r.output
    return r


def refused(tmp_path, text, field, message, *overrides, command="validate"):
    """The spec is refused, exit 2, with exactly one line ``spec.yaml:LINE: FIELD: ...``
    containing ``message``, LINE the line of the field's own key (its last)."""
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    args = [command, path, *overrides] + (["--out", tmp_path / "run"] if command == "run"
                                          else [])
    r = invoke(*args)
    assert r.exit_code == 2, r.output
    key = field.split(".")[-1].split("[")[0]
    line = [i for i, t in enumerate(text.splitlines(), 1)
            if t.strip().startswith(f"{key}:")][-1]     # a controller's num: after the plant's
    where = f"override '{overrides[0]}'" if overrides else f"{path}:{line}"
    hits = [t for t in r.output.splitlines() if t.startswith(f"{where}: {field}: ")]
    assert len(hits) == 1 and message in hits[0], (where, field, r.output)
    return hits[0]


# --- 12a: every matrix of a linear plant has a shape that fits the others ---------------------


@pytest.mark.parametrize("field,value,message", [
    ("D", "[[0.0, 0.0, 1.0]]", "must be 1x1 (C's 1 outputs x B's 1 inputs), or a number for "
                               "every entry; got 1x3"),
    ("D", "[[0.0], [0.0]]", "must be 1x1"),
    ("A", "[[0.0, 1.0], [-4.0]]", "must be a non-empty square matrix, states x states; got "
                                  "rows of 2, 1 entries"),
    ("A", "[]", "got an empty list"),
    ("B", "[[0.0], [1.0], [2.0]]", "must be 2 x inputs (a row for each of A's 2 states); got "
                                   "3x1"),
    ("B", "[[]]", "got 1x0"),
    ("C", "[[1.0, 0.0, 0.0]]", "must be outputs x 2 (a column for each of A's 2 states); got "
                               "1x3"),
    ("model_B", "[[1.0]]", "must be 2x1 (A's 2 states x B's 1 inputs); got 1x1"),
    ("model_C", "[[1.0, 0.0], [0.0, 1.0]]", "must be 1x2 (C's 1 outputs x A's 2 states); "
                                            "got 2x2"),
    ("model_A", "[[0.0, 1.0, 0.0], [-4.0, -1.0, 0.0], [0.0, 0.0, -1.0]]",
     "has 3 states, A 2: a model of another order needs its own model_B (3x1) and model_C "
     "(1x3)"),
    ("Br", "[[1.0]]", "must be 2x1 (A's 2 states x C's 1 outputs"),
])
def test_a_state_space_matrix_of_the_wrong_shape_is_located(tmp_path, field, value, message):
    """Issue 12a: a D of the wrong shape ran (numpy broadcast it); every other misfit was
    named at the plant's line, not at the field's."""
    text = STATE_SPACE.replace("  D: 0.0\n", "" if field == "D" else "  D: 0.0\n")
    old = f"  {field}: "
    if old in text:
        start = text.index(old)
        text = text[:start] + f"  {field}: {value}\n" + text[text.index("\n", start) + 1:]
    else:
        text = text.replace("  h: 0.05\n", f"  {field}: {value}\n  h: 0.05\n")
    refused(tmp_path, text, f"plant.{field}", message)


def test_a_model_of_another_order_with_its_own_matrices_is_valid(tmp_path):
    text = STATE_SPACE.replace("  h: 0.05\n", "  model_A: [[-1.0]]\n  model_B: [[1.0]]\n"
                               "  model_C: [[1.0]]\n  h: 0.05\n")
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    r = invoke("validate", path)
    assert r.exit_code == 0, r.output


@pytest.mark.parametrize("field,value,message", [
    ("D", "[[0.0, 0.0, 1.0]]", "must be 1x1"),
    ("D", "[1.0, 2.0]", "got a list of 2"),
    ("A", "[[0.6, 0.1], [0.1]]", "got rows of 2, 1 entries"),
    ("B", "[0.2, 0.1, 0.3]", "must be 2 x inputs"),
    ("C", "[[1.0, 0.0, 0.0]]", "must be outputs x 2"),
    ("model_A", "[[1.0]]", "must be 2x2 like A (the model shares C and D); got 1x1"),
    ("model_B", "[[1.0, 2.0], [3.0, 4.0]]", "must be 2x1"),
])
def test_a_linear_plant_matrix_of_the_wrong_shape_is_located(tmp_path, field, value, message):
    text = LINEAR.replace("  C: [[1.0, 0.0]]\n", f"  C: [[1.0, 0.0]]\n  {field}: {value}\n") \
        if field not in ("A", "B", "C") else LINEAR
    if field in ("A", "B", "C"):
        start = text.index(f"  {field}: ")
        text = text[:start] + f"  {field}: {value}\n" + text[text.index("\n", start) + 1:]
    refused(tmp_path, text, f"plant.{field}", message)


# --- 12b: a closed loop needs a controller it can sample -------------------------------------


@pytest.mark.parametrize("num,den,field,message", [
    ("[]", "[]", "plant.controller.num", "C(s)'s numerator is empty: a zero controller closes "
                                         "no loop"),
    ("[0.0]", "[1.0]", "plant.controller.num", "C(s)'s numerator is zero"),
    ("[1.0]", "[]", "plant.controller.den", "C(s)'s denominator is empty"),
    ("[1.0]", "[0.0, 0.0]", "plant.controller.den", "C(s)'s denominator is zero"),
    ("[1.0]", "[1.0e-310, 1.0]", "plant.controller.den", "the leading coefficient 1e-310 is "
                                                         "subnormal"),
    ("[1.0, 2.0, 3.0]", "[1.0]", "plant.controller.num", "C(s) is improper (numerator degree "
                                                         "2 > denominator degree 0)"),
])
@pytest.mark.parametrize("loop", ["continuous", "digital"])
def test_a_degenerate_controller_is_located(tmp_path, num, den, field, message, loop):
    """Issue 12b: ``loop: continuous`` with an empty controller ran (exit 0); a zero
    denominator was blamed on the plant's den."""
    text = (TRANSFER.replace("    num: [2.0, 1.0]", f"    num: {num}")
            .replace("    den: [0.1, 1.0]", f"    den: {den}")
            .replace("loop: continuous", f"loop: {loop}"))
    refused(tmp_path, text, field, message, command="run")


def test_a_controller_without_num_or_den_and_inject_without_a_controller(tmp_path):
    text = TRANSFER.replace("    den: [0.1, 1.0]\n", "")
    refused(tmp_path, text, "plant.controller", "a controller needs num and den (C(s) = "
                                                "num/den in s, highest power first); den "
                                                "missing")
    text = TRANSFER.replace("  loop: continuous\n  controller:\n    num: [2.0, 1.0]\n"
                            "    den: [0.1, 1.0]\n", "  inject: reference\n")
    refused(tmp_path, text, "plant.inject", "inject: reference puts the learning signal into "
                                            "a closed loop: give a controller")


def test_a_controller_on_a_mimo_plant_says_its_size(tmp_path):
    text = (TRANSFER.replace("  num: [25.0]\n", "  num: [[[1.0], [2.0]]]\n")
            .replace("  den: [1.0, 7.0, 25.0]\n", "  den: [[[1.0, 1.0], [1.0, 2.0]]]\n"))
    refused(tmp_path, text, "plant.controller", "a feedback controller closes SISO loops "
                                                "only; the plant has 2 inputs and 1 outputs")


# --- 12c: a learning filter one can divide by, finite and stable -----------------------------


@pytest.mark.parametrize("design,field,message", [
    ("{b: [1.0], a: [1.0e-310, 0.5]}", "a", "a[0] must be non-zero and not subnormal (too "
                                            "small to divide by); got 1e-310"),
    ("{b: [1.0, 2.0], a: [1.0e-310, 1.0e-310]}", "a", "got 1e-310"),
    ("{b: [1.0], a: [0.0, 1.0]}", "a", "a[0] must be non-zero"),
    ("{sos: [[1.0, 0.0, 0.0, 1.0e-310, 0.1, 0.0]]}", "sos", "section 0 has a0 = 1e-310"),
    ("{sos: [[1.0e-310, 0.0, 0.0, 1.0, 0.1, 0.0]]}", "sos", "the numerators are zero"),
    ("{s: {num: [1.0], den: [1.0e-310, 1.0]}}", "s", "the denominator's leading coefficient "
                                                     "1e-310 is subnormal"),
    ("{s: {num: [1.0], den: [1.0, 1.0e+300]}}", "s", "the filter cannot be designed at h = "
                                                     "0.01 s"),
    ("{s: {num: [1.0e-310], den: [1.0, 1.0]}}", "s", "Q = 0 learns nothing"),
    ("{fir: [1.0e-310]}", "fir", "the numerator is empty or zero"),
    ("{b: [1.0, 1.0e+308], a: [1.0e-300]}", "b", "the filter's coefficients are not finite "
                                                 "once normalised"),
    ("{cutoff: 1.0e-300}", "cutoff", "the filter is unstable at h = 0.01 s: a pole at |z| = 1"
                                     " >= 1 (the cut-off is too low for h"),
    ("{b: [1.0], a: [1.0, -2.0]}", "a", "the filter is unstable at h = 0.01 s: a pole at |z| "
                                        "= 2 >= 1"),
])
def test_a_filter_one_cannot_divide_by_is_located(tmp_path, design, field, message):
    """Issue 12c: a denormal a0 (of b/a, a section or Q(s)) ended in LinAlgError; an all
    but zero numerator ran as a filter that learns nothing; a too low cut-off was blamed on
    'a'."""
    text = FILTERED.replace("  filter:\n    cutoff: 5.0\n", f"  filter: {design}\n")
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    r = invoke("run", path, "--out", tmp_path / "run")
    assert r.exit_code == 2, r.output
    line = next(i for i, t in enumerate(text.splitlines(), 1) if "filter:" in t)
    assert f"{path}:{line}: law.filter.{field}: " in r.output and message in r.output, \
        r.output


# --- 12d: a log's columns are real numbers --------------------------------------------------


def test_a_complex_log_column_is_a_bad_log(tmp_path):
    """Issue 12d: an HDF5 log whose y is complex was read as its real part (numpy's
    ComplexWarning) and recorded, or refused by a gate (exit 1): it is a bad log, exit 2,
    naming the column, and the session records nothing."""
    h5py = pytest.importorskip("h5py")
    session = tmp_path / "S"
    r = invoke("session", "start", config("machine_rehearsal"), "--out", session)
    assert r.exit_code == 0, r.output
    t = np.arange(-0.5, 2.5001, 0.001)
    log = tmp_path / "log.h5"
    with h5py.File(log, "w") as f:
        f["t"] = t
        f["y"] = 0.5 * (1 - np.cos(np.pi * np.clip(t, 0, 2))) + 0.1j
        f["trigger"] = ((t >= 0) & (t <= 2)).astype(float)
    r = invoke("session", "record", session, log, "--t0", "0")
    assert r.exit_code == 2, r.output
    assert "column 'y' is complex-valued (row 1: 0.1j); a log's columns are real numbers" \
        in r.output, r.output
    assert "ComplexWarning" not in r.output
    r = invoke("session", "status", session)
    assert "waiting for trial 0" in r.output, r.output

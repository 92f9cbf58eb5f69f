"""Issue 4: every bad input is a clear error; no run loses data; Ctrl-C and kill -9."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from conftest import ROOT, cli, config, read_json, write_spec

from ilcbench import api
from ilcbench.errors import SpecError
from ilcbench.spec.expressions import ExpressionError, compile_expression

GOOD = config("wang_anticipatory").read_text()
DELCHEV = config("delchev_pdp").read_text()


@pytest.mark.parametrize("base, old, new, field, words", [
    (GOOD, "T: 3.0", "T: 0", "grid.T", "greater than 0"),
    (GOOD, "h: 0.05", "h: -0.05", "grid.h", "greater than 0"),
    (GOOD, "saturation: 5.0", "saturation: 0", "law.saturation", "greater than 0"),
    (GOOD, "saturation: 5.0", "saturation: .inf", "law.saturation", "finite number"),
    (GOOD, "T: 3.0", "T: .nan", "grid.T", "finite number"),
    (GOOD, "  model: estimated", "  model: nosuch", "plant.model", "unknown parameter set"),
    (GOOD, "kind: single_link", "kind: single_lnk", "plant.kind", "did you mean 'single_link'"),
    (GOOD, "kind: wang_single_link", "kind: delchev", "reference.kind", "prescribes 2"),
    (GOOD, "L: [[2.0, 2.0]]", "L: [[2.0], [2.0]]", "law.gains.L", "must be 1x2"),
    (GOOD, "  u0: 0.0", "  u0: [0, 1]", "law", "u0: expected a scalar or 1 values"),
    (GOOD, "h: 0.05", "h: 100", "grid", "longer than the trial"),
    (GOOD, "h: 0.05", "h: 1.0e-9", "grid", "the limits are"),
    (GOOD, "seed: 0", "seed: -1", "seed", "greater than or equal to 0"),
    (GOOD, "seed: 0", "noise: {output: {bound: -1}}\nseed: 0", "noise.output",
     "noise bounds must be >= 0"),
    (GOOD, "seed: 0", "noise: {output: {bound: [1, 2, 3]}}\nseed: 0", "noise.output.bound",
     "expected a scalar or 2 values"),
    (GOOD, "  kind: none", "  kind: pd\n  kp: [1, 2]", "feedback.kp",
     "expected a scalar or 1 values"),
    (DELCHEV, "inertia_at: previous", "inertia_at: later", "law.inertia_at",
     "Input should be 'previous' or 'current'"),
    (DELCHEV, "  actual: standard", "  actual: standard\n  overrides: {actual: {alpa: 1}}",
     "plant.overrides.actual.alpa", "did you mean 'alpha'"),
    (DELCHEV, "  actual: standard", "  actual: standard\n  overrides: {actual: {chi: -1}}",
     "plant.actual", "not positive definite"),
])
def test_bad_values_are_spec_errors(tmp_path, base, old, new, field, words):
    assert old in base
    path = write_spec(tmp_path, base.replace(old, new, 1))
    with pytest.raises(SpecError) as info:
        api.prepare(path)
    msgs = info.value.problems
    assert any(f": {field}" in m and words in m for m in msgs), msgs
    assert all(m.startswith(f"{path}:") for m in msgs)


def test_delta_must_be_whole_grid_steps(tmp_path):
    path = write_spec(tmp_path, GOOD.replace("kind: sampled_data", "kind: anticipatory\n"
                                             "  delta: 0.07"))
    with pytest.raises(SpecError, match=r"law\.delta: delta = 0\.07 s must be a whole number"):
        api.prepare(path)
    path = write_spec(tmp_path, GOOD.replace("kind: sampled_data", "kind: anticipatory\n"
                                             "  delta: 4.0"))
    with pytest.raises(SpecError, match="longer than the trial"):
        api.prepare(path)


@pytest.mark.parametrize("text", [
    "__import__('os').system('true')", "t.__class__", "open('x')", "[x for x in t]",
    "(lambda: 1)()", "sin.__globals__", "t if t else t", "'a'*3", "getattr(t, 'shape')",
    "sin(t, out=t)", "exp(10)**exp(10)", "9**9**9**9", "t**2000"])
def test_expressions_cannot_break_out(text):
    with pytest.raises(ExpressionError):
        compile_expression(text)(np.linspace(0, 1, 5))


@pytest.mark.parametrize("text, value", [("2**3 + t", 8.5), ("max(t, 1)", 1.0),
                                         ("where(t < 1, sin(pi*t), 0)", 1.0)])
def test_expressions_evaluate_what_they_say(text, value):
    assert compile_expression(text)(np.array([0.5]))[0] == pytest.approx(value)


def test_expression_errors_in_specs(tmp_path):
    text = GOOD.replace("kind: wang_single_link",
                        "kind: expression\n  position: ['os.system(1)']")
    path = write_spec(tmp_path, text)
    with pytest.raises(SpecError, match=r"reference\.position: only calls to .* are allowed"):
        api.prepare(path)


def test_non_finite_reference_is_a_spec_error(tmp_path):
    text = GOOD.replace("kind: wang_single_link",
                        "kind: expression\n  position: ['1/(t - 1)']")
    with pytest.raises(SpecError, match=r"reference: the reference's position is not finite "
                                        r"at t = 1 s"):
        api.prepare(write_spec(tmp_path, text))


def test_unwritable_output_is_a_clear_error():
    proc = cli("run", config("wang_discrete"), "--out", "/dev/null/run", "--no-plots")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "cannot write results to '/dev/null/run'" in proc.stderr


def test_state_blow_up_in_the_kernel_is_divergence(run):
    r = run("wang_anticipatory", "law.saturation=null", "law.gains.L=[[1e60, 1e60]]",
            "stop.divergence=1e300")
    assert r.status == "diverged" and "non-finite" in r.message and r.exit_code == 1
    with h5py.File(r.path / "trials.h5") as f:
        for name in f["iterations"]:
            assert np.all(np.isfinite(f["iterations"][name][()]))
        assert f["iterations"]["x"].shape[0] == len(r.max_errors) == \
            read_json(r.path / "meta.json")["iterations_completed"]


def _long_run(out, iterations=100000):
    """A run that takes long enough to interrupt: Delchev, many iterations."""
    env = dict(os.environ)
    return subprocess.Popen([sys.executable, "-m", "ilcbench.cli", "run",
                             str(config("delchev_pdp_matched")), f"iterations={iterations}",
                             "--out", str(out), "--no-plots", "-q"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_iterations(out, n, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            if read_json(out / "meta.json")["iterations_completed"] >= n:
                return
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            pass
        time.sleep(0.1)
    raise AssertionError("the run did not progress")


def test_ctrl_c_leaves_consistent_files_and_exits_130(tmp_path):
    out = tmp_path / "int"
    proc = _long_run(out)
    _wait_for_iterations(out, 3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    meta, summary = read_json(out / "meta.json"), read_json(out / "summary.json")
    assert meta["status"] == summary["status"] == "interrupted"
    n = meta["iterations_completed"]
    with h5py.File(out / "trials.h5") as f:
        assert f["iterations"]["e"].shape[0] == n >= 3
    metrics = (out / "metrics.csv").read_text().strip().splitlines()
    assert len(metrics) == n + 1
    assert "interrupted" in err


def test_kill_9_leaves_a_readable_hdf5_with_every_completed_iteration(tmp_path):
    out = tmp_path / "kill"
    proc = _long_run(out)
    _wait_for_iterations(out, 4)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    with h5py.File(out / "trials.h5", "r", libver="latest", swmr=True) as f:
        k = f["iterations"]["e"].shape[0]
        e = f["iterations"]["e"][()]
        assert k >= 4 and np.all(np.isfinite(e))
        assert f["iterations"]["x"].shape[0] == k
    for name in ("meta.json", "spec.yaml"):
        assert (out / name).read_text()      # whole files, never half written
    json.loads((out / "meta.json").read_text())


def test_memory_stays_bounded_by_one_iteration(tmp_path):
    """10^6 samples per trial: peak memory does not grow with the number of iterations."""
    code = """
import resource, sys
from ilcbench import api
api.run(sys.argv[1], ["grid.N=1000000", "grid.h=null", "grid.T=100", f"iterations={sys.argv[2]}"],
        out=sys.argv[3], plots=False)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""
    peaks = []
    for i, iterations in enumerate((1, 6)):
        out = subprocess.run([sys.executable, "-c", code, str(config("linear_discrete")),
                              str(iterations), str(tmp_path / f"m{i}")], capture_output=True,
                             text=True, cwd=ROOT, timeout=600)
        assert out.returncode == 0, out.stderr
        peaks.append(int(out.stdout.split()[-1]) / 1024)   # MiB
    assert peaks[1] - peaks[0] < 0.25 * peaks[0], peaks
    with h5py.File(tmp_path / "m1" / "trials.h5") as f:
        assert f["iterations"]["e"].shape == (7, 1000001, 1)


@pytest.mark.parametrize("gain", ["1e300", "1e308"])
def test_no_file_holds_a_non_finite_number(tmp_path, gain):
    """An overflowing plant diverges; summary.json and meta.json are strict JSON and
    metrics.csv holds finite numbers only."""
    from ilcbench import api

    r = api.run(config("linear_discrete"), [f"plant.B=[[{gain}],[0.1]]",
                                             "stop.divergence=null"], out=tmp_path / "r",
                plots=False)
    assert r.status == "diverged"

    def refuse(constant):
        raise ValueError(constant)

    for name in ("summary.json", "meta.json"):
        json.loads((tmp_path / "r" / name).read_text(), parse_constant=refuse)
    text = (tmp_path / "r" / "metrics.csv").read_text().lower()
    assert "inf" not in text and "nan" not in text


def test_an_overflowing_norm_is_computed_or_stops_the_run():
    import numpy as np

    from ilcbench.simulation.metrics import iteration_metrics

    e = np.full((3, 2), 1e200)
    row = iteration_metrics(e, ["a", "b"], [0, 1])
    assert row["max_error"] == pytest.approx(np.sqrt(2) * 1e200, rel=1e-12)
    assert row["rms_error"] == pytest.approx(np.sqrt(2) * 1e200, rel=1e-12)


def test_check_never_draws_a_verdict_from_a_non_finite_number(tmp_path):
    from conftest import cli

    r = cli("check", config("linear_discrete"), "plant.B=[[1e308],[0.1]]",
            "plant.A=[[1e308,0],[0,1]]", "--plot-dir", tmp_path)
    assert r.returncode == 1 and "not established" in r.stdout and "Traceback" not in r.stderr
    r = cli("check", config("delchev_pdp"), "--box-position", "nan", "--plot-dir", tmp_path)
    assert r.returncode == 2 and "give a finite number" in r.stderr


@pytest.mark.parametrize("spec", [42, [1, 2], None, 3.5, object()])
def test_the_python_api_raises_ilcbenchs_own_errors(spec):
    import ilcbench
    from ilcbench import api
    from ilcbench.errors import UsageError

    with pytest.raises(UsageError, match="a spec is a path"):
        ilcbench.simulate(spec)
    with pytest.raises(UsageError, match="a spec is a path"):
        api.check(spec)


def test_a_deep_dict_and_a_string_as_overrides():
    import ilcbench
    from ilcbench.errors import SpecError, UsageError

    deep = node = {}
    for _ in range(5000):
        node["a"] = {}
        node = node["a"]
    with pytest.raises(SpecError, match="nested too deeply"):
        ilcbench.simulate(deep)
    res = ilcbench.simulate(config("linear_discrete"), "iterations=2")   # one override
    assert len(res.max_errors) == 3
    with pytest.raises(UsageError, match="a list of KEY=VALUE strings"):
        ilcbench.simulate(config("linear_discrete"), [3])


@pytest.mark.parametrize("args, words", [
    (["plant={kind: transfer_function, num: [[[1], [1]], [[1]]], den: [[[1, 1], [1, 1]], "
      "[[1, 1]]], h: 0.05}"], "the same number of entries"),
    (["plant={kind: state_space, A: [], B: [], C: [], h: 0.05}"],
     "plant.A: must be a non-empty square matrix"),
])
def test_shapes_a_user_can_type_are_exit_2(args, words):
    r = cli("validate", config("linear_discrete"), *args)
    assert r.returncode == 2 and words in r.stderr and "internal error" not in r.stderr


def test_a_list_as_a_key_and_a_garbage_study_table(tmp_path):
    spec = write_spec(tmp_path, "name: k\n? [a, b]\n: 1\n")
    r = cli("validate", spec)
    assert r.returncode == 2 and ":2: (top level): a key must be a name, not a list" in r.stderr
    from ilcbench import api
    from ilcbench.campaign import executors

    api.tune(config("linear_discrete"), ["law.gains.L=0.5:4"], fixed=["iterations=1"],
             trials=1, out=tmp_path / "t", executor=executors.Inline())
    (tmp_path / "t" / "trials.csv").write_bytes(b"\xff\xfe\x00garbage\x00\n")
    r = cli("report", tmp_path / "t", "--out", tmp_path / "rep")
    assert r.returncode == 1 and "trials.csv: damaged" in r.stderr


def test_an_overflow_prints_no_raw_numpy_warning(tmp_path):
    r = cli("run", config("linear_discrete"), "plant.B=[[1e300],[0.1]]", "--out",
            tmp_path / "r", "--no-plots", "-q")
    assert r.returncode == 1 and "RuntimeWarning" not in r.stderr and "site-packages" not in \
        r.stderr, r.stderr

"""Constrained ILC: a QP per iteration (OSQP). Without constraints it is the norm-optimal
law; with them every bound holds; infeasibility is a failed run or, soft, a completed one."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import cli, write_spec

from ilcbench import api
from ilcbench.errors import SpecError

SPEC = """
name: con
plant: {kind: transfer_function, num: [25.0], den: [1.0, 7.0, 25.0], h: 0.02}
reference: {kind: expression, position: ["sin(pi*t)**2"]}
grid: {T: 1.0, h: 0.02}
law: {kind: constrained, weights: {error: 1.0, change: 0.01}}
iterations: 6
"""


def run(tmp_path, law, name="s.yaml", **kw):
    return api.simulate(write_spec(tmp_path, SPEC.replace(
        "{kind: constrained, weights: {error: 1.0, change: 0.01}}", law), name), **kw)


def test_without_bounds_it_is_norm_optimal(tmp_path):
    qp = run(tmp_path, "{kind: constrained, weights: {error: 1.0, change: 0.01}}")
    no = run(tmp_path, "{kind: norm_optimal, weights: {error: 1.0, change: 0.01}}", "n.yaml")
    np.testing.assert_allclose(qp.columns["norm_error"], no.columns["norm_error"], rtol=1e-12)
    assert qp.condition.verdict == no.condition.verdict == "satisfied"
    # bounds that never bind: OSQP's solution, to its tolerance
    loose = run(tmp_path, "{kind: constrained, weights: {error: 1.0, change: 0.01}, bounds: "
                          "{input: 100.0}}", "l.yaml")
    np.testing.assert_allclose(loose.columns["norm_error"], no.columns["norm_error"], rtol=1e-5)


def test_every_bound_holds_and_the_error_does_not_rise(tmp_path):
    law = ("{kind: constrained, weights: {error: 1.0, change: 0.001}, bounds: {input: [-0.2, "
           "1.05], rate: 4.0, output: 1.02}}")
    res = run(tmp_path, law)
    u = res.trials["u"][1:, :-1, 0]          # the learned inputs (sample N reaches no output)
    y = res.trials["y"][1:, 1:, 0]
    tol = 1e-6
    assert u.min() >= -0.2 - tol and u.max() <= 1.05 + tol
    assert np.abs(np.diff(u, axis=1)).max() / 0.02 <= 4.0 + tol
    assert np.abs(y).max() <= 1.02 + tol          # model = plant: the prediction is the trial
    assert np.any(np.isclose(u, 1.05, atol=1e-4)) or np.any(np.isclose(np.abs(np.diff(
        u, axis=1)) / 0.02, 4.0, atol=1e-3))   # a bound is active: the test bites
    norms = np.asarray(res.columns["norm_error"])
    assert np.all(np.diff(norms) <= 1e-9 * norms[0])
    assert "without its constraints" in res.condition.reason


def test_infeasible_is_a_failed_run_and_soft_completes(tmp_path):
    hard = ("{kind: constrained, weights: {error: 1.0, change: 0.01}, bounds: {input: 0.01, "
            "output: [0.5, 2.0]}}")
    res = run(tmp_path, hard)
    assert res.status == "failed" and "primal infeasible" in res.message
    assert len(res.columns["max_error"]) == 1             # trial 0 is kept
    path = write_spec(tmp_path, SPEC.replace(
        "{kind: constrained, weights: {error: 1.0, change: 0.01}}", hard), "h.yaml")
    out = cli("run", str(path), "--out", str(tmp_path / "runs"), "--no-plots")
    assert out.returncode == 1 and "Traceback" not in out.stderr
    soft = run(tmp_path, hard.replace("}}", "}, soft: 100.0}"), "soft.yaml")
    assert soft.status == "completed"


@pytest.mark.parametrize("bounds, words", [
    ("{input: [1.0, -1.0]}", "lo < hi"),
    ("{input: -1.0}", "must be > 0"),
    ("{input: [1.0, 2.0, 3.0]}", "[lo, hi]"),
])
def test_bad_bounds_are_spec_errors(tmp_path, bounds, words):
    path = write_spec(tmp_path, SPEC.replace("change: 0.01}}", f"change: 0.01}}, bounds: "
                                                               f"{bounds}}}"))
    with pytest.raises(SpecError) as info:
        api.validate(path)
    assert "law.bounds.input" in info.value.problems[0] and words in info.value.problems[0]
    assert cli("validate", str(path)).returncode == 2

"""Model-based laws and their check at any trial length: the recursive forms against the
dense lifted ones (the reference) to round-off, and the structured check against the dense
check; relative degree and the printed digits of a verdict."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import cli, write_spec

from ilcbench import api
from ilcbench.analysis import against_one, lifted_condition, structured_condition
from ilcbench.lifted import Model, NormOptimal, adjoint, apply, invert

TF = """
name: long
plant: {kind: transfer_function, num: [12047.2], den: [1.0, 45.8, 1694.6, 12047.2], h: 0.01,
        model_num: [11000.0], model_den: [1.0, 45.8, 1694.6, 11000.0]}
reference: {kind: expression, position: ["sin(pi*t)**2"]}
grid: {T: 1.5, h: 0.01}
law: LAW
iterations: 4
stop: {divergence: null}
"""


def _dense(N, nx=3, nu=2, ny=2, varying=False, seed=0):
    rng = np.random.default_rng(seed)
    shape = (N,) if varying else ()
    A = 0.3 * rng.normal(size=shape + (nx, nx))
    B, C = rng.normal(size=shape + (nx, nu)), rng.normal(size=shape + (ny, nx))
    model = Model(A, B, C, N)
    P = np.zeros((N * ny, N * nu))       # y_{i+1} = C_{i+1} x_{i+1}, x_{j+1} = A_j x_j + B_j u_j
    for j in range(N):
        x = model.B[j if varying else 0]
        for i in range(j, N):
            P[i * ny:(i + 1) * ny, j * nu:(j + 1) * nu] = model.C[i if varying else 0] @ x
            if i + 1 < N:
                x = model.A[i + 1 if varying else 0] @ x
    return model, P


@pytest.mark.parametrize("varying", [False, True])
def test_recursions_are_the_lifted_matrix(varying):
    model, P = _dense(40, varying=varying)
    rng = np.random.default_rng(1)
    u, e = rng.normal(size=(40, 2)), rng.normal(size=(40, 2))
    np.testing.assert_allclose(apply(model, u).ravel(), P @ u.ravel(), atol=1e-10)
    np.testing.assert_allclose(adjoint(model, e).ravel(), P.T @ e.ravel(), atol=1e-10)
    w, r, s = 2.0, 0.05, 0.01
    want = np.linalg.solve(w * P.T @ P + (r + s) * np.eye(80), w * P.T @ e.ravel() - s * u.ravel())
    np.testing.assert_allclose(NormOptimal(model, w, r, s).solve(e, u).ravel(), want, atol=1e-9)
    y = rng.normal(size=(40, 2))
    np.testing.assert_allclose(NormOptimal(model, w, r, s).inverse(y).ravel(), np.linalg.solve(
        w * P.T @ P + (r + s) * np.eye(80), y.ravel()), atol=1e-9)


def test_inverse_recursion_solves_the_triangular_system():
    model, P = _dense(30, nu=1, ny=1)
    e = np.random.default_rng(2).normal(size=(30, 1))
    du = invert(model, e, 1)
    np.testing.assert_allclose(P @ du.ravel(), e.ravel(), atol=1e-8)


@pytest.mark.parametrize("law", [
    "{kind: norm_optimal, weights: {change: 0.01, input: 0.001}, method: M}",
    "{kind: norm_optimal, form: ql, weights: {change: 0.01}, method: M}",
    "{kind: inverse_model, alpha: 0.7, regularisation: 1e-3, filter: {cutoff: 5, ends: even}, "
    "method: M}",
])
def test_recursive_laws_equal_the_lifted_ones(tmp_path, law):
    runs = [api.simulate(write_spec(tmp_path, TF.replace("LAW", law.replace("M", m)), f"{m}.yaml"))
            for m in ("lifted", "recursive")]
    np.testing.assert_allclose(runs[1].columns["norm_error"], runs[0].columns["norm_error"],
                               rtol=1e-9)


def test_exact_inverse_recursion_on_a_minimum_phase_plant(tmp_path):
    spec = TF.replace("[12047.2], den: [1.0, 45.8, 1694.6, 12047.2]", "[5.0], den: [1.0, 5.0]")
    spec = spec.replace("model_num: [11000.0], model_den: [1.0, 45.8, 1694.6, 11000.0]",
                        "model_num: [4.5], model_den: [1.0, 5.0]")
    runs = [api.simulate(write_spec(tmp_path, spec.replace(
        "LAW", f"{{kind: inverse_model, alpha: 0.8, method: {m}}}"), f"{m}.yaml"))
        for m in ("lifted", "recursive")]
    np.testing.assert_allclose(runs[1].columns["norm_error"], runs[0].columns["norm_error"],
                               rtol=1e-9)


@pytest.mark.parametrize("law", [
    "{kind: norm_optimal, weights: {change: 0.01, input: 0.001}, method: recursive}",
    "{kind: norm_optimal, weights: {change: 1.0}, method: recursive}",
    "{kind: gradient, beta: 0.5}",
])
def test_structured_check_equals_the_dense_check(tmp_path, law):
    exp = api.validate(write_spec(tmp_path, TF.replace("LAW", law)))
    dense, structured = lifted_condition(exp), structured_condition(exp, 3000)
    assert structured.details["structured"]
    if structured.details["exact"]:
        assert structured.value == pytest.approx(dense.value, rel=1e-7)
        assert structured.verdict == dense.verdict
    else:                       # a cluster at the top: a lower bound, never a false verdict
        assert structured.value <= dense.value * (1 + 1e-9)
        assert structured.verdict != "satisfied"


def test_twenty_thousand_samples_run_and_check(tmp_path):
    """Norm-optimal on a 20,000-sample trial (a 20000 x 20000 lifted matrix would be 3.2 GB):
    the recursive form runs, learns, and its check is a verdict, not 'too large'."""
    import tracemalloc

    spec = TF.replace("LAW", "{kind: norm_optimal, weights: {change: 0.01, input: 1e-4}}")
    spec = spec.replace("T: 1.5", "T: 200.0").replace("iterations: 4", "iterations: 2")
    tracemalloc.start()
    res = api.simulate(write_spec(tmp_path, spec))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert res.status == "completed" and peak < 500 * 2**20
    assert res.columns["norm_error"][-1] < 0.5 * res.columns["norm_error"][0]
    assert res.condition.verdict == "satisfied" and res.condition.details["structured"]


REL2 = """
name: rd2
plant: {kind: linear, time: discrete, A: [[0.5, 1.0], [0.0, 0.6]], B: [[0.0], [1.0]],
        C: [[1.0, 0.0]]}
reference: {kind: expression, position: ["sin(pi*t)**2"]}
grid: {T: 1.0, h: 0.02}
law: {kind: q_filtered, gains: {L: 0.5}, lookahead: 2}
iterations: 40
"""


def test_relative_degree_two_is_evaluated_on_the_reachable_samples(tmp_path):
    """CB = 0: y_1 is out of every input's reach; the law converges on y_2..y_N (rho = 0.5,
    not the 1 of the unreachable sample), and the run agrees."""
    path = write_spec(tmp_path, REL2)
    c = api.check(path)
    assert c.details["relative_degree"] == 2
    assert c.details["spectral_radius"] == pytest.approx(0.5, abs=1e-9)
    assert c.verdict == "asymptotic only" and "no input reaches y_1" in c.reason
    res = api.simulate(path, ["iterations=120", "storage.trajectories=first_last"])
    e = res.trials["e"]
    assert np.abs(e[-1, 2:]).max() < 1e-6 * np.abs(e[0, 2:]).max()
    assert e[-1, 1, 0] == pytest.approx(e[0, 1, 0])      # y_1 is what x0 makes it


def test_values_print_with_the_digits_that_decide_them(tmp_path):
    assert against_one(0.9999999976316) == "0.99999999763 (margin 2.4e-09)"
    assert against_one(1.5) == "1.5 (margin -0.5)"
    assert against_one(1.0) == "1 (exactly 1)"
    out = cli("check", str(write_spec(tmp_path, REL2)))
    assert "spectral radius: 0.5" in out.stdout and "margin" in out.stdout


SERVO = """
name: servo
plant: {kind: transfer_function, num: [25.0], den: [1.0, 7.0, 25.0], h: 0.02}
reference: {kind: expression, position: ["sin(pi*t)**2"]}
grid: {T: 1.0, h: 0.02}
law: {kind: norm_optimal, weights: {change: 0.1}}
iterations: 2
"""


def test_robust_frequency_test_over_plausible_plants(tmp_path):
    """--vary: the law as designed on each plant; the nominal one reproduces the frequency
    test, a far-off gain fails it, and the command says so (exit 1) and draws them."""
    path = write_spec(tmp_path, SERVO)
    c = api.check(path, vary=["plant.num=[25.0],[60.0]"], plot_dir=tmp_path / "plots")
    robust = c.details["robust"]
    assert robust["plants"]["num=[25.0]"]["sup"] == pytest.approx(c.details["frequency"]["sup"])
    assert robust["plants"]["num=[60.0]"]["sup"] > 1 and not robust["holds"]
    assert (tmp_path / "plots" / "servo_robust.png").stat().st_size > 0
    out = cli("check", str(path), "--vary", "plant.num=[25.0],[60.0]", "--plot-dir",
              str(tmp_path / "plots"))
    assert out.returncode == 1 and "fails for num=[60.0]" in out.stdout
    assert cli("check", str(path), "--vary", "plant.num").returncode == 2


def test_robot_linearised_sample_by_sample_equals_the_whole_trial_linearisation():
    """The time-varying linearisation (one-sample maps) has the lifted matrix that forward
    differences of whole trials give, at a fraction of the trials."""
    from ilcbench.analysis import linearised_lifted, linearised_model

    exp = api.prepare("configs/delchev_pdp.yaml", ["grid.h=null", "grid.N=120", "law={kind: "
                      "norm_optimal, weights: {change: 1e-6}}"])
    P = linearised_lifted(exp, which="model")
    model = linearised_model(exp, "model")
    N, nu = exp.engine.N, exp.plant.nu
    cols = [apply(model, np.eye(N * nu)[:, c].reshape(N, nu)).ravel() for c in range(N * nu)]
    assert np.max(np.abs(np.column_stack(cols) - P)) < 1e-6 * np.max(np.abs(P))


def test_norm_optimal_on_delchevs_own_grid():
    """6283 samples, two joints: the lifted form would be a 12566 x 12566 matrix. The
    recursive form on the reference linearisation equals the lifted one on a short grid, and
    relinearising along every trial learns faster on the arm."""
    short = ["grid.h=null", "grid.N=150", "iterations=3"]
    law = "law={kind: norm_optimal, weights: {change: 1e-6}, method: %s}"
    lifted = api.simulate("configs/delchev_pdp.yaml", [*short, law % "lifted"])
    recursive = api.simulate("configs/delchev_pdp.yaml", [*short, law % "recursive"])
    np.testing.assert_allclose(recursive.columns["max_error"], lifted.columns["max_error"],
                               rtol=1e-5)
    full = [law % "recursive", "iterations=4"]
    once = api.simulate("configs/delchev_pdp.yaml", full)
    every = api.simulate("configs/delchev_pdp.yaml", [
        "law={kind: norm_optimal, weights: {change: 1e-6}, method: recursive, linearise: "
        "trial}", full[1]])
    assert once.experiment.engine.N == 6283 and once.status == every.status == "completed"
    assert every.columns["max_error"][-1] < once.columns["max_error"][-1] < \
        0.25 * once.columns["max_error"][0]


def test_state_space_reference_input_and_monotone_on(tmp_path):
    """Br: a loop closed inside A (x' = A x + B u + Br r) is driven by the reference; e0 is
    the reference minus python-control's response of (A, Br, C) to r held over each sample.
    metrics.monotone_on: norm judges monotonicity on the trial's 2-norm."""
    import control

    spec = """
name: ssr
plant: {kind: state_space, A: [[0.0, 1.0], [-4.0, -1.0]], B: [[0.0], [1.0]], C: [[1.0, 0.0]],
        Br: [[0.0], [4.0]], h: 0.05}
reference: {kind: expression, position: ["sin(pi*t)**2"]}
grid: {T: 1.0, h: 0.05}
law: {kind: one_step, gains: {L: 2.0}}
iterations: 3
metrics: {monotone_on: norm}
"""
    res = api.simulate(write_spec(tmp_path, spec))
    t = np.arange(21) * 0.05
    r = np.sin(np.pi * t) ** 2
    d = control.sample_system(control.ss([[0, 1], [-4, -1]], [[0], [4]], [[1, 0]], 0), 0.05)
    y = control.forced_response(d, T=t, U=r).outputs
    np.testing.assert_allclose(res.trials["e"][0][:, 0], r - y, atol=1e-12)
    assert res.summary["monotone_on"] == "norm"
    norms = np.asarray(res.columns["norm_error"])
    assert res.summary["monotone"] == bool(np.all(np.diff(norms) <= 1e-6 * norms[0]))
    np.testing.assert_allclose(norms, np.asarray(res.columns["rms_error"]) * np.sqrt(21))

"""Iterations in compiled blocks give exactly what the per-iteration path gives: the same
metrics, trajectories, stored iterations, status and message, on every shipped config and
through every way a run ends."""

from __future__ import annotations

import csv
import os
import signal

import h5py
import numpy as np
import pytest
from conftest import CONFIGS, config
from test_faults import assert_nothing_lost, iterations_done, popen, wait_for

import ilcbench
from ilcbench import api
from ilcbench.simulation import blocks


def both(spec, *overrides):
    """(per-iteration result, blocks result) of one spec, in memory."""
    try:
        blocks.ENABLED = False
        slow = ilcbench.simulate(spec, list(overrides))
    finally:
        blocks.ENABLED = True
    return slow, ilcbench.simulate(spec, list(overrides))


def assert_same(slow, fast):
    assert (fast.status, fast.message) == (slow.status, slow.message)
    assert list(fast.columns) == list(slow.columns)
    for name, values in slow.columns.items():
        assert np.array_equal(np.asarray(fast.columns[name]), np.asarray(values),
                              equal_nan=True), name
    assert fast.trials.iterations == slow.trials.iterations
    assert sorted(fast.trials.data) == sorted(slow.trials.data)
    for name in slow.trials.data:
        assert np.array_equal(fast.trials[name], slow.trials[name], equal_nan=True), name
    assert fast.summary == slow.summary


PLANNED = [p.stem for p in sorted(CONFIGS.glob("*.yaml"))
           if p.stem != "machine_rehearsal"
           and (exp := api.prepare(p)) is not None and blocks.plan(exp, exp.law) is not None]


def test_the_papers_laws_and_the_linear_studies_run_in_blocks():
    assert {"linear_discrete", "learning_transient", "learning_transient_q", "servo_two_mass",
            "wang_anticipatory", "wang_discrete", "wang_scara", "delchev_pdp",
            "delchev_pdp_matched"} <= set(PLANNED)
    for name, overrides in (("wang_anticipatory_noisy", []),
                            ("learning_transient_q", ["law.filter.ends=gust"]),
                            ("delchev_pdp", ["law.inertia_at=current"]),
                            ("servo_two_mass", ["law={kind: model_free_gradient, "
                                                "beta: 1.0}"]),
                            ("servo_two_mass", ["law={kind: constrained, bounds: "
                                                "{input: 5.0}}"])):
        exp = api.prepare(config(name), overrides)   # noise, Q, an on-line part, no kernel
        assert blocks.plan(exp, exp.law) is None, name      # probes, a QP


@pytest.mark.parametrize("name", PLANNED)
def test_every_shipped_config_is_bit_identical_in_blocks(name):
    assert_same(*both(config(name)))


@pytest.mark.parametrize("storage", [["storage.trajectories=every", "storage.every=7"],
                                     ["storage.trajectories=first_last"],
                                     ["storage.trajectories=none"]])
def test_every_storage_choice_keeps_the_same_iterations(storage):
    slow, fast = both(config("linear_discrete"), "iterations=45", *storage)
    assert_same(slow, fast)


@pytest.mark.parametrize("overrides", [
    ["stop.tolerance=1e-4"],                                   # completed early
    ["law.gains.L=30", "stop.divergence=50"],                  # the divergence bound
    ["law.gains.L=30", "stop.divergence=null", "iterations=400"],   # the state blows up
])
def test_every_way_a_run_ends_is_the_same(overrides):
    slow, fast = both(config("linear_discrete"), *overrides)
    assert slow.status in ("completed", "diverged")
    assert_same(slow, fast)


def test_an_overflowing_error_and_update_are_the_same():
    """A feed-through plant (y = u) under a huge gain: trial 1's squared error overflows (the
    metrics are taken of e / max|e|, scaled back) and then the update overflows."""
    spec = {"name": "feedthrough", "plant": {"kind": "linear", "time": "discrete", "A": 0.5,
                                             "B": 0.0, "C": 0.0, "D": 1.0},
            "reference": {"kind": "expression", "position": ["sin(t)"]},
            "grid": {"T": 1.0, "h": 0.1}, "law": {"kind": "p_type", "gains": {"L": 1e300}},
            "iterations": 5, "stop": {"divergence": None}}
    slow, fast = both(spec)
    assert "produced a non-finite input" in slow.message and slow.max_errors[1] > 1e299
    assert_same(slow, fast)


def test_the_block_size_never_changes_a_result(monkeypatch):
    slow, _ = both(config("learning_transient"), "iterations=300")
    for seconds in (1e-9, 10.0):          # one iteration a block; blocks as long as allowed
        monkeypatch.setattr(blocks, "BLOCK_SECONDS", seconds)
        assert_same(slow, ilcbench.simulate(config("learning_transient"), ["iterations=300"]))


def test_a_run_directory_is_the_same_from_blocks(tmp_path):
    dirs = {}
    for enabled in (False, True):
        blocks.ENABLED = enabled
        try:
            dirs[enabled] = api.run(config("wang_discrete"), [], out=tmp_path / str(enabled),
                                    plots=False).path
        finally:
            blocks.ENABLED = True
    assert (dirs[False] / "metrics.csv").read_bytes() == (dirs[True] / "metrics.csv").read_bytes()
    with h5py.File(dirs[False] / "trials.h5") as a, h5py.File(dirs[True] / "trials.h5") as b:
        for name in ("u", "u_fb", "y", "e", "x"):
            assert np.array_equal(a["iterations"][name][()], b["iterations"][name][()])
        assert list(a["stored_iterations"][()]) == list(b["stored_iterations"][()])


def test_ctrl_c_during_a_block_keeps_every_completed_iteration(tmp_path):
    out = tmp_path / "r"
    proc = popen("run", config("linear_discrete"), "iterations=1000000",
                 "stop.divergence=null", "--out", out, "--no-plots", "-q")
    wait_for(lambda: iterations_done(out) >= 1000, what="a thousand iterations")
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    meta = api.load_result(out)
    assert meta.status == "interrupted"
    done = assert_nothing_lost(out, 1000)
    with open(out / "metrics.csv") as fh:
        assert len(list(csv.DictReader(fh))) == done == len(meta.max_errors)


def test_a_full_disk_in_a_block_keeps_what_the_per_iteration_path_keeps(tmp_path,
                                                                         monkeypatch):
    from ilcbench.rundir import writer as storage

    real, results = storage.free_bytes, {}
    for enabled in (False, True):
        calls = []

        def shrinking(path, calls=calls):
            calls.append(path)
            return real(path) if len(calls) <= 4 else 1000     # 1 start check + 3 iterations

        monkeypatch.setattr(storage, "free_bytes", shrinking)
        monkeypatch.setattr(blocks, "ENABLED", enabled)
        results[enabled] = api.run(config("wang_discrete"), [], out=tmp_path / str(enabled),
                                   plots=False)
    slow, fast = results[False], results[True]
    assert slow.status == fast.status == "failed" and "iteration 3 needs" in fast.message
    assert fast.message == slow.message.replace(str(slow.path), str(fast.path))
    assert fast.summary == slow.summary and len(fast.max_errors) == 3
    assert (fast.path / "metrics.csv").read_bytes() == (slow.path / "metrics.csv").read_bytes()


def test_an_observer_without_a_block_method_sees_every_iteration():
    """An observer of its own (only ``iteration``) gets one record per iteration from a
    block, with the trajectories of those the storage choice keeps and of the last."""
    from ilcbench.simulation.loop import Observer, run_loop

    class Counting(Observer):
        def __init__(self):
            self.seen = []

        def iteration(self, record):
            self.seen.append((record.i, record.arrays is not None, record.row["max_error"]))

    exp = api.prepare(config("linear_discrete"), ["iterations=25", "storage.trajectories=every",
                                                  "storage.every=10"])
    counting = Counting()
    result = run_loop(exp, [counting])
    assert [i for i, _, _ in counting.seen] == list(range(26))
    assert [e for _, _, e in counting.seen] == list(result.max_errors)
    with_arrays = {i for i, has, _ in counting.seen if has}
    assert {0, 10, 20, 25} <= with_arrays


def test_gradient_ilc_runs_in_blocks_bit_for_bit():
    """u+ = u + beta P' e: the compiled step is numpy's u + beta * adjoint(e) exactly, and
    the blocks give what the per-iteration path gives (the servo under PID, and the arm's
    linearisation along the reference)."""
    from ilcbench.lifted import adjoint

    exp = api.prepare(config("servo_two_mass"), ["law={kind: gradient, beta: 1.0}"])
    assert blocks.plan(exp, exp.law) is not None
    res = ilcbench.simulate(config("servo_two_mass"), ["law={kind: gradient, beta: 1.0}",
                                                       "iterations=3"])
    law, e, u = exp.law, res.trials["e"][1], res.trials["u"][1]
    m = type("M", (), {"e": e, "edot": e, "x": res.trials["x"][1], "ep": None,
                       "ep_dot": None, "ep_ddot": None})()
    want = np.empty_like(u)
    want[:-1] = u[:-1] + 1.0 * adjoint(law.model, e[1:])
    want[-1] = want[-2]
    np.testing.assert_array_equal(law.learn(u, m), want)
    for name, overrides in (("servo_two_mass", ["law={kind: gradient, beta: 1.0}"]),
                            ("delchev_pdp_matched", ["law={kind: gradient, beta: 0.5}",
                                                     "iterations=5"])):
        assert_same(*both(config(name), *overrides))


@pytest.mark.parametrize("interpolation", ["hold", "linear"])
def test_the_linear_map_trial_is_the_general_kernel_bit_for_bit(interpolation):
    """A discrete linear plant's own trial (plants/linear.py map_trial) against the engine's
    general kernel: states, inputs, rates and samples completed, with saturation, a
    disturbance (a closed loop's exogenous input) and a blow-up."""
    from ilcbench.jit import specialise
    from ilcbench.simulation.engine import STATE_VIEWS, _state_array, simulate

    rng = np.random.default_rng(3)
    spec = {"name": "map", "plant": {"kind": "linear", "time": "discrete",
                                     "A": rng.normal(0, 0.4, (3, 3)).tolist(),
                                     "B": rng.normal(0, 1, (3, 2)).tolist(),
                                     "C": rng.normal(0, 1, (2, 3)).tolist()},
            "reference": {"kind": "expression", "position": ["sin(t)", "cos(t)"]},
            "grid": {"T": 1.0, "h": 0.02},
            "law": {"kind": "p_type", "gains": {"L": 0.3}, "saturation": 0.8,
                    "interpolation": interpolation}, "iterations": 1}
    exp = api.prepare(spec)
    engine, plant = exp.engine, exp.plant
    assert engine.kernel is plant.map_trial
    general = specialise(simulate, rhs=plant.rhs, fb=exp.feedback.kernel,
                         ff=exp.law.input_stage, inertia=plant.inertia, bias=plant.bias,
                         state=STATE_VIEWS.get(plant.nx, _state_array))
    for x0 in (np.ones(3), np.full(3, 9e99)):        # the second blows up at once
        drive = rng.normal(0, 1.0, (51, 2))             # saturated at 0.8
        dist = rng.normal(0, 0.1, (50, 3))
        outs = []
        for kernel in (plant.map_trial, general):
            bufs = [np.empty((51, w)) for w in (3, 3, 2, 2)]
            done = kernel(engine.method, interpolation == "linear", x0, engine.h, 1,
                          drive, engine.sat, engine.ref, dist, plant.p_true, plant.p_model,
                          engine.gains, engine.gear, *bufs)
            outs.append((done, [b[:done] for b in bufs]))
        assert outs[0][0] == outs[1][0] and (outs[0][0] < 51) == (x0[0] > 1)
        for a, b in zip(outs[0][1], outs[1][1], strict=True):
            np.testing.assert_array_equal(a, b)


LIFTED = ["{kind: norm_optimal, method: lifted, weights: {change: 0.01}}",
          "{kind: norm_optimal, method: lifted, weights: {change: 0.01, input: 0.001}}",
          "{kind: norm_optimal, method: lifted, form: ql, weights: {change: 0.01, input: 0.01}}",
          "{kind: inverse_model, method: lifted, alpha: 0.5, filter: {cutoff: 10}}",
          "{kind: inverse_model, method: lifted, alpha: 0.8, regularisation: 1e-4}",
          "{kind: inverse_model, method: recursive, alpha: 0.5, filter: {cutoff: 10}}",
          "{kind: inverse_model, method: recursive, alpha: 0.8, regularisation: 1e-4}"]


@pytest.mark.parametrize("law", LIFTED)
def test_the_lifted_laws_run_in_blocks_bit_for_bit(law):
    """The dense lifted laws as one matrix-vector step, the inverse recursions compiled."""
    overrides = [f"law={law}", "iterations=12", "stop.divergence=null"]
    exp = api.prepare(config("servo_two_mass"), overrides)
    assert blocks.plan(exp, exp.law) is not None
    assert_same(*both(config("servo_two_mass"), *overrides))


def test_the_lifted_step_is_the_norm_optimal_solve():
    """u+ = u + (P'WP + (r + s) I)^-1 (P'W e - s u) (Amann, Owens & Rogers 1996), the lifted
    update as the matrix-vector step computes it, against a direct solve."""
    exp = api.prepare(config("servo_two_mass"), ["law={kind: norm_optimal, method: lifted, "
                                                 "weights: {error: 2.0, change: 0.05, "
                                                 "input: 0.01}}", "grid.T=1"])
    law = exp.law
    data, m, _ = exp.trial(0, law.initial_drive() + 0.3)
    u = data.u
    P = law.P
    n = P.shape[1]
    du = np.linalg.solve(2.0 * P.T @ P + 0.06 * np.eye(n),
                         2.0 * P.T @ m.e[1:].ravel() - 0.01 * u[:-1].ravel())
    nxt = law.update(u, m)
    scale = np.abs(du).max()
    np.testing.assert_allclose(nxt[:-1].ravel() - u[:-1].ravel(), du, atol=1e-10 * scale)
    np.testing.assert_array_equal(nxt[-1], nxt[-2])


@pytest.mark.parametrize("nx", [3, blocks.REGISTER_STATE + 2])
def test_the_one_pass_measured_map_trial_is_the_three_kernels_bit_for_bit(nx):
    """map_trial_measured (trial, measurement and metrics in one pass; the state in a tuple
    up to REGISTER_STATE states, else in arrays) against map_trial, measure_linear and
    error_stats one after the other, with a feed-through D, saturation, a disturbance, the
    differenced rate and a blow-up (u_fb's buffer zero beforehand, as the plan makes it)."""
    from ilcbench.plants.linear import map_trial_measured
    from ilcbench.simulation.engine import RATE_DIFFERENCE, error_stats, measure_linear

    rng = np.random.default_rng(5)
    spec = {"name": "map", "plant": {"kind": "linear", "time": "discrete",
                                     "A": rng.normal(0, 0.3, (nx, nx)).tolist(),
                                     "B": rng.normal(0, 1, (nx, 2)).tolist(),
                                     "C": rng.normal(0, 1, (2, nx)).tolist(),
                                     "D": rng.normal(0, 1, (2, 2)).tolist()},
            "reference": {"kind": "expression", "position": ["sin(t)", "cos(t)"]},
            "grid": {"T": 1.0, "h": 0.02},
            "law": {"kind": "d_type", "gains": {"L": 0.3}, "saturation": 0.8,
                    "derivative": "difference"},
            "iterations": 1}
    exp = api.prepare(spec)
    engine, plant, m = exp.engine, exp.plant, exp.measure
    C, D, yd, yd_dot, h = m.linear_args[:5]
    tracked = np.array([1, 0])
    for x0 in (rng.normal(0, 1, nx), np.full(nx, 9e99)):       # the second blows up
        drive, dist = rng.normal(0, 1.0, (51, 2)), rng.normal(0, 0.1, (50, nx))
        sim = (engine.method, False, x0, engine.h, 1, engine.sat, engine.ref, dist,
               plant.p_true, plant.p_model, engine.gains, engine.gear)
        bufs = [np.empty((51, w)) for w in (nx, nx, 2, 2, 2, 2, 2)]
        done = plant.map_trial(*sim[:5], drive, *sim[5:], *bufs[:4])
        stats = np.empty(6)
        if done == 51:
            measure_linear(*bufs[:4], C, D, yd, yd_dot, h, RATE_DIFFERENCE, *bufs[4:])
            error_stats(bufs[5], tracked, stats)
        state = tuple(x0) if nx <= blocks.REGISTER_STATE else x0
        work = [np.empty((51, w)) for w in (nx, nx, 2, 2, 2, 2, 2, 0, 0, 0)]
        work[3][:] = 0.0            # u_fb: zeros the fused trial leaves as they are
        fused = np.empty(6)
        assert map_trial_measured(sim[:2] + (state,) + sim[3:], drive,
                                  (C, D, yd, yd_dot, h, RATE_DIFFERENCE), tuple(work),
                                  tracked, fused) == done
        if done < 51:
            assert x0[0] > 1
            continue
        np.testing.assert_array_equal(fused, stats)
        for name, a, b in zip(("x", "x'", "u", "u_fb", "y", "e", "e'"), work[:7], bufs,
                              strict=True):
            if name != "x'":             # x' only where e' is C x' (a continuous plant)
                np.testing.assert_array_equal(a, b, err_msg=name)


def test_the_exact_rate_is_c_x_dot_at_every_sample():
    """measure_linear's e' = y_d' - C x' (RATE_EXACT) at every sample, not only where the
    first sample's slope happened to be zero."""
    from ilcbench.simulation.engine import RATE_EXACT, measure_linear

    rng = np.random.default_rng(2)
    x, xdot, u = rng.normal(size=(20, 3)), rng.normal(size=(20, 3)), rng.normal(size=(20, 1))
    C, D = rng.normal(size=(2, 3)), np.zeros((2, 1))
    yd, yd_dot = rng.normal(size=(20, 2)), rng.normal(size=(20, 2))
    xdot[0] = 0.0                           # the first slope exactly zero
    y, e, edot = np.empty((20, 2)), np.empty((20, 2)), np.empty((20, 2))
    measure_linear(x, xdot, u, np.zeros_like(u), C, D, yd, yd_dot, 0.1, RATE_EXACT, y, e,
                   edot)
    np.testing.assert_allclose(edot, yd_dot - xdot @ C.T, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("storage", [{"trajectories": "all"}, {"trajectories": "none"},
                                     {"trajectories": "first_last"},
                                     {"trajectories": "every", "every": 7}])
def test_a_storage_mask_is_keeps_for_every_iteration(storage):
    from ilcbench.spec.model import Storage

    selector = Storage(**storage).selector()
    for first, count in ((0, 1), (0, 30), (5, 23), (98, 9)):
        assert selector.keep_mask(first, count).tolist() == \
            [selector.keeps(i) for i in range(first, first + count)]


def test_error_stats_agree_for_tracked_as_an_array_and_a_tuple_and_keep_a_nan():
    """error_stats' metrics against numpy's, for ``tracked`` as an array and as a tuple
    (gathered in registers), bit for bit with each other; a nan sample makes the maxima
    nan, as a metric of a trial that went wrong must say."""
    from ilcbench.simulation.engine import error_stats

    e = np.random.default_rng(3).normal(size=(500, 3))
    for data in (e, np.where(np.arange(500)[:, None] == 7, np.nan, e)):
        outs = []
        for tracked in (np.array([2, 0]), (2, 0)):
            out = np.empty(6)
            error_stats(data, tracked, out)
            outs.append(out)
        np.testing.assert_array_equal(outs[0], outs[1])
        sub = data[:, [2, 0]]
        norm = np.sqrt((sub ** 2).sum(axis=1))
        expected = [norm.max(), np.sqrt((norm ** 2).mean()), *np.abs(sub).max(axis=0),
                    *np.sqrt((sub ** 2).mean(axis=0))]
        np.testing.assert_allclose(outs[0], expected, rtol=1e-12)


def test_borrowed_views_write_their_owners_and_leave_every_reference_count_as_it_was():
    """ilcbench.jit.borrowed: views (at any depth of tuples, other items as they are) that
    read and write their owners' memory, a kernel's own arrays kept by keep_alive, and no
    reference gained or lost by the caller's arrays."""
    import sys

    from numba import njit

    from ilcbench.jit import borrowed, keep_alive

    @njit
    def fill(a, pair):
        held = (np.empty(3),)
        (own,) = borrowed(held)
        v, (w, k) = borrowed((a, pair))
        for i in range(3):
            own[i] = i * k
            v[i] = own[i] + 1.0
            w[i] = -v[i]
        total = own.sum()
        keep_alive(held)
        return total

    a, b = np.zeros(3), np.zeros(3)
    before = sys.getrefcount(a), sys.getrefcount(b)
    for _ in range(3):
        assert fill(a, (b, 2.0)) == 6.0
    np.testing.assert_array_equal(a, [1.0, 3.0, 5.0])
    np.testing.assert_array_equal(b, [-1.0, -3.0, -5.0])
    assert (sys.getrefcount(a), sys.getrefcount(b)) == before


def test_a_state_with_items_set_is_the_same_for_an_array_and_a_tuple():
    from numba import njit

    from ilcbench.jit import state_pair, with_item

    @njit
    def fill(x0):
        x, spare = state_pair(x0)
        for i in range(len(x)):
            x = with_item(x, i, x[i] + i)
        return x, spare

    assert fill((1.0, 2.0, 3.0)) == ((1.0, 3.0, 5.0), (1.0, 2.0, 3.0))
    array = np.array([1.0, 2.0, 3.0])
    out, spare = fill(array)
    assert out.tolist() == [1.0, 3.0, 5.0] and array.tolist() == [1.0, 2.0, 3.0]
    assert spare.shape == (3,)
    assert with_item((1.0, 2.0), 1, 5.0) == (1.0, 5.0)       # the Python fallbacks
    assert state_pair((1.0,)) == ((1.0,), (1.0,))


def test_a_larger_linear_plant_runs_in_blocks_bit_for_bit():
    """A state past REGISTER_STATE keeps its arrays in the one-pass trial."""
    rng = np.random.default_rng(8)
    nx = blocks.REGISTER_STATE + 3
    A = rng.normal(0, 0.25, (nx, nx))
    spec = {"name": "large", "plant": {"kind": "linear", "time": "discrete", "A": A.tolist(),
                                       "B": rng.normal(0, 1, (nx, 1)).tolist(),
                                       "C": rng.normal(0, 1, (1, nx)).tolist()},
            "reference": {"kind": "expression", "position": ["sin(2*t)"]},
            "grid": {"T": 1.0, "h": 0.02}, "law": {"kind": "one_step", "gains": {"L": 0.2}},
            "iterations": 40, "stop": {"divergence": None}}
    exp = api.prepare(spec)
    assert blocks.plan(exp, exp.law) is not None
    assert_same(*both(spec))


@pytest.mark.parametrize("variant", [["law.filter.phase=causal"], ["law.filter.ends=none"],
                                     ["law.filter.convention=backward_forward"],
                                     ["law.filter.ends=odd", "law.gains.L=0.5"]])
def test_learning_filters_run_in_blocks_bit_for_bit(variant):
    assert_same(*both(config("learning_transient_q"), "iterations=60", *variant))


def test_norm_optimal_by_its_recursion_runs_in_blocks_bit_for_bit():
    """The recursive norm-optimal step (Riccati gains once, a costate sweep per update) is
    the old u + solve(e, u) exactly, and runs in blocks (the lifted method too: see
    test_the_lifted_laws_run_in_blocks_bit_for_bit)."""
    law = "law={kind: norm_optimal, weights: {error: 1.0, change: 1.0e-4}, method: recursive}"
    exp = api.prepare(config("servo_two_mass"), [law])
    assert blocks.plan(exp, exp.law) is not None
    res = ilcbench.simulate(config("servo_two_mass"), [law, "iterations=2"])
    e, u = res.trials["e"][1], res.trials["u"][1]
    m = type("M", (), {"e": e, "edot": e, "x": res.trials["x"][1], "ep": None,
                       "ep_dot": None, "ep_ddot": None})()
    want = np.empty_like(u)
    want[:-1] = u[:-1] + exp.law._factor.solve(e[1:], u[:-1])
    want[-1] = want[-2]
    np.testing.assert_array_equal(exp.law.learn(u, m), want)
    for name, overrides in (("servo_two_mass", [law]),
                            ("delchev_pdp_matched", [law, "iterations=4"])):
        assert_same(*both(config(name), *overrides))


def test_a_law_built_on_a_shipped_one_runs_its_own_update():
    """A subclass that changes the update of a law with a compiled kernel is not run with
    its parent's kernel: it stays on the per-iteration path, and its update is what runs."""
    from ilcbench.laws.shifted import OneStep

    class Halved(OneStep):
        def _update_impl(self, u, m):
            return 0.5 * super()._update_impl(u, m) + 0.5 * u

    exp = api.prepare(config("linear_discrete"), ["iterations=3"])
    law = Halved(exp.law.spec, exp.plant, exp.spec.grid)
    law.bind(exp)
    assert blocks.plan(exp, law) is None and blocks.plan(exp, exp.law) is not None


@pytest.mark.parametrize("name, overrides", [
    ("linear_discrete", []), ("learning_transient", []), ("learning_transient_q", []),
    ("learning_transient_q", ["law.filter.phase=causal"]),
    ("learning_transient_q", ["law.filter.ends=gust"]),          # Q by scipy: from Python
    ("servo_two_mass", []), ("servo_two_mass", ["law.interpolation=linear"]),
    *(("servo_two_mass", [f"law={law}"]) for law in LIFTED),
    ("servo_two_mass", ["law={kind: norm_optimal, weights: {error: 1.0, change: 1.0e-4}, "
                        "method: recursive}"])])
def test_the_lifted_probe_in_one_compiled_call_is_the_column_by_column_one(name, overrides):
    """``Law.lifted_probe`` (one compiled call) and the probe a column at a time from Python
    give the same M and K, bit for bit, and so the same condition."""
    from ilcbench import analysis

    exp = api.prepare(config(name), overrides)
    args = (exp.law, exp.plant, exp.engine.N, exp.engine.h, exp.t)
    compiled = exp.law.lifted_probe(exp.t, exp.plant.nx, True)
    assert (compiled is None) == ("law.filter.ends=gust" in overrides)
    conditions = []
    for compiled in (False, True):
        analysis._MEMO.clear()          # the condition itself, not the memoised one
        analysis.PROBE_COMPILED = compiled
        try:
            conditions.append(exp.condition().details)
            if not compiled:
                slow = analysis.lifted_iteration(*args)
        finally:
            analysis.PROBE_COMPILED = True
    fast = analysis.lifted_iteration(*args)
    for a, b in zip(slow, fast, strict=True):
        assert np.array_equal(a, b) and a.flags.c_contiguous == b.flags.c_contiguous
    assert conditions[0] == conditions[1] and "norm" in conditions[0]


def test_a_law_built_on_a_shipped_one_is_probed_through_its_own_update():
    from ilcbench.laws.shifted import OneStep

    class Halved(OneStep):
        def _update_impl(self, u, m):
            return 0.5 * super()._update_impl(u, m) + 0.5 * u

    exp = api.prepare(config("linear_discrete"))
    law = Halved(exp.law.spec, exp.plant, exp.spec.grid)
    law.bind(exp)
    assert law.lifted_probe(exp.t, exp.plant.nx, True) is None
    assert exp.law.lifted_probe(exp.t, exp.plant.nx, True) is not None

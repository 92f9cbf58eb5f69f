"""Issue 6: sweeps over gain grids, worker-independent results, failures and resume."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import h5py
import pandas as pd
import pytest
from conftest import ROOT, cli, config

from ilcbench.campaign import sweep as sw
from ilcbench.errors import UsageError


@pytest.mark.parametrize("text, values", [
    ("0.3,0.6,0.9,2", [0.3, 0.6, 0.9, 2]),
    ("linspace(0,8,5)", [0.0, 2.0, 4.0, 6.0, 8.0]),
    ("logspace(0,2,3)", [1.0, 10.0, 100.0]),
    ("range(1,9,2)", [1, 3, 5, 7]),
    ("[[1, 2]],[[3, 4]]", [[[1, 2]], [[3, 4]]]),
    ("hold,linear", ["hold", "linear"]),
    ("4", [4]),
])
def test_parse_values(text, values):
    assert sw.parse_values(text) == values


@pytest.mark.parametrize("text", ["linspace(0,1)", "range(0,1,0)", "linspace(a,b,c)"])
def test_parse_values_errors(text):
    with pytest.raises(UsageError):
        sw.parse_values(text)


def test_grid_and_zip():
    grid = {"a": [1, 2], "b": [3, 4]}
    assert sw.combinations(grid, False) == [{"a": 1, "b": 3}, {"a": 1, "b": 4},
                                            {"a": 2, "b": 3}, {"a": 2, "b": 4}]
    assert sw.combinations(grid, True) == [{"a": 1, "b": 3}, {"a": 2, "b": 4}]
    with pytest.raises(UsageError, match="same number of values"):
        sw.combinations({"a": [1, 2], "b": [3]}, True)


def test_seed_depends_on_the_combination_not_its_position():
    assert sw.combination_seed(0, {"k": 2}) == sw.combination_seed(0, {"k": 2})
    assert sw.combination_seed(0, {"k": 2}) != sw.combination_seed(0, {"k": 3})
    assert sw.combination_seed(0, {"k": 2}) != sw.combination_seed(1, {"k": 2})


def _arrays(run_dir):
    with h5py.File(run_dir / "trials.h5") as f:
        return {k: f["iterations"][k][()].tobytes() for k in f["iterations"]}


def test_results_do_not_depend_on_the_number_of_workers(tmp_path):
    args = [config("wang_anticipatory_noisy"), "noise.output.bound=[1e-3,1e-2],[2e-3,2e-2]",
            "law.gains.L=[[2,2]],[[1,1]]", "--set", "iterations=3"]
    for workers in (1, 2):
        proc = cli("sweep", *args, "--workers", workers, "--out", tmp_path / f"w{workers}")
        assert proc.returncode == 0, proc.stderr
    a, b = (pd.read_csv(tmp_path / f"w{w}" / "results.csv") for w in (1, 2))
    pd.testing.assert_frame_equal(a, b)
    assert len(a) == 4 and set(a["status"]) == {"completed"}
    for run in a["run"]:
        assert _arrays(tmp_path / "w1" / run) == _arrays(tmp_path / "w2" / run)
    assert (tmp_path / "w1" / "plots" / "curves.png").exists()
    assert (tmp_path / "w1" / "plots" / "heatmap_e_final.png").exists()
    proc = cli("sweep", *args, "--no-plots", "--out", tmp_path / "quiet")
    assert proc.returncode == 0, proc.stderr
    pd.testing.assert_frame_equal(a, pd.read_csv(tmp_path / "quiet" / "results.csv"))
    assert not list((tmp_path / "quiet").glob("plots/*.png"))


def test_an_invalid_combination_is_refused_before_anything_runs(tmp_path):
    proc = cli("sweep", config("wang_anticipatory"), "law.gains.L=[[2,2]],[[2,2,2]]",
               "--set", "iterations=2", "--workers", "1", "--out", tmp_path / "f")
    assert proc.returncode == 2 and "gain matrix must be 1x2" in proc.stderr
    assert "override 'law.gains.L=[[2, 2, 2]]'" in proc.stderr
    assert not (tmp_path / "f").exists()
    dry = cli("sweep", config("wang_anticipatory"), "law.gains.L=[[2,2]],[[2,2,2]]", "--dry-run")
    assert dry.returncode == 2 and "gain matrix must be 1x2" in dry.stderr


def test_a_combination_failing_at_run_time_is_a_row_and_exit_1(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "tests"))
    p = sw.plan(config("linear_discrete"), ["law.gains.L=1,-1"],
                ["law.kind=_plugins:FailsWhenNegative", "iterations=2"], False)
    result = sw.run_sweep(p, tmp_path / "f", workers=1)
    assert [r["status"] for r in result.rows] == ["completed", "failed"]
    assert "cannot learn with a negative gain" in result.rows[1]["error"]
    assert result.failed == 1


def test_diverged_combination_is_a_result_not_a_failure(tmp_path):
    proc = cli("sweep", config("wang_anticipatory"), "law.gains.L=[[2,2]],[[40,40]]",
               "--set", "iterations=3", "--set", "law.saturation=1e6", "--set",
               "stop.divergence=10", "--workers", "1", "--out", tmp_path / "d")
    assert proc.returncode == 0, proc.stderr
    rows = pd.read_csv(tmp_path / "d" / "results.csv")
    assert list(rows["status"]) == ["completed", "diverged"]


def test_dry_run_and_spec_sweep_section(tmp_path):
    text = config("wang_discrete").read_text() + \
        "sweep:\n  grid: {law.gains.L: '[[1,2]],[[2,2]]', iterations: 'range(1,3,1)'}\n"
    path = tmp_path / "s.yaml"
    path.write_text(text)
    proc = cli("sweep", path, "--dry-run")
    assert proc.returncode == 0 and "4 combination(s)" in proc.stdout
    assert "000-L=" in proc.stdout


def test_bad_sweep_values_exit_2(tmp_path):
    proc = cli("sweep", config("wang_discrete"), "law.gains.L=linspace(1,2)")
    assert proc.returncode == 2 and "linspace(a, b, n)" in proc.stderr
    proc = cli("sweep", config("wang_discrete"), "iterations=1,x")
    assert proc.returncode == 2 and "iterations" in proc.stderr and "Traceback" not in proc.stderr


def test_resume_after_a_kill_gives_the_uninterrupted_table(tmp_path):
    args = ["sweep", str(config("delchev_pdp_matched")), "law.gains.lv=0,1,2,4,8,16",
            "--set", "iterations=30", "--workers", "1"]
    full = cli(*args, "--out", tmp_path / "full")
    assert full.returncode == 0, full.stderr
    proc = subprocess.Popen([sys.executable, "-m", "ilcbench.cli", *args, "--out",
                             str(tmp_path / "cut")], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    runs = tmp_path / "cut" / "runs"
    t0 = time.time()
    while time.time() - t0 < 120:
        done = [d for d in runs.glob("*") if (d / "summary.json").exists() and
                json.loads((d / "meta.json").read_text()).get("status") == "completed"] \
            if runs.exists() else []
        if len(done) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    finished = [d for d in runs.glob("[0-9]*") if (d / "summary.json").exists()]
    if proc.returncode != -signal.SIGKILL or len(finished) == 6:
        pytest.skip("the sweep finished before it could be killed")
    resumed = cli("sweep", config("delchev_pdp_matched"), "--resume", tmp_path / "cut")
    assert resumed.returncode == 0, resumed.stderr
    a = pd.read_csv(tmp_path / "full" / "results.csv")
    b = pd.read_csv(tmp_path / "cut" / "results.csv")
    pd.testing.assert_frame_equal(a, b)


def test_a_base_spec_completed_by_the_grid(tmp_path):
    """grid.N swept with grid.h=null: the base spec alone is invalid, each combination valid."""
    proc = cli("sweep", config("wang_discrete"), "grid.N=30,60", "--set", "grid.h=null",
               "--set", "iterations=1", "--workers", "1", "--out", tmp_path / "g")
    assert proc.returncode == 0, proc.stderr
    assert list(pd.read_csv(tmp_path / "g" / "results.csv")["grid.N"]) == [30, 60]


def test_iterations_to_tolerance_comes_from_each_run_summary(tmp_path):
    proc = cli("sweep", config("wang_discrete"), "law.gains.L=[[2,2]],[[1,1]]", "--set",
               "stop.tolerance=1e-6", "--workers", "1", "--out", tmp_path / "t")
    assert proc.returncode == 0, proc.stderr
    rows = pd.read_csv(tmp_path / "t" / "results.csv")
    for _, row in rows.iterrows():
        summary = json.loads((tmp_path / "t" / row["run"] / "summary.json").read_text())
        assert summary["iterations_to_tolerance"] == row["iterations_to_tolerance"]
        metrics = pd.read_csv(tmp_path / "t" / row["run"] / "metrics.csv")
        assert metrics["max_error"].iloc[-1] <= 1e-6
        assert row["iterations_to_tolerance"] == metrics["iteration"].iloc[-1]


SMALL = (["noise.output.bound=[1e-3,1e-2],[2e-3,2e-2]", "law.gains.L=[[2,2]],[[1,1]]"],
         ["iterations=3"])


def _table(path):
    return (path / "results.csv").read_text()


def test_the_results_table_is_the_same_for_every_backend(tmp_path):
    """Local pool with 1 and 2 workers, and a 2-worker Dask LocalCluster: identical
    results.csv (seeds depend only on the combination's values)."""
    pytest.importorskip("distributed")
    from ilcbench.campaign import executors

    p = sw.plan(config("wang_anticipatory_noisy"), *SMALL, False)
    sw.run_sweep(p, tmp_path / "w1", workers=1)
    sw.run_sweep(p, tmp_path / "w2", workers=2)
    dask = executors.make("dask", 2)
    try:
        assert isinstance(dask, executors.DaskExecutor) and dask.workers == 2
        sw.run_sweep(p, tmp_path / "dask", executor=dask)
    finally:
        dask.close()
    assert _table(tmp_path / "w1") == _table(tmp_path / "w2") == _table(tmp_path / "dask")
    for run in pd.read_csv(tmp_path / "w1" / "results.csv")["run"]:
        assert _arrays(tmp_path / "w1" / run) == _arrays(tmp_path / "dask" / run)


def test_a_dask_worker_killed_mid_sweep_is_retried(tmp_path):
    pytest.importorskip("distributed")
    import os
    import threading

    from ilcbench.campaign import executors

    p = sw.plan(config("delchev_pdp_matched"), ["law.gains.lv=1,2,3,4,5,6,7,8"],
                ["iterations=12"], False)
    sw.run_sweep(p, tmp_path / "calm", workers=2)
    dask = executors.make("dask", 2)
    try:
        pids = list(dask.client.run(os.getpid).values())

        def kill_one():
            while not list((tmp_path / "storm" / "runs").glob("0*")):
                time.sleep(0.05)
            os.kill(pids[0], signal.SIGKILL)

        killer = threading.Thread(target=kill_one, daemon=True)
        killer.start()
        result = sw.run_sweep(p, tmp_path / "storm", executor=dask)
        killer.join(timeout=5)
    finally:
        dask.close()
    assert result.failed == 0 and len(result.rows) == 8
    assert _table(tmp_path / "storm") == _table(tmp_path / "calm")


def test_the_command_line_runs_a_dask_sweep_with_replicates(tmp_path):
    pytest.importorskip("distributed")
    proc = cli("sweep", config("wang_anticipatory_noisy"), "law.gains.L=[[2,2]],[[1,1]]",
               "--set", "iterations=2", "--replicates", "3", "--executor", "dask",
               "--workers", "2", "--out", tmp_path / "d")
    rows = pd.read_csv(tmp_path / "d" / "results.csv")
    assert proc.returncode == 0, (proc.stderr, rows["error"].dropna().tolist())
    assert len(rows) == 6 and list(rows["replicate"]) == [0, 1, 2] * 2
    assert len(pd.read_csv(tmp_path / "d" / "replicates.csv")) == 2
    bad = cli("sweep", config("wang_discrete"), "iterations=1", "--executor", "ray")
    assert bad.returncode == 2 and "choose local or dask" in bad.stderr


HELPER_SCRIPT = """
import sys
from pathlib import Path
from ilcbench import api
from ilcbench.campaign import sweep as sw
from ilcbench.figures.helper import FigureHelper
from ilcbench.figures.plots import draw_run_plots, sweep_plots
from ilcbench.campaign.results import load_sweep

out = Path(sys.argv[1])
helper = FigureHelper.start("sweep")
p = sw.plan(sys.argv[2], ["law.gains.L=[[1,2]],[[2,2]]", "iterations=2,3"], [])
sw.run_sweep(p, out / "s", workers=1)
drawn = helper.sweep_figures(out / "s")
alone = sweep_plots(load_sweep(out / "s"), out / "alone")      # here, one after another
assert [p.name for p in drawn] == [p.name for p in alone], (drawn, alone)
assert all(a.read_bytes() == b.read_bytes() for a, b in zip(drawn, alone)), "figures differ"
# a run's figures: from its files there, from the result in memory here
run = api.run(sys.argv[2], ["iterations=2"], out=out / "r", figures=helper)
drawn_run = sorted((out / "r" / "plots").iterdir())
alone_run = draw_run_plots(run, out / "r-alone")
assert [p.name for p in drawn_run] == sorted(p.name for p in alone_run), drawn_run
assert all(a.read_bytes() == (out / "r-alone" / a.name).read_bytes() for a in drawn_run)
try:
    helper.sweep_figures(out / "nothing")
except RuntimeError as exc:
    print("error:", exc)
helper.process.kill()
helper.process.join()
for path in drawn:
    path.unlink()
again = helper.sweep_figures(out / "s")            # the helper is gone: drawn here
assert all(path.exists() for path in again)
print("ok", len(drawn), len(drawn_run))
"""


def test_the_figure_helper_draws_what_the_driver_would_and_the_driver_takes_over(tmp_path):
    """The figures of ``ilcbench run`` and ``sweep`` come from a helper process loaded while
    the work runs: the same files as drawn in the driver, an error reported as such, and the
    driver draws them itself once the helper is gone."""
    import multiprocessing
    import os

    if "fork" not in multiprocessing.get_all_start_methods() or (os.cpu_count() or 1) < 2:
        pytest.skip("no fork or a single core: the driver draws the figures itself")
    proc = subprocess.run([sys.executable, "-c", HELPER_SCRIPT, str(tmp_path),
                           str(config("wang_discrete"))], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "ok 3 3" in proc.stdout
    assert "error: " in proc.stdout and "nothing" in proc.stdout


def test_a_runs_figures_are_drawn_without_pandas(tmp_path):
    """The helper of ``ilcbench run`` loads what a run's figures read with, not pandas (a
    sweep's figures read results.csv with it): 0.3 s less before the figures can start."""
    code = ("import importlib, sys\nfrom pathlib import Path\nfrom ilcbench import api\n"
            "from ilcbench.figures import helper\n"
            f"api.run({str(config('wang_discrete'))!r}, ['iterations=2'], "
            f"out={str(tmp_path / 'r')!r}, plots=False)\n"
            "[importlib.import_module(m) for m in helper.PRELOAD['run']]\n"
            f"drawn = helper.run_figures(Path({str(tmp_path / 'r')!r}))\n"
            "print(sorted(p.name for p in drawn), 'pandas' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert out.stdout.strip().endswith("False"), out.stdout + out.stderr
    assert "convergence.png" in out.stdout


def test_the_sweep_table_rounds_floats_and_never_cuts_a_number():
    from ilcbench.cli import _sweep_table

    row = {"status": "completed", "e0": 0.05, "e_final": 1e-8, "peak_ratio": 1.0,
           "monotone": True}
    gains = {"law.gains.lp": 1.6666666666666667, "law.gains.lv": 5.666666666666667}
    text = _sweep_table([row | gains], list(gains))
    assert "lp=1.66667, lv=5.66667 " in text and "5.66 " not in text
    keys = [f"law.gains.k{i}" for i in range(12)]
    text = _sweep_table([row | {k: 123456.0 for k in keys}], keys)
    label = text.splitlines()[1][:60]
    assert label.endswith("…") and "k0=123456" in label


def test_resume_runs_again_a_run_whose_summary_is_damaged(tmp_path):
    """A run directory that says it completed but whose summary.json is empty (a power cut,
    a full disk) is not a result: --resume runs it again instead of failing."""
    out = tmp_path / "s"
    args = [config("wang_discrete"), "law.gains.L=1,2", "--set", "iterations=2", "--no-plots"]
    first = cli("sweep", *args, "--out", out)
    assert first.returncode == 0, first.stderr
    before = pd.read_csv(out / "results.csv")
    damaged = sorted((out / "runs").iterdir())[0] / "summary.json"
    damaged.write_text("")
    again = cli("sweep", "--resume", out, "--no-plots")
    assert again.returncode == 0 and "internal error" not in again.stderr, again.stderr
    assert json.loads(damaged.read_text())["status"] == "completed"
    pd.testing.assert_frame_equal(pd.read_csv(out / "results.csv"), before)

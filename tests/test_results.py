"""Results as objects (issue 9 part 1): simulate in memory, the same object from disk,
figures from either."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT, cli, config

import ilcbench
from ilcbench import api
from ilcbench.errors import EnvironmentFailure


def test_simulate_returns_a_result_in_memory():
    res = ilcbench.simulate(config("wang_discrete"), overrides=["iterations=5"])
    assert res.path is None and res.status == "completed"
    m = res.metrics
    assert list(m.columns) == ["iteration", "max_error", "rms_error", "max_theta_l",
                               "rms_theta_l", "norm_error", "norm_theta_l"]
    assert list(m["iteration"]) == list(range(6)) and m["iteration"].dtype.kind == "i"
    assert res.summary["e0"] == m["max_error"][0] and res.summary["trials"] == 6
    assert res.condition.verdict == "satisfied" and res.summary["condition_verdict"] == \
        "satisfied"
    assert res.trials["e"].shape == (6, 61, 2) and res.trials.iterations == list(range(6))
    np.testing.assert_array_equal(res.trials["e"], res.trials.reference[None] - res.trials["y"])
    fig = res.plot()
    assert fig.axes[0].get_xlabel() == "iteration $l$"
    for kind in ("tracking", "input", "error"):
        assert res.plot(kind).axes


def test_simulate_writes_nothing_in_a_read_only_directory(tmp_path):
    """Run from a read-only working directory: simulate must not try to write there."""
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, stat.S_IRUSR | stat.S_IXUSR)
    spec = str(config("wang_discrete"))
    code = (f"import ilcbench, os; r = ilcbench.simulate({spec!r}, ['iterations=2']); "
            "print(r.status, len(r.max_errors), os.listdir('.'))")
    try:
        env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
        out = subprocess.run([sys.executable, "-c", code], cwd=ro, capture_output=True,
                             text=True, env=env, timeout=300)
    finally:
        os.chmod(ro, stat.S_IRWXU)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["completed", "3", "[]"]
    assert list(ro.iterdir()) == []


def test_run_returns_the_same_result_and_reads_it_back(run):
    mem = ilcbench.simulate(config("wang_anticipatory_noisy"), ["iterations=3"])
    disk = run("wang_anticipatory_noisy", "iterations=3")
    back = api.load_result(disk.path)
    for res in (disk, back):
        np.testing.assert_array_equal(res.max_errors, mem.max_errors)
        assert res.status == "completed"
    assert back.summary == disk.summary
    np.testing.assert_array_equal(back.trials["u"], mem.trials["u"])
    assert back.trials.info["tracked_channels"] == ["theta_l"]
    assert back.plot().axes[0].get_yscale() == "log"


def test_every_completed_iteration_is_identical_in_memory_and_on_disk(run):
    mem = ilcbench.simulate(config("delchev_pdp_matched"), ["iterations=2"])
    disk = run("delchev_pdp_matched", "iterations=2")
    for name in ("u", "u_fb", "y", "e", "x"):
        assert mem.trials[name].tobytes() == disk.trials[name].tobytes(), name


def test_error_figure_floor_follows_the_data():
    """Defect 2: the noise-free error is exactly 0 at t = 0; the axis must not span 1e-315."""
    res = ilcbench.simulate(config("wang_discrete"), ["iterations=25"])
    assert np.min(np.abs(res.trials["e"][:, 0])) == 0.0
    ax = res.plot("error").axes[0]
    low, high = ax.get_ylim()
    assert high / low < 1e14, (low, high)
    from ilcbench.figures.plots import error_floor

    assert error_floor([0.0, 1e-20, 1.0]) == pytest.approx(1e-12)
    assert error_floor([0.0, 1e-3, 1.0]) == 1e-3


def test_a_failing_figure_never_costs_the_run(run, monkeypatch):
    from ilcbench.figures import plots

    def broken(result):
        raise RuntimeError("no fonts")

    monkeypatch.setattr(plots, "convergence_figure", broken)
    r = run("wang_discrete", "iterations=2", plots=True)
    meta = __import__("json").loads((r.path / "meta.json").read_text())
    assert r.status == meta["status"] == "completed"
    assert any("figures failed" in w for w in meta["warnings"])


def test_shipped_readme_quickstart_in_python():
    """The README's Python example runs as printed (from the repository root)."""
    code = ("import ilcbench\nres = ilcbench.simulate('configs/delchev_pdp_matched.yaml', "
            "overrides=['iterations=5'])\nprint(res.summary['status'], "
            "res.metrics.shape, sorted(res.trials.data))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["completed", "(6,", "10)", "['e',", "'u',", "'u_fb',", "'x',",
                                  "'y']"]


@pytest.mark.parametrize("version", [1, 2, 3])
def test_run_directories_of_every_older_schema_are_read(version, tmp_path):
    """tests/data/schemaN was written by the code of schema N (commits aed4216, f9fff4f and
    5be40d0):
    read back, reported, its trajectories and metrics consistent."""
    import numpy as np

    from ilcbench.rundir.layout import SCHEMA_VERSION

    assert version < SCHEMA_VERSION
    src = ROOT / "tests" / "data" / f"schema{version}"
    res = api.load_result(src)
    assert res.status == "completed" and len(res.max_errors) == 4
    assert res.trials.iterations == [0, 1, 2, 3]
    info = res.trials.info
    tracked = [info["output_channels"].index(c) for c in info["tracked_channels"]]
    e = res.trials["e"][:, :, tracked]
    assert np.linalg.norm(e[-1], axis=1).max() == pytest.approx(res.summary["e_final"],
                                                                rel=1e-12)
    proc = cli("report", src, "--out", tmp_path / "rep")
    assert proc.returncode == 0, proc.stderr


def test_a_newer_schema_is_refused_with_a_clear_message(tmp_path):
    import shutil

    import h5py

    run = tmp_path / "new"
    shutil.copytree(ROOT / "tests" / "data" / "schema2", run)
    meta = json.loads((run / "meta.json").read_text())
    (run / "meta.json").write_text(json.dumps(meta | {"schema_version": 99}))
    with pytest.raises(EnvironmentFailure, match="schema 99, newer than this ilcbench"):
        api.load_result(run)
    proc = cli("report", run, "--out", tmp_path / "rep")
    assert proc.returncode == 1 and "upgrade ilcbench" in proc.stderr, proc.stderr
    (run / "meta.json").write_text(json.dumps(meta))
    with h5py.File(run / "trials.h5", "r+") as f:
        f.attrs["schema_version"] = 7
    with pytest.raises(EnvironmentFailure, match="trials.h5: written with run-directory schema 7"):
        _ = api.load_result(run).trials


def _check_named(ds, iterations, channels):
    """A trajectories dataset with every axis named and labelled."""
    assert ds["y"].dims == ("iteration", "time", "output_channel")
    assert ds["u"].dims == ds["u_fb"].dims == ("iteration", "time", "input_channel")
    assert ds["x"].dims[:2] == ("iteration", "time") and ds["x"].dims[2] == "state_channel"
    assert list(ds["iteration"].values) == iterations
    assert list(ds["output_channel"].values) == channels


def test_trials_h5_opens_in_xarray_with_named_dimensions(tmp_path):
    """trials.h5's dimension scales: xarray (h5netcdf) reads iteration, time and channel
    names with no ilcbench code, and Result.to_xarray() gives the same arrays."""
    xr = pytest.importorskip("xarray")
    pytest.importorskip("h5netcdf")
    out = tmp_path / "r"
    proc = cli("run", config("servo_two_mass"), "iterations=7", "storage.trajectories=every",
               "storage.every=3", "--out", out, "--no-plots", "-q")
    assert proc.returncode == 0, proc.stderr
    tree = xr.open_datatree(out / "trials.h5", engine="h5netcdf")
    plain = tree["iterations"].to_dataset(inherit=True)
    _check_named(plain, [0, 3, 6, 7], ["load angle"])
    assert plain["time"].attrs["units"] == "s" and plain.sizes["time"] == 501
    assert plain["time"].dtype == np.float64                 # seconds, not decoded as dates
    assert tree["reference"].dims == ("time", "output_channel")
    mine = api.load_result(out).to_xarray()
    _check_named(mine, [0, 3, 6, 7], ["load angle"])
    for name in ("u", "u_fb", "y", "e", "x"):
        np.testing.assert_array_equal(plain[name].values, mine[name].values)
    assert list(mine["input_unit"].values) == ["N m"]
    assert list(mine["output_unit"].values) == ["rad"]
    metrics = api.load_result(out).metrics.set_index("iteration")
    np.testing.assert_array_equal(mine["max_error"].values,
                                  metrics.loc[[0, 3, 6, 7], "max_error"].values)
    assert mine.attrs["status"] == "completed"
    tree.close()


def test_a_result_in_memory_converts_to_xarray():
    pytest.importorskip("xarray")
    res = ilcbench.simulate(config("wang_discrete"), ["iterations=3"])
    ds = res.to_xarray()
    _check_named(ds, [0, 1, 2, 3], list(res.trials.info["output_channels"]))
    np.testing.assert_array_equal(ds["e"].values, res.trials["e"])
    assert ds["max_error"].values[-1] == res.summary["e_final"]
    none = ilcbench.simulate(config("wang_discrete"), ["iterations=1",
                                                       "storage.trajectories=none"])
    empty = none.to_xarray()          # no trajectories kept: the grid and the reference
    assert empty.sizes["iteration"] == 0 and empty["reference"].shape == res.trials.reference.shape


def test_to_xarray_without_xarray_names_the_extra(tmp_path, monkeypatch):
    """A plain install has no xarray: to_xarray says which extra brings it."""
    from ilcbench.errors import UsageError

    res = ilcbench.simulate(config("linear_discrete"), ["iterations=1"])
    monkeypatch.setitem(sys.modules, "xarray", None)          # as if not installed
    with pytest.raises(UsageError, match=r"pip install 'ilcbench\[xarray\]'"):
        res.to_xarray()

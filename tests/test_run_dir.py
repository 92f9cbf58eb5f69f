"""The run directory (docs/run-directory.md), and bit-for-bit reproducibility."""

from __future__ import annotations

import h5py
import numpy as np
import pandas as pd
import pytest
from conftest import cli, config, read_json

from ilcbench.errors import UsageError
from ilcbench.rundir.layout import SCHEMA_VERSION


def test_complete_run_directory(run):
    r = run("wang_anticipatory", "iterations=5", plots=True)
    p = r.path
    names = {f.name for f in p.iterdir()}
    assert {"spec.yaml", "meta.json", "trials.h5", "metrics.csv", "summary.json",
            "plots"} <= names
    assert {f.name for f in (p / "plots").iterdir()} == {"convergence.png", "tracking.png",
                                                        "input.png"}
    meta = read_json(p / "meta.json")
    for key in ("ilcbench_version", "versions", "git", "argv", "seed", "start", "end",
                "status", "iterations_completed", "timings"):
        assert key in meta
    assert meta["status"] == "completed" and meta["iterations_completed"] == 6
    assert set(meta["timings"]) == {"simulate_s", "update_s", "write_s", "plot_s",
                                    "reference_s", "condition_s"}
    assert {"numpy", "numba", "h5py"} <= set(meta["versions"])
    summary = read_json(p / "summary.json")
    for key in ("e0", "e_final", "e_peak", "peak_ratio", "monotone", "first_nonmonotone",
                "iterations", "status", "condition"):
        assert key in summary
    # defect 9: how many trials ran, beside the learning updates between them
    assert summary["trials"] == 6 and summary["iterations"] == 5
    assert summary["condition_verdict"] == "satisfied"
    assert summary["condition_equation"] == "Wang 2000 (43)"
    assert summary["monotone_tolerance"] == 1e-6
    m = pd.read_csv(p / "metrics.csv")
    assert list(m.columns) == ["iteration", "max_error", "rms_error", "max_theta_l",
                               "rms_theta_l", "norm_error", "norm_theta_l"]
    assert list(m["iteration"]) == list(range(6))
    assert summary["e0"] == m["max_error"][0] and summary["e_final"] == m["max_error"].iloc[-1]
    with h5py.File(p / "trials.h5") as f:
        assert f["time"].shape == (61,) and f["reference"].shape == (61, 2)
        for name, width in (("u", 1), ("y", 2), ("e", 2), ("x", 2), ("u_fb", 1)):
            ds = f["iterations"][name]
            assert ds.shape == (6, 61, width) and ds.chunks == (1, 61, width)
            assert ds.compression is None          # storage.compression: none (measured)
            # defect 9: every dataset names its axes, channels and units
            assert list(ds.attrs["axes"]) == ["iteration", "sample", "channel"]
            assert len(ds.attrs["channels"]) == len(ds.attrs["units"]) == width
        assert list(f["iterations"]["y"].attrs["units"]) == ["rad", "rad/s"]
        assert list(f["iterations"]["u"].attrs["channels"]) == ["u"]
        assert f["time"].attrs["units"] == "s"
        assert f.attrs["schema_version"] == SCHEMA_VERSION
        assert "sampled_data" in f.attrs["spec"]
        assert list(f.attrs["output_channels"]) == ["theta_l", "omega_l"]
        e = f["iterations"]["e"][()]
        y = f["iterations"]["y"][()]
        np.testing.assert_array_equal(e, f["reference"][()][None] - y)


def _arrays(path):
    with h5py.File(path / "trials.h5") as f:
        return {k: f["iterations"][k][()] for k in f["iterations"]} | {"time": f["time"][()]}


def test_same_spec_and_seed_are_bit_identical_and_rerun_from_spec_yaml(run):
    a = run("wang_anticipatory_noisy", "iterations=3")
    b = run("wang_anticipatory_noisy", "iterations=3")
    c = run(a.path / "spec.yaml")
    A, B, C = _arrays(a.path), _arrays(b.path), _arrays(c.path)
    for key in A:
        assert A[key].tobytes() == B[key].tobytes() == C[key].tobytes(), key


def test_rerun_in_another_process_is_bit_identical(run, tmp_path):
    a = run("wang_anticipatory_noisy", "iterations=2")
    proc = cli("run", a.path / "spec.yaml", "--out", tmp_path / "again", "-q", "--no-plots")
    assert proc.returncode == 0, proc.stderr
    A, B = _arrays(a.path), _arrays(tmp_path / "again")
    assert all(A[k].tobytes() == B[k].tobytes() for k in A)


def test_default_directories_never_collide(tmp_path):
    from ilcbench import api

    paths = {api.run(config("wang_anticipatory"), ["iterations=0"], results_root=tmp_path,
                     plots=False).path for _ in range(3)}
    assert len(paths) == 3
    for p in paths:
        assert p.parent == tmp_path / "wang_anticipatory"
        stamp, digest = p.name.split("-")[:2], p.name.split("-")[2]
        assert len(stamp[0]) == 8 and len(stamp[1]) == 6 and len(digest) == 8


def test_non_empty_out_is_refused(tmp_path):
    from ilcbench import api

    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "x").write_text("keep me")
    with pytest.raises(UsageError, match="not empty"):
        api.run(config("wang_anticipatory"), out=tmp_path / "taken")
    assert (tmp_path / "taken" / "x").read_text() == "keep me"
    proc = cli("run", config("wang_anticipatory"), "--out", tmp_path / "taken")
    assert proc.returncode == 2 and "not empty" in proc.stderr and "Traceback" not in proc.stderr


def test_divergence_stops_keeps_completed_iterations_and_exits_1(tmp_path):
    out = tmp_path / "div"
    proc = cli("run", config("wang_anticipatory"), "law.gains.L=[[40, 40]]", "law.saturation=1e6",
               "stop.divergence=10", "--out", out, "--no-plots")
    assert proc.returncode == 1, proc.stderr
    meta, summary = read_json(out / "meta.json"), read_json(out / "summary.json")
    assert meta["status"] == summary["status"] == "diverged"
    assert "exceeds the divergence bound" in proc.stderr and "iteration" in proc.stderr
    m = pd.read_csv(out / "metrics.csv")
    with h5py.File(out / "trials.h5") as f:
        assert f["iterations"]["e"].shape[0] == len(m) == meta["iterations_completed"]
        assert np.all(np.isfinite(f["iterations"]["x"][()]))
    assert m["max_error"].iloc[-1] > 10 and np.all(m["max_error"].iloc[:-1] <= 10)


def test_tolerance_stops_early(run):
    r = run("wang_discrete", "stop.tolerance=1e-6")
    assert r.status == "completed" and r.max_errors[-1] <= 1e-6
    assert len(r.max_errors) < 31


def test_version_and_list():
    proc = cli("--version")
    assert proc.returncode == 0 and proc.stdout.startswith("ilcbench ")
    proc = cli("list")
    assert proc.returncode == 0
    for name in ("single_link", "scara", "linear", "sampled_data", "one_step",
                 "model_based_pdp", "computed_torque", "delchev"):
        assert name in proc.stdout


def test_run_prints_table_and_directory(tmp_path):
    proc = cli("run", config("wang_discrete"), "iterations=3", "--out", tmp_path / "r",
               "--no-plots")
    assert proc.returncode == 0, proc.stderr
    assert "iteration     max error     RMS error" in proc.stdout
    assert f"run directory: {tmp_path / 'r'}" in proc.stdout


def test_spec_yaml_is_the_resolved_spec_and_resolves_to_itself(run):
    """build never edits the spec it is given; spec.yaml says what really ran."""
    from ilcbench import api

    r = run("wang_anticipatory", "iterations=1")
    text = (r.path / "spec.yaml").read_text()
    assert "interpolation: hold" in text and "model: estimated" in text
    given = api.validate(config("wang_anticipatory"), ["iterations=1"])
    assert given.spec.law.interpolation == "hold"
    import yaml

    assert yaml.safe_load(config("wang_anticipatory").read_text())["law"].get(
        "interpolation") is None                       # the file itself leaves it open
    again = api.prepare(r.path / "spec.yaml")
    assert again.spec.to_yaml() == given.spec.to_yaml()
    discrete = run("wang_discrete", "iterations=1")
    assert "method: euler" in (discrete.path / "spec.yaml").read_text()

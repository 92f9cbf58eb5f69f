"""What is stored is a choice (issue 11 part 1): every iteration, every K-th, the first and
last, or none; raw or gzip chunks. Metrics, summary and meta are always complete."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from conftest import config

import ilcbench
from ilcbench import api


@pytest.mark.parametrize("choice, extra, stored", [
    ("all", [], list(range(8))),
    ("every", ["storage.every=3"], [0, 3, 6, 7]),
    ("first_last", [], [0, 7]),
    ("none", [], []),
])
def test_storage_choices_keep_the_iterations_they_say(tmp_path, choice, extra, stored):
    overrides = ["iterations=7", f"storage.trajectories={choice}", *extra]
    mem = ilcbench.simulate(config("wang_anticipatory_noisy"), overrides)
    disk = api.run(config("wang_anticipatory_noisy"), overrides, out=tmp_path / "r",
                   plots=True)
    full = ilcbench.simulate(config("wang_anticipatory_noisy"), ["iterations=7"])
    assert len(disk.max_errors) == len(mem.max_errors) == 8          # metrics: always all
    for res in (mem, api.load_result(disk.path)):
        assert res.trials.iterations == stored
        if stored:
            np.testing.assert_array_equal(res.trials["x"], full.trials["x"][stored])
    with h5py.File(disk.path / "trials.h5", "r") as f:
        assert list(f["stored_iterations"][()]) == stored
        assert f["iterations"]["e"].shape[0] == len(stored)
    assert (disk.path / "plots" / "convergence.png").exists()
    assert (disk.path / "plots" / "tracking.png").exists() == bool(stored)


def test_the_last_iteration_is_kept_when_a_run_stops_early(tmp_path):
    r = api.run(config("wang_discrete"), ["storage.trajectories=first_last",
                                         "stop.tolerance=1e-6"], out=tmp_path / "r",
                plots=False)
    last = len(r.max_errors) - 1
    assert 0 < last < 30 and api.load_result(r.path).trials.iterations == [0, last]


def test_gzip_chunks_are_the_datasets_own_filters(tmp_path):
    raw = api.run(config("delchev_pdp_matched"), ["iterations=2"], out=tmp_path / "raw",
                  plots=False)
    gz = api.run(config("delchev_pdp_matched"), ["iterations=2", "storage.compression=gzip"],
                 out=tmp_path / "gz", plots=False)
    with h5py.File(raw.path / "trials.h5") as a, h5py.File(gz.path / "trials.h5") as b:
        for name in ("u", "u_fb", "y", "e", "x"):
            assert b["iterations"][name].compression == "gzip"
            assert b["iterations"][name].shuffle
            assert a["iterations"][name][()].tobytes() == b["iterations"][name][()].tobytes()
    assert (gz.path / "trials.h5").stat().st_size < 0.85 * (raw.path / "trials.h5").stat().st_size


def test_a_long_study_streams_in_flat_memory(tmp_path):
    """10^5 iterations of a 100-sample linear plant, no trajectories stored: peak memory
    within 50 MB of a 10^3-iteration run, metrics.csv complete (issue 11 part 3)."""
    import subprocess
    import sys

    code = ("import resource, sys\nfrom ilcbench import api\n"
            "r = api.run(sys.argv[1], ['grid.h=null', 'grid.N=100', 'grid.T=1', "
            "f'iterations={sys.argv[2]}', 'stop.divergence=null', "
            "'storage.trajectories=none'], out=sys.argv[3], plots=False)\n"
            "print(r.status, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    procs = {n: subprocess.Popen([sys.executable, "-c", code, str(config("linear_discrete")),
                                  str(n), str(tmp_path / f"r{n}")], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
             for n in (1000, 100_000)}
    peaks = {}
    for n, proc in procs.items():
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        status, rss = out.split()
        assert status == "completed"
        peaks[n] = int(rss) / 1024
        lines = (tmp_path / f"r{n}" / "metrics.csv").read_text().splitlines()
        assert len(lines) == n + 2
    assert peaks[100_000] - peaks[1000] < 50, peaks


def test_replicates_aggregate_independent_noise_seeds(tmp_path):
    """--replicates R: each combination R times with its own seeds; replicates.csv holds the
    spread of e_final, and the curve bands are the quantiles of the per-seed runs."""
    import csv

    from ilcbench.campaign import sweep as sw
    from ilcbench.campaign.results import load_sweep
    from ilcbench.figures.plots import sweep_plots
    from ilcbench.simulation.metrics import bands

    p = sw.plan(config("wang_anticipatory_noisy"), ["law.gains.L=[[2,2]],[[1,1]]"],
                ["iterations=4"], False, replicates=5)
    assert len(p.combos) == 10 and len(set(p.seeds)) == 10
    result = sw.run_sweep(p, tmp_path / "s", workers=1)
    rows = result.rows
    assert [r["replicate"] for r in rows] == [0, 1, 2, 3, 4] * 2
    with open(tmp_path / "s" / "replicates.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 2 and {t["runs"] for t in table} == {"5"}
    for t, group in zip(table, (rows[:5], rows[5:]), strict=True):
        finals = np.array([r["e_final"] for r in group])
        assert float(t["e_final_mean"]) == pytest.approx(finals.mean(), rel=1e-12)
        assert float(t["e_final_std"]) == pytest.approx(finals.std(ddof=1), rel=1e-12)
        assert float(t["e_final_q95"]) == pytest.approx(np.quantile(finals, 0.95), rel=1e-12)
        # each replicate is the run `ilcbench run` gives with its seed
        alone = ilcbench.simulate(config("wang_anticipatory_noisy"),
                                  ["iterations=4", f"law.gains.L={group[2]['law.gains.L']}",
                                   f"seed={group[2]['seed']}"], keep=False)
        assert alone.summary["e_final"] == group[2]["e_final"]
    sweep = load_sweep(tmp_path / "s")
    curves = [sweep.metrics[r["run"]]["max_error"] for r in rows[:5]]
    b = bands(curves)
    np.testing.assert_allclose(b["q05"], np.quantile(np.stack(curves), 0.05, axis=0))
    np.testing.assert_allclose(b["q50"], np.median(np.stack(curves), axis=0))
    assert sweep_plots(sweep, tmp_path / "plots")[0].stat().st_size > 10_000


def test_sweeping_the_seed_is_a_replicate_axis_too(tmp_path):
    from ilcbench.campaign import sweep as sw

    p = sw.plan(config("wang_anticipatory_noisy"), ["seed=range(0,3)"], ["iterations=2"],
                False)
    assert p.replicate_axis == "seed" and p.seeds == [0, 1, 2]
    sw.run_sweep(p, tmp_path / "s", workers=1)
    text = (tmp_path / "s" / "replicates.csv").read_text()
    assert text.splitlines()[1].startswith("3,seed,3,")


def test_runs_of_one_layout_share_a_file_image_but_not_their_spec(tmp_path):
    """A new trials.h5 is copied from an image built once per layout (a sweep's runs differ
    only in their spec): every file still holds its own run's spec, and the same structure
    as a file built from nothing."""
    from ilcbench.rundir import writer as storage

    storage._IMAGES.clear()
    first = api.run(config("wang_discrete"), ["iterations=2"], out=tmp_path / "a", plots=False)
    second = api.run(config("wang_discrete"), ["iterations=2", "law.gains.L=[[1.5,2]]"],
                     out=tmp_path / "b", plots=False)
    assert len(storage._IMAGES) == 1
    storage._IMAGES.clear()
    fresh = api.run(config("wang_discrete"), ["iterations=2", "law.gains.L=[[1.5,2]]"],
                    out=tmp_path / "c", plots=False)

    def layout(path):
        with h5py.File(path / "trials.h5") as f:
            items = {}
            f.visititems(lambda name, obj: items.update({name: (
                getattr(obj, "shape", None), {k: str(v) for k, v in obj.attrs.items()})}))
            return items, {k: str(v) for k, v in f.attrs.items()}

    for result in (first, second, fresh):
        with h5py.File(result.path / "trials.h5") as f:
            # spec.yaml is a comment header, then the resolved spec the file holds
            assert (result.path / "spec.yaml").read_text().endswith(f.attrs["spec"])
    a, b, c = (layout(r.path) for r in (first, second, fresh))
    assert b == c
    assert a[0] == b[0] and a[1]["spec"] != b[1]["spec"]
    assert {k: v for k, v in a[1].items() if k != "spec"} == \
        {k: v for k, v in b[1].items() if k != "spec"}

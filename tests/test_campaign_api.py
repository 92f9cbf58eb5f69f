"""The campaign layer as a library: api.sweep / api.tune, their result objects, and the rules
(out directories, resume, locks, damaged studies) tested without a subprocess."""

from __future__ import annotations

import fcntl
import json

import numpy as np
import pytest
from conftest import config

from ilcbench import api
from ilcbench.campaign import executors
from ilcbench.campaign.results import SweepResult, TuneResult
from ilcbench.errors import EnvironmentFailure, SpecError, UsageError
from ilcbench.result import Result

LINEAR = config("linear_discrete")


@pytest.fixture
def inline():
    return executors.Inline()


def test_a_sweep_is_a_list_of_results_with_a_table(tmp_path, inline):
    sw = api.sweep(LINEAR, {"law.gains.L": [0.5, 1.0, 1.5]}, fixed=["iterations=4"],
                   out=tmp_path / "s", executor=inline, plots=False)
    assert isinstance(sw, SweepResult) and len(sw) == 3 and sw.status == "completed"
    assert list(sw.table["law.gains.L"]) == [0.5, 1.0, 1.5] and sw.failed == 0
    first = sw[0]
    assert isinstance(first, Result) and first.spec["law"]["gains"]["L"] == 0.5
    assert list(first.max_errors) == list(sw.metrics["runs/" + first.path.name]["max_error"])
    finals = [r.summary["e_final"] for r in sw]
    assert sw.best.summary["e_final"] == min(finals)
    assert sw[-1].path == sw[2].path and [r.path for r in sw[1:]] == [sw[1].path, sw[2].path]
    again = api.load_sweep(tmp_path / "s")
    assert again.table.equals(sw.table) and again.keys == ["law.gains.L"]
    assert "3 runs, 0 failed" in repr(again) and "<table" in again._repr_html_()
    fig = sw.plot()
    assert fig.axes[0].get_ylabel().startswith("max tracking error")
    with pytest.raises(ValueError, match="two swept keys"):
        sw.plot("heatmap")


def test_grid_as_texts_and_the_out_directory_rules(tmp_path, inline):
    sw = api.sweep(LINEAR, ["law.gains.L=linspace(0.5,1,2)"], fixed=["iterations=1"],
                   out=tmp_path / "a", executor=inline, plots=False)
    assert list(sw.table["law.gains.L"]) == [0.5, 1.0]
    with pytest.raises(UsageError, match="not an empty directory; use --resume"):
        api.sweep(LINEAR, {"law.gains.L": [1]}, out=tmp_path / "a", executor=inline)
    with pytest.raises(UsageError, match="give no KEY=VALUES"):
        api.sweep(grid={"law.gains.L": [1]}, resume=tmp_path / "a", executor=inline)
    with pytest.raises(UsageError, match="not a sweep directory"):
        api.sweep(resume=tmp_path, executor=inline)
    new = api.sweep(LINEAR, {"iterations": [0]}, executor=inline, plots=False,
                    results_root=tmp_path / "root")
    assert new.path.parent == tmp_path / "root" / "linear_discrete"
    assert new.path.name.startswith("sweep-")


def test_resume_runs_only_what_is_missing(tmp_path, inline):
    out = tmp_path / "s"
    sw = api.sweep(LINEAR, {"law.gains.L": [0.5, 1.0, 1.5]}, fixed=["iterations=3"], out=out,
                   executor=inline, plots=False)
    kept = (out / sw.table["run"][0] / "meta.json").read_text()
    import shutil

    shutil.rmtree(out / sw.table["run"][1])            # as if killed before it finished
    again = api.sweep(resume=out, executor=inline, plots=False)
    assert again.table["e_final"].tolist() == sw.table["e_final"].tolist()
    assert (out / sw.table["run"][0] / "meta.json").read_text() == kept     # not rerun


def test_a_damaged_sweep_file_is_named(tmp_path, inline):
    out = tmp_path / "s"
    api.sweep(LINEAR, {"iterations": [0, 1]}, out=out, executor=inline, plots=False)
    (out / "sweep.yaml").write_text("- just a list\n")
    with pytest.raises(EnvironmentFailure, match="sweep.yaml: damaged"):
        api.sweep(resume=out, executor=inline)
    with pytest.raises(EnvironmentFailure, match="sweep.yaml: damaged"):
        api.load_sweep(out)


def test_a_study_is_a_list_of_results_with_its_best(tmp_path, inline):
    study = api.tune(LINEAR, ["law.gains.L=0.5:4"], fixed=["iterations=6"], trials=5,
                     out=tmp_path / "t", executor=inline)
    assert isinstance(study, TuneResult) and len(study) == 5 and study.exit_code == 0
    best = study.best
    assert isinstance(best, Result)
    finals = [r.summary["e_final"] for r in study if r.status == "completed"]
    assert best.summary["e_final"] == min(finals)
    assert study.best_spec.exists() and study.table["trial"].tolist() == list(range(5))
    assert study.table.loc[0, "law.gains.L"] == 3.0          # the spec's own design first
    again = api.load_tune(tmp_path / "t")
    assert again.table.equals(study.table) and again.best.path == best.path
    assert "5 candidates" in repr(again)
    assert study.plot().axes[0].get_xlabel() == "candidate"


def test_the_same_study_again_continues_and_another_is_refused(tmp_path, inline):
    out = tmp_path / "t"
    args = dict(fixed=["iterations=4"], out=out, executor=inline)
    api.tune(LINEAR, ["law.gains.L=0.5:4"], trials=3, **args)
    more = api.tune(LINEAR, ["law.gains.L=0.5:4"], trials=5, **args)     # grows to 5
    assert len(more) == 5
    with pytest.raises(UsageError, match="nor this study's"):
        api.tune(LINEAR, ["law.gains.L=0.4:4"], trials=5, **args)
    with pytest.raises(UsageError, match="give no KEY=RANGE"):
        api.tune(space=["law.gains.L=0:1"], resume=out, executor=inline)


@pytest.mark.parametrize("space, words", [
    (["law.gains.nope=0:1"], "nope"),
    (["law.kind=0:1"], "law"),
    (["iterations=0.5:0.7"], "iterations"),
])
def test_an_untunable_space_is_a_spec_error_before_any_run(tmp_path, inline, space, words):
    with pytest.raises(SpecError) as info:
        api.tune(LINEAR, space, out=tmp_path / "t", executor=inline, trials=3)
    assert words in str(info.value) and "the search space" in str(info.value)
    assert not (tmp_path / "t" / "trials").exists()


def test_a_study_directory_is_claimed_by_one_process(tmp_path, inline):
    out = tmp_path / "t"
    api.tune(LINEAR, ["law.gains.L=0.5:4"], fixed=["iterations=2"], trials=2, out=out,
             executor=inline)
    with open(out / ".lock", "w") as held:         # another process's study in progress
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(UsageError, match="another ilcbench process"):
            api.tune(resume=out, executor=inline)
    assert len(api.tune(resume=out, executor=inline)) == 2


def test_a_torn_journal_line_is_dropped_and_other_damage_named(tmp_path, inline):
    out = tmp_path / "t"
    api.tune(LINEAR, ["law.gains.L=0.5:4"], fixed=["iterations=2"], trials=3, out=out,
             executor=inline)
    log = out / "study.log"
    whole = log.read_bytes()
    log.write_bytes(whole + b'{"op_code": 5, "worker_id": "x", "trial_id"')   # a kill mid-append
    study = api.tune(resume=out, executor=inline)
    assert len(study) == 3 and log.read_bytes() == whole           # torn tail dropped
    log.write_bytes(whole.replace(b"\n", b"\n\x00garbage\n", 1))
    with pytest.raises(EnvironmentFailure, match=r"study.log: damaged at line 2"):
        api.tune(resume=out, executor=inline)


@pytest.mark.parametrize("text, words", [
    ("", "not a study's command"),
    ("[1, 2]", "not a study's command"),
    ("base_name: x\nbase_dir: .\noverrides: []\nspace: [law.gains.L=0:1]\nbogus: 1\n",
     "unknown field(s) bogus"),
    ("base_name: x\nbase_dir: .\noverrides: []\nspace: [law.gains.L=0:1]\nmethod: grid\n",
     "choose optuna or stepwise"),
])
def test_a_damaged_tune_yaml_is_named(tmp_path, inline, text, words):
    out = tmp_path / "t"
    api.tune(LINEAR, ["law.gains.L=0.5:4"], fixed=["iterations=1"], trials=1, out=out,
             executor=inline)
    (out / "tune.yaml").write_text(text)
    with pytest.raises(EnvironmentFailure) as info:
        api.tune(resume=out, executor=inline)
    assert "tune.yaml: damaged" in str(info.value) and words in str(info.value)


def test_stepwise_through_the_api(tmp_path, inline):
    study = api.tune(LINEAR, ["law.gains.L=0.25,0.5,1"], fixed=["iterations=8"],
                     method="stepwise", stages=["law.gains.L: e_final<=1e-3"],
                     out=tmp_path / "t", executor=inline)
    assert study.design == {"law.gains.L": study.best.spec["law"]["gains"]["L"]}
    assert study.path_table is not None and len(study.path_table) >= 2
    assert np.isfinite(study.best.summary["e_final"])
    assert json.loads((tmp_path / "t" / "best.json").read_text())["method"] == "stepwise"

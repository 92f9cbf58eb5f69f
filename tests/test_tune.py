"""ilcbench tune: objectives by hand, the stepwise procedure on Delchev's design (his path),
Optuna's study on a small linear plant (determinism, pruning, kill and resume)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest
from conftest import ROOT, cli, config

from ilcbench.campaign import objectives as ob
from ilcbench.campaign import tune as tn
from ilcbench.errors import UsageError

LINEAR = config("linear_discrete")


# --- objectives and constraints, by hand -----------------------------------------------


def test_quantities_by_hand():
    e = [1.0, 0.5, 0.6, 1e-3, 2e-7, 1e-7]
    assert ob.parse_quantity("e0")(e) == 1.0
    assert ob.parse_quantity("e_final")(e) == 1e-7
    assert ob.parse_quantity("e_peak")(e) == 1.0
    assert ob.parse_quantity("peak_ratio")(e) == 1.0
    assert ob.parse_quantity("tail")(e) == 1e-3           # max of the last three
    assert ob.parse_quantity("monotone_violation")(e, {"monotone_tolerance": 0.0}) == \
        pytest.approx(0.1)                                  # the rise 0.5 -> 0.6, in e0
    assert ob.parse_quantity("iterations_to(1e-6)")(e) == 4
    # never reached: trials + log10(e_final / tol), so closer is better
    assert ob.parse_quantity("iterations_to(1e-8)")(e) == pytest.approx(6 + 1.0)
    assert ob.parse_quantity("e_final")([1.0, math.nan]) == math.inf


def test_constraints_by_hand():
    mono = ob.parse_constraint("monotone")
    assert mono.holds([1, 0.5, 0.2]) and not mono.holds([1, 0.5, 0.7])
    c = ob.parse_constraint("peak_ratio<=1")
    assert c.violation([1, 2, 0.5]) == pytest.approx(1.0) and c.holds([1, 0.9])
    strict = ob.parse_constraint("e0<0.5")
    assert not strict.holds([0.5]) and strict.holds([0.4])
    assert ob.parse_constraint("e_final>=1e-3").holds([1, 1e-2])
    assert [t.text for t in ob.parse_tests("monotone, e_final<=1e-5")] == \
        ["monotone", "e_final<=1e-5"]


@pytest.mark.parametrize("text, words", [
    ("e_fnal", "did you mean 'e_final'"), ("iterations_to(-1)", "positive number"),
    ("iterations_to(x)", "positive number"), ("peak_ratio=>1", "a test is"),
    ("e0<=abc", "not a number")])
def test_bad_quantities_and_tests_are_usage_errors(text, words):
    with pytest.raises(UsageError, match=words):
        ob.parse_constraint(text) if any(op in text for op in "<>=") else \
            ob.parse_quantity(text)


def test_search_space_parsing_and_steps():
    p = tn.parse_param("feedback.kp=0:8")
    assert (p.low, p.high, p.log, p.start) == (0.0, 8.0, False, 0.0)
    assert p.steps() == [1.0, 2.0, 4.0, 8.0]                # Delchev's doubling
    assert tn.parse_param("k=0.5:3").steps() == [1.0, 2.0]
    q = tn.parse_param("law.gains.lv=log(0.1,10)")
    assert q.log and q.low == 0.1 and q.steps() == [0.2, 0.4, 0.8, 1.6, 3.2, 6.4]
    c = tn.parse_param("feedback.kp=0.3,0.6,0.9,2")
    assert c.choices == [0.3, 0.6, 0.9, 2] and c.steps() == [0.6, 0.9, 2] and c.start == 0.3
    for bad in ("kp", "kp=8:0", "kp=log(0,1)", "kp=a:b", "kp=1,1"):
        with pytest.raises(UsageError):
            tn.parse_param(bad)


# --- the stepwise procedure retraces Delchev's path -------------------------------------


def test_stepwise_retraces_delchevs_path(tmp_path):
    """Kp where e_0 is least (about 1, his Fig. 6a), Kv until e_0 is acceptable (8, Fig. 6b),
    Lp the best step whose peak stays below e_0 (2: Lp = 4 and 8 exceed it, Fig. 7a), Lv
    until monotone and accurate (Fig. 7b)."""
    from ilcbench.campaign import executors

    setup = tn.Setup(
        base_text=config("delchev_pdp_matched").read_text(), base_name="delchev",
        base_dir=str(ROOT / "configs"), overrides=[],
        space=["feedback.kp=0,0.25,0.5,1,2,4,8", "feedback.kv=0:8", "law.gains.lp=0:8",
               "law.gains.lv=0:8"],
        method="stepwise",
        stages=["feedback.kp,feedback.kv: e0<=0.061",
                "law.gains.lp,law.gains.lv: e_final<=1e-5, monotone; peak_ratio<=1"])
    result = tn.tune(setup, tmp_path / "t", executors.make("local", 2))
    assert result.design == {"feedback.kp": 1, "feedback.kv": 8.0, "law.gains.lp": 2.0,
                                "law.gains.lv": 2.0}
    raised = [st.key for st in result.steps if st.key]
    assert raised == ["feedback.kp", "feedback.kv", "law.gains.lp", "law.gains.lv"]
    by = {json.dumps(e.params, sort_keys=True): e for e in result.evaluations}

    def ev(kp, kv, lp, lv):
        return by[json.dumps({"feedback.kp": kp, "feedback.kv": kv, "law.gains.lp": lp,
                              "law.gains.lv": lv}, sort_keys=True)]

    e0 = {kp: ev(kp, 0.0, 0.0, 0.0).summary["e0"] for kp in (0.25, 0.5, 1, 2, 4, 8)
          if kp != 8}
    assert min(e0, key=e0.get) == 1                    # Fig. 6a: e_0 least near Kp = 1
    assert ev(1, 8.0, 0.0, 0.0).summary["e0"] <= 0.061  # Delchev: 0.06028
    assert ev(1, 8.0, 4.0, 0.0).summary["peak_ratio"] > 1
    assert ev(1, 8.0, 8.0, 0.0).summary["peak_ratio"] > 1
    path = pd.read_csv(tmp_path / "t" / "path.csv")
    assert list(path["key"].fillna("")) == ["", "feedback.kp", "feedback.kv", "law.gains.lp",
                                            "law.gains.lv"]
    assert (tmp_path / "t" / "plots" / "path.png").stat().st_size > 10_000
    best = (tmp_path / "t" / "best.yaml").read_text()
    assert "kv: 8.0" in best and "lv: 2.0" in best


# --- optuna on a small linear plant -------------------------------------------------------


def _optuna_setup(**kw):
    base = dict(base_text=LINEAR.read_text(), base_name=str(LINEAR),
                base_dir=str(LINEAR.parent), overrides=["iterations=12"],
                space=["law.gains.L=0:15"], objectives=["e_final"], trials=14, seed=3)
    return tn.Setup(**(base | kw))


def test_optuna_study_is_reproducible_and_beats_the_spec_design(tmp_path):
    from ilcbench.campaign import executors

    runs = []
    for name in ("a", "b"):
        result = tn.tune(_optuna_setup(), tmp_path / name, executors.Inline())
        runs.append(pd.read_csv(tmp_path / name / "trials.csv"))
        assert result.reference is not None and result.reference.number == 0
        assert result.reference.params == {"law.gains.L": 3.0}     # the spec's own L
        assert result.best_evaluations[0].values[0] <= result.reference.values[0]
    cols = ["trial", "law.gains.L", "e_final", "state"]
    pd.testing.assert_frame_equal(runs[0][cols], runs[1][cols])
    table, best = runs[0], json.loads((tmp_path / "a" / "best.json").read_text())
    done = table[table["state"] == "COMPLETE"]
    assert best["objectives"]["e_final"] == done["e_final"].min()
    # a trial is pruned exactly when its error passed the spec's divergence bound (1e3)
    assert ((table["state"] == "PRUNED") == (table["e_peak"] > 1e3)).all()
    assert (tmp_path / "a" / "plots" / "history.png").exists()


def test_a_diverging_trial_is_pruned_and_the_study_goes_on(tmp_path):
    from ilcbench.campaign import executors

    setup = _optuna_setup(space=["law.gains.L=2,5,14,4"], trials=4)
    tn.tune(setup, tmp_path / "p", executors.Inline())
    table = pd.read_csv(tmp_path / "p" / "trials.csv")
    assert len(table) == 4
    pruned = table[table["state"] == "PRUNED"]
    assert list(pruned["law.gains.L"]) == [14]          # |1 - 14 * 0.2| = 1.8
    assert (pruned["status"] == "diverged").all()
    assert (table[table["law.gains.L"] != 14]["state"] == "COMPLETE").all()
    meta = json.loads((tmp_path / "p" / pruned["run"].iloc[0] / "meta.json").read_text())
    assert meta["iterations_completed"] < 13            # the blow-up stopped that run early


def test_constraints_mark_infeasible_trials_and_the_map(tmp_path):
    from ilcbench.campaign import executors

    setup = _optuna_setup(space=["law.gains.L=0.5:9", "law.saturation=1:50"],
                          constraints=["e_final<=1e-3"], trials=10)
    result = tn.tune(setup, tmp_path / "c", executors.Inline())
    table = pd.read_csv(tmp_path / "c" / "trials.csv")
    assert (table["feasible"] == (table["violation e_final<=1e-3"] <= 0)).all()
    assert all(e.feasible for e in result.best_evaluations)
    assert (tmp_path / "c" / "plots" / "map.png").exists()
    assert (tmp_path / "c" / "plots" / "contour.png").exists()


def test_several_objectives_give_a_pareto_front(tmp_path):
    from ilcbench.campaign import executors

    setup = _optuna_setup(objectives=["e_final", "e_peak"], trials=8)
    result = tn.tune(setup, tmp_path / "m", executors.Inline())
    front = result.best_evaluations
    assert front
    for a in front:          # no member of the front dominates another
        for b in front:
            assert not (all(x <= y for x, y in zip(a.values, b.values, strict=True))
                        and a.values != b.values)
    table = pd.read_csv(tmp_path / "m" / "trials.csv")
    done = table[table["state"] == "COMPLETE"][["trial", "e_final", "e_peak"]].to_numpy()
    expected = sorted(int(t) for t, f, p in done if not any(
        f2 <= f and p2 <= p and (f2, p2) != (f, p) for _, f2, p2 in done))
    assert sorted(json.loads((tmp_path / "m" / "best.json").read_text())["pareto"]) == \
        expected


def test_best_yaml_reruns_the_best_trial(tmp_path):
    from ilcbench import api
    from ilcbench.campaign import executors

    tn.tune(_optuna_setup(trials=5), tmp_path / "s", executors.Inline())
    best = json.loads((tmp_path / "s" / "best.json").read_text())
    rerun = api.run(tmp_path / "s" / "best.yaml", [], out=tmp_path / "r", plots=False)
    assert rerun.summary["e_final"] == best["summary"]["e_final"]


def test_a_killed_study_resumes_to_the_same_number_of_trials_without_duplicates(tmp_path):
    out = tmp_path / "k"
    args = [sys.executable, "-m", "ilcbench", "tune", str(LINEAR), "law.gains.L=0:9.5",
            "--set", "iterations=60", "--trials", "40", "--seed", "1", "--workers", "1",
            "--out", str(out)]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        done = [d for d in (out / "trials").glob("[0-9]*")] if (out / "trials").exists() \
            else []
        if len(done) >= 8:
            break
        time.sleep(0.05)
    if proc.poll() is not None:
        pytest.skip("the study finished before it could be killed")
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = {d.name: (d / "meta.json").read_text() for d in (out / "trials").glob("[0-9]*")
              if (d / "summary.json").exists()}
    assert before
    r = cli("tune", "--resume", out)
    assert r.returncode == 0, r.stderr
    dirs = sorted(d.name for d in (out / "trials").glob("[0-9]*"))
    numbers = [int(n.split("-")[0]) for n in dirs]
    assert len(numbers) == len(set(numbers))                  # one directory per trial
    for name, meta in before.items():                         # told from disk, not rerun
        assert (out / "trials" / name / "meta.json").read_text() == meta
    table = pd.read_csv(out / "trials.csv")
    import optuna

    study = optuna.load_study(study_name=tn.STUDY, storage=optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(out / "study.log"))))
    lost = set(study.user_attrs.get("lost", []))
    counted = [t for t in study.trials if t.state.is_finished() and t.number not in lost]
    assert len(counted) == 40
    assert len(table) == len({t.number for t in counted})
    assert not list((out / "trials").glob(".tmp-*"))


@pytest.mark.parametrize("args, words", [
    (["law.gains.L=5:1"], "a < b"),
    (["law.gains.L=0:9", "--objective", "e_fnal"], "did you mean 'e_final'"),
    (["law.gains.L=0:9", "--method", "stepwise"], "needs its stages"),
    (["law.gains.L=0:9", "--method", "grid"], "choose optuna or stepwise"),
    (["law.gains.L=0:9", "--method", "stepwise", "--stage", "feedback.kp: e0<=1"],
     "not a tuned key"),
    (["law.gains.L=0:9", "--set", "law.gainz.L=1"], "gainz"),
    (["law.gains.L=0:9", "--prune-above", "nan"], "give a positive number"),
    (["law.gains.L=[1,2]"], "a tuned value is a number"),
])
def test_bad_tune_commands_exit_2(tmp_path, args, words):
    r = cli("tune", LINEAR, *args, "--out", tmp_path / "x", "--trials", "2")
    assert r.returncode == 2, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr


def test_the_tune_command_prints_the_best_design(tmp_path):
    r = cli("tune", LINEAR, "law.gains.L=1:9", "--set", "iterations=10", "--trials", "6",
            "--workers", "1", "--out", tmp_path / "t")
    assert r.returncode == 0, r.stderr
    assert "best: candidate" in r.stdout and "the spec's design (candidate 0)" in r.stdout
    again = cli("tune", LINEAR, "law.gains.L=1:9", "--set", "iterations=10", "--trials", "8",
                "--workers", "1", "--out", tmp_path / "t")      # the same command: continues
    assert again.returncode == 0, again.stderr
    assert len(pd.read_csv(tmp_path / "t" / "trials.csv")) == 8
    other = cli("tune", LINEAR, "law.gains.L=1:5", "--trials", "2", "--out", tmp_path / "t")
    assert other.returncode == 2 and "nor this study's" in other.stderr
    r = cli("report", tmp_path / "t", "--out", tmp_path / "rep")
    assert r.returncode == 0, r.stderr
    report = (tmp_path / "rep" / "report.html").read_text()
    assert "best.yaml" in report and "optimisation history" in report

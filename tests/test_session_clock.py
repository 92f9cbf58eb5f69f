"""The error a session stores, reports and learns from is the machine's, on the machine's own
clock: measured against a stand-in rig (examples/rig.py's machine) that logs before and after
the trial, on a clock of its own, with and without the input column, and lags."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from conftest import ROOT, config

from ilcbench.machine import Session
from ilcbench.machine.ingest import LogError
from ilcbench.machine.rehearse import Machine

SPEC = config("machine_rehearsal")
START = 3.7            # the rig clock's time at the trial's start
RIG = ["plant.rehearsal.lead=0.2", "plant.rehearsal.tail=0.2",
       f"plant.rehearsal.clock_offset={START}", "plant.rehearsal.jitter=0"]


def raw_error(exp, log, start: float) -> np.ndarray:
    """y_d minus the raw log's outputs interpolated at the true start (no filter)."""
    frame = pd.read_csv(log)
    y = np.interp(start + exp.t, frame["time"].to_numpy(), frame["y [mm]"].to_numpy())
    return exp.yd[:, 0] - y


@pytest.mark.parametrize("delay", [0.0, 0.004, 0.020])
@pytest.mark.parametrize("evidence", ["input", "trigger"])
def test_the_reported_error_is_the_raw_log_at_the_true_start(tmp_path, delay, evidence):
    """A machine that lags 0, 4 or 20 ms behind its input, logging 0.2 s before and after the
    trial: the stored error equals the raw log at the true start to within its noise
    (1e-4), and the delay is reported, not removed. Found from the logged input (trial 0's
    input is zero, so its start is given), or from a trigger line without an input column."""
    spec = [*RIG, f"plant.rehearsal.delay={delay}"]
    spec += ["plant.rehearsal.log_input=false"] if evidence == "trigger" else \
        ["plant.log.trigger=null"]
    session = Session.start(SPEC, out=tmp_path / "s", overrides=spec)
    exp = session.experiment
    for k in range(4):
        _, u = session.next_input()
        log = Machine(exp, seed=k).log(u, tmp_path / f"log_{k}.csv")
        given = START if evidence == "input" and k == 0 else None
        entry = session.record(log, t0=given)
        raw = raw_error(exp, log, START)
        stored = session.result.trials["e"][k][:, 0]
        assert np.max(np.abs(stored - raw)) < 3e-4, (k, np.max(np.abs(stored - raw)))
        assert entry["metrics"]["max_error"] == pytest.approx(np.max(np.abs(raw)), abs=3e-4)
        a = entry["alignment"]
        assert a["t0"] == pytest.approx(START, abs=1e-9) and a["lag"] == 0.0
        if k:
            assert a["delay_estimate"] == pytest.approx(delay, abs=5e-4)
            assert ("input:" if evidence == "input" else "trigger:") in a["alignment"]
            assert "not removed" in a["alignment"] or delay == 0.0


def test_a_start_that_nothing_on_the_log_says_is_refused_saying_what_to_give(tmp_path):
    """No input column, no trigger, a log longer than the trial: exit 2 naming what to give
    (nothing is recorded); given the start time, it records; a log that spans exactly the
    trial starts at its first sample."""
    from typer.testing import CliRunner

    from ilcbench.cli import app

    spec = [*RIG, "plant.rehearsal.log_input=false", "plant.log.trigger=null"]
    session = Session.start(SPEC, out=tmp_path / "s", overrides=spec)
    _, u = session.next_input()
    log = Machine(session.experiment).log(u, tmp_path / "log.csv")
    r = CliRunner().invoke(app, ["session", "record", str(session.path), str(log)])
    assert r.exit_code == 2 and "the trial's start is ambiguous" in r.output, r.output
    for hint in ("--trigger COLUMN", "--t0 SECONDS", "--align first"):
        assert hint in r.output
    assert session.ledger()["trials"] == []
    r = CliRunner().invoke(app, ["session", "record", str(session.path), str(log), "--t0",
                                 str(START)])
    assert r.exit_code == 0 and "start: given, 3.7 s" in r.output, r.output
    exact = Machine(session.experiment, lead=0.0, tail=0.0).log(session.next_input()[1],
                                                                 tmp_path / "exact.csv")
    entry = session.record(exact)
    assert "the log spans the trial" in entry["alignment"]["alignment"]
    assert entry["alignment"]["t0"] == pytest.approx(START)


def test_a_declared_measurement_lag_is_removed_and_said(tmp_path):
    """A lag of the logging chain that the lab declares (plant.log.lag) is removed: the
    outputs are read that much later, and the record says so."""
    spec = [*RIG, "plant.rehearsal.delay=0.004", "plant.log.lag=0.004"]
    session = Session.start(SPEC, out=tmp_path / "s", overrides=spec)
    exp = session.experiment
    for k in range(2):
        _, u = session.next_input()
        log = Machine(exp, seed=k).log(u, tmp_path / f"log_{k}.csv")
        entry = session.record(log)
    raw = raw_error(exp, log, START + 0.004)
    assert np.max(np.abs(session.result.trials["e"][1][:, 0] - raw)) < 3e-4
    assert entry["alignment"]["lag"] == 0.004
    assert "a declared measurement lag of 4 ms removed" in entry["alignment"]["alignment"]
    notebook = pd.read_csv(session.path / "notebook.csv")
    assert "measurement lag" in notebook.loc[1, "alignment"]


def test_a_quarter_rate_log_and_a_pandas_hdf_log_are_read(tmp_path):
    """A 25 Hz log against the 100 Hz grid (a quarter of its rate, which the docs allow),
    and a log written by pandas' DataFrame.to_hdf (PyTables' layout)."""
    pytest.importorskip("tables")
    session = Session.start(SPEC, out=tmp_path / "s", overrides=["plant.rehearsal.rate=25"])
    _, u = session.next_input()
    log = Machine(session.experiment).log(u, tmp_path / "slow.csv")
    entry = session.record(log)
    assert entry["alignment"]["log_rate_hz"] == pytest.approx(25, rel=1e-3)
    _, u = session.next_input()
    frame = pd.read_csv(Machine(session.experiment, seed=1).log(u, tmp_path / "fast.csv"))
    frame.to_hdf(tmp_path / "store.h5", key="log")
    entry = session.record(tmp_path / "store.h5")
    assert entry["trial"] == 1 and entry["log"].endswith(".h5")


def test_the_rig_script_takes_the_stand_ins_options(tmp_path):
    """examples/rig.py, as a lab would run it: a log without the input column, lagging."""
    import subprocess
    import sys

    session = Session.start(SPEC, out=tmp_path / "s")
    log = tmp_path / "log.csv"
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "rig.py"), str(session.path),
                        str(log), "--no-input", "--delay", "0.02", "--offset", "9"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    frame = pd.read_csv(log)
    assert list(frame.columns) == ["time", "trigger", "y [mm]"]
    entry = session.record(log)
    assert entry["alignment"]["t0"] == pytest.approx(9.0, abs=1e-4)
    with pytest.raises(LogError, match="the same file"):
        session.record(log)


@pytest.mark.parametrize("start", [0.1, 0.1003, 0.10071, 0.1011])
def test_a_held_inputs_start_is_found_to_a_fraction_of_a_log_sample(start):
    """A 730 Hz log of an input held on a 200 Hz grid, starting between two log samples:
    the start is found to well within a log sample (1.37 ms), from where the input's steps
    fall among the log's samples."""
    from ilcbench.machine.ingest import best_offset, held_start

    h, n = 0.005, 301
    t = np.arange(n) * h
    rng = np.random.default_rng(1)
    sent = np.cumsum(rng.normal(size=(n, 1)), axis=0) * 0.01 + 0.3 * np.sin(2 * np.pi * t)[:, None]
    step = 1 / 730
    lt = 0.00037 + np.arange(int(2.4 * 730)) * step
    k = np.floor((lt - start) / h + 1e-9).astype(int)
    logged = np.where((k < 0)[:, None], 0.0, sent[np.clip(k, 0, n - 1)])
    near, _ = best_offset(lt, logged, sent, h, step, True)
    assert held_start(lt, logged, sent, near, h, step, np.zeros(1)) == \
        pytest.approx(start, abs=0.1 * step)

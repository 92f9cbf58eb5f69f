"""ILC on a machine: sessions, logged data, safety gates, rehearsals (issue 20)."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
from conftest import cli, config

import ilcbench
from ilcbench import api
from ilcbench.errors import SpecError, UsageError
from ilcbench.machine import Session
from ilcbench.machine.gates import GateRefused
from ilcbench.machine.ingest import LogError
from ilcbench.machine.rehearse import Machine, rehearse

SPEC = config("machine_rehearsal")


@pytest.fixture(scope="module")
def _rehearsed(tmp_path_factory):
    """A session of SPEC rehearsed for two trials, made once per module."""
    return rehearse(SPEC, out=tmp_path_factory.mktemp("rehearsed") / "s", trials=2).path


@pytest.fixture
def two_trials(_rehearsed, tmp_path):
    """``two_trials(name)``: a copy of that session of one's own, in tmp_path/name (each
    test its own session, without rehearsing one each time)."""
    def copy(name: str = "s") -> Session:
        shutil.copytree(_rehearsed, tmp_path / name)
        return Session(tmp_path / name)
    return copy
ACTUAL = ("plant={kind: transfer_function, num: [27.5], den: [1, 7, 25], model_num: [25.0], "
          "model_den: [1, 7, 25], h: 0.01}")


def test_a_rehearsed_session_converges_as_the_simulated_experiment(tmp_path):
    """The machine is 10 % off the model, logged at 1 kHz on its own clock (offset, jitter)
    against a 100 Hz grid, with a 3 ms transport delay, noise, and one outlier that is
    rejected: it converges as the simulated experiment does, and the outlier changes
    nothing that follows."""
    session = rehearse(SPEC, out=tmp_path / "s", outliers=(4,))
    trials = session.ledger()["trials"]
    # the plan counts accepted trials: the rejected outlier used none of the 13
    assert [t["accepted"] for t in trials] == [True] * 4 + [False] + [True] * 9
    accepted = [t["metrics"]["max_error"] for t in trials if t["accepted"]]
    sim = ilcbench.simulate(SPEC, [ACTUAL, "safety=null"]).max_errors
    assert len(accepted) == len(sim) == 13
    # trial by trial as the simulation while the error is large; then the machine's own
    # 3 ms delay, which the simulated plant lacks and which is the machine's error, keeps
    # it near 1e-2
    assert np.allclose(accepted[:6], sim[:6], rtol=0.05)
    assert accepted[-1] < 1.2e-2 and accepted[-1] > 2 * sim[-1]
    for t in trials[1:]:
        a = t["alignment"]
        assert a["t0"] == pytest.approx(12.5, abs=5e-4)      # the log's clock, found
        assert a["lag"] == 0.0                                 # nothing removed
        if t["accepted"]:
            assert a["delay_estimate"] == pytest.approx(3e-3, abs=7e-4)   # reported
        assert "anti-aliased decimation" in a["resampling"]
    assert trials[5]["basis"] == 3                # learned from the last accepted trial
    clean = rehearse(SPEC, out=tmp_path / "clean", trials=5)
    assert (session.path / trials[5]["input"]).read_bytes() == \
        (clean.path / "inputs" / "input_004.csv").read_bytes()
    res = ilcbench.load_result(session.path)
    assert res.status == "completed" and list(res.metrics["accepted"]) == \
        [1.0] * 4 + [0.0] + [1.0] * 9
    assert res.summary["rejected"] == [4] and res.summary["e_final"] == accepted[-1]
    assert res.trials["y"].shape == (14, 201, 1)
    notebook = pd.read_csv(session.path / "notebook.csv")
    assert notebook.loc[4, "rejected_why"].startswith("rehearsal: an outlier")
    assert "growth guard" in notebook.loc[4, "gates"]


def _log(session, tmp_path, name="trial.csv", seed=0, **change):
    """The next trial's log from the rehearsal machine, changed as asked."""
    _, u = session.next_input()
    path = Machine(session.experiment, seed).log(u, tmp_path / name)
    if change:
        frame = pd.read_csv(path)
        for fn in change.values():
            frame = fn(frame)
        frame.to_csv(path, index=False)
    return path


@pytest.mark.parametrize("change, words", [
    ({"drop": lambda f: f.drop(columns=["y [mm]"])}, "no column 'y'"),
    ({"rename": lambda f: f.rename(columns={"y [mm]": "yy"})}, "(did you mean 'yy'"),
    ({"nan": lambda f: f.assign(**{"y [mm]": f["y [mm]"].where(f.index != 40)})},
     "'y' is not finite at row 41"),
    ({"back": lambda f: f.assign(time=f["time"].where(f.index != 30, 0.0))},
     "time is not strictly increasing at row 31"),
    ({"short": lambda f: f.iloc[: len(f) // 2]},
     "does not cover the trial: the log spans [12.449995, 13.498993] s, the trial is "
     "[12.499984, 14.499984] s"),
    ({"units": lambda f: f.rename(columns={"y [mm]": "y [m]"})}, "is in m, the spec says mm"),
    ({"notime": lambda f: f.rename(columns={"time": "clock"})}, "no time column"),
])
def test_a_bad_log_is_a_clear_error_and_changes_nothing(two_trials, tmp_path, change, words):
    session = two_trials()
    before = {p.name: p.read_bytes() for p in session.path.iterdir() if p.is_file()}
    bad = _log(session, tmp_path, **change)
    with pytest.raises(LogError) as info:
        session.record(bad)
    assert str(bad) in str(info.value) and words in str(info.value), str(info.value)
    after = {p.name: p.read_bytes() for p in session.path.iterdir() if p.is_file()}
    assert after == before
    r = cli("session", "record", session.path, bad)
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr


def test_the_same_log_twice_and_two_records_at_once_are_refused(tmp_path):
    session = rehearse(SPEC, out=tmp_path / "s", trials=1)
    log = _log(session, tmp_path)
    session.record(log)
    with pytest.raises(LogError, match="the same file as trial 1"):
        session.record(log)
    other = _log(session, tmp_path, "other.csv")
    with open(session.path / ".lock", "w") as held:      # a record in progress elsewhere
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(UsageError, match="another session command is running"):
            session.record(other)
        r = cli("session", "record", session.path, other)
        assert r.returncode == 2 and "another session command" in r.stderr
    assert len(session.ledger()["trials"]) == 2


@pytest.mark.parametrize("where", ["after the log is copied", "before the commit"])
def test_a_record_killed_midway_leaves_the_session_as_before(two_trials, tmp_path, monkeypatch,
                                                              where):
    session = two_trials()
    files = ("session.json", "metrics.csv", "notebook.csv", "next_input.csv", "summary.json")
    before = {name: (session.path / name).read_bytes() for name in files}
    log = _log(session, tmp_path)
    target = "_append_trajectory" if where == "after the log is copied" else "_commit"
    real = getattr(Session, target)

    def killed(self, *args, **kw):
        if target == "_append_trajectory":
            real(self, *args, **kw)         # the row is written, not counted
        raise KeyboardInterrupt               # the process dies here

    monkeypatch.setattr(Session, target, killed)
    with pytest.raises(KeyboardInterrupt):
        session.record(log)
    monkeypatch.setattr(Session, target, real)
    fresh = Session(session.path)
    assert fresh.status()["trials"] == 2
    assert {name: (session.path / name).read_bytes() for name in files} == before
    assert ilcbench.load_result(session.path).trials["y"].shape[0] == 2
    fresh.record(log)                      # and the same log records cleanly now
    assert fresh.status()["trials"] == 3


def test_the_growth_guard_stops_a_diverging_law_before_its_input_is_written(tmp_path):
    """The model's sign is wrong: every update makes things worse; the guard refuses the
    input that would have gone to the machine."""
    spec = ["plant.model.num=[-25.0]", "safety.change=null", "safety.output=null",
            "safety.amplitude=null", "safety.rate=null", "safety.growth=1.5"]
    session = rehearse(SPEC, spec, out=tmp_path / "s", trials=6)
    trials = session.ledger()["trials"]
    refused = session.ledger()["refused"]
    assert refused is not None and "growth guard" in refused["why"]
    k = refused["trial"]
    assert trials[k]["metrics"]["max_error"] > 1.5 * trials[k - 1]["metrics"]["max_error"]
    assert len(trials) == k + 1 < 6                      # the rehearsal stopped there
    pending = session.ledger()["pending"]
    assert pending["input"] == trials[k]["input"]        # the previous input, kept
    assert (session.path / "next_input.csv").read_bytes() == \
        (session.path / trials[k]["input"]).read_bytes()
    assert not (session.path / "inputs" / f"input_{k + 1:03d}.csv").exists()
    # the same through the command: the trial that grows is recorded, its input refused
    again = rehearse(SPEC, spec, out=tmp_path / "t", trials=k)
    r = cli("session", "record", again.path, _log(again, tmp_path))
    assert r.returncode == 1 and "refused: growth guard" in r.stderr, r.stdout + r.stderr
    assert "next_input.csv is left as it was" in r.stderr
    assert len(again.ledger()["trials"]) == k + 1
    r = cli("session", "record", again.path, _log(again, tmp_path, "b.csv", seed=1), "--force")
    assert r.returncode == 0, r.stderr


def test_a_rate_limited_input_is_clipped_and_says_so(tmp_path):
    session = rehearse(SPEC, ["safety.rate=0.5", "safety.change=null"], out=tmp_path / "s",
                       trials=2)
    gates = session.ledger()["trials"][0]["gates"]
    assert gates and gates[0]["gate"] == "rate" and gates[0]["action"] == "clipped"
    _, u = session.next_input()
    assert np.max(np.abs(np.diff(u[:, 0]))) / 0.01 <= 0.5 * (1 + 1e-9)
    r = cli("session", "status", session.path)
    assert r.returncode == 0
    notebook = pd.read_csv(session.path / "notebook.csv")
    assert "rate: u exceeds 0.5/s" in notebook.loc[0, "gates"] and "clipped" in \
        notebook.loc[0, "gates"]


def test_the_change_gate_refuses_and_the_output_gate_predicts(tmp_path):
    session = rehearse(SPEC, ["safety.change=0.01"], out=tmp_path / "s", trials=3)
    refused = session.ledger()["refused"]
    assert refused["trial"] == 0 and refused["why"].startswith("change: u exceeds 0.01")
    session = rehearse(SPEC, ["safety.output=0.5", "safety.change=null"], out=tmp_path / "o",
                       trials=3)
    assert "output: the model predicts |y|" in session.ledger()["refused"]["why"]


def _ms(text: str) -> str:
    """A log's text with its time in milliseconds (its header saying so)."""
    lines = text.splitlines()
    out = [lines[0].replace("time", "time [ms]", 1)]
    for line in lines[1:]:
        t, rest = line.split(",", 1)
        out.append(f"{float(t) * 1e3!r},{rest}")
    return "\n".join(out) + "\n"


def _units_row(text: str) -> str:
    """The header's units moved to a row of their own under it (a DAQ's export)."""
    lines = text.splitlines()
    names = [c.split(" [")[0] for c in lines[0].split(",")]
    units = ["s"] + [c.split(" [")[1].rstrip("]") if " [" in c else ""
                     for c in lines[0].split(",")[1:]]
    return "\n".join([",".join(names), ",".join(units), *lines[1:]]) + "\n"


LAB_WRITTEN = {
    "semicolons and decimal commas": lambda text: text.replace(",", ";").replace(".", ","),
    "tabs": lambda text: text.replace(",", "\t"),
    "comment lines above the header": lambda text: "# DAQ export\n#   rate 1 kHz\n" + text,
    "a byte-order mark and CRLF": lambda text: "\ufeff" + text.replace("\n", "\r\n"),
    "a row of units": _units_row,
    "time in ms": _ms,
    "numpy.savetxt's commented header": lambda text: "# " + text,
}


@pytest.mark.parametrize("name", list(LAB_WRITTEN))
def test_a_log_as_labs_write_it_reads_as_the_plain_one(two_trials, tmp_path, name):
    """Spreadsheets and DAQs write CSV their own ways: the same log, read the same (its
    columns, units and time in seconds), and recorded the same."""
    from ilcbench.machine.ingest import read_log

    session = two_trials()
    plain = _log(session, tmp_path)
    other = tmp_path / "lab.csv"
    other.write_bytes(LAB_WRITTEN[name](plain.read_text()).encode("utf-8"))
    a, b = read_log(plain), read_log(other)
    assert list(a.columns) == list(b.columns) and a.time == b.time
    assert {k: v for k, v in b.units.items() if k != b.time} == a.units
    for column in a.columns:
        assert np.allclose(a.columns[column], b.columns[column], rtol=1e-12, atol=0)
    copy = two_trials("copy")
    got, want = copy.record(other)["metrics"], session.record(plain)["metrics"]
    assert got["max_error"] == pytest.approx(want["max_error"], rel=1e-9)


def test_iso_date_times_are_seconds_since_the_first(two_trials, tmp_path):
    """A PLC's or a database's time stamps (ISO 8601, with a zone or without): the same
    log, its clock starting at zero, recorded the same."""
    from ilcbench.machine.ingest import read_log

    session = two_trials()
    plain = _log(session, tmp_path)
    frame = pd.read_csv(plain)
    start = pd.Timestamp("2026-12-22T05:00:00")
    frame["time"] = [(start + pd.Timedelta(seconds=t)).isoformat() for t in frame["time"]]
    stamped = tmp_path / "stamped.csv"
    frame.to_csv(stamped, index=False)
    a, b = read_log(plain), read_log(stamped)
    assert np.abs((a.t - a.t[0]) - b.t).max() < 1e-8 and b.units["time"] == "s"
    copy = two_trials("copy")
    got, want = copy.record(stamped)["metrics"], session.record(plain)["metrics"]
    assert got["max_error"] == pytest.approx(want["max_error"], rel=1e-6)


@pytest.mark.parametrize("change, words", [
    (lambda text: text.replace("time,", "time [h],", 1), "time column 'time' is in h"),
    (lambda text: _ms(text).replace("time [ms]", "time", 1),
     "times more coarsely than the 100 Hz grid: it cannot carry the trial (is its time in "
     "ms"),
    (lambda text: text.replace("y [mm]", "Y [mm]", 1), "no column 'y' (did you mean 'Y'?)"),
    (lambda text: "\n".join(line if k != 41 else line.rsplit(",", 1)[0] + ","
                            for k, line in enumerate(text.splitlines())),
     "column 'y' is not finite at row 41 (missing: empty, NaN or NA)"),
    (lambda text: "\n".join(line if k != 12 else line.rsplit(",", 1)[0] + ",overload"
                            for k, line in enumerate(text.splitlines())),
     "column 'y' is not numbers (row 12: 'overload')"),
])
def test_a_log_whose_time_or_columns_cannot_be_trusted_is_refused(two_trials, tmp_path, change,
                                                                  words):
    """A time in ms that its header does not name reads as a log a thousand times slower:
    refused, not learned from (an unknown time unit too); a column differing in case is
    suggested; an empty field names its row."""
    session = two_trials()
    bad = _log(session, tmp_path)
    bad.write_text(change(bad.read_text()))
    with pytest.raises(LogError) as info:
        session.record(bad)
    assert words in str(info.value), str(info.value)


def test_a_trial_run_with_the_last_input_again_is_refused_unless_forced(tmp_path):
    """The rig played the previous trial's input instead of next_input.csv (a file not
    copied): its logged input says so, and learning from it would take the wrong step. The
    log is refused (exit 2, nothing changed); --force records it, noted."""
    session = rehearse(SPEC, out=tmp_path / "s", trials=3)
    machine = Machine(session.experiment, 7)
    _, old = session.next_input()
    session.record(machine.log(old, tmp_path / "t3.csv"))
    before = {p.name: p.read_bytes() for p in session.path.iterdir() if p.is_file()}
    stale = machine.log(old, tmp_path / "t4.csv")
    r = cli("session", "record", session.path, stale)
    assert r.returncode == 2, r.stderr
    assert "the logged input is trial 3's input" in r.stderr, r.stderr
    assert "did not play the input it was sent" in r.stderr
    assert {p.name: p.read_bytes() for p in session.path.iterdir() if p.is_file()} == before
    entry = session.record(stale, force=True)
    assert entry["trial"] == 4 and any("trial 3's input" in n for n in entry["notes"])
    _, new = session.next_input()
    played = session.record(machine.log(new, tmp_path / "t5.csv"))    # the right one: no word
    assert not any("input" in n for n in played["notes"])


def test_a_repeated_time_stamp_is_named_as_a_number(two_trials, tmp_path):
    from ilcbench.machine.ingest import read_log

    session = two_trials()
    log = _log(session, tmp_path, back=lambda f: f.assign(time=f["time"].where(
        f.index != 30, f["time"].shift(1))))
    with pytest.raises(LogError, match=r"at row 31 \(\d+\.\d+ then \d+\.\d+\)"):
        session.record(log)
    assert read_log(log).units == {"u": "V", "y": "mm"}


@pytest.mark.parametrize("suffix", [".parquet", ".h5"])
def test_parquet_and_hdf5_logs(two_trials, tmp_path, suffix):
    session = two_trials()
    _, u = session.next_input()
    log = Machine(session.experiment).log(u, tmp_path / f"trial{suffix}")
    entry = session.record(log)
    assert entry["log"].endswith(suffix) and entry["alignment"]["delay_estimate"] > 0


def test_an_hdf5_log_of_column_vectors(two_trials, tmp_path):
    """MATLAB and h5py users write (n, 1) columns or (1, n) rows: each is a column of the
    log; other arrays (an image) are not columns."""
    import h5py

    from ilcbench.machine.ingest import read_log

    session = two_trials()
    plain = _log(session, tmp_path)
    frame = pd.read_csv(plain)
    path = tmp_path / "vectors.h5"
    with h5py.File(path, "w") as f:
        f["time"] = frame["time"].to_numpy()[:, None]
        f["u"] = frame["u [V]"].to_numpy()[None, :]
        f["y"] = frame["y [mm]"].to_numpy()[:, None]
        f["y"].attrs["units"] = "mm"
        f["camera"] = np.zeros((3, 4))
    log = read_log(path)
    assert sorted(log.columns) == ["time", "u", "y"] and log.units == {"y": "mm"}
    np.testing.assert_array_equal(log.columns["y"], frame["y [mm]"].to_numpy())
    assert session.record(path, align="input")["trial"] == 2     # no trigger: the input


def test_the_python_api_and_a_trigger_column(tmp_path):
    """Lab code drives the rig from Python: the log is arrays, the trial starts at a
    trigger edge on a clock of its own."""
    session = Session.start(SPEC, out=tmp_path / "s")
    machine = Machine(session.experiment)
    for k in range(3):
        t, u = session.next_input()
        assert t.shape == (201,) and u.shape == (201, 1)
        path = machine.log(u, tmp_path / f"m{k}.csv")
        frame = pd.read_csv(path)
        frame["trig"] = (frame["time"] >= 12.5).astype(float)      # the trigger line
        frame.to_csv(path, index=False)
        entry = session.record(path, align="trigger", trigger="trig", note=f"run {k}")
        assert entry["alignment"]["t0"] == pytest.approx(12.5, abs=1.5e-3)
    t, y = np.linspace(3.0, 5.2, 2201), np.zeros((2201, 1))
    with pytest.raises(GateRefused, match="growth guard"):         # e^max grew: refused
        ilcbench.Session(session.path).record(t, y, note="from memory", align="none")
    entry = session.ledger()["trials"][-1]
    assert entry["trial"] == 3 and entry["metrics"]["max_error"] == pytest.approx(1.0)
    res = session.result
    assert list(res.metrics["iteration"]) == [0, 1, 2, 3] and res.status.startswith("waiting")
    assert session.status()["refused"]["trial"] == 3
    assert json.loads((session.path / "meta.json").read_text())["status"] == \
        "waiting for trial 4"


def test_rejecting_the_trial_whose_next_input_was_refused_clears_the_refusal(tmp_path):
    """The outlier's spike makes the change gate refuse the input learned from it; rejected,
    it takes that refusal with it: the session waits for the input learned before, and the
    rehearsal ends with exit 0. An outlier the rehearsal does not run is a usage error,
    before any directory is made."""
    r = cli("session", "rehearse", SPEC, "--trials", "2", "--outlier", "1", "--out",
            tmp_path / "s")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "refused:    change" in r.stdout and "waiting for trial 2" in r.stdout
    status = Session(tmp_path / "s").status()
    assert status["refused"] is None
    for bad in ("2", "-1"):
        r = cli("session", "rehearse", SPEC, "--trials", "2", "--outlier", bad, "--out",
                tmp_path / f"bad{bad}")
        assert r.returncode == 2 and f"--outlier {bad}: the rehearsal runs trials 0 to 1" \
            in r.stderr, r.stderr
        assert not (tmp_path / f"bad{bad}").exists()


@pytest.mark.parametrize("ledger, words", [
    ({"planned": "x"}, "damaged ('planned' is str)"),
    ({"entries": [1]}, "damaged (an entry is not a ledger entry)"),
    ({"entries": [{"kind": "record", "trial": 0}]},
     "damaged (trial 0's entry is incomplete: no input"),
    ({"pending": {"basis": None}}, "damaged (the pending input is not named)"),
    ({"entries": None}, "damaged ('entries' is NoneType)"),
])
def test_a_ledger_of_the_wrong_shape_is_named_damaged(tmp_path, ledger, words):
    """session.json edited by hand or cut short into valid JSON of the wrong shape: every
    command says it is damaged (exit 1), none fails inside."""
    session = Session.start(SPEC, out=tmp_path / "s")
    path = session.path / "session.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | ledger))
    for args in (("status",), ("record", tmp_path / "no.csv")):
        r = cli("session", args[0], session.path, *args[1:])
        assert r.returncode == 1 and words in r.stderr and "internal error" not in r.stderr, \
            r.stderr


def test_a_missing_input_file_is_named(tmp_path):
    session = Session.start(SPEC, out=tmp_path / "s")
    (session.path / "inputs" / "input_000.csv").unlink()
    r = cli("session", "record", session.path, _log_file(tmp_path))
    assert r.returncode == 1 and "input_000.csv: missing (the input the ledger names" in \
        r.stderr, r.stderr


def _log_file(tmp_path):
    path = tmp_path / "log.csv"
    t = np.linspace(0, 2.2, 2201)
    pd.DataFrame({"time": t, "u [V]": 0 * t, "y [mm]": 0 * t}).to_csv(path, index=False)
    return path


def test_the_commands_end_to_end(tmp_path):
    out = tmp_path / "rig"
    r = cli("session", "start", SPEC, "--out", out)
    assert r.returncode == 0 and "waiting for trial 0" in r.stdout, r.stderr
    session = Session(out)
    log = _log(session, tmp_path)
    r = cli("session", "record", out, log, "--note", "cold start")
    assert r.returncode == 0 and "trial 0: max error" in r.stdout and \
        "waiting for trial 1" in r.stdout, r.stderr
    r = cli("session", "reject", out, "0", "--why", "the door was open")
    assert r.returncode == 0 and "trial 0 rejected" in r.stdout
    r = cli("session", "status", out, "--json")
    status = json.loads(r.stdout)
    assert status["trials"] == 1 and status["accepted"] == 0
    r = cli("session", "reject", out, "7", "--why", "x")
    assert r.returncode == 2 and "no trial 7" in r.stderr
    r = cli("report", out, "--out", tmp_path / "rep")
    assert r.returncode == 0, r.stderr
    r = cli("run", SPEC, "--out", tmp_path / "r")
    assert r.returncode == 2 and "ilcbench session start" in r.stderr
    r = cli("check", SPEC, "--plot-dir", tmp_path)
    assert r.returncode in (0, 1) and "condition" in r.stdout


def test_an_external_plant_without_a_model(tmp_path):
    """Model-free learning on a machine: the stand-in names the channels; a law that needs
    a model says so."""
    data = {"name": "nomodel", "plant": {"kind": "external", "inputs": ["u"],
                                         "outputs": ["y"]},
            "reference": {"kind": "expression", "position": ["sin(pi*t)"]},
            "grid": {"T": 1.0, "h": 0.01}, "iterations": 3,
            "law": {"kind": "one_step", "gains": {"L": 0.5}}}
    session = Session.start(data, out=tmp_path / "s")
    t, u = session.next_input()
    session.record_arrays(t, 0.5 * np.sin(np.pi * t), align="none")   # logged on the grid
    _, u1 = session.next_input()
    e0 = np.sin(np.pi * t) - 0.5 * np.sin(np.pi * t)
    assert np.allclose(u1[:-1, 0], 0.5 * e0[1:], atol=1e-9)      # u_1(k) = L e_0(k+1)
    with pytest.raises(SpecError, match="needs a model"):
        Session.start(data | {"law": {"kind": "norm_optimal", "weights": {"change": 0.1}}},
                      out=tmp_path / "n")


RIG = """
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
gain = float(sys.argv[3])
if gain < 0:
    sys.stderr.write("rig: the drive faulted\\n")
    sys.exit(3)
x1 = x2 = 0.0
with open(sys.argv[2], "w") as f:
    f.write("time,u,y\\n")
    for r in rows:
        u = float(r["u"])
        f.write(f"{float(r['t']) + 7.0!r},{u!r},{x1!r}\\n")     # its own clock
        x1, x2 = 0.6 * x1 + 0.1 * x2 + gain * 0.2 * u, -0.1 * x1 + 0.6 * x2 + gain * 0.1 * u
"""


def _command_spec(tmp_path, gain="1.0", timeout=60):
    (tmp_path / "rig.py").write_text(RIG)
    spec = tmp_path / "rig.yaml"
    spec.write_text(f"""
name: rig
plant:
  kind: command
  inputs: [u]
  outputs: [y]
  run: ["{{python}}", rig.py, "{{input}}", "{{output}}", "{gain}"]
  timeout: {timeout}
  model: {{kind: linear, time: discrete, A: [[0.6, 0.1], [-0.1, 0.6]], B: [[0.2], [0.1]],
           C: [[1.0, 0.0]], outputs: [y], inputs: [u]}}
reference: {{kind: expression, position: ["sin(pi*t)**2"]}}
grid: {{T: 1.0, h: 0.05}}
law: {{kind: one_step, gains: {{L: 3.0}}}}
iterations: 4
""")
    return spec


def test_a_program_per_trial_runs_sweeps_like_a_simulated_plant(tmp_path):
    """The rig script is the linear plant, on its own clock: the command plant's run equals
    the native simulation, and a sweep over the script works."""
    spec = _command_spec(tmp_path)
    res = api.run(spec, out=tmp_path / "r", plots=False)
    native = ilcbench.simulate(spec, ["plant={kind: linear, time: discrete, "
                                      "A: [[0.6, 0.1], [-0.1, 0.6]], B: [[0.2], [0.1]], "
                                      "C: [[1.0, 0.0]], outputs: [y], inputs: [u]}"])
    assert res.status == "completed"
    np.testing.assert_allclose(res.max_errors, native.max_errors, rtol=1e-12)
    r = cli("sweep", spec, "law.gains.L=1,3", "--out", tmp_path / "s", "--no-plots",
            cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    table = pd.read_csv(tmp_path / "s" / "results.csv")
    assert list(table["status"]) == ["completed", "completed"]


def test_a_failing_or_hanging_program_ends_the_run_failed(tmp_path):
    res = api.run(_command_spec(tmp_path, gain="-1"), out=tmp_path / "f",
                           plots=False)
    assert res.status == "failed" and "exited with status 3" in res.message
    assert "rig: the drive faulted" in res.message
    (tmp_path / "slow").mkdir()
    spec = _command_spec(tmp_path / "slow", timeout=0.5)
    (tmp_path / "slow" / "rig.py").write_text("import time\ntime.sleep(30)\n")
    r = cli("run", spec, "--out", tmp_path / "t", "--no-plots")
    assert r.returncode == 1 and "did not finish within 0.5 s" in r.stderr, r.stderr
    assert ilcbench.load_result(tmp_path / "t").status == "failed"


def _alive(pid: int) -> bool:
    """Whether a process runs (a zombie does not), from /proc."""
    from pathlib import Path

    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _hanging_spec(tmp_path, timeout):
    spec = _command_spec(tmp_path, timeout=timeout)
    text = spec.read_text().replace(
        'run: ["{python}", rig.py, "{input}", "{output}", "1.0"]',
        'run: [sh, -c, "sleep 3000 & echo $! > started; sleep 3000"]')
    spec.write_text(text)
    return spec


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads /proc")
def test_a_program_that_outlives_its_timeout_ends_with_all_it_started(tmp_path):
    """A timed-out program's group ends with it: the shell and the sleep it left running
    in the background (a rig script's helper) are not left behind."""
    res = api.run(_hanging_spec(tmp_path, timeout=1.0), out=tmp_path / "t", plots=False)
    assert res.status == "failed" and "did not finish within 1 s" in res.message
    assert not _alive(int((tmp_path / "started").read_text()))


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads /proc")
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143),
                                       (signal.SIGHUP, 143)])
def test_ctrl_c_or_sigterm_during_a_programs_trial_ends_the_program_too(tmp_path, sig, code):
    """The program runs in a group of its own (a timeout must end all of it), so ilcbench
    passes its Ctrl-C or SIGTERM on (a closed terminal's SIGHUP as SIGTERM): the run ends
    at once, the program and what it started with it (the background sleep ignores SIGINT,
    as a non-interactive shell's background jobs do: it ends by the group's SIGKILL).

    Each step waits for an event, not a moment: the background sleep's pid written whole
    (a line), ilcbench's exit, the sleep no longer running; the bounds (far below the
    sleeps' 3000 s, far above what compiling a kernel on a cold cache and a loaded machine
    takes, before the trial and to write the interrupted run's last files) only end a
    hang."""
    spec = _hanging_spec(tmp_path, timeout=600)
    started = tmp_path / "started"
    proc = subprocess.Popen([sys.executable, "-m", "ilcbench", "run", str(spec), "--out",
                             str(tmp_path / "r"), "--no-plots", "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 900
        while not (started.exists() and started.read_text().endswith("\n")):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the program never started its sleep"
            time.sleep(0.05)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    child = int(started.read_text())
    deadline = time.monotonic() + 60
    while _alive(child):
        assert time.monotonic() < deadline, f"the program's background sleep {child} lives"
        time.sleep(0.05)


SERVO_FMU = '''
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real


class servo(Fmi2Slave):
    """y'' = -7 y' - 25 y + K u, RK4 with 20 substeps per communication step."""

    author = "ilcbench tests"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.force, self.pos, self.vel, self.K = 0.0, 0.0, 0.0, 25.0
        self.register_variable(Real("force", causality=Fmi2Causality.input))
        self.register_variable(Real("pos", causality=Fmi2Causality.output))
        self.register_variable(Real("K", causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.tunable))

    def do_step(self, current_time, step_size):
        n = 20
        dt = step_size / n
        f = lambda y, v: (v, -7.0 * v - 25.0 * y + self.K * self.force)
        for _ in range(n):
            y, v = self.pos, self.vel
            k1 = f(y, v)
            k2 = f(y + dt / 2 * k1[0], v + dt / 2 * k1[1])
            k3 = f(y + dt / 2 * k2[0], v + dt / 2 * k2[1])
            k4 = f(y + dt * k3[0], v + dt * k3[1])
            self.pos = y + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            self.vel = v + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        return True
'''


def test_an_fmu_of_a_native_plant_matches_the_native_run(tmp_path):
    """An FMU built offline with PythonFMU (the servo 25 K/25 / (s^2 + 7 s + 25)), run by
    FMPy, instantiated once and reset per trial, with a start value for K: its run equals
    ilcbench's own transfer-function plant (exactly sampled) to integration accuracy."""
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("fmpy")
    pytest.importorskip("pythonfmu")
    (tmp_path / "servo.py").write_text(SERVO_FMU)
    build = subprocess.run([str(Path(sys.executable).parent / "pythonfmu"), "build", "-f",
                            "servo.py"], cwd=tmp_path, capture_output=True, text=True)
    if build.returncode != 0 or not (tmp_path / "servo.fmu").exists():
        pytest.skip(f"PythonFMU could not build an FMU here: {build.stderr[-300:]}")
    common = """
reference: {kind: expression, position: ["0.5*(1 - cos(pi*t))"]}
grid: {T: 2.0, h: 0.01}
law: {kind: inverse_model, alpha: 0.5, filter: {cutoff: 5.0}}
iterations: 5
"""
    (tmp_path / "fmu.yaml").write_text("""name: servo_fmu
plant:
  kind: fmu
  path: servo.fmu
  inputs: [u]
  outputs: [y]
  variables: {u: force, y: pos}
  start: {K: 27.5}
  model: {kind: transfer_function, num: [25.0], den: [1.0, 7.0, 25.0], h: 0.01}
""" + common)
    (tmp_path / "native.yaml").write_text("""name: servo_native
plant: {kind: transfer_function, num: [27.5], den: [1.0, 7.0, 25.0], model_num: [25.0],
        model_den: [1.0, 7.0, 25.0], h: 0.01, inputs: [u], outputs: [y]}
""" + common)
    # in a process of its own: an FMU exported by PythonFMU embeds an interpreter that one
    # process can hold for one such FMU only
    cli("run", tmp_path / "fmu.yaml", "--out", tmp_path / "f", "--no-plots", "-q")
    fmu = ilcbench.load_result(tmp_path / "f")
    native = ilcbench.simulate(tmp_path / "native.yaml")
    assert fmu.status == "completed", fmu.message
    np.testing.assert_allclose(fmu.max_errors, native.max_errors, rtol=1e-6)
    y, yn = fmu.trials["y"], native.trials["y"]
    assert np.abs(yn[1]).max() > 0.5                     # trial 1: a real input, K = 27.5
    np.testing.assert_allclose(y[1], yn[1], atol=1e-9 * np.abs(yn[1]).max())
    assert fmu.max_errors[-1] < 0.05 * fmu.max_errors[0]          # it learns
    (tmp_path / "bad.yaml").write_text((tmp_path / "fmu.yaml").read_text()
                                       .replace("path: servo.fmu", "path: nope.fmu"))
    r = cli("validate", tmp_path / "bad.yaml")
    assert r.returncode == 2 and "plant.path: no FMU at" in r.stderr


def test_the_potential_splits_what_repeats_from_what_does_not():
    from ilcbench.machine.measured import potential

    rng = np.random.default_rng(3)
    t = np.arange(201) * 0.01
    repeat = 0.2 * np.sin(2 * np.pi * 0.5 * t)                  # what ILC can remove
    errors = repeat[None, :, None] + rng.normal(0, 0.01, (8, 201, 1))
    got = potential(errors, 0.01)
    assert got["rms_invariant"] == pytest.approx(0.2 / np.sqrt(2), rel=0.02)
    assert got["rms_varying"] == pytest.approx(0.01, rel=0.1)
    assert got["band_hz"][0] <= 0.5 <= got["band_hz"][1] < 5
    assert "trial-invariant" in got["summary"]
    with pytest.raises(ValueError, match="at least two trials"):
        potential(errors[:1], 0.01)


def test_the_frequency_check_on_a_measured_response(tmp_path):
    """The law's test evaluated on the response measured from the rehearsal's logs agrees
    with the same test on the machine's true transfer function."""
    from ilcbench.analysis import frequency_test
    from ilcbench.machine.measured import from_session

    session = rehearse(SPEC, ["plant.rehearsal.delay=0"], out=tmp_path / "s", trials=6)
    found = from_session(session)["frequency"]
    true = frequency_test(api.prepare(SPEC, [ACTUAL]))
    assert found["holds"] and abs(found["sup"] - true["sup"]) < 0.1, found["summary"]
    r = cli("session", "analyse", session.path)
    assert r.returncode == 0 and "measured sup|Q(1 - LG)|" in r.stdout
    assert "record two or more trials of the same input" in r.stdout


@pytest.mark.parametrize("override, words", [
    ("safety.amplitude={v: 1}", "safety.amplitude.v: 'v' is not a channel"),
    ("safety.rate=[1, 2]", "safety.rate: expected one value or 1"),
])
def test_a_bad_safety_section_is_refused_before_the_first_trial(tmp_path, override, words):
    with pytest.raises((UsageError, SpecError), match=words.replace("[", r"\[")):
        Session.start(SPEC, out=tmp_path / "s", overrides=[override])
    assert not (tmp_path / "s" / "next_input.csv").exists()
    data = {"name": "nomodel", "plant": {"kind": "external", "inputs": ["u"],
                                         "outputs": ["y"]},
            "reference": {"kind": "expression", "position": ["sin(pi*t)"]},
            "grid": {"T": 1.0, "h": 0.01}, "iterations": 3,
            "law": {"kind": "one_step", "gains": {"L": 0.5}}, "safety": {"output": 1.0}}
    with pytest.raises((UsageError, SpecError), match="safety.output: needs a model"):
        Session.start(data, out=tmp_path / "n")


STRAY = '''import csv, os, subprocess, sys
rows = list(csv.DictReader(open(sys.argv[1])))
# a child in a session of its own that ignores SIGTERM, holding the program's stderr
child = subprocess.Popen([sys.executable, "-c", "import os, signal, time; "
                          "signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                          "open(os.environ['PIDS'], 'a').write(f'{os.getpid()} '); "
                          "time.sleep(600)"], start_new_session=True)
while not os.path.exists(os.environ["PIDS"]) or \\
        str(child.pid) not in open(os.environ["PIDS"]).read().split():
    pass                                        # the child is deaf to SIGTERM by now
with open(sys.argv[2], "w") as f:
    f.write("time,u,y\\n")
    x1 = x2 = 0.0
    for r in rows:
        u = float(r["u"])
        f.write(f"{r['t']},{u!r},{x1!r}\\n")
        x1, x2 = 0.6 * x1 + 0.1 * x2 + 0.2 * u, -0.1 * x1 + 0.6 * x2 + 0.1 * u
'''


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


def test_what_a_program_starts_in_a_session_of_its_own_ends_with_its_trial(tmp_path):
    """The program leaves a child in a new session, deaf to SIGTERM, holding its stderr:
    the trial still ends when the program does (no waiting on the child's pipe), and the
    child is ended with it (ilcbench is its subreaper), every trial."""
    if not sys.platform.startswith("linux"):
        pytest.skip("a subreaper is Linux's")
    (tmp_path / "prog.py").write_text(STRAY)
    spec = tmp_path / "spec.yaml"
    spec.write_text("""name: strays
plant:
  kind: command
  inputs: [u]
  outputs: [y]
  run: ["{python}", prog.py, "{input}", "{output}"]
  model: {kind: linear, time: discrete, A: [[0.6, 0.1], [-0.1, 0.6]], B: [[0.2], [0.1]],
          C: [[1.0, 0.0]]}
reference: {kind: expression, position: ["sin(pi*t)**2"]}
grid: {T: 1.0, h: 0.05}
law: {kind: p_type, gains: {L: 1.0}}
iterations: 1
""")
    pids = tmp_path / "pids"
    r = cli("run", spec, "--out", tmp_path / "r", "--no-plots", "-q",
            env=os.environ | {"PIDS": str(pids)}, timeout=120)
    assert r.returncode == 0, r.stderr
    started = [int(p) for p in pids.read_text().split()]
    assert len(started) == 2 and not any(_running(p) for p in started)

"""A session's plan and ledger: iterations count accepted trials, a rejected trial can be
accepted back, a session is extended or ended with a reason, every change is a new entry,
and a trial is recorded once whatever file it comes in."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from conftest import config

from ilcbench.errors import UsageError
from ilcbench.machine import Session
from ilcbench.machine.ingest import LogError
from ilcbench.machine.rehearse import Machine

SPEC = config("machine_rehearsal")


def play(session, path, seed=0):
    """One trial on the stand-in machine, recorded."""
    _, u = session.next_input()
    return session.record(Machine(session.experiment, seed).log(u, path))


def entries(session) -> list:
    return json.loads((session.path / "session.json").read_text())["entries"]


def test_the_plan_counts_accepted_trials_and_the_ledger_only_grows(tmp_path):
    """iterations: 2 plans three accepted trials: a reject uses none (four records), a
    rejected trial accepted back completes the plan early, extend plans more, end stops it;
    each command appends entries with a uid and a time, never editing one."""
    session = Session.start(SPEC, out=tmp_path / "s", overrides=["iterations=2"])
    history = [entries(session)]

    def step(action):
        action()
        now = entries(session)
        assert now[:len(history[-1])] == history[-1]       # append-only
        history.append(now)

    step(lambda: play(session, tmp_path / "0.csv", 0))
    step(lambda: play(session, tmp_path / "1.csv", 1))
    step(lambda: session.reject(1, "a door was opened"))
    assert session.status()["status"] == "waiting for trial 2"
    assert session.ledger()["pending"]["basis"] == 0          # learned again from trial 0
    step(lambda: play(session, tmp_path / "2.csv", 2))
    step(lambda: play(session, tmp_path / "3.csv", 3))
    st = session.status()
    assert (st["trials"], st["accepted"], st["planned"]) == (4, 3, 3)
    assert st["status"] == "completed" and st["next_input"] is None
    with pytest.raises(UsageError, match="complete .*extend"):
        session.next_input()
    step(lambda: session.reject(3, "a sensor cable was loose"))
    assert session.status()["status"] == "waiting for trial 4"
    step(lambda: session.accept(3, "the cable was fine"))
    assert session.status()["status"] == "completed"
    step(lambda: session.extend(1, "one more"))
    pending = session.ledger()["pending"]
    assert pending["trial"] == 4 and pending["basis"] == 3
    step(lambda: session.end("the belt broke", failed=True))
    st = session.status()
    assert st["status"] == "failed" and st["reason"] == "the belt broke"
    with pytest.raises(UsageError, match="has ended .*failed: the belt broke"):
        session.next_input()
    kinds = [e["kind"] for e in history[-1]]
    assert kinds == ["record", "record", "reject", "record", "record", "reject", "accept",
                     "extend", "end"]
    assert len({e["uid"] for e in history[-1]}) == len(kinds) and all(e["time"]
                                                                      for e in history[-1])
    meta = json.loads((session.path / "meta.json").read_text())
    assert meta["status"] == "failed" and meta["message"] == "the belt broke"
    res = session.result
    assert list(res.metrics["accepted"]) == [1, 0, 1, 1]


def test_twelve_iterations_and_one_reject_make_thirteen_accepted_trials(tmp_path):
    """The plan of iterations: 12 is thirteen accepted trials, whatever was rejected."""
    from ilcbench.machine.rehearse import rehearse

    session = rehearse(SPEC, out=tmp_path / "s", outliers=(2,))
    st = session.status()
    assert (st["trials"], st["accepted"], st["planned"]) == (14, 13, 13)
    assert st["status"] == "completed"


def test_the_same_trial_in_another_format_is_found_by_its_samples(tmp_path):
    """A trial exported again as Parquet is the same trial: refused (exit 2) unless forced,
    and then noted; a different trial is not taken for it."""
    session = Session.start(SPEC, out=tmp_path / "s")
    play(session, tmp_path / "0.csv")
    pd.read_csv(tmp_path / "0.csv").to_parquet(tmp_path / "0.parquet")
    with pytest.raises(LogError, match="the same samples .* as trial 0"):
        session.record(tmp_path / "0.parquet")
    frame = pd.read_csv(tmp_path / "0.csv")
    frame.to_csv(tmp_path / "0_rounded.csv", index=False, float_format="%.10g")  # 10 digits
    with pytest.raises(LogError, match="the same samples"):
        session.record(tmp_path / "0_rounded.csv")
    entry = session.record(tmp_path / "0.parquet", force=True)
    assert any("recorded with --force" in n for n in entry["notes"])
    play(session, tmp_path / "2.csv", seed=5)            # a new trial is not a duplicate


@pytest.mark.parametrize("t, y, u, words", [
    (np.arange(10.0), np.zeros((10, 2)), None, "y has shape (10, 2), expected (10, 1)"),
    (np.arange(10.0), np.zeros(9), None, "y has shape (9, 1), expected (10, 1)"),
    (np.arange(10.0), np.zeros(10), np.zeros((10, 3)), "u has shape (10, 3), expected (10, 1)"),
    (np.arange(10.0), ["a"] * 10, None, "y is not numbers"),
    (np.zeros((0,)), np.zeros(0), None, "t has shape (0, 1)"),
])
def test_record_arrays_refuses_arrays_of_the_wrong_shape(tmp_path, t, y, u, words):
    session = Session.start(SPEC, out=tmp_path / "s")
    with pytest.raises(UsageError) as info:
        session.record_arrays(t, y, u)
    assert words in str(info.value), str(info.value)
    assert session.ledger()["trials"] == []


def test_a_ledger_of_an_earlier_version_reads_as_its_entries(tmp_path):
    """session.json as earlier versions wrote it (trials edited in place) still opens."""
    session = Session.start(SPEC, out=tmp_path / "s")
    play(session, tmp_path / "0.csv")
    play(session, tmp_path / "1.csv", 1)
    session.reject(1, "old reason")
    view = session.ledger()
    old = {k: view[k] for k in ("schema_version", "planned", "pending", "refused")}
    old["trials"] = view["trials"]
    (session.path / "session.json").write_text(json.dumps(old))
    again = Session(session.path)
    assert [(t["trial"], t["accepted"], t["rejected_why"]) for t in again.ledger()["trials"]] \
        == [(0, True, ""), (1, False, "old reason")]
    assert again.status()["status"] == "waiting for trial 2"


def test_the_cli_accepts_extends_and_ends(tmp_path):
    from typer.testing import CliRunner

    from ilcbench.cli import app

    session = Session.start(SPEC, out=tmp_path / "s", overrides=["iterations=0"])
    play(session, tmp_path / "0.csv")
    run = CliRunner().invoke
    d = str(session.path)
    r = run(app, ["session", "extend", d, "1"])
    assert r.exit_code == 0 and "2 trials planned" in r.output, r.output
    r = run(app, ["session", "accept", d, "0"])
    assert r.exit_code == 2 and "already accepted" in r.output
    r = run(app, ["session", "end", d])
    assert r.exit_code == 2 and "give the reason" in r.output
    r = run(app, ["session", "end", d, "--why", "lunch"])
    assert r.exit_code == 0 and "session aborted: lunch" in r.output, r.output
    r = run(app, ["session", "status", d])
    assert "1 trial(s) recorded, 1 of 2 planned accepted" in r.output


def test_the_first_input_is_gated_and_a_tampered_pending_input_is_never_offered(tmp_path):
    """u_0 = 10 V against amplitude 3 V: clipped and said (a refusing gate would refuse the
    start); a ledger edited to point its pending input at another file, inside or outside
    the session, is a damaged session (exit 1), never an input."""
    from typer.testing import CliRunner

    from ilcbench.cli import app
    from ilcbench.errors import EnvironmentFailure

    session = Session.start(SPEC, out=tmp_path / "s", overrides=["law.u0=10.0",
                                                                  "safety.change=null",
                                                                  "safety.output=null"])
    _, u = session.next_input()
    assert np.max(np.abs(u)) == pytest.approx(3.0)
    assert any(g["gate"] == "amplitude" for g in session.ledger()["pending"]["gates"])
    r = CliRunner().invoke(app, ["session", "start", str(SPEC), "law.u0=10.0", "safety.change=null",
                                 "safety.clip=[]", "--out", str(tmp_path / "refused")])
    assert r.exit_code == 1 and "refused: the first input" in r.output, r.output
    assert not (tmp_path / "refused").exists()
    outside = tmp_path / "evil.csv"
    outside.write_text("t,u\n" + "".join(f"{0.01 * k},1000\n" for k in range(201)))
    path = session.path / "session.json"
    data = json.loads(path.read_text())
    for where in (str(outside), "inputs/../../evil.csv"):
        data["pending"]["input"] = where
        path.write_text(json.dumps(data))
        with pytest.raises(EnvironmentFailure, match="damaged"):
            session.next_input()
    import shutil
    shutil.copy(outside, session.path / "inputs" / "input_009.csv")
    data["pending"] |= {"input": "inputs/input_009.csv",
                        "sha256": __import__("ilcbench.machine.ingest",
                                             fromlist=["sha256"]).sha256(outside)}
    path.write_text(json.dumps(data))
    (session.path / "next_input.csv").unlink()
    with pytest.raises(EnvironmentFailure, match="does not pass the gates"):
        session.status()


def test_a_law_whose_update_overflows_refuses_the_next_input_cleanly(tmp_path, monkeypatch):
    """The law's update is not finite: the trial is recorded, the refusal is an entry, the
    pending input is the one before, exit 1 and no internal error."""
    from typer.testing import CliRunner

    from ilcbench.cli import app

    session = Session.start(SPEC, out=tmp_path / "s")
    before = (session.path / "next_input.csv").read_bytes()
    _, u = session.next_input()
    log = Machine(session.experiment).log(u, tmp_path / "0.csv")
    law = type(session.experiment.law)
    monkeypatch.setattr(law, "_update_impl", lambda self, u, m: np.full_like(u, np.inf))
    r = CliRunner().invoke(app, ["session", "record", str(session.path), str(log)])
    assert r.exit_code == 1 and "the learning law's update is not finite" in r.output, r.output
    assert "internal error" not in r.output
    again = Session(session.path)
    assert [e["kind"] for e in again.ledger()["entries"]] == ["record", "refusal"]
    assert (session.path / "next_input.csv").read_bytes() == before


@pytest.mark.parametrize("damage, words", [
    (lambda s: (s / "trials.h5").unlink(), "trials.h5: missing"),
    (lambda s: (s / "trials.h5").write_bytes((s / "trials.h5").read_bytes()[:600]),
     "trials.h5: damaged"),
    (lambda s: _edit_entry(s, lambda e: e.update(metrics={})), "its metrics are not numbers"),
    (lambda s: _edit_entry(s, lambda e: e.pop("alignment")), "incomplete: no alignment"),
])
def test_a_damaged_session_file_is_named_and_never_made_anew(tmp_path, damage, words):
    """trials.h5 deleted or cut short, a ledger entry damaged: every command says which
    file and what (exit 1), and trials.h5 is never recreated empty."""
    from typer.testing import CliRunner

    from ilcbench.cli import app

    session = Session.start(SPEC, out=tmp_path / "s")
    play(session, tmp_path / "0.csv")
    damage(session.path)
    for args in (["status"], ["record", str(tmp_path / "0.csv")], ["reject", "0", "--why",
                                                                    "x"]):
        r = CliRunner().invoke(app, ["session", args[0], str(session.path), *args[1:]])
        assert r.exit_code == 1 and words in r.output and "internal" not in r.output, r.output
    if "missing" in words:
        assert not (session.path / "trials.h5").exists()


def _edit_entry(path, change):
    data = json.loads((path / "session.json").read_text())
    change(data["entries"][0])
    (path / "session.json").write_text(json.dumps(data))


def test_derived_files_are_made_again_and_operator_files_are_kept(tmp_path):
    """A damaged notebook.csv (bytes that are not UTF-8) and a deleted next_input.npy are
    derived again by the next command; a log the operator keeps under logs/ is recorded
    from there and never deleted; temporary files a killed command left are cleaned."""
    session = Session.start(SPEC, out=tmp_path / "s")
    _, u = session.next_input()
    mine = session.path / "logs" / "my_trial_0.csv"
    Machine(session.experiment).log(u, mine)
    session.record(mine)
    (session.path / "notebook.csv").write_bytes(b"\xff\xfe\x00garbage")
    (session.path / "next_input.npy").unlink()
    stale = session.path / "inputs" / ".input_001.csv.123.456.tmp"
    stale.write_text("half")
    session.status()
    assert pd.read_csv(session.path / "notebook.csv")["trial"].tolist() == [0]
    assert np.load(session.path / "next_input.npy").shape == (201, 2)
    assert mine.exists() and not stale.exists()


def test_a_disk_that_fills_during_record_is_one_line_and_the_session_as_before(tmp_path):
    """The session's disk is full when a trial is recorded: exit 1 with one line naming the
    file, no traceback; once there is room the same log records."""
    import subprocess

    from typer.testing import CliRunner

    from ilcbench.cli import app

    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small filesystem here")
    try:
        session = Session.start(SPEC, out=disk / "s")
        _, u = session.next_input()
        log = Machine(session.experiment).log(u, tmp_path / "0.csv")
        filler = disk / "filler"
        with open(filler, "wb") as fh:       # every byte left
            try:
                while True:
                    fh.write(b"\0" * 65536)
                    fh.flush()
            except OSError:
                pass
        r = CliRunner().invoke(app, ["session", "record", str(session.path), str(log)])
        assert r.exit_code == 1, r.output
        lines = [line for line in r.output.splitlines() if line.strip()]
        assert len(lines) == 1 and str(disk) in lines[0] and "Traceback" not in r.output, \
            r.output
        filler.unlink()
        assert Session(session.path).ledger()["trials"] == []
        assert Session(session.path).record(log)["trial"] == 0
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def test_every_input_written_is_kept_and_validate_checks_a_sessions_safety(tmp_path):
    """A pending input learned again after a reject gets a file of its own (the one it
    replaces stays); `validate` names a bad safety field of a session's spec, as `session
    start` would refuse it."""
    from typer.testing import CliRunner

    from ilcbench.cli import app

    session = Session.start(SPEC, out=tmp_path / "s")
    play(session, tmp_path / "0.csv")
    first = (session.path / "inputs" / "input_001.csv").read_bytes()
    session.reject(0, "again")
    pending = session.ledger()["pending"]["input"]
    assert pending == "inputs/input_001-2.csv"
    assert (session.path / "inputs" / "input_001.csv").read_bytes() == first
    r = CliRunner().invoke(app, ["validate", str(SPEC), "safety.amplitude={w: 1}"])
    assert r.exit_code == 2 and "safety.amplitude.w: 'w' is not a channel" in r.output, \
        r.output


def test_a_log_of_an_input_two_trials_old_is_named(tmp_path):
    """The rig played trial 1's input at trial 3: refused, naming trial 1."""
    session = Session.start(SPEC, out=tmp_path / "s")
    machine = Machine(session.experiment, 3)
    for k in range(3):
        play(session, tmp_path / f"{k}.csv", seed=k)
    old = pd.read_csv(session.path / "inputs" / "input_001.csv")[["u"]].to_numpy()
    with pytest.raises(LogError, match="the logged input is trial 1's input"):
        session.record(machine.log(old, tmp_path / "stale.csv"))

"""Reliability of the run directory, its reading back and its reports: a run stopped while its
condition is computed, a kill between an iteration's trajectories and its metrics row, the
repair on load, ``schema --out`` where it cannot write, escaped report text, and the lifted
check past the operator limit. No test depends on timing: a child process signals the moment
to kill it by writing a file, or the torn state is made by truncating files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import ROOT, cli, config, read_json

import ilcbench
from ilcbench import api
from ilcbench.rundir.repair import SIGNATURE, lookup3

LINEAR = config("linear_discrete")


def _wait_for(path: Path, proc: subprocess.Popen) -> None:
    """Until the child writes ``path`` (it then waits to be killed); never a sleep that
    decides the outcome: the loop only polls, with a generous bound for a loaded machine."""
    deadline = time.monotonic() + 600
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"the child ended first: {proc.communicate()}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("the child never reached the point")
        time.sleep(0.05)


def _kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)       # the process this test started, nothing else
    proc.communicate(timeout=60)


# --- 9: a run interrupted or killed while its condition is computed is a run --------------

def test_interrupted_while_the_condition_is_computed_is_a_run(tmp_path, monkeypatch):
    from ilcbench.simulation import experiment

    def interrupted(self, **options):
        raise KeyboardInterrupt

    monkeypatch.setattr(experiment.Experiment, "condition", interrupted)
    out = tmp_path / "run"
    res = api.run(LINEAR, out=out, plots=False, argv=["test"])
    assert res.status == "interrupted" and res.exit_code == 130
    assert "condition" in res.message
    meta = read_json(out / "meta.json")
    assert meta["status"] == "interrupted" and meta["iterations_completed"] == 0
    back = ilcbench.load_result(out)
    assert back.status == "interrupted" and len(back.metrics) == 0
    assert back.summary["status"] == "interrupted"
    assert not (out / ".lock").exists()
    report = cli("report", out, "--out", tmp_path / "report")
    assert report.returncode == 0, report.stderr


KILL_IN_CONDITION = """
import sys, time
from pathlib import Path
from ilcbench import api
from ilcbench.simulation import experiment

def condition(self, **options):
    Path(sys.argv[2]).write_text("in the condition")
    while True:
        time.sleep(1)

experiment.Experiment.condition = condition
api.run(sys.argv[3], out=sys.argv[1], plots=False, argv=["child"])
"""


def test_killed_while_the_condition_is_computed_is_a_killed_run(tmp_path):
    out, flag = tmp_path / "run", tmp_path / "flag"
    proc = subprocess.Popen([sys.executable, "-c", KILL_IN_CONDITION, str(out), str(flag),
                             str(LINEAR)], cwd=ROOT)
    _wait_for(flag, proc)
    _kill(proc)
    assert read_json(out / "meta.json")["status"] == "running"
    back = ilcbench.load_result(out)
    assert back.status == "killed" and len(back.metrics) == 0
    shown = cli("report", out, "--out", tmp_path / "report")
    assert shown.returncode == 0, shown.stderr


# --- 10, 11: after a kill metrics.csv and trials.h5 agree; the load repairs the file -------

KILL_AFTER_STORE = """
import sys, time
from pathlib import Path
from ilcbench import api
from ilcbench.rundir import writer

out, flag, stop = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
append = writer.TrialWriter.append

def stored(self, i, arrays, what="an iteration"):
    append(self, i, arrays, what)
    if self.path.name == "trials.h5" and self.count == stop:   # stored, its row not written
        flag.write_text("stored")
        while True:
            time.sleep(1)

writer.TrialWriter.append = stored
api.run(sys.argv[4], sys.argv[5:], out=out, plots=False, argv=["child"])
"""


def _agree(res) -> int:
    """The one count of a killed run, everywhere."""
    n = len(res.metrics)
    assert res.summary["trials"] == n
    assert list(res.metrics["iteration"]) == list(range(n))
    ds = res.to_xarray()
    assert list(ds["iteration"].values) == res.trials.iterations
    assert set(res.trials.iterations) <= set(range(n))
    assert np.all(np.isfinite(ds["max_error"].values))       # no stored iteration unmeasured
    return n


@pytest.mark.parametrize("compression", ["none", "gzip"])
def test_a_kill_between_trajectories_and_metrics_reads_as_one_count(tmp_path, compression):
    out, flag = tmp_path / "run", tmp_path / "flag"
    proc = subprocess.Popen([sys.executable, "-c", KILL_AFTER_STORE, str(out), str(flag), "4",
                             str(LINEAR), f"storage.compression={compression}"], cwd=ROOT)
    _wait_for(flag, proc)
    _kill(proc)
    with h5py.File(out / "trials.h5", "r", libver="latest", swmr=True) as f:
        assert f.attrs["iterations_completed"] == 4            # the torn state: 4 stored ...
    rows = len((out / "metrics.csv").read_text().splitlines()) - 1
    assert rows < 4                                           # ... fewer measured
    res = ilcbench.load_result(out)
    assert res.status == "killed"
    assert res.repairs and all(r in res.warnings for r in res.repairs)
    # the load repaired the file (11): any reader opens it, trimmed to the agreed count
    with h5py.File(out / "trials.h5", "r") as f:
        assert f["iterations"]["e"].shape[0] == rows == f.attrs["iterations_completed"]
        assert f["stored_iterations"].shape[0] == rows
    assert _agree(res) == rows
    assert len(res.trials.iterations) == rows


def _torn(tmp_path, *overrides, keep: int):
    """A completed run made to look killed after ``keep`` metrics rows: meta.json back to
    running (no writer holds the lock), metrics.csv cut, trials.h5's write flags set."""
    out = tmp_path / "run"
    api.run(LINEAR, ["iterations=8", *overrides], out=out, plots=False, argv=["test"])
    meta = read_json(out / "meta.json")
    (out / "meta.json").write_text(json.dumps(meta | {"status": "running"}))
    lines = (out / "metrics.csv").read_text().splitlines(keepends=True)
    (out / "metrics.csv").write_text("".join(lines[:1 + keep]) + lines[1 + keep][:5])
    _set_write_flags(out / "trials.h5")
    return out


def _set_write_flags(path: Path) -> None:
    """What a writer killed with the file open leaves: the superblock's flags set (the
    reverse of repair.clear_write_flags)."""
    with open(path, "r+b") as fh:
        head = fh.read(12)
        assert head[:8] == SIGNATURE and head[8] in (2, 3)
        size = 12 + 4 * head[9] + 4
        fh.seek(0)
        block = bytearray(fh.read(size))
        block[11] = 0x05
        block[-4:] = lookup3(bytes(block[:-4])).to_bytes(4, "little")
        fh.seek(0)
        fh.write(block)
    with pytest.raises(OSError):
        h5py.File(path, "r").close()


def test_a_torn_run_is_trimmed_to_the_rows_metrics_has(tmp_path):
    out = _torn(tmp_path, keep=5)
    res = ilcbench.load_result(out)
    assert res.status == "killed"
    with h5py.File(out / "trials.h5", "r") as f:          # repaired by the load itself
        assert f["iterations"]["u"].shape[0] == 5
    assert _agree(res) == 5 and res.trials.iterations == list(range(5))
    again = ilcbench.load_result(out)                     # a second load has nothing to do
    assert not again.repairs and _agree(again) == 5


def test_a_torn_run_keeping_some_iterations_keeps_those_measured(tmp_path):
    out = _torn(tmp_path, "storage.trajectories=every", "storage.every=2", keep=5)
    res = ilcbench.load_result(out)
    assert _agree(res) == 5 and res.trials.iterations == [0, 2, 4]


def test_a_torn_read_only_run_agrees_in_memory(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root writes a read-only file")
    out = _torn(tmp_path, keep=3)
    from ilcbench.rundir.repair import clear_write_flags

    clear_write_flags(out / "trials.h5")
    os.chmod(out / "trials.h5", 0o444)
    res = ilcbench.load_result(out)
    assert _agree(res) == 3 and res.trials.iterations == [0, 1, 2]


# --- 15: schema --out as run --out -------------------------------------------------------

def test_schema_out_into_a_missing_folder_makes_it(tmp_path):
    target = tmp_path / "a" / "b" / "ilcbench.schema.json"
    done = cli("schema", "--out", target)
    assert done.returncode == 0, done.stderr
    assert json.loads(target.read_text())["$schema"]
    listed = cli("list", "plant", "command")
    assert listed.returncode == 0 and "Traceback" not in listed.stderr


def test_schema_out_onto_a_full_disk_is_exit_1_naming_the_file(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(disk)],
                             capture_output=True)
    if mounted.returncode != 0:
        pytest.skip("mounting a tmpfs is refused here")
    try:
        (disk / "filler").write_bytes(b"x" * 60_000)
        target = disk / "ilcbench.schema.json"
        done = cli("schema", "--out", target)
        run = cli("run", LINEAR, "--out", disk / "run", "-q", "--no-plots")
        assert done.returncode == run.returncode == 1, (done.stderr, run.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and str(target) in lines[0] and "no space" in lines[0]
        assert not target.exists() and sorted(p.name for p in disk.iterdir()) == ["filler"]
    finally:
        subprocess.run(["umount", str(disk)], check=True)


# --- 16: report.md shows every user string as text ----------------------------------------

HOSTILE = "![t](https://example.com/x.png) [a](javascript:alert(1)) <img src=x> **b** | c"


def _rendered(md: str) -> str:
    markdown_it = pytest.importorskip("markdown_it")
    return markdown_it.MarkdownIt("commonmark").enable("table").render(md)


def _live(page: str) -> list[str]:
    import re

    return [m for m in re.findall(r"<(?:img|a)\b[^>]*>", page)
            if "example.com" in m or "javascript" in m or "src=\"x\"" in m or "src=x" in m]


def test_a_session_note_is_text_in_report_md(tmp_path):
    session = tmp_path / "session"
    made = cli("session", "rehearse", config("machine_rehearsal"), "--out", session,
               "--trials", "2")
    assert made.returncode == 0, made.stderr
    rejected = cli("session", "reject", session, "1", "--why", HOSTILE)
    assert rejected.returncode == 0, rejected.stderr
    shown = cli("report", session, "--out", tmp_path / "report")
    assert shown.returncode == 0, shown.stderr
    md = (tmp_path / "report" / "report.md").read_text()
    page = _rendered(md)
    assert not _live(page), _live(page)
    assert "javascript:alert(1)" in page and "example.com/x.png" in page   # shown, as text
    assert not _live((tmp_path / "report" / "report.html").read_text())


def test_spec_strings_are_text_in_both_reports(tmp_path):
    out = tmp_path / "run"
    api.run(LINEAR, ["iterations=2", f"description={json.dumps(HOSTILE)}"], out=out,
            plots=False, argv=["test"])
    shown = cli("report", out, "--out", tmp_path / "report")
    assert shown.returncode == 0, shown.stderr
    md = (tmp_path / "report" / "report.md").read_text()
    page = _rendered(md)
    assert not _live(page), _live(page)
    assert "<strong>b</strong>" not in page and "**b**" in page
    assert "<strong>completed</strong>" in page            # our own bold stays
    html_page = (tmp_path / "report" / "report.html").read_text()
    assert not _live(html_page) and "<b>b</b>" not in html_page


# --- 17: the lifted check past the operator limit is the frequency test -------------------

def test_past_the_operator_limit_the_check_sweeps_no_operator(monkeypatch):
    from ilcbench.laws.modern import ModelLaw

    law = ["law={kind: norm_optimal, method: recursive}", "grid.T=40"]      # N = 4000
    below = api.prepare(LINEAR, law)
    assert below.law.lifted_operators() is not None
    monkeypatch.setattr(ModelLaw, "MAX_OPERATOR", 3500)
    exp = api.prepare(LINEAR, law)
    assert exp.law.lifted_operators() is None
    condition = exp.condition()
    assert condition.verdict == "satisfied" and "structured" not in condition.details
    assert "frequency" in condition.details
    assert any("frequency test only" in w and "4000" in w for w in exp.warnings)

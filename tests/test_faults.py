"""Fault injection (issue 10): full disks, signals to runs and sweeps, a killed driver,
kill -9, damaged files for every reader, bombs and budgets. Nothing that completed is lost:
afterwards every completed iteration opens with plain ``h5py.File(path, "r")`` and matches
metrics.csv."""

from __future__ import annotations

import csv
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
from conftest import ROOT, cli, config, read_json, write_spec

from ilcbench import api
from ilcbench.errors import SpecError
from ilcbench.rundir import writer as storage

# long fault and fuzz tests: `make test` runs them (CI too); `make test-fast` skips them
pytestmark = pytest.mark.slow

PY = sys.executable


def popen(*args, cwd=ROOT, **kw):
    """The real command, in its own session (so a signal to its group reaches only it)."""
    return subprocess.Popen([PY, "-m", "ilcbench", *map(str, args)], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, **kw)


def wait_for(predicate, timeout=120.0, what="the condition"):
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            if predicate():
                return
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def iterations_done(out: Path) -> int:
    return read_json(out / "meta.json")["iterations_completed"]


def assert_nothing_lost(run_dir: Path, at_least: int = 1) -> int:
    """Plain h5py opens trials.h5; every iteration in metrics.csv is in it, and its error
    reproduces the row's max_error exactly."""
    with open(run_dir / "metrics.csv") as fh:
        rows = [r for r in csv.DictReader(fh)]
    with h5py.File(run_dir / "trials.h5", "r") as f:
        e = f["iterations"]["e"][()]
        names = [str(c) for c in f.attrs["output_channels"]]
        tracked = [names.index(str(c)) for c in f.attrs["tracked_channels"]]
    assert len(rows) >= at_least and e.shape[0] >= len(rows)
    for i, row in enumerate(rows):
        norm = np.sqrt(np.sum(e[i][:, tracked] ** 2, axis=1))
        assert float(np.max(norm)) == float(row["max_error"]), i
    return len(rows)


# --- a full disk ------------------------------------------------------------------------------


@pytest.fixture
def small_fs(tmp_path):
    """A real tmpfs of a given size (root only); skips where the machine refuses."""
    mounted = []

    def make(size: str) -> Path:
        d = tmp_path / f"fs{len(mounted)}"
        d.mkdir()
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.skip(f"cannot mount a small filesystem here: {proc.stderr.strip()}")
        mounted.append(d)
        return d

    yield make
    for d in mounted:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def test_disk_full_mid_run_on_a_real_filesystem(small_fs):
    fs = small_fs("1800k")
    proc = cli("run", config("delchev_pdp_matched"), "iterations=20", "--out", fs / "r",
               "--no-plots")
    assert proc.returncode == 1, proc.stderr
    assert "no space left on device while writing" in proc.stderr
    assert "Traceback" not in proc.stderr and "internal error" not in proc.stderr
    meta, summary = read_json(fs / "r" / "meta.json"), read_json(fs / "r" / "summary.json")
    assert meta["status"] == summary["status"] == "failed"
    assert "no space left on device" in meta["message"]
    n = assert_nothing_lost(fs / "r", at_least=1)
    assert n == meta["iterations_completed"] < 21


def test_disk_full_before_the_start_on_a_real_filesystem(small_fs):
    fs = small_fs("600k")
    with open(fs / "filler", "wb") as fh:
        try:
            fh.write(b"\0" * 700_000)
        except OSError:
            pass
    proc = cli("run", config("delchev_pdp_matched"), "--out", fs / "r", "--no-plots")
    assert proc.returncode == 1 and "no space left on device" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and not (fs / "r").exists()


def test_injected_disk_full_keeps_every_completed_iteration(tmp_path, monkeypatch):
    """Where no filesystem can be mounted: the free space runs out after two iterations."""
    real = storage.free_bytes
    calls = []

    def shrinking(path):
        calls.append(path)
        return real(path) if len(calls) <= 3 else 1000       # 1 start check + 2 iterations

    monkeypatch.setattr(storage, "free_bytes", shrinking)
    r = api.run(config("wang_anticipatory"), ["iterations=10"], out=tmp_path / "r",
                plots=False)
    assert r.status == "failed" and r.exit_code == 1
    assert "no space left on device while writing" in r.message and "iteration 2" in r.message
    assert assert_nothing_lost(tmp_path / "r") == 2
    assert read_json(tmp_path / "r" / "meta.json")["status"] == "failed"


# --- signals to a run -------------------------------------------------------------------------


def long_run(out: Path, *extra):
    return popen("run", config("delchev_pdp_matched"), "iterations=100000", "--out", out,
                 "--no-plots", "-q", *extra)


@pytest.mark.parametrize("sig, status, code", [(signal.SIGTERM, "terminated", 143),
                                               (signal.SIGINT, "interrupted", 130)])
def test_a_signal_ends_a_run_with_consistent_files(tmp_path, sig, status, code):
    out = tmp_path / "r"
    proc = long_run(out)
    wait_for(lambda: iterations_done(out) >= 3, what="three iterations")
    os.killpg(proc.pid, sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "Traceback" not in err
    meta, summary = read_json(out / "meta.json"), read_json(out / "summary.json")
    assert meta["status"] == summary["status"] == status
    assert assert_nothing_lost(out, 3) == meta["iterations_completed"]


def test_a_second_ctrl_c_during_shutdown_changes_nothing(tmp_path):
    out = tmp_path / "r"
    proc = long_run(out)
    wait_for(lambda: iterations_done(out) >= 2, what="two iterations")
    os.killpg(proc.pid, signal.SIGINT)
    time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert read_json(out / "meta.json")["status"] == "interrupted"
    assert_nothing_lost(out, 2)


@pytest.mark.parametrize("delay", [0.3, 0.6, 0.9])
def test_ctrl_c_during_start_up_prints_no_traceback(tmp_path, delay):
    proc = long_run(tmp_path / "r")
    time.sleep(delay)
    os.killpg(proc.pid, signal.SIGINT)
    # a Ctrl-C that lands while the kernel compiles waits for it (jit.call): with a cold
    # cache on a busy machine that took over 60 s; the bound only guards against a hang
    _, err = proc.communicate(timeout=900)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err


def test_ctrl_c_while_the_arguments_are_parsed_says_interrupted():
    """typer turns a Ctrl-C that lands while it parses the arguments into a silent exit 130
    (a loaded machine's start spends 0.1-0.25 s there; found by signalling runs at every
    delay beside two busy loops): the command still says so."""
    code = ("import sys, typer.core\n"
            "def parse(*args, **kw):\n    raise KeyboardInterrupt\n"
            "typer.core.TyperGroup.make_context = parse\n"
            "sys.argv = ['ilcbench', 'list']\n"
            "from ilcbench.entry import main\nmain()\n")
    proc = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 130 and proc.stderr == "interrupted\n", proc.stderr


def test_kill_9_leaves_files_every_reader_opens(tmp_path):
    out = tmp_path / "r"
    proc = long_run(out)
    wait_for(lambda: iterations_done(out) >= 4, what="four iterations")
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    res = api.load_result(out)
    assert res.status == "killed"
    assert res.trials["e"].shape[0] >= len(res.max_errors) >= 4  # ilcbench repairs if needed
    assert_nothing_lost(out, 4)                                   # and then plain h5py opens
    xr = pytest.importorskip("xarray")
    pytest.importorskip("h5netcdf")
    with xr.open_datatree(out / "trials.h5", engine="h5netcdf") as tree:   # and xarray
        e = tree["iterations"].to_dataset(inherit=True)["e"]
        assert e.dims == ("iteration", "time", "output_channel")
        assert list(e["iteration"].values) == res.trials.iterations
        np.testing.assert_array_equal(e.values, res.trials["e"])
    report = cli("report", out, "--out", tmp_path / "rep")
    assert report.returncode == 0, report.stderr
    assert "Status <b>killed</b>" in (tmp_path / "rep" / "report.html").read_text()


@pytest.mark.parametrize("delay", [0.0, 0.4, 0.9])
def test_kill_9_in_the_first_moments_leaves_nothing_unreadable(tmp_path, delay):
    out = tmp_path / "r"
    proc = popen("run", config("wang_discrete"), "iterations=100000", "--out", out,
                 "--no-plots", "-q")
    time.sleep(delay)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    if (out / "trials.h5").exists():
        from ilcbench.rundir.reader import read_trials

        read_trials(out / "trials.h5")                      # repairs a file left open
        with h5py.File(out / "trials.h5", "r") as f:
            assert f["iterations"]["e"].ndim == 3


def test_a_repaired_file_is_trimmed_to_whole_iterations(tmp_path):
    """A file killed inside a write: flags set, one dataset extended past the iterations
    written whole. The first ilcbench read clears the flags and trims it."""
    r = api.run(config("wang_discrete"), ["iterations=2"], out=tmp_path / "r", plots=False)
    path = r.path / "trials.h5"
    with h5py.File(path, "a", libver="latest") as f:
        f["iterations"]["u"].resize(4, axis=0)                  # half an iteration
    raw = bytearray(path.read_bytes())
    from ilcbench.rundir.repair import lookup3

    raw[11] = 5                                                  # "open for SWMR write"
    raw[44:48] = lookup3(bytes(raw[:44])).to_bytes(4, "little")
    path.write_bytes(bytes(raw))
    with pytest.raises(OSError):
        h5py.File(path, "r")
    from ilcbench.rundir.reader import REPAIRS, read_trials

    trials = read_trials(path)
    assert trials["u"].shape[0] == 3 and REPAIRS and str(path) in REPAIRS[-1]
    with h5py.File(path, "r") as f:
        assert f["iterations"]["u"].shape[0] == 3


# --- signals to a sweep -----------------------------------------------------------------------


SWEEP = [config("delchev_pdp_matched"), "law.gains.lv=0,1,2,3,4,5,6,7,8,9,10,11",
         "--set", "iterations=25", "--workers", "2"]


def completed_runs(out: Path) -> int:
    runs = out / "runs"
    return sum(1 for d in runs.iterdir() if not d.name.startswith(".")) if runs.exists() else 0


@pytest.mark.parametrize("target", ["group", "main"])
def test_ctrl_c_stops_a_sweep_within_seconds(tmp_path, target):
    out = tmp_path / "s"
    proc = popen("sweep", *SWEEP, "--out", out)
    wait_for(lambda: completed_runs(out) >= 1, what="a completed combination")
    (os.killpg if target == "group" else os.kill)(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)     # a guard against a hang, not a time budget
    assert proc.returncode == 130, err
    assert f"resume with: ilcbench sweep --resume {out}" in err and "Traceback" not in err
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert rows and all(r["status"] == "completed" for r in rows)
    assert len(rows) < 12
    resumed = cli("sweep", "--resume", out)
    assert resumed.returncode == 0, resumed.stderr
    with open(out / "results.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 12


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_workers_exit_when_the_sweep_driver_is_killed(tmp_path):
    out = tmp_path / "s"
    proc = popen("sweep", *SWEEP, "--out", out)
    wait_for(lambda: completed_runs(out) >= 1, what="a completed combination")
    workers = [p for p in _children(proc.pid) if _alive(p)]
    assert workers, "no worker processes found"
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    wait_for(lambda: not any(_alive(p) for p in workers), timeout=10,
             what="the orphaned workers to exit")
    done = completed_runs(out)
    time.sleep(1.0)
    assert completed_runs(out) == done              # nothing more is started
    resumed = cli("sweep", "--resume", out)
    assert resumed.returncode == 0, resumed.stderr


def test_two_sweeps_started_at_once_never_collide(tmp_path):
    args = ["sweep", config("wang_discrete"), "law.gains.L=[[1,2]],[[2,2]]", "--set",
            "iterations=1", "--workers", "1"]
    procs = [popen(*args, cwd=tmp_path) for _ in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    dirs = sorted((tmp_path / "results" / "wang_discrete").glob("sweep-*"))
    assert len(dirs) == 2 and all((d / "results.csv").exists() for d in dirs)


def test_sweeping_the_seed_uses_it(tmp_path):
    from ilcbench.campaign import sweep as sw

    p = sw.plan(config("wang_anticipatory_noisy"), ["seed=1,2"], ["iterations=3"], False)
    rows = sw.run_sweep(p, tmp_path / "s", workers=1).rows
    alone = api.simulate(config("wang_anticipatory_noisy"), ["iterations=3", "seed=2"],
                         keep=False)
    assert [r["seed"] for r in rows] == [1, 2]
    assert rows[1]["e_final"] == alone.summary["e_final"]


# --- damaged files for every reader -----------------------------------------------------------


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("good") / "r"
    api.run(config("wang_discrete"), ["iterations=3"], out=out, plots=False)
    return out


def damaged_copy(good_run, tmp_path, damage):
    import shutil

    out = tmp_path / "bad"
    shutil.copytree(good_run, out)
    damage(out)
    return out


@pytest.mark.parametrize("what, damage, words", [
    ("truncated trials.h5", lambda d: (d / "trials.h5").write_bytes(
        (d / "trials.h5").read_bytes()[:5000]), "trials.h5: damaged"),
    ("garbage trials.h5", lambda d: (d / "trials.h5").write_bytes(b"x" * 4000),
     "trials.h5: damaged"),
    ("corrupt summary.json", lambda d: (d / "summary.json").write_text("{nope"),
     "summary.json: damaged"),
    ("empty metrics.csv", lambda d: (d / "metrics.csv").write_text(""), "metrics.csv: empty"),
    ("garbage metrics.csv", lambda d: (d / "metrics.csv").write_text("iteration,max_error\nx,y\n"
                                                                       "1,2\n"),
     "metrics.csv: damaged"),
    ("corrupt spec.yaml", lambda d: (d / "spec.yaml").write_text("[: :"), "spec.yaml: damaged"),
])
def test_every_reader_fails_fast_on_a_damaged_file(good_run, tmp_path, what, damage, words):
    bad = damaged_copy(good_run, tmp_path, damage)
    proc = cli("report", bad, "--out", tmp_path / "rep", timeout=120)   # never hangs
    assert proc.returncode == 1, (what, proc.stderr)
    assert words in proc.stderr and "internal error" not in proc.stderr, proc.stderr


# --- bombs and budgets ------------------------------------------------------------------------


BOMB = "\n".join(["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
                 + [f"a{i}: &a{i} [*a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, "
                    f"*a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}]" for i in range(1, 9)]
                 + ["name: bomb", "iterations: *a8"])


@pytest.mark.parametrize("what, text, words", [
    ("billion laughs", BOMB, "more than 250000 YAML nodes"),
    ("recursive alias", "name: &a [*a]\n", "recursive alias"),
    ("deep nesting", "name: x\nplant: " + "[" * 5000 + "]" * 5000 + "\n", "malformed YAML"),
    ("deep block nesting", "".join(" " * i + f"k{i}:\n" for i in range(80)) + " " * 80 + "1\n",
     "nested more than 50 levels"),
])
def test_bombs_are_refused_in_well_under_a_second_of_cpu(tmp_path, what, text, words):
    path = write_spec(tmp_path, text)
    api.validate(config("wang_discrete"))    # the imports a first validation does, not timed
    t0 = time.process_time()     # CPU time: a budget that a busy machine does not change
    with pytest.raises(SpecError) as info:
        api.validate(path)
    assert time.process_time() - t0 < 1.0, what
    assert words in str(info.value), str(info.value)


def test_an_alias_counts_its_whole_tree_where_it_is_used(tmp_path):
    # aliases are counted from what was walked at the anchor, not walked again: the tree's
    # height still counts at each place it is used, and so do its nodes
    deep = "".join(" " * i + f"k{i}:\n" for i in range(30)) + " " * 30 + "1\n"
    text = "a: &a\n" + "".join("  " + line + "\n" for line in deep.splitlines())
    nested = "b:\n" + "".join(" " * i + f"c{i}:\n" for i in range(1, 30)) + " " * 30 + "*a\n"
    with pytest.raises(SpecError, match="nested more than 50 levels"):
        api.validate(write_spec(tmp_path, "name: x\n" + text + nested))
    wide = "a: &a [" + ", ".join(["0"] * 999) + "]\nb: [" + ", ".join(["*a"] * 300) + "]\n"
    with pytest.raises(SpecError, match="more than 250000 YAML nodes"):
        api.validate(write_spec(tmp_path, "name: x\n" + wide))


def test_a_bomb_as_an_override_is_refused(tmp_path):
    value = "{" + BOMB.replace("\n", ", ").replace("name: bomb, iterations: *a8", "b: *a8") + "}"
    api.validate(config("wang_discrete"))    # the imports a first validation does, not timed
    t0 = time.process_time()
    with pytest.raises(SpecError, match="more than 250000 YAML nodes"):
        api.validate(config("wang_discrete"), [f"law.gains={value}"])
    assert time.process_time() - t0 < 1.0
    proc = cli("run", config("wang_discrete"), f"law.gains={value}", "--out", tmp_path / "r")
    assert proc.returncode == 2 and "YAML nodes" in proc.stderr


def test_a_huge_spec_is_refused_before_it_is_read(tmp_path):
    path = tmp_path / "huge.yaml"
    with open(path, "w") as fh:
        fh.write("name: huge\n")
        fh.write("".join(f"k{i}: {i}\n" for i in range(3_000_000)))
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = cli("validate", path)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    assert proc.returncode == 2 and "a spec may have at most" in proc.stderr, proc.stderr
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    assert cpu < 5.0           # the child's CPU seconds, mostly Python start-up


@pytest.mark.parametrize("name", ["..", ".", "a" * 300, "a/b", "../x"])
def test_a_name_is_one_safe_path_component(tmp_path, name):
    with pytest.raises(SpecError, match="not a safe name|valid string"):
        api.validate(config("wang_discrete"), [f"name={json.dumps(name)}"])


def test_report_escapes_every_user_string(tmp_path):
    evil = "<img src=x onerror=alert(1)>"
    r = api.run(config("wang_discrete"), ["iterations=1", f"description={json.dumps(evil)}"],
                out=tmp_path / "r", plots=False)
    from ilcbench.campaign import sweep as sw

    p = sw.plan(config("wang_discrete"), ["iterations=0,1"],
                [f"description={json.dumps(evil)}"], False)
    sw.run_sweep(p, tmp_path / "s", workers=1)
    proc = cli("report", r.path, tmp_path / "s", "--out", tmp_path / "rep")
    assert proc.returncode == 0, proc.stderr
    html = (tmp_path / "rep" / "report.html").read_text()
    assert evil not in html and "&lt;img src=x onerror=alert(1)&gt;" in html
    markdown = (tmp_path / "rep" / "report.md").read_text()       # no inline HTML there
    assert evil not in markdown and r"&lt;img src=x onerror=alert\(1\)&gt;" in markdown


@pytest.mark.parametrize("args, words", [
    (["run", "WANG", "iterations=0", "--out", "/dev/null/r"], "cannot write results"),
    (["run", "WANG", "iterations=0", "--out", "FILE"], "exists and is not a directory"),
    (["check", "DELCHEV", "--plot-dir", "FILE/sub"], "--plot-dir"),
    (["sweep", "WANG", "iterations=range(0,1e9,1)", "--dry-run"], "at most 10000"),
    (["sweep", "WANG", "iterations=0,1", "law.gains.L=linspace(0,1,10001)", "--dry-run"],
     "at most 10000"),
])
def test_paths_and_grids_a_user_can_type_are_exit_2(tmp_path, args, words):
    (tmp_path / "file").write_text("x")
    subs = {"WANG": str(config("wang_discrete")), "DELCHEV": str(config("delchev_pdp")),
            "FILE": str(tmp_path / "file")}
    args = [a.replace(k, v) if k in a else a for a in args for k, v in [next(
        ((k, v) for k, v in subs.items() if k in a), ("\0", ""))]]
    proc = cli(*args, timeout=120)              # a guard against a hang, not a time budget
    assert proc.returncode == 2, proc.stderr
    assert words in proc.stderr and "internal error" not in proc.stderr, proc.stderr


def test_a_read_only_output_is_exit_2(small_fs, tmp_path):
    fs = small_fs("100k")
    subprocess.run(["mount", "-o", "remount,ro", str(fs)], check=True)
    proc = cli("run", config("wang_discrete"), "--out", fs / "r")
    assert proc.returncode == 2 and "Read-only file system" in proc.stderr, proc.stderr


def test_an_interrupt_raised_inside_a_finaliser_is_not_lost():
    """A Ctrl-C (or SIGTERM) that Python delivers inside a __del__ or a weakref callback is
    "ignored" with a traceback and lost; ilcbench sends it again so it lands in the code."""
    code = ("from ilcbench import interrupts as signals\nsignals.install()\n"
            "class A:\n    def __del__(self):\n        raise KeyboardInterrupt\n"
            "import time\ntry:\n    A()\n    for _ in range(5000):\n        time.sleep(0.001)\n"
            "    print('lost')\nexcept KeyboardInterrupt:\n    print('kept')\n")
    proc = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "kept", proc.stderr
    assert "Exception ignored" not in proc.stderr and "Traceback" not in proc.stderr

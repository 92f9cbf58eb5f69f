"""Trials run by a program (``plant.kind: command``): ilcbench writes the trial's input,
runs the user's program (``plant.run``, with ``{input}``, ``{output}``, ``{trial}`` and
``{python}`` replaced), and reads the log it wrote through the machine's ingest path
(validated, aligned, resampled). ``ilcbench run``, ``sweep`` and ``tune`` then drive an
external simulator or a rig script like a simulated plant.

A program that exits with an error, writes no usable log, or outlives ``plant.timeout`` ends
the run ``failed`` with the reason and the last lines of its stderr; every completed trial
is kept. The program runs in ``plant.cwd`` (default: the spec file's directory), in a
process group of its own, so that what it starts ends with it: a timeout sends the group
SIGTERM, a Ctrl-C or SIGTERM of ilcbench's is passed on to it, and whatever is left of it
:data:`GRACE` seconds later (time to stop a rig) is killed.

**What a run keeps.** In a run directory (``ilcbench run``, every run of a sweep or a
tuning study) each trial keeps what a machine session keeps (:class:`TrialRecords`): the
input sent (``inputs/input_003.csv``, the bytes the program read), the raw log the program
wrote (``logs/trial_003-<12 hex of its SHA-256>.csv``) and a line of ``machine.jsonl``:
the files and their SHA-256, how the log was aligned and resampled (ingest's own account:
t0, how it was found, the resampling method, the log's rate and sample count) and its
notes.
A trial that fails keeps its log, if the program wrote one, as
``logs/failed_trial_003.csv``; its line says why (``status: failed``, ``error``, the
stderr's last lines) and so does the error that ends the run, naming the kept file.
A probe experiment's files are named ``003-probe1``. Every file is written whole and
renamed into place.

How :func:`program_trial` knows where: the run's writer (an observer of the loop,
:class:`~ilcbench.rundir.writer.RunWriter`) calls :func:`attach_records` with the run
directory when the run starts and :func:`detach_records` when it ends (through the plant's
``keep_records``, so that the writer imports nothing of this module); this module alone
reads and sets the experiment's :data:`RECORDS` attribute. In memory
(``ilcbench.simulate``) nothing is attached: the files live in a temporary directory for
the trial and are not kept, nor are the records.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..rundir import layout

GRACE = 3.0        # seconds a program's group has to end after SIGTERM or SIGINT
RECORDS = "program_records"      # the experiment's attribute: its TrialRecords, or absent


class ProgramFailed(Exception):
    """The trial's program failed; the message says how, with its stderr's last lines
    (``reason`` and ``stderr`` apart)."""

    def __init__(self, reason: str, stderr: str = ""):
        super().__init__(reason + _tail(stderr))
        self.reason, self.stderr = reason, stderr or ""


def _lines(text: str, lines: int) -> list[str]:
    return [line for line in (text or "").strip().splitlines() if line.strip()][-lines:]


def _tail(text: str, lines: int = 8) -> str:
    kept = _lines(text, lines)
    return ("; its stderr ended:\n  " + "\n  ".join(kept)) if kept else ""


class TrialRecords:
    """What a command plant's run keeps of each trial in its run directory (see the
    module's text): ``inputs/``, ``logs/`` and ``machine.jsonl``, made at the first trial."""

    def __init__(self, run_dir):
        self.dir = Path(run_dir)
        self.lines: list[str] = []

    def input_path(self, name: str) -> Path:
        """Where trial ``name``'s input is kept (its folder made)."""
        folder = self.dir / layout.INPUTS
        folder.mkdir(exist_ok=True)
        return folder / layout.input_name(name)

    def keep_log(self, src: Path, name: str) -> str:
        """Copy a log into ``logs/`` as ``name`` (whole, renamed into place); its name
        relative to the run directory."""
        from ..rundir.writer import copy_atomic

        folder = self.dir / layout.LOGS
        folder.mkdir(exist_ok=True)
        copy_atomic(src, folder / name)
        return f"{layout.LOGS}/{name}"

    def add(self, entry: dict) -> None:
        """One trial's line: ``machine.jsonl`` is written again whole (a few hundred bytes
        a trial, beside a program's run) and renamed into place."""
        from ..rundir.writer import json_line

        self.lines.append(json_line(entry | {"recorded_at": _now()}))
        self.flush(durable=False)

    def flush(self, durable: bool = True) -> None:
        from ..rundir.writer import write_atomic

        if self.lines:
            write_atomic(self.dir / layout.MACHINE, "".join(self.lines), durable)


def attach_records(exp, run_dir) -> None:
    """The run writer's call at the run's start: a program's trials keep their records in
    ``run_dir`` (nothing for an experiment whose trials are not a program's)."""
    if exp.machine is not None and getattr(exp.machine, "runs_program", False):
        setattr(exp, RECORDS, TrialRecords(run_dir))


def detach_records(exp) -> None:
    """The run writer's call at the run's end: ``machine.jsonl`` written durably, and the
    experiment keeps nothing more (a later run of it attaches its own directory)."""
    records = getattr(exp, RECORDS, None)
    if records is not None:
        delattr(exp, RECORDS)
        records.flush(durable=True)


def trial_label(i) -> str:
    """A trial's part of its files' names: ``003``; a probe experiment's ``003-probe1``."""
    if isinstance(i, tuple):
        return f"{int(i[0]):03d}-probe{int(i[1])}"
    return f"{int(i):03d}"


def program_trial(exp, i, drive: np.ndarray):
    """Trial i on the program: (trial data, what the law sees, the measured outputs).
    With records attached (:func:`attach_records`), the trial's files and its record are
    kept, a failed trial's too."""
    from .ingest import Clock, LogError, ingest, read_log, sha256
    from .trial import LoggedTrial, measured, write_input

    machine, plant = exp.machine, exp.plant
    spec = machine.spec
    records = getattr(exp, RECORDS, None)
    u = np.asarray(drive, float)[:, :plant.nu]
    suffix = {"csv": ".csv", "parquet": ".parquet", "hdf5": ".h5"}[spec.log_format]
    label = i if isinstance(i, int) else "-".join(map(str, i))
    name = trial_label(i)
    entry = {"trial": int(i if isinstance(i, int) else i[0])}
    if not isinstance(i, int):
        entry["probe"] = int(i[1])
    entry |= {"status": "running", "recorded_at": None, "input": None,
              "input_sha256": None, "log": None, "log_sha256": None, "alignment": None,
              "notes": [], "error": ""}
    with tempfile.TemporaryDirectory(prefix="ilcbench-trial-") as tmp:
        inp, out = Path(tmp) / f"input_{label}.csv", Path(tmp) / f"log_{label}{suffix}"
        if records is not None:         # kept first; the program reads a copy of it
            kept = records.input_path(name)
            write_input(kept, exp.t, u, list(plant.input_names))
            shutil.copyfile(kept, inp)
            entry |= {"input": f"{layout.INPUTS}/{kept.name}", "input_sha256": sha256(kept)}
        else:
            write_input(inp, exp.t, u, list(plant.input_names))
        subs = {"{input}": str(inp), "{output}": str(out), "{trial}": str(label),
                "{python}": sys.executable}
        argv = [_replace(a, subs) for a in spec.run]
        try:
            started = time.perf_counter()
            status, stderr = _run(argv, machine.cwd, spec.timeout, label)
            entry["program_s"] = time.perf_counter() - started
            if status != 0:
                raise ProgramFailed(f"trial {label}: the program exited with status {status}",
                                    stderr)
            try:
                log = read_log(out, spec.log.time)
                got = ingest(log, exp.t, list(plant.output_names), list(plant.input_names),
                             plant.units, sent=u, clock=Clock.of(spec.log),
                             hold=exp.law.interpolation == "hold")
            except LogError as exc:
                text = str(exc)
                if records is not None and out.is_file():     # the error names the copy
                    text = text.replace(str(out), _keep_failed(records, out, name, suffix,
                                                               entry))
                raise ProgramFailed(f"trial {label}: its log: {text}", stderr) from None
        except ProgramFailed as exc:
            if records is None:
                raise
            reason = exc.reason
            if entry["log"] is None and out.is_file():    # a failed program's partial log
                reason += f" (its log is kept as " \
                          f"{_keep_failed(records, out, name, suffix, entry)})"
            entry |= {"status": "failed", "error": reason,
                      "stderr": "\n".join(_lines(exc.stderr, 40))}
            records.add(entry)
            raise ProgramFailed(reason, exc.stderr) from None
        except BaseException as exc:       # Ctrl-C, SIGTERM, a full disk: the input is kept
            if records is not None:
                entry |= {"status": "interrupted" if isinstance(exc, KeyboardInterrupt)
                          else "failed" if isinstance(exc, Exception) else "terminated",
                          "error": f"{type(exc).__name__}: {exc}".rstrip(": ")}
                try:
                    records.add(entry)
                except Exception:  # noqa: BLE001 - what ended the trial is what is raised
                    pass
            raise
        if records is not None:
            entry |= {"status": "ok", "log_sha256": log.sha256,
                      "log": records.keep_log(out, layout.log_name(name, log.sha256, suffix)),
                      "alignment": got.describe(), "notes": got.notes}
            records.add(entry)
    data = LoggedTrial(u, exp)
    data.completed, data.ok = len(exp.t), True
    return data, measured(exp, got.y), got.y


def _keep_failed(records, out: Path, name: str, suffix: str, entry: dict) -> str:
    """A failed trial's log kept under its failed name (``logs/failed_trial_003.csv``),
    noted in ``entry``; that name."""
    from .ingest import sha256

    entry |= {"log": records.keep_log(out, layout.failed_log_name(name, suffix)),
              "log_sha256": sha256(out)}
    return entry["log"]


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


def _run(argv: list[str], cwd, timeout: float, label) -> tuple[int, str]:
    """The program's exit status and stderr; it runs in a process group of its own, ended
    whole on a timeout (ProgramFailed) or on a signal to ilcbench (re-raised), and what it
    started and left running is ended with it (:func:`_end_strays`). Its stderr goes to a
    file, not a pipe: a process it leaves behind holding the pipe would keep a reader
    waiting after the program has ended."""
    from ..interrupts import Terminated, hangup_as_terminated

    reaper = _subreaper()
    known = _children() if reaper else set()
    with tempfile.TemporaryFile() as err:
        try:
            proc = subprocess.Popen(argv, cwd=cwd, stdin=subprocess.DEVNULL,
                                    stdout=subprocess.DEVNULL, stderr=err,
                                    start_new_session=True)
        except OSError as exc:
            raise ProgramFailed(f"trial {label}: cannot run {argv[0]!r}: "
                                f"{exc.strerror or exc}") from None

        def stderr() -> str:
            err.seek(0)
            return err.read().decode("utf-8", "replace")

        with hangup_as_terminated():      # the program's group gets no terminal's hang-up
            try:
                proc.wait(timeout=timeout)
                return proc.returncode, stderr()
            except subprocess.TimeoutExpired:
                _end(proc, signal.SIGTERM)
                raise ProgramFailed(f"trial {label}: the program did not finish within "
                                    f"{timeout:g} s", stderr()) from None
            except BaseException as exc:      # Ctrl-C or SIGTERM: the program's group too
                _end(proc, signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)
                raise
            finally:        # what the program started and left behind goes with the trial
                if reaper:
                    _end_strays(known | {proc.pid})


def _end(proc, sig: int) -> None:
    """Send the program's group ``sig``; once the group has ended or GRACE seconds have
    passed, SIGKILL what is left of it, and return when the group is gone
    (:func:`_wait_group_gone`), not only the program: a SIGKILL is delivered when the
    killed process next runs, so a background child of the program could otherwise
    outlive ilcbench by a moment (or longer on a busy machine)."""
    from ..interrupts import deferred_signals

    with deferred_signals(reraise=False):      # a second Ctrl-C does not cut this short
        _signal_group(proc, sig)
        _wait_group_gone(proc.pid, GRACE, proc)
        _signal_group(proc, getattr(signal, "SIGKILL", signal.SIGTERM))
        proc.wait()
        _wait_group_gone(proc.pid)


def _subreaper() -> bool:
    """Make this process the subreaper of its descendants (Linux's
    PR_SET_CHILD_SUBREAPER): a process the program starts that leaves its group (a new
    session, a double fork) is then reparented to ilcbench instead of init, so it can be
    found and ended with the trial. False where the OS has no such thing (then only the
    program's group is ended; docs/machine.md says so)."""
    global _REAPER
    if _REAPER is None:
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            _REAPER = sys.platform.startswith("linux") and libc.prctl(36, 1, 0, 0, 0) == 0
        except (OSError, AttributeError):
            _REAPER = False
    return _REAPER


_REAPER: bool | None = None


def _children() -> set[int]:
    """The pids whose parent is this process (from /proc)."""
    me, found = os.getpid(), set()
    try:
        names = os.listdir("/proc")
    except OSError:
        return found
    for name in names:
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat", "rb") as fh:
                    if int(fh.read().rsplit(b")", 1)[1].split()[1]) == me:
                        found.add(int(name))
            except (OSError, IndexError, ValueError):
                continue                          # ended meanwhile
    return found


def _end_strays(known: set[int]) -> None:
    """End the processes reparented to this subreaper since ``known`` was taken: what a
    trial's program started and left running (SIGTERM to each and its group, GRACE
    seconds, then SIGKILL), each reaped; again for what they leave in turn."""
    from ..interrupts import deferred_signals

    with deferred_signals(reraise=False):
        for _ in range(100):                     # a chain of orphans, one generation a pass
            strays = _children() - known
            if not strays:
                return
            for sig in (signal.SIGTERM, signal.SIGKILL):
                for pid in strays:
                    for kill in (os.kill, _killpg_of):
                        try:
                            kill(pid, sig)
                        except OSError:
                            pass
                deadline = time.monotonic() + (GRACE if sig == signal.SIGTERM else GROUP_GONE)
                while strays and time.monotonic() < deadline:
                    strays = {pid for pid in strays if not _reaped(pid)}
                    time.sleep(0.01)
            for pid in strays:
                _reaped(pid)
            known = known | strays


def _killpg_of(pid: int, sig: int) -> None:
    group = os.getpgid(pid)
    if group != os.getpgrp():                    # never ilcbench's own group
        os.killpg(group, sig)


def _reaped(pid: int) -> bool:
    """Whether child ``pid`` has ended (and is reaped now)."""
    try:
        return os.waitpid(pid, os.WNOHANG)[0] == pid
    except ChildProcessError:
        return True


GROUP_GONE = 5.0     # seconds a SIGKILLed group is waited for, at most


def _wait_group_gone(pgid: int, timeout: float = GROUP_GONE, proc=None) -> bool:
    """Wait until no process of group ``pgid`` runs (True), or ``timeout`` seconds (False).

    The group is gone when ``killpg(pgid, 0)`` finds nobody. A killed member is a zombie
    until its parent reaps it: one reparented to a PID 1 that never reaps (some
    containers' init) would keep the group in existence for ever, so where /proc shows the
    group's members and all of them are zombies (or dead), it is gone too."""
    deadline = time.monotonic() + timeout
    delay = 0.001
    while True:
        if proc is not None:
            proc.poll()                         # the program itself is reaped as it ends
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        except AttributeError:                  # no process groups (Windows)
            return True
        except OSError:                         # a member not ours to signal (nor to kill)
            return False
        if _group_runs(pgid) is False:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(delay)
        delay = min(2 * delay, 0.05)


def _group_runs(pgid: int) -> bool | None:
    """Whether /proc shows a member of group ``pgid`` that is not a zombie; None where it
    shows none (no /proc, another PID namespace's, or they have just been reaped)."""
    try:
        names = os.listdir("/proc")
    except OSError:
        return None
    found = False
    for name in names:
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat", "rb") as fh:
                fields = fh.read().rsplit(b")", 1)[1].split()   # (comm) may hold anything
            state, group = fields[0], int(fields[2])
        except (OSError, IndexError, ValueError):
            continue                             # ended meanwhile
        if group == pgid:
            if state not in (b"Z", b"X", b"x"):
                return True
            found = True
    return False if found else None


def _signal_group(proc, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except AttributeError:                  # no process groups (Windows): the program alone
        proc.kill()
    except OSError:                         # the group has ended
        pass


def _replace(arg: str, subs: dict) -> str:
    for key, value in subs.items():
        arg = arg.replace(key, value)
    return arg

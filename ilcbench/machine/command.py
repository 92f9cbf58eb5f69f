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
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

GRACE = 3.0        # seconds a program's group has to end after SIGTERM or SIGINT


class ProgramFailed(Exception):
    """The trial's program failed; the message says how, with its stderr's last lines."""


def _tail(text: str, lines: int = 8) -> str:
    kept = [line for line in (text or "").strip().splitlines() if line.strip()][-lines:]
    return ("; its stderr ended:\n  " + "\n  ".join(kept)) if kept else ""


def program_trial(exp, i, drive: np.ndarray):
    """Trial i on the program: (trial data, what the law sees, the measured outputs)."""
    from .ingest import LogError, ingest, read_log
    from .trial import LoggedTrial, measured, write_input

    machine, plant = exp.machine, exp.plant
    spec = machine.spec
    u = np.asarray(drive, float)[:, :plant.nu]
    suffix = {"csv": ".csv", "parquet": ".parquet", "hdf5": ".h5"}[spec.log_format]
    label = i if isinstance(i, int) else "-".join(map(str, i))
    with tempfile.TemporaryDirectory(prefix="ilcbench-trial-") as tmp:
        inp, out = Path(tmp) / f"input_{label}.csv", Path(tmp) / f"log_{label}{suffix}"
        write_input(inp, exp.t, u, list(plant.input_names))
        subs = {"{input}": str(inp), "{output}": str(out), "{trial}": str(label),
                "{python}": sys.executable}
        argv = [_replace(a, subs) for a in spec.run]
        status, stderr = _run(argv, machine.cwd, spec.timeout, label)
        if status != 0:
            raise ProgramFailed(f"trial {label}: the program exited with status "
                                f"{status}" + _tail(stderr))
        try:
            got = ingest(read_log(out), exp.t, list(plant.output_names),
                         list(plant.input_names), plant.units, sent=u,
                         hold=exp.law.interpolation == "hold")
        except LogError as exc:
            raise ProgramFailed(f"trial {label}: its log: {exc}" + _tail(stderr)) \
                from None
    data = LoggedTrial(u, exp)
    data.completed, data.ok = len(exp.t), True
    return data, measured(exp, got.y), got.y


def _run(argv: list[str], cwd, timeout: float, label) -> tuple[int, str]:
    """The program's exit status and stderr; it runs in a process group of its own, ended
    whole on a timeout (ProgramFailed) or on a signal to ilcbench (re-raised)."""
    from ..interrupts import Terminated, hangup_as_terminated

    try:
        proc = subprocess.Popen(argv, cwd=cwd, stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
    except OSError as exc:
        raise ProgramFailed(f"trial {label}: cannot run {argv[0]!r}: "
                            f"{exc.strerror or exc}") from None
    with hangup_as_terminated():      # the program's group gets no terminal's hang-up
        try:
            stderr = proc.communicate(timeout=timeout)[1]
            return proc.returncode, stderr
        except subprocess.TimeoutExpired:
            stderr = _end(proc, signal.SIGTERM)
            raise ProgramFailed(f"trial {label}: the program did not finish within "
                                f"{timeout:g} s" + _tail(stderr)) from None
        except BaseException as exc:      # Ctrl-C or SIGTERM: the program's group gets it
            _end(proc, signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)
            raise


def _end(proc, sig: int) -> str:
    """Send the program's group ``sig``; once its output is closed (all that holds it has
    ended) or GRACE seconds have passed, SIGKILL what is left of the group. The stderr it
    wrote."""
    from ..interrupts import deferred_signals

    with deferred_signals(reraise=False):      # a second Ctrl-C does not cut this short
        _signal_group(proc, sig)
        try:
            stderr = proc.communicate(timeout=GRACE)[1] or ""
        except subprocess.TimeoutExpired:
            stderr = ""
        _signal_group(proc, getattr(signal, "SIGKILL", signal.SIGTERM))
        proc.wait()
    return stderr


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

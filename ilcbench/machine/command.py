"""Trials run by a program (``plant.kind: command``): ilcbench writes the trial's input,
runs the user's program (``plant.run``, with ``{input}``, ``{output}``, ``{trial}`` and
``{python}`` replaced), and reads the log it wrote through the machine's ingest path
(validated, aligned, resampled). ``ilcbench run``, ``sweep`` and ``tune`` then drive an
external simulator or a rig script like a simulated plant.

A program that exits with an error, writes no usable log, or outlives ``plant.timeout`` ends
the run ``failed`` with the reason and the last lines of its stderr; every completed trial
is kept. The program runs in ``plant.cwd`` (default: the spec file's directory).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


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
        try:
            done = subprocess.run(argv, cwd=machine.cwd, capture_output=True, text=True,
                                  timeout=spec.timeout, stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired as exc:
            raise ProgramFailed(f"trial {label}: the program did not finish within "
                                f"{spec.timeout:g} s" + _tail(_text(exc.stderr))) from None
        except OSError as exc:
            raise ProgramFailed(f"trial {label}: cannot run {argv[0]!r}: "
                                f"{exc.strerror or exc}") from None
        if done.returncode != 0:
            raise ProgramFailed(f"trial {label}: the program exited with status "
                                f"{done.returncode}" + _tail(done.stderr))
        try:
            got = ingest(read_log(out), exp.t, list(plant.output_names),
                         list(plant.input_names), plant.units, sent=u,
                         hold=exp.law.interpolation == "hold")
        except LogError as exc:
            raise ProgramFailed(f"trial {label}: its log: {exc}" + _tail(done.stderr)) \
                from None
    data = LoggedTrial(u, exp)
    data.completed, data.ok = len(exp.t), True
    return data, measured(exp, got.y), got.y


def _replace(arg: str, subs: dict) -> str:
    for key, value in subs.items():
        arg = arg.replace(key, value)
    return arg


def _text(value) -> str:
    return value.decode(errors="replace") if isinstance(value, bytes) else (value or "")

"""Logged trials as labs log them, onto the trial grid: read, validate, align, resample.

A log is a table with a time column (any name: ``--time COLUMN``, else the first of ``t``,
``time``, ``time_s``, ``timestamp``) and a column per output channel (and, often, the input
the rig applied). CSV, Parquet (pyarrow) and HDF5 (one 1-D dataset, or a (n, 1) or (1, n)
one, per column, at the root or in a group ``log``) are read; a header ``y [rad]`` gives
the column ``y`` the unit ``rad``, which must match the spec's unit, and so does a row of
units under the header (a DAQ's export: ``time,u,y`` then ``s,V,mm``); time in ``ms``,
``us``, ``ns`` or ``min`` is read in seconds, and ISO 8601 date-times (a PLC's or a
database's time stamps) as seconds since the first. A CSV as spreadsheets and DAQs write it
is read as such: ``#`` comment lines above the header, ``;`` or tab between the fields, a
decimal comma with them (a European locale). The log has its own clock: any start, any
rate, jitter, more or fewer samples than the grid.

**Validation** names the file and the reason: a missing or misnamed column (with the
nearest name), a non-finite value (its row), time not strictly increasing (its row), a log
that does not cover the trial, a log sampled more than :data:`COARSEST` grid steps apart
(a log at 1 kHz whose time is in ms and whose header does not say so reads as a 1 Hz log:
learning from it would be learning from three samples).

**Alignment** finds t0, the log's time at the trial's start (``--align``):

* ``xcorr`` (default): the input the rig logged beside its outputs is matched against the
  input that was sent (least squares over every offset, by FFT correlation, refined to a
  fraction of a log sample): that is the clock. With a model, the outputs are then matched
  against the model's prediction for that input within a tenth of the trial: what remains
  is the machine's transport delay (a measurement lag), estimated, reported and removed.
  Without a logged input, the outputs against the model's prediction (or, without a model,
  against the previous trial's) give the offset. Where nothing can say anything (the first
  trial, a zero input), t0 is the log's first time stamp, and the report says so.
* ``trigger COLUMN``: t0 where the column first crosses half its range (a trigger line).
* ``none``: t0 is the log's first time stamp (the log starts with the trial).


**Resampling** onto the grid t0 + t_k: a log sampled more than twice as fast as the grid is
low-passed first (a zero-phase 4th-order Butterworth at 0.8 of the grid's Nyquist frequency,
on the log interpolated to its own median rate: anti-aliased decimation); otherwise linear
interpolation. The method is reported.
"""

from __future__ import annotations

import hashlib
import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import UsageError
from ..registry import suggest

TIME_NAMES = ("t", "time", "time_s", "timestamp")
# a time column's unit (its header's or its units row's) in seconds: it is read in seconds
TIME_UNITS = {"s": 1.0, "sec": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "μs": 1e-6,
              "ns": 1e-9, "min": 60.0}
# a log sampled more coarsely than this many grid steps cannot carry the trial (most often
# its time is in ms or µs and its header does not say so): refused
COARSEST = 4.0
HEADER = re.compile(r"^\s*(.*?)\s*\[(.*)\]\s*$")       # "y [rad]" -> ("y", "rad")
FORMATS = {".csv": "csv", ".txt": "csv", ".parquet": "parquet", ".pq": "parquet",
           ".h5": "hdf5", ".hdf5": "hdf5"}


class LogError(UsageError):
    """A log that cannot be used (exit 2); the message names the file and the reason."""


@dataclass
class Log:
    """A log as read: columns by name, their units, the time column's name."""

    path: Path
    sha256: str
    columns: dict[str, np.ndarray]
    units: dict[str, str]
    time: str

    @property
    def t(self) -> np.ndarray:
        return self.columns[self.time]


@dataclass
class Aligned:
    """A logged trial on the grid, and how it got there."""

    y: np.ndarray                     # (N+1, ny) outputs at t0 + t_k
    u: np.ndarray | None              # (N+1, nu) the logged input, if the log has it
    t0: float                         # the log's time at the trial's start
    alignment: str                    # how t0 was found
    resampling: str                   # how the samples were made
    rate_hz: float                    # the log's median sample rate
    samples: int                      # rows of the log
    notes: list[str] = field(default_factory=list)
    delay: float = 0.0                # the outputs' transport delay, removed [s]

    def describe(self) -> dict:
        return {"t0": self.t0, "delay": self.delay, "alignment": self.alignment,
                "resampling": self.resampling, "log_rate_hz": self.rate_hz,
                "log_samples": self.samples}


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_log(path, time_column: str | None = None) -> Log:
    """Read a log file; :class:`LogError` naming the file for anything unusable."""
    path = Path(path)
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise LogError(f"{path}: unknown log format '{path.suffix}' (CSV, Parquet or HDF5: "
                       f"{', '.join(sorted(FORMATS))})")
    try:
        raw = _read(path, fmt)
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except LogError:
        raise
    except Exception as exc:  # noqa: BLE001 - any reader's complaint is the file's problem
        reason = " ".join(str(exc).split())[:200]       # pandas' reasons span lines
        raise LogError(f"{path}: cannot be read as {fmt} ({type(exc).__name__}: "
                       f"{reason})") from None
    named, units = {}, {}
    for name, values in raw.items():
        match = HEADER.match(str(name))
        key, unit = (match.group(1), match.group(2).strip()) if match else (str(name).strip(),
                                                                           None)
        named[key] = values
        if unit:
            units[key] = unit
    if time_column is None:
        lower = {k.lower(): k for k in named}
        time_column = next((lower[n] for n in TIME_NAMES if n in lower), None)
        if time_column is None:
            raise LogError(f"{path}: no time column (looked for {', '.join(TIME_NAMES)}; "
                           f"columns: {', '.join(named)}); name it with --time COLUMN")
    elif time_column not in named:
        raise LogError(f"{path}: no time column '{time_column}'"
                       f"{suggest(time_column, named)}; columns: {', '.join(named)}")
    columns = {}
    for key, values in named.items():
        try:
            columns[key] = np.asarray(values, dtype=float)
        except (TypeError, ValueError):
            stamps = _date_times(values) if key == time_column else None
            if stamps is None:
                row = next((i for i, v in enumerate(values) if not _is_number(v)), 0)
                raise LogError(f"{path}: column '{key}' is not numbers (row {row + 1}: "
                               f"{str(values[row])[:40]!r})") from None
            columns[key], units[key] = stamps, "s"
    unit = units.get(time_column)
    if unit is not None:
        if unit not in TIME_UNITS:
            raise LogError(f"{path}: the time column '{time_column}' is in {unit}; a log's "
                           f"time is read in {', '.join(TIME_UNITS)}")
        columns[time_column] = columns[time_column] * TIME_UNITS[unit]
        units[time_column] = "s"
    return Log(path, sha256(path), columns, units, time_column)


def _read(path: Path, fmt: str) -> dict:
    if fmt == "hdf5":
        import h5py

        with h5py.File(path, "r") as f:
            group = f["log"] if "log" in f and isinstance(f["log"], h5py.Group) else f
            # one 1-D dataset per column; a column vector (n, 1) or a row (1, n) is one too
            out = {name: np.ravel(ds[()]) for name, ds in group.items()
                   if isinstance(ds, h5py.Dataset) and ds.ndim in (1, 2)
                   and (ds.ndim == 1 or 1 in ds.shape and ds.size > 1)}
            for name, ds in group.items():
                unit = ds.attrs.get("units") if isinstance(ds, h5py.Dataset) else None
                if unit is not None and name in out:
                    out[f"{name} [{unit.decode() if isinstance(unit, bytes) else unit}]"] = \
                        out.pop(name)
        lengths = {len(v) for v in out.values()}
        if len(lengths) > 1:
            raise LogError(f"{path}: its datasets have different lengths {sorted(lengths)}")
        return out
    import pandas as pd

    frame = pd.read_csv(path, **_csv_layout(path)) if fmt == "csv" else pd.read_parquet(path)
    return _units_row(frame)


def _csv_layout(path: Path) -> dict:
    """pandas' options for a CSV as labs write it, from its first lines: comment lines
    (``#``) above the header skipped, or the last of them the header where numbers follow
    (``numpy.savetxt(..., header=...)``); ``;`` or a tab between fields where the header has
    no comma, then a decimal comma where the numbers have one."""
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        head = list(itertools.islice(f, 64))
    skip = 0
    while skip < len(head) and head[skip].lstrip().startswith("#"):
        skip += 1
    header = head[skip] if skip < len(head) else ""
    options: dict = {"skiprows": skip} if skip else {}
    savetxt = bool(skip) and _is_number(re.split(r"[,;\t]", header)[0])
    if savetxt:                    # numpy.savetxt's: the header is the last comment line
        header = head[skip - 1].lstrip()[1:]
    sep = next((c for c in (";", "\t") if "," not in header and c in header), None)
    if sep:
        options["sep"] = sep
        if any(re.search(r"\d,\d", line) for line in head[skip + 1:]):
            options["decimal"] = ","
    if savetxt:
        names = [n.strip() for n in header.strip().split(sep or ",")]
        options |= {"header": None, "names": names}
    return options


def _units_row(frame) -> dict:
    """The columns of a table, a row of units under its header (the first row's fields
    words or empty, every later row numbers) moved into the names: ``u`` over ``V`` is
    ``u [V]``; an empty field is a column without a unit."""
    import pandas as pd

    plain = {name: frame[name].to_numpy() for name in frame.columns}
    names = [str(n) for n in frame.columns]
    first = list(frame.iloc[0]) if len(frame) > 1 else []
    words = [isinstance(v, str) and not _is_number(v) for v in first]
    if not any(words) or any(HEADER.match(n) for n in names) or \
            not all(w or pd.isna(v) for w, v in zip(words, first, strict=True)):
        return plain
    try:
        rest = [pd.to_numeric(frame[c].iloc[1:]).to_numpy() for c in frame.columns]
    except (TypeError, ValueError):
        return plain
    return {(f"{n} [{u.strip()}]" if w and u.strip() else n): v
            for n, u, w, v in zip(names, first, words, rest, strict=True)}


def _date_times(values) -> np.ndarray | None:
    """ISO 8601 date-times (``2026-12-22T05:00:00.001``, a time zone or none) as seconds
    since the first of them; None if they are not all such."""
    import pandas as pd

    try:
        stamps = pd.to_datetime(pd.Series(values), format="ISO8601", utc=True)
    except (TypeError, ValueError, OverflowError):
        return None
    return (stamps - stamps.iloc[0]).dt.total_seconds().to_numpy()


def _is_number(value) -> bool:
    try:
        float(value)
    except (TypeError, ValueError):
        return False
    return True


def _validate(log: Log, needed: list[str], units: dict[str, str]) -> None:
    path = log.path
    for name in needed:
        if name not in log.columns:
            raise LogError(f"{path}: no column '{name}'{suggest(name, log.columns)}; columns: "
                           f"{', '.join(log.columns)}")
        want, got = units.get(name), log.units.get(name)
        if want and got and want != got:
            raise LogError(f"{path}: column '{name}' is in {got}, the spec says {want}")
    t = log.t
    if len(t) < 2:
        raise LogError(f"{path}: {len(t)} row(s); a log needs at least two")
    for name in [log.time, *needed]:
        bad = ~np.isfinite(log.columns[name])
        if bad.any():
            row = int(np.argmax(bad))
            value = float(log.columns[name][row])
            what = "missing: empty, NaN or NA" if np.isnan(value) else f"value {value}"
            raise LogError(f"{path}: column '{name}' is not finite at row {row + 1} ({what})")
    steps = np.diff(t)
    if np.any(steps <= 0):
        row = int(np.argmax(steps <= 0)) + 1
        raise LogError(f"{path}: time is not strictly increasing at row {row + 1} "
                       f"({float(t[row - 1])!r} then {float(t[row])!r})")


def _uniform(t: np.ndarray, values: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """The log on a uniform grid of its own median rate (linear interpolation)."""
    grid = t[0] + np.arange(int(np.floor((t[-1] - t[0]) / step)) + 1) * step
    return grid, np.column_stack([np.interp(grid, t, values[:, j])
                                  for j in range(values.shape[1])])


def best_offset(t: np.ndarray, logged: np.ndarray, template: np.ndarray, h: float,
                step: float, hold: bool = False) -> tuple[float, float]:
    """t0 minimising sum_k |logged(t0 + k h) - template_k|^2 over every offset the log
    allows (FFT correlation on the log's uniform grid, then a parabola through the least
    and its neighbours); and the residual relative to the template's energy."""
    from scipy.signal import fftconvolve

    grid, L = _uniform(t, logged, step)
    span = (len(template) - 1) * h
    n = int(np.floor(span / step)) + 1
    fine_t = np.arange(n) * step
    if hold:           # the machine holds each sample: so does the template
        S = template[np.minimum(np.floor(fine_t / h + 1e-9).astype(int), len(template) - 1)]
    else:
        S = np.column_stack([np.interp(fine_t, np.arange(len(template)) * h, template[:, j])
                             for j in range(template.shape[1])])
    if len(L) < n:
        raise ValueError("the log is shorter than the trial")
    ssd = np.zeros(len(L) - n + 1)
    for j in range(L.shape[1]):
        corr = fftconvolve(L[:, j], S[::-1, j], mode="valid")
        sq = np.concatenate([[0.0], np.cumsum(L[:, j] ** 2)])
        ssd += (sq[n:] - sq[:-n]) - 2 * corr + np.sum(S[:, j] ** 2)
    k = int(np.argmin(ssd))
    shift = 0.0
    if 0 < k < len(ssd) - 1:
        a, b, c = ssd[k - 1], ssd[k], ssd[k + 1]
        denom = a - 2 * b + c
        if denom > 0:
            shift = 0.5 * (a - c) / denom
    energy = float(np.sum(S ** 2)) or 1.0
    return float(grid[0] + (k + shift) * step), float(np.sqrt(max(ssd[k], 0.0) / energy))


def _varies(values: np.ndarray | None) -> bool:
    return values is not None and float(np.ptp(values)) > 1e-12 * max(1.0, np.abs(values).max())


def ingest(log: Log, t: np.ndarray, outputs: list[str], inputs: list[str],
           units: dict[str, str] | None = None, sent: np.ndarray | None = None,
           previous: np.ndarray | None = None, align: str = "xcorr",
           trigger: str | None = None, predicted: np.ndarray | None = None,
           max_delay: float | None = None, hold: bool = False) -> Aligned:
    """The logged trial on the grid ``t`` (from 0 to T): ``sent`` is the input that was sent
    (N+1, nu), ``previous`` the previous trial's outputs on the grid, ``predicted`` the
    model's outputs for ``sent`` (for alignment; ``max_delay``: the longest transport delay
    looked for, default a tenth of the trial); ``hold``: the machine holds the input over
    each sample (else it interpolates linearly)."""
    units = units or {}
    _validate(log, outputs, units)
    lt = log.t
    h = float(t[1] - t[0])
    T = float(t[-1])
    step = float(np.median(np.diff(lt)))
    rate = 1.0 / step
    if step > COARSEST * h:
        raise LogError(f"{log.path}: sampled at {rate:.6g} Hz, {step / h:.3g} times more "
                       f"coarsely than the {1 / h:.6g} Hz grid: it cannot carry the trial "
                       f"(is its time in ms or µs? say so in its header, e.g. "
                       f"'{log.time} [ms]')")
    Y = np.column_stack([log.columns[c] for c in outputs])
    has_u = all(c in log.columns for c in inputs)
    if has_u:
        _validate(log, inputs, units)
    U = np.column_stack([log.columns[c] for c in inputs]) if has_u else None
    notes: list[str] = []
    t0, how = float(lt[0]), "none: t0 is the log's first time stamp"
    pairs: list = []
    if align == "trigger":
        t0, how = _trigger_time(log, trigger)
    elif align == "xcorr":
        pairs = [(what, logged, template) for what, logged, template in (
            ("the logged input against the sent input", U, sent),
            ("the outputs against the model's prediction", Y, predicted),
            ("the outputs against the previous trial's", Y, previous))
            if logged is not None and _varies(template)]
        if pairs:
            what, logged, template = pairs[0]
            if lt[-1] - lt[0] < T - 0.5 * step:
                raise LogError(f"{log.path}: too short: it spans {lt[-1] - lt[0]:.6g} s, the "
                               f"trial {T:.6g} s")
            t0, residual = best_offset(lt, logged, template, h, step,
                                       hold and template is sent)
            how = f"xcorr: {what}, offset {t0:.6g} s (relative residual {residual:.3g})"
            if residual > 0.2:
                notes.append(f"the alignment's residual is {residual:.3g}: check the log")
        else:
            how = ("none: nothing to align on (no logged input and no previous trial, or "
                   "both constant): t0 is the log's first time stamp")
    elif align != "none":
        raise LogError(f"--align {align}: choose xcorr, trigger or none")
    delay = 0.0
    if pairs and pairs[0][1] is U and _varies(predicted):
        # the clock from the input: what is left between the outputs and the model's
        # prediction is the machine's transport delay (a measurement lag), removed
        longest = 0.1 * T if max_delay is None else max_delay
        window = (lt >= t0 - 2 * step) & (lt <= t0 + T + longest + 2 * step)
        found, residual = best_offset(lt[window], Y[window], predicted, h, step)
        if -step <= found - t0 <= longest:
            delay = max(0.0, found - t0)
            how += f"; output delay {delay * 1e3:.4g} ms against the model's prediction"
        else:
            notes.append(f"the outputs' delay against the model ({(found - t0) * 1e3:.4g} ms) "
                         f"is outside [0, {longest * 1e3:.4g}] ms: not removed")
        t0 += delay
    if t0 < lt[0] - 0.5 * step or t0 + T > lt[-1] + 0.5 * step:
        raise LogError(f"{log.path}: does not cover the trial: the log spans "
                       f"[{lt[0]:.6g}, {lt[-1]:.6g}] s, the trial is [{t0:.6g}, {t0 + T:.6g}] s "
                       f"on its clock ({how})")
    targets = np.clip(t0 + t, lt[0], lt[-1])
    y, method = resample(lt, Y, targets, step, h)
    u = resample(lt, U, np.clip(t0 - delay + t, lt[0], lt[-1]), step, h)[0] \
        if U is not None else None
    return Aligned(y, u, t0 - delay, how, method, rate, len(lt), notes, delay)


def _trigger_time(log: Log, trigger: str | None) -> tuple[float, str]:
    """Where the trigger column first crosses half its range (linear between rows)."""
    lt = log.t
    if trigger not in log.columns:
        raise LogError(f"{log.path}: no trigger column '{trigger}'"
                       f"{suggest(str(trigger), log.columns)}; columns: "
                       f"{', '.join(log.columns)}")
    line = log.columns[trigger]
    if not _varies(line):
        raise LogError(f"{log.path}: the trigger column '{trigger}' never changes")
    level = 0.5 * (line.min() + line.max())
    above = line > level if line[0] <= level else line < level
    k = int(np.argmax(above))
    frac = (level - line[k - 1]) / (line[k] - line[k - 1]) if k > 0 else 0.0
    t0 = float(lt[k - 1] + frac * (lt[k] - lt[k - 1])) if k > 0 else float(lt[0])
    return t0, f"trigger: '{trigger}' crosses {level:.4g} at {t0:.6g} s"


def resample(lt, values, targets, step: float, h: float):
    """``values`` (rows at times lt) at ``targets``, anti-aliased where the log is fast."""
    if values is None:
        return None, ""
    if step < 0.5 * h and len(lt) > 16:
        from scipy.signal import butter, sosfiltfilt

        grid, uniform = _uniform(lt, values, step)
        cutoff = 0.8 * (0.5 / h) / (0.5 / step)           # of the log's Nyquist frequency
        sos = butter(4, cutoff, output="sos")
        pad = min(3 * 4 * 6, len(grid) - 1)
        smooth = sosfiltfilt(sos, uniform, axis=0, padlen=pad)
        out = np.column_stack([np.interp(targets, grid, smooth[:, j])
                               for j in range(values.shape[1])])
        return out, (f"anti-aliased decimation: {1 / step:.6g} Hz log, zero-phase Butterworth "
                     f"order 4 at {0.4 / h:.6g} Hz, then linear interpolation onto the grid")
    out = np.column_stack([np.interp(targets, lt, values[:, j]) for j in range(values.shape[1])])
    note = "" if step <= h else " (the log is sampled more coarsely than the grid)"
    return out, f"linear interpolation of a {1 / step:.6g} Hz log onto the grid{note}"

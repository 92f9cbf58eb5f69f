"""Logged trials as labs log them, onto the trial grid: read, validate, align, resample.

A log is a table with a time column (any name: ``--time COLUMN``, else the first of ``t``,
``time``, ``time_s``, ``timestamp``) and a column per output channel (and, often, the input
the rig applied). CSV, Parquet (pyarrow) and HDF5 (one 1-D dataset, or a (n, 1) or (1, n)
one, per column, at the root or in a group ``log``; or a frame of pandas' ``to_hdf``) are
read; a header ``y [rad]`` gives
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

**The trial's start** t0 on the log's clock comes only from evidence on that clock, never
from the outputs against a model (that shift would absorb the model's error and the plant's
own delay, and ILC would learn a time-shifted target). ``--align`` (or ``plant.log``):

* ``auto`` (default): the first evidence the log carries, in this order: a trigger column
  (declared), a start time (given, or a declared column), the logged input against the input
  sent (where that input varies), the log's first sample where the log is declared to start
  with the trial or spans exactly the trial. A log longer than the trial with none of these
  is ambiguous and refused, saying what to give.
* ``input``: the logged input matched against the input sent (least squares over every
  offset, by FFT correlation, refined to a fraction of a log sample).
* ``trigger``: the first sample where the trigger column is past half its range.
* ``start``: a start time given with the log (``--t0``, or the first value of a column).
* ``first``: the log's first sample.

**Delay.** A transport or actuator delay belongs to the plant: the error learned from is the
machine's error at t0 + t_k. With a model, the outputs' delay against the model's prediction
is estimated and reported (a diagnostic, and a hint for a law's lookahead), never removed.
Only a measurement lag the lab declares (``plant.log.lag``: of the sensor or logging chain,
not of the plant) is removed: the outputs are read at t0 + lag + t_k, and the record says so.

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

    def content(self, names: list[str]) -> dict:
        """What identifies the trial's samples whatever the file's format or column order:
        the row count and, for the time (in seconds) and each named column the log has, its
        first, last, mean and spread (compared by :func:`same_samples`)."""
        stats = {}
        for key, name in [("time", self.time), *((n, n) for n in names)]:
            if name in self.columns:
                v = np.asarray(self.columns[name], float)
                with np.errstate(all="ignore"):
                    stats[key] = [float(v[0]), float(v[-1]), float(np.mean(v)),
                                  float(np.std(v))]
        return {"rows": len(self.t), "columns": stats}


def same_samples(a: dict | None, b: dict | None, rtol: float = 1e-7) -> bool:
    """Whether two logs' :meth:`Log.content` say they hold the same samples (to ``rtol`` of
    each column's scale: a CSV of eight or more digits against the Parquet it came from)."""
    if not a or not b or a["rows"] != b["rows"] or set(a["columns"]) != set(b["columns"]):
        return False
    for name, x in a["columns"].items():
        y = b["columns"][name]
        scale = max(abs(x[0]), abs(x[1]), abs(x[2]), x[3], 1e-300)
        if any(not abs(p - q) <= rtol * scale for p, q in zip(x, y, strict=True)):
            return False
    return True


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
    delay: float = 0.0                # the outputs' delay against the model, estimated [s]
    lag: float = 0.0                  # the declared measurement lag, removed [s]

    def describe(self) -> dict:
        return {"t0": self.t0, "delay_estimate": self.delay, "lag": self.lag,
                "alignment": self.alignment,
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
        _refuse_complex(path, key, values)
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


def _refuse_complex(path, key: str, values) -> None:
    """A complex-valued column (a complex dtype, or complex numbers among objects) is a bad
    log naming it and its first row with an imaginary part (numpy would keep the real part,
    with a ComplexWarning)."""
    array = np.asarray(values)
    row = None
    if array.dtype.kind == "c":
        rows = np.flatnonzero(array.imag != 0)
        row = int(rows[0]) if rows.size else 0
    elif array.dtype.kind == "O":
        row = next((i for i, v in enumerate(array)
                    if isinstance(v, complex | np.complexfloating)), None)
    if row is not None:
        raise LogError(f"{path}: column '{key}' is complex-valued (row {row + 1}: "
                       f"{complex(array[row])}); a log's columns are real numbers (log the "
                       f"measured signal itself, or its parts as columns of their own)")


def _read(path: Path, fmt: str) -> dict:
    if fmt == "hdf5":
        import h5py

        with h5py.File(path, "r") as f:
            stores = [name for name in ("log", *f) if name in f
                      and isinstance(f[name], h5py.Group) and "pandas_type" in f[name].attrs]
            if stores:                 # pandas' to_hdf (PyTables' layout): pandas reads it
                return _pandas_store(path, stores[0])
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

    layout = _csv_layout(path) if fmt == "csv" else {}
    frame = pd.read_csv(path, **layout) if fmt == "csv" else pd.read_parquet(path)
    return _units_row(frame, layout.get("decimal", "."))


def _pandas_store(path: Path, key: str) -> dict:
    """A frame written by pandas' ``to_hdf`` (``fixed`` or ``table`` format), read by pandas
    (which needs PyTables), its columns as a log's."""
    import pandas as pd

    try:
        frame = pd.read_hdf(path, key)
    except ImportError:
        raise LogError(f"{path}: a pandas HDFStore (written by DataFrame.to_hdf, key "
                       f"'{key}'); reading it needs PyTables: pip install tables") from None
    if not isinstance(frame, pd.DataFrame):
        raise LogError(f"{path}: the pandas store '{key}' is not a table of columns")
    if frame.index.name and frame.index.name not in frame.columns:
        frame = frame.reset_index()           # a time index is the time column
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


def _units_row(frame, decimal: str = ".") -> dict:
    """The columns of a table, a row of units under its header (the first row's fields
    words or empty, every later row numbers) moved into the names: ``u`` over ``V`` is
    ``u [V]``; an empty field is a column without a unit. ``decimal``: the numbers' decimal
    mark (pandas leaves a column that held the units row as text, a decimal comma in it)."""
    import pandas as pd

    plain = {name: frame[name].to_numpy() for name in frame.columns}
    names = [str(n) for n in frame.columns]
    first = list(frame.iloc[0]) if len(frame) > 1 else []
    words = [isinstance(v, str) and not _is_number(v) for v in first]
    if not any(words) or any(HEADER.match(n) for n in names) or \
            not all(w or pd.isna(v) for w, v in zip(words, first, strict=True)):
        return plain
    def numbers(column):
        values = frame[column].iloc[1:]
        if decimal != "." and not pd.api.types.is_numeric_dtype(values):
            values = values.str.replace(decimal, ".", regex=False)
        return pd.to_numeric(values).to_numpy()

    try:
        rest = [numbers(c) for c in frame.columns]
    except (TypeError, ValueError, AttributeError):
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
    allows (FFT correlation on the log's uniform grid; for a smooth template, the vertex of a
    parabola through the least and its neighbours); and the residual relative to the
    template's energy."""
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
    # a held input's steps show only at log samples: its start is the first sample that shows
    # it (to within a log sample, as a trigger's); a smooth one's misfit is a parabola near
    # its least, whose vertex is the offset to a fraction of a sample
    if not hold and 0 < k < len(ssd) - 1:
        a, b, c = ssd[k - 1], ssd[k], ssd[k + 1]
        if a - 2 * b + c > 0:
            shift = 0.5 * (a - c) / (a - 2 * b + c)
    energy = float(np.sum(S ** 2)) or 1.0
    return float(grid[0] + (k + shift) * step), float(np.sqrt(max(ssd[k], 0.0) / energy))


def _varies(values: np.ndarray | None) -> bool:
    return values is not None and float(np.ptp(values)) > 1e-12 * max(1.0, np.abs(values).max())


ALIGNS = ("auto", "input", "trigger", "start", "first")
ALIASES = {"xcorr": "input", "none": "first"}     # the names of earlier versions


@dataclass(frozen=True)
class Clock:
    """What the lab says about a log's clock: how to find the trial's start (``align``, a
    ``trigger`` column, a ``start`` time or ``start_column``, ``starts_with_trial``) and a
    measurement ``lag`` to remove [s] (see the module's text)."""

    align: str = "auto"
    trigger: str | None = None
    start: float | None = None
    start_column: str | None = None
    starts_with_trial: bool = False
    lag: float = 0.0

    @classmethod
    def of(cls, settings=None, align: str | None = None, trigger: str | None = None,
           start: float | None = None) -> Clock:
        """The spec's ``plant.log`` settings with a command's options over them."""
        align = ALIASES.get(align, align) if align else "auto"
        if align not in ALIGNS:
            raise LogError(f"--align {align}: choose {', '.join(ALIGNS)}")
        declared = {name: getattr(settings, name, None) for name in
                    ("trigger", "start", "starts_with_trial", "lag")}
        return cls(align, trigger or declared["trigger"], start, declared["start"],
                   bool(declared["starts_with_trial"]), float(declared["lag"] or 0.0))


MISMATCH = 0.05     # the logged input this far from the input sent (relative RMS): refused
STALE_FLOOR = 1e-3  # ... or closer to the previous trial's by half, once this far from it


def ingest(log: Log, t: np.ndarray, outputs: list[str], inputs: list[str],
           units: dict[str, str] | None = None, sent: np.ndarray | None = None,
           clock: Clock | None = None, predicted: np.ndarray | None = None,
           max_delay: float | None = None, hold: bool = False, rest=None,
           previous: list | None = None, force: bool = False) -> Aligned:
    """The logged trial on the grid ``t`` (from 0 to T) at the trial's start on the log's
    clock: ``sent`` is the input that was sent (N+1, nu), ``clock`` what the lab says of the
    log's clock, ``predicted`` the model's outputs for ``sent`` (for the delay diagnostic;
    ``max_delay``: the longest delay looked for, default a tenth of the trial); ``hold``:
    the machine holds the input over each sample (else it interpolates linearly);
    ``rest``: the input before the trial (default 0). A logged input that does not match
    the input sent at the trial's start (:data:`MISMATCH`; ``previous``: (name, input) of
    inputs sent before, the one the log holds named) is refused unless ``force``."""
    units, clock = units or {}, clock or Clock()
    _validate(log, outputs, units)
    lt = log.t
    h = float(t[1] - t[0])
    T = float(t[-1])
    step = float(np.median(np.diff(lt)))
    rate = 1.0 / step
    if step > COARSEST * h * (1 + 1e-2):            # a quarter of the grid's rate passes
        raise LogError(f"{log.path}: sampled at {rate:.6g} Hz, {step / h:.3g} times more "
                       f"coarsely than the {1 / h:.6g} Hz grid: it cannot carry the trial "
                       f"(is its time in ms or µs? say so in its header, e.g. "
                       f"'{log.time} [ms]')")
    Y = np.column_stack([log.columns[c] for c in outputs])
    has_u = all(c in log.columns for c in inputs)
    if has_u:
        _validate(log, inputs, units)
    U = np.column_stack([log.columns[c] for c in inputs]) if has_u else None
    rest = np.zeros(len(inputs)) if rest is None else np.broadcast_to(
        np.asarray(rest, float), (len(inputs),))
    notes: list[str] = []
    t0, how = _start(log, T, h, step, U, sent, clock, hold, rest)
    if U is not None and sent is not None and float(np.max(np.abs(sent), initial=0.0)) > 0:
        _check_input(log, U, sent, t0, T, h, step, hold, previous, force, notes)
    delay = _delay(lt, Y, predicted, t0 + clock.lag, T, h, step, max_delay, notes)
    if delay is not None:
        lookahead = int(np.ceil(delay / h - 1e-9))
        how += (f"; the outputs lag the model's prediction by {delay * 1e3:.4g} ms (the "
                f"machine's delay and how its dynamics differ from the model's: kept in the "
                f"error, not removed"
                + (f"; a lookahead of {lookahead} sample{'s' * (lookahead > 1)} covers it)"
                   if lookahead else ")"))
    if clock.lag:
        how += f"; a declared measurement lag of {clock.lag * 1e3:.4g} ms removed"
    read_at = t0 + clock.lag
    if t0 < lt[0] - 0.5 * step or read_at + T > lt[-1] + 0.5 * step:
        raise LogError(f"{log.path}: does not cover the trial: the log spans "
                       f"[{stamp(lt[0])}, {stamp(lt[-1])}] s, the trial is [{stamp(t0)}, "
                       f"{stamp(read_at + T)}] s on its clock ({how})")
    y, method = resample(lt, Y, np.clip(read_at + t, lt[0], lt[-1]), step, h)
    u = resample(lt, U, np.clip(t0 + t, lt[0], lt[-1]), step, h)[0] \
        if U is not None else None
    return Aligned(y, u, t0, how, method, rate, len(lt), notes,
                   0.0 if delay is None else delay, clock.lag)


def stamp(t: float) -> str:
    """A time on a log's clock, to the microsecond (a clock may count from 1970)."""
    return f"{t:.6f}".rstrip("0").rstrip(".")


def input_residual(lt, U, template, t0: float, h: float, step: float, hold: bool) -> float:
    """The logged input against ``template`` (the input sent, on the grid) from t0 on the
    log's own samples: the relative RMS of their difference over the trial."""
    n = int(np.floor((len(template) - 1) * h / step + 1e-9)) + 1
    fine = np.arange(n) * step
    if hold:
        S = template[np.minimum(np.floor(fine / h + 1e-9).astype(int), len(template) - 1)]
    else:
        S = np.column_stack([np.interp(fine, np.arange(len(template)) * h, template[:, j])
                             for j in range(template.shape[1])])
    L = np.column_stack([np.interp(t0 + fine, lt, U[:, j]) for j in range(U.shape[1])])
    energy = float(np.sum(S ** 2)) or 1.0
    return float(np.sqrt(np.sum((L - S) ** 2) / energy))


def _check_input(log: Log, U, sent, t0, T, h, step, hold, previous, force, notes) -> None:
    """Refuse (LogError) a logged input that is not the input sent, from t0: the rig did
    not play it (an earlier trial's input again, named where one of ``previous`` fits it
    twice as well), or the log holds another signal (an actuator's delayed one). Noted
    instead with ``force``."""
    lt = log.t
    if lt[-1] - lt[0] < T - 0.5 * step:
        return                                    # the coverage check says what is wrong
    residual = input_residual(lt, U, sent, t0, h, step, hold)
    fits = []                              # (residual, name) of the inputs sent before
    if previous and lt[-1] - lt[0] >= T and residual > STALE_FLOOR:
        fits = sorted((best_offset(lt, U, u, h, step, hold)[1], name)
                      for name, u in previous)
    if fits and fits[0][0] <= 0.5 * residual:
        why = (f"the logged input is {fits[0][1]}'s input (relative residual "
               f"{fits[0][0]:.3g}) rather than the one sent ({residual:.3g})")
    elif residual > MISMATCH:
        why = (f"the logged input is not the input sent (relative residual {residual:.3g} "
               f"from t0 = {stamp(t0)} s, more than {MISMATCH:g})")
    else:
        return
    if not force:
        raise LogError(f"{log.path}: {why}: the rig did not play the input it was sent, or "
                       f"its log holds another signal (log the input as commanded, not an "
                       f"actuator's delayed signal); play the input sent and record that log "
                       f"(or --force)")
    notes.append(f"{why}: recorded with --force")


def _evidence(log: Log, T: float, h: float, step: float, U, sent, clock: Clock,
              rest) -> str:
    """The alignment ``auto`` takes: the first evidence of the trial's start the clock's
    settings name or the log carries; ``span`` for a log that spans exactly the trial;
    LogError for a start that nothing decides."""
    span = float(log.t[-1] - log.t[0])
    if clock.trigger:
        return "trigger"
    if clock.start is not None or clock.start_column:
        return "start"
    if U is not None and _varies(sent):
        return "input"
    if U is not None and sent is not None and np.any(np.abs(sent[0] - rest) > 1e-12):
        return "edge"                      # a constant input: its step from rest starts it
    if clock.starts_with_trial:
        return "first"
    if abs(span - T) <= step + 0.5 * h:
        return "span"
    why = "the input sent is its rest value throughout" if U is not None else "it logs no input"
    raise LogError(
        f"{log.path}: the trial's start is ambiguous: the log spans {span:.6g} s, "
        f"the trial {T:.6g} s, and nothing on its clock says where the trial starts "
        f"({why}). "
        f"Give one: log the input sent beside the outputs, a trigger column "
        f"(--trigger COLUMN, or plant.log.trigger), the start time (--t0 SECONDS, "
        f"or plant.log.start: COLUMN), or say that the log starts with the trial "
        f"(--align first, or plant.log.starts_with_trial: true)")


def _start(log: Log, T: float, h: float, step: float, U, sent, clock: Clock,
           hold: bool, rest) -> tuple[float, str]:
    """(t0, how it was found): the trial's start on the log's clock, from the evidence
    ``clock`` names or the log carries (the module's text)."""
    lt, span = log.t, float(log.t[-1] - log.t[0])
    mode = clock.align if clock.align != "auto" else \
        _evidence(log, T, h, step, U, sent, clock, rest)
    if mode == "span":
        return float(lt[0]), (f"the log spans the trial ({span:.6g} s): t0 is its first "
                              f"time stamp")
    if mode == "trigger":
        return _trigger_time(log, clock.trigger)
    if mode == "edge":
        j = int(np.argmax(np.abs(sent[0] - rest)))
        level = 0.5 * (rest[j] + sent[0, j])
        past = U[:, j] > level if sent[0, j] > rest[j] else U[:, j] < level
        if not past.any():
            raise LogError(f"{log.path}: the logged input never leaves its rest "
                           f"{rest[j]:g} for the {sent[0, j]:g} sent")
        t0 = float(lt[int(np.argmax(past))])
        return t0, (f"input: the logged input's step from rest {rest[j]:g} to "
                    f"{sent[0, j]:g}, at {stamp(t0)} s")
    if mode == "start":
        if clock.start is not None:
            return float(clock.start), f"start: given, {stamp(clock.start)} s"
        column = clock.start_column
        if column not in log.columns:
            raise LogError(f"{log.path}: no start column '{column}'"
                           f"{suggest(str(column), log.columns)}; columns: "
                           f"{', '.join(log.columns)}")
        values = log.columns[column][np.isfinite(log.columns[column])]
        if not len(values):
            raise LogError(f"{log.path}: the start column '{column}' holds no number")
        return float(values[0]), f"start: column '{column}', {stamp(values[0])} s"
    if mode == "first":
        return float(lt[0]), "first: t0 is the log's first time stamp"
    if U is None:
        raise LogError(f"{log.path}: --align input needs the input logged beside the "
                       f"outputs (columns: {', '.join(log.columns)})")
    if not _varies(sent):
        raise LogError(f"{log.path}: --align input: the input sent does not vary, so the "
                       f"logged input cannot say where the trial starts; give a trigger "
                       f"column or the start time")
    if span < T - 0.5 * step:
        raise LogError(f"{log.path}: too short: it spans {span:.6g} s, the trial {T:.6g} s")
    t0, residual = best_offset(lt, U, sent, h, step, hold)
    if hold:
        t0 = held_start(lt, U, sent, t0, h, step, rest)
    return t0, (f"input: the logged input against the sent input, offset {stamp(t0)} s "
                f"(relative residual {residual:.3g})")


def held_start(lt, U, sent, near: float, h: float, step: float, rest) -> float:
    """The start of a held input to a fraction of a log sample, near ``near``: each log
    sample shows the value held at its time, u[floor((tau - t0) / h)] (the rest value
    before t0), so the misfit over the log's own samples changes wherever a sample of the
    log and a step of the input swap order; where the two clocks' rates do not divide each
    other those swaps fall at many fractions of a sample. The latest start of the least
    misfit (the first sample that shows a step, as a trigger's)."""
    T = (len(sent) - 1) * h
    keep = (lt >= near - 2 * step - h) & (lt <= near + 2 * step + T)
    tau, logged = lt[keep], U[keep]
    best, found = np.inf, near
    for t0 in near + np.linspace(-1.5, 1.5, 61) * step:
        k = np.floor((tau - t0) / h + 1e-9).astype(int)
        held = np.where((k < 0)[:, None], rest, sent[np.clip(k, 0, len(sent) - 1)])
        inside = (tau >= t0 - h) & (tau <= t0 + T)
        misfit = float(np.sum((logged[inside] - held[inside]) ** 2))
        if misfit <= best * (1 + 1e-9) + 1e-300:
            best, found = min(best, misfit), t0
    return float(found)


def _delay(lt, Y, predicted, t0: float, T: float, h: float, step: float,
           max_delay: float | None, notes: list[str]) -> float | None:
    """The outputs' delay against the model's prediction from t0 (a diagnostic), or None
    where there is no prediction to compare with or the log does not reach far enough."""
    if not _varies(predicted):
        return None
    longest = 0.1 * T if max_delay is None else max_delay
    window = (lt >= t0 - 2 * step) & (lt <= t0 + T + longest + 2 * step)
    if lt[window][-1] - lt[window][0] < T:
        return None
    found, _ = best_offset(lt[window], Y[window], predicted, h, step)
    if -step <= found - t0 <= longest:
        return max(0.0, found - t0)
    notes.append(f"the outputs' delay against the model ({(found - t0) * 1e3:.4g} ms) is "
                 f"outside [0, {longest * 1e3:.4g}] ms")
    return None


def _trigger_time(log: Log, trigger: str | None) -> tuple[float, str]:
    """The first sample where the trigger column is past half its range: the first sample
    at which the trial is seen running (a digital line's edge lies before it, within a
    sample)."""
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
    t0 = float(lt[int(np.argmax(above))])
    return t0, f"trigger: '{trigger}' past {level:.4g} from {stamp(t0)} s"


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

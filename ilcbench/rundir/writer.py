"""The run directory: atomic small files, a streamed metrics table and an HDF5 file written
iteration by iteration, all by one observer of the loop (:class:`RunWriter`).

``trials.h5`` is written in SWMR mode (HDF5's single-writer/multiple-reader), which keeps the
file consistent on disk after every flush: a run killed with ``kill -9`` leaves a file that
holds every iteration flushed before the kill (readers here repair its "open for writing"
flags, see :func:`read_trials`). Small files are written to a temporary file and renamed,
so they are either the old or the new version, never half. ``metrics.csv`` is appended and
flushed one row per iteration; a reader drops a torn last line. A command plant's trials
keep their inputs, logs and ``machine.jsonl`` in the directory the writer attaches to the
experiment (:mod:`ilcbench.machine.command`).

While a run goes on it holds an exclusive lock on ``.lock`` in its directory; a directory
whose ``meta.json`` says ``running`` but whose lock is free belongs to a process that is gone:
its status reads as ``killed``.
"""

from __future__ import annotations

import datetime as dt
import errno
import fcntl
import hashlib
import json
import os
import time
import zlib
from array import array
from pathlib import Path

import numpy as np

from ..errors import EnvironmentFailure, UsageError
from ..memo import Memo
from ..simulation.loop import Observer
from . import layout
from .layout import LOCK, SCHEMA_VERSION, TRAJECTORIES

# --- small files ----------------------------------------------------------------------------


def write_atomic(path: Path, text: str, durable: bool = True) -> None:
    """Write ``text`` to a temporary file beside ``path`` and rename it over ``path``: the
    file is the old or the new version, never half. ``durable`` also fsyncs it first (so it
    survives a power cut too); progress updates, replaced within a second, skip that."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{time.monotonic_ns()}.tmp")
    try:
        # mode 0o666 minus the umask, as any new file; results are meant to be shared
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            if durable:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and exc.filename is None:   # say which file it was
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise


def write_json(path: Path, data: dict, durable: bool = True) -> None:
    """Strict JSON: a non-finite number is written as null, never as NaN or Infinity."""
    write_atomic(path, json.dumps(_finite(data), indent=2, default=_jsonable,
                                  allow_nan=False) + "\n", durable)


def json_line(data: dict) -> str:
    """One line of a JSON-lines file, strict as :func:`write_json`'s JSON."""
    return json.dumps(_finite(data), default=_jsonable, allow_nan=False) + "\n"


def _finite(obj):
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    return obj


def _jsonable(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def csv_line(values) -> str:
    """One CSV line; floats as repr (they read back exactly)."""
    return ",".join("" if v is None else repr(v) if isinstance(v, float) else str(v)
                    for v in values) + "\n"


def spec_hash(spec_yaml: str) -> str:
    return hashlib.sha256(spec_yaml.encode()).hexdigest()[:8]


# --- directories ----------------------------------------------------------------------------


def _os_failure(where, exc: OSError):
    """A full disk is the machine's failure (exit 1); a path that cannot hold results (a
    file, a read-only filesystem, no permission) is the user's (exit 2)."""
    if exc.errno == errno.ENOSPC:
        return EnvironmentFailure(f"cannot write results to '{where}': no space left on "
                                  f"device")
    return UsageError(f"cannot write results to '{where}': {exc.strerror or exc}")


def new_directory(base: Path, name: str) -> Path:
    """Claim ``base/name`` (or ``name-2``, ``-3``, ...) atomically with mkdir: two processes
    never get the same one."""
    base.mkdir(parents=True, exist_ok=True)
    for n in range(1, 10_000):
        path = base / (name if n == 1 else f"{name}-{n}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
    raise UsageError(f"{base}: no free directory name for {name}")


def make_run_dir(out: str | Path | None, spec_name: str, spec_yaml: str,
                 root: str | Path = "results") -> Path:
    """``--out`` as given (must not exist or be empty), else a new timestamped directory."""
    where = out if out is not None else root
    try:
        if out is not None:
            path = Path(out)
            if path.exists() or path.is_symlink():
                if not path.is_dir():
                    raise UsageError(f"--out {path}: exists and is not a directory")
                if any(path.iterdir()):
                    raise UsageError(f"--out {path}: directory exists and is not empty; "
                                     f"choose a new one (results are never overwritten)")
            path.mkdir(parents=True, exist_ok=True)
        else:
            stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
            path = new_directory(Path(root) / spec_name, f"{stamp}-{spec_hash(spec_yaml)}")
        (path / layout.PLOTS).mkdir(exist_ok=True)
        return path
    except UsageError:
        raise
    except OSError as exc:
        raise _os_failure(where, exc) from None


def campaign_directory(out: Path | None, name: str, kind: str, resume: Path | None = None,
                       root: Path | str = "results") -> Path:
    """Where a campaign goes: ``resume`` itself; ``out`` as given (it must not exist or be
    empty); else a new ``root/<name>/<kind>-<UTC time>`` claimed atomically."""
    import datetime as dt

    if resume is not None:
        return Path(resume)
    try:
        if out is None:
            stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
            return new_directory(Path(root) / name, f"{kind}-{stamp}")
        out = Path(out)
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            hint = (f"record into it with `ilcbench session record {out} LOG`"
                    if kind == "session" else f"use --resume {out} to finish an "
                    f"interrupted {kind}")
            raise UsageError(f"--out {out}: exists and is not an empty directory; {hint}")
        out.mkdir(parents=True, exist_ok=True)
        return out
    except OSError as exc:
        raise _os_failure(out or root, exc) from None


class DirectoryLock:
    """An exclusive ``flock`` on a directory's ``.lock`` while the block runs: a campaign or
    a session command refuses a directory another process is working in (exit 2, ``what``
    says how to go on) instead of interleaving its files."""

    def __init__(self, directory: Path, what: str):
        self.path, self.what = Path(directory) / LOCK, what

    def __enter__(self):
        self.fh = open(self.path, "w")
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.fh.close()
            raise UsageError(f"{self.path.parent}: {self.what}") from None
        return self

    def __exit__(self, *exc):
        self.fh.close()


def copy_atomic(src: Path, dst: Path) -> None:
    """Copy a file beside its destination and rename it into place (never half a file)."""
    import shutil

    dst = Path(dst)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    try:
        shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _os_failure(dst.parent, exc) from None


# --- the writer -----------------------------------------------------------------------------


class RunWriter(Observer):
    """Streams a run into its directory; ``finish`` always writes the final files."""

    def __init__(self, run_dir: Path, meta: dict, spec_text: str, condition=None,
                 header: str = ""):
        self.dir = Path(run_dir)
        self.condition = condition
        self.header = header          # comment lines above the resolved spec in spec.yaml
        self.meta = meta
        self.spec_text = spec_text
        self.trials = None
        self.metrics = None
        self.probes = None          # probes.csv and probes.h5, opened at the first probe
        self.probe_count = 0
        self.exp = None
        self.lock = None
        self.last_progress = 0.0
        self.count = 0
        self.begun = None      # begin's outcome: True, or the exception it raised

    def begin(self, exp):
        """The run directory a run from its first moment: the lock, spec.yaml, meta.json
        (status ``running``), summary.json, the header of metrics.csv and trials.h5 (no
        iteration yet), written before the convergence condition is computed (which may take
        long), so that a run interrupted or killed there is a run every reader reads. An
        exception here is raised again by :meth:`start` (the loop's failure)."""
        if self.begun is None:
            try:
                self._begin(exp)
                self.begun = True
            except Exception as exc:
                self.begun = exc
                raise

    def start(self, exp):
        if self.begun is None:
            self.begin(exp)
        elif self.begun is not True:
            raise self.begun

    def _begin(self, exp):
        from ..simulation.metrics import judged_column, summarize
        from .reader import channel_info

        self.lock = open(self.dir / LOCK, "w")
        fcntl.flock(self.lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        write_atomic(self.dir / layout.SPEC, self.header + self.spec_text)
        self.meta.update(status="running", start=_now(), pid=os.getpid(),
                         host=os.uname().nodename, iterations_completed=0,
                         channels=channel_info(exp), warnings=exp.warnings)
        on = exp.spec.metrics.monotone_on
        self.judged = judged_column(on)
        self.summarize = lambda errors: summarize(
            np.array(errors[0]), "running", self.condition,
            exp.spec.metrics.monotone_tolerance, exp.spec.stop.tolerance,
            np.array(errors[1]), on)
        # (max_error, the judged measure) per iteration: 16 bytes an iteration
        self.errors = (array("d"), array("d"))
        self.last_progress = time.perf_counter()   # a short run writes progress only at its end
        write_json(self.dir / layout.SUMMARY, self.summarize(self.errors), durable=False)
        write_json(self.dir / layout.META, self.meta, durable=False)
        self.exp = exp
        if exp.machine is not None:      # a program's trials keep their files here
            exp.machine.keep_records(exp, self.dir)
        self.trials = self._trial_writer(exp, self.dir / layout.TRIALS)
        from ..simulation.metrics import metric_names

        self.metrics = open(self.dir / layout.METRICS, "w", encoding="utf-8")
        self.metrics.write(",".join(metric_names(exp.channels, exp.tracked)) + "\n")
        self.metrics.flush()

    def iteration(self, record):
        self.trials.offer(record.i, record.arrays, f"iteration {record.i}")
        self.metrics.write(csv_line(record.row.values()))
        self.metrics.flush()
        self.count += 1
        self.errors[0].append(record.row["max_error"])
        self.errors[1].append(record.row[self.judged])
        self._progress()

    def block(self, block):
        """A compiled block: its stored trajectories, then its metrics rows in one write
        (each line as ``csv_line`` writes it: the iteration, then floats as repr). If a
        trajectory cannot be stored (a full disk), the rows before its iteration are
        written, as the per-iteration path would have, and the error says how many
        (``completed_rows``)."""
        i = block.first
        try:
            for i, arrays in block.offers():
                self.trials.offer(i, arrays, f"iteration {i}")
        except BaseException as exc:
            exc.completed_rows = i - block.first
            self._rows(block.rows[:exc.completed_rows], block.names)
            raise
        self._rows(block.rows, block.names)

    def _rows(self, rows, names):
        if not len(rows):
            return
        self.metrics.write("".join(
            f"{int(r[0])},{','.join(map(repr, r[1:]))}\n" for r in rows.tolist()))
        self.metrics.flush()
        self.count += len(rows)
        judged = rows[:, names.index(self.judged)]
        self.errors[0].frombytes(np.ascontiguousarray(rows[:, 1]).tobytes())
        self.errors[1].frombytes(np.ascontiguousarray(judged).tobytes())
        self._progress()

    def _progress(self):
        self.meta["iterations_completed"] = self.count
        now = time.perf_counter()
        if now - self.last_progress > 0.5:     # progress on disk at most twice a second
            write_json(self.dir / layout.SUMMARY, self.summarize(self.errors), durable=False)
            write_json(self.dir / layout.META, self.meta, durable=False)
            self.last_progress = now

    def _trial_writer(self, exp, path):
        plant = exp.plant
        return TrialWriter(
            path, exp.t, exp.yd,
            {"u": plant.nu, "u_fb": plant.nu, "y": plant.ny, "e": plant.ny, "x": plant.nx},
            {"spec": self.spec_text, "output_channels": list(plant.output_names),
             "input_channels": list(plant.input_names),
             "state_channels": list(plant.state_names),
             "tracked_channels": [plant.output_names[j] for j in exp.tracked],
             "units": json.dumps(plant.units), "h": exp.engine.h},
            units=plant.units, storage=exp.spec.storage)

    def probe(self, record):
        """A law's extra experiment: its metrics in probes.csv, its trajectories in
        probes.h5 (the layout of trials.h5, the same storage choice)."""
        if self.probes is None:
            from ..simulation.metrics import metric_names

            exp = self.exp
            self.probes = open(self.dir / layout.PROBES_CSV, "w", encoding="utf-8")
            names = metric_names(exp.channels, exp.tracked)
            self.probes.write(",".join([names[0], "probe", *names[1:]]) + "\n")
            self.probe_trials = self._trial_writer(exp, self.dir / layout.PROBES_H5)
        self.probe_count += 1
        self.probe_trials.offer(self.probe_count - 1, record.arrays,
                                f"probe {record.row['probe']} of iteration {record.i}")
        self.probes.write(csv_line(record.row.values()))
        self.probes.flush()

    def finish(self, result):
        """Close the data files and write summary.json and meta.json, whatever happened;
        the first failure is re-raised after every file was tried."""
        errors = []
        for close in (self._close_trials, self._close_metrics, self._close_probes,
                      self._close_records):
            try:
                close()
            except Exception as exc:
                errors.append(exc)
        result.path = self.dir
        self.meta.update(status=result.status, end=_now(), message=result.message,
                         iterations_completed=self.count, timings=result.timings,
                         condition=None if result.condition is None else
                         result.condition.brief())
        for name, data in ((layout.SUMMARY, result.summary), (layout.META, self.meta)):
            try:
                write_json(self.dir / name, data)
            except Exception as exc:
                errors.append(exc)
        self.release()
        if errors:
            raise errors[0]

    def update_meta(self, **changes) -> None:
        self.meta.update(changes)
        write_json(self.dir / layout.META, self.meta)

    def release(self):
        if self.lock is not None:
            try:
                os.unlink(self.dir / LOCK)
            except OSError:
                pass
            self.lock.close()
            self.lock = None

    def _close_trials(self):
        if self.trials is not None:
            self.trials.close()

    def _close_metrics(self):
        if self.metrics is not None:
            self.metrics.close()
            self.metrics = None

    def _close_records(self):
        if self.exp is not None and self.exp.machine is not None:
            self.exp.machine.keep_records(self.exp, None)

    def _close_probes(self):
        if self.probes is not None:
            self.probes.close()
            self.probes = None
            self.probe_trials.close()


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


MARGIN = 64 * 1024     # kept free for the final small files (meta.json, summary.json)
CHUNK_OVERHEAD = 16 * 1024   # HDF5's index and attribute updates of one iteration, at most


class DiskFull(OSError):
    """Not enough free space for the next iteration: raised before writing it, so that
    every completed iteration stays intact (HDF5 must never meet ENOSPC mid-write)."""

    def __init__(self, path: Path, need: int, free: int, what: str):
        super().__init__(errno.ENOSPC, f"no space left on device while writing {path} "
                         f"({what} needs about {_size(need)}, {_size(free)} free)", str(path))


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000


def free_bytes(path: Path) -> int:
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def bytes_per_iteration(exp) -> int:
    """An upper bound on what one iteration adds on disk (uncompressed trajectories)."""
    plant = exp.plant
    return (exp.engine.N + 1) * (2 * plant.nu + 2 * plant.ny + plant.nx) * 8 + 4096


def check_space(run_dir: Path, exp) -> list[str]:
    """Before a run starts: refuse it if not even its small files fit; warn if the whole run
    may not (each iteration is checked again, exactly, before it is written)."""
    free = free_bytes(run_dir)
    if free < 2 * MARGIN:
        raise EnvironmentFailure(f"no space left on device at {run_dir}: {_size(free)} free, "
                                 f"a run needs at least {_size(2 * MARGIN)} besides its data")
    total = 2 * MARGIN + bytes_per_iteration(exp) * (exp.spec.iterations + 1)
    if free < total:
        return [f"{run_dir}: the run may need up to {_size(total)} (before compression), "
                f"{_size(free)} free; if the disk fills, it stops with status 'failed' and "
                f"keeps every completed iteration"]
    return []


_IMAGES = Memo(4)            # new trials.h5 files by content (see TrialWriter._image)
IMAGE_CACHE_BYTES = 4_000_000        # larger grids build their file each time (cheap beside)


def _attach(ds, *scales) -> None:
    for axis, scale in enumerate(scales):
        ds.dims[axis].attach_scale(scale)


class TrialWriter:
    """/time, /reference and /iterations/{u,u_fb,y,e,x}, one chunk per iteration, with
    dimension scales on every axis (:data:`~ilcbench.rundir.layout.CHANNELS`).

    The file is created whole under a temporary name and renamed into place, so it is never
    seen half made. Each iteration's chunks are encoded here (raw doubles, or byte shuffle +
    zlib, exactly the dataset's own ``shuffle`` + ``gzip`` filters, so every reader decodes
    them) and written as they are (``write_direct_chunk``): their size is known *before* the
    write, and an iteration that does not fit is refused with :class:`DiskFull` instead of
    HDF5 meeting a full disk mid-write (which crashes the process).

    The file stays open in SWMR mode for the whole run, flushed after every iteration (data
    first, then the root attribute ``iterations_completed``, the count of iterations written
    whole): SWMR orders HDF5's metadata writes so that the file on disk is consistent at any
    moment, readers follow a running run with ``swmr=True``, and a file left open by
    ``kill -9`` is restored by :func:`ilcbench.rundir.repair.clear_write_flags` and trimmed to
    ``iterations_completed`` on ilcbench's first read. (Opening and closing the file per
    iteration, which left it clean between iterations, measured 2.9 ms per Delchev iteration
    against 1.0-1.5 ms kept open, more than simulating it.)
    """

    FIELDS = TRAJECTORIES
    AXES = ("iteration", "sample", "channel")

    def __init__(self, path: Path, time: np.ndarray, reference: np.ndarray, dims: dict,
                 attrs: dict, units: dict | None = None, storage=None):
        import h5py

        from ..spec.model import Storage

        units = units or {}
        self.path = Path(path)
        self.storage = storage or Storage()
        self.gzip = self.storage.compression == "gzip"
        self.select = self.storage.selector()
        names = {"u": attrs["input_channels"], "u_fb": attrs["input_channels"],
                 "y": attrs["output_channels"], "e": attrs["output_channels"],
                 "x": attrs["state_channels"]}
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        own = {k: v for k, v in attrs.items() if k != "spec"}
        image = self._image(time, reference, dims, own, names, units)
        with open(tmp, "wb") as fh:
            fh.write(image)
        if "spec" in attrs:          # the one attribute that differs between a sweep's runs
            with h5py.File(tmp, "r+", libver="latest") as f:
                f.attrs["spec"] = attrs["spec"]
        os.replace(tmp, self.path)
        self.count = 0
        self.file = None           # (h5py.File, datasets, index), opened at the first append

    @classmethod
    def reopen(cls, path: Path, keep: int) -> TrialWriter:
        """A writer appending to an existing trials.h5 after its first ``keep`` rows; rows
        past them (written by a process that did not commit them) are trimmed and the
        count set to ``keep``. A missing or damaged file is an EnvironmentFailure naming
        it (never made anew: what it held would be lost)."""
        import h5py

        from ..errors import EnvironmentFailure
        from ..spec.model import Storage
        from .repair import clear_write_flags

        path = Path(path)
        if not path.is_file():
            raise EnvironmentFailure(f"{path}: missing (the trials it held are lost; it is "
                                     f"not made anew)")
        if clear_write_flags(path):        # left open for writing by a killed command
            from .reader import REPAIRS

            REPAIRS.append(f"{path}: left open for writing by a process that is gone; "
                           f"repaired (its write flags cleared)")
        try:
            with h5py.File(path, "a", libver="latest", locking=False) as f:
                datasets = [f[layout.ITERATIONS][name] for name in cls.FIELDS]
                stored = min(ds.shape[0] for ds in datasets)
                if stored < keep:
                    raise EnvironmentFailure(f"{path}: damaged (it holds {stored} trial(s), "
                                             f"the ledger records {keep})")
                gzip = datasets[0].compression == "gzip"
                for ds in [*datasets, *layout.index_datasets(f)]:
                    if ds.shape[0] > keep:
                        ds.resize(keep, axis=0)
                f.attrs["iterations_completed"] = keep
        except (OSError, KeyError, ValueError) as exc:
            raise EnvironmentFailure(f"{path}: damaged ({exc})") from None
        self = cls.__new__(cls)
        self.path, self.file, self.count, self.gzip = path, None, keep, gzip
        self.storage = Storage(compression="gzip" if gzip else "none")
        self.select = self.storage.selector()
        return self

    def _image(self, time, reference, dims, attrs, names, units) -> bytes:
        """The new file's bytes, built in memory and kept for the next run of the same
        layout: a sweep's runs differ only in their spec, and writing 30 HDF5 attributes
        costs 3 ms, copying a file image 0.5 ms (measured)."""
        small = time.nbytes + reference.nbytes <= IMAGE_CACHE_BYTES
        if small:
            digest = hashlib.sha256(json.dumps(
                [sorted(dims.items()), attrs, names, units, self.gzip,
                 self.storage.trajectories], default=_jsonable).encode())
            digest.update(np.ascontiguousarray(time).data)
            digest.update(np.ascontiguousarray(reference).data)
            key = digest.digest()
            if key in _IMAGES:
                return _IMAGES[key]
        image = self._build_image(time, reference, dims, attrs, names, units)
        if small:
            _IMAGES[key] = image
        return image

    def _build_image(self, time, reference, dims, attrs, names, units) -> bytes:
        import h5py

        n = len(time)
        with h5py.File(f"trials-{id(self)}", "w", driver="core", backing_store=False,
                       libver="latest") as f:
            scales = self._scales(f, time, names)
            ds = f.create_dataset(layout.REFERENCE, data=reference)
            ds.attrs.update(axes=["sample", "channel"], channels=names["y"],
                            units=[units.get(c, "") for c in names["y"]])
            _attach(ds, scales[layout.TIME], scales[layout.CHANNELS[layout.REFERENCE]])
            grp = f.create_group(layout.ITERATIONS)
            for name in self.FIELDS:
                width = dims[name]
                filters = {"compression": "gzip", "compression_opts": self.LEVEL,
                           "shuffle": True} if self.gzip else {}
                ds = grp.create_dataset(
                    name, shape=(0, n, width), maxshape=(None, n, width), dtype="f8",
                    chunks=(1, n, width), **filters)
                ds.attrs.update(axes=list(self.AXES), channels=names[name],
                                units=[units.get(c, "") for c in names[name]])
                _attach(ds, scales[layout.ITERATION], scales[layout.TIME],
                        scales[layout.CHANNELS[name]])
            ds = f.create_dataset(layout.STORED, shape=(0,), maxshape=(None,),
                                  dtype="i8", chunks=(1024,))
            ds.attrs["meaning"] = "the iteration number of each stored trajectory"
            _attach(ds, scales[layout.ITERATION])
            for key, value in attrs.items():
                f.attrs[key] = value
            f.attrs["schema_version"] = SCHEMA_VERSION
            f.attrs["iterations_completed"] = 0
            f.attrs["storage"] = self.storage.trajectories
            f.flush()
            return f.id.get_file_image()

    @staticmethod
    def _scales(f, time, names) -> dict:
        """The dimension scales: time, the stored iterations' numbers, each channel set."""
        import h5py

        ds = f.create_dataset(layout.TIME, data=time)
        ds.attrs.update(units="s", long_name="time")
        scales = {layout.TIME: ds}
        ds = f.create_dataset(layout.ITERATION, shape=(0,), maxshape=(None,), dtype="i8",
                              chunks=(1024,))
        ds.attrs["long_name"] = "iteration (trial) number"
        scales[layout.ITERATION] = ds
        for field, scale in layout.CHANNELS.items():
            if scale not in scales:
                scales[scale] = f.create_dataset(scale, data=np.array(
                    names.get(field, names["y"]), dtype=h5py.string_dtype()))
        for name, ds in scales.items():
            ds.make_scale(name)
        return scales

    LEVEL = 1        # gzip level: higher levels measured no smaller here, only slower

    def encode(self, array: np.ndarray) -> bytes | memoryview:
        """One chunk as the dataset stores it (raw, or HDF5's shuffle + deflate filters);
        a raw chunk is the array's own memory, not a copy."""
        raw = np.ascontiguousarray(array, dtype="<f8")
        if not self.gzip:
            return memoryview(raw).cast("B")
        return zlib.compress(raw.view(np.uint8).reshape(-1, 8).T.tobytes(), self.LEVEL)

    def offer(self, i: int, arrays: dict, what: str = "an iteration") -> None:
        """Iteration i completed: store it now if the storage choice keeps it (else the
        selector holds it, in case it turns out to be the last)."""
        for j, held in self.select.offer(i, (arrays, what)):
            self.append(j, *held)

    def append(self, i: int, arrays: dict, what: str = "an iteration") -> None:
        chunks = {name: self.encode(arrays[name]) for name in self.FIELDS}
        need = sum(len(c) for c in chunks.values()) + CHUNK_OVERHEAD + MARGIN
        free = free_bytes(self.path.parent)
        if free < need:
            raise DiskFull(self.path, need, free, what)
        f, datasets, index = self._open()
        k = self.count
        for name in self.FIELDS:
            ds = datasets[name]
            ds.id.set_extent((k + 1, *ds.shape[1:]))
            ds.id.write_direct_chunk((k, 0, 0), chunks[name])
        for ds in index:
            ds.id.set_extent((k + 1,))
            ds[k] = i
        f.flush()                      # the data whole on disk before it is counted
        f.attrs["iterations_completed"] = k + 1
        f.flush()
        self.count = k + 1

    def _open(self):
        if self.file is None:
            import h5py

            f = h5py.File(self.path, "a", libver="latest", locking=False)
            f.swmr_mode = True
            self.file = (f, {name: f[layout.ITERATIONS][name] for name in self.FIELDS},
                         layout.index_datasets(f))
        return self.file

    def close(self) -> None:
        """Store the last iteration if the storage choice keeps it and it is not stored yet,
        then close the file (even if that store failed)."""
        try:
            for j, held in self.select.last():
                self.append(j, *held)
        finally:
            if self.file is not None:
                f, self.file = self.file[0], None
                f.close()

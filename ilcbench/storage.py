"""The run directory: atomic small files and an HDF5 file written iteration by iteration.

``trials.h5`` is opened in SWMR mode (HDF5's single-writer/multiple-reader), which keeps the
file consistent on disk after every flush: a run killed with ``kill -9`` leaves a file that
opens and holds every iteration flushed before the kill. Small files are written to a
temporary file and renamed, so they are either the old or the new version, never half.
"""

from __future__ import annotations

import datetime as dt
import errno
import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import UsageError

SCHEMA_VERSION = 1
_UMASK = os.umask(0)
os.umask(_UMASK)


def write_atomic(path: Path, text: str) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; results are meant to be shared
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def write_json(path: Path, data: dict) -> None:
    write_atomic(path, json.dumps(data, indent=2, default=_jsonable) + "\n")


def _jsonable(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_metrics(path: Path, rows: list[dict]) -> None:
    """metrics.csv, atomically; floats as repr (they read back exactly). No pandas: the run
    path should not pay for importing it."""
    import csv
    import io

    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(path, buffer.getvalue())


def read_metrics(path: Path) -> dict[str, np.ndarray]:
    """metrics.csv as columns of floats (``iteration`` as integers)."""
    import csv

    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    columns = {k: np.array([float(r[k]) for r in rows]) for k in rows[0]} if rows else {}
    if "iteration" in columns:
        columns["iteration"] = columns["iteration"].astype(int)
    return columns


def spec_hash(spec_yaml: str) -> str:
    return hashlib.sha256(spec_yaml.encode()).hexdigest()[:8]


def make_run_dir(out: str | Path | None, spec_name: str, spec_yaml: str,
                 root: str | Path = "results") -> Path:
    """``--out`` as given (must not exist or be empty), else a new timestamped directory."""
    try:
        if out is not None:
            path = Path(out)
            if path.exists():
                if not path.is_dir():
                    raise UsageError(f"--out {path}: exists and is not a directory")
                if any(path.iterdir()):
                    raise UsageError(f"--out {path}: directory exists and is not empty; "
                                     f"choose a new one (results are never overwritten)")
            path.mkdir(parents=True, exist_ok=True)
        else:
            stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
            base = Path(root) / spec_name
            base.mkdir(parents=True, exist_ok=True)
            name = f"{stamp}-{spec_hash(spec_yaml)}"
            for n in range(1, 10_000):   # two runs in the same second: -2, -3, ...
                path = base / (name if n == 1 else f"{name}-{n}")
                try:
                    path.mkdir()
                    break
                except FileExistsError:
                    continue
        (path / "plots").mkdir(exist_ok=True)
        probe = path / ".write-test"
        probe.write_text("")
        probe.unlink()
        return path
    except UsageError:
        raise
    except OSError as exc:
        where = out if out is not None else root
        reason = "disk is full" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
        raise UsageError(f"cannot write results to '{where}': {reason}") from None


class TrialWriter:
    """/time, /reference and /iterations/{u,u_fb,y,e,x}, one chunk per iteration.

    gzip (level 1, with byte shuffling) because every HDF5 tool reads it; higher levels
    measured no smaller on these trajectories, only slower."""

    FIELDS = ("u", "u_fb", "y", "e", "x")

    def __init__(self, path: Path, time: np.ndarray, reference: np.ndarray, dims: dict,
                 attrs: dict):
        import h5py

        self.file = h5py.File(path, "w", libver="latest")
        n = len(time)
        self.file.create_dataset("time", data=time)
        self.file.create_dataset("reference", data=reference)
        grp = self.file.create_group("iterations")
        self.ds = {}
        for name in self.FIELDS:
            width = dims[name]
            self.ds[name] = grp.create_dataset(
                name, shape=(0, n, width), maxshape=(None, n, width), dtype="f8",
                chunks=(1, n, width), compression="gzip", compression_opts=1, shuffle=True)
        for key, value in attrs.items():
            self.file.attrs[key] = value
        self.file.attrs["schema_version"] = SCHEMA_VERSION
        self.file.swmr_mode = True
        self.count = 0

    def append(self, arrays: dict) -> None:
        for name in self.FIELDS:
            ds = self.ds[name]
            ds.resize(self.count + 1, axis=0)
            ds[self.count] = arrays[name]
        self.count += 1
        self.file.flush()

    def close(self) -> None:
        if self.file:
            self.file.close()
            self.file = None


def read_trials(path: Path) -> dict:
    """Everything in a trials.h5 as numpy arrays (for plots and reports)."""
    import h5py

    with h5py.File(path, "r", libver="latest", swmr=True) as f:
        out = {"time": f["time"][()], "reference": f["reference"][()],
               "attrs": {k: (v.decode() if isinstance(v, bytes) else v)
                         for k, v in f.attrs.items()}}
        for name in f["iterations"]:
            out[name] = f["iterations"][name][()]
    return out

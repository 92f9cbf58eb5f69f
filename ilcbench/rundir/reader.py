"""Reading a run directory back: small files, ``metrics.csv`` (a torn last line dropped),
``trials.h5`` (repaired first if a killed run left it open for writing), and a run's status
(``killed`` when its writer is gone). Every damaged file is an
:class:`~ilcbench.errors.EnvironmentFailure` that names it.
"""

from __future__ import annotations

import fcntl
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import EnvironmentFailure
from . import layout
from .layout import LOCK, TRAJECTORIES, check_schema

# --- reading a run directory ----------------------------------------------------------


@dataclass
class Trajectories:
    """The stored trajectories of a run (what ``trials.h5`` holds, in memory or read back):
    ``data[name]`` is (stored iterations, N+1, width), ``iterations`` their numbers."""

    time: np.ndarray
    reference: np.ndarray
    iterations: list[int]
    data: dict[str, np.ndarray]
    info: dict                       # channel names (output, input, state, tracked), units

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    def __contains__(self, name: str) -> bool:
        return name in self.data

    def to_xarray(self):
        """An ``xarray.Dataset`` with named dimensions: ``iteration`` (the stored ones), ``time``
        [s] and a channel dimension per signal family (``output_channel`` for y, e and the
        reference, ``input_channel`` for u and u_fb, ``state_channel`` for x), each channel's
        unit a coordinate beside its name: the names ``trials.h5`` gives its dimension
        scales, so ``xarray.open_datatree(path, engine="h5netcdf")`` reads the same.
        Without xarray installed: a UsageError naming the extra that brings it."""
        try:
            import xarray as xr
        except ImportError:
            from ..errors import UsageError

            raise UsageError("to_xarray needs xarray: pip install 'ilcbench[xarray]'") \
                from None

        units = self.info.get("units", {})
        channels = {"output_channel": self.info.get("output_channels", []),
                    "input_channel": self.info.get("input_channels", []),
                    "state_channel": self.info.get("state_channels", [])}
        coords = {"iteration": np.asarray(self.iterations, dtype=np.int64),
                  "time": ("time", self.time, {"units": "s", "long_name": "time"})}
        for dim, names in channels.items():
            names = [str(c) for c in names]
            coords[dim] = names
            coords[dim.replace("channel", "unit")] = (dim, [units.get(c, "") for c in names])
        variables = {layout.REFERENCE: (("time", "output_channel"), self.reference)}
        for name, values in self.data.items():
            variables[name] = (("iteration", "time", layout.CHANNELS[name]), values)
        return xr.Dataset(variables, coords=coords)

    @classmethod
    def from_experiment(cls, exp, iterations, data) -> Trajectories:
        return cls(exp.t, exp.yd, list(iterations), data, channel_info(exp))


def channel_info(exp) -> dict:
    plant = exp.plant
    return {"output_channels": list(plant.output_names),
            "input_channels": list(plant.input_names),
            "state_channels": list(plant.state_names),
            "tracked_channels": [plant.output_names[j] for j in exp.tracked],
            "units": dict(plant.units)}


def _read_mapping(path: Path, parse, errors: tuple, what: str) -> dict:
    """A small file of a run or sweep; a missing or damaged one is a clear error."""
    try:
        data = parse(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise EnvironmentFailure(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError, *errors) as exc:
        raise EnvironmentFailure(f"{path}: damaged ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict):
        raise EnvironmentFailure(f"{path}: damaged (not {what})")
    return data


def read_json(path: Path) -> dict:
    return _read_mapping(path, json.loads, (ValueError,), "a JSON object")


def read_spec_yaml(path: Path) -> dict:
    import yaml

    return _read_mapping(path, yaml.safe_load, (yaml.YAMLError,), "a spec")


def read_metrics(path: Path) -> dict[str, np.ndarray]:
    """metrics.csv as columns of floats (``iteration`` as integers). A torn last line (a
    process killed while appending it) is dropped; anything else damaged is an error."""
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise EnvironmentFailure(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise EnvironmentFailure(f"{path}: damaged ({exc})") from None
    if not lines:
        raise EnvironmentFailure(f"{path}: empty (no header)")
    header = lines[0].split(",")
    if header[:2] != ["iteration", "max_error"]:
        raise EnvironmentFailure(f"{path}: damaged (unexpected header)")
    rows = [line.split(",") for line in lines[1:]]
    if rows and len(rows[-1]) != len(header):
        rows.pop()                              # torn by a kill while appending
    try:
        columns = {name: np.array([float(r[j]) for r in rows]) for j, name in enumerate(header)}
    except (ValueError, IndexError):
        raise EnvironmentFailure(f"{path}: damaged (a row is not numbers)") from None
    columns["iteration"] = columns["iteration"].astype(int)
    return columns


def run_status(run_dir: Path, meta: dict) -> str:
    """The status of a run directory: ``killed`` when meta.json says running but no process
    holds its lock any more."""
    status = meta.get("status", "unknown")
    if status == "running" and not writer_alive(run_dir):
        return "killed"
    return status


def writer_alive(run_dir: Path) -> bool:
    """True while a process holds the run directory's lock (it is writing the run)."""
    try:
        with open(Path(run_dir) / LOCK) as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                return True
    except OSError:
        pass
    return False


REPAIRS: list[str] = []    # what read_trials repaired in this process (the CLI says so)


def read_trials(path: Path) -> Trajectories:
    """Everything in a trials.h5 as a :class:`~ilcbench.rundir.reader.Trajectories`; never hangs.

    A file left "open for writing" by a killed run is repaired first (its flags cleared, its
    datasets trimmed to the iterations written whole), and the repair is recorded in
    ``REPAIRS``. A damaged file is an :class:`~ilcbench.errors.EnvironmentFailure`."""
    import h5py

    from .repair import clear_write_flags, write_flags

    path = Path(path)
    swmr = False
    try:
        flags = write_flags(path)
    except OSError as exc:
        raise EnvironmentFailure(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if flags is None:
        raise EnvironmentFailure(f"{path}: damaged (not an HDF5 file ilcbench wrote)")
    if flags:
        if writer_alive(path.parent):
            swmr = True                     # a running run: read what it has flushed
        elif clear_write_flags(path):
            _trim(path)
            REPAIRS.append(f"{path}: left open for writing by a process that is gone; "
                           f"repaired (its write flags cleared)")
    try:
        f = h5py.File(path, "r", libver="latest", swmr=True) if swmr else _open_read(path)
    except OSError as exc:
        raise EnvironmentFailure(f"{path}: damaged ({exc})") from None
    try:
        with f:
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
            data = {name: f[layout.ITERATIONS][name][()] for name in f[layout.ITERATIONS]
                    if name in TRAJECTORIES}
            index = f[layout.STORED][()] if layout.STORED in f else None
            time, reference = f[layout.TIME][()], f[layout.REFERENCE][()]
    except (OSError, KeyError, ValueError) as exc:
        raise EnvironmentFailure(f"{path}: damaged ({exc})") from None
    check_schema(attrs.get("schema_version"), path)
    count = min([v.shape[0] for v in data.values()]
                + [int(attrs.get("iterations_completed", 10**12))])
    info = {k: [str(c) for c in attrs.get(k, [])] for k in
            ("output_channels", "input_channels", "state_channels", "tracked_channels")}
    info["units"] = json.loads(attrs.get("units", "{}") or "{}")
    iterations = list(range(count)) if index is None else [int(i) for i in index[:count]]
    return Trajectories(time, reference, iterations, {k: v[:count] for k, v in data.items()},
                  info | {"attrs": attrs})


def agree_killed(run_dir: Path, columns: dict) -> tuple[dict, int | None, list[str]]:
    """A killed run's metrics.csv and trials.h5 brought to one count, on load: the writer
    stores an iteration's trajectories before its metrics row, so a kill between the two (or
    inside a compiled block, whose rows follow all of its trajectories) leaves trials.h5 a
    stored iteration ahead. trials.h5 is repaired in place (its write flags cleared, every
    row dataset trimmed to the agreed count, ``iterations_completed`` set to it); with
    ``storage: all`` the count is the smaller of the whole rows of metrics.csv and
    ``iterations_completed``, otherwise the stored iterations that metrics.csv has a row for.

    Returns (the metrics columns cut to the agreed count, the count of trials.h5's rows to
    read where the file could not be changed (read-only; else None), what was done, for the
    result's ``repairs``)."""
    import h5py

    from .repair import clear_write_flags, write_flags

    path = Path(run_dir) / layout.TRIALS
    if not path.is_file():
        return columns, None, []
    done: list[str] = []
    rows = len(columns.get("iteration", []))
    try:
        if write_flags(path) and clear_write_flags(path):
            done.append(f"{path}: left open for writing by a process that is gone; its "
                        f"write flags cleared")
    except OSError as exc:
        done.append(f"{path}: left open for writing; not repaired ({exc.strerror or exc})")
    try:
        writable = True
        try:
            f = h5py.File(path, "a", libver="latest", locking=False)
        except OSError:
            writable, f = False, _open_read(path)
        with f:
            stored = min([ds.shape[0] for ds in layout.row_datasets(f)]
                         + [int(f.attrs.get("iterations_completed", 10**12))])
            index = f[layout.STORED][:stored] if layout.STORED in f else np.arange(stored)
            everything = f.attrs.get("storage", "all") in ("all", b"all")
            if everything:
                keep = min(rows, stored)
            else:                   # the stored iterations metrics.csv has a row for
                last = int(columns["iteration"][-1]) if rows else -1
                keep = int(np.searchsorted(index, last, side="right"))
            trimmed = [ds for ds in layout.row_datasets(f) if ds.shape[0] > keep]
            if writable and (trimmed or int(f.attrs.get("iterations_completed", -1)) != keep):
                for ds in trimmed:
                    ds.resize(keep, axis=0)
                f.attrs["iterations_completed"] = keep
    except (OSError, KeyError, ValueError) as exc:
        raise EnvironmentFailure(f"{path}: damaged ({exc})") from None
    if keep < stored:
        what = "trimmed" if writable else "read (the file cannot be changed)"
        done.append(f"{path}: {what} to the {keep} stored iteration(s) metrics.csv has rows "
                    f"for (it held {stored}: killed between an iteration's trajectories and "
                    f"its metrics row)")
    if everything and rows > keep:
        columns = {k: v[:keep] for k, v in columns.items()}
        done.append(f"{path.parent / layout.METRICS}: read to its first {keep} row(s), the "
                    f"iterations trials.h5 holds whole (it has {rows})")
    REPAIRS.extend(d for d in done if d not in REPAIRS)      # the command line says so
    return columns, None if writable else keep, done


def _open_read(path: Path):
    """The file for reading, without HDF5's file lock (a read-only or network filesystem may
    refuse it); where this process already holds it open with the lock (xarray's file
    cache, in a notebook), HDF5 wants the same setting, so it is opened that way."""
    import h5py

    try:
        return h5py.File(path, "r", locking=False)
    except OSError as exc:
        if "locking flag" not in str(exc):
            raise
        return h5py.File(path, "r")


def _trim(path: Path) -> None:
    """Datasets extended for an iteration that was not written whole go back to the count
    of whole ones, so that any reader sees exactly the completed iterations."""
    import h5py

    try:
        with h5py.File(path, "a", libver="latest", locking=False) as f:
            done = int(f.attrs.get("iterations_completed", 0))
            for ds in layout.row_datasets(f):
                if ds.shape[0] > done:
                    ds.resize(done, axis=0)
    except OSError:
        pass        # the plain reader below says what is wrong



"""Results as objects: what a run measured, in memory first and on disk second.

``ilcbench.simulate`` returns a :class:`Result` without touching the disk; ``ilcbench run``
returns the same object for the run directory it wrote, and :meth:`Result.from_dir` reads one
back. Plots are drawn from a Result, wherever it came from.

    >>> res = ilcbench.simulate("configs/wang_discrete.yaml", ["iterations=5"])
    >>> res.metrics            # pandas DataFrame, one row per iteration
    >>> res.summary["e_final"], res.condition.verdict
    >>> res.trials["e"].shape  # (kept iterations, N+1, channels)
    >>> res.plot()             # the convergence figure (matplotlib Figure)
"""

from __future__ import annotations

import fcntl
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import EnvironmentFailure
from .signals import EXIT_CODES

STATUS_EXIT = {"completed": 0, "diverged": 1, "failed": 1, "killed": 1} | EXIT_CODES
TRAJECTORIES = ("u", "u_fb", "y", "e", "x")
LOCK = ".lock"      # held by the process writing a run directory (see ilcbench.storage)


@dataclass
class Trials:
    """The kept trajectories: ``data[name]`` is (kept iterations, N+1, width)."""

    time: np.ndarray
    reference: np.ndarray
    iterations: list[int]
    data: dict[str, np.ndarray]
    info: dict                       # channel names (output, input, state, tracked), units

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    def __contains__(self, name: str) -> bool:
        return name in self.data

    @classmethod
    def from_experiment(cls, exp, iterations, data) -> Trials:
        return cls(exp.t, exp.yd, list(iterations), data, channel_info(exp))


def channel_info(exp) -> dict:
    plant = exp.plant
    return {"output_channels": list(plant.output_names),
            "input_channels": list(plant.input_names),
            "state_channels": list(plant.state_names),
            "tracked_channels": [plant.output_names[j] for j in exp.tracked],
            "units": dict(getattr(plant, "units", {}))}


@dataclass
class Result:
    """A finished (or stopped) run."""

    spec: object                       # the resolved Spec (or its dict, read from disk)
    status: str = "running"
    message: str = ""
    columns: dict = field(default_factory=dict)    # metrics: name -> values per iteration
    summary: dict = field(default_factory=dict)
    condition: object = None           # analysis.Condition, or its dict from disk
    timings: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    path: Path | None = None           # the run directory, if written
    experiment: object = None          # the built experiment (in memory only)
    info: dict = field(default_factory=dict)       # channels and units
    _trials: Trials | None = None

    # --- what a user reads -------------------------------------------------------------------
    @property
    def metrics(self):
        """One row per iteration: iteration, max_error, rms_error, per-channel columns."""
        import pandas as pd

        frame = pd.DataFrame({k: np.asarray(v) for k, v in self.columns.items()})
        if "iteration" in frame:
            frame["iteration"] = frame["iteration"].astype(int)
        return frame

    @property
    def max_errors(self) -> np.ndarray:
        """e_l^max per iteration."""
        return np.asarray(self.columns.get("max_error", []), float)

    @property
    def trials(self) -> Trials | None:
        """The kept trajectories (read from ``trials.h5`` on first use for a run on disk)."""
        if self._trials is None and self.path is not None and \
                (Path(self.path) / "trials.h5").exists():
            self._trials = read_trials(Path(self.path) / "trials.h5")
        return self._trials

    @trials.setter
    def trials(self, value: Trials | None) -> None:
        self._trials = value
        if value is not None and not self.info:
            self.info = value.info

    @property
    def exit_code(self) -> int:
        return STATUS_EXIT.get(self.status, 1)

    @property
    def spec_dict(self) -> dict:
        return self.spec if isinstance(self.spec, dict) else self.spec.to_dict()

    def plot(self, kind: str = "convergence"):
        """A figure of this result: ``convergence`` (default), ``tracking``, ``input`` or
        ``error`` (error over time); a matplotlib Figure."""
        from . import plots

        return plots.FIGURES[kind](self)

    # --- from disk ---------------------------------------------------------------------------
    @classmethod
    def from_dir(cls, path: str | Path) -> Result:
        """A run directory read back (metrics, summary, meta; trajectories on first use).
        A damaged file is an :class:`~ilcbench.errors.EnvironmentFailure` naming it."""
        path = Path(path)
        summary = read_json(path / "summary.json")
        meta = read_json(path / "meta.json")
        status = run_status(path, meta)
        spec = read_spec_yaml(path / "spec.yaml")
        columns = read_metrics(path / "metrics.csv")
        if status in ("killed", "running"):     # metrics.csv is ahead of the last summary
            from .metrics import summarize

            fresh = summarize(columns["max_error"], status,
                              tolerance=summary.get("monotone_tolerance", 1e-6),
                              stop_tolerance=(spec.get("stop") or {}).get("tolerance"))
            summary = summary | {k: v for k, v in fresh.items() if not k.startswith("cond")}
        res = cls(spec=spec, status=status,
                  message=meta.get("message", ""), columns=columns,
                  summary=summary | {"status": status}, timings=meta.get("timings", {}),
                  warnings=meta.get("warnings", []), path=path,
                  condition=meta.get("condition"))
        res.info = meta.get("channels") or {}
        return res


# --- reading a run directory ----------------------------------------------------------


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


def read_trials(path: Path) -> Trials:
    """Everything in a trials.h5 as a :class:`~ilcbench.results.Trials`; never hangs.

    A file left "open for writing" by a killed run is repaired first (its flags cleared, its
    datasets trimmed to the iterations written whole), and the repair is recorded in
    ``REPAIRS``. A damaged file is an :class:`~ilcbench.errors.EnvironmentFailure`."""
    import h5py

    from .h5repair import clear_write_flags, write_flags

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
        f = h5py.File(path, "r", libver="latest", swmr=True) if swmr else \
            h5py.File(path, "r", locking=False)
    except OSError as exc:
        raise EnvironmentFailure(f"{path}: damaged ({exc})") from None
    try:
        with f:
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
            data = {name: f["iterations"][name][()] for name in f["iterations"]
                    if name in TRAJECTORIES}
            index = f["stored_iterations"][()] if "stored_iterations" in f else None
            time, reference = f["time"][()], f["reference"][()]
    except (OSError, KeyError, ValueError) as exc:
        raise EnvironmentFailure(f"{path}: damaged ({exc})") from None
    count = min([v.shape[0] for v in data.values()]
                + [int(attrs.get("iterations_completed", 10**12))])
    info = {k: [str(c) for c in attrs.get(k, [])] for k in
            ("output_channels", "input_channels", "state_channels", "tracked_channels")}
    info["units"] = json.loads(attrs.get("units", "{}") or "{}")
    iterations = list(range(count)) if index is None else [int(i) for i in index[:count]]
    return Trials(time, reference, iterations, {k: v[:count] for k, v in data.items()},
                  info | {"attrs": attrs})


def _trim(path: Path) -> None:
    """Datasets extended for an iteration that was not written whole go back to the count
    of whole ones, so that any reader sees exactly the completed iterations."""
    import h5py

    try:
        with h5py.File(path, "a", libver="latest", locking=False) as f:
            done = int(f.attrs.get("iterations_completed", 0))
            for ds in [*f["iterations"].values(), f.get("stored_iterations")]:
                if ds is not None and ds.shape[0] > done:
                    ds.resize(done, axis=0)
    except OSError:
        pass        # the plain reader below says what is wrong


@dataclass
class SweepData:
    """A sweep directory read back: its plan, results table and each run's metrics."""

    path: Path
    info: dict
    results: object                 # pandas DataFrame of results.csv
    metrics: dict                   # "runs/NNN-..." -> metrics columns


def load_sweep(sweep_dir: str | Path) -> SweepData:
    import pandas as pd
    import yaml

    sweep_dir = Path(sweep_dir)
    try:
        info = yaml.safe_load((sweep_dir / "sweep.yaml").read_text(encoding="utf-8"))
        if not isinstance(info, dict) or not isinstance(info.get("grid"), dict):
            raise ValueError("no grid")
    except (OSError, UnicodeDecodeError, yaml.YAMLError, ValueError) as exc:
        raise EnvironmentFailure(f"{sweep_dir}/sweep.yaml: damaged ({exc})") from None
    try:
        results = pd.read_csv(sweep_dir / "results.csv")
    except (OSError, ValueError) as exc:
        raise EnvironmentFailure(f"{sweep_dir}/results.csv: damaged ({exc})") from None
    metrics = {}
    for run in results.get("run", []):
        path = sweep_dir / str(run) / "metrics.csv"
        if path.exists():
            metrics[run] = read_metrics(path)
    return SweepData(sweep_dir, info, results, metrics)

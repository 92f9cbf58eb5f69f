"""The run directory's format in one place: every file and dataset name, and the schema version.

The writer (:mod:`.writer`), the reader (:mod:`.reader`), the repair of a killed run's HDF5
file (:mod:`.repair`), the sweep, the tuning study and the machine session all name files
through these constants, never through literals.

Schema versions (``schema_version`` in ``meta.json`` and in ``trials.h5``'s root attributes):

1. the first run directories: ``trials.h5`` without ``/stored_iterations`` (every iteration
   kept, in order), without the root attribute ``iterations_completed`` and without the
   datasets' ``axes`` / ``channels`` / ``units`` attributes (gzip level 4 chunks).
2. ``/stored_iterations`` (the iteration number of each stored trajectory, for storage
   choices that keep some), ``iterations_completed`` (the count written whole, for a killed
   run), the datasets' axes and units, raw or gzip-1 chunks, ``probes.csv`` / ``probes.h5``.
3. ``metrics.csv`` may carry an ``accepted`` column (a machine session: 0 for a trial
   rejected as an outlier), and a session's ``session.json`` and ``notebook.csv``.
4. ``trials.h5`` carries HDF5 dimension scales: ``/time``, ``/iteration`` (a copy of
   ``/stored_iterations``) and the channel names ``/input_channel``, ``/output_channel``,
   ``/state_channel``, attached to every trajectory's axes, so that
   ``xarray.open_datatree(path, engine="h5netcdf")`` names each dimension. A command
   plant's run also keeps ``inputs/``, ``logs/`` and ``machine.jsonl`` (added within
   version 4: files no reader needs, which an older reader ignores).

A reader reads every version up to :data:`SCHEMA_VERSION` (``tests/data/schema1`` and
``schema2`` are directories written by those versions' code) and refuses a newer one with a
message that names the file (:func:`check_schema`).
"""

from __future__ import annotations

from ..errors import EnvironmentFailure
from ..interrupts import EXIT_CODES

SCHEMA_VERSION = 4

# --- a run directory ------------------------------------------------------------------------
SPEC = "spec.yaml"              # the resolved spec: `ilcbench run DIR/spec.yaml` reruns it
META = "meta.json"              # versions, argv, seed, status, timings
SUMMARY = "summary.json"        # e0, e_final, monotone, ... of the whole run
METRICS = "metrics.csv"         # one row per iteration
TRIALS = "trials.h5"            # the stored trajectories
PROBES_CSV = "probes.csv"       # a probing law's extra experiments: metrics ...
PROBES_H5 = "probes.h5"         # ... and trajectories (the layout of trials.h5)
PLOTS = "plots"                 # the figures
LOCK = ".lock"                  # held (flock) by the process writing the directory

# --- trials.h5 -------------------------------------------------------------------------------
TIME = "time"                           # (N+1,) seconds
REFERENCE = "reference"                 # (N+1, ny)
ITERATIONS = "iterations"               # the group of trajectories, each (K, N+1, width)
STORED = "stored_iterations"            # (K,) the iteration number of each stored row
TRAJECTORIES = ("u", "u_fb", "y", "e", "x")
AXES = ("iteration", "sample", "channel")
# HDF5 dimension scales (schema 4), so that netCDF readers (xarray with h5netcdf) name every
# axis: a dimension takes its scale's dataset name, hence a scale per channel set.
ITERATION = "iteration"                 # (K,) = STORED, the scale of the trajectories' axis 0
CHANNELS = {"u": "input_channel", "u_fb": "input_channel", "y": "output_channel",
            "e": "output_channel", "x": "state_channel", REFERENCE: "output_channel"}


def index_datasets(f) -> list:
    """The datasets of an open trials.h5 holding the stored iterations' numbers."""
    return [f[name] for name in (STORED, ITERATION) if name in f]


def row_datasets(f) -> list:
    """The datasets of an open trials.h5 that grow by one row per stored iteration."""
    return [*f[ITERATIONS].values(), *index_datasets(f)]

# --- collections of runs ---------------------------------------------------------------------
SWEEP = "sweep.yaml"            # a sweep's grid, fixed overrides and how they combine
BASE = "base.yaml"              # the base spec's text, so a resume needs nothing else
RESULTS = "results.csv"         # a sweep's table, one row per combination
REPLICATES = "replicates.csv"   # the spread over a combination's replicates
RUNS = "runs"                   # a sweep's run directories
TUNE = "tune.yaml"              # a tuning study's command
STUDY_LOG = "study.log"         # Optuna's journal
CANDIDATES = "trials.csv"       # a study's table, one row per candidate design
CANDIDATE_RUNS = "trials"       # a study's run directories, one per candidate
PATH = "path.csv"               # the stepwise procedure's decisions
BEST_SPEC = "best.yaml"
BEST_JSON = "best.json"

# --- a machine session -----------------------------------------------------------------------
SESSION = "session.json"        # what the session is: spec, next trial, pending input, gates
NOTEBOOK = "notebook.csv"       # the lab notebook, one row per recorded trial
NEXT_INPUT = "next_input.csv"   # what to send to the machine next ...
NEXT_INPUT_NPY = "next_input.npy"   # ... as one array: t and the inputs, for lab code
INPUTS = "inputs"               # every input written, by trial: input_KKK.csv
LOGS = "logs"                   # the raw logs, copied in with their hashes

# --- a command plant's run (plant.kind: command): what a session keeps, per trial --------
# its inputs in INPUTS, its logs in LOGS (named as a session's), and one JSON line a trial:
MACHINE = "machine.jsonl"       # files, SHA-256s, alignment and resampling, or the failure


def input_name(trial: str) -> str:
    """A trial's input in INPUTS (``trial``: ``003``): ``input_003.csv``."""
    return f"input_{trial}.csv"


def log_name(trial: str, sha256: str, suffix: str) -> str:
    """A trial's raw log in LOGS: ``trial_003-<12 hex of its SHA-256>.csv``."""
    return f"trial_{trial}-{sha256[:12]}{suffix}"


def failed_log_name(trial: str, suffix: str) -> str:
    """The log of a trial that failed (ingest refused it, or the program failed):
    ``failed_trial_003.csv``."""
    return f"failed_trial_{trial}{suffix}"


STATUS_EXIT = {"completed": 0, "diverged": 1, "failed": 1, "killed": 1,
               "aborted": 1} | EXIT_CODES          # aborted: a session its operator ended


def check_schema(version, where) -> int:
    """The schema version of a file (absent: 1); a newer one than this ilcbench reads is an
    :class:`~ilcbench.errors.EnvironmentFailure` naming ``where``."""
    if version is None:
        return 1
    try:
        version = int(version)
    except (TypeError, ValueError):
        raise EnvironmentFailure(f"{where}: damaged (schema_version {version!r} is not a "
                                 f"number)") from None
    if version > SCHEMA_VERSION:
        from ..version import __version__

        raise EnvironmentFailure(
            f"{where}: written with run-directory schema {version}, newer than this ilcbench "
            f"({__version__}) reads (up to {SCHEMA_VERSION}); upgrade ilcbench to read it")
    return version

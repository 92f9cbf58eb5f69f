"""A learning session on a machine: ilcbench writes each trial's input, the machine runs it
and logs it, ilcbench ingests the log, learns, gates the next input and keeps the record.

    s = Session.start("configs/machine_rehearsal.yaml", out="results/rig")
    t, u = s.next_input()                  # what to send: on the grid, one column per input
    ...                                    # run the trial on the machine, log it
    s.record("trial_0.csv", note="cold start")     # or s.record_arrays(t_log, y_log)
    s.reject(3, "a door was opened")       # an outlier: kept, excluded from learning
    s.result                               # the usual Result (metrics, figures, report)

The session directory is a run directory (``spec.yaml``, ``meta.json`` with status
``waiting for trial K``, ``summary.json``, ``metrics.csv`` with an ``accepted`` column,
``trials.h5``), so ``ilcbench report``, ``load_result``, the figures and ``check`` work
unchanged. Besides: ``session.json`` (the ledger: every trial, its log, alignment, gates,
note, accepted or not; the one file a command commits by renaming it into place),
``notebook.csv`` (the lab notebook, derived from the ledger), ``next_input.csv`` (and
``.npy``), ``inputs/`` (every input sent, by trial) and ``logs/`` (each raw log copied in,
named with its hash).

Crash safety: a command holds the directory's lock (a second ``record`` at once is refused);
it writes the new data first (the log's copy, the trial's row of ``trials.h5`` without
counting it, the next input's file), then commits ``session.json``, then derives the small
files. Killed at any moment, the session is as it was before the command or after it; the
next command trims what was not committed and derives the small files again.

Learning from the last *accepted* trial: the next input is the law's update of the input
sent in that trial and the error measured then, u_{k+1} = law(u_j, e_j); rejecting it
recomputes the pending input from the accepted trial before (or u_0). A trial's rates are
differences of its logged outputs; a mechanical model's state comes from its logged
positions. Laws with extra experiments per iteration (probes) or an on-line part cannot run
on a machine and are refused at ``start``.
"""

from __future__ import annotations

import datetime as dt
import json
import os
from pathlib import Path

import numpy as np

from ..errors import UsageError
from ..rundir import layout
from ..rundir.writer import copy_atomic
from .gates import GateRefused, apply
from .ingest import LogError, ingest, read_log, sha256
from .trial import LoggedTrial, measured, write_input, write_log  # noqa: F401

NOTEBOOK_COLUMNS = ("trial", "accepted", "recorded_at", "note", "max_error", "rms_error",
                    "log", "log_sha256", "input", "input_sha256", "basis", "t0", "alignment",
                    "resampling", "gates", "rejected_why")


# what every command reads of the ledger (session.json), checked before it is used
LEDGER = {"planned": int, "trials": list, "pending": (dict, type(None)),
          "refused": (dict, type(None))}
ENTRY = ("trial", "accepted", "input", "log_sha256", "metrics")


def _ledger_problem(ledger: dict) -> str:
    """What is wrong with a ledger's shape, or ''."""
    for key, kind in LEDGER.items():
        if key not in ledger:
            return f"no '{key}'"
        if not isinstance(ledger[key], kind) or isinstance(ledger[key], bool):
            return f"'{key}' is {type(ledger[key]).__name__}"
    for entry in ledger["trials"]:
        if not isinstance(entry, dict) or any(k not in entry for k in ENTRY):
            return "a trial's entry is incomplete"
    pending = ledger["pending"]
    if pending is not None and not isinstance(pending.get("input"), str):
        return "the pending input is not named"
    return ""


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


class Session:
    """A session directory (see the module's text). ``Session(path)`` opens one."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not (self.path / layout.SESSION).exists():
            raise UsageError(f"{self.path}: not a session directory (no {layout.SESSION}); "
                             f"start one with `ilcbench session start SPEC --out DIR`")
        self._exp = None

    # --- starting ---------------------------------------------------------------------------
    @classmethod
    def start(cls, spec, out: str | Path | None = None, overrides=(),
              results_root: str | Path = "results", argv=None, experiment=None) -> Session:
        """A new session of ``spec`` in ``out`` (must not exist or be empty; default
        ``results_root/<name>/session-<UTC time>``): the first input is written.
        ``experiment``: ``spec`` already prepared (as :func:`ilcbench.runner.prepare` does)."""
        from ..rundir.writer import TrialWriter, campaign_directory, write_atomic, write_json
        from ..runner import _spec_header, prepare, run_metadata

        exp = experiment if experiment is not None else prepare(spec, list(overrides))
        _check_law(exp)
        from .gates import check

        check(exp.spec.safety, list(exp.plant.input_names), list(exp.plant.output_names),
              exp.machine is not None and exp.machine.model is not None)
        out = campaign_directory(None if out is None else Path(out), exp.spec.name, "session",
                                 root=results_root)
        (out / layout.INPUTS).mkdir(exist_ok=True)
        (out / layout.LOGS).mkdir(exist_ok=True)
        (out / layout.PLOTS).mkdir(exist_ok=True)
        write_atomic(out / layout.SPEC, _spec_header(spec, list(overrides)) + exp.spec.to_yaml())
        plant = exp.plant
        dims = {"u": plant.nu, "u_fb": plant.nu, "y": plant.ny, "e": plant.ny, "x": plant.nx}
        from ..rundir.reader import channel_info

        info = channel_info(exp)
        TrialWriter(out / layout.TRIALS, exp.t, exp.yd, dims,
                    {"spec": exp.spec.to_yaml(), "output_channels": info["output_channels"],
                     "input_channels": info["input_channels"],
                     "state_channels": info["state_channels"],
                     "tracked_channels": info["tracked_channels"],
                     "units": json.dumps(plant.units), "h": exp.engine.h},
                    units=plant.units).close()
        meta = run_metadata(argv, exp.spec, spec) | {
            "start": _now(), "channels": info, "warnings": exp.warnings, "kind": "session",
            "interpolation": exp.law.interpolation}
        write_json(out / layout.META, meta)
        session = cls.__new__(cls)
        session.path, session._exp = out, exp
        u0 = exp.law.initial_drive()[:, :plant.nu]
        pending = session._write_input(0, u0)
        ledger = {"schema_version": layout.SCHEMA_VERSION, "planned": exp.spec.iterations + 1,
                  "trials": [], "pending": pending | {"basis": None}, "refused": None,
                  "created": _now()}
        session._commit(ledger)
        session._derive(ledger)
        return session

    # --- reading ----------------------------------------------------------------------------
    @property
    def experiment(self):
        """The session's experiment, built again from its ``spec.yaml`` (the law, the
        reference on the grid, the model if any)."""
        if self._exp is None:
            from ..runner import prepare

            self._exp = prepare(self.path / layout.SPEC)
        return self._exp

    def ledger(self) -> dict:
        from ..errors import EnvironmentFailure
        from ..rundir.reader import read_json

        ledger = read_json(self.path / layout.SESSION)
        layout.check_schema(ledger.get("schema_version"), self.path / layout.SESSION)
        problem = _ledger_problem(ledger)
        if problem:
            raise EnvironmentFailure(f"{self.path / layout.SESSION}: damaged ({problem})")
        return ledger

    def next_input(self) -> tuple[np.ndarray, np.ndarray]:
        """(t, u) of the next trial: the grid's times and the input per channel, (N+1, nu).
        Between samples the machine holds or interpolates it as the law says
        (``meta.json``'s ``interpolation``)."""
        ledger = self.ledger()
        if ledger["pending"] is None:
            raise UsageError(f"{self.path}: the session is complete "
                             f"({ledger['planned']} trials)")
        return self.experiment.t.copy(), self._read_input(ledger["pending"]["input"])

    @property
    def result(self):
        """The session as a :class:`~ilcbench.result.Result` (what ``load_result`` gives)."""
        from ..result import Result

        return Result.from_dir(self.path)

    def status(self, repair: bool = True) -> dict:
        """Trials recorded and accepted, the last error, what the session waits for;
        ``repair``: first undo what a killed command left (under the lock)."""
        if repair:
            with self._locked():
                ledger = self.ledger()
                self._sync(ledger)
        else:
            ledger = self.ledger()
        trials = ledger["trials"]
        accepted = [t for t in trials if t["accepted"]]
        return {"path": str(self.path), "status": _status(ledger), "trials": len(trials),
                "accepted": len(accepted), "planned": ledger["planned"],
                "e_first": accepted[0]["metrics"]["max_error"] if accepted else None,
                "e_last": accepted[-1]["metrics"]["max_error"] if accepted else None,
                "refused": ledger.get("refused"),
                "next_input": str(self.path / layout.NEXT_INPUT)
                if ledger["pending"] else None}

    # --- recording --------------------------------------------------------------------------
    def record(self, log, y=None, u=None, *, note: str = "", align: str = "xcorr",
               trigger: str | None = None, time_column: str | None = None,
               force: bool = False) -> dict:
        """Ingest one logged trial, learn, gate and write the next input; the new trial's
        ledger entry. ``log`` is a file, or the log's times with ``y`` (and ``u``) as
        arrays (:meth:`record_arrays`). A gate that refuses raises
        :class:`~ilcbench.machine.gates.GateRefused` once the trial is recorded."""
        if y is not None:
            return self.record_arrays(log, y, u, note=note, align=align, trigger=trigger,
                                      force=force)
        with self._locked():
            ledger = self.ledger()
            self._sync(ledger)
            pending = ledger["pending"]
            if pending is None:
                raise UsageError(f"{self.path}: the session is complete "
                                 f"({ledger['planned']} trials); start a new one")
            log = read_log(log, time_column)
            for t in ledger["trials"]:
                if t["log_sha256"] == log.sha256:
                    raise LogError(f"{log.path}: already recorded as trial {t['trial']} "
                                   f"({t['log']}); a log is recorded once")
            exp = self.experiment
            k = pending["trial"]
            sent = self._read_input(pending["input"])
            previous = self._last_accepted(ledger)
            prev_y = self._stored(previous, ledger)["y"] if previous is not None else None
            model = exp.machine is not None and exp.machine.model is not None
            predicted = simulate_model(exp, sent) if model else None
            got = ingest(log, exp.t, list(exp.plant.output_names),
                         list(exp.plant.input_names), exp.plant.units, sent=sent,
                         previous=prev_y, align=align, trigger=trigger, predicted=predicted,
                         hold=exp.law.interpolation == "hold")
            stale = self._stale_input(ledger, got.u, sent)
            if stale and not force:
                raise LogError(f"{log.path}: {stale}: the rig did not play "
                               f"{pending['input']}; play it and record that log (or --force)")
            copy = self.path / layout.LOGS / f"trial_{k:03d}-{log.sha256[:12]}" \
                f"{log.path.suffix.lower()}"
            copy_atomic(log.path, copy)
            m = measured(exp, got.y)
            row = exp.record(k, LoggedTrial(sent, exp), m, got.y).row
            entry = {"trial": k, "accepted": True, "note": note, "recorded_at": _now(),
                     "log": str(copy.relative_to(self.path)), "log_sha256": log.sha256,
                     "source": str(log.path), "input": pending["input"],
                     "input_sha256": pending["sha256"], "basis": pending["basis"],
                     "alignment": got.describe(), "notes": got.notes + [stale] * bool(stale),
                     "metrics": row, "gates": [], "rejected_why": ""}
            self._append_trajectory(k, sent, got.y, m)
            trials = ledger["trials"] + [entry]
            ledger = dict(ledger, trials=trials, refused=None)
            error = None
            if len(trials) >= ledger["planned"]:
                ledger["pending"] = None
            else:
                before = previous["metrics"]["max_error"] if previous is not None else None
                try:
                    ledger["pending"], entry["gates"] = self._next(
                        ledger, entry, sent, (row["max_error"], before), force,
                        model_sent=predicted)
                except GateRefused as exc:
                    entry["gates"] = exc.decisions
                    ledger["pending"] = dict(pending, trial=k + 1)
                    ledger["refused"] = {"trial": k, "why": str(exc)}
                    error = exc
            self._commit(ledger)
            self._derive(ledger)
            if error is not None:
                raise error
            return entry

    def record_arrays(self, t, y, u=None, note: str = "", **options) -> dict:
        """Record a trial logged in memory: times ``t`` (any clock), outputs ``y`` (rows,
        one column per output channel), optionally the input the machine applied ``u``."""
        exp = self.experiment
        columns = {"time": np.asarray(t, float)}
        y = np.asarray(y, float).reshape(len(columns["time"]), -1)
        for j, name in enumerate(exp.plant.output_names):
            columns[name] = y[:, j]
        if u is not None:
            u = np.asarray(u, float).reshape(len(columns["time"]), -1)
            for j, name in enumerate(exp.plant.input_names):
                columns[name] = u[:, j]
        path = self.path / layout.LOGS / f".memory-{os.getpid()}-{len(self.ledger()['trials'])}.csv"
        write_log(path, columns)
        try:
            return self.record(path, note=note, **options)
        finally:
            path.unlink(missing_ok=True)

    def reject(self, trial: int, why: str, force: bool = False) -> dict:
        """Exclude a recorded trial from learning (it stays on disk and in the report); if
        the pending input was learned from it, it is recomputed from the accepted trial
        before (or u_0)."""
        if not str(why).strip():
            raise UsageError("give the reason: --why TEXT")
        with self._locked():
            ledger = self.ledger()
            self._sync(ledger)
            trials = [dict(t) for t in ledger["trials"]]
            found = [t for t in trials if t["trial"] == trial]
            if not found:
                raise UsageError(f"{self.path}: no trial {trial} (recorded: "
                                 f"{', '.join(str(t['trial']) for t in trials) or 'none'})")
            entry = found[0]
            if not entry["accepted"]:
                raise UsageError(f"trial {trial} is already rejected ({entry['rejected_why']})")
            entry["accepted"], entry["rejected_why"] = False, str(why)
            ledger = dict(ledger, trials=trials)
            if (ledger.get("refused") or {}).get("trial") == trial:
                ledger["refused"] = None       # its gate's refusal went with it
            pending = ledger["pending"]
            if pending is not None and pending.get("basis") == trial:
                basis = self._last_accepted(ledger)
                k = pending["trial"]
                if basis is None:
                    u = self.experiment.law.initial_drive()[:, :self.experiment.plant.nu]
                    ledger["pending"] = self._write_input(k, u) | {"basis": None}
                else:
                    sent = self._read_input(basis["input"])
                    ledger["pending"], _ = self._next(ledger, basis, sent,
                                                      (basis["metrics"]["max_error"], None),
                                                      force, k)
                ledger["refused"] = None
            self._commit(ledger)
            self._derive(ledger)
            return entry

    # --- the learning step --------------------------------------------------------------------
    def _next(self, ledger, basis: dict, sent: np.ndarray, errors, force: bool,
              number: int | None = None, model_sent: np.ndarray | None = None):
        """(the pending input learned from trial ``basis``, the gates' decisions);
        ``model_sent``: the model's response to ``sent``, if already simulated."""
        exp = self.experiment
        stored = self._stored(basis, ledger)
        m = measured(exp, stored["y"])
        drive = exp.law.update(_drive(exp, sent), m)[:, :exp.plant.nu]
        predict = None
        if exp.machine is not None and exp.machine.model is not None:
            def predict(u):        # the measured output plus the model's response to the change
                base = model_sent if model_sent is not None else simulate_model(exp, sent)
                return stored["y"] + simulate_model(exp, u) - base
        gated = apply(exp.spec.safety, drive, sent, exp.engine.h, list(exp.plant.input_names),
                      list(exp.plant.output_names), errors, predict, force)
        k = basis["trial"] + 1 if number is None else number
        return self._write_input(k, gated.u) | {"basis": basis["trial"]}, gated.decisions

    # --- files ------------------------------------------------------------------------------
    def _write_input(self, k: int, u: np.ndarray) -> dict:
        path = self.path / layout.INPUTS / f"input_{k:03d}.csv"
        write_input(path, self.experiment.t, u, list(self.experiment.plant.input_names))
        return {"trial": k, "input": str(path.relative_to(self.path)),
                "sha256": sha256(path)}

    def _stale_input(self, ledger, logged: np.ndarray | None, sent: np.ndarray) -> str:
        """Why the logged input says the rig played the last trial's input again instead
        of the one sent (clearly closer to it: half the distance or less), or ''. ILC
        learns from the input it sent: a trial run with another teaches the wrong step."""
        if logged is None or not ledger["trials"]:
            return ""
        last = ledger["trials"][-1]
        before = self._read_input(last["input"])
        scale = float(np.linalg.norm(sent)) or 1.0
        to_sent, to_before = (float(np.linalg.norm(logged - u)) / scale for u in (sent, before))
        if to_before >= 0.5 * to_sent:
            return ""
        return (f"the logged input is trial {last['trial']}'s input (relative distance "
                f"{to_before:.3g}) rather than the one sent for this trial ({to_sent:.3g})")

    def _read_input(self, rel: str) -> np.ndarray:
        import pandas as pd

        from ..errors import EnvironmentFailure

        try:
            frame = pd.read_csv(self.path / rel)
            return frame[list(self.experiment.plant.input_names)].to_numpy(float)
        except FileNotFoundError:
            raise EnvironmentFailure(f"{self.path / rel}: missing (the input the ledger "
                                     "names; the session directory is damaged)") from None
        except (KeyError, ValueError) as exc:
            raise EnvironmentFailure(f"{self.path / rel}: damaged ({type(exc).__name__}: "
                                     f"{exc})") from None

    def _last_accepted(self, ledger) -> dict | None:
        return next((t for t in reversed(ledger["trials"]) if t["accepted"]), None)

    def _stored(self, entry: dict, ledger: dict) -> dict:
        """A recorded trial's trajectories from trials.h5 (its row: its place in the
        ledger's trials)."""
        import h5py

        row = next(i for i, t in enumerate(ledger["trials"]) if t["trial"] == entry["trial"])
        with h5py.File(self.path / layout.TRIALS, "r", locking=False) as f:
            grp = f[layout.ITERATIONS]
            return {name: grp[name][row] for name in ("u", "y", "e")}

    def _append_trajectory(self, k: int, u, y, m) -> None:
        """Trial k's row in trials.h5, not yet counted (``iterations_completed`` is set once
        the ledger is committed)."""
        import h5py

        with h5py.File(self.path / layout.TRIALS, "a", locking=False) as f:
            count = int(f.attrs.get("iterations_completed", 0))
            rows = {"u": u, "u_fb": np.zeros_like(u), "y": y, "e": m.e, "x": m.x}
            for name, value in rows.items():
                ds = f[layout.ITERATIONS][name]
                ds.resize(count + 1, axis=0)
                ds[count] = np.asarray(value, float).reshape(ds.shape[1:])
            for index in layout.index_datasets(f):
                index.resize(count + 1, axis=0)
                index[count] = k
            f.flush()

    def _commit(self, ledger: dict) -> None:
        from ..rundir.writer import write_json

        ledger["updated"] = _now()
        write_json(self.path / layout.SESSION, ledger)

    def _sync(self, ledger: dict) -> None:
        """Undo what a killed command did not commit; derive the small files again."""
        import h5py

        count = len(ledger["trials"])
        with h5py.File(self.path / layout.TRIALS, "a", locking=False) as f:
            for ds in layout.row_datasets(f):
                if ds.shape[0] > count:
                    ds.resize(count, axis=0)      # its count is set again in _derive
        keep = {t["log"] for t in ledger["trials"]}
        for stale in (self.path / layout.LOGS).iterdir():
            rel = str(stale.relative_to(self.path))
            if rel not in keep and not stale.name.startswith(".memory-"):
                stale.unlink(missing_ok=True)
        self._derive(ledger)

    def _derive(self, ledger: dict) -> None:
        """metrics.csv, notebook.csv, summary.json, meta.json and next_input from the
        ledger, each written whole and renamed into place."""
        import h5py

        from ..rundir.writer import csv_line, write_atomic, write_json
        from ..simulation.metrics import judged_column, metric_names, summarize

        exp = self.experiment
        trials = ledger["trials"]
        with h5py.File(self.path / layout.TRIALS, "a", locking=False) as f:
            f.attrs["iterations_completed"] = len(trials)
        names = metric_names(exp.channels, exp.tracked)
        lines = [",".join([*names, "accepted"]) + "\n"]
        lines += [csv_line([*(t["metrics"].get(n, float("nan")) for n in names),
                            int(t["accepted"])])
                  for t in trials]
        write_atomic(self.path / layout.METRICS, "".join(lines), durable=False)
        write_notebook(self.path / layout.NOTEBOOK, trials)
        accepted = [t["metrics"] for t in trials if t["accepted"]]
        on = exp.spec.metrics.monotone_on
        judged = judged_column(on)
        summary = summarize(np.asarray([m["max_error"] for m in accepted]), _status(ledger),
                            None, exp.spec.metrics.monotone_tolerance, exp.spec.stop.tolerance,
                            [m.get(judged, m["max_error"]) for m in accepted], on)
        summary |= {"trials_recorded": len(trials), "trials_accepted": len(accepted),
                    "rejected": [t["trial"] for t in trials if not t["accepted"]]}
        write_json(self.path / layout.SUMMARY, summary, durable=False)
        from ..rundir.reader import read_json

        meta = read_json(self.path / layout.META)
        meta |= {"status": _status(ledger), "iterations_completed": len(trials),
                 "end": ledger.get("updated"),
                 "message": (ledger.get("refused") or {}).get("why", "")}
        write_json(self.path / layout.META, meta, durable=False)
        pending = ledger["pending"]
        target = self.path / layout.NEXT_INPUT
        if pending is None:
            target.unlink(missing_ok=True)
            (self.path / layout.NEXT_INPUT_NPY).unlink(missing_ok=True)
        elif not target.exists() or sha256(target) != pending["sha256"]:
            copy_atomic(self.path / pending["input"], target)
            u = self._read_input(pending["input"])
            tmp = self.path / f".next_input.{os.getpid()}.npy"
            np.save(tmp, np.column_stack([exp.t, u]))
            os.replace(tmp, self.path / layout.NEXT_INPUT_NPY)

    def _locked(self):
        from ..rundir.writer import DirectoryLock

        return DirectoryLock(self.path, "another session command is running on it; wait for "
                                        "it to finish")


def _status(ledger: dict) -> str:
    pending = ledger["pending"]
    return "completed" if pending is None else f"waiting for trial {pending['trial']}"


def _check_law(exp) -> None:
    law, plant = exp.law, exp.plant
    if law.probes:
        raise UsageError(f"law '{law.kind}' runs {law.probes} extra experiment(s) per "
                         f"iteration: not on a machine session (use it in simulation)")
    if law.drive_width != plant.nu:
        raise UsageError(f"law '{law.kind}' has an on-line part that runs inside the "
                         f"simulated trial: not on a machine session")
    if plant.mechanical:
        have = {(idx, order) for _, idx, order in plant.layout}
        missing = [plant.position_names[i] for i in range(plant.npos) if (i, 0) not in have]
        if missing:
            raise UsageError(f"a mechanical model needs every position logged; "
                             f"{', '.join(missing)} is not an output")


def _drive(exp, u):
    return np.asarray(u, float).reshape(len(exp.t), exp.plant.nu)


def simulate_model(exp, u: np.ndarray) -> np.ndarray:
    """The model's outputs for the input u (noise-free, from the nominal initial state)."""
    plant = exp.plant
    dist = exp.exogenous if exp.exogenous is not None else np.zeros((exp.engine.N, plant.nx))
    data = exp.engine.run(_drive(exp, u), exp.x0, dist)
    if not data.ok:
        return np.full((len(exp.t), plant.ny), np.inf)
    return plant.outputs(plant.positions(data.x, data.xdot, data.u + data.u_fb,
                                         plant.p_true))[0]


def write_notebook(path: Path, trials: list[dict]) -> None:
    import csv
    import io

    from ..rundir.writer import write_atomic

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(NOTEBOOK_COLUMNS)
    for t in trials:
        a = t["alignment"]
        writer.writerow([t["trial"], int(t["accepted"]), t["recorded_at"], t["note"],
                         repr(t["metrics"]["max_error"]), repr(t["metrics"]["rms_error"]),
                         t["log"], t["log_sha256"], t["input"], t["input_sha256"],
                         "" if t["basis"] is None else t["basis"], repr(a["t0"]),
                         a["alignment"], a["resampling"],
                         "; ".join(g["text"] for g in t["gates"]), t["rejected_why"]])
    write_atomic(path, buffer.getvalue(), durable=False)

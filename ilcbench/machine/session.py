"""A learning session on a machine: ilcbench writes each trial's input, the machine runs it
and logs it, ilcbench ingests the log, learns, gates the next input and keeps the record.

    s = Session.start("configs/machine_rehearsal.yaml", out="results/rig")
    t, u = s.next_input()                  # what to send: on the grid, one column per input
    ...                                    # run the trial on the machine, log it
    s.record("trial_0.csv", note="cold start")     # or s.record_arrays(t_log, y_log, u_log)
    s.reject(3, "a door was opened")       # an outlier: kept, excluded from learning
    s.accept(3, "it was fine")             # ... and back in
    s.extend(5)                            # five more accepted trials planned
    s.end("the belt broke", failed=True)   # or a session completes its planned trials
    s.result                               # the usual Result (metrics, figures, report)

The session directory is a run directory (``spec.yaml``, ``meta.json`` with status
``waiting for trial K``, ``summary.json``, ``metrics.csv`` with an ``accepted`` column,
``trials.h5``), so ``ilcbench report``, ``load_result``, the figures and ``check`` work
unchanged. Besides: ``session.json`` (the ledger, :mod:`.ledger`: append-only entries and the
head; the one file a command commits by renaming it into place), ``notebook.csv`` (the lab
notebook, derived from the ledger), ``next_input.csv`` (and ``.npy``), ``inputs/`` (every
input written, by trial) and ``logs/`` (each raw log copied in, named with its hash).

The plan counts accepted trials: ``iterations: 12`` plans 13 accepted trials (0 to 12), a
rejected trial uses none of them, and ``extend`` plans more. The trial's start and the
error come from the machine's own clock (:mod:`.ingest`); the learning step is
:mod:`.learning`; the gates are :mod:`.gates`.

Crash safety: a command holds the directory's lock (a second ``record`` at once is refused);
it writes the new data first (the log's copy, the trial's row of ``trials.h5``, the next
input's file), then commits ``session.json``, then derives the small files. Killed at any
moment, the session is as it was before the command or after it; the next command trims
what was not committed and derives the small files again.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from ..errors import UsageError
from ..rundir import layout
from ..rundir.writer import copy_atomic
from .gates import GateRefused
from .ingest import LogError, read_log, same_samples, sha256
from .learning import first_input, learn, measure, simulate_model  # noqa: F401
from .ledger import Ledger, now
from .trial import LoggedTrial, measured, write_input, write_log  # noqa: F401

NOTEBOOK_COLUMNS = ("trial", "accepted", "recorded_at", "note", "max_error", "rms_error",
                    "log", "log_sha256", "input", "input_sha256", "basis", "t0", "alignment",
                    "resampling", "gates", "rejected_why")
# the files ilcbench writes into logs/ and inputs/ (anything else there is the operator's)
OWN_LOG = re.compile(r"^trial_\d{3,}-[0-9a-f]{12}\.[a-z0-9]+$|^\.memory-\d+-\d+\.csv$")
OWN_TMP = re.compile(r"^\..*\.tmp[^/]*$")
STALE_TRIALS = 3       # a log holding one of the inputs of this many trials before is named


class Session:
    """A session directory (see the module's text). ``Session(path)`` opens one."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not (self.path / layout.SESSION).exists():
            raise UsageError(f"{self.path}: not a session directory (no {layout.SESSION}); "
                             f"start one with `ilcbench session start SPEC --out DIR`")
        self._exp = None

    def __repr__(self) -> str:
        return f"Session({str(self.path)!r})"

    # --- starting ---------------------------------------------------------------------------
    @classmethod
    def start(cls, spec, out: str | Path | None = None, overrides=(),
              results_root: str | Path = "results", argv=None, experiment=None) -> Session:
        """A new session of ``spec`` in ``out`` (must not exist or be empty; default
        ``results_root/<name>/session-<UTC time>``): the first input, gated, is written.
        ``experiment``: ``spec`` already prepared (as :func:`ilcbench.runner.prepare` does).
        A first input that a refusing gate refuses is :class:`GateRefused`, before any
        directory is made."""
        from ..rundir.writer import TrialWriter, campaign_directory, write_atomic, write_json
        from ..runner import _spec_header, prepare, run_metadata
        from .gates import check

        exp = experiment if experiment is not None else prepare(spec, list(overrides))
        _check_law(exp)
        check(exp.spec.safety, list(exp.plant.input_names), list(exp.plant.output_names),
              exp.machine is not None and exp.machine.model is not None)
        gated = first_input(exp)
        out = campaign_directory(None if out is None else Path(out), exp.spec.name, "session",
                                 root=results_root)
        for folder in (layout.INPUTS, layout.LOGS, layout.PLOTS):
            (out / folder).mkdir(exist_ok=True)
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
            "start": now(), "channels": info, "warnings": exp.warnings, "kind": "session",
            "interpolation": exp.law.interpolation}
        write_json(out / layout.META, meta)
        session = cls.__new__(cls)
        session.path, session._exp = out, exp
        pending = session._write_input(0, gated.u) | {"basis": None,
                                                      "gates": gated.decisions}
        ledger = Ledger.new(exp.spec.iterations + 1, pending, layout.SCHEMA_VERSION)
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

    def _load(self) -> Ledger:
        from ..rundir.reader import read_json

        data = read_json(self.path / layout.SESSION)
        layout.check_schema(data.get("schema_version") if isinstance(data, dict) else None,
                            self.path / layout.SESSION)
        return Ledger.from_dict(data, self.path / layout.SESSION)

    def ledger(self) -> dict:
        """The ledger: its head (``planned``, ``pending``, ``refused``, ``status``,
        ``reason``), its ``entries`` and the ``trials`` they leave (each with
        ``accepted``)."""
        return self._load().view()

    def next_input(self) -> tuple[np.ndarray, np.ndarray]:
        """(t, u) of the next trial: the grid's times and the input per channel, (N+1, nu).
        Between samples the machine holds or interpolates it as the law says
        (``meta.json``'s ``interpolation``)."""
        ledger = self._load()
        _no_input(self.path, ledger)
        return self.experiment.t.copy(), self._offered(ledger)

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
                ledger = self._load()
                self._sync(ledger)
        else:
            ledger = self._load()
        trials, accepted = ledger.trials, ledger.accepted()
        return {"path": str(self.path), "status": ledger.describe(),
                "reason": ledger.head.get("reason", ""), "trials": len(trials),
                "accepted": len(accepted), "planned": ledger.planned,
                "e_first": accepted[0]["metrics"]["max_error"] if accepted else None,
                "e_last": accepted[-1]["metrics"]["max_error"] if accepted else None,
                "refused": ledger.head.get("refused"),
                "next_input": str(self.path / layout.NEXT_INPUT)
                if ledger.pending else None}

    # --- recording --------------------------------------------------------------------------
    def record(self, log, y=None, u=None, *, note: str = "", align: str | None = None,
               trigger: str | None = None, t0: float | None = None,
               time_column: str | None = None, force: bool = False) -> dict:
        """Ingest one logged trial, learn, gate and write the next input; the new trial's
        ledger entry. ``log`` is a file, or the log's times with ``y`` (and ``u``) as
        arrays (:meth:`record_arrays`). ``align``, ``trigger``, ``t0``: where the trial
        starts on the log's clock (over the spec's ``plant.log``; :mod:`.ingest`). A gate
        that refuses, or outputs that are not plausible, raise
        :class:`~ilcbench.machine.gates.GateRefused` once the trial is recorded."""
        if y is not None:
            return self.record_arrays(log, y, u, note=note, align=align, trigger=trigger,
                                      t0=t0, force=force)
        from .learning import clock

        with self._locked():
            ledger = self._load()
            self._sync(ledger)
            pending = _no_input(self.path, ledger)
            exp = self.experiment
            spec_log = getattr(exp.machine.spec, "log", None) if exp.machine else None
            log = read_log(log, time_column or getattr(spec_log, "time", None))
            content = log.content([*exp.plant.output_names, *exp.plant.input_names])
            notes = []
            for t in ledger.records:
                if t["log_sha256"] == log.sha256 or same_samples(t.get("content"), content):
                    same = "the same file" if t["log_sha256"] == log.sha256 else \
                        "the same samples (in another file or format)"
                    if not force or t["log_sha256"] == log.sha256:
                        raise LogError(f"{log.path}: {same} as trial {t['trial']} "
                                       f"({t['log']}); a trial is recorded once"
                                       + ("" if t["log_sha256"] == log.sha256 else
                                          " (--force if it really is a new trial)"))
                    notes.append(f"{same} as trial {t['trial']}: recorded with --force")
            k = pending["trial"]
            sent = self._read_input(pending)
            previous = [(f"trial {t['trial']}", self._read_input(t))     # the last few
                        for t in ledger.records[-STALE_TRIALS:]]
            got = measure(exp, log, k, sent, clock(exp, align, trigger, t0), previous, force)
            copy = self.path / layout.LOGS / f"trial_{k:03d}-{log.sha256[:12]}" \
                f"{log.path.suffix.lower()}"
            copy_atomic(log.path, copy)
            previous = ledger.last_accepted()
            self._append_trajectory(ledger, k, sent, got.y)
            entry = ledger.append(
                "record", trial=k, note=note, recorded_at=now(),
                log=str(copy.relative_to(self.path)), log_sha256=log.sha256, content=content,
                source=str(log.path), input=pending["input"], input_sha256=pending["sha256"],
                basis=pending["basis"], alignment=got.aligned.describe(),
                notes=got.aligned.notes + notes, metrics=got.row,
                gates=[])
            refused = None
            if got.implausible:
                ledger.append("reject", trial=k, why=f"not plausible: {got.implausible}")
                self._replan(ledger, None, force)       # the pending input stays
                refused = GateRefused(f"trial {k}'s outputs are not plausible: "
                                      f"{got.implausible}; the trial is recorded and "
                                      f"rejected, nothing is learned from it", [])
            else:
                before = previous["metrics"]["max_error"] if previous is not None else None
                try:
                    entry["gates"] = self._replan(ledger, (got.row["max_error"], before),
                                                  force, model_sent=got.predicted)
                except GateRefused as exc:
                    entry["gates"], refused = exc.decisions, exc
                    self._refuse(ledger, k, exc)
            self._commit(ledger)
            self._derive(ledger)
            if refused is not None:
                raise refused
            return ledger.trial(k)

    def record_arrays(self, t, y, u=None, note: str = "", **options) -> dict:
        """Record a trial logged in memory: times ``t`` (any clock, (n,)), outputs ``y``
        ((n, outputs), or (n,) for one output), optionally the input the machine applied
        ``u`` ((n, inputs))."""
        exp = self.experiment
        time = _column(t, "t", None, None)
        columns = {"time": time[:, 0]}
        for name, values, names in (("y", y, exp.plant.output_names),
                                    ("u", u, exp.plant.input_names)):
            if values is None:
                continue
            values = _column(values, name, len(time), names)
            columns |= {n: values[:, j] for j, n in enumerate(names)}
        n = len(self._load().records)
        path = self.path / layout.LOGS / f".memory-{os.getpid()}-{n}.csv"
        write_log(path, columns)
        try:
            return self.record(path, note=note, **options)
        finally:
            path.unlink(missing_ok=True)

    def reject(self, trial: int, why: str, force: bool = False) -> dict:
        """Exclude a recorded trial from learning (it stays on disk and in the report); if
        the pending input was learned from it, it is learned again from the accepted trial
        before (or is u_0 again), through the gates."""
        if not str(why).strip():
            raise UsageError("give the reason: --why TEXT")
        with self._locked():
            ledger = self._load()
            self._sync(ledger)
            entry = self._trial(ledger, trial)
            if not entry["accepted"]:
                raise UsageError(f"trial {trial} is already rejected ({entry['rejected_why']})")
            ledger.append("reject", trial=trial, why=str(why))
            if (ledger.head.get("refused") or {}).get("trial") == trial:
                ledger.head["refused"] = None       # its gate's refusal went with it
            self._change(ledger, None, force)
            return ledger.trial(trial)

    def accept(self, trial: int, why: str = "", force: bool = False) -> dict:
        """Take a rejected trial back into learning; if it is now the last accepted trial,
        the pending input is learned from it (through the gates, its growth guard
        included)."""
        with self._locked():
            ledger = self._load()
            self._sync(ledger)
            entry = self._trial(ledger, trial)
            if entry["accepted"]:
                raise UsageError(f"trial {trial} is already accepted")
            if ledger.ended:
                raise _ended(self.path, ledger)
            before = [t for t in ledger.accepted() if t["trial"] < trial]
            ledger.append("accept", trial=trial, why=str(why))
            errors = (entry["metrics"]["max_error"],
                      before[-1]["metrics"]["max_error"] if before else None)
            self._change(ledger, errors, force)
            return ledger.trial(trial)

    def extend(self, trials: int, why: str = "") -> dict:
        """Plan ``trials`` more accepted trials; a completed session waits again, for the
        input learned from its last accepted trial. The status."""
        if int(trials) < 1:
            raise UsageError(f"extend by {trials}: give a number of trials, 1 or more")
        with self._locked():
            ledger = self._load()
            self._sync(ledger)
            if ledger.ended:
                raise _ended(self.path, ledger)
            ledger.head["planned"] = ledger.planned + int(trials)
            ledger.append("extend", by=int(trials), planned=ledger.planned, why=str(why))
            self._change(ledger, None, False)
        return self.status(repair=False)

    def end(self, why: str, failed: bool = False) -> dict:
        """End the session before its plan is done: ``aborted`` (or ``failed``), with the
        reason; no further input is offered. The status."""
        if not str(why).strip():
            raise UsageError("give the reason: --why TEXT")
        with self._locked():
            ledger = self._load()
            self._sync(ledger)
            if ledger.ended:
                raise _ended(self.path, ledger)
            status = "failed" if failed else "aborted"
            ledger.append("end", status=status, why=str(why))
            ledger.head |= {"status": status, "reason": str(why), "pending": None}
            self._commit(ledger)
            self._derive(ledger)
        return self.status(repair=False)

    # --- the plan -----------------------------------------------------------------------------
    def _change(self, ledger: Ledger, errors, force: bool) -> None:
        """After a reject, accept or extend: plan again, record a refusal, commit."""
        refused = None
        try:
            self._replan(ledger, errors, force)
        except GateRefused as exc:
            self._refuse(ledger, ledger.next_trial() - 1, exc)
            refused = exc
        self._commit(ledger)
        self._derive(ledger)
        if refused is not None:
            raise refused

    def _replan(self, ledger: Ledger, errors, force: bool, model_sent=None) -> list[dict]:
        """The head after the entries changed: completed once the planned trials are
        accepted; else the pending input is learned from the last accepted trial (or is
        u_0), unless it already is, or learning from that trial was refused and the refusal
        stands. The gates' decisions on a new pending input."""
        if ledger.ended:
            ledger.head["pending"] = None
            return []
        if ledger.complete:
            ledger.head |= {"pending": None, "status": "completed", "refused": None,
                            "reason": f"{len(ledger.accepted())} of {ledger.planned} "
                                      f"planned trials accepted"}
            return []
        ledger.head |= {"status": "open", "reason": ""}
        basis = ledger.last_accepted()
        number = ledger.next_trial()
        pending = ledger.pending
        want = None if basis is None else basis["trial"]
        refused = ledger.head.get("refused")
        standing = refused is not None and refused.get("trial") == want
        if pending is not None and (pending.get("basis") == want or standing):
            ledger.head["pending"] = dict(pending, trial=number)
            return []
        exp = self.experiment
        if basis is None:
            gated = first_input(exp)
        else:
            sent = self._read_input(basis)
            y = self._stored(ledger, basis)["y"]
            gated = learn(exp, y, sent, errors or (basis["metrics"]["max_error"], None),
                          force, model_sent if errors is not None else None)
        ledger.head["pending"] = self._write_input(number, gated.u) | {
            "basis": want, "gates": gated.decisions}
        ledger.head["refused"] = None
        return gated.decisions

    def _refuse(self, ledger: Ledger, trial: int, exc: GateRefused) -> None:
        """A gate refused the input learned from ``trial``: the pending input stays as it
        was (renumbered for the next trial), and the refusal is an entry and the head's."""
        ledger.append("refusal", trial=trial, why=str(exc), gates=exc.decisions)
        ledger.head["refused"] = {"trial": trial, "why": str(exc)}
        if ledger.pending is not None:
            ledger.head["pending"] = dict(ledger.pending, trial=ledger.next_trial())

    # --- files ------------------------------------------------------------------------------
    def _write_input(self, k: int, u: np.ndarray) -> dict:
        """A new input file for trial k: ``input_KKK.csv``, or ``input_KKK-2.csv`` ... where
        one was written for trial k before (learned again after a reject): none is
        overwritten, every input written is kept."""
        folder = self.path / layout.INPUTS
        path, n = folder / f"input_{k:03d}.csv", 1
        while path.exists():
            n += 1
            path = folder / f"input_{k:03d}-{n}.csv"
        write_input(path, self.experiment.t, u, list(self.experiment.plant.input_names))
        return {"trial": k, "input": str(path.relative_to(self.path)),
                "sha256": sha256(path)}

    def _read_input(self, entry: dict) -> np.ndarray:
        """The input a ledger entry names (an input file the session wrote, inside the
        session directory)."""
        import pandas as pd

        from ..errors import EnvironmentFailure

        path = (self.path / entry["input"]).resolve()
        if path.parent != (self.path / layout.INPUTS).resolve():
            raise EnvironmentFailure(f"{self.path / layout.SESSION}: damaged (it names "
                                     f"{entry['input']}, not an input file of the session)")
        try:
            frame = pd.read_csv(path)
            return frame[list(self.experiment.plant.input_names)].to_numpy(float)
        except FileNotFoundError:
            raise EnvironmentFailure(f"{path}: missing (the input the ledger names; the "
                                     f"session directory is damaged)") from None
        except (KeyError, ValueError, UnicodeDecodeError) as exc:
            raise EnvironmentFailure(f"{path}: damaged ({type(exc).__name__}: "
                                     f"{exc})") from None

    def _trial(self, ledger: Ledger, trial: int) -> dict:
        entry = ledger.trial(trial)
        if entry is None:
            raise UsageError(f"{self.path}: no trial {trial} (recorded: "
                             f"{', '.join(str(t['trial']) for t in ledger.trials) or 'none'})")
        return entry

    def _stored(self, ledger: Ledger, entry: dict) -> dict:
        """A recorded trial's trajectories from trials.h5 (its row: its place among the
        ledger's records)."""
        from ..rundir.reader import read_trials

        row = next(i for i, t in enumerate(ledger.records) if t["trial"] == entry["trial"])
        data = read_trials(self.path / layout.TRIALS)
        return {name: data[name][row] for name in ("u", "y", "e")}

    def _append_trajectory(self, ledger: Ledger, k: int, u, y) -> None:
        """Trial k's row in trials.h5, after the rows of the trials the ledger records
        (the next command trims it if the ledger is not committed)."""
        from ..rundir.writer import TrialWriter

        m = measured(self.experiment, y)
        writer = TrialWriter.reopen(self.path / layout.TRIALS, len(ledger.records))
        try:
            writer.append(k, {"u": u, "u_fb": np.zeros_like(u), "y": y, "e": m.e, "x": m.x},
                          f"trial {k}")
        finally:
            writer.close()

    def _commit(self, ledger: Ledger) -> None:
        from ..rundir.writer import write_json

        ledger.head["updated"] = now()
        write_json(self.path / layout.SESSION, ledger.to_dict())

    def _sync(self, ledger: Ledger) -> None:
        """Undo what a killed command did not commit (a trials.h5 row, a log's copy, a
        temporary file of ilcbench's); derive the small files again. Files that ilcbench
        did not write are never touched."""
        from ..rundir.writer import TrialWriter

        TrialWriter.reopen(self.path / layout.TRIALS, len(ledger.records)).close()
        keep = {t["log"] for t in ledger.records}
        for folder in (layout.LOGS, layout.INPUTS):
            for stale in (self.path / folder).iterdir():
                name = stale.name
                ours = OWN_TMP.match(name) or (OWN_LOG.match(name) and
                                               not name.startswith(".memory-"))
                if ours and stale.is_file() and str(stale.relative_to(self.path)) not in keep:
                    stale.unlink(missing_ok=True)
        self._derive(ledger)

    def _derive(self, ledger: Ledger) -> None:
        """metrics.csv, notebook.csv, summary.json, meta.json and next_input from the
        ledger, each written whole and renamed into place."""
        from ..rundir.reader import read_json
        from ..rundir.writer import csv_line, write_atomic, write_json
        from ..simulation.metrics import judged_column, metric_names, summarize

        exp = self.experiment
        trials = ledger.trials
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
        status = ledger.describe()
        summary = summarize(np.asarray([m["max_error"] for m in accepted]), status,
                            None, exp.spec.metrics.monotone_tolerance, exp.spec.stop.tolerance,
                            [m.get(judged, m["max_error"]) for m in accepted], on)
        summary |= {"trials_recorded": len(trials), "trials_accepted": len(accepted),
                    "trials_planned": ledger.planned,
                    "rejected": [t["trial"] for t in trials if not t["accepted"]]}
        write_json(self.path / layout.SUMMARY, summary, durable=False)
        meta = read_json(self.path / layout.META)
        meta |= {"status": status, "iterations_completed": len(trials),
                 "end": ledger.head.get("updated"),
                 "message": ledger.head.get("reason") or
                 (ledger.head.get("refused") or {}).get("why", "")}
        write_json(self.path / layout.META, meta, durable=False)
        pending = ledger.pending
        target = self.path / layout.NEXT_INPUT
        if pending is None:
            target.unlink(missing_ok=True)
            (self.path / layout.NEXT_INPUT_NPY).unlink(missing_ok=True)
        elif not target.exists() or sha256(target) != pending["sha256"] or \
                not (self.path / layout.NEXT_INPUT_NPY).exists():
            u = self._offered(ledger)
            copy_atomic(self.path / pending["input"], target)
            tmp = self.path / f".next_input.{os.getpid()}.npy"
            np.save(tmp, np.column_stack([exp.t, u]))
            os.replace(tmp, self.path / layout.NEXT_INPUT_NPY)

    def _offered(self, ledger: Ledger) -> np.ndarray:
        """The pending input, as it may be offered to the machine: a file the session wrote,
        with the SHA-256 the ledger recorded, that passes the input gates as it stands
        (amplitude, rate and change from its basis' input, or from rest); anything else is
        a damaged session (EnvironmentFailure naming the file), never an input."""
        from ..errors import EnvironmentFailure
        from .gates import apply

        pending = ledger.pending
        source = self.path / pending["input"]
        u = self._read_input(pending)
        if sha256(source) != pending["sha256"]:
            raise EnvironmentFailure(f"{source}: changed since the session wrote it (its "
                                     f"SHA-256 is not the ledger's): not offered")
        exp, safety = self.experiment, self.experiment.spec.safety
        if safety is not None:
            basis = ledger.trial(pending["basis"]) if pending.get("basis") is not None \
                else None
            last = self._read_input(basis) if basis is not None else None
            own = safety.model_copy(update={"output": None, "growth": None})
            try:
                moved = float(np.max(np.abs(apply(
                    own, u, last, exp.engine.h, list(exp.plant.input_names),
                    list(exp.plant.output_names), (0.0, None)).u - u), initial=0.0))
                if moved > 1e-9 * max(1.0, float(np.max(np.abs(u), initial=0.0))):
                    raise GateRefused(f"a gate would clip it by {moved:.4g}", [])
            except GateRefused as exc:
                raise EnvironmentFailure(f"{source}: does not pass the gates as the session "
                                         f"would have written it ({exc}): not offered; the "
                                         f"session directory is damaged") from None
        return u

    def _locked(self):
        from ..rundir.writer import DirectoryLock

        return DirectoryLock(self.path, "another session command is running on it; wait for "
                                        "it to finish")


def _ended(path: Path, ledger: Ledger) -> UsageError:
    """What a command says to a session its operator has ended."""
    return UsageError(f"{path}: the session has ended ({ledger.status}: "
                      f"{ledger.head.get('reason', '')}); start a new one")


def _no_input(path: Path, ledger: Ledger) -> dict:
    """The pending input, or the UsageError that says why there is none."""
    if ledger.ended:
        raise _ended(path, ledger)
    if ledger.pending is None:
        if ledger.complete:
            raise UsageError(f"{path}: the session is complete ({len(ledger.accepted())} of "
                             f"{ledger.planned} planned trials accepted); `ilcbench session "
                             f"extend {path} N` plans more")
        raise UsageError(f"{path}: no input is offered: "
                         f"{(ledger.head.get('refused') or {}).get('why', 'refused')}")
    return ledger.pending


def _column(values, name: str, rows: int | None, names) -> np.ndarray:
    """``values`` as (rows, len(names)) floats (a 1-D array for one channel); the
    UsageError naming the shape expected for anything else."""
    width = 1 if names is None else len(names)
    what = "(n,)" if names is None else f"({rows}, {width})" + (f" or ({rows},)"
                                                                 if width == 1 else "")
    try:
        array = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise UsageError(f"record_arrays: {name} is not numbers (expected an array of shape "
                         f"{what})") from None
    if array.ndim == 1 and width == 1:
        array = array[:, None]
    if array.ndim != 2 or array.shape[1] != width or (rows is not None and
                                                      array.shape[0] != rows) or not len(array):
        channels = "" if names is None else f": rows of samples, a column per channel " \
                                            f"({', '.join(names)})"
        raise UsageError(f"record_arrays: {name} has shape {array.shape}, expected {what}"
                         f"{channels}")
    return array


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

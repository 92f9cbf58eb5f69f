"""The iteration loop: trial -> metrics -> observers -> stop rules -> learning update.

The loop owns no file. It produces a :class:`~ilcbench.result.Result` in memory and tells
its observers about each iteration: the run writer (:mod:`ilcbench.rundir.writer`) streams it to a
run directory, a keeper holds trajectories in memory, a progress bar counts. Every observer's
``finish`` is called in a ``finally``, whatever ended the loop: completion, divergence, a
failing law, Ctrl-C or SIGTERM (see :mod:`ilcbench.interrupts`).
"""

from __future__ import annotations

import time
from array import array
from dataclasses import dataclass

import numpy as np

from ..interrupts import Terminated, deferred_signals
from ..laws.base import LawContractError, NonFiniteUpdate
from ..result import Result
from .metrics import iteration_metrics, summarize


class ProbeDiverged(Exception):
    """A law's probe experiment blew up."""


@dataclass
class IterationRecord:
    """One completed iteration: its trajectories and its row of metrics."""

    i: int
    arrays: dict        # u (applied feed-forward), u_fb, y, e, x: each (N+1, n)
    row: dict


class Observer:
    """What the loop calls; subclasses override what they need."""

    def start(self, exp) -> None: ...

    def iteration(self, record: IterationRecord) -> None: ...

    def probe(self, record: IterationRecord) -> None:
        """A law's extra experiment on the plant after iteration ``record.i`` (model-free
        gradient ILC); its row's ``probe`` numbers it within the iteration."""

    def finish(self, result: Result) -> None: ...


class TrajectoryKeeper(Observer):
    """Keeps trajectories in memory (``ilcbench.simulate``), as the spec's ``storage`` says:
    every iteration, every K-th and the last, the first and the last, or none."""

    def __init__(self):
        self.iterations, self.arrays = [], {}

    def start(self, exp):
        self.select = exp.spec.storage.selector()

    def _keep(self, kept):
        for i, arrays in kept:
            self.iterations.append(i)
            for name, value in arrays.items():
                self.arrays.setdefault(name, []).append(value)

    def iteration(self, record):
        self._keep(self.select.offer(record.i, record.arrays))

    def finish(self, result):
        from ..rundir.reader import Trajectories

        self._keep(self.select.last())
        exp = result.experiment
        result.trials = Trajectories.from_experiment(
            exp, self.iterations, {k: np.stack(v) for k, v in self.arrays.items()})


def run_loop(exp, observers=(), progress=None, condition=None, timings=None) -> Result:
    spec = exp.spec
    timings = {"simulate_s": 0.0, "update_s": 0.0, "write_s": 0.0, "plot_s": 0.0,
               "reference_s": 0.0} | (timings or {})
    result = Result(spec=spec, experiment=exp, condition=condition, timings=timings,
                    warnings=list(exp.warnings))
    columns: dict[str, array] = {}
    status, message = "completed", ""
    probes = 0
    try:
        for obs in observers:
            obs.start(exp)
        drive = exp.law.initial_drive()
        t0 = time.perf_counter()
        exp.engine.ref  # noqa: B018 - the reference tabulated (once a run), timed apart
        timings["reference_s"] = time.perf_counter() - t0
        for i in range(spec.iterations + 1):
            t1 = time.perf_counter()
            data, m, y = exp.trial(i, drive)
            timings["simulate_s"] += time.perf_counter() - t1
            if m is None:
                status = "diverged"
                message = (f"iteration {i}: the state became non-finite or exceeded "
                           f"{1e100:g} at t = {exp.t[min(data.completed, len(exp.t) - 1)]:.4g} s"
                           f"; iterations 0..{i - 1} are kept")
                break
            record = _record(exp, i, data, m, y)
            row = record.row
            t2 = time.perf_counter()
            with deferred_signals():      # an iteration is stored whole, or not at all
                for obs in observers:
                    obs.iteration(record)
                for key, value in row.items():
                    columns.setdefault(key, array("d")).append(value)
            timings["write_s"] += time.perf_counter() - t2
            if progress is not None:
                progress(i, row)
            bound = spec.stop.divergence
            if not np.isfinite(row["max_error"]) or (bound is not None and
                                                     row["max_error"] > bound):
                status = "diverged"
                why = (f"exceeds the divergence bound {bound:g}" if bound is not None
                       and np.isfinite(row["max_error"]) else "is not finite")
                message = (f"iteration {i}: max error {row['max_error']:.4g} {why}; "
                           f"iterations 0..{i} are kept")
                break
            if spec.stop.tolerance is not None and row["max_error"] <= spec.stop.tolerance:
                message = f"iteration {i}: max error {row['max_error']:.4g} <= tolerance"
                break
            if i == spec.iterations:
                break
            t3 = time.perf_counter()
            for p in range(1, exp.law.probes + 1):      # the law's extra experiments
                pdata, pm, py = exp.trial((i, p), exp.law.probe_drive(data.u, m))
                if pm is None:
                    raise ProbeDiverged(f"iteration {i}: the law's probe experiment {p} "
                                        f"diverged; iterations 0..{i} are kept")
                exp.law.take_probe(pm)
                precord = _record(exp, i, pdata, pm, py, probe=p)
                with deferred_signals():
                    for obs in observers:
                        obs.probe(precord)
                probes += 1
            try:
                drive = exp.law.update(data.u, m)
            except NonFiniteUpdate as exc:
                status, message = "diverged", f"iteration {i}: {exc}; iterations 0..{i} are kept"
                break
            timings["update_s"] += time.perf_counter() - t3
    except KeyboardInterrupt:
        status = "interrupted"
        message = f"interrupted after {_count(columns)} completed iteration(s); all are kept"
    except Terminated:
        status = "terminated"
        message = f"terminated after {_count(columns)} completed iteration(s); all are kept"
    except LawContractError as exc:
        status, message = "failed", str(exc)
    except ProbeDiverged as exc:
        status, message = "diverged", str(exc)
    except Exception as exc:  # a bug, a plugin error or the disk: keep what we have, report
        status, message = "failed", _describe(exc)
    finally:
        result.columns = columns
        result.status, result.message = status, message
        result.summary = summarize(np.asarray(columns.get("max_error", [])), status,
                                   condition, spec.metrics.monotone_tolerance,
                                   spec.stop.tolerance)
        if probes:          # extra experiments are trials too
            result.summary["probe_trials"] = probes
            result.summary["trials"] += probes
        with deferred_signals(reraise=False):
            for obs in observers:
                try:
                    obs.finish(result)
                except Exception as exc:    # finishing one observer must not stop the others
                    if result.status == "completed":
                        result.status = "failed"
                    result.message = (result.message + "; " if result.message else "") + \
                        _describe(exc)
                    result.summary["status"] = result.status
    return result


def _record(exp, i: int, data, m, y, **extra) -> IterationRecord:
    """A trial's trajectories and its row of metrics (``extra`` after the iteration)."""
    row = {"iteration": i, **extra, **iteration_metrics(m.e, exp.channels, exp.tracked)}
    return IterationRecord(i, {"u": data.u, "u_fb": data.u_fb, "y": y, "e": m.e, "x": data.x},
                           row)


def _count(columns) -> int:
    return len(columns.get("iteration", ()))


def _describe(exc: BaseException) -> str:
    import errno

    if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
        if str(exc.strerror).startswith("no space left"):      # storage.DiskFull says more
            return exc.strerror
        return f"no space left on device while writing {exc.filename or 'the results'}"
    return f"{type(exc).__name__}: {exc}"

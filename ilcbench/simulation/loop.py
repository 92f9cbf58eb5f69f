"""The iteration loop: trial -> metrics -> observers -> stop rules -> learning update.

The loop owns no file. It produces a :class:`~ilcbench.result.Result` in memory and tells
its observers about each iteration: the run writer (:mod:`ilcbench.rundir.writer`) streams it to a
run directory, a keeper holds trajectories in memory, a progress bar counts. Every observer's
``finish`` is called in a ``finally``, whatever ended the loop: completion, divergence, a
failing law, Ctrl-C or SIGTERM (see :mod:`ilcbench.interrupts`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..interrupts import Terminated, deferred_signals
from ..laws.base import LawContractError, NonFiniteUpdate
from ..result import Result
from .blocks import Block
from .metrics import judged_column, summarize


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

    def block(self, block) -> None:
        """Iterations run in one compiled call (:class:`~ilcbench.simulation.blocks.Block`);
        by default each as its record: trajectories for the stored iterations and the
        last, None for the others."""
        stored = dict(block.stored)
        for b in range(len(block)):
            i = block.first + b
            arrays = stored.get(i, block.last if b == len(block) - 1 else None)
            self.iteration(IterationRecord(i, arrays, block.row(b)))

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

    def block(self, block):
        for i, arrays in block.offers():
            self._keep(self.select.offer(i, arrays))

    def finish(self, result):
        from ..rundir.reader import Trajectories

        self._keep(self.select.last())
        exp = result.experiment
        result.trials = Trajectories.from_experiment(
            exp, self.iterations, {k: np.stack(v) for k, v in self.arrays.items()})


@dataclass
class StopRules:
    """When the loop ends early: e_l^max above ``divergence`` or not finite (diverged), or at
    most ``tolerance`` (completed)."""

    divergence: float | None = 1e6
    tolerance: float | None = None

    @classmethod
    def of(cls, spec) -> StopRules:
        return cls(spec.stop.divergence, spec.stop.tolerance)

    def verdict(self, i: int, max_error: float) -> tuple[str, str] | None:
        """(status, message) if iteration i's error ends the loop, else None."""
        bound = self.divergence
        if not np.isfinite(max_error) or (bound is not None and max_error > bound):
            why = (f"exceeds the divergence bound {bound:g}" if bound is not None
                   and np.isfinite(max_error) else "is not finite")
            return "diverged", (f"iteration {i}: max error {max_error:.4g} {why}; "
                                f"iterations 0..{i} are kept")
        if self.tolerance is not None and max_error <= self.tolerance:
            return "completed", f"iteration {i}: max error {max_error:.4g} <= tolerance"
        return None


def iterate(problem, law, iterations: int, stop: StopRules | None = None,
            timings: dict | None = None, blocks: bool = False):
    """The learning loop in its smallest form, as a generator:

        drive_0 = u_0;  for i = 0, 1, ..., iterations:
            run trial i with drive_i, measure it, yield its record, apply the stop rules,
            drive_{i+1} = law.update(u_i, m_i)

    It yields an :class:`IterationRecord` per trial (a law's probe experiments too, their
    row carrying ``probe``) and returns ``(status, message)``, the value of its
    ``StopIteration``: ``completed``, or ``diverged`` (the state blew up, the error crossed
    the bound, the update overflowed), with the iteration it happened at. What the consumer
    does with a record (store it, show progress) happens before the next trial runs.

    ``problem`` is anything with ``trial(i, drive) -> (data, measured, y)`` (``measured``
    None when the state blew up), ``record(i, data, measured, y, **extra)`` and ``t`` (the
    sample times): an :class:`~ilcbench.simulation.experiment.Experiment` built from a spec
    given as data (``ilcbench.api.prepare({...})``) is one. ``timings`` accumulates
    ``simulate_s`` and ``update_s``.

    With ``blocks``, an experiment whose trial, measurement and update are all compiled
    runs its iterations in compiled blocks (:mod:`~ilcbench.simulation.blocks`), and this
    yields a :class:`~ilcbench.simulation.blocks.Block` for each: the same numbers, bit for
    bit; from an iteration that is not plain on, the path below takes over.
    """
    stop = stop or StopRules()
    timings = timings if timings is not None else {}
    timings.setdefault("simulate_s", 0.0)
    timings.setdefault("update_s", 0.0)
    drive = law.initial_drive()
    start = 0
    compiled = _plan(problem, law) if blocks else None
    if compiled is not None:
        from .blocks import DONE, STOPPED

        selector, last_max = problem.spec.storage.selector(), None
        runs = compiled.blocks(0, drive, iterations, stop, selector)
        while True:
            try:
                block, seconds = next(runs)
            except StopIteration as end:
                outcome, start = end.value
                break
            timings["simulate_s"] += seconds
            last_max = float(block.rows[-1, 1])
            yield block
        if outcome == STOPPED:
            return stop.verdict(start - 1, last_max)
        if outcome == DONE:
            return "completed", ""
    for i in range(start, iterations + 1):
        t1 = time.perf_counter()
        data, m, y = problem.trial(i, drive)
        timings["simulate_s"] += time.perf_counter() - t1
        if m is None:
            at = problem.t[min(data.completed, len(problem.t) - 1)]
            return "diverged", (f"iteration {i}: the state became non-finite or exceeded "
                                f"{1e100:g} at t = {at:.4g} s; iterations 0..{i - 1} are kept")
        record = problem.record(i, data, m, y)
        bad = [k for k, v in record.row.items() if not np.isfinite(v)]
        if bad:          # an error too large to represent: never written as inf or NaN
            return "diverged", (f"iteration {i}: its {bad[0]} is not a finite number (the "
                                f"error overflowed); iterations 0..{i - 1} are kept")
        yield record
        verdict = stop.verdict(i, record.row["max_error"])
        if verdict is not None:
            return verdict
        if i == iterations:
            break
        t3 = time.perf_counter()
        for p in range(1, law.probes + 1):          # the law's extra experiments
            pdata, pm, py = problem.trial((i, p), law.probe_drive(data.u, m))
            if pm is None:
                return "diverged", (f"iteration {i}: the law's probe experiment {p} "
                                    f"diverged; iterations 0..{i} are kept")
            law.take_probe(pm)
            yield problem.record(i, pdata, pm, py, probe=p)
        try:
            drive = law.update(data.u, m)
        except NonFiniteUpdate as exc:
            return "diverged", f"iteration {i}: {exc}; iterations 0..{i} are kept"
        timings["update_s"] += time.perf_counter() - t3
    return "completed", ""


def _plan(problem, law):
    from .blocks import plan

    return plan(problem, law) if hasattr(problem, "engine") else None


def run_loop(exp, observers=(), progress=None, condition=None, timings=None) -> Result:
    """:func:`iterate` with observers (the run writer, a keeper, ...), progress, signals and
    timing: every iteration is stored whole (signals wait meanwhile), every observer's
    ``finish`` is called whatever ended the loop, and what ended it is the result's
    status."""
    spec = exp.spec
    timings = {"simulate_s": 0.0, "update_s": 0.0, "write_s": 0.0, "plot_s": 0.0,
               "reference_s": 0.0} | (timings or {})
    result = Result(spec=spec, experiment=exp, condition=condition, timings=timings,
                    warnings=list(exp.warnings))
    metrics = _Metrics()
    status, message = "completed", ""
    probes = 0
    try:
        for obs in observers:
            obs.start(exp)
        t0 = time.perf_counter()
        exp.engine.ref  # noqa: B018 - the reference tabulated (once a run), timed apart
        timings["reference_s"] = time.perf_counter() - t0
        loop = iterate(exp, exp.law, spec.iterations, StopRules.of(spec), timings,
                       blocks=True)
        while True:
            try:
                record = next(loop)
            except StopIteration as end:
                status, message = end.value
                break
            t2 = time.perf_counter()
            if not isinstance(record, Block) and "probe" in record.row:
                probes += 1
                with deferred_signals():
                    for obs in observers:
                        obs.probe(record)
                continue
            latest = _deliver(record, observers, metrics)
            timings["write_s"] += time.perf_counter() - t2
            if progress is not None:
                progress(*latest)
    except KeyboardInterrupt:
        status = "interrupted"
        message = f"interrupted after {len(metrics)} completed iteration(s); all are kept"
    except Terminated:
        status = "terminated"
        message = f"terminated after {len(metrics)} completed iteration(s); all are kept"
    except LawContractError as exc:
        status, message = "failed", str(exc)
    except Exception as exc:  # a bug, a plugin error or the disk: keep what we have, report
        status, message = "failed", _describe(exc)
    finally:
        result.columns = columns = metrics.joined()
        # what the run noted on the way (a command or FMU plant's safety gates clipping)
        result.warnings += [w for w in exp.warnings if w not in result.warnings]
        result.status, result.message = status, message
        on = spec.metrics.monotone_on
        result.summary = summarize(np.asarray(columns.get("max_error", [])), status,
                                   condition, spec.metrics.monotone_tolerance,
                                   spec.stop.tolerance, columns.get(judged_column(on)), on)
        if probes:          # extra experiments are trials too
            result.summary["probe_trials"] = probes
            result.summary["trials"] += probes
        e0, e_final = result.summary.get("e0"), result.summary.get("e_final")
        result.summary["ended_worse"] = bool(e0 is not None and e_final > e0)
        if result.summary["ended_worse"] and status != "diverged" and \
                len(columns.get("max_error", [])) > 1:
            result.warnings.append(f"the run ended worse than it started: e_max "
                                   f"{e_final:.4g} at the last iteration > {e0:.4g} at "
                                   f"iteration 0")
        _finish(observers, result)
    return result


def _deliver(record, observers, metrics) -> tuple[int, dict]:
    """An iteration's record, or a compiled block of them, to the observers and the metrics
    columns, stored whole or not at all (signals wait meanwhile); (the latest iteration, its
    row) for the progress display."""
    with deferred_signals():
        if isinstance(record, Block):
            done = len(record)
            try:
                for obs in observers:
                    obs.block(record)
            except Exception as exc:     # the iterations before the failing one count
                done = getattr(exc, "completed_rows", 0)
                raise
            finally:
                metrics.add_block(record.names, record.rows[:done])
            return record.first + len(record) - 1, record.row(len(record) - 1)
        for obs in observers:
            obs.iteration(record)
        metrics.add_row(record.row)
        return record.i, record.row


class _Metrics:
    """The metrics columns as the loop grows them: a compiled block's rows are kept whole,
    an iteration's row as it came, and the columns are made once, at the end, as numpy
    arrays (``iteration`` as integers, as a run directory reads back). Grown block by
    block, array('d') columns were reallocated and copied again and again: 18 ms for 10^5
    rows."""

    def __init__(self):
        self.names: list[str] = []
        self.parts: list[np.ndarray] = []       # rows, in order
        self.rows: list[list[float]] = []       # iterations' rows since the last part

    def add_block(self, names: list[str], rows: np.ndarray) -> None:
        self._close()
        self.names = self.names or list(names)
        self.parts.append(rows)

    def add_row(self, row: dict) -> None:
        self.names = self.names or list(row)
        self.rows.append([row[name] for name in self.names])

    def _close(self) -> None:
        if self.rows:
            self.parts.append(np.array(self.rows, dtype=float).reshape(len(self.rows), -1))
            self.rows = []

    def joined(self) -> dict[str, np.ndarray]:
        self._close()
        if not self.parts:
            return {}
        rows = np.concatenate(self.parts) if len(self.parts) > 1 else self.parts[0]
        table = np.ascontiguousarray(rows.T)      # one transposing copy: the columns in rows
        columns = dict(zip(self.names, table, strict=True))
        columns["iteration"] = columns["iteration"].astype(int)
        return columns

    def __len__(self) -> int:
        return len(self.rows) + sum(len(r) for r in self.parts)


def _finish(observers, result) -> None:
    """Every observer's finish, whatever happened; a failing one marks the run failed."""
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


def _describe(exc: BaseException) -> str:
    import errno

    if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
        if str(exc.strerror).startswith("no space left"):      # storage.DiskFull says more
            return exc.strerror
        return f"no space left on device while writing {exc.filename or 'the results'}"
    return f"{type(exc).__name__}: {exc}"

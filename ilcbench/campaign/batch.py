"""One batch runner for every campaign: designs in, evaluations out.

A sweep, Optuna's search and Delchev's stepwise procedure all hand :class:`Batch` jobs (a
resolved spec and the run directory it goes to) and take back each run's summary as it
completes. The batch owns what they would otherwise each write again:

* **submit and poll** on an executor (:mod:`.executors`: this process, local workers, Dask);
  a job that raises, or that the backend gives up on, comes back as a ``failed`` summary;
* **signals**: while jobs run in workers, Ctrl-C and SIGTERM only raise a flag (asynchronous
  exceptions could be swallowed inside the pool's finalisers); the next :meth:`Batch.poll`
  stops the workers and raises ``KeyboardInterrupt`` or
  :class:`~ilcbench.interrupts.Terminated` for the caller to turn into its own stop;
* **stop**: leaving the ``with`` block on any exception ends the workers (their runs end
  as ``terminated``);
* **salvage**: :meth:`Batch.salvage` reads back the jobs still in flight whose run finished
  on disk while the stop was on its way, so that nothing completed is run again.

Each job's run is written into a temporary directory beside its own and renamed into place
(:func:`run_job`): a run directory appears whole, and only once.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
from dataclasses import dataclass, field
from pathlib import Path

from ..interrupts import Terminated, signals_as_flag
from ..rundir.layout import META, SUMMARY
from .executors import WorkersDied


@dataclass
class Job:
    """One run of a campaign. ``key`` is the caller's handle on it (a combination's index,
    the Optuna ``Trial`` that ``ask()`` returned); ``info`` anything the caller keeps with
    it (a candidate's number, values and seed)."""

    key: object
    spec: dict                          # the resolved spec, as data (no path to resolve)
    run_dir: Path
    plots: bool = False
    info: dict = field(default_factory=dict)


def run_job(args) -> dict:
    """In a worker: one run into its directory (written beside it, then renamed into place);
    never raises for a failing run. Its summary carries ``error`` (the reason of a failed
    run) and ``max_errors`` (e_l^max per iteration, for a search's objectives)."""
    spec_data, final, plots = args
    from .. import runner

    final = Path(final)
    tmp = final.with_name(f".tmp-{final.name}-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        result = runner.run(spec_data, [], out=tmp, plots=plots, argv=["ilcbench campaign"])
        summary = dict(result.summary)
        summary["error"] = result.message if result.status == "failed" else ""
        summary["max_errors"] = [float(v) for v in result.max_errors]
    except (KeyboardInterrupt, Terminated):
        raise
    except Exception as exc:  # a design that raises is a result, not a campaign failure
        summary = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
    if summary.get("status") == "interrupted":    # left as .tmp-*: a resume runs it again
        raise KeyboardInterrupt
    if summary.get("status") == "terminated":
        raise Terminated()
    try:
        os.rename(tmp, final)              # atomic; fails if a duplicate got there first
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
    return summary


def completed_summary(run_dir: Path) -> dict | None:
    """The summary of a run directory that ended (completed, diverged or failed); None for
    one that did not, or whose meta.json or summary.json is missing or damaged: it is run
    again."""
    try:
        meta = json.loads((Path(run_dir) / META).read_text())
        summary = json.loads((Path(run_dir) / SUMMARY).read_text())
    except (OSError, ValueError):
        return None
    ended = isinstance(meta, dict) and meta.get("status") in ("completed", "diverged", "failed")
    return summary if ended and isinstance(summary, dict) else None


def remove_stale(runs: Path) -> None:
    """Runs cut short by an interrupt or a kill (their temporary directories)."""
    for stale in Path(runs).glob(".tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)


class Batch:
    """Jobs in flight on an executor; use as a context manager (see the module's text)."""

    def __init__(self, executor, poll_seconds: float = 0.2):
        from .executors import Inline

        self.executor = executor
        self.poll_seconds = poll_seconds
        # in this process a job's own loop takes Ctrl-C as it does in `ilcbench run`
        self._flag = signals_as_flag(active=not isinstance(executor, Inline))
        self._stop: list[int] = []
        self._pending: dict = {}             # future -> Job

    @property
    def capacity(self) -> int:
        """How many jobs the executor runs at once."""
        return max(1, int(getattr(self.executor, "workers", 1) or 1))

    def __len__(self) -> int:
        return len(self._pending)

    def __enter__(self) -> Batch:
        self._stop = self._flag.__enter__()
        return self

    def __exit__(self, kind, exc, tb) -> None:
        try:
            if kind is not None:
                self.executor.stop()
        finally:
            self._flag.__exit__(kind, exc, tb)

    def submit(self, job: Job) -> None:
        future = self.executor.submit(run_job, (job.spec, str(job.run_dir), job.plots))
        self._pending[future] = job

    def poll(self) -> list[tuple[Job, dict]]:
        """The jobs that completed within the poll interval, with their summaries; a
        signal received meanwhile stops the workers and is raised here, and so is
        :class:`~ilcbench.campaign.executors.WorkersDied` (every local worker died at
        start-up: a script without ``if __name__ == "__main__":``)."""
        if self._stop:
            self.executor.stop()
            raise KeyboardInterrupt if self._stop[0] == signal.SIGINT else Terminated()
        if not self._pending:
            return []
        done, _ = self.executor.wait(set(self._pending), timeout=self.poll_seconds)
        out = []
        for future in done:
            job = self._pending.pop(future)
            try:
                summary = self.executor.result(future)
            except (KeyboardInterrupt, Terminated, WorkersDied):
                raise        # every worker died at start-up: no row could say why
            except Exception as exc:  # noqa: BLE001 - the backend gave up on it
                summary = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
            out.append((job, summary))
        return out

    def drain(self):
        """Every job's (job, summary), in the order they complete."""
        while self._pending:
            yield from self.poll()

    def run_all(self, jobs: list[Job]):
        """Submit ``jobs`` and yield each (job, summary) as it completes."""
        for job in jobs:
            self.submit(job)
        yield from self.drain()

    def salvage(self) -> list[tuple[Job, dict]]:
        """After a stop: the jobs still in flight whose run completed on disk anyway."""
        out = []
        for job in self._pending.values():
            summary = completed_summary(job.run_dir)
            if summary is not None:
                out.append((job, summary))
        return out


def stopped_status(exc: BaseException) -> str:
    return "interrupted" if isinstance(exc, KeyboardInterrupt) else "terminated"

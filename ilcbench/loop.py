"""The iteration loop: trial -> metrics -> store -> stop rules -> learning update.

Every completed iteration is on disk before the next trial starts. A trial whose state
blows up, or whose error exceeds the divergence bound, ends the run with status
``diverged``; Ctrl-C ends it with ``interrupted``; both keep every completed iteration.
"""

from __future__ import annotations

import datetime as dt
import json
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import storage
from .metrics import iteration_metrics, summarize


@dataclass
class Result:
    """A finished (or stopped) run: where it is and what it measured."""

    path: Path
    status: str
    metrics: list[dict]
    summary: dict
    message: str = ""
    timings: dict = field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        return {"completed": 0, "diverged": 1, "failed": 1, "interrupted": 130}[self.status]


@contextmanager
def _uninterrupted():
    """Ctrl-C inside waits until the block is done: an iteration is stored whole or not."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    hits = []
    previous = signal.signal(signal.SIGINT, lambda *_: hits.append(True))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if hits:
        raise KeyboardInterrupt


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")


def run_loop(exp, run_dir: Path, meta: dict, progress=None, condition: float | None = None,
             plots: bool = True) -> Result:
    from .plots import draw_run_plots

    spec = exp.spec
    timings = {"simulate_s": 0.0, "update_s": 0.0, "write_s": 0.0, "plot_s": 0.0}
    meta.update(status="running", start=_now(), iterations_completed=0, timings=timings,
                warnings=exp.warnings)
    storage.write_json(run_dir / "meta.json", meta)
    t0 = time.perf_counter()
    spec_yaml = spec.to_yaml()
    plant = exp.plant
    writer = storage.TrialWriter(
        run_dir / "trials.h5", exp.t, exp.yd,
        {"u": plant.nu, "u_fb": plant.nu, "y": plant.ny, "e": plant.ny, "x": plant.nx},
        {"spec": spec_yaml, "output_channels": list(plant.output_names),
         "input_channels": list(plant.input_names), "state_channels": list(plant.state_names),
         "tracked_channels": [plant.output_names[j] for j in exp.tracked],
         "units": json.dumps(getattr(plant, "units", {})), "h": exp.engine.h})
    timings["write_s"] += time.perf_counter() - t0
    rows: list[dict] = []
    status, message = "completed", ""
    u, w = exp.law.initial_input(), None
    last_csv = 0.0
    try:
        for i in range(spec.iterations + 1):
            t1 = time.perf_counter()
            data, m, y = exp.trial(i, u, w)
            timings["simulate_s"] += time.perf_counter() - t1
            if m is None:
                status = "diverged"
                message = (f"iteration {i}: the state became non-finite or exceeded "
                           f"{1e100:g} at t = {exp.t[min(data.completed, len(exp.t) - 1)]:.4g} s; "
                           f"iterations 0..{i - 1} are kept")
                break
            row = {"iteration": i, **iteration_metrics(m.e, exp.channels, exp.tracked)}
            t2 = time.perf_counter()
            with _uninterrupted():
                writer.append({"u": data.u, "u_fb": data.u_fb, "y": y, "e": m.e, "x": data.x})
                rows.append(row)
                meta["iterations_completed"] = len(rows)
                if time.perf_counter() - last_csv > 0.5 or i == spec.iterations:
                    # progress on disk at most twice a second: tables and meta.json (running)
                    _write_tables(run_dir, rows, "running", condition, spec)
                    storage.write_json(run_dir / "meta.json", meta)
                    last_csv = time.perf_counter()
            timings["write_s"] += time.perf_counter() - t2
            if progress is not None:
                progress(i, row)
            if not np.isfinite(row["max_error"]) or row["max_error"] > spec.stop.divergence:
                status = "diverged"
                message = (f"iteration {i}: max error {row['max_error']:.4g} exceeds the "
                           f"divergence bound {spec.stop.divergence:g}; iterations 0..{i} "
                           f"are kept")
                break
            if spec.stop.tolerance is not None and row["max_error"] <= spec.stop.tolerance:
                message = f"iteration {i}: max error {row['max_error']:.4g} <= tolerance"
                break
            if i == spec.iterations:
                break
            t3 = time.perf_counter()
            u, w = exp.law.update(data.u, m)
            timings["update_s"] += time.perf_counter() - t3
    except KeyboardInterrupt:
        status = "interrupted"
        message = f"interrupted after {len(rows)} completed iteration(s); all are kept"
    except Exception as exc:  # a bug or a plugin error: keep what we have, then report
        status = "failed"
        message = f"{type(exc).__name__}: {exc}"
        meta["error"] = message
    finally:
        writer.close()
    t4 = time.perf_counter()
    if rows:
        storage.write_metrics(run_dir / "metrics.csv", rows)
    timings["write_s"] += time.perf_counter() - t4
    if plots and rows:
        t5 = time.perf_counter()
        try:
            draw_run_plots(run_dir)
        except KeyboardInterrupt:
            status = "interrupted"
        timings["plot_s"] = time.perf_counter() - t5
    meta.update(status=status, end=_now(), message=message)
    summary = _summary(rows, status, condition, spec)
    storage.write_json(run_dir / "summary.json", summary)
    storage.write_json(run_dir / "meta.json", meta)
    return Result(run_dir, status, rows, summary, message, timings)


def _summary(rows: list[dict], status: str, condition, spec) -> dict:
    return summarize([r["max_error"] for r in rows], status, condition,
                     spec.metrics.monotone_tolerance, spec.stop.tolerance)


def _write_tables(run_dir: Path, rows: list[dict], status: str, condition, spec) -> None:
    """Progress while the run goes on: metrics.csv and a summary with status ``running``."""
    storage.write_metrics(run_dir / "metrics.csv", rows)
    storage.write_json(run_dir / "summary.json", _summary(rows, status, condition, spec))

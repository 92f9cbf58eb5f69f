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

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .rundir import layout
from .rundir.layout import STATUS_EXIT
from .rundir.reader import (
    Trajectories,
    read_json,
    read_metrics,
    read_spec_yaml,
    read_trials,
    run_status,
)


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
    repairs: list = field(default_factory=list)    # what reading a killed run repaired
    _trials: Trajectories | None = None
    _trial_limit: int | None = None    # trials.h5's rows to read (a killed, read-only run)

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
    def trials(self) -> Trajectories | None:
        """The kept trajectories (read from ``trials.h5`` on first use for a run on disk)."""
        if self._trials is None and self.path is not None and \
                (Path(self.path) / layout.TRIALS).exists():
            trials = read_trials(Path(self.path) / layout.TRIALS)
            if self._trial_limit is not None and len(trials.iterations) > self._trial_limit:
                k = self._trial_limit
                trials = Trajectories(trials.time, trials.reference, trials.iterations[:k],
                                      {n: v[:k] for n, v in trials.data.items()}, trials.info)
            self._trials = trials
        return self._trials

    @property
    def trajectories(self) -> Trajectories | None:
        """The same as :attr:`trials`: the stored trajectories of the run's trials."""
        return self.trials

    @trials.setter
    def trials(self, value: Trajectories | None) -> None:
        self._trials = value
        if value is not None and not self.info:
            self.info = value.info

    @property
    def exit_code(self) -> int:
        return STATUS_EXIT.get(self.status, 1)

    @property
    def spec_dict(self) -> dict:
        return self.spec if isinstance(self.spec, dict) else self.spec.to_dict()

    # --- in a notebook: a line and a small table, never the spec or the curves ----------------
    def _facts(self) -> list[tuple[str, str]]:
        spec = self.spec_dict if self.spec is not None else {}
        law, plant = (spec.get("law") or {}).get("kind"), (spec.get("plant") or {}).get("kind")
        s = self.summary or {}
        cond = self.condition
        verdict = getattr(cond, "verdict", None) or (cond or {}).get("verdict") \
            if cond is not None else None

        def num(x):
            return "-" if x is None else f"{x:.4g}"

        return [("name", str(spec.get("name", "?"))), ("plant", str(plant)), ("law", str(law)),
                ("status", self.status), ("iterations", str(s.get("iterations", "-"))),
                ("e0", num(s.get("e0"))), ("e_final", num(s.get("e_final"))),
                ("monotone", str(s.get("monotone"))), ("condition", str(verdict)),
                ("path", str(self.path) if self.path else "(in memory)")]

    def __repr__(self) -> str:
        f = dict(self._facts())
        return (f"<Result {f['name']}: {f['law']} on {f['plant']}, {f['status']}, "
                f"{f['iterations']} iterations, e_max {f['e0']} -> {f['e_final']}, condition "
                f"{f['condition']}>")

    def _repr_html_(self) -> str:
        import html

        rows = "".join(f"<tr><th style='text-align:left'>{html.escape(k)}</th>"
                       f"<td>{html.escape(v)}</td></tr>" for k, v in self._facts())
        return f"<table>{rows}</table>"

    def plot(self, kind: str = "convergence"):
        """A figure of this result: ``convergence`` (default), ``tracking``, ``input`` or
        ``error`` (error over time); a matplotlib Figure."""
        from .figures import plots

        fig = plots.FIGURES[kind](self)
        fig.set_layout_engine("constrained")     # every label kept, at any saved size
        return fig

    def to_xarray(self):
        """The stored trajectories as an ``xarray.Dataset`` (dimensions ``iteration``,
        ``time``, ``output_channel``/``input_channel``/``state_channel``, see
        :meth:`Trajectories.to_xarray`) with each stored iteration's metrics (``max_error``,
        ``rms_error``, ...) beside them and the run's status and summary as attributes. Needs
        xarray (``pip install xarray``); the full metrics table is :attr:`metrics`."""
        trials = self.trials
        if trials is None:
            raise ValueError("this result has no trajectories (no trials.h5)")
        ds = trials.to_xarray()
        rows = {int(i): k for k, i in enumerate(self.columns.get("iteration", []))}
        at = [rows.get(i) for i in trials.iterations]
        for name, values in self.columns.items():
            if name != "iteration":
                values = np.asarray(values, float)
                ds[name] = "iteration", np.array([values[k] if k is not None else np.nan
                                                  for k in at])
        spec = self.spec_dict if self.spec is not None else {}
        ds.attrs.update({"name": str(spec.get("name", "")), "status": self.status} | {
            k: v for k, v in (self.summary or {}).items()
            if isinstance(v, (int, float, str)) and not isinstance(v, bool)})
        return ds

    # --- from disk ---------------------------------------------------------------------------
    @classmethod
    def from_dir(cls, path: str | Path) -> Result:
        """A run directory read back (metrics, summary, meta; trajectories on first use).
        A damaged file is an :class:`~ilcbench.errors.EnvironmentFailure` naming it."""
        path = Path(path)
        meta = read_json(path / layout.META)
        layout.check_schema(meta.get("schema_version"), path / layout.META)
        summary = read_json(path / layout.SUMMARY)
        status = run_status(path, meta)
        spec = read_spec_yaml(path / layout.SPEC)
        columns = read_metrics(path / layout.METRICS)
        repairs, limit = [], None
        if status == "killed":        # metrics.csv and trials.h5 agree on one count
            from .rundir.reader import agree_killed

            columns, limit, repairs = agree_killed(path, columns)
        if status in ("killed", "running"):     # metrics.csv is ahead of the last summary
            from .simulation.metrics import judged_column, summarize

            on = summary.get("monotone_on", "max")
            fresh = summarize(columns["max_error"], status,
                              tolerance=summary.get("monotone_tolerance", 1e-6),
                              stop_tolerance=(spec.get("stop") or {}).get("tolerance"),
                              judged=columns.get(judged_column(on)), on=on)
            summary = summary | {k: v for k, v in fresh.items() if not k.startswith("cond")}
        res = cls(spec=spec, status=status,
                  message=meta.get("message", ""), columns=columns,
                  summary=summary | {"status": status}, timings=meta.get("timings", {}),
                  warnings=meta.get("warnings", []) + repairs, path=path,
                  condition=meta.get("condition"), repairs=repairs, _trial_limit=limit)
        res.info = meta.get("channels") or {}
        return res



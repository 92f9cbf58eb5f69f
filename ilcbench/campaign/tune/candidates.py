"""Candidate designs of a study: each planned by the campaign's rules
(:class:`~ilcbench.campaign.sweep.BaseSpec`), run through the batch runner into its own run
directory (``trials/NNN-key=value...``: Optuna calls a candidate a trial, and the directory
keeps its name), and scored against the study's objectives and constraints
(:class:`Evaluation`). A candidate's run directory is its identity on disk: a resumed study
reads a completed one back instead of running it again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ...errors import SpecError
from ...rundir import layout
from ..batch import Batch, Job, completed_summary, remove_stale
from ..sweep import BaseSpec, run_name, write_results
from .setup import Setup


@dataclass
class Evaluation:
    """One candidate design: its values, what its run gave, and how it scores."""

    number: int
    params: dict
    summary: dict
    errors: list[float]
    values: list[float]                # the objectives' values
    violations: list[float]            # the constraints' violations (<= 0: met)
    run: str

    @property
    def status(self) -> str:
        return self.summary.get("status", "failed")

    @property
    def feasible(self) -> bool:
        return self.status == "completed" and all(v <= 0 for v in self.violations)

    @property
    def usable(self) -> bool:
        return self.status == "completed"

    def row(self, setup: Setup, extra: dict | None = None) -> dict:
        row = {"trial": self.number, **(extra or {}), **self.params}
        for q, v in zip(setup.objective_list, self.values, strict=True):
            row[q.text] = v
        for c, v in zip(setup.constraint_list, self.violations, strict=True):
            row[f"violation {c.text}"] = v
        row["feasible"] = self.feasible
        for k in ("e0", "e_final", "e_peak", "peak_ratio", "monotone", "status"):
            row[k] = self.summary.get(k)
        row["seed"] = self.summary.get("seed")
        row["error"] = self.summary.get("error", "")
        row["run"] = self.run
        return row


class Candidates:
    """Plans, runs (through a :class:`~ilcbench.campaign.batch.Batch`) and scores the
    candidates of one study."""

    def __init__(self, setup: Setup, out: Path, executor):
        self.setup, self.out, self.executor = setup, Path(out), executor
        self.runs = self.out / layout.CANDIDATE_RUNS
        self.runs.mkdir(parents=True, exist_ok=True)
        remove_stale(self.runs)
        overrides = list(setup.overrides)
        if setup.prune_above is not None:
            overrides.append(f"stop.divergence={setup.prune_above!r}")
        self.base = BaseSpec.read(setup.base_name, overrides, setup.base_text,
                                  Path(setup.base_dir))
        self.base.keep_first_last(setup.params)

    def run_dir(self, number: int, params: dict) -> Path:
        return self.runs / run_name(number, params)

    def from_disk(self, number: int, params: dict, run_number: int | None = None):
        """The candidate's evaluation if its run directory is complete (a resumed study);
        ``run_number``: the number its directory was written under, if not ``number``."""
        from ...rundir.reader import read_json, read_metrics

        run_dir = self.run_dir(number if run_number is None else run_number, params)
        summary = completed_summary(run_dir)
        if summary is None:
            return None
        try:
            meta = read_json(run_dir / layout.META)
            errors = [float(v) for v in read_metrics(run_dir / layout.METRICS)["max_error"]]
        except Exception:  # noqa: BLE001 - a damaged directory is run again
            return None
        summary["seed"] = meta.get("seed")
        if meta.get("status") == "failed":
            summary["error"] = meta.get("message", "")
        return self.score(number, params, summary, errors, run_dir)

    def job(self, number: int, params: dict, key=None, run_number: int | None = None):
        """The candidate's :class:`~ilcbench.campaign.batch.Job`, or its Evaluation at once
        (read from disk, or a design that is not a valid spec)."""
        done = self.from_disk(number, params, run_number)
        if done is not None:
            return done
        seed = self.base.seed_for(params)
        try:
            spec = self.base.resolve(params, seed).spec.to_dict()
        except SpecError as exc:
            return self.score(number, params, {"status": "failed",
                                               "error": "; ".join(exc.problems)}, [])
        return Job(key, spec, self.run_dir(number, params),
                   info={"number": number, "params": dict(params), "seed": seed})

    def evaluation(self, job: Job, summary: dict) -> Evaluation:
        """A completed job's evaluation."""
        summary = dict(summary, seed=job.info["seed"])
        return self.score(job.info["number"], job.info["params"], summary,
                          summary.pop("max_errors", []), job.run_dir)

    def score(self, number, params, summary, errors, run_dir=None) -> Evaluation:
        s = self.setup
        if summary.get("status") == "failed" or not errors:
            values = [math.inf] * len(s.objective_list)
            violations = [math.inf] * len(s.constraint_list)
        else:
            values = [q(errors, summary) for q in s.objective_list]
            violations = [c.violation(errors, summary) for c in s.constraint_list]
        run_dir = Path(run_dir) if run_dir is not None else self.run_dir(number, params)
        run = f"{layout.CANDIDATE_RUNS}/{run_dir.name}"
        return Evaluation(number, dict(params), summary, list(errors), values, violations, run)

    def run_all(self, items: list[tuple[int, dict]], on_done=None) -> list[Evaluation]:
        """Evaluate designs ``(number, values)`` in parallel; results in the order given."""
        results: dict[int, Evaluation] = {}
        jobs = []
        for number, params in items:
            got = self.job(number, params)
            if isinstance(got, Evaluation):
                results[number] = got
                if on_done:
                    on_done(got)
            else:
                jobs.append(got)
        with Batch(self.executor) as batch:
            for job, summary in batch.run_all(jobs):
                ev = self.evaluation(job, summary)
                results[ev.number] = ev
                if on_done:
                    on_done(ev)
        return [results[n] for n, _ in items]


def write_table(out: Path, setup: Setup, evaluations: list[Evaluation], study=None,
                extra: dict[int, dict] | None = None) -> None:
    states = {}
    if study is not None:
        states = {t.number: t.state.name for t in study.get_trials(deepcopy=False)}
    rows = []
    for ev in sorted(evaluations, key=lambda e: e.number):
        row = ev.row(setup, (extra or {}).get(ev.number))
        if states:
            row["state"] = states.get(ev.number, "")
        rows.append(row)
    write_results(out, rows, layout.CANDIDATES)



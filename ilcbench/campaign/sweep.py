"""Gain grids: many runs of one spec, on an executor (:mod:`ilcbench.campaign.executors`: this
process, local worker processes, or a Dask cluster), and one table of them.

A sweep directory holds ``sweep.yaml`` (the grid, the fixed overrides, how they combine),
``base.yaml`` (a copy of the base spec, so that ``--resume DIR`` needs nothing else),
``runs/NNN-key=value.../`` (one complete run directory per combination) and ``results.csv``
(one row per combination, written as combinations complete).

Planning validates and builds every combination before anything runs, so a bad value is an
exit-2 error listing every problem, ``--dry-run`` included. Each worker gets its
combination's *resolved spec as data* (no path relative to the driver's directory). Its seed
is the swept ``seed`` if the grid has one, else it derives from the base seed and the
combination's own values (``SeedSequence``), so results depend neither on the number of
workers, nor on their order, nor on the other combinations. A run is written into a
temporary directory and renamed into place: it appears whole, and only once.

Ctrl-C (or SIGTERM) stops the sweep within about two seconds: workers ignore SIGINT, the
driver terminates them (their runs end as ``terminated``), ``results.csv`` holds every
completed combination and the resume command is printed. Local workers exit by themselves
when the driver is killed (they watch their parent process). ``--replicates R`` (or a swept
``seed``) adds ``replicates.csv``: the spread of each combination's runs.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from ..errors import SpecError, UsageError
from ..interrupts import Terminated
from ..rundir import layout

FUNCTION = re.compile(r"^\s*(linspace|logspace|range)\s*\((.*)\)\s*$")
RESULT_COLUMNS = ("seed", "e0", "e_final", "e_peak", "peak_ratio", "monotone",
                  "first_nonmonotone", "cycling", "trials", "iterations",
                  "iterations_to_tolerance", "status", "condition", "condition_verdict",
                  "rising_since")
MAX_VALUES = 10_000         # values of one key
MAX_COMBINATIONS = 10_000   # runs of one sweep (each is validated before any runs: ~1 ms each)
MAX_FAILING = 20            # invalid combinations reported before planning gives up
NOT_SPEC = ("seed", "replicate")   # combination keys that are not spec paths


def _count(kind: str, args: list[float]) -> float:
    if kind in ("linspace", "logspace"):
        return args[2]
    start, stop, *rest = args
    step = rest[0] if rest else 1.0
    span = (stop - start) / step
    return span if not math.isfinite(span) else max(0.0, math.ceil(span))


def parse_values(text) -> list:  # noqa: C901
    """``a,b,c`` (each parsed as YAML), ``linspace(a,b,n)``, ``logspace(a,b,n)`` (10^a..10^b),
    ``range(a,b,step)`` (b excluded), or a YAML list. At most ``MAX_VALUES`` values, counted
    before any is made."""
    import numpy as np

    if isinstance(text, list):
        return list(text)
    text = str(text)
    match = FUNCTION.match(text)
    if match:
        kind, args_text = match.groups()
        try:
            args = [float(yaml.safe_load(a)) for a in args_text.split(",")]
        except (TypeError, ValueError, OverflowError, yaml.YAMLError):
            raise UsageError(f"'{text}': the arguments of {kind}() must be numbers") from None
        if not all(math.isfinite(a) for a in args):
            raise UsageError(f"'{text}': the arguments of {kind}() must be finite")
        if kind in ("linspace", "logspace"):
            if len(args) != 3 or args[2] < 1 or args[2] != int(args[2]):
                raise UsageError(f"'{text}': {kind}(a, b, n) needs a whole n >= 1")
        elif len(args) not in (2, 3) or (len(args) == 3 and args[2] == 0):
            raise UsageError(f"'{text}': range(a, b, step) needs a non-zero step")
        count = _count(kind, args)
        if not count <= MAX_VALUES:
            raise UsageError(f"'{text}': {count:.4g} values; a key may have at most "
                             f"{MAX_VALUES}")
        if count < 1:
            raise UsageError(f"'{text}': no values")
        if kind in ("linspace", "logspace"):
            with np.errstate(all="ignore"):
                values = getattr(np, kind)(args[0], args[1], int(args[2]))
        else:
            values = np.arange(*args)
        if not np.all(np.isfinite(values)):
            raise UsageError(f"'{text}': some values are not finite numbers")
        integral = kind == "range" and all(a == int(a) for a in args)
        out = [int(v) if integral else float(v) for v in values]
        if not out:
            raise UsageError(f"'{text}': no values")
        return out
    items, depth, start = [], 0, 0
    for i, ch in enumerate(text):          # split on top-level commas only ([1, 2] stays one)
        depth += ch in "[{("
        depth -= ch in "]})"
        if ch == "," and depth == 0:
            items.append(text[start:i])
            start = i + 1
    items.append(text[start:])
    if len(items) > MAX_VALUES:
        raise UsageError(f"{len(items)} values; a key may have at most {MAX_VALUES}")
    from ..spec.load import parse_yaml

    try:
        return [parse_yaml(item, f"value '{item[:40]}'", document=False)[0] for item in items]
    except SpecError as exc:
        raise UsageError(f"'{text[:80]}': not a list of YAML values: {exc}") from None


def parse_assignments(assignments: list[str]) -> dict[str, list]:
    grid = {}
    for text in assignments:
        key, sep, values = text.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"'{text}': expected KEY=VALUES, e.g. law.gains.lp=1,2,4,8")
        grid[key.strip()] = parse_values(values)
        if not grid[key.strip()]:
            raise UsageError(f"'{text}': no values")
    return grid


def combinations(grid: dict[str, list], zipped: bool) -> list[dict]:
    import itertools

    keys = list(grid)
    if not keys:
        return [{}]
    if zipped:
        lengths = {len(v) for v in grid.values()}
        if len(lengths) != 1:
            raise UsageError("--zip needs the same number of values for every key (got "
                             + ", ".join(f"{k}: {len(v)}" for k, v in grid.items()) + ")")
        rows = zip(*grid.values(), strict=True)
    else:
        total = math.prod(len(v) for v in grid.values())
        if total > MAX_COMBINATIONS:
            raise UsageError(f"the grid has {total} combinations; a sweep may have at most "
                             f"{MAX_COMBINATIONS}")
        rows = itertools.product(*grid.values())
    return [dict(zip(keys, row, strict=True)) for row in rows]


def combination_seed(base_seed: int, combo: dict) -> int:
    """A seed from the base seed and the combination's values (not its position)."""
    import numpy as np

    digest = zlib.crc32(json.dumps(combo, sort_keys=True, default=str).encode())
    return int(np.random.SeedSequence([base_seed, digest]).generate_state(1)[0])


def _format(value) -> str:
    text = yaml.safe_dump(value, default_flow_style=True).strip()
    return text[:-4] if text.endswith("\n...") else text.removesuffix("...").strip()


def run_name(index: int, combo: dict) -> str:
    parts = [f"{key.split('.')[-1]}={_format(v)}" for key, v in combo.items()]
    name = re.sub(r"[^A-Za-z0-9_.=,+\-]", "", "-".join(parts))[:80]
    return f"{index:03d}" + (f"-{name}" if name else "")


@dataclass
class Plan:
    base_text: str                  # the base spec file's text (copied into the sweep)
    base_name: str                  # where it came from (for people; never read again)
    base_dir: Path                  # relative file references in it resolve here
    base_overrides: list[str]
    grid: dict[str, list]
    zipped: bool
    combos: list[dict]
    seeds: list[int]
    specs: list[dict]               # each combination's resolved spec, as data
    name: str = "sweep"
    warnings: list[str] = field(default_factory=list)
    replicates: int = 1

    def overrides(self, index: int) -> list[str]:
        combo = self.combos[index]
        extra = [f"{k}={json.dumps(v)}" for k, v in combo.items() if k not in NOT_SPEC]
        return self.base_overrides + extra + [f"seed={self.seeds[index]}"]

    @property
    def replicate_axis(self) -> str | None:
        """The key runs of one combination differ in only by noise: ``replicate``
        (``--replicates R``) or a swept ``seed``."""
        return "replicate" if self.replicates > 1 else ("seed" if "seed" in self.grid else None)


@dataclass
class BaseSpec:
    """A base spec with its fixed overrides, parsed once; a design (values of some keys) is
    resolved against it by the rules every campaign shares: its seed derives from the base
    seed and its own values (:func:`combination_seed`), and a run keeps the first and last
    trajectories unless the spec or the design says otherwise (a campaign's tables and
    figures need the metrics only)."""

    text: str                       # the base spec file's text (copied into the campaign)
    name: str                       # where it came from (for people; never read again)
    dir: Path                       # relative file references in it resolve here
    overrides: list[str]
    data: dict
    source: object

    @classmethod
    def read(cls, spec_path=None, overrides=(), text: str | None = None,
             base_dir: Path | None = None) -> BaseSpec:
        from ..spec.load import apply_overrides, parse_yaml, read_spec_file

        overrides = list(overrides or [])
        if text is None:
            data, source = read_spec_file(spec_path)
            text = Path(spec_path).read_text(encoding="utf-8")
            source.base_dir = Path(spec_path).resolve().parent
            name = str(spec_path)
        else:
            name = str(spec_path or layout.BASE)
            data, source = parse_yaml(text, name)
            source.base_dir = Path(base_dir or ".")
        data = apply_overrides(data, overrides, source)
        return cls(text, name, Path(source.base_dir).resolve(), overrides, data, source)

    def keep_first_last(self, keys) -> None:
        """The campaign's storage default, unless the spec or a swept key chooses one."""
        if "storage" not in self.data and not any(k.startswith("storage") for k in keys):
            self.data["storage"] = {"trajectories": "first_last"}

    @property
    def seed(self) -> int:
        raw = self.data.get("seed", 0)
        return raw if isinstance(raw, int) and raw >= 0 else 0

    def seed_for(self, values: dict) -> int:
        return values["seed"] if "seed" in values else combination_seed(self.seed, values)

    def resolve(self, values: dict, seed: int):
        """The built experiment of a design (SpecError with its problems)."""
        from ..simulation.experiment import build_valid
        from ..spec.load import apply_overrides, validate

        src = self.source
        src = type(src)(src.name, dict(src.lines), dict(src.overrides), src.base_dir)
        texts = [f"{k}={json.dumps(v)}" for k, v in values.items() if k not in NOT_SPEC]
        data = apply_overrides(self.data, texts + [f"seed={json.dumps(seed)}"], src)
        return build_valid(lambda: (validate(data, src), src))


def plan(spec_path=None, assignments: list[str] | None = None,
         overrides: list[str] | None = None, zipped: bool = False,
         grid: dict[str, list] | None = None, base_text: str | None = None,
         base_dir: Path | None = None, replicates: int = 1) -> Plan:
    """The combinations a sweep will run: ``grid``, else CLI assignments, else the spec's
    ``sweep:`` section. Every combination is validated and built (all problems at once)."""
    base = BaseSpec.read(spec_path, overrides, base_text, base_dir)
    grid = {k: parse_values(v) for k, v in grid.items()} if grid else \
        parse_assignments(assignments or [])
    base.keep_first_last(grid)
    section = base.data.get("sweep") if isinstance(base.data.get("sweep"), dict) else None
    if not grid and section:
        grid = {k: parse_values(v) for k, v in (section.get("grid") or {}).items()}
        zipped = zipped or bool(section.get("zip"))
    if not grid:
        raise UsageError("nothing to sweep: give KEY=VALUES (e.g. law.gains.lp=1,2,4,8) or a "
                         "sweep: section in the spec")
    combos = combinations(grid, zipped)
    if replicates > 1:
        if "seed" in grid:
            raise UsageError("give --replicates or sweep the seed, not both")
        if len(combos) * replicates > MAX_COMBINATIONS:
            raise UsageError(f"{len(combos)} combinations x {replicates} replicates; a sweep "
                             f"may have at most {MAX_COMBINATIONS} runs")
        combos = [c | {"replicate": r} for c in combos for r in range(replicates)]
    seeds, specs, problems, warnings = [], [], [], []
    failing = 0
    for n, combo in enumerate(combos):
        if failing >= MAX_FAILING:
            problems.append(f"(and the other {len(combos) - n} combination(s) were not checked: "
                            f"{failing} had failed already)")
            break
        seed = base.seed_for(combo)
        seeds.append(seed)
        try:
            exp = base.resolve(combo, seed)
            specs.append(exp.spec.to_dict())
            warnings += [w for w in exp.warnings if w not in warnings]
        except SpecError as exc:
            failing += 1
            problems += [m for m in exc.problems if m not in problems]
    if problems:
        raise SpecError(problems)
    return Plan(base.text, base.name, base.dir, base.overrides, grid, zipped,
                combos, seeds, specs, specs[0]["name"], warnings, replicates)


def sweep_info(p: Plan) -> dict:
    """What sweep.yaml holds: the grid, the fixed overrides, how they combine."""
    return {"spec": p.base_name, "base_dir": str(p.base_dir), "overrides": p.base_overrides,
            "grid": p.grid, "zip": p.zipped, "replicates": p.replicates,
            "combinations": len(p.combos)}


def write_sweep_files(out: Path, p: Plan) -> None:
    from ..rundir.writer import write_atomic

    write_atomic(out / layout.BASE, p.base_text)
    write_atomic(out / layout.SWEEP, yaml.safe_dump(sweep_info(p), sort_keys=False))


def plan_resume(out: Path) -> Plan:
    """The plan of the sweep in ``out``, from its own files only."""
    out = Path(out)
    if not (out / layout.SWEEP).exists() or not (out / layout.BASE).exists():
        raise UsageError(f"--resume {out}: not a sweep directory (no sweep.yaml and "
                         f"base.yaml there)")
    from ..errors import EnvironmentFailure

    try:
        info = yaml.safe_load((out / layout.SWEEP).read_text())
        base = (out / layout.BASE).read_text()
        if not isinstance(info, dict) or not isinstance(info.get("grid"), dict):
            raise ValueError("not a sweep's grid")
    except (OSError, UnicodeDecodeError, yaml.YAMLError, ValueError) as exc:
        raise EnvironmentFailure(f"{out}/{layout.SWEEP}: damaged ({exc}); the completed "
                                 f"runs are in {out}/{layout.RUNS}") from None
    return plan(info.get("spec"), [], info.get("overrides") or [], bool(info.get("zip")),
                grid=info["grid"], base_text=base, base_dir=Path(info.get("base_dir", out)),
                replicates=int(info.get("replicates") or 1))


def plan_for(spec=None, grid=None, fixed=(), zipped: bool = False, replicates: int = 1,
             resume: Path | None = None) -> Plan:
    """The plan of a new sweep (``spec`` and ``grid``: a dict of values or value texts, or
    ``KEY=VALUES`` strings), or, with ``resume``, of the sweep in that directory, which
    then takes nothing else."""
    if resume is not None:
        if grid or fixed:
            raise UsageError("--resume takes the grid from the sweep directory; give no "
                             "KEY=VALUES or --set with it")
        return plan_resume(resume)
    if spec is None:
        raise UsageError("give a SPEC (or --resume DIR)")
    if isinstance(grid, dict):
        return plan(spec, [], list(fixed), zipped, grid=grid, replicates=replicates)
    return plan(spec, list(grid or []), list(fixed), zipped, replicates=replicates)


class SweepInterrupted(Exception):
    """Ctrl-C or SIGTERM stopped the sweep; ``result`` holds every completed combination."""

    def __init__(self, status: str, result):
        super().__init__(status)
        self.status, self.result = status, result


def run_sweep(p: Plan, out: Path, workers: int | None = None, resume: bool = False,
              progress=None, plots: bool = False, executor=None):
    """Run (or finish) a sweep on ``executor`` (default: local worker processes) into
    ``out``; a :class:`~ilcbench.campaign.results.SweepResult`. Ctrl-C or SIGTERM raise
    :class:`SweepInterrupted` once the completed rows are written."""
    from .batch import Batch, remove_stale, stopped_status
    from .results import SweepResult

    out = Path(out)
    runs = out / layout.RUNS
    if not resume:
        out.mkdir(parents=True, exist_ok=True)
        write_sweep_files(out, p)
    runs.mkdir(exist_ok=True)
    jobs, rows = _still_to_run(p, runs, resume, plots)
    remove_stale(runs)
    state = {"written": time.perf_counter()}

    def completed(job, summary):
        rows[job.key] = _row(job.key, p.combos[job.key], p.seeds[job.key], summary, job.run_dir)
        if progress:
            progress(len(rows), len(p.combos))
        if time.perf_counter() - state["written"] > 1.0:
            write_results(out, [rows[i] for i in sorted(rows)])
            state["written"] = time.perf_counter()

    if progress:
        progress(len(rows), len(p.combos))
    status = "completed"
    if jobs:
        from . import executors

        own = executor is None
        executor = executor or executors.make("local", workers, jobs=len(jobs))
        batch = Batch(executor)
        try:
            with batch:
                for job, summary in batch.run_all(jobs):
                    completed(job, summary)
            if own:
                executor.close()
        except (KeyboardInterrupt, Terminated) as exc:
            status = stopped_status(exc)
            for job, summary in batch.salvage():     # finished while the stop was on its way
                rows[job.key] = _row(job.key, p.combos[job.key], p.seeds[job.key], summary,
                                     job.run_dir)
    ordered = [rows[i] for i in sorted(rows)]
    write_results(out, ordered)
    if p.replicate_axis:
        write_replicates(out, ordered, [k for k in p.grid if k not in NOT_SPEC],
                         p.replicate_axis)
    result = SweepResult(out, sweep_info(p), out / layout.RESULTS, status)
    result._rows = ordered          # exactly as written (the table is read back from disk)
    if status != "completed":
        raise SweepInterrupted(status, result)
    return result


def _still_to_run(p: Plan, runs: Path, resume: bool, plots: bool):
    """(jobs to run, rows of the combinations a resumed sweep has completed on disk)."""
    from .batch import Job, completed_summary

    jobs, rows = [], {}
    for index, combo in enumerate(p.combos):
        run_dir = runs / run_name(index, combo)
        summary = completed_summary(run_dir) if resume else None
        if summary is not None:
            rows[index] = _row(index, combo, p.seeds[index], summary, run_dir)
            continue
        if run_dir.exists():
            shutil.rmtree(run_dir)
        jobs.append(Job(index, p.specs[index], run_dir, plots))
    return jobs, rows


def _row(index, combo, seed, summary, run_dir) -> dict:
    row = {"index": index, **{k: _cell(v) for k, v in combo.items() if k != "seed"}}
    for col in RESULT_COLUMNS:
        row[col] = summary.get(col)
    row["seed"] = seed
    row["error"] = summary.get("error", "")
    row["run"] = f"runs/{Path(run_dir).name}"
    return row


def _cell(value):
    return value if isinstance(value, int | float | str | bool) or value is None else \
        json.dumps(value)


def write_results(out: Path, rows: list[dict], name: str = layout.RESULTS) -> None:
    """results.csv: integers stay integers, None is an empty cell, floats read back exactly."""
    import csv
    import io

    from ..rundir import writer as storage

    columns = list(dict.fromkeys(k for r in rows for k in r)) or ["index"]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for r in rows:
        writer.writerow(["" if r.get(c) is None else repr(r[c]) if isinstance(r[c], float)
                         else r[c] for c in columns])
    storage.write_atomic(out / name, buffer.getvalue())


def spread(values) -> dict:
    """Mean, standard deviation and quantiles (5 %, 50 %, 95 %) of the finite values."""
    import numpy as np

    v = np.asarray([x for x in values if x is not None], float)
    v = v[np.isfinite(v)]
    if not len(v):
        return {"mean": None, "std": None, "q05": None, "median": None, "q95": None}
    q05, q50, q95 = np.quantile(v, [0.05, 0.5, 0.95])
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
            "q05": float(q05), "median": float(q50), "q95": float(q95)}


def write_replicates(out: Path, rows: list[dict], keys: list[str], axis: str) -> None:
    """replicates.csv: one row per combination, aggregated over its replicates (Wang 2000
    Theorem 4's bounds hold for every noise realisation: their spread is what to look at)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(json.dumps(r.get(k)) for k in keys), []).append(r)
    table = []
    for members in groups.values():
        line = {k: members[0].get(k) for k in keys}
        line |= {"runs": len(members), "axis": axis,
                 "completed": sum(m["status"] == "completed" for m in members),
                 "monotone_fraction": sum(m.get("monotone") is True for m in members)
                 / len(members)}
        for metric in ("e_final", "e0"):
            line |= {f"{metric}_{k}": v for k, v in
                     spread(m.get(metric) for m in members).items()}
        table.append(line)
    write_results(out, table, layout.REPLICATES)


def dry_run_lines(p: Plan) -> list[str]:
    return [f"{run_name(i, c)}: " + " ".join(p.overrides(i)) for i, c in enumerate(p.combos)]


__all__ = ["parse_values", "combinations", "plan", "plan_resume", "run_sweep"]

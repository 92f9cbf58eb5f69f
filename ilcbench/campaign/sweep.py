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
import os
import re
import shutil
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from ..errors import SpecError, UsageError

FUNCTION = re.compile(r"^\s*(linspace|logspace|range)\s*\((.*)\)\s*$")
RESULT_COLUMNS = ("seed", "e0", "e_final", "e_peak", "peak_ratio", "monotone",
                  "first_nonmonotone", "cycling", "trials", "iterations",
                  "iterations_to_tolerance", "status", "condition", "condition_verdict")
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


def parse_values(text) -> list:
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


def plan(spec_path=None, assignments: list[str] | None = None,
         overrides: list[str] | None = None, zipped: bool = False,
         grid: dict[str, list] | None = None, base_text: str | None = None,
         base_dir: Path | None = None, replicates: int = 1) -> Plan:
    """The combinations a sweep will run: ``grid``, else CLI assignments, else the spec's
    ``sweep:`` section. Every combination is validated and built (all problems at once)."""
    from ..simulation.experiment import build
    from ..spec.load import apply_overrides, parse_yaml, read_spec_file, validate

    overrides = list(overrides or [])
    if base_text is None:
        data, source = read_spec_file(spec_path)
        base_text = Path(spec_path).read_text(encoding="utf-8")
        base_dir = Path(spec_path).resolve().parent
        base_name = str(spec_path)
    else:
        base_name = str(spec_path or "base.yaml")
        data, source = parse_yaml(base_text, base_name)
        source.base_dir = Path(base_dir or ".")
    data = apply_overrides(data, overrides, source)
    grid = dict(grid) if grid else parse_assignments(assignments or [])
    if "storage" not in data and not any(k.startswith("storage") for k in grid):
        # a sweep keeps the first and last trajectories of each run unless told otherwise:
        # its curves and heat maps need the metrics only
        data["storage"] = {"trajectories": "first_last"}
    section = data.get("sweep") if isinstance(data.get("sweep"), dict) else None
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
    raw_seed = data.get("seed", 0)
    base_seed = raw_seed if isinstance(raw_seed, int) and raw_seed >= 0 else 0
    seeds, specs, problems, warnings = [], [], [], []
    failing = 0
    for n, combo in enumerate(combos):
        if failing >= MAX_FAILING:
            problems.append(f"(and the other {len(combos) - n} combination(s) were not checked: "
                            f"{failing} had failed already)")
            break
        seed = combo["seed"] if "seed" in combo else combination_seed(base_seed, combo)
        seeds.append(seed)
        texts = [f"{k}={json.dumps(v)}" for k, v in combo.items() if k not in NOT_SPEC]
        try:
            src = type(source)(source.name, dict(source.lines), dict(source.overrides),
                               source.base_dir)
            d = apply_overrides(data, texts + [f"seed={json.dumps(seed)}"], src)
            exp = build(validate(d, src), src)
            specs.append(exp.spec.to_dict())
            warnings += [w for w in exp.warnings if w not in warnings]
        except SpecError as exc:
            failing += 1
            problems += [m for m in exc.problems if m not in problems]
    if problems:
        raise SpecError(problems)
    return Plan(base_text, base_name, Path(source.base_dir).resolve(), overrides, grid, zipped,
                combos, seeds, specs, specs[0]["name"], warnings, replicates)


def _run_one(args) -> dict:
    """Worker: one combination into its run directory (written beside it, then renamed into
    place: it appears whole, once); never raises for a failing run."""
    spec_data, final, plots = args
    from .. import api
    from ..interrupts import Terminated

    final = Path(final)
    tmp = final.with_name(f".tmp-{final.name}-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        result = api.run(spec_data, [], out=tmp, plots=plots, argv=["ilcbench sweep"])
        summary = dict(result.summary)
        summary["error"] = result.message if result.status == "failed" else ""
        summary["max_errors"] = [float(v) for v in result.max_errors]   # for tune's objectives
    except (KeyboardInterrupt, Terminated):
        raise
    except Exception as exc:  # a combination that raises is a result, not a sweep failure
        summary = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
    if summary.get("status") == "interrupted":    # left as .tmp-*: resume runs it again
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
        meta = json.loads((run_dir / "meta.json").read_text())
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    ended = isinstance(meta, dict) and meta.get("status") in ("completed", "diverged", "failed")
    return summary if ended and isinstance(summary, dict) else None


def write_sweep_files(out: Path, p: Plan) -> None:
    from ..rundir import writer as storage

    storage.write_atomic(out / "base.yaml", p.base_text)
    storage.write_atomic(out / "sweep.yaml", yaml.safe_dump({
        "spec": p.base_name, "base_dir": str(p.base_dir), "overrides": p.base_overrides,
        "grid": p.grid, "zip": p.zipped, "replicates": p.replicates,
        "combinations": len(p.combos)}, sort_keys=False))


def plan_resume(out: Path) -> Plan:
    """The plan of the sweep in ``out``, from its own files only."""
    out = Path(out)
    if not (out / "sweep.yaml").exists() or not (out / "base.yaml").exists():
        raise UsageError(f"--resume {out}: not a sweep directory (no sweep.yaml and "
                         f"base.yaml there)")
    from ..rundir.writer import EnvironmentFailure

    try:
        info = yaml.safe_load((out / "sweep.yaml").read_text())
        base = (out / "base.yaml").read_text()
    except (OSError, yaml.YAMLError) as exc:
        raise EnvironmentFailure(f"{out}/sweep.yaml: damaged ({exc})") from None
    return plan(info.get("spec"), [], info.get("overrides") or [], bool(info.get("zip")),
                grid=info["grid"], base_text=base, base_dir=Path(info.get("base_dir", out)),
                replicates=int(info.get("replicates") or 1))


class SweepInterrupted(Exception):
    def __init__(self, status: str, result: dict):
        self.status, self.result = status, result


def run_sweep(p: Plan, out: Path, workers: int | None = None, resume: bool = False,
              progress=None, plots: bool = False, executor=None) -> dict:
    """Run (or finish) a sweep on ``executor`` (default: local worker processes); return
    {'results': rows, 'failed': n, 'path': out, 'status': 'completed'}. Ctrl-C or SIGTERM
    raise :class:`SweepInterrupted` once the completed rows are written."""
    import signal

    from ..interrupts import Terminated, signals_as_flag
    from . import executors

    out = Path(out)
    runs = out / "runs"
    if not resume:
        out.mkdir(parents=True, exist_ok=True)
        write_sweep_files(out, p)
    runs.mkdir(exist_ok=True)
    jobs, rows = [], {}
    for index, combo in enumerate(p.combos):
        run_dir = runs / run_name(index, combo)
        summary = completed_summary(run_dir) if resume else None
        if summary is not None:
            rows[index] = _row(index, combo, p.seeds[index], summary, run_dir)
            continue
        if run_dir.exists():
            shutil.rmtree(run_dir)
        jobs.append((index, combo, (p.specs[index], str(run_dir), plots)))
    for stale in runs.glob(".tmp-*"):           # runs cut short by an interrupt or a kill
        shutil.rmtree(stale, ignore_errors=True)
    own = executor is None
    state = {"done": len(rows), "written": time.perf_counter()}

    def completed(index, combo, summary, run_dir):
        rows[index] = _row(index, combo, p.seeds[index], summary, run_dir)
        state["done"] += 1
        if progress:
            progress(state["done"], len(p.combos))
        if time.perf_counter() - state["written"] > 1.0:
            write_results(out, [rows[i] for i in sorted(rows)])
            state["written"] = time.perf_counter()

    if progress:
        progress(state["done"], len(p.combos))
    status = "completed"
    try:
        if jobs:
            executor = executor or executors.make("local", workers, jobs=len(jobs))
            inline = isinstance(executor, executors.Inline)
            with signals_as_flag(active=not inline) as stop:
                try:
                    futures = {executor.submit(_run_one, args): (index, combo, Path(args[1]))
                               for index, combo, args in jobs}
                    pending = set(futures)
                    while pending and not stop:
                        done, pending = executor.wait(pending, timeout=0.2)
                        for future in done:
                            index, combo, run_dir = futures[future]
                            try:
                                summary = executor.result(future)
                            except (KeyboardInterrupt, Terminated):
                                raise
                            except Exception as exc:   # the backend gave up on it
                                summary = {"status": "failed",
                                           "error": f"{type(exc).__name__}: {exc}"}
                            completed(index, combo, summary, run_dir)
                except BaseException:
                    executor.stop()
                    raise
                if stop:
                    executor.stop()
                    raise KeyboardInterrupt if stop[0] == signal.SIGINT else Terminated()
            if own:
                executor.close()
    except KeyboardInterrupt:
        status = "interrupted"
    except Terminated:
        status = "terminated"
    if status != "completed":     # runs that finished while the stop was on its way count
        for index, combo, args in jobs:
            summary = None if index in rows else completed_summary(Path(args[1]))
            if summary is not None:
                rows[index] = _row(index, combo, p.seeds[index], summary, Path(args[1]))
    ordered = [rows[i] for i in sorted(rows)]
    write_results(out, ordered)
    if p.replicate_axis:
        write_replicates(out, ordered, [k for k in p.grid if k not in NOT_SPEC],
                         p.replicate_axis)
    result = {"results": ordered, "failed": sum(r["status"] == "failed" for r in ordered),
              "path": out, "status": status}
    if status != "completed":
        raise SweepInterrupted(status, result)
    return result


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


def write_results(out: Path, rows: list[dict], name: str = "results.csv") -> None:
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
    write_results(out, table, "replicates.csv")


def dry_run_lines(p: Plan) -> list[str]:
    return [f"{run_name(i, c)}: " + " ".join(p.overrides(i)) for i, c in enumerate(p.combos)]


__all__ = ["parse_values", "combinations", "plan", "plan_resume", "run_sweep"]

"""Gain grids: many runs of one spec, in parallel processes, and one table of them.

A sweep directory holds ``sweep.yaml`` (the base spec, the grid and how it was combined),
``runs/NNN-key=value.../`` (one complete run directory per combination) and ``results.csv``
(one row per combination). Each combination's seed derives from the base seed and the
combination's own values (``SeedSequence``), so results depend neither on the number of
workers, nor on their order, nor on the other combinations of the grid.
"""

from __future__ import annotations

import json
import re
import shutil
import zlib
from dataclasses import dataclass
from pathlib import Path

import yaml

from .errors import SpecError, UsageError

FUNCTION = re.compile(r"^\s*(linspace|logspace|range)\s*\((.*)\)\s*$")
RESULT_COLUMNS = ("e0", "e_final", "e_peak", "peak_ratio", "monotone", "first_nonmonotone",
                  "cycling", "iterations", "iterations_to_tolerance", "status", "condition")


def parse_values(text) -> list:
    """``a,b,c`` (each parsed as YAML), ``linspace(a,b,n)``, ``logspace(a,b,n)`` (10^a..10^b),
    ``range(a,b,step)`` (b excluded), or a YAML list."""
    import numpy as np

    if isinstance(text, list):
        return list(text)
    text = str(text)
    match = FUNCTION.match(text)
    if match:
        kind, args_text = match.groups()
        try:
            args = [float(yaml.safe_load(a)) for a in args_text.split(",")]
        except (TypeError, ValueError, yaml.YAMLError):
            raise UsageError(f"'{text}': the arguments of {kind}() must be numbers") from None
        if kind in ("linspace", "logspace"):
            if len(args) != 3 or args[2] < 1 or args[2] != int(args[2]):
                raise UsageError(f"'{text}': {kind}(a, b, n) needs a whole n >= 1")
            values = getattr(np, kind)(args[0], args[1], int(args[2]))
        else:
            if len(args) not in (2, 3) or (len(args) == 3 and args[2] == 0):
                raise UsageError(f"'{text}': range(a, b, step) needs a non-zero step")
            values = np.arange(*args)
        integral = kind == "range" and all(a == int(a) for a in args)
        return [int(v) if integral else float(v) for v in values]
    items, depth, start = [], 0, 0
    for i, ch in enumerate(text):          # split on top-level commas only ([1, 2] stays one)
        depth += ch in "[{("
        depth -= ch in "]})"
        if ch == "," and depth == 0:
            items.append(text[start:i])
            start = i + 1
    items.append(text[start:])
    try:
        return [yaml.safe_load(item) for item in items]
    except yaml.YAMLError as exc:
        raise UsageError(f"'{text}': not a list of YAML values: {exc}") from None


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
    spec_path: Path
    base_overrides: list[str]
    grid: dict[str, list]
    zipped: bool
    combos: list[dict]
    seed: int
    name: str = "sweep"

    def overrides(self, combo: dict) -> list[str]:
        extra = [f"{k}={json.dumps(v)}" for k, v in combo.items()]
        return self.base_overrides + extra + [f"seed={combination_seed(self.seed, combo)}"]


def plan(spec_path, assignments: list[str], overrides: list[str], zipped: bool,
         grid: dict[str, list] | None = None) -> Plan:
    """The combinations a sweep will run: ``grid``, else CLI assignments, else the spec's
    ``sweep:`` section."""
    from .spec import apply_overrides, load, read_spec_file

    # The base spec may be valid only once a combination fills it in (e.g. grid.N swept with
    # grid.h=null), so its sweep: section and seed are read before validation.
    data, source = read_spec_file(spec_path)
    data = apply_overrides(data, overrides, source)
    grid = dict(grid) if grid else parse_assignments(assignments)
    section = data.get("sweep") if isinstance(data.get("sweep"), dict) else None
    if not grid and section:
        grid = {k: parse_values(v) for k, v in (section.get("grid") or {}).items()}
        zipped = zipped or bool(section.get("zip"))
    if not grid:
        raise UsageError("nothing to sweep: give KEY=VALUES (e.g. law.gains.lp=1,2,4,8) or a "
                         "sweep: section in the spec")
    combos = combinations(grid, zipped)
    # validate every combination before starting anything: all problems at once, each once
    specs, problems = [], []
    for combo in combos:
        try:
            specs.append(load(spec_path, overrides + [f"{k}={json.dumps(v)}"
                                                      for k, v in combo.items()])[0])
        except SpecError as exc:
            problems += [m for m in exc.problems if m not in problems]
    if problems:
        raise SpecError(problems)
    seeds = {s.seed for s in specs}
    seed = seeds.pop() if len(seeds) == 1 else int(data.get("seed", 0) or 0)
    return Plan(Path(spec_path), list(overrides), grid, zipped, combos, seed, specs[0].name)


def _run_one(args) -> dict:
    """Worker: one combination into its run directory; never raises."""
    spec_path, overrides, out, plots = args
    from . import api

    try:
        result = api.run(spec_path, overrides, out=out, plots=plots, argv=["ilcbench sweep"])
        summary = dict(result.summary)
        summary["error"] = result.message if result.status == "failed" else ""
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # a combination that raises is a result, not a sweep failure
        summary = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
    return summary


def is_complete(run_dir: Path) -> bool:
    try:
        meta = json.loads((run_dir / "meta.json").read_text())
        return meta.get("status") in ("completed", "diverged") and \
            (run_dir / "summary.json").exists()
    except (OSError, ValueError):
        return False


def run_sweep(p: Plan, out: Path, workers: int | None = None, resume: bool = False,
              progress=None, plots: bool = False) -> dict:
    """Run (or finish) a sweep; return {'results': rows, 'failed': n, 'path': out}."""
    import os
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import get_context

    from . import storage

    out = Path(out)
    runs = out / "runs"
    if resume:
        if not (out / "sweep.yaml").exists():
            raise UsageError(f"--resume {out}: no sweep.yaml there (not a sweep directory)")
    else:
        if out.exists() and any(out.iterdir()):
            raise UsageError(f"--out {out}: directory exists and is not empty; use --resume "
                             f"{out} to finish an interrupted sweep")
        out.mkdir(parents=True, exist_ok=True)
        storage.write_atomic(out / "sweep.yaml", yaml.safe_dump({
            "spec": str(p.spec_path), "overrides": p.base_overrides, "grid": p.grid,
            "zip": p.zipped, "seed": p.seed, "combinations": len(p.combos)}, sort_keys=False))
    runs.mkdir(exist_ok=True)
    jobs, rows = [], {}
    for index, combo in enumerate(p.combos):
        run_dir = runs / run_name(index, combo)
        if resume and is_complete(run_dir):
            rows[index] = _row(index, combo, json.loads((run_dir / "summary.json").read_text()),
                               run_dir)
            continue
        if run_dir.exists():
            shutil.rmtree(run_dir)   # an incomplete run of an interrupted sweep: run it again
        jobs.append((index, combo, (str(p.spec_path), p.overrides(combo), str(run_dir), plots)))
    workers = max(1, min(workers or os.cpu_count() or 1, max(1, len(jobs))))
    done = len(rows)
    if progress:
        progress(done, len(p.combos))
    if jobs and workers == 1:
        for index, combo, args in jobs:
            rows[index] = _row(index, combo, _run_one(args), Path(args[2]))
            done += 1
            if progress:
                progress(done, len(p.combos))
    elif jobs:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(_run_one, args): (index, combo, Path(args[2]))
                       for index, combo, args in jobs}
            for future in as_completed(futures):
                index, combo, run_dir = futures[future]
                rows[index] = _row(index, combo, future.result(), run_dir)
                done += 1
                if progress:
                    progress(done, len(p.combos))
    ordered = [rows[i] for i in sorted(rows)]
    write_results(out, ordered, p)
    return {"results": ordered, "failed": sum(r["status"] == "failed" for r in ordered),
            "path": out}


def _row(index, combo, summary, run_dir) -> dict:
    row = {"index": index, **{k: _cell(v) for k, v in combo.items()}}
    for col in RESULT_COLUMNS:
        row[col] = summary.get(col)
    row["error"] = summary.get("error", "")
    row["run"] = f"runs/{run_dir.name}"
    return row


def _cell(value):
    return value if isinstance(value, int | float | str | bool) or value is None else \
        json.dumps(value)


def write_results(out: Path, rows: list[dict], p: Plan) -> None:
    import pandas as pd

    from . import storage

    frame = pd.DataFrame(rows)
    storage.write_atomic(out / "results.csv", frame.to_csv(index=False))


def dry_run_lines(p: Plan) -> list[str]:
    return [f"{run_name(i, c)}: " + " ".join(p.overrides(c)) for i, c in enumerate(p.combos)]


__all__ = ["parse_values", "combinations", "plan", "run_sweep"]

"""The ``ilcbench`` command: argument parsing only; the work is in :mod:`ilcbench.api`.

Heavy libraries (numpy, numba, h5py, matplotlib, scipy) are imported inside the commands,
so ``ilcbench --help`` answers at once.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from . import __version__

app = typer.Typer(
    name="ilcbench",
    help="Run Iterative Learning Control experiments from YAML specs.\n\n"
         "Examples:\n\n"
         "  ilcbench run configs/wang_anticipatory.yaml\n\n"
         "  ilcbench run configs/delchev_pdp.yaml law.gains.lv=4 --out /tmp/lv4\n\n"
         "  ilcbench check configs/delchev_pdp.yaml\n\n"
         "  ilcbench list",
    no_args_is_help=True, add_completion=False, rich_markup_mode=None,
    context_settings={"help_option_names": ["-h", "--help"]})

_state = {"debug": False}

SpecArg = Annotated[Path, typer.Argument(help="spec file (YAML), e.g. configs/delchev_pdp.yaml",
                                          show_default=False)]
OverridesArg = Annotated[list[str] | None, typer.Argument(
    help="overrides KEY=VALUE with dotted keys and YAML values, e.g. law.gains.lp=4",
    show_default=False)]


def _version(value: bool):
    if value:
        typer.echo(f"ilcbench {__version__}")
        raise typer.Exit()


@app.callback()
def main_options(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="print the version and exit")] = False,
    debug: Annotated[bool, typer.Option("--debug", help="show tracebacks of errors")] = False,
):
    _state["debug"] = debug


def _fail(exc: BaseException) -> None:
    from .errors import IlcbenchError, SpecError

    if _state["debug"]:   # the traceback first; the exit code stays the contract's
        import traceback

        traceback.print_exception(exc)
    if isinstance(exc, SpecError):  # one `file:line: field: message` line per problem
        typer.echo(str(exc), err=True)
        raise typer.Exit(exc.exit_code)
    if isinstance(exc, IlcbenchError):
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(exc.exit_code)
    if isinstance(exc, KeyboardInterrupt):
        typer.echo("interrupted", err=True)
        raise typer.Exit(130)
    typer.echo(f"internal error: {type(exc).__name__}: {exc}\n(rerun with --debug for the "
               f"traceback)", err=True)
    raise typer.Exit(1)


class _Progress:
    """A progress bar on a terminal; nothing when output goes to a file or a pipe."""

    def __init__(self, total: int, enabled: bool, what: str = "iterations"):
        self.bar = None
        if enabled and sys.stderr.isatty():
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
            )

            self.bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                                MofNCompleteColumn(), TextColumn("{task.fields[err]}"),
                                TimeElapsedColumn(), transient=True, console=None)
            self.task = self.bar.add_task(what, total=total, err="")

    def __enter__(self):
        if self.bar:
            self.bar.start()
        return self

    def __call__(self, i, row):
        if self.bar:
            self.bar.update(self.task, completed=i + 1, err=f"max error {row['max_error']:.3e}")

    def set(self, done, total):
        if self.bar:
            self.bar.update(self.task, completed=done, total=total)

    def __exit__(self, *exc):
        if self.bar:
            self.bar.stop()


def _table(rows: list[dict], limit: int = 12) -> str:
    lines = [f"{'iteration':>9}  {'max error':>12}  {'RMS error':>12}"]
    shown = rows if len(rows) <= limit else rows[: limit // 2] + [None] + rows[-limit // 2:]
    for r in shown:
        lines.append(f"{'...':>9}" if r is None else
                     f"{r['iteration']:>9d}  {r['max_error']:>12.4e}  {r['rms_error']:>12.4e}")
    return "\n".join(lines)


@app.command()
def run(spec: SpecArg, overrides: OverridesArg = None,
        out: Annotated[Path | None, typer.Option(
            "--out", "-o", help="run directory (must not exist or be empty); default "
            "results/<name>/<UTC time>-<spec hash>/")] = None,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no table, no progress")]
        = False,
        no_plots: Annotated[bool, typer.Option("--no-plots", help="skip the figures")] = False):
    """Run one experiment and write its run directory.

    Example: ilcbench run configs/delchev_pdp.yaml law.gains.lv=4 iterations=20
    """
    from . import api
    from .spec import load

    try:
        total = load(spec, overrides or [])[0].iterations + 1
        with _Progress(total, not quiet) as progress:
            result = api.run(spec, overrides or [], out=out, progress=progress,
                             argv=sys.argv, plots=not no_plots)
    except BaseException as exc:  # noqa: BLE001 - every error leaves through _fail
        if isinstance(exc, typer.Exit | SystemExit):
            raise
        _fail(exc)
    if not quiet:
        typer.echo(_table(result.metrics))
    s = result.summary
    if result.status == "completed":
        trend = "monotone" if s.get("monotone") else (
            f"not monotone (first rise at iteration {s.get('first_nonmonotone')})")
        cond = f", condition {s['condition']:.4g}" if s.get("condition") is not None else ""
        cyc = "; the error alternates (2-cycle)" if s.get("cycling") else ""
        typer.echo(f"completed: e0 = {s['e0']:.4e}, e_final = {s['e_final']:.4e}, "
                   f"{trend}{cond}{cyc}")
        if result.message:
            typer.echo(result.message)
    else:
        typer.echo(f"{result.status}: {result.message}", err=True)
    typer.echo(f"run directory: {result.path}")
    raise typer.Exit(result.exit_code)


def _sweep_table(rows: list[dict], keys: list[str]) -> str:
    def num(v, fmt="10.3e"):
        return format(v, fmt) if isinstance(v, float) and v == v else "-".rjust(10)

    lines = [f"{'combination':<30} {'status':<10} {'e0':>10} {'e_final':>10} {'peak/e0':>10} "
             f"monotone"]
    for r in rows:
        label = ", ".join(f"{k.split('.')[-1]}={r[k]}" for k in keys)[:30]
        lines.append(f"{label:<30} {r['status']:<10} {num(r.get('e0'))} {num(r.get('e_final'))} "
                     f"{num(r.get('peak_ratio'), '10.3f')} {r.get('monotone')}")
    return "\n".join(lines)


@app.command()
def sweep(spec: SpecArg,
          assignments: Annotated[list[str] | None, typer.Argument(
              help="KEY=VALUES: a,b,c | linspace(a,b,n) | logspace(a,b,n) | range(a,b,step); "
                   "several keys make a grid", show_default=False)] = None,
          out: Annotated[Path | None, typer.Option(
              "--out", "-o", help="sweep directory; default results/<name>/sweep-<UTC time>")]
          = None,
          workers: Annotated[int | None, typer.Option(
              "--workers", "-j", help="worker processes (default: all cores)")] = None,
          zipped: Annotated[bool, typer.Option(
              "--zip", help="pair the keys' values instead of a full grid")] = False,
          resume: Annotated[Path | None, typer.Option(
              "--resume", help="finish an interrupted sweep in this directory")] = None,
          dry_run: Annotated[bool, typer.Option("--dry-run", help="list the combinations")]
          = False,
          override: Annotated[list[str] | None, typer.Option(
              "--set", help="a fixed KEY=VALUE override for every combination")] = None,
          run_plots: Annotated[bool, typer.Option(
              "--run-plots", help="also draw each run's figures")] = False):
    """Run a grid of experiments in parallel and tabulate them in results.csv.

    Example: ilcbench sweep configs/delchev_pdp_matched.yaml law.gains.lp=1,2,4,8 law.gains.lv=0
    """
    import datetime as dt

    from . import sweep as sw

    try:
        if resume is not None:
            import yaml

            info = yaml.safe_load((resume / "sweep.yaml").read_text()) \
                if (resume / "sweep.yaml").exists() else None
            if info is None:
                from .errors import UsageError

                raise UsageError(f"--resume {resume}: no sweep.yaml there")
            plan = sw.plan(info["spec"], [], info["overrides"], info["zip"], grid=info["grid"])
            out = resume
        else:
            plan = sw.plan(spec, assignments or [], override or [], zipped)
        if dry_run:
            for line in sw.dry_run_lines(plan):
                typer.echo(line)
            typer.echo(f"{len(plan.combos)} combination(s)")
            return
        if out is None:
            from .spec import load

            name = load(spec, override or [])[0].name
            stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
            out = Path("results") / name / f"sweep-{stamp}"
        with _Progress(len(plan.combos), True, "runs") as progress:
            result = sw.run_sweep(plan, out, workers=workers, resume=resume is not None,
                                  progress=progress.set if progress.bar else None,
                                  plots=run_plots)
        from .plots import sweep_plots

        sweep_plots(out)
    except BaseException as exc:  # noqa: BLE001
        if isinstance(exc, typer.Exit | SystemExit):
            raise
        _fail(exc)
    rows = result["results"]
    typer.echo(_sweep_table(rows, list(plan.grid)))
    typer.echo(f"sweep directory: {out} ({len(rows)} runs, {result['failed']} failed)")
    raise typer.Exit(1 if result["failed"] else 0)


@app.command()
def validate(spec: SpecArg, overrides: OverridesArg = None):
    """Load and validate a spec (no simulation). Exit 0 if valid, 2 with every problem if not.

    Example: ilcbench validate configs/wang_discrete.yaml
    """
    from . import api

    try:
        s = api.validate(spec, overrides or [])
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    typer.echo(f"{spec}: valid ({s.plant.kind}, {s.law.kind}, {s.iterations} iterations)")


@app.command()
def check(spec: SpecArg, overrides: OverridesArg = None,
          as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")]
          = False,
          plot_dir: Annotated[Path, typer.Option(
              "--plot-dir", help="where a condition curve (Delchev Fig. 4) is saved")]
          = Path("results/check"),
          box_position: Annotated[float, typer.Option(
              help="half-width of the state box around the reference, positions [rad]")] = 0.2,
          box_rate: Annotated[float, typer.Option(
              help="half-width of the state box, rates [rad/s]")] = 0.5):
    """Evaluate the law's convergence condition for the spec's plant: value, worst point,
    verdict (Wang 1998 (4), Wang 2000 (13)/(43), Delchev (11), lifted systems).

    Example: ilcbench check configs/delchev_pdp.yaml --json
    """
    from . import api

    try:
        result = api.check(spec, overrides or [], plot_dir=plot_dir, box_position=box_position,
                           box_rate=box_rate)
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    typer.echo(f"law:       {result['law']}")
    typer.echo(f"condition: {result.get('condition')}  ({result.get('equation', '')})")
    if result.get("value") is not None:
        typer.echo(f"value:     {result['value']:.6g}"
                   + (f"  (model set: {result['model_value']:.6g})"
                      if result.get("model_value") is not None else ""))
    if "spectral_radius" in result:
        typer.echo(f"spectral radius: {result['spectral_radius']:.6g}")
    if result.get("worst"):
        typer.echo(f"worst at:  {result['worst']}")
    typer.echo(f"verdict:   {result['verdict']}")
    if result.get("note"):
        typer.echo(f"note:      {result['note']}")
    if result.get("plot"):
        typer.echo(f"plot:      {result['plot']}")


@app.command()
def report(dirs: Annotated[list[Path], typer.Argument(help="run or sweep directories",
                                                      show_default=False)],
           out: Annotated[Path | None, typer.Option(
               "--out", "-o", help="report directory (default: results/report-<UTC time>)")]
           = None):
    """Write report.html (self-contained) and report.md from stored results; no simulation.

    Example: ilcbench report results/delchev_pdp/20261212-083000-1a2b3c4d
    """
    import datetime as dt

    from .report import build

    if out is None:
        out = Path("results") / ("report-" + dt.datetime.now(dt.UTC)
                                 .strftime("%Y%m%d-%H%M%S"))
    try:
        html_path, md_path = build(dirs, out)
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    typer.echo(f"report: {html_path}\nmarkdown: {md_path}")


@app.command("list")
def list_(as_json: Annotated[bool, typer.Option("--json", help="print as JSON")] = False):
    """List registered plants (with parameter sets), references, feedback controllers, laws.

    Example: ilcbench list
    """
    from . import api

    cat = api.catalogue()
    if as_json:
        typer.echo(json.dumps(cat, indent=2))
        return
    headings = {"plant": "plants", "reference": "references", "law": "learning laws",
                "feedback": "feedback controllers"}
    for section, entries in cat.items():
        typer.echo(f"{headings.get(section, section)}:")
        for name, entry in entries.items():
            extra = ""
            if entry.get("parameter_sets"):
                extra = f"  [sets: {', '.join(entry['parameter_sets'])}]"
            typer.echo(f"  {name:<22} {entry['title']}{extra}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()

"""The ``ilcbench`` command: argument parsing only; the work is in :mod:`ilcbench.api`.

Heavy libraries (numpy, numba, h5py, matplotlib, scipy) are imported inside the commands,
so ``ilcbench --help`` answers at once.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from .version import __version__

app = typer.Typer(
    name="ilcbench",
    help="Run Iterative Learning Control experiments from YAML specs.\n\n"
         "Examples:\n\n"
         "  ilcbench run configs/wang_anticipatory.yaml\n\n"
         "  ilcbench run configs/delchev_pdp.yaml law.gains.lv=4 --out /tmp/lv4\n\n"
         "  ilcbench check configs/delchev_pdp.yaml\n\n"
         "  ilcbench sweep configs/delchev_pdp_matched.yaml law.gains.lv=1,2,4,8\n\n"
         "  ilcbench session rehearse configs/machine_rehearsal.yaml --outlier 4\n\n"
         "  ilcbench list\n\n"
         "Installed without a clone? `ilcbench examples .` copies the configs here.",
    no_args_is_help=True, add_completion=False, rich_markup_mode=None,
    context_settings={"help_option_names": ["-h", "--help"]})

_state = {"debug": False}

SpecArg = Annotated[Path, typer.Argument(help="spec file (YAML), e.g. configs/delchev_pdp.yaml",
                                          show_default=False)]
OverridesArg = Annotated[list[str] | None, typer.Argument(
    help="overrides KEY=VALUE with dotted keys and YAML values, e.g. law.gains.lp=4",
    show_default=False)]
# the options sweep and tune share
ResumableSpecArg = Annotated[Path | None, typer.Argument(
    help="spec file (YAML); not needed with --resume", show_default=False)]
FixedOpt = Annotated[list[str] | None, typer.Option(
    "--set", help="a fixed KEY=VALUE override for every run")]
WorkersOpt = Annotated[int | None, typer.Option(
    "--workers", "-j", min=1, help="worker processes (default: all cores)")]
ExecutorOpt = Annotated[str, typer.Option(
    "--executor", help="local (worker processes on this machine) or dask")]
SchedulerOpt = Annotated[str | None, typer.Option(
    "--scheduler", help="a Dask scheduler's address (default: $DASK_SCHEDULER_ADDRESS, else a "
                        "LocalCluster)")]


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
    from .interrupts import Terminated, ignore

    ignore()                 # reporting this must not be cut short by another signal
    if isinstance(exc, typer.Exit | SystemExit):
        raise exc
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
    if isinstance(exc, Terminated):
        typer.echo("terminated", err=True)
        raise typer.Exit(143)
    if isinstance(exc, OSError):   # the machine refused: a full disk, a read-only directory
        import errno

        what = "no space left on device" if exc.errno == errno.ENOSPC else \
            (exc.strerror or str(exc))
        typer.echo(f"error: {what}" + (f": {exc.filename}" if exc.filename else ""), err=True)
        raise typer.Exit(1)
    typer.echo(f"internal error: {type(exc).__name__}: {exc}\n(rerun with --debug for the "
               f"traceback)", err=True)
    raise typer.Exit(1)


def _warn(warnings) -> None:
    for w in warnings:
        typer.echo(f"warning: {w}", err=True)


class _Progress:
    """A progress bar on a terminal; nothing when output goes to a file or a pipe."""

    def __init__(self, total: int, enabled: bool, what: str = "iterations"):
        self.bar = None
        self.total, self.shown = total, 0.0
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
        # at most 20 updates a second: a long study runs thousands of iterations a second
        if self.bar and (time.monotonic() - self.shown > 0.05 or i + 1 == self.total):
            self.shown = time.monotonic()
            self.bar.update(self.task, completed=i + 1, err=f"max error {row['max_error']:.3e}")

    def set(self, done, total):
        if self.bar:
            self.bar.update(self.task, completed=done, total=total)

    def __exit__(self, *exc):
        if self.bar:
            self.bar.stop()


def _table(columns: dict, limit: int = 12) -> str:
    lines = [f"{'iteration':>9}  {'max error':>12}  {'RMS error':>12}"]
    n = len(columns.get("iteration", ()))
    shown = list(range(n)) if n <= limit else \
        list(range(limit // 2)) + [None] + list(range(n - limit // 2, n))
    for r in shown:
        lines.append(f"{'...':>9}" if r is None else
                     f"{int(columns['iteration'][r]):>9d}  {columns['max_error'][r]:>12.4e}  "
                     f"{columns['rms_error'][r]:>12.4e}")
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

    \b
    Example:
      ilcbench run configs/delchev_pdp.yaml law.gains.lv=4 iterations=20
    """
    from . import api
    from . import interrupts as signals

    # the helper main() forked to load matplotlib on the idle core while this process loads
    # the run machinery; without one (no fork here, or called other than by main) this
    # process draws them
    figures = _state.pop("figures", None)
    try:
        exp = api.prepare(spec, overrides or [])      # validated once here, warnings shown
        _warn(exp.warnings)
        shown = list(exp.warnings)        # api.run may add some (the disk may fill)
        with _Progress(exp.spec.iterations + 1, not quiet) as progress:
            result = api.run(spec, overrides or [], out=out, progress=progress,
                             argv=sys.argv, plots=not no_plots, experiment=exp,
                             figures=figures)
        signals.ignore()              # the files are final: only the report is left
    except BaseException as exc:  # noqa: BLE001 - every error leaves through _fail
        _fail(exc)
    finally:
        if figures is not None:
            figures.close()
    if not quiet:
        typer.echo(_table(result.columns))
    s = result.summary
    if result.status == "completed":
        typer.echo(_run_line(s, result.condition))
        if result.message:
            typer.echo(result.message)
    else:
        typer.echo(f"{result.status}: {result.message}", err=True)
    _warn(w for w in result.warnings if w not in shown)
    typer.echo(f"run directory: {result.path}")
    raise typer.Exit(result.exit_code)


def _run_line(s: dict, condition=None) -> str:
    """A completed run's line: its errors, what its e^max did (monotone, rising at the end,
    a 2-cycle) and, apart, the convergence condition (``Condition.__str__``: its own
    deciding digits; what a condition promises is monotone in its own norm, not e^max)."""
    on = s.get("monotone_on") or "max"
    what = "e^max" if on == "max" else f"e^{on}"
    rising = s.get("rising_since")
    if not s.get("monotone"):
        trend = (f"{what} not monotone (first rise at iteration {s.get('first_nonmonotone')}"
                 + (f", rising since iteration {rising})" if rising is not None and
                    on == "max" else ")"))
    else:
        trend = f"{what} monotone"
    if rising is not None and (s.get("monotone") or on != "max"):
        trend += f", e^max rising since iteration {rising}"
    reach = (f" (e_final_reachable = {s['e_final_reachable']:.4e}: the rest is out of the "
             f"input's reach)" if s.get("unreachable_dominates")
             and s.get("e_final_reachable") is not None else "")
    cyc = "; the error alternates (2-cycle)" if s.get("cycling") else ""
    if condition is None and s.get("condition") is not None:     # a summary read from disk
        from .analysis import Condition

        condition = Condition("", s.get("condition_equation") or "",
                              s.get("condition_verdict") or "not applicable", s["condition"])
    cond = f"; {condition}" if condition is not None and condition.value is not None else ""
    return (f"completed: e0 = {s['e0']:.4e}, e_final = {s['e_final']:.4e}{reach}, "
            f"{trend}{cyc}{cond}")


def _combination_labels(rows: list[dict], keys: list[str]) -> tuple[list[str], int]:
    """Each row's "key=value, ..." label (a float to 6 digits) cut to a column of 30-60
    characters with an ellipsis, and the column's width."""
    def value(v):
        return format(v, ".6g") if isinstance(v, float) else str(v)

    labels = [", ".join(f"{k.split('.')[-1]}={value(r[k])}" for k in keys) or "all"
              for r in rows]
    width = min(max([30, *map(len, labels)]), 60)
    return [t if len(t) <= width else t[:width - 1] + "…" for t in labels], width


def _labelled_table(rows: list[dict], keys: list[str], header: str, cells) -> str:
    """One line per row: its combination label, then ``cells(row)``; ``header`` above."""
    labels, width = _combination_labels(rows, keys)
    return "\n".join([f"{'combination':<{width}} {header}"] + [
        f"{label:<{width}} {cells(r)}" for r, label in zip(rows, labels, strict=True)])


def _sweep_table(rows: list[dict], keys: list[str]) -> str:
    """The combinations with their results; a swept float to 6 digits (results.csv has it
    exactly), a label too long for the column cut with an ellipsis, never mid-number."""
    def num(v, fmt="10.3e"):
        return format(v, fmt) if isinstance(v, float) and v == v else "-".rjust(10)

    def rising(r):       # e^max rising at the end (metrics.rising_since): since iteration K
        k = r.get("rising_since")
        return "-" if k is None or k == "" or k != k else f"since {int(k)}"

    return _labelled_table(
        rows, keys, f"{'status':<10} {'e0':>10} {'e_final':>10} {'peak/e0':>10} monotone "
                    f"rising",
        lambda r: f"{r['status']:<10} {num(r.get('e0'))} {num(r.get('e_final'))} "
                  f"{num(r.get('peak_ratio'), '10.3f')} {str(r.get('monotone')):<8} "
                  f"{rising(r)}")


def _replicates_table(rows: list[dict], keys: list[str]) -> str:
    """Per combination: its runs, e_final's median and 5-95 % range, the monotone share."""
    return _labelled_table(
        rows, [k for k in keys if k != "replicate"],
        f"{'runs':>4} {'e_final median':>15} {'5 %':>10} {'95 %':>10} monotone",
        lambda r: f"{int(r['runs']):>4} {r['e_final_median']:>15.3e} "
                  f"{r['e_final_q05']:>10.3e} {r['e_final_q95']:>10.3e} "
                  f"{r['monotone_fraction']:.0%}")


@app.command()
def sweep(spec: ResumableSpecArg = None,
          assignments: Annotated[list[str] | None, typer.Argument(
              help="KEY=VALUES: a,b,c | linspace(a,b,n) | logspace(a,b,n) | range(a,b,step); "
                   "several keys make a grid", show_default=False)] = None,
          out: Annotated[Path | None, typer.Option(
              "--out", "-o", help="sweep directory; default results/<name>/sweep-<UTC time>")]
          = None,
          workers: WorkersOpt = None,
          zipped: Annotated[bool, typer.Option(
              "--zip", help="pair the keys' values instead of a full grid")] = False,
          resume: Annotated[Path | None, typer.Option(
              "--resume", help="finish the interrupted sweep in this directory (no SPEC "
                               "needed)")] = None,
          dry_run: Annotated[bool, typer.Option(
              "--dry-run", help="validate every combination and list them")] = False,
          override: FixedOpt = None,
          run_plots: Annotated[bool, typer.Option(
              "--run-plots", help="also draw each run's figures")] = False,
          no_plots: Annotated[bool, typer.Option(
              "--no-plots", help="skip the sweep's figures (curves, heat maps)")] = False,
          replicates: Annotated[int, typer.Option(
              "--replicates", min=1, help="runs of each combination with independent noise "
                                          "seeds; aggregated in replicates.csv")] = 1,
          executor_kind: ExecutorOpt = "local",
          scheduler: SchedulerOpt = None):
    """Run a grid of experiments in parallel and tabulate them in results.csv.

    \b
    Example:
      ilcbench sweep configs/delchev_pdp_matched.yaml law.gains.lp=1,2,4,8 \\
          law.gains.lv=0

    \b
    Resume an interrupted sweep:
      ilcbench sweep --resume results/NAME/sweep-TIME
    """
    from .campaign import executors

    executors.one_blas_thread()       # before anything imports numpy
    from . import api
    from .campaign import sweep as sw

    if resume is not None and spec is not None and "=" in str(spec):
        assignments = [str(spec), *(assignments or [])]    # SPEC is optional with --resume
        spec = None
    figures = None
    planned = []
    try:
        executors.check_kind(executor_kind)       # before anything is planned
        if dry_run:
            p = sw.plan_for(spec, assignments, override or [], zipped, replicates, resume)
            _warn(p.warnings)
            for line in sw.dry_run_lines(p):
                typer.echo(line)
            typer.echo(f"{len(p.combos)} combination(s), each validated")
            return
        if not no_plots:              # loads matplotlib on the idle core while we plan
            from .figures.helper import FigureHelper

            figures = FigureHelper.start("sweep")

        def on_plan(p):
            planned.append(p)
            _warn(p.warnings)

        with _Progress(1, True, "runs") as progress:
            result = api.sweep(spec, assignments or [], fixed=override or [], zipped=zipped,
                               replicates=replicates, out=out, resume=resume,
                               executor=_workers(executor_kind, workers, scheduler),
                               run_plots=run_plots, plots=not no_plots,
                               progress=progress.set if progress.bar else None,
                               figures=figures, on_plan=on_plan)
    except sw.SweepInterrupted as stop:
        from .interrupts import ignore

        ignore()
        total = len(planned[0].combos) if planned else len(stop.result)
        _stopped(stop.status, f"{len(stop.result)} of {total} combination(s) completed "
                 f"and in {stop.result.path}/results.csv",
                 f"ilcbench sweep --resume {stop.result.path}")
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    finally:
        if figures is not None:
            figures.close()
    _warn(result.warnings)
    spread = Path(result.path) / "replicates.csv"
    if spread.exists():            # one row per combination: the spread of its replicates
        from .campaign.results import read_table

        typer.echo(_replicates_table(read_table(spread).to_dict("records"), result.keys))
    else:
        typer.echo(_sweep_table(result.rows, result.keys))
    typer.echo(f"sweep directory: {result.path} ({len(result)} runs, {result.failed} failed)")
    raise typer.Exit(result.exit_code)


def _stopped(status: str, what: str, resume: str):
    """An interrupted sweep or study: what is kept, how to go on, exit 130 or 143."""
    typer.echo(f"{status}: {what}", err=True)
    typer.echo(f"resume with: {resume}", err=True)
    raise typer.Exit(130 if status == "interrupted" else 143) from None


def _workers(kind: str, workers: int | None, scheduler: str | None):
    """The campaign's executor, made once the plan is validated: local workers forked from
    this driver, which has loaded the compiled runtime once for all of them by then."""
    from .campaign import executors

    return lambda: executors.start_local(kind, workers, scheduler)


@app.command()
def tune(spec: ResumableSpecArg = None,
         space: Annotated[list[str] | None, typer.Argument(
             help="KEY=RANGE: a:b (uniform) | log(a,b) | a,b,c (the values, in order: the "
                  "steps of --method stepwise)", show_default=False)] = None,
         objective: Annotated[list[str] | None, typer.Option(
             "--objective", help="a quantity to minimise: e0, e_final, e_peak, peak_ratio, "
                                 "tail, monotone_violation, iterations_to(TOL); repeat for "
                                 "several (NSGA-II)")] = None,
         constraint: Annotated[list[str] | None, typer.Option(
             "--constraint", help="'monotone' or QUANTITY<=VALUE (also <, >=, >)")] = None,
         method: Annotated[str, typer.Option(
             "--method", help="optuna (TPE / NSGA-II) or stepwise (Delchev's procedure)")]
         = "optuna",
         trials: Annotated[int, typer.Option(
             "--trials", "-n", help="candidate designs to try (Optuna's trials)")] = 100,
         seed: Annotated[int, typer.Option("--seed", help="the sampler's seed")] = 0,
         stage: Annotated[list[str] | None, typer.Option(
             "--stage", help="stepwise: 'KEY,KEY: TEST, TEST', in order")] = None,
         out: Annotated[Path | None, typer.Option(
             "--out", "-o", help="tuning directory; default results/<name>/tune-<UTC time>")]
         = None,
         resume: Annotated[Path | None, typer.Option(
             "--resume", help="continue the study in this directory (no SPEC needed)")] = None,
         override: FixedOpt = None,
         prune_above: Annotated[float | None, typer.Option(
             "--prune-above", help="stop and prune a candidate whose error exceeds this "
                                   "(default: the spec's stop.divergence)")] = None,
         map_keys: Annotated[str | None, typer.Option(
             "--map", help="the two gains of the map figure, KEY,KEY")] = None,
         workers: WorkersOpt = None,
         executor_kind: ExecutorOpt = "local",
         scheduler: SchedulerOpt = None):
    """Search gains by simulation: Optuna (default) or Delchev's stepwise procedure.

    \b
    Example:
      ilcbench tune configs/delchev_pdp_matched.yaml \\
          feedback.kp=0:8 feedback.kv=0:8 law.gains.lp=0:8 law.gains.lv=0:8 \\
          --objective "iterations_to(1e-6)" --constraint monotone --trials 200

    \b
    Stepwise:
      ilcbench tune configs/delchev_pdp_matched.yaml --method stepwise \\
          feedback.kp=0,0.25,0.5,1,2,4,8 feedback.kv=0:8 \\
          law.gains.lp=0:8 law.gains.lv=0:8 \\
          --stage "feedback.kp,feedback.kv: e0<=0.061" \\
          --stage "law.gains.lp,law.gains.lv: monotone" \\
          --constraint "peak_ratio<=1"

    \b
    Resume a killed study:
      ilcbench tune --resume results/NAME/tune-TIME
    """
    from .campaign import executors

    executors.one_blas_thread()       # before anything imports numpy
    from . import api
    from .campaign import tune as tn

    if resume is not None and spec is not None and "=" in str(spec):
        space = [str(spec), *(space or [])]       # SPEC is optional with --resume
        spec = None
    try:
        executors.check_kind(executor_kind)       # before anything is planned

        def on_plan(setup, design, resumed):
            on_plan.setup = setup
            if design is not None and setup.method == "optuna" and not resumed:
                typer.echo("the spec's own design is candidate 0: " + ", ".join(
                    f"{k}={v}" for k, v in design.items()), err=True)
            progress.set(0, setup.trials if setup.method == "optuna" else 1)

        with _Progress(trials, method == "optuna", "candidates") as progress:
            result = api.tune(spec, space or [], objectives=objective, constraints=constraint
                              or [], method=method, trials=trials, seed=seed,
                              stages=stage or [], fixed=override or [],
                              prune_above=prune_above,
                              map_keys=(map_keys or "").split(","), out=out, resume=resume,
                              executor=_workers(executor_kind, workers, scheduler),
                              progress=progress.set if progress.bar else None,
                              on_plan=on_plan)
    except tn.TuneInterrupted as stop:
        from .interrupts import ignore

        ignore()
        _stopped(stop.status, f"{stop.done} candidate(s) completed and in "
                 f"{stop.out}/trials.csv", f"ilcbench tune --resume {stop.out}")
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    typer.echo(_tune_summary(result.setup, result))
    if result.plot_error:
        _warn([f"the tuning figures failed: {result.plot_error}"])
    raise typer.Exit(result.exit_code)


def _tune_summary(setup, result) -> str:
    def design(ev):
        return ", ".join(f"{k}={_short_value(v)}" for k, v in ev.params.items())

    def scores(ev):
        return ", ".join(f"{q.text} = {v:.4g}" for q, v in
                         zip(setup.objective_list, ev.values, strict=True))

    lines = []
    evs = result.evaluations
    if setup.method == "stepwise" and result.steps:
        lines.append("step  decision")
        for n, st in enumerate(result.steps):
            s = st.ev.summary
            lines.append(f"{n:>4}  {st.decision}  [e0 {_g(s.get('e0'))}, e_final "
                         f"{_g(s.get('e_final'))}, peak_ratio {_g(s.get('peak_ratio'))}, "
                         f"monotone {s.get('monotone')}]")
    states = {}
    for ev in evs:
        key = ev.status if ev.status != "completed" else ("feasible" if ev.feasible
                                                          else "infeasible")
        states[key] = states.get(key, 0) + 1
    lines.append(f"{len(evs)} candidate(s): " + ", ".join(f"{v} {k}"
                                                        for k, v in states.items()))
    best, ref = result.best_evaluations, result.reference
    if not best:
        lines.append("no feasible design found")
        failed = next((ev for ev in evs if ev.status == "failed"), None)
        if failed is not None:
            lines.append(f"first failure (candidate {failed.number}): "
                         f"{failed.summary.get('error') or 'see its run directory'}")
    # the stepwise procedure ends at the first design that passes every stage, which need
    # not be the best one it met: it is called what it is
    label = "chosen" if setup.method == "stepwise" else "best"
    for ev in best[:5]:
        why = " (the first to pass every stage)" if label == "chosen" else ""
        lines.append(f"{label}: candidate {ev.number}{why}: {design(ev)}: {scores(ev)}")
    if ref is not None and best:
        gain = ", ".join(f"{q.text} {r:.4g} -> {b:.4g}" for q, r, b in zip(
            setup.objective_list, ref.values, best[0].values, strict=True))
        lines.append(f"the spec's design (candidate {ref.number}): {design(ref)}: "
                     f"{scores(ref)}"
                     f"{'' if ref.feasible else ' (infeasible)'}; {label} vs it: {gain}")
    lines.append(f"tuning directory: {result.path}" + (
        f" (best.yaml: ilcbench run {result.path}/best.yaml)" if best else ""))
    return "\n".join(lines)


def _g(v) -> str:
    return "-" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)


def _short_value(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


@app.command()
def validate(spec: SpecArg, overrides: OverridesArg = None):
    """Load and validate a spec (no simulation). Exit 0 if valid, 2 with every problem if not.

    \b
    Example:
      ilcbench validate configs/wang_discrete.yaml
    """
    from . import api

    try:
        exp = api.validate(spec, overrides or [])
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    _warn(exp.warnings)
    s = exp.spec
    typer.echo(f"{spec}: valid ({s.plant.kind}, {s.law.kind}, {s.iterations} iterations)")


@app.command()
def check(spec: SpecArg, overrides: OverridesArg = None,
          as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")]
          = False,
          plot_dir: Annotated[Path, typer.Option(
              "--plot-dir", help="where a condition curve (Delchev Fig. 4) is saved")]
          = Path("results/check"),
          vary: Annotated[list[str] | None, typer.Option(
              "--vary", help="KEY=VALUES: plausible real plants for a robust frequency test "
              "of the law as designed (repeat for a grid), e.g. --vary "
              "'plant.den=[1.3e-6,3.1e-4,0.155,0,0],[1.6e-6,3.7e-4,0.185,0,0]'")] = None,
          box_position: Annotated[float, typer.Option(
              help="half-width of the state box around the reference, positions [rad]")] = 0.2,
          box_rate: Annotated[float, typer.Option(
              help="half-width of the state box, rates [rad/s]")] = 0.5,
          frf: Annotated[Path | None, typer.Option(
              "--frf", help="a measured response (CSV: frequency [Hz], real, imag, optional "
              "std and coherence, as session analyse --frf writes it; or MATLAB .mat): "
              "evaluate the law's frequency test on it instead of the model")] = None):
    """Evaluate the law's convergence condition for the spec's plant: value, worst point,
    verdict (Wang 1998 (4), Wang 2000 (13)/(43), Delchev (11), lifted systems).

    Exit 0 when the condition is satisfied, 1 when it is violated or not established
    ('asymptotic only', 'not applicable') or the robust test (--vary) fails, 2 on a bad
    spec.

    \b
    Example:
      ilcbench check configs/delchev_pdp.yaml --json
    """
    from . import api

    if frf is not None:          # the law's frequency test on a measured response
        from .machine.measured import NotEstablished, check_frf, frf_report

        try:
            found = check_frf(api.validate(spec, overrides or []), frf)
        except NotEstablished as exc:       # no frequency to judge: not established, exit 1
            found = {"holds": False, "established": False, "summary": f"not established: {exc}"}
            typer.echo(json.dumps(found, indent=2) if as_json else
                       f"frequency: {found['summary']}\nverdict:   not established (on the "
                       f"measured response {frf})")
            raise typer.Exit(1) from None
        except BaseException as exc:  # noqa: BLE001  (an unusable file: exit 2)
            _fail(exc)
        typer.echo(json.dumps(found, indent=2) if as_json else frf_report(found, frf))
        raise typer.Exit(0 if found["holds"] else 1)
    try:
        c = api.check(spec, overrides or [], plot_dir=plot_dir, vary=vary,
                      box_position=box_position,
                      box_rate=box_rate)
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    if as_json:
        typer.echo(json.dumps(c.to_dict(), indent=2))
        raise typer.Exit(0 if c.holds else 1)
    d = c.details
    typer.echo(f"condition: {c.name}  ({c.equation})" if c.equation else
               f"condition: {c.name}")
    from .analysis import against_one

    if c.value is not None:
        typer.echo(f"value:     {against_one(c.value)}"
                   + (f"  (model set: {against_one(d['model_value'])})" if "model_value" in d
                      else ""))
    if d.get("spectral_radius") is not None:
        typer.echo(f"spectral radius: {against_one(d['spectral_radius'])}")
    if c.worst:
        typer.echo(f"worst at:  {c.worst}")
    typer.echo(f"verdict:   {c.verdict}")
    if c.reason:
        typer.echo(f"reason:    {c.reason}")
    if "frequency" in d:
        f = d["frequency"]
        typer.echo(f"frequency: sup|Q(1 - LG)| = {against_one(f['sup'])} at {f['at_hz']:.4g} Hz; "
                   + (f"fails on {f['band_hz'][0]:.4g}..{f['band_hz'][1]:.4g} Hz"
                      if f["band_hz"] else "< 1 at every frequency"))
    if "robust" in d:
        typer.echo(f"robust:    {d['robust']['summary']}")
        for label, p in d["robust"]["plants"].items():
            typer.echo(f"  {label:<28} sup {against_one(p['sup'])} at {p['at_hz']:.4g} Hz")
    for key in ("plot", "frequency_plot", "robust_plot"):
        if d.get(key):
            typer.echo(f"{'plot:':<10} {d[key]}")
    robust_ok = d["robust"]["holds"] if "robust" in d else True
    raise typer.Exit(0 if c.holds and robust_ok else 1)


@app.command()
def report(dirs: Annotated[list[Path], typer.Argument(help="run, sweep or tuning directories",
                                                      show_default=False)],
           out: Annotated[Path | None, typer.Option(
               "--out", "-o", help="report directory (default: results/report-<UTC time>)")]
           = None):
    """Write report.html (self-contained) and report.md from stored results; no simulation.

    \b
    Example:
      ilcbench report results/delchev_pdp/20261212-083000-1a2b3c4d
    """
    import datetime as dt

    from .figures.report import build

    if out is None:
        out = Path("results") / ("report-" + dt.datetime.now(dt.UTC)
                                 .strftime("%Y%m%d-%H%M%S"))
    try:
        html_path, md_path = build(dirs, out)
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    from .rundir.reader import REPAIRS

    _warn(REPAIRS)
    typer.echo(f"report: {html_path}\nmarkdown: {md_path}")


@app.command("list")
def list_(section: Annotated[str | None, typer.Argument(
              help="plant | reference | law | feedback: with KIND, that kind's fields",
              show_default=False)] = None,
          kind: Annotated[str | None, typer.Argument(help="a registered kind, e.g. "
                                                     "q_filtered", show_default=False)] = None,
          as_json: Annotated[bool, typer.Option("--json", help="print as JSON")] = False):
    """List registered plants (with parameter sets), references, feedback controllers, laws;
    or every field of one kind: type, default and what it means.

    \b
    Example:
      ilcbench list law q_filtered
    """
    from . import api

    if section is not None:
        _list_fields(section, kind, as_json)
        return
    cat = api.catalogue()
    if as_json:
        typer.echo(json.dumps(cat, indent=2))
        return
    headings = {"plant": "plants", "reference": "references", "law": "learning laws",
                "feedback": "feedback controllers",
                "config": "shipped configs (`ilcbench examples DIR` copies them)"}
    for section, entries in cat.items():
        typer.echo(f"{headings.get(section, section)}:")
        for name, entry in entries.items():
            extra = ""
            if entry.get("parameter_sets"):
                extra = f"  [sets: {', '.join(entry['parameter_sets'])}]"
            typer.echo(f"  {name:<26} {entry.get('title') or entry.get('description')}{extra}")


def _list_fields(section: str, kind: str | None, as_json: bool) -> None:
    from .errors import UsageError
    from .spec.load import SECTIONS
    from .spec.schema import fields

    if section not in SECTIONS:
        _fail(UsageError(f"'{section}' is not a section with kinds; give one of "
                         f"{', '.join(SECTIONS)}"))
    registry = SECTIONS[section]
    if kind is None:
        for name, cls in registry.items():
            typer.echo(f"{name:<26} {getattr(cls, 'title', '')}")
        return
    if kind not in registry:
        import difflib

        near = difflib.get_close_matches(kind, list(registry), n=1)
        _fail(UsageError(f"no {section} kind '{kind}'" + (f" (did you mean '{near[0]}'?)"
                                                          if near else "")
                         + f"; allowed: {', '.join(registry)}"))
    cls = registry.get(kind)
    rows = fields(cls.Spec)
    example = cls.example if cls.example is not None else getattr(cls, "listed_example", None)
    if as_json:
        typer.echo(json.dumps(rows, indent=2, default=str))
        return
    typer.echo(f"{section} {kind}: {getattr(cls, 'title', '')}")
    if getattr(cls, "equation", ""):
        typer.echo(f"  {cls.equation}")
    width = max(len(r["field"]) for r in rows) if rows else 10
    for r in rows:
        default = "" if r["default"] in (None, "(computed)") else f" = {r['default']}"
        typer.echo(f"  {r['field']:<{width}}  {r['type']}{default}")
        if r["description"]:
            typer.echo(f"  {'':<{width}}    {r['description']}")
    if example is not None:
        import yaml

        # a plant's example is a short experiment's sections; a law's, its own fields
        shown = dict(example) if section == "plant" else {section: {"kind": kind, **example}}
        typer.echo("example:")
        text = yaml.safe_dump(shown, sort_keys=False, default_flow_style=None, width=88)
        for line in text.splitlines():
            typer.echo(f"  {line}")


@app.command()
def schema(out: Annotated[Path | None, typer.Option(
               "--out", help="write the schema to this file (default: print it)")] = None):
    """The JSON Schema of a spec (every registered kind), for editors that complete and
    check YAML: put `# yaml-language-server: $schema=ilcbench.schema.json` at the top of a
    spec.

    \b
    Example:
      ilcbench schema --out ilcbench.schema.json
    """
    from .spec.schema import json_schema

    text = json.dumps(json_schema(), indent=1)
    if out is None:
        typer.echo(text)
        return
    import errno

    from .errors import EnvironmentFailure, UsageError
    from .rundir.writer import write_atomic

    # as `run --out`: a missing folder is made; a full disk is the machine's failure (exit 1),
    # a path that cannot hold the file the user's (exit 2); never half a file left behind
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(out, text + "\n")
    except OSError as exc:
        full = exc.errno == errno.ENOSPC
        _fail((EnvironmentFailure if full else UsageError)(
            f"cannot write the schema to '{out}': "
            f"{'no space left on device' if full else exc.strerror or exc}"))
    typer.echo(f"schema: {out}")


@app.command()
def examples(target: Annotated[Path, typer.Argument(help="directory to copy into",
                                                    show_default=False)] = Path(".")):
    """Copy the shipped configs and the example plugin into TARGET/configs and
    TARGET/examples (existing files are kept). Results of runs go to ./results/.

    \b
    Example:
      ilcbench examples . && ilcbench run configs/wang_anticipatory.yaml
    """
    from .shipped import copy_examples

    try:
        written = copy_examples(target)
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    typer.echo(f"copied {len(written)} file(s) into {target}/configs and {target}/examples")
    typer.echo(f"next: ilcbench run {target}/configs/wang_anticipatory.yaml")


session_app = typer.Typer(
    help="ILC on a machine: ilcbench writes each trial's input, the machine runs and logs it, "
         "ilcbench ingests the log, learns, gates the next input and keeps the record.\n\n"
         "  ilcbench session start configs/machine_rehearsal.yaml --out results/rig\n\n"
         "  ilcbench session record results/rig trial_000.csv --note 'cold start'\n\n"
         "  ilcbench session reject results/rig 3 --why 'door opened'\n\n"
         "  ilcbench session extend results/rig 5\n\n"
         "  ilcbench session status results/rig\n\n"
         "  ilcbench session rehearse configs/machine_rehearsal.yaml --out results/rehearsal",
    no_args_is_help=True, rich_markup_mode=None)
app.add_typer(session_app, name="session")
SessionDir = Annotated[Path, typer.Argument(help="the session directory", show_default=False)]


def _said(entry: dict) -> str:
    a = entry["alignment"]
    lines = [f"trial {entry['trial']}: max error {entry['metrics']['max_error']:.4e}, RMS "
             f"{entry['metrics']['rms_error']:.4e}" + ("" if entry["accepted"] else
                                                       " (rejected)"),
             f"  log:        {entry['log']} (sha256 {entry['log_sha256'][:12]})",
             f"  alignment:  {a['alignment']}", f"  resampling: {a['resampling']}"]
    lines += [f"  note:       {n}" for n in entry.get("notes", [])]
    lines += [f"  gate:       {g['text']}" for g in entry["gates"]]
    return "\n".join(lines)


def _waiting(session) -> str:
    from .rundir.reader import REPAIRS

    _warn(REPAIRS)                           # what the command repaired (a killed one's file)
    REPAIRS.clear()
    s = session.status(repair=False)         # the command just wrote it
    if s["status"] in ("aborted", "failed"):
        return f"session {s['status']}: {s['reason']}"
    if s["next_input"] is None:
        return f"session complete: {s['accepted']} of {s['planned']} planned trial(s) accepted"
    return f"{s['status']}: send {s['next_input']}"


@session_app.command("start")
def session_start(spec: SpecArg, overrides: OverridesArg = None,
                  out: Annotated[Path | None, typer.Option(
                      "--out", "-o", help="session directory (must not exist or be empty); "
                      "default results/<name>/session-<UTC time>")] = None):
    """Start a session: validate the spec and write the first input (next_input.csv).

    \b
    Example:
      ilcbench session start configs/machine_rehearsal.yaml --out results/rig
    """
    from .machine import Session
    from .machine.gates import GateRefused

    try:
        s = Session.start(spec, out=out, overrides=overrides or [], argv=sys.argv)
        _warn(s.experiment.warnings)
        typer.echo(f"session directory: {s.path}")
        for gate in s.ledger()["pending"].get("gates", []):
            typer.echo(f"  gate:       {gate['text']}")
        typer.echo(_waiting(s))
    except GateRefused as exc:
        typer.echo(f"refused: the first input: {exc}; no session was started", err=True)
        raise typer.Exit(1) from None
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)


@session_app.command("record")
def session_record(directory: SessionDir,
                   log: Annotated[Path, typer.Argument(help="the trial's log: CSV, Parquet or "
                                                       "HDF5", show_default=False)],
                   note: Annotated[str, typer.Option("--note", help="the operator's note")]
                   = "",
                   align: Annotated[str | None, typer.Option(
                       "--align", help="where the trial starts on the log's clock: auto (the "
                       "first evidence the log carries), input (the logged input against the "
                       "input sent), trigger, start (--t0) or first (the log's first sample); "
                       "default: plant.log, else auto")] = None,
                   trigger: Annotated[str | None, typer.Option(
                       "--trigger", help="the trigger column: the trial starts at its first "
                       "sample past half its range")] = None,
                   t0: Annotated[float | None, typer.Option(
                       "--t0", help="the trial's start time on the log's clock [s]")] = None,
                   time_column: Annotated[str | None, typer.Option(
                       "--time", help="the log's time column (default: t, time, time_s or "
                       "timestamp)")] = None,
                   force: Annotated[bool, typer.Option(
                       "--force", help="pass the growth guard; record a log whose input is "
                       "the last trial's, or whose samples another trial has")] = False):
    """Ingest one logged trial, learn, gate and write the next input.

    Exit 0 with the next input written, 1 if a safety gate refused it or the outputs are not
    plausible (the trial is kept, next_input.csv is left as it was), 2 for a log that cannot
    be used, or whose trial start is ambiguous (nothing changes).

    \b
    Example:
      ilcbench session record results/rig logs/run_07.csv --note "new belt"

    \b
    A log with a trigger line (high while the trial runs):
      ilcbench session record results/rig daq.csv --trigger trial_active

    \b
    A log whose trial started at a known time on its clock:
      ilcbench session record results/rig scope.csv --t0 12.5
    """
    from .machine import Session
    from .machine.gates import GateRefused

    s = None
    try:
        s = Session(directory)
        entry = s.record(log, note=note, align=align, trigger=trigger, t0=t0,
                         time_column=time_column, force=force)
    except GateRefused as exc:
        if s is not None and s.ledger()["trials"]:
            typer.echo(_said(s.ledger()["trials"][-1]))
        typer.echo(f"refused: {exc}", err=True)
        if s is not None:
            typer.echo(f"next_input.csv is left as it was: {_waiting(s)}", err=True)
        raise typer.Exit(1) from None
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    typer.echo(_said(entry))
    typer.echo(_waiting(s))


def _session_change(directory: Path, change, said) -> None:
    """Run a session command that changes its plan; a gate's refusal exits 1."""
    from .machine import Session
    from .machine.gates import GateRefused

    s = None
    try:
        s = Session(directory)
        result = change(s)
    except GateRefused as exc:
        typer.echo(f"refused: {exc}", err=True)
        if s is not None:
            typer.echo(_waiting(s), err=True)
        raise typer.Exit(1) from None
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    typer.echo(said(result))
    typer.echo(_waiting(s))


@session_app.command("reject")
def session_reject(directory: SessionDir,
                   trial: Annotated[int, typer.Argument(help="the trial to reject",
                                                        show_default=False)],
                   why: Annotated[str, typer.Option("--why", help="the reason (kept in the "
                                                    "notebook and the report)")] = ""):
    """Reject an outlier trial: kept on disk and in the report, excluded from learning, and
    no planned trial used; the next input is learned again from the last accepted trial if
    it came from this one.

    \b
    Example:
      ilcbench session reject results/rig 4 --why "a door was opened"
    """
    _session_change(directory, lambda s: s.reject(trial, why),
                    lambda e: f"trial {trial} rejected: {why}")


@session_app.command("accept")
def session_accept(directory: SessionDir,
                   trial: Annotated[int, typer.Argument(help="the rejected trial to accept "
                                                        "back", show_default=False)],
                   why: Annotated[str, typer.Option("--why", help="the reason")] = "",
                   force: Annotated[bool, typer.Option("--force", help="pass the growth "
                                                       "guard")] = False):
    """Accept a rejected trial back into learning; if it is the last accepted trial, the
    next input is learned from it.

    \b
    Example:
      ilcbench session accept results/rig 4 --why "the door was closed after all"
    """
    _session_change(directory, lambda s: s.accept(trial, why, force),
                    lambda e: f"trial {trial} accepted back")


@session_app.command("extend")
def session_extend(directory: SessionDir,
                   trials: Annotated[int, typer.Argument(help="how many more accepted trials "
                                                         "to plan", show_default=False)],
                   why: Annotated[str, typer.Option("--why", help="the reason")] = ""):
    """Plan more accepted trials; a completed session waits again.

    \b
    Example:
      ilcbench session extend results/rig 5
    """
    _session_change(directory, lambda s: s.extend(trials, why),
                    lambda st: f"{st['planned']} trials planned")


@session_app.command("end")
def session_end(directory: SessionDir,
                why: Annotated[str, typer.Option("--why", help="the reason (required)")] = "",
                failed: Annotated[bool, typer.Option("--failed", help="the session failed "
                                                     "(default: aborted)")] = False):
    """End a session before its planned trials are done: aborted (or failed), with the
    reason; no further input is offered.

    \b
    Example:
      ilcbench session end results/rig --why "the belt broke" --failed
    """
    _session_change(directory, lambda s: s.end(why, failed),
                    lambda st: f"session {st['status']}: {st['reason']}")


@session_app.command("status")
def session_status(directory: SessionDir,
                   as_json: Annotated[bool, typer.Option("--json", help="print as JSON")]
                   = False):
    """What the session has recorded and what it waits for.

    \b
    Example:
      ilcbench session status results/rig
    """
    from .machine import Session

    try:
        s = Session(directory)
        st = s.status()
        ledger = s.ledger()
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    if as_json:
        typer.echo(json.dumps(st, indent=2))
        return
    typer.echo(f"{'trial':>5}  {'accepted':<8} {'max error':>11}  note")
    for t in ledger["trials"]:
        typer.echo(f"{t['trial']:>5}  {'yes' if t['accepted'] else 'no':<8} "
                   f"{t['metrics']['max_error']:>11.4e}  {t['note'] or t['rejected_why']}")
    typer.echo(f"{st['trials']} trial(s) recorded, {st['accepted']} of {st['planned']} "
               f"planned accepted")
    if st["refused"]:
        typer.echo(f"last gate decision: refused after trial {st['refused']['trial']}: "
                   f"{st['refused']['why']}")
    typer.echo(_waiting(s))


@session_app.command("analyse")
def session_analyse(directory: SessionDir,
                    as_json: Annotated[bool, typer.Option("--json", help="print as JSON")]
                    = False,
                    frf: Annotated[Path | None, typer.Option(
                        "--frf", help="write the measured response: CSV (frequency [Hz], "
                        "real, imag, std, coherence; MIMO: per channel pair) or .mat")] = None,
                    min_coherence: Annotated[float, typer.Option(
                        help="frequencies whose coherence is below this are not judged")]
                    = 0.5):
    """From the recorded trials: the error's trial-invariant and trial-varying parts (what
    ILC can and cannot remove, per frequency), the plant's response measured from the
    changes between trials (every trial averaged, with its coherence and standard error)
    and the law's frequency test on it, with the law as run (its filter, lookahead, gains);
    advice only where that test fails.

    \b
    Example:
      ilcbench session analyse results/rig --frf results/rig/frf.csv
    """
    from .errors import UsageError
    from .machine import Session
    from .machine.measured import from_session, write_frf

    try:
        session = Session(directory)
        found = from_session(session, min_coherence=min_coherence)
        if frf is not None:
            if found["response"] is None:
                raise UsageError(f"--frf: no measured response "
                                 f"({found['frequency']['summary']})")
            write_frf(frf, found["response"], session.experiment)
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    if as_json:
        typer.echo(json.dumps({k: {kk: vv for kk, vv in v.items() if kk != "curve"}
                               for k, v in found.items() if k != "response"}, indent=2))
        return
    typer.echo(f"potential: {found['potential']['summary']}")
    typer.echo(f"frequency: {found['frequency']['summary']}")
    if found["frequency"].get("advice"):
        typer.echo(f"advice:    {found['frequency']['advice']}")
    if frf is not None:
        typer.echo(f"response:  {frf}")


@session_app.command("rehearse")
def session_rehearse(spec: SpecArg, overrides: OverridesArg = None,
                     out: Annotated[Path | None, typer.Option(
                         "--out", "-o", help="session directory (must not exist or be "
                         "empty)")] = None,
                     trials: Annotated[int | None, typer.Option(
                         "--trials", "-n", min=1, help="trials to rehearse (default: all "
                         "planned)")] = None,
                     outlier: Annotated[list[int] | None, typer.Option(
                         "--outlier", help="make this trial an outlier (a spike) and reject "
                         "it")] = None):
    """Rehearse a session against its simulated machine (plant.rehearsal): every trial's log
    is written and recorded through the same path a real log takes.

    \b
    Example:
      ilcbench session rehearse configs/machine_rehearsal.yaml --outlier 4
    """
    from .machine.rehearse import rehearse

    def said(entry, refused):
        typer.echo(_said(entry))
        if refused is not None:
            typer.echo(f"  refused:    {refused}")

    try:
        s = rehearse(spec, overrides or [], out=out, trials=trials, outliers=tuple(outlier
                     or ()), argv=sys.argv, on_trial=said)
    except BaseException as exc:  # noqa: BLE001
        _fail(exc)
    st = s.status()
    typer.echo(f"session directory: {s.path}")
    typer.echo(_waiting(s))
    raise typer.Exit(1 if st["refused"] else 0)


def _swallowed_interrupt(exc: SystemExit) -> bool:
    """Whether typer made this exit of a Ctrl-C: one that lands while it parses the
    arguments (importing what their types need: 0.1-0.25 s of a loaded machine's start) it
    turns into a silent exit 130, raised from the KeyboardInterrupt; ours say so."""
    inner = exc.__context__
    return exc.code == 130 and inner is not None and \
        isinstance(inner.__cause__, KeyboardInterrupt)


def _start_figures_early(args: list[str]) -> None:
    """For ``ilcbench run`` with figures, fork the figure helper before typer parses the
    command line: the helper's imports (matplotlib) are a run's critical path, and typer's
    parse imports pydantic for its parameter types first (0.2 s later, measured). The run
    command takes it from ``_state``; one it never takes is closed on the way out."""
    if args[:1] == ["run"] and not {"--no-plots", "-h", "--help"} & set(args):
        from .figures.helper import FigureHelper

        _state["figures"] = FigureHelper.start("run")


def _only_the_command(group: typer.Typer, args: list[str]) -> typer.Typer:
    """``group`` with only the command that ``args`` name (in a subgroup, only its command
    that the next argument names). typer reads every command's signature and evaluates its
    annotations before it parses (40 ms for ilcbench's 15 commands, measured), and one
    invocation needs one. Anything else (an option first, a misspelt or no command) gets
    the whole group, which answers it (``--help``, a suggestion) as before."""
    import copy

    from typer.main import get_command_name

    name = args[0] if args else "-"
    commands = [c for c in group.registered_commands
                if (c.name or get_command_name(c.callback.__name__)) == name]
    groups = [copy.copy(g) for g in group.registered_groups if g.name == name]
    if name.startswith("-") or not commands and not groups:
        return group
    for g in groups:
        g.typer_instance = _only_the_command(g.typer_instance, args[1:])
    view = copy.copy(group)
    view.registered_commands, view.registered_groups = commands, groups
    return view


def main() -> None:
    """The console entry point: SIGTERM raises like Ctrl-C does, and an interrupt at any
    moment (even while loading) exits 130 without a traceback."""
    import warnings

    from . import interrupts as signals

    # numpy's floating-point warnings name a site-packages file:line and look like spec
    # errors; every result they concern is judged (divergence, non-finite metrics, a
    # condition "not established"), and the command says so in its own words
    warnings.filterwarnings("ignore", category=RuntimeWarning,
                            message=r"(overflow|invalid value|divide by zero|underflow) "
                                    r"encountered")
    signals.install()
    try:
        _start_figures_early(sys.argv[1:])
        _only_the_command(app, sys.argv[1:])()
    except KeyboardInterrupt:
        signals.ignore()
        sys.stderr.write("interrupted\n")
        sys.exit(130)
    except SystemExit as exc:
        if _swallowed_interrupt(exc):
            signals.ignore()
            sys.stderr.write("interrupted\n")
        raise
    except signals.Terminated:
        signals.ignore()
        sys.stderr.write("terminated\n")
        sys.exit(143)
    finally:
        signals.ignore()     # the interpreter's shutdown must not die of a late signal
        if _state.get("figures") is not None:       # the command never took it
            _state.pop("figures").close()


if __name__ == "__main__":
    main()

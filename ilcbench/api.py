"""Python entry points: what the CLI calls, and what a notebook or script should call.

    >>> import ilcbench
    >>> res = ilcbench.simulate("configs/wang_anticipatory.yaml", ["law.gains.L=[[1, 2]]"])
    >>> res.summary["e_final"]

A spec is a path to a YAML file, a dict of the same content, or a validated
:class:`~ilcbench.spec.model.Spec`; overrides are ``dotted.key=value`` strings.
"""

from __future__ import annotations

from pathlib import Path

from .errors import SpecError, UsageError
from .runner import prepare, run, run_metadata, simulate  # noqa: F401 (the API)


def validate(spec, overrides: list[str] | None = None):
    """Validate and build without simulating; the experiment (with its ``warnings``)."""
    return prepare(spec, overrides)


def check(spec, overrides: list[str] | None = None, plot_dir: Path | None = None,
          vary: list[str] | None = None, **options):
    """The convergence condition for this law and plant, an
    :class:`~ilcbench.analysis.Condition`; with ``plot_dir``, its curve (if it has one) is
    saved there and named in ``details['plot']``. ``vary``: KEY=VALUES (the sweep's value
    syntax), each combination a plausible real plant: the frequency test of the law as
    designed is evaluated on all of them (``details['robust']``)."""
    import math

    for name, value in options.items():
        if isinstance(value, float) and not (math.isfinite(value) and value >= 0):
            raise UsageError(f"--{name.replace('_', '-')} {value}: give a finite number >= 0")
    exp = prepare(spec, overrides)
    condition = exp.condition(**options)
    if vary:
        condition = _robust(condition, exp, spec, overrides or [], vary)
    if plot_dir is None:
        return condition
    from .figures import plots

    for key, draw, label in (("curve", plots.condition_curve, "plot"),
                             ("frequency_curve", plots.frequency_curve, "frequency_plot"),
                             ("robust", plots.robust_curves, "robust_plot")):
        if key in condition.details:
            try:
                condition.details[label] = str(draw(condition, Path(plot_dir), exp.spec.name))
            except OSError as exc:
                raise UsageError(f"--plot-dir {plot_dir}: cannot write the figure there "
                                 f"({exc.strerror or exc})") from None
    return condition


def _robust(condition, exp, spec, overrides, vary):
    """The condition with the robust frequency test over the --vary combinations added."""
    import copy
    import itertools

    from .analysis import robust_frequency
    from .campaign.sweep import parse_values

    axes = []
    for item in vary:
        key, sep, values = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"--vary {item!r}: give KEY=VALUES, e.g. plant.num=[20],[25],[30]")
        axes.append([(key.strip(), v) for v in parse_values(values)])
    variants = {}
    for combo in itertools.product(*axes):
        label = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in combo)
        extra = [f"{k}={_yaml_value(v)}" for k, v in combo]
        variants[label] = prepare(spec, [*overrides, *extra])
    try:
        robust = robust_frequency(exp, variants)
    except ValueError as exc:
        raise UsageError(f"--vary: {exc}") from None
    if robust is None:
        raise UsageError("--vary: the robust frequency test needs a SISO linear plant and a "
                         "law with a frequency form")
    condition = copy.copy(condition)
    condition.details = {**condition.details, "robust": robust}
    condition.reason = (condition.reason + "; " if condition.reason else "") + \
        robust["summary"]
    return condition


def _yaml_value(value) -> str:
    import json

    return json.dumps(value)


def _executor(executor, workers, scheduler, jobs):
    """(an executor, whether this call owns it): a kind ("local", "dask"), a factory
    (called now, once the campaign is validated), or an executor given (the caller's)."""
    from .campaign import executors

    if isinstance(executor, str):
        return executors.make(executor, workers, scheduler, jobs=jobs), True
    if not isinstance(executor, executors.Executor) and callable(executor):
        return executor(), True
    return executor, False


def sweep(spec=None, grid=None, *, fixed=(), zipped: bool = False, replicates: int = 1,
          out: str | Path | None = None, resume: str | Path | None = None,
          executor="local", workers: int | None = None, scheduler: str | None = None,
          run_plots: bool = False, plots: bool = True, progress=None,
          results_root: str | Path = "results", figures=None, on_plan=None):
    """Run a grid of experiments; a :class:`~ilcbench.campaign.results.SweepResult`.

    ``grid``: ``{"law.gains.lv": [1, 2, 4], "feedback.kp": "linspace(0, 8, 5)"}`` (values
    or value texts, as on the command line) or ``["law.gains.lv=1,2,4", ...]``; ``fixed``:
    overrides for every run; ``zipped``: pair the keys' values instead of a full grid;
    ``replicates``: runs of each combination with independent noise seeds.
    ``out``: the sweep directory (must not exist or be empty; default
    ``results_root/<name>/sweep-<UTC time>``); ``resume``: finish the interrupted sweep in
    that directory (give neither ``spec`` nor ``grid``). ``executor``: ``"local"`` (worker
    processes), ``"dask"``, any :class:`~ilcbench.campaign.executors.Executor` (left open), or
    a function returning one (called once the plan is validated; closed after).
    ``plots``: the sweep's figures; ``run_plots``: each run's too. ``on_plan(plan)`` is
    called once every combination is validated, before any runs.

    Ctrl-C or SIGTERM raise :class:`~ilcbench.campaign.sweep.SweepInterrupted` once every
    completed run is in ``results.csv`` (its ``result`` is the partial SweepResult).
    """
    from .campaign import sweep as sw
    from .rundir.writer import campaign_directory

    resume = None if resume is None else Path(resume)
    p = sw.plan_for(spec, grid, fixed, zipped, replicates, resume)
    if on_plan is not None:
        on_plan(p)
    ex, own = _executor(executor, workers, scheduler, len(p.combos))
    try:
        where = campaign_directory(None if out is None else Path(out), p.name, "sweep",
                                      resume, results_root)
        result = sw.run_sweep(p, where, resume=resume is not None, progress=progress,
                              plots=run_plots, executor=ex)
    finally:
        if own:
            ex.close()
    if plots:
        try:
            if figures is not None:
                figures.sweep_figures(where)
            else:
                from .figures.helper import sweep_figures

                sweep_figures(where)
        except Exception as exc:  # noqa: BLE001 - a figure never costs the sweep
            result.warnings.append(f"the sweep figures failed: {type(exc).__name__}: {exc}")
    return result


def tune(spec=None, space=(), *, objectives=None, constraints=(), method: str = "optuna",
         trials: int = 100, seed: int = 0, stages=(), fixed=(),
         prune_above: float | None = None, map_keys=(), out: str | Path | None = None,
         resume: str | Path | None = None, executor="local", workers: int | None = None,
         scheduler: str | None = None, progress=None, results_root: str | Path = "results",
         on_plan=None):
    """Search gains by simulation; a :class:`~ilcbench.campaign.results.TuneResult`.

    ``space``: ``["feedback.kp=0:8", "law.gains.lv=log(0.1,10)", "law.gains.lp=1,2,4"]``;
    ``objectives``: quantities to minimise (``e_final`` by default; several: NSGA-II);
    ``constraints``: ``"monotone"`` or ``"QUANTITY<=VALUE"``; ``method``: ``optuna`` or
    ``stepwise`` (Delchev's procedure, with its ``stages``); ``trials``: how many candidate
    designs Optuna tries. ``out`` / ``resume`` / ``executor`` as for :func:`sweep`; an
    ``out`` that holds this very study continues it. ``on_plan(setup, design, resumed)``
    is called before the first run (``design``: the spec's own values of the tuned keys,
    the study's first candidate). Ctrl-C or SIGTERM raise
    :class:`~ilcbench.campaign.tune.TuneInterrupted` once the table is written."""
    from .campaign import tune as tn

    setup, where, resumed, design = tn.prepare(
        spec, list(space or []), objectives=list(objectives or []) or None,
        constraints=list(constraints or []), method=method, trials=trials, seed=seed,
        stages=list(stages or []), fixed=list(fixed or []), prune_above=prune_above,
        map_keys=list(map_keys or []), out=None if out is None else Path(out),
        resume=None if resume is None else Path(resume), root=results_root)
    if on_plan is not None:
        on_plan(setup, design, resumed)
    ex, own = _executor(executor, workers, scheduler, None)
    try:
        result = tn.tune(setup, where, ex, progress=progress, resume=resumed,
                         spec_values=design)
    finally:
        if own:
            ex.close()
    return result


def load_sweep(path: str | Path):
    """A sweep directory read back as a :class:`~ilcbench.campaign.results.SweepResult`."""
    from .campaign.results import load_sweep as load

    return load(path)


def load_tune(path: str | Path):
    """A tuning directory read back as a :class:`~ilcbench.campaign.results.TuneResult`."""
    from .campaign.tune import load_tune as load

    return load(path)


def load_result(path: str | Path):
    """A run directory read back as a :class:`~ilcbench.result.Result`."""
    from .result import Result

    return Result.from_dir(path)


def catalogue() -> dict:
    """Everything a spec can name: plants (with parameter sets), references, feedback, laws;
    and the example configs shipped with ilcbench."""
    from .shipped import shipped_configs
    from .spec.load import SECTIONS

    out = {}
    for section, registry in SECTIONS.items():
        entries = {}
        for name, cls in registry.items():
            entry = {"title": getattr(cls, "title", ""), "source": getattr(cls, "source", "")}
            if section == "plant":
                entry["parameter_sets"] = sorted(getattr(cls, "PARAMETER_SETS", {}))
                entry["parameters"] = dict(getattr(cls, "PARAMETERS", {}))
            if section == "law":
                entry["equation"] = getattr(cls, "equation", "")
            entries[name] = entry
        out[section] = entries
    out["config"] = shipped_configs()
    return out


__all__ = ["simulate", "run", "check", "validate", "prepare", "sweep", "tune", "load_result",
           "load_sweep", "load_tune", "catalogue", "SpecError"]

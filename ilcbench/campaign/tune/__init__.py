"""``ilcbench tune``: gains searched by simulation, on the campaign's batch runner.

One search space (:mod:`.space`), one persisted command (:mod:`.setup`), candidates planned,
run and scored the same way for every method (:mod:`.candidates`), two methods:
:mod:`.optuna_search` (TPE / NSGA-II, ask-and-tell) and :mod:`.stepwise` (Delchev 2012,
section 4), and the best design (:mod:`.best`).

A tuning directory holds ``tune.yaml`` (the command, so ``--resume DIR`` needs nothing
else), ``base.yaml``, ``study.log`` (Optuna's journal), ``trials.csv`` (one row per
candidate: Optuna calls them trials), ``trials/NNN-key=value...`` (each candidate's run
directory, planned by the sweep's rules: its seed derives from its values only, and
``ilcbench run trials/NNN.../spec.yaml`` reruns it alone), ``best.yaml`` (the best design as
a complete spec), ``best.json``, ``path.csv`` (stepwise) and ``plots/``. A killed study loses
at most the candidates in flight; while a study runs, its directory is locked (``.lock``):
a second study into it is refused.
"""

from __future__ import annotations

from pathlib import Path

from ...errors import SpecError, UsageError
from ...interrupts import Terminated
from ...rundir import layout
from .best import best_of, write_best
from .candidates import Candidates, Evaluation
from .optuna_search import STUDY, run_optuna
from .setup import MAX_CANDIDATES, Setup, same_study, spec_design
from .space import Param, Stage, parse_param, parse_stage
from .stepwise import run_stepwise


class TuneInterrupted(Exception):
    def __init__(self, status: str, out: Path, done: int):
        super().__init__(status)
        self.status, self.out, self.done = status, out, done


def check_space(setup: Setup) -> None:
    """Each end of the search space must make a valid spec, checked before any run: a
    misspelt or untunable key is a spec error naming it (exit 2), not a study of failed
    runs."""
    from ..sweep import BaseSpec

    base = BaseSpec.read(setup.base_name, setup.overrides, setup.base_text,
                         Path(setup.base_dir))
    low = {k: p.start for k, p in setup.params.items()}
    high = {k: p.choices[-1] if p.choices is not None else p.high
            for k, p in setup.params.items()}
    problems: list[str] = []
    for design in (low, high):
        try:
            base.resolve(design, 0)
        except SpecError as exc:
            problems += [m for m in exc.problems if m not in problems]
    if problems:
        space = " ".join(f"{k}={p.text}" for k, p in setup.params.items())
        raise SpecError([f"the search space {space}: {m}" for m in problems])


def prepare(spec=None, space=(), *, objectives=None, constraints=(),
            method: str = "optuna", trials: int = 100, seed: int = 0, stages=(), fixed=(),
            prune_above: float | None = None, map_keys=(), out: Path | None = None,
            resume: Path | None = None, root: Path | str = "results"):
    """The study to run: (setup, directory, whether it continues one, the spec's design).

    With ``resume`` the study is read from that directory and nothing else may be given. A
    new study validates its base spec and its search space first (exit 2 before any run);
    ``out`` as given, or a new ``root/<spec name>/tune-<UTC time>``; an ``out`` that holds
    a study of exactly this command continues it (the number of trials may grow), any other
    non-empty ``out`` is refused."""
    from ...rundir.writer import campaign_directory
    from ...spec.load import read_spec_file

    if resume is not None:
        if space or fixed or stages or constraints or objectives:
            raise UsageError("--resume takes the study from the tuning directory; give "
                             "no KEY=RANGE, --objective, --constraint, --stage or --set")
        return Setup.load(resume), Path(resume), True, None
    if spec is None:
        raise UsageError("give a SPEC (or --resume DIR)")
    spec = Path(spec)
    read_spec_file(spec)                        # a clear error for a bad file
    setup = Setup(base_text=spec.read_text(encoding="utf-8"), base_name=str(spec),
                  base_dir=str(spec.resolve().parent), overrides=list(fixed),
                  space=list(space), objectives=list(objectives or ["e_final"]),
                  constraints=list(constraints), method=method, trials=trials, seed=seed,
                  stages=list(stages), prune_above=prune_above,
                  map_keys=[k.strip() for k in map_keys if k.strip()])
    design = spec_design(setup)                 # the base spec validates
    check_space(setup)
    resumed = False
    if out is not None and Path(out).exists() and (not Path(out).is_dir()
                                                   or any(Path(out).iterdir())):
        if not same_study(setup, Path(out)):
            raise UsageError(f"--out {out}: exists and is not an empty directory nor this "
                             f"study's; use --resume {out} to continue the study there")
        resumed = True                          # the same command again: it continues
    else:
        out = campaign_directory(out, spec.stem, "tune", root=root)
    return setup, Path(out), resumed, design


def tune(setup: Setup, out: Path, executor, progress=None, resume: bool = False,
         spec_values: dict | None = None):
    """Run (or resume) a study in ``out``; write trials.csv, best.yaml, best.json and the
    figures; a :class:`~ilcbench.campaign.results.TuneResult`. ``spec_values``:
    :func:`spec_design` if the caller has it already. Ctrl-C / SIGTERM raise
    :class:`TuneInterrupted` after the table is written."""
    from ...rundir.writer import DirectoryLock
    from ..results import TuneResult, read_table

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with DirectoryLock(out, "another ilcbench process is running a campaign in this "
                            "directory; wait for it (or stop it) and resume then"):
        if not resume or setup.trials != _saved_trials(out):
            setup.save(out)
        steps = study = design = None
        if spec_values is None:
            spec_values = spec_design(setup)
        try:
            if setup.method == "stepwise":
                evaluations, steps, design, final = run_stepwise(setup, out, executor, progress)
            else:
                evaluations, study = run_optuna(setup, out, executor, progress, spec_values)
        except KeyboardInterrupt:
            raise TuneInterrupted("interrupted", out, _count_rows(out)) from None
        except Terminated:
            raise TuneInterrupted("terminated", out, _count_rows(out)) from None
        reference = next((ev for ev in evaluations if spec_values is not None
                          and ev.params == spec_values), None)
        best = [final] if setup.method == "stepwise" else best_of(setup, evaluations)
        if best:
            write_best(out, setup, best[0], reference,
                       {"method": setup.method} | ({"pareto": [e.number for e in best]}
                                                   if len(setup.objective_list) > 1 else {}))
        result = TuneResult(out, setup, read_table(out / layout.CANDIDATES),
                            best_numbers=[e.number for e in best])
        result.evaluations, result.reference, result.steps = evaluations, reference, steps
        result.best_evaluations, result.design = best, design
        try:
            from ...figures.plots import tune_plots

            result.figures = tune_plots(out, setup, evaluations, best, reference, steps, study)
        except Exception as exc:  # noqa: BLE001 - a figure never costs the study
            result.plot_error = f"{type(exc).__name__}: {exc}"
        return result


def load_tune(tune_dir: str | Path):
    """A tuning directory read back as a :class:`~ilcbench.campaign.results.TuneResult`."""
    from ...rundir.reader import read_json
    from ..results import TuneResult, read_table

    tune_dir = Path(tune_dir)
    setup = Setup.load(tune_dir)
    best = []
    if (tune_dir / layout.BEST_JSON).exists():
        info = read_json(tune_dir / layout.BEST_JSON)
        best = list(info.get("pareto") or [info.get("trial")])
    return TuneResult(tune_dir, setup, read_table(tune_dir / layout.CANDIDATES),
                      best_numbers=[n for n in best if n is not None])


def _saved_trials(out: Path):
    import yaml

    try:
        return yaml.safe_load((out / layout.TUNE).read_text()).get("trials")
    except (OSError, yaml.YAMLError, AttributeError):
        return None


def _count_rows(out: Path) -> int:
    try:
        return max(0, len((out / layout.CANDIDATES).read_text().splitlines()) - 1)
    except OSError:
        return 0


__all__ = ["MAX_CANDIDATES", "STUDY", "Candidates", "Evaluation", "Param", "Setup", "Stage",
           "TuneInterrupted", "load_tune", "best_of", "check_space", "parse_param", "parse_stage",
           "same_study", "spec_design", "tune"]

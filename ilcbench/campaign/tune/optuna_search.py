"""The ``optuna`` method: Optuna's TPE sampler (NSGA-II for several objectives) through its
ask-and-tell interface, batch-parallel on the campaign's :class:`~ilcbench.campaign.batch.Batch`.

As many candidates are in flight as the executor has workers (one with one worker, so that
the same seed gives the same study). Constraints reach the sampler through
``Trial.set_constraint``. The spec's own design (the values its keys have in the spec, e.g.
the paper's gains) is enqueued as the first candidate when it lies in the space. Each
candidate's e_l^max is reported to Optuna's pruner, a ``ThresholdPruner`` at the spec's
``stop.divergence`` bound (or ``--prune-above``): the run itself stops at that bound (status
``diverged``), so a blow-up costs one short run and the candidate is ``PRUNED``.

Only Optuna's public API is used: the ``Trial`` that ``ask()`` returns is the job's key and
is what is told. A study killed with candidates in flight is resumed by failing those
(``study.tell(number, state=FAIL)``, listed in the study's user attribute ``lost``, not
counted) and enqueueing their values again with the user attribute ``resumes``: the new
candidate reads the old one's run directory back if it completed, and runs it otherwise.
``study.log`` is Optuna's journal: append-only; a line torn by a kill mid-append is dropped
on resume (the operation it began never happened).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from ...errors import EnvironmentFailure
from ...rundir import layout
from ..batch import Batch
from .candidates import Candidates, Evaluation, write_table
from .setup import Setup

STUDY = "ilcbench-tune"
LOST = "lost"          # the study's user attribute: candidates lost in flight by a kill
RESUMES = "resumes"    # a candidate's user attribute: the lost candidate it stands for


def repair_journal(path: Path) -> None:
    """Drop a last line torn by a kill mid-append; any other damage names the file."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return
    lines = data.split(b"\n")
    complete, tail = lines[:-1], lines[-1]       # tail: after the last newline
    for n, line in enumerate(complete, start=1):
        try:
            json.loads(line)
        except ValueError:
            raise EnvironmentFailure(
                f"{path}: damaged at line {n} (not a journal record); the completed "
                f"candidates' runs are in {path.parent / layout.CANDIDATE_RUNS}: move "
                f"{path.name} aside to start the study again from them") from None
    if tail.strip():
        try:
            json.loads(tail)
        except ValueError:
            pass
        else:                                     # complete, only its newline missing
            with open(path, "ab") as fh:
                fh.write(b"\n")
            return
        with open(path, "r+b") as fh:             # torn by a kill mid-append
            fh.truncate(len(data) - len(tail))


def open_study(setup: Setup, out: Path):
    import warnings

    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    optuna.logging.set_verbosity(optuna.logging.ERROR)   # ilcbench says what happened
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    repair_journal(out / layout.STUDY_LOG)
    storage = JournalStorage(JournalFileBackend(str(out / layout.STUDY_LOG)))
    if len(setup.objective_list) == 1:
        sampler = optuna.samplers.TPESampler(seed=setup.seed, multivariate=True)
    else:
        sampler = optuna.samplers.NSGAIISampler(seed=setup.seed)
    bound = setup.prune_above
    if bound is None:
        from ...spec.load import parse_yaml

        data, _ = parse_yaml(setup.base_text, setup.base_name)
        stop = (data.get("stop") or {}) if isinstance(data, dict) else {}
        bound = stop.get("divergence", 1e6) if isinstance(stop, dict) else 1e6
    pruner = optuna.pruners.ThresholdPruner(upper=float(bound)) if bound is not None else \
        optuna.pruners.NopPruner()
    log = out / layout.STUDY_LOG
    try:
        if log.exists() and log.stat().st_size:      # loading appends nothing to the journal
            return optuna.load_study(study_name=STUDY, storage=storage, sampler=sampler,
                                     pruner=pruner)
        return optuna.create_study(storage=storage, study_name=STUDY, sampler=sampler,
                                   pruner=pruner,
                                   directions=["minimize"] * len(setup.objective_list))
    except (ValueError, KeyError, TypeError) as exc:
        raise EnvironmentFailure(f"{out / layout.STUDY_LOG}: damaged ({type(exc).__name__}: "
                                 f"{exc})") from None


def tell(study, trial, ev: Evaluation, setup: Setup) -> None:
    """Report a candidate's evaluation to Optuna (the Trial ``ask()`` returned)."""
    from optuna.trial import TrialState

    trial.set_user_attr("status", ev.status)
    trial.set_user_attr("run", ev.run)
    for c, v in zip(setup.constraint_list, ev.violations, strict=True):
        trial.set_constraint(c.text, v if math.isfinite(v) else 1e300)
    if ev.status == "failed":
        study.tell(trial, state=TrialState.FAIL)
        return
    if len(setup.objective_list) == 1:
        for step, value in enumerate(ev.errors):
            if math.isfinite(value):
                trial.report(value, step)
        if ev.status == "diverged" or trial.should_prune():
            study.tell(trial, state=TrialState.PRUNED)
            return
    elif ev.status == "diverged":
        study.tell(trial, state=TrialState.PRUNED)
        return
    study.tell(trial, ev.values[0] if len(setup.objective_list) == 1 else ev.values)


def _recover(study, candidates: Candidates, evaluations: dict) -> None:
    """A resumed study: the finished candidates read back, those in flight at the kill
    failed and enqueued again (see the module's text)."""
    from optuna.trial import TrialState

    before = set(study.user_attrs.get(LOST, []))
    lost = set(before)
    for t in study.get_trials(deepcopy=False):
        if t.state == TrialState.RUNNING:
            study.tell(t.number, state=TrialState.FAIL)
            lost.add(t.number)
            if t.params:
                study.enqueue_trial(t.params, user_attrs={
                    RESUMES: t.user_attrs.get(RESUMES, t.number),
                    "design": t.user_attrs.get("design", "")})
        elif t.state.is_finished() and t.number not in lost and t.params:
            ev = candidates.from_disk(t.number, t.params, t.user_attrs.get(RESUMES))
            if ev is not None:
                evaluations[t.number] = ev
    if lost != before:
        study.set_user_attr(LOST, sorted(lost))


def run_optuna(setup: Setup, out: Path, executor, progress=None, design=None):
    """The study's candidates, run or read back; returns (evaluations, the Optuna study).
    ``design``: the spec's own values of the tuned keys, enqueued first in a new study."""
    study = open_study(setup, out)
    candidates = Candidates(setup, out, executor)
    dists = {k: p.distribution() for k, p in setup.params.items()}
    evaluations: dict[int, Evaluation] = {}
    if study.get_trials(deepcopy=False):
        _recover(study, candidates, evaluations)
    elif design is not None:
        study.enqueue_trial(design, user_attrs={"design": "spec"})
    lost = set(study.user_attrs.get(LOST, []))
    done = sum(1 for t in study.get_trials(deepcopy=False)
               if t.state.is_finished() and t.number not in lost)

    def told(ev):
        nonlocal done
        evaluations[ev.number] = ev
        done += 1
        if progress:
            progress(done, setup.trials)

    written = time.perf_counter()
    batch = Batch(executor)
    try:
        with batch:
            while True:
                while len(batch) < batch.capacity and done + len(batch) < setup.trials:
                    trial = study.ask(dists)
                    got = candidates.job(trial.number, trial.params, key=trial,
                                         run_number=trial.user_attrs.get(RESUMES))
                    if isinstance(got, Evaluation):
                        tell(study, trial, got, setup)
                        told(got)
                    else:
                        batch.submit(got)
                if not len(batch):
                    break
                for job, summary in batch.poll():
                    ev = candidates.evaluation(job, summary)
                    tell(study, job.key, ev, setup)
                    told(ev)
                if time.perf_counter() - written > 1.0:
                    write_table(out, setup, list(evaluations.values()), study)
                    written = time.perf_counter()
    finally:
        write_table(out, setup, list(evaluations.values()), study)
    return [evaluations[n] for n in sorted(evaluations)], study

"""``ilcbench tune``: gains searched by simulation, on the sweep executors.

Two methods over one search space (``KEY=RANGE`` per gain: ``a:b`` uniform, ``log(a,b)``
log-uniform, or a list of values ``a,b,c`` / ``linspace(...)`` as in a sweep):

* ``optuna`` (default): Optuna's TPE sampler (NSGA-II for several objectives) through the
  ask-and-tell interface, batch-parallel: as many trials in flight as the executor has
  workers (one in flight with one worker, so that the same seed gives the same study).
  Constraints go to the sampler's ``constraints_func``. The spec's own design (the values its
  keys have in the spec, e.g. the paper's gains) is enqueued as trial 0 when it lies in the
  space. Each trial's e_l^max is reported to Optuna's pruner, a ``ThresholdPruner`` at the
  spec's ``stop.divergence`` bound (or ``--prune-above``): the run itself stops at that bound
  (status ``diverged``), so a blow-up costs one short run and the trial is ``PRUNED``.
* ``stepwise``: Delchev 2012's procedure (section 4, the algorithm after "Based on the above
  analysis"), literally: every tuned gain starts at the low end of its range (his "all gains
  zero"); then stage by stage (``--stage "KEYS: TESTS"``, e.g. the feedback gains until an
  acceptable e_0, then the learning gains until monotone convergence) each gain of the
  stage in turn is raised through its steps (the values listed, or doubling from the low end
  of ``a:b``; the steps of one gain run in parallel). The first step that passes every test
  of the stage fixes the gain and ends the stage. A gain none of whose steps pass is fixed
  at the step best on the stage's *first* test (its quantity lowest), among the steps that
  meet every ``--constraint``, and the next gain of the stage is raised from there (as
  Delchev fixes Kp = 1 where e_0 is least, then raises Kv). The path is printed and kept in
  ``path.csv``.

Every trial is an ordinary run directory (``trials/NNN-key=value...``) planned by the sweep
rules: its seed derives from its values only, and ``ilcbench run trials/NNN.../spec.yaml``
reruns it alone. The tuning directory holds ``tune.yaml`` (the command, so ``--resume DIR``
needs nothing else), ``base.yaml``, ``study.log`` (Optuna's journal storage: append-only,
safe against a kill), ``trials.csv``, ``best.yaml`` (the best design as a complete spec for
``ilcbench run``), ``best.json`` and ``plots/``. A killed study loses at most the trials in
flight: on resume, a trial whose run directory is complete is told from disk (never run
twice), the others are run again.
"""

from __future__ import annotations

import json
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from ...errors import SpecError, UsageError
from ..objectives import Constraint, Quantity, parse_constraint, parse_quantity, parse_tests

MAX_TRIALS = 10_000
STUDY = "ilcbench-tune"
_LOG = re.compile(r"^\s*log\s*\(\s*([^,]+),\s*([^)]+)\)\s*$")


@dataclass
class Param:
    """One tuned gain: a float range (``a:b``, ``log(a,b)``) or a list of values."""

    key: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: list | None = None

    @property
    def text(self) -> str:
        if self.choices is not None:
            return ",".join(json.dumps(c) for c in self.choices)
        return f"log({self.low:g},{self.high:g})" if self.log else f"{self.low:g}:{self.high:g}"

    def distribution(self):
        from optuna.distributions import CategoricalDistribution, FloatDistribution

        if self.choices is not None:
            return CategoricalDistribution(self.choices)
        return FloatDistribution(self.low, self.high, log=self.log)

    @property
    def start(self):
        """Where the stepwise procedure starts: the low end (Delchev: all gains zero)."""
        return self.choices[0] if self.choices is not None else self.low

    def steps(self) -> list:
        """The stepwise procedure's steps above the start: the listed values, or doubling from
        the low end of the range (from 1 when it is 0; from high/8 when high < 1)."""
        if self.choices is not None:
            return list(self.choices[1:])
        step = self.low if self.low > 0 else (1.0 if self.high >= 1 else self.high / 8)
        out = []
        while step <= self.high * (1 + 1e-12) and len(out) < 64:
            if step > self.low:
                out.append(float(step))
            step *= 2
        return out

    def contains(self, value) -> bool:
        if self.choices is not None:
            return value in self.choices
        return isinstance(value, int | float) and self.low <= value <= self.high


def parse_param(text: str) -> Param:
    from ..sweep import parse_values

    key, sep, rng = str(text).partition("=")
    key, rng = key.strip(), rng.strip()
    if not sep or not key or not rng:
        raise UsageError(f"'{text}': expected KEY=RANGE, e.g. feedback.kp=0:8, "
                         f"law.gains.lv=log(0.1,10) or law.gains.lp=1,2,4,8")
    log = _LOG.match(rng)
    if log or (":" in rng and "," not in rng and "(" not in rng):
        parts = log.groups() if log else rng.split(":")
        try:
            low, high = (float(yaml.safe_load(p)) for p in parts)
        except (TypeError, ValueError, yaml.YAMLError):
            raise UsageError(f"'{text}': the range's ends must be numbers") from None
        if len(parts) != 2 or not (math.isfinite(low) and math.isfinite(high)) or low >= high:
            raise UsageError(f"'{text}': a range a:b needs finite numbers a < b")
        if log and low <= 0:
            raise UsageError(f"'{text}': log(a,b) needs 0 < a < b")
        return Param(key, low, high, bool(log))
    values = parse_values(rng)
    if not all(isinstance(v, int | float | str | bool) for v in values):
        raise UsageError(f"'{text}': a tuned value is a number, a string or true/false; tune "
                         f"a vector gain by its parts or list whole specs in a sweep")
    if len(values) > 1000:
        raise UsageError(f"'{text}': {len(values)} values; a tuned key may have at most 1000")
    if len(set(map(json.dumps, values))) != len(values):
        raise UsageError(f"'{text}': a value is listed twice")
    return Param(key, choices=values)


@dataclass
class Stage:
    keys: list[str]
    tests: list[Constraint]            # the stage is done when a design passes all of them
    within: list[Constraint]           # a gain that never passes keeps its best step among
    text: str                          # the steps meeting these (and every --constraint)


def parse_stage(text: str, space: dict[str, Param]) -> Stage:
    """``KEY,KEY: TEST, TEST [; CONSTRAINT, ...]``."""
    keys_text, sep, rest = str(text).partition(":")
    keys = [k.strip() for k in keys_text.split(",") if k.strip()]
    if not sep or not keys:
        raise UsageError(f"--stage '{text}': expected 'KEY,KEY: TEST, TEST [; CONSTRAINT]', "
                         f"e.g. 'feedback.kp,feedback.kv: e0<=0.061'")
    for k in keys:
        if k not in space:
            raise UsageError(f"--stage '{text}': '{k}' is not a tuned key (tuned: "
                             f"{', '.join(space)})")
    tests_text, _, within_text = rest.partition(";")
    within = parse_tests(within_text) if within_text.strip() else []
    return Stage(keys, parse_tests(tests_text), within, text.strip())


@dataclass
class Setup:
    """Everything a study needs; ``tune.yaml`` holds it, so a resume reads nothing else."""

    base_text: str
    base_name: str
    base_dir: str
    overrides: list[str]
    space: list[str]
    objectives: list[str] = field(default_factory=lambda: ["e_final"])
    constraints: list[str] = field(default_factory=list)
    method: str = "optuna"
    trials: int = 100
    seed: int = 0
    stages: list[str] = field(default_factory=list)
    prune_above: float | None = None
    map_keys: list[str] = field(default_factory=list)

    def __post_init__(self):
        if self.method not in ("optuna", "stepwise"):
            raise UsageError(f"--method {self.method}: choose optuna or stepwise")
        if not self.space:
            raise UsageError("nothing to tune: give KEY=RANGE, e.g. feedback.kp=0:8")
        self.params = {}
        for text in self.space:
            p = parse_param(text)
            if p.key in self.params:
                raise UsageError(f"'{p.key}' is tuned twice")
            self.params[p.key] = p
        self.objective_list: list[Quantity] = [parse_quantity(o) for o in self.objectives]
        if not self.objective_list:
            raise UsageError("give an --objective")
        self.constraint_list: list[Constraint] = [parse_constraint(c)
                                                  for c in self.constraints]
        self.stage_list = [parse_stage(s, self.params) for s in self.stages]
        if self.method == "stepwise" and not self.stage_list:
            raise UsageError("--method stepwise needs its stages, e.g. --stage "
                             "'feedback.kp,feedback.kv: e0<=0.061' --stage "
                             "'law.gains.lp,law.gains.lv: monotone'")
        if self.prune_above is not None and not (math.isfinite(self.prune_above)
                                                 and self.prune_above > 0):
            raise UsageError(f"--prune-above {self.prune_above}: give a positive number")
        if not 1 <= self.trials <= MAX_TRIALS:
            raise UsageError(f"--trials {self.trials}: give 1..{MAX_TRIALS}")
        for k in self.map_keys:
            if k not in self.params:
                raise UsageError(f"--map: '{k}' is not a tuned key")

    def to_dict(self) -> dict:
        keys = ("base_name", "base_dir", "overrides", "space", "objectives", "constraints",
                "method", "trials", "seed", "stages", "prune_above", "map_keys")
        return {k: getattr(self, k) for k in keys}

    def save(self, out: Path) -> None:
        from ...rundir import writer as storage

        storage.write_atomic(out / "base.yaml", self.base_text)
        storage.write_atomic(out / "tune.yaml", yaml.safe_dump(self.to_dict(), sort_keys=False))

    @classmethod
    def load(cls, out: Path) -> Setup:
        out = Path(out)
        try:
            info = yaml.safe_load((out / "tune.yaml").read_text())
            base = (out / "base.yaml").read_text()
        except FileNotFoundError:
            raise UsageError(f"--resume {out}: not a tuning directory (no tune.yaml and "
                             f"base.yaml there)") from None
        except (OSError, yaml.YAMLError) as exc:
            from ...errors import EnvironmentFailure

            raise EnvironmentFailure(f"{out}/tune.yaml: damaged ({exc})") from None
        return cls(base_text=base, **info)


def same_study(setup: Setup, out: Path) -> bool:
    """Whether ``out`` holds a study of exactly this command (rerunning it continues it).
    The number of trials may grow: a rerun with more trials extends the study."""
    try:
        other = Setup.load(out)
    except (UsageError, OSError):
        return False
    a, b = setup.to_dict(), other.to_dict()
    a.pop("trials"), b.pop("trials")
    return a == b and setup.base_text == other.base_text


@dataclass
class Evaluation:
    """One trial: its design, what its run gave, and how it scores."""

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


class Trials:
    """Plans, runs and scores trials; a trial's run directory is its identity on disk."""

    def __init__(self, setup: Setup, out: Path, executor):
        self.setup, self.out, self.executor = setup, Path(out), executor
        (self.out / "trials").mkdir(parents=True, exist_ok=True)
        import shutil

        for stale in (self.out / "trials").glob(".tmp-*"):  # runs cut short by a kill
            shutil.rmtree(stale, ignore_errors=True)
        self.overrides = list(setup.overrides)
        if setup.prune_above is not None:
            self.overrides.append(f"stop.divergence={setup.prune_above!r}")
        self._pending: dict = {}      # id(future) -> (number, params, seed)

    def plan(self, params: dict):
        """(resolved spec, seed) of a design, by the sweep's rules; None and the problems if
        the design is not a valid spec."""
        from ..sweep import plan

        try:
            p = plan(self.setup.base_name, overrides=self.overrides,
                     grid={k: [v] for k, v in params.items()}, base_text=self.setup.base_text,
                     base_dir=Path(self.setup.base_dir))
        except SpecError as exc:
            return None, "; ".join(exc.problems)
        return (p.specs[0], p.seeds[0]), ""

    def run_dir(self, number: int, params: dict) -> Path:
        from ..sweep import run_name

        return self.out / "trials" / run_name(number, params)

    def from_disk(self, number: int, params: dict) -> Evaluation | None:
        """The trial's evaluation if its run directory is complete (a resumed study)."""
        from ...rundir.reader import read_json, read_metrics
        from ..sweep import completed_summary

        run_dir = self.run_dir(number, params)
        summary = completed_summary(run_dir)
        if summary is None:
            return None
        try:
            meta = read_json(run_dir / "meta.json")
            errors = [float(v) for v in read_metrics(run_dir / "metrics.csv")["max_error"]]
        except Exception:  # noqa: BLE001 - a damaged directory is run again
            return None
        summary["seed"] = meta.get("seed")
        if meta.get("status") == "failed":
            summary["error"] = meta.get("message", "")
        return self.score(number, params, summary, errors)

    def submit(self, number: int, params: dict):
        """A future of the trial's run, or an Evaluation at once (from disk, or invalid)."""
        from ..sweep import _run_one

        done = self.from_disk(number, params)
        if done is not None:
            return done
        planned, problem = self.plan(params)
        if planned is None:
            return self.score(number, params, {"status": "failed", "error": problem}, [])
        spec, seed = planned
        run_dir = self.run_dir(number, params)
        future = self.executor.submit(_run_one, (spec, str(run_dir), False))
        future_info = (number, params, seed)
        self._pending[id(future)] = future_info
        return future

    def collect(self, future) -> Evaluation:
        from ...interrupts import Terminated

        number, params, seed = self._pending.pop(id(future))
        try:
            summary = self.executor.result(future)
        except (KeyboardInterrupt, Terminated):
            raise
        except Exception as exc:  # noqa: BLE001 - the backend gave up on it
            summary = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
        summary = dict(summary, seed=seed)
        return self.score(number, params, summary, summary.pop("max_errors", []))

    def score(self, number, params, summary, errors) -> Evaluation:
        s = self.setup
        if summary.get("status") == "failed" or not errors:
            values = [math.inf] * len(s.objective_list)
            violations = [math.inf] * len(s.constraint_list)
        else:
            values = [q(errors, summary) for q in s.objective_list]
            violations = [c.violation(errors, summary) for c in s.constraint_list]
        run = f"trials/{self.run_dir(number, params).name}"
        return Evaluation(number, dict(params), summary, list(errors), values, violations, run)

    def run_all(self, items: list[tuple[int, dict]], on_done=None) -> list[Evaluation]:
        """Evaluate designs in parallel; results in the order given."""
        from ...interrupts import signals_as_flag

        results: dict[int, Evaluation] = {}
        waiting = {}
        for number, params in items:
            got = self.submit(number, params)
            if isinstance(got, Evaluation):
                results[number] = got
                if on_done:
                    on_done(got)
            else:
                waiting[got] = number
        with signals_as_flag(active=not _inline(self.executor)) as stop:
            pending = set(waiting)
            while pending:
                if stop:
                    raise _stopped(stop)
                done, pending = self.executor.wait(pending, timeout=0.2)
                for future in done:
                    ev = self.collect(future)
                    results[ev.number] = ev
                    if on_done:
                        on_done(ev)
        return [results[n] for n, _ in items]


def _inline(executor) -> bool:
    from .. import executors

    return isinstance(executor, executors.Inline)


def _stopped(stop):
    import signal

    from ...interrupts import Terminated

    return KeyboardInterrupt() if stop[0] == signal.SIGINT else Terminated()


class TuneInterrupted(Exception):
    def __init__(self, status: str, out: Path, done: int):
        super().__init__(status)
        self.status, self.out, self.done = status, out, done


def spec_design(setup: Setup) -> dict | None:
    """The values the tuned keys have in the spec itself (the paper's design), if all of
    them lie in the search space."""
    from ...simulation.experiment import build
    from ...spec.load import apply_overrides, parse_yaml, validate

    data, source = parse_yaml(setup.base_text, setup.base_name)
    source.base_dir = Path(setup.base_dir)
    try:
        spec = build(validate(apply_overrides(data, setup.overrides, source), source),
                     source).spec.to_dict()
    except SpecError as exc:
        raise SpecError(exc.problems) from None
    design = {}
    for key, param in setup.params.items():
        node = spec
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                return None
            node = node[part]
        if not param.contains(node):
            return None
        design[key] = node
    return design


# --- the optuna method ---------------------------------------------------------------------


def open_study(setup: Setup, out: Path):
    import warnings

    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    optuna.logging.set_verbosity(optuna.logging.ERROR)   # ilcbench says what happened
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    storage = JournalStorage(JournalFileBackend(str(out / "study.log")))
    # constraints reach the samplers through Trial.set_constraint (see run_optuna)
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
    return optuna.create_study(storage=storage, study_name=STUDY, sampler=sampler,
                               pruner=pruner, load_if_exists=True,
                               directions=["minimize"] * len(setup.objective_list))


def run_optuna(setup: Setup, out: Path, executor, progress=None, design=None):
    """The study's trials, run or read back; returns (evaluations, the Optuna study).
    ``design``: the spec's own values of the tuned keys, enqueued as trial 0 of a new study."""
    import optuna
    from optuna.trial import TrialState

    study = open_study(setup, out)
    trials = Trials(setup, out, executor)
    dists = {k: p.distribution() for k, p in setup.params.items()}
    evaluations: dict[int, Evaluation] = {}
    single = len(setup.objective_list) == 1

    def tell(trial_id, ev: Evaluation):
        evaluations[ev.number] = ev
        trial = optuna.Trial(study, trial_id)
        trial.set_user_attr("status", ev.status)
        trial.set_user_attr("run", ev.run)
        for c, v in zip(setup.constraint_list, ev.violations, strict=True):
            trial.set_constraint(c.text, v if math.isfinite(v) else 1e300)
        if ev.status == "failed":
            study.tell(ev.number, state=TrialState.FAIL)
            return
        if single:
            for step, value in enumerate(ev.errors):
                if math.isfinite(value):
                    trial.report(value, step)
            if ev.status == "diverged" or trial.should_prune():
                study.tell(ev.number, state=TrialState.PRUNED)
                return
        elif ev.status == "diverged":
            study.tell(ev.number, state=TrialState.PRUNED)
            return
        study.tell(ev.number, ev.values[0] if single else ev.values)

    # resume: trials in flight when the study was killed
    for t in study.get_trials(deepcopy=False):
        if t.state == TrialState.RUNNING:
            ev = trials.from_disk(t.number, t.params) if t.params else None
            if ev is not None:
                tell(t._trial_id, ev)
            else:
                optuna.Trial(study, t._trial_id).set_user_attr("lost", True)
                study.tell(t.number, state=TrialState.FAIL)
                if t.params:
                    study.enqueue_trial(t.params, user_attrs={"design": t.user_attrs.get(
                        "design", "")})
        elif t.state != TrialState.WAITING:
            ev = trials.from_disk(t.number, t.params)
            if ev is not None:
                evaluations[t.number] = ev

    def counted():
        return sum(1 for t in study.get_trials(deepcopy=False)
                   if t.state.is_finished() and not t.user_attrs.get("lost"))

    if not study.get_trials(deepcopy=False):
        if design is not None:
            study.enqueue_trial(design, user_attrs={"design": "spec"})
    capacity = max(1, int(getattr(executor, "workers", 1) or 1))
    in_flight: dict = {}
    from ...interrupts import signals_as_flag

    done_count = counted()
    written = time.perf_counter()
    with signals_as_flag(active=not _inline(executor)) as stop:
        try:
            while True:
                while len(in_flight) < capacity and done_count + len(in_flight) < setup.trials:
                    trial = study.ask(dists)
                    got = trials.submit(trial.number, trial.params)
                    if isinstance(got, Evaluation):
                        tell(trial._trial_id, got)
                        done_count += 1
                        if progress:
                            progress(done_count, setup.trials)
                    else:
                        in_flight[got] = trial
                if not in_flight:
                    break
                if stop:
                    raise _stopped(stop)
                done, _ = executor.wait(set(in_flight), timeout=0.2)
                for future in done:
                    trial = in_flight.pop(future)
                    tell(trial._trial_id, trials.collect(future))
                    done_count += 1
                    if progress:
                        progress(done_count, setup.trials)
                if time.perf_counter() - written > 1.0:
                    write_table(out, setup, list(evaluations.values()), study)
                    written = time.perf_counter()
        except BaseException:
            executor.stop()
            write_table(out, setup, list(evaluations.values()), study)
            raise
    write_table(out, setup, list(evaluations.values()), study)
    return [evaluations[n] for n in sorted(evaluations)], study


def write_table(out: Path, setup: Setup, evaluations: list[Evaluation], study=None,
                extra: dict[int, dict] | None = None) -> None:
    from ..sweep import write_results

    states = {}
    if study is not None:
        states = {t.number: t.state.name for t in study.get_trials(deepcopy=False)}
    rows = []
    for ev in sorted(evaluations, key=lambda e: e.number):
        row = ev.row(setup, (extra or {}).get(ev.number))
        if states:
            row["state"] = states.get(ev.number, "")
        rows.append(row)
    write_results(out, rows, "trials.csv")


# --- the stepwise method -------------------------------------------------------------------


@dataclass
class Step:
    stage: int
    key: str
    value: object
    decision: str
    ev: Evaluation                      # the design kept after this step
    family: list = field(default_factory=list)   # every step of the gain raised


def run_stepwise(setup: Setup, out: Path, executor, progress=None):
    """Delchev's procedure; returns (evaluations, path, final design)."""
    trials = Trials(setup, out, executor)
    seen: dict[str, Evaluation] = {}
    evaluations: list[Evaluation] = []
    extra: dict[int, dict] = {}
    path: list[Step] = []
    counter = {"n": 0}

    def evaluate(designs: list[dict], stage: int, key: str) -> list[Evaluation]:
        todo, order = {}, []
        for d in designs:
            k = json.dumps(d, sort_keys=True)
            order.append(k)
            if k not in seen and k not in todo:
                todo[k] = (counter["n"], d)
                extra[counter["n"]] = {"stage": stage, "raised": key}
                counter["n"] += 1
        for ev in trials.run_all(list(todo.values()), on_done=lambda e: progress and progress(
                len(evaluations) + 1, None)):
            seen[json.dumps(ev.params, sort_keys=True)] = ev
            evaluations.append(ev)
        write_table(out, setup, evaluations, extra=extra)
        return [seen[k] for k in order]

    constraints = setup.constraint_list
    design = {k: p.start for k, p in setup.params.items()}
    current = evaluate([design], 0, "")[0]
    path.append(Step(0, "", None, "start: every tuned gain at the low end of its range",
                     current))
    def accepted(ev, stage):
        return ev.usable and all(t.holds(ev.errors, ev.summary)
                                 for t in stage.tests + stage.within + constraints)

    for s, stage in enumerate(setup.stage_list, start=1):
        if accepted(current, stage):
            path.append(Step(s, "", None, f"stage {s} ({stage.text}) passes as it is",
                             current))
            continue
        passed = False
        for key in stage.keys:
            steps = [v for v in setup.params[key].steps() if v != design[key]]
            before = current
            evs = evaluate([design | {key: v} for v in steps], s, key)
            for v, ev in zip(steps, evs, strict=True):
                if accepted(ev, stage):
                    design[key], current, passed = v, ev, True
                    tests = ", ".join(t.text for t in stage.tests)
                    path.append(Step(s, key, v, f"{key}={_fmt(v)} passes {tests}", ev,
                                     [before, *evs]))
                    break
            if passed:
                break
            first = stage.tests[0]
            rules = constraints + stage.within
            admissible = [(v, ev) for v, ev in [(design[key], current),
                                                *zip(steps, evs, strict=True)]
                          if ev.usable and all(c.holds(ev.errors, ev.summary) for c in rules)]
            if admissible:
                v, ev = min(admissible, key=lambda p: first.quantity(p[1].errors,
                                                                       p[1].summary))
                design[key], current = v, ev
                why = f"no step passes; kept {key}={_fmt(v)}, the least {first.quantity.text}"
                if rules:
                    why += " among the steps meeting " + ", ".join(c.text for c in rules)
            else:
                why = f"no step passes or meets the constraints; {key} stays {_fmt(design[key])}"
            path.append(Step(s, key, design[key], why, current, [before, *evs]))
        if not passed:
            path.append(Step(s, "", None, f"stage {s} ({stage.text}) not passed with the "
                         f"steps given", current))
    write_path(out, setup, path)
    return evaluations, path, dict(design), current


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, int | float) and not isinstance(v, bool) else str(v)


def write_path(out: Path, setup: Setup, path: list[Step]) -> None:
    from ..sweep import write_results

    rows = []
    for n, st in enumerate(path):
        rows.append({"step": n, "stage": st.stage, "key": st.key,
                     "value": None if st.value is None else st.value,
                     **st.ev.params, "e0": st.ev.summary.get("e0"),
                     "e_final": st.ev.summary.get("e_final"),
                     "peak_ratio": st.ev.summary.get("peak_ratio"),
                     "monotone": st.ev.summary.get("monotone"), "trial": st.ev.number,
                     "decision": st.decision, "run": st.ev.run})
    write_results(out, rows, "path.csv")


# --- the best design ---------------------------------------------------------------------


def best_of(setup: Setup, evaluations: list[Evaluation]) -> list[Evaluation]:
    """The best feasible completed trial (single objective; ties: the earlier trial), or the
    Pareto front of them (several objectives), first objective ascending."""
    ok = [e for e in evaluations if e.usable and e.feasible
          and all(math.isfinite(v) for v in e.values)]
    if not ok:
        return []
    if len(setup.objective_list) == 1:
        return [min(ok, key=lambda e: (e.values[0], e.number))]
    front = [e for e in ok if not any(
        all(a <= b for a, b in zip(o.values, e.values, strict=True)) and o.values != e.values
        for o in ok)]
    return sorted(front, key=lambda e: (e.values, e.number))


def write_best(out: Path, setup: Setup, best: Evaluation, reference: Evaluation | None,
               extra: dict | None = None) -> None:
    """best.yaml: the base spec with the best design's values (and its seed), resolved, with
    the base spec's own storage choice (a tune's trials keep first and last only)."""
    from ...rundir import writer as storage
    from ...simulation.experiment import build
    from ...spec.load import apply_overrides, parse_yaml, validate

    data, source = parse_yaml(setup.base_text, setup.base_name)
    source.base_dir = Path(setup.base_dir)
    texts = setup.overrides + [f"{k}={json.dumps(v)}" for k, v in best.params.items()]
    if best.summary.get("seed") is not None:
        texts.append(f"seed={best.summary['seed']}")
    exp = build(validate(apply_overrides(data, texts, source), source), source)
    scores = ", ".join(f"{q.text} = {v:.6g}"
                       for q, v in zip(setup.objective_list, best.values, strict=True))
    header = (f"# ilcbench tune: the best design of {out} (trial {best.number}, {scores})\n"
              f"# ilcbench run {out / 'best.yaml'}\n")
    storage.write_atomic(out / "best.yaml", header + exp.spec.to_yaml())
    info = {"trial": best.number, "params": best.params,
            "objectives": dict(zip([q.text for q in setup.objective_list], best.values,
                                   strict=True)),
            "constraints": dict(zip([c.text for c in setup.constraint_list],
                                    best.violations, strict=True)),
            "summary": {k: best.summary.get(k) for k in
                        ("e0", "e_final", "e_peak", "peak_ratio", "monotone", "status")},
            "run": best.run, "spec_design": None}
    if reference is not None:
        info["spec_design"] = {
            "trial": reference.number, "params": reference.params,
            "objectives": dict(zip([q.text for q in setup.objective_list], reference.values,
                                   strict=True)),
            "feasible": reference.feasible, "run": reference.run}
    info.update(extra or {})
    storage.write_json(out / "best.json", info)


def tune(setup: Setup, out: Path, executor, progress=None, resume: bool = False,
         spec_values: dict | None = None) -> dict:
    """Run (or resume) a study in ``out``; write trials.csv, best.yaml, best.json and the
    figures. ``spec_values``: :func:`spec_design` if the caller has it already. Ctrl-C /
    SIGTERM raise :class:`TuneInterrupted` after the table is written."""
    from ...interrupts import Terminated

    out = Path(out)
    if not resume or setup.trials != _saved_trials(out):
        out.mkdir(parents=True, exist_ok=True)
        setup.save(out)
    path = design = study = None
    if spec_values is None:
        spec_values = spec_design(setup)
    try:
        if setup.method == "stepwise":
            evaluations, path, design, final = run_stepwise(setup, out, executor, progress)
        else:
            evaluations, study = run_optuna(setup, out, executor, progress, spec_values)
    except KeyboardInterrupt:
        raise TuneInterrupted("interrupted", out, _count_rows(out)) from None
    except Terminated:
        raise TuneInterrupted("terminated", out, _count_rows(out)) from None
    reference = None
    if spec_values is not None:
        for ev in evaluations:
            if ev.params == spec_values:
                reference = ev
                break
    if setup.method == "stepwise":
        best = [final]
    else:
        best = best_of(setup, evaluations)
    result = {"evaluations": evaluations, "best": best, "reference": reference, "path": path,
              "design": design, "out": out}
    if best:
        write_best(out, setup, best[0], reference,
                   {"method": setup.method} | ({"pareto": [e.number for e in best]}
                                               if len(setup.objective_list) > 1 else {}))
    try:
        from ...figures.plots import tune_plots

        result["plots"] = tune_plots(out, setup, evaluations, best, reference, path, study)
    except Exception as exc:  # noqa: BLE001 - a figure never costs the study
        result["plot_error"] = f"{type(exc).__name__}: {exc}"
    return result


def _saved_trials(out: Path):
    try:
        return yaml.safe_load((out / "tune.yaml").read_text()).get("trials")
    except (OSError, yaml.YAMLError, AttributeError):
        return None


def _count_rows(out: Path) -> int:
    try:
        return max(0, len((out / "trials.csv").read_text().splitlines()) - 1)
    except OSError:
        return 0


__all__ = ["Param", "Setup", "Stage", "TuneInterrupted", "best_of", "parse_param", "tune"]

"""One experiment, in memory (:func:`simulate`) or streamed into a run directory
(:func:`run`): what ``ilcbench run``, every campaign's worker and a machine session's
rehearsal call. :mod:`ilcbench.api` presents these to users; they live here, below the
campaigns, so that a worker needs no more than this.
"""

from __future__ import annotations

import functools
import platform
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

from .errors import SpecError
from .interrupts import Terminated
from .rundir import layout
from .version import __version__


def _load(spec, overrides):
    """A spec (a path, a dict, a Spec) with its overrides; anything else a caller can pass
    is a UsageError or a SpecError with the message the command line prints."""
    from .errors import UsageError
    from .spec.load import load, load_data
    from .spec.model import Spec

    if isinstance(overrides, str):           # one override, not a list of its characters
        overrides = [overrides]
    if not isinstance(overrides, list | tuple) or \
            not all(isinstance(o, str) for o in overrides):
        raise UsageError(f"overrides: a list of KEY=VALUE strings, got {overrides!r:.80}")
    overrides = list(overrides)
    if isinstance(spec, Spec):
        spec = spec.to_dict()
    try:
        if isinstance(spec, dict):
            return load_data(spec, name=str(spec.get("name", "spec")), overrides=overrides)
        if isinstance(spec, str | Path):
            return load(spec, overrides)
    except RecursionError:
        raise SpecError(["spec: nested too deeply to validate (a spec has at most 50 levels)"]) \
            from None
    raise UsageError(f"a spec is a path to a YAML file, a dict of its content or a Spec; got "
                     f"{type(spec).__name__} {spec!r:.60}")


def prepare(spec, overrides: list[str] | None = None):
    """Load, validate and build: the :class:`~ilcbench.simulation.experiment.Experiment`
    (its ``spec`` is the resolved one). SpecError lists every problem."""
    from .simulation.experiment import build_valid

    return build_valid(lambda: _load(spec, overrides or []))


def _simulable(exp):
    """A machine's trials run on the machine: ``simulate`` and ``run`` refuse it."""
    if exp.machine is not None and not exp.machine.runs_program:
        raise SpecError([f"{exp.spec.name}: plant.kind: '{exp.machine.kind}' is a machine "
                         f"ilcbench does not simulate: run its trials with `ilcbench session "
                         f"start SPEC --out DIR`, or rehearse them on its model with "
                         f"`ilcbench session rehearse SPEC --out DIR`"])
    return exp


def _timed_condition(exp):
    """The condition and the seconds it took; an analysis failure never costs the run."""
    t0 = time.perf_counter()
    try:
        condition = exp.condition()
    except Exception as exc:  # noqa: BLE001 - reported as the condition's reason
        from .analysis import Condition

        condition = Condition.not_applicable(f"the analysis failed: {type(exc).__name__}: "
                                             f"{exc}")
    return condition, time.perf_counter() - t0


def _reach_observer():
    """An observer that keeps the last iteration's error and, at the end, adds to the
    summary e^max over the samples an input can reach (``e_final_reachable``) and the
    number of leading samples none can (``unreachable_samples``), with a warning when those
    decide e_final (a plant at rest tracking y_d(0) != 0): it finishes before the writer,
    so summary.json and meta.json have them."""
    import numpy as np

    from .simulation import metrics
    from .simulation.loop import Observer

    class Reach(Observer):
        def start(self, exp):
            self.exp, self.last, self.i = exp, None, None

        def iteration(self, record):
            if record.arrays is not None and "e" in record.arrays:
                self.last, self.i = np.array(record.arrays["e"]), record.i

        def finish(self, result):
            s, exp = result.summary, self.exp
            s["unreachable_samples"] = d = metrics.leading_unreachable(exp)
            s["e_final_reachable"] = None
            if self.last is None or self.i != s.get("trials", 0) - 1 - \
                    s.get("probe_trials", 0) or d is None:
                return
            reach, head = metrics.reachable_error(self.last, exp.tracked, d)
            s["e_final_reachable"] = reach
            note = metrics.unreachable_note(s, d, head, exp.spec.grid.h) if d else None
            if note is not None:
                s["unreachable_dominates"] = True
                for where in (result.warnings, exp.warnings):    # exp's are meta.json's
                    if note not in where:
                        where.append(note)

    return Reach()


def simulate(spec, overrides: list[str] | None = None, progress=None, keep: bool = True):
    """Run an experiment in memory and write nothing: a :class:`~ilcbench.result.Result`
    with metrics, summary, condition and (``keep``) every iteration's trajectories. A
    command plant's input files and logs live for their trial only, unrecorded (:func:`run`
    keeps them: :mod:`ilcbench.machine.command`)."""
    from .rundir.reader import channel_info
    from .simulation.loop import TrajectoryKeeper, run_loop

    exp = _simulable(prepare(spec, overrides))
    condition, seconds = _timed_condition(exp)
    result = run_loop(exp, [_reach_observer()] + ([TrajectoryKeeper()] if keep else []),
                      progress=progress,
                      condition=condition, timings={"condition_s": seconds})
    result.info = channel_info(exp)
    return result


def run(spec, overrides: list[str] | None = None, out: str | Path | None = None,
        argv: list[str] | None = None, progress=None, results_root: str | Path = "results",
        plots: bool = True, experiment=None, figures=None):
    """Run one experiment, streaming it into a run directory (``out``, or a new one under
    ``results_root``); return its :class:`~ilcbench.result.Result` (``result.path``).
    ``experiment``: the already built spec + overrides (the CLI builds it once, to show its
    warnings first). ``figures``: who draws them (the CLI's
    :class:`~ilcbench.figures.helper.FigureHelper`); this process by default. A command
    plant's run keeps each trial's input, log and record there too (the writer attaches the
    directory to the experiment: :mod:`ilcbench.machine.command`)."""
    from .rundir import writer as storage
    from .rundir.reader import channel_info
    from .simulation.loop import run_loop

    exp = _simulable(experiment if experiment is not None else prepare(spec, overrides))
    spec_yaml = exp.spec.to_yaml()
    run_dir = storage.make_run_dir(out, exp.spec.name, spec_yaml, results_root)
    try:
        exp.warnings += storage.check_space(run_dir, exp)
    except BaseException:
        _remove_if_empty(run_dir)
        raise
    # the run is a run (meta.json: running) before its condition, which may take long: a
    # run interrupted or killed there is read as one (interrupted, killed)
    writer = storage.RunWriter(run_dir, run_metadata(argv, exp.spec, spec), spec_yaml,
                               None, header=_spec_header(spec, overrides))
    t0 = time.perf_counter()
    try:
        try:
            writer.begin(exp)
        except Exception:  # noqa: BLE001 - raised again by the writer's start: a failed run
            pass
        condition, seconds = _timed_condition(exp)
    except (KeyboardInterrupt, Terminated) as stop:
        return _stopped_before_start(exp, writer, stop, time.perf_counter() - t0)
    writer.condition = condition
    result = run_loop(exp, [_reach_observer(), writer], progress=progress, condition=condition,
                      timings={"condition_s": seconds})
    result.info = channel_info(exp)
    if plots and len(result.max_errors):
        t0 = time.perf_counter()
        try:
            if figures is not None:
                figures.run_figures(run_dir)
            else:
                from .figures.plots import draw_run_plots

                draw_run_plots(result, run_dir / layout.PLOTS)
        except KeyboardInterrupt:
            result.status = "interrupted"
            result.message = "interrupted while drawing the figures; every iteration is kept"
        except Exception as exc:  # noqa: BLE001 - a figure never costs the run
            result.warnings.append(f"the figures failed: {type(exc).__name__}: {exc}")
        result.timings["plot_s"] = time.perf_counter() - t0
        _finalise_plots(writer, result)
    return result


def _stopped_before_start(exp, writer, stop, seconds):
    """A run stopped (Ctrl-C, SIGTERM) before its first iteration, while its condition was
    computed: its files say so (status interrupted or terminated, no iteration)."""
    import numpy as np

    from .interrupts import deferred_signals
    from .result import Result
    from .simulation.metrics import summarize

    status = "terminated" if isinstance(stop, Terminated) else "interrupted"
    result = Result(spec=exp.spec, experiment=exp, status=status,
                    message=f"{status} while the convergence condition was computed, before "
                            f"the first iteration", timings={"condition_s": seconds},
                    warnings=list(exp.warnings))
    m = exp.spec.metrics
    result.summary = summarize(np.array([]), status, None, m.monotone_tolerance,
                               exp.spec.stop.tolerance, np.array([]), m.monotone_on)
    with deferred_signals(reraise=False):
        if writer.begun is True:
            writer.finish(result)
        else:
            writer.release()
            result.path = writer.dir
    return result


def _remove_if_empty(run_dir: Path) -> None:
    """A run refused before it started leaves no directory behind."""
    try:
        (run_dir / layout.PLOTS).rmdir()
        run_dir.rmdir()
    except OSError:
        pass


def _finalise_plots(writer, result) -> None:
    from .interrupts import deferred_signals

    with deferred_signals(reraise=False):
        try:
            writer.update_meta(status=result.status, message=result.message,
                               timings=result.timings, warnings=result.warnings)
            if result.summary.get("status") != result.status:
                result.summary["status"] = result.status
                from .rundir.writer import write_json

                write_json(writer.dir / layout.SUMMARY, result.summary)
        except OSError as exc:
            result.warnings.append(f"could not record the figures' timing: {exc}")


def _spec_header(spec, overrides) -> str:
    import json

    source = spec if isinstance(spec, str | Path) else "a spec given as data"
    lines = [f"# Resolved spec written by ilcbench {__version__} from {json.dumps(str(source))}"]
    # one comment line per override, JSON-quoted: a newline in a value stays inside the line
    lines += [f"# override: {json.dumps(str(o))}" for o in overrides or []]
    lines.append("# `ilcbench run <this file>` reproduces the run bit for bit.\n")
    return "\n".join(lines) + "\n"


@functools.cache
def _versions() -> dict:
    """The versions of what a run may use: an imported module's own ``__version__``, the
    installed distribution's for the others (reading its metadata costs 4 ms a package)."""
    versions = {"python": platform.python_version()}
    for pkg in ("numpy", "scipy", "numba", "llvmlite", "h5py", "pydantic", "pandas",
                "matplotlib", "pyyaml", "typer"):
        version = getattr(sys.modules.get("yaml" if pkg == "pyyaml" else pkg), "__version__",
                          None)
        try:
            versions[pkg] = version if isinstance(version, str) else metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return versions


def run_metadata(argv, spec, source) -> dict:
    from .rundir.layout import SCHEMA_VERSION

    return {"ilcbench_version": __version__, "versions": _versions(), "git": _git_info(),
            "argv": list(argv if argv is not None else sys.argv),
            "spec_file": str(source) if isinstance(source, str | Path) else None,
            "seed": spec.seed, "platform": platform.platform(), "schema_version": SCHEMA_VERSION}


@functools.cache
def _git_info() -> dict:
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"],
                                capture_output=True, text=True, timeout=5)
        if commit.returncode != 0:
            return {"commit": None, "dirty": None}
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=5)
        return {"commit": commit.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}



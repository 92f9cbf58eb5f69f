"""FMU plants (``plant.kind: fmu``): an FMI 2 or FMI 3 FMU, co-simulation or model exchange,
run by FMPy.

What is checked when the plant is bound (``validate``, ``session start``, a run's build):
:func:`check` reads the model description and refuses, each a located spec error, an FMU
FMPy cannot read, FMI 1, an interface the FMU does not have, a missing binary for this
platform, a channel mapped to a variable the FMU does not declare (or to one variable
twice), an input that is not a variable of causality ``input`` (a parameter, a state, an
output), an output that is not of causality ``output`` or ``local`` (a state or another
computed variable, readable after every step), a channel variable that is not a real
(FMI 2 ``Real``, FMI 3 ``Float64``/``Float32``: integer, boolean, enumeration and string
channels are refused, not rounded), an array variable, and a ``start:`` that names anything
but a parameter (fixed or tunable) or an input with a start value (integer and boolean
parameters take whole and 0/1 values).

How it runs: the FMU is instantiated once per experiment and reset before every trial (so
a sweep's worker or a long study pays the instantiation once); the start values are set
before initialisation; each sample's input is held over the communication step h = grid.h
(a zero-order hold, as a digital controller drives a plant) and the outputs are read at
every sample. A co-simulation FMU takes one ``doStep`` of h per sample (its own solver
integrates); a model-exchange FMU is integrated by FMPy's CVode (BDF, relative tolerance
``plant.tolerance``, at most one solver step of h), reset at every sample where the held
input jumps, with its time, state and step events handled as
``fmpy.simulation.simulate_fmu`` does.

:func:`step_warnings`: a co-simulation FMU whose own solver takes fixed steps tied to the
communication step (an Euler step per ``doStep``) is as accurate as that step; ILC then
learns the solver's error. The step response at h and at h/2 is compared and a difference
above ``plant.step_tolerance`` (relative to the response's peak) is a warning, with the
DefaultExperiment's stepSize where the FMU gives one.
"""

from __future__ import annotations

import math
import shutil
import weakref
from dataclasses import dataclass, field

import numpy as np

REAL_TYPES = {"Real", "Float64", "Float32"}
WHOLE_TYPES = {"Integer", "Enumeration", "Int8", "UInt8", "Int16", "UInt16", "Int32",
               "UInt32", "Int64", "UInt64"}
STEP_SAMPLES = 500      # the step test's length at most (samples of the grid)


class FmuError(Exception):
    """The FMU cannot be loaded or run; the message says why."""


@dataclass
class Binding:
    """What :func:`check` found: the model description, the interface used, and the value
    references (with their types) of the inputs, outputs and start values."""

    md: object
    interface: str                                  # "co-simulation" | "model-exchange"
    inputs: list = field(default_factory=list)      # [(vr, type)]
    outputs: list = field(default_factory=list)     # [(vr, type)]
    start: list = field(default_factory=list)       # [(vr, type, value)]
    ranges: list = field(default_factory=list)      # the inputs' (min, max), None if none

    @property
    def version(self) -> int:
        return int(str(self.md.fmiVersion)[0])


def _fmpy():
    try:
        import fmpy  # noqa: F401
    except ImportError:
        raise FmuError("plant kind fmu needs FMPy: pip install 'ilcbench[fmu]'") from None


def describe(path):
    """The FMU's model description (FmuError if it cannot be read)."""
    _fmpy()
    from fmpy import read_model_description

    try:
        return read_model_description(str(path))
    except Exception as exc:  # noqa: BLE001 - FMPy's complaint about the file
        raise FmuError(f"not an FMU FMPy can read ({type(exc).__name__}: {exc})") from None


def check(spec, path) -> tuple[Binding | None, list]:
    """(the binding, problems as (loc, message) within the plant section): every check of
    the module's docstring, against the model description only (nothing is instantiated)."""
    try:
        md = describe(path)
    except FmuError as exc:
        return None, [(("path",), f"{path}: {exc}")]
    version = str(md.fmiVersion)
    if not version.startswith(("2", "3")):
        return None, [(("path",), f"{path}: FMI {version}; FMI 2 and FMI 3 FMUs are "
                       f"supported")]
    has = {"co-simulation": md.coSimulation, "model-exchange": md.modelExchange}
    offered = [name for name, part in has.items() if part is not None]
    if spec.interface == "auto":
        if not offered:
            return None, [(("path",), f"{path}: neither co-simulation nor model exchange "
                           f"(only scheduled execution is not supported)")]
        interface = offered[0]
    elif has[spec.interface] is None:
        return None, [(("interface",), f"the FMU has no {spec.interface} interface (it "
                       f"has: {', '.join(offered) or 'none'})")]
    else:
        interface = spec.interface
    problems = []
    platform_problem = _platform_problem(path, version)
    if platform_problem:
        problems.append((("path",), f"{path}: {platform_problem}"))
    binding = Binding(md, interface)
    variables = {v.name: v for v in md.modelVariables}
    _check_channels(spec, variables, binding, problems)
    _check_start(spec, variables, binding, problems)
    return binding, problems


def _platform_problem(path, version) -> str:
    import fmpy

    platforms = fmpy.supported_platforms(str(path))     # FMPy's names, FMI 3's mapped too
    if fmpy.platform in platforms:
        return ""
    folder = fmpy.platform if version.startswith("2") else fmpy.platform_tuple
    return (f"no binary for this platform (binaries/{folder} in the FMU; it has: "
            f"{', '.join(platforms) or 'none'}): export it for {fmpy.platform_tuple}")


def _where(spec, field_name: str, i: int, channel: str) -> tuple:
    return ("variables", channel) if channel in spec.variables else (field_name, i)


def _check_channels(spec, variables, binding, problems) -> None:
    from ..registry import suggest

    unknown = sorted(set(spec.variables) - set(spec.inputs) - set(spec.outputs))
    for name in unknown:
        problems.append((("variables", name), f"not a declared channel (channels: "
                         f"{', '.join(spec.inputs + spec.outputs)})"))
    used: dict[str, str] = {}
    for field_name, wanted in (("inputs", {"input"}), ("outputs", {"output", "local"})):
        for i, channel in enumerate(getattr(spec, field_name)):
            name = spec.variables.get(channel, channel)
            loc = _where(spec, field_name, i, channel)
            v = variables.get(name)
            if v is None:
                shown = ", ".join(list(variables)[:12]) + (" ..." if len(variables) > 12
                                                           else "")
                problems.append((loc, f"channel '{channel}': the FMU declares no variable "
                                 f"'{name}'{suggest(name, variables)} (its variables: "
                                 f"{shown}); map it with plant.variables"))
                continue
            if name in used:
                problems.append((loc, f"channel '{channel}': variable '{name}' is already "
                                 f"channel '{used[name]}'"))
                continue
            used[name] = channel
            problem = _channel_problem(v, field_name, wanted)
            if problem:
                problems.append((loc, f"channel '{channel}': FMU variable '{name}' {problem}"))
                continue
            getattr(binding, field_name).append((v.valueReference, v.type))
            if field_name == "inputs":
                binding.ranges.append((_number(getattr(v, "min", None)),
                                       _number(getattr(v, "max", None))))


def _channel_problem(v, field_name: str, wanted: set) -> str:
    what = f"{v.causality}" + (f" ({v.variability})" if v.variability else "")
    if v.causality not in wanted:
        need = ("causality 'input'" if field_name == "inputs"
                else "causality 'output' or 'local' (a state, a computed variable)")
        return f"is {what}; an {field_name[:-1]} channel needs {need}"
    if v.type not in REAL_TYPES:
        return (f"is of type {v.type}; channels are real-valued (FMI 2 Real, FMI 3 "
                f"Float64/Float32): ILC's inputs and outputs are continuous, and an "
                f"integer or boolean variable is not rounded for you")
    if getattr(v, "dimensions", None):
        return "is an array; map each channel to a scalar variable"
    if field_name == "outputs" and v.variability in ("constant", "fixed", "tunable"):
        return f"is {v.variability}: it does not change with the input"
    return ""


def _check_start(spec, variables, binding, problems) -> None:
    from ..registry import suggest

    for name, value in spec.start.items():
        v = variables.get(name)
        loc = ("start", name)
        if v is None:
            problems.append((loc, f"the FMU declares no variable '{name}'"
                             f"{suggest(name, variables)}"))
            continue
        settable = (v.causality == "parameter" and v.variability in ("fixed", "tunable")) \
            or (v.causality == "input" and v.start is not None)
        if not settable:
            problems.append((loc, f"'{name}' is {v.causality} ({v.variability}); start: "
                             f"names parameters (fixed or tunable) or inputs with a start "
                             f"value"))
            continue
        if v.type in REAL_TYPES:
            binding.start.append((v.valueReference, v.type, float(value)))
        elif v.type in WHOLE_TYPES and float(value).is_integer():
            binding.start.append((v.valueReference, v.type, int(value)))
        elif v.type == "Boolean" and value in (0, 1):
            binding.start.append((v.valueReference, v.type, bool(value)))
        else:
            need = {"Boolean": "0 or 1", "String": "text: not settable here"}.get(
                v.type, "a whole number")
            problems.append((loc, f"'{name}' is of type {v.type}: {value!r} is not {need}"))


def _number(text):
    try:
        return None if text is None else float(text)
    except (TypeError, ValueError):
        return None


# --- running -----------------------------------------------------------------------------
class _NoInput:
    """FMPy's solvers apply inputs at every root-function call: ours are held, set by the
    caller once a sample."""

    def apply(self, *args, **kwargs):
        pass


class Instance:
    """One instantiated FMU: :meth:`run` is one trial from its initial state."""

    def __init__(self, binding: Binding, path, tolerance: float = 1e-8,
                 name: str = "ilcbench"):
        from fmpy import extract

        self.b, self.tolerance = binding, tolerance
        md = binding.md
        self.dir = extract(str(path))
        part = md.coSimulation if binding.interface == "co-simulation" else md.modelExchange
        args = {"guid": md.guid, "unzipDirectory": self.dir,
                "modelIdentifier": part.modelIdentifier, "instanceName": name}
        cs = binding.interface == "co-simulation"
        if binding.version == 2:
            from fmpy.fmi2 import FMU2Model, FMU2Slave

            self.fmu = (FMU2Slave if cs else FMU2Model)(**args)
        else:
            from fmpy.fmi3 import FMU3Model, FMU3Slave

            self.fmu = (FMU3Slave if cs else FMU3Model)(**args)
        try:
            self.fmu.instantiate()
        except Exception as exc:  # noqa: BLE001 - the FMU's own complaint
            shutil.rmtree(self.dir, ignore_errors=True)
            raise FmuError(f"{path}: the FMU could not be instantiated: {exc}") from None
        self.fresh = True
        self.in_refs = [r for r, _ in binding.inputs]
        self.out_refs = [r for r, _ in binding.outputs]
        self.in_type = _one_type(binding.inputs)
        self.out_type = _one_type(binding.outputs)
        self.free = weakref.finalize(self, _free, self.fmu, self.dir)

    # typed access: a channel set is one real type (checked in _one_type), start values any
    def _set(self, refs, type_, values) -> None:
        if not refs:
            return
        f = self.fmu
        if self.b.version == 2:
            setter = {"Real": f.setReal, "Boolean": f.setBoolean}.get(type_, f.setInteger)
        else:
            setter = getattr(f, f"set{type_}")
        setter(list(refs), list(values))

    def _get(self, refs, type_):
        f = self.fmu
        return f.getReal(refs) if self.b.version == 2 else getattr(f, f"get{type_}")(refs)

    def _begin(self, u0) -> None:
        f = self.fmu
        if not self.fresh:
            f.reset()
        self.fresh = False
        for vr, type_, value in self.b.start:
            self._set([vr], type_, [value])
        if self.b.version == 2:
            f.setupExperiment(startTime=0.0)
            f.enterInitializationMode()
        else:
            f.enterInitializationMode(startTime=0.0)
        self._set(self.in_refs, self.in_type, u0)
        f.exitInitializationMode()

    def run(self, u: np.ndarray, h: float) -> np.ndarray:
        """One trial from the FMU's initial state: the outputs at every sample."""
        u = np.asarray(u, float)
        self._begin(u[0])
        if self.b.interface == "co-simulation":
            return self._cosimulate(u, h)
        return self._integrate(u, h)

    def _cosimulate(self, u, h):
        f = self.fmu
        y = np.empty((len(u), len(self.out_refs)))
        y[0] = self._get(self.out_refs, self.out_type)
        for k in range(len(u) - 1):
            self._set(self.in_refs, self.in_type, u[k])
            status = f.doStep(currentCommunicationPoint=k * h, communicationStepSize=h)
            if self.b.version == 3 and status[1]:
                raise FmuError(f"the FMU ended the simulation at t = {k * h:g} s "
                               f"(terminateSimulation)")
            y[k + 1] = self._get(self.out_refs, self.out_type)
        return y

    # model exchange ---------------------------------------------------------------------
    def _events(self):
        """The event iteration: (next event time or None); FmuError if the FMU stops."""
        f = self.fmu
        update = f.newDiscreteStates if self.b.version == 2 else f.updateDiscreteStates
        again, stop, next_time = True, False, None
        while again and not stop:
            again, stop, _, _, defined, when = update()
            next_time = when if defined else None
        if stop:
            raise FmuError("the FMU asked to terminate the simulation")
        return next_time

    def _integrate(self, u, h):
        from fmpy.sundials import CVodeSolver

        f, md, v2 = self.fmu, self.b.md, self.b.version == 2
        next_event = self._events()
        f.enterContinuousTimeMode()
        solver = CVodeSolver(
            nx=md.numberOfContinuousStates, nz=md.numberOfEventIndicators,
            get_x=f.getContinuousStates, set_x=f.setContinuousStates,
            get_dx=f.getDerivatives if v2 else f.getContinuousStateDerivatives,
            get_z=f.getEventIndicators, get_nominals=f.getNominalsOfContinuousStates,
            set_time=f.setTime, input=_NoInput(), startTime=0.0, maxStep=h,
            relativeTolerance=self.tolerance)
        completed = md.modelExchange.needsCompletedIntegratorStep
        y = np.empty((len(u), len(self.out_refs)))
        y[0] = self._get(self.out_refs, self.out_type)
        t = 0.0
        try:
            for k in range(len(u) - 1):
                end = (k + 1) * h
                if k > 0 and np.any(u[k] != u[k - 1]):      # the hold jumps: restart CVode
                    self._set(self.in_refs, self.in_type, u[k])
                    solver.reset(t)
                while not _close(t, end):
                    target = end if next_event is None or next_event >= end or \
                        _close(next_event, end) else next_event
                    state_event, _, t = solver.step(t, target)
                    f.setTime(t)
                    step_event = False
                    if completed:
                        step_event, stop = f.completedIntegratorStep()
                        if stop:
                            raise FmuError(f"the FMU asked to terminate at t = {t:g} s")
                    time_event = next_event is not None and _close(t, next_event)
                    if state_event or step_event or time_event:
                        f.enterEventMode()
                        next_event = self._events()
                        f.enterContinuousTimeMode()
                        solver.reset(t)
                t = end
                y[k + 1] = self._get(self.out_refs, self.out_type)
        finally:
            del solver
        return y


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)


def _one_type(channels) -> str:
    types = {t for _, t in channels}
    if len(types) > 1:
        raise FmuError(f"channels of mixed real types ({', '.join(sorted(types))}): map "
                       f"them to variables of one type")
    return types.pop() if types else "Float64"


def _free(fmu, directory) -> None:
    try:
        fmu.terminate()
    except Exception:  # noqa: BLE001 - a process leaving: nothing to tell
        pass
    try:
        fmu.freeInstance()
    except Exception:  # noqa: BLE001
        pass
    shutil.rmtree(directory, ignore_errors=True)


# --- the step test -----------------------------------------------------------------------
def step_input(binding: Binding, n: int) -> np.ndarray:
    """A step at t = 0 on every input: 1 in the input's units, moved into its [min, max]."""
    levels = []
    for lo, hi in binding.ranges:
        a = 1.0
        if hi is not None and a > hi:
            a = hi if lo is None or hi > 0 else 0.5 * (lo + hi)
        if lo is not None and a < lo:
            a = lo
        levels.append(a)
    return np.tile(np.asarray(levels, float), (n, 1))


def step_difference(instance: Instance, h: float, n: int) -> tuple[float, int]:
    """(the largest difference between the step responses at h and at h/2 over n samples,
    relative to the response's peak; the output index where it is)."""
    u = step_input(instance.b, n)
    coarse = instance.run(u, h)
    fine = instance.run(np.repeat(u, 2, axis=0)[:2 * n - 1], h / 2)[::2]
    scale = np.maximum(np.abs(fine).max(axis=0), 1e-300)
    rel = np.abs(coarse - fine).max(axis=0) / scale
    if not np.all(np.isfinite(rel)):
        return math.inf, int(np.argmin(np.isfinite(rel)))
    j = int(np.argmax(rel))
    return float(rel[j]), j


def step_warnings(machine, h: float, samples: int) -> list[str]:
    """Warnings about the FMU's own step against the grid's h (see the module's
    docstring)."""
    spec, b = machine.spec, machine.binding
    stated = getattr(b.md.defaultExperiment, "stepSize", None) if b.md.defaultExperiment \
        else None
    stated = _number(stated)
    said = f" (its DefaultExperiment stepSize is {stated:g} s)" if stated else ""
    if b.interface != "co-simulation" or spec.step_tolerance is None:
        if b.interface == "co-simulation" and stated and stated > h * (1 + 1e-9):
            return [f"plant.path: the FMU's DefaultExperiment stepSize {stated:g} s is "
                    f"coarser than the grid's h = {h:g} s (no step test: "
                    f"plant.step_tolerance is null)"]
        return []
    n = max(2, min(samples, STEP_SAMPLES))
    instance = machine.instance()
    try:
        rel, j = step_difference(instance, h, n)
    except Exception as exc:  # noqa: BLE001 - the FMU's own failure, said as a warning
        return [f"plant.path: the step test at h = {h:g} s and h/2 failed: "
                f"{type(exc).__name__}: {exc}"]
    finally:      # the trials get an instance of their own: some FMUs reset poorly
        machine.drop_instance()
    if rel <= spec.step_tolerance:
        return []
    channel = spec.outputs[j]
    return [f"plant.path: the FMU's step responses at h = {h:g} s and at h/2 differ by "
            f"{rel:.3g} of their peak (channel {channel}, first {n} samples; "
            f"plant.step_tolerance = {spec.step_tolerance:g}): its own solver's step is "
            f"tied to the communication step{said} and no finer than the grid, so ILC "
            f"learns the solver's error too; export the FMU with a finer or a variable "
            f"step, or use its model-exchange interface (plant.interface: model-exchange)"]


def fmu_trial(exp, i, drive):
    """Trial i on the FMU: (trial data, what the law sees, the measured outputs)."""
    from .trial import LoggedTrial, measured

    machine, plant = exp.machine, exp.plant
    instance = machine.instance()
    u = np.asarray(drive, float)[:, :plant.nu]
    try:
        y = instance.run(u, exp.engine.h)
    except Exception as exc:
        if isinstance(exc, FmuError):
            raise
        raise FmuError(f"trial {i}: the FMU failed: {type(exc).__name__}: {exc}") from None
    data = LoggedTrial(u, exp)
    data.completed, data.ok = len(exp.t), bool(np.all(np.isfinite(y)))
    if not data.ok:
        return data, None, None
    return data, measured(exp, y), y

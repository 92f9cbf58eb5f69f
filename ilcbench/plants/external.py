"""Plants that run outside ilcbench: a machine (``external``) and a program run per trial
(``command``).

ilcbench does not simulate these; it learns from what they log. Their channels are declared
(``inputs``, ``outputs``, ``units``); ``model`` is optional and is any plant spec ilcbench can
simulate: the model-based laws, ``ilcbench check``, the safety gates' output prediction and
a rehearsal use it. A ``command`` or ``fmu`` plant's every trial passes the spec's safety
gates before it runs (:meth:`External.trial`), as a session's next input does. With a
model the experiment is built on the model (its channels must be the declared ones: a
linear, transfer-function or state-space model takes the declared names; another must
already have them); without one, on a stand-in that only names the channels (no dynamics:
a law that needs a model says so).

    plant:
      kind: external
      inputs: [u]
      outputs: [y]
      units: {u: V, y: mm}
      model: {kind: transfer_function, num: [25], den: [1, 7, 25], h: 0.01}

"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import Field

from ..errors import Invalid
from ..jit import inlined
from ..spec.model import PlantSpec, StrictModel
from .base import PLANTS, Plant


@inlined
def hold_rhs(t, x, u, p, inertia, bias, A, h, out):
    """The stand-in's map x_{k+1} = 0: it has no dynamics (its outputs come from logs)."""
    for i in range(out.shape[0]):
        out[i] = 0.0


class Rehearsal(StrictModel):
    """How ``ilcbench session rehearse`` fakes the machine: the plant simulated as the
    machine and how its logs look (their own clock, rate, delay and noise)."""

    plant: dict[str, Any] | None = Field(None, description="the plant simulated as the "
                                         "machine (default: the model)")
    rate: float = Field(1000.0, gt=0, description="the log's sample rate [Hz]")
    delay: float = Field(0.0, ge=0, description="transport delay of the output [s]")
    clock_offset: float = Field(0.25, description="the log clock's time at the trial's start "
                                                  "[s]")
    jitter: float = Field(0.0, ge=0, description="time-stamp jitter, uniform +- [s]")
    noise: float = Field(0.0, ge=0, description="output noise, uniform +- bound")
    lead: float = Field(0.05, ge=0, description="seconds logged before the trial starts")
    log_input: bool = Field(True, description="the log carries the input applied beside the "
                            "outputs")
    tail: float = Field(0.05, ge=0, description="seconds logged after it ends")
    format: Literal["csv", "parquet", "hdf5"] = "csv"


class LogSettings(StrictModel):
    """What the lab says about its logs' clock (``ilcbench session record``'s options
    override it): where the trial starts on the log's clock, and a lag to remove."""

    time: str | None = Field(None, description="the time column (default: t, time, time_s "
                             "or timestamp)")
    trigger: str | None = Field(None, description="a trigger column: the trial starts at its "
                                "first sample past half its range")
    start: str | None = Field(None, description="a column holding the trial's start time on "
                              "the log's clock (its first value)")
    starts_with_trial: bool = Field(False, description="the log's first sample is the "
                                    "trial's start")
    lag: float = Field(0.0, ge=0, description="a measurement lag of the logging chain (not "
                       "of the plant) removed from the outputs [s]")


class ExternalSpec(PlantSpec):
    inputs: list[str] = Field(min_length=1, description="input channel names, in order")
    outputs: list[str] = Field(min_length=1, description="output channel names, in order")
    units: dict[str, str] = Field(default_factory=dict, description="channel -> unit")
    model: dict[str, Any] | None = Field(  # type: ignore[assignment]
        None, description="a plant spec ilcbench can simulate: the model of the machine")
    log: LogSettings = Field(default_factory=LogSettings)
    rehearsal: Rehearsal = Field(default_factory=Rehearsal)


class CommandSpec(ExternalSpec):
    run: list[str] = Field(min_length=1, description="the program per trial and its "
                           "arguments; {input}, {output} and {trial} are replaced")
    timeout: float = Field(600.0, gt=0, description="seconds a trial may take")
    log_format: Literal["csv", "parquet", "hdf5"] = Field(
        "csv", description="what the program writes at {output}")
    cwd: str | None = Field(None, description="where the program runs (default: the spec "
                                              "file's directory)")


_EXAMPLE = {
    "plant": {"kind": "external", "inputs": ["u"], "outputs": ["y"],
              "model": {"kind": "linear", "time": "discrete", "A": [[0.6, 0.1], [-0.1, 0.6]],
                        "B": [[0.2], [0.1]], "C": [[1.0, 0.0]]}},
    "reference": {"kind": "expression", "position": ["sin(pi*t)**2"]},
    "grid": {"T": 1.0, "h": 0.05}}


@PLANTS.register("external", example=_EXAMPLE)
class External(Plant):
    title = "a machine outside ilcbench: trials are run there and logged (ilcbench session)"
    source = "ILC on a real machine: the rig, an FMU, a lab script"
    Spec = ExternalSpec
    DEFAULT_MODEL_SET = None
    time = "discrete"
    runs_outside = True
    runs_program = False            # a Command: ilcbench runs each trial itself
    rhs = staticmethod(hold_rhs)

    def __init__(self, spec: ExternalSpec):
        self.spec = spec
        problems = []
        for field in ("inputs", "outputs"):
            names = getattr(spec, field)
            if len(set(names)) != len(names):
                problems.append(((field,), f"a name is given twice: {names}"))
        unknown = sorted(set(spec.units) - set(spec.inputs) - set(spec.outputs))
        if unknown:
            problems.append((("units", unknown[0]), f"not a declared channel (channels: "
                             f"{', '.join(spec.inputs + spec.outputs)})"))
        if problems:
            raise Invalid(*problems)
        self.input_names = tuple(spec.inputs)
        self.position_names = tuple(spec.outputs)
        self.state_names = tuple(f"{name}_state" for name in spec.outputs)
        self.layout = tuple((name, i, 0) for i, name in enumerate(spec.outputs))
        self.units = dict(spec.units)
        self.PARAMETER_SETS = {"standard": {}}
        self.model_set_name = "standard"
        self.true_values = self.model_values = {}
        self.p_true = self.p_model = np.zeros(1)
        self.model = None if spec.model is None else self.model_plant(spec.model)
        self._check_section()

    def resolved_spec(self):
        """The section as given: its ``model`` is a plant spec, not a parameter set."""
        return self.spec

    def grid_warnings(self, grid) -> list[str]:
        """Warnings about running this machine on ``grid`` (the build adds them to the
        run's): none here; an FMU tests its own step against the grid's."""
        return []

    def keep_records(self, exp, run_dir) -> None:
        """Where a run keeps its trials' files: the run writer's call with its directory at
        the run's start and with None at its end. Nothing here; a command plant keeps each
        trial's input, log and record (:func:`ilcbench.machine.command.attach_records`)."""

    def trial(self, exp, i, drive):
        """Trial i of a plant ilcbench runs (``runs_program``): the drive passes the safety
        gates first, here, for every such kind (:class:`~ilcbench.machine.gates.Guard`:
        clipped where a gate clips; refused, never sent, where one refuses), then
        :meth:`_trial_impl` runs it, and its measured output is refused if not plausible,
        before the law learns from it. (data, what the law sees, the measured outputs)."""
        if exp.spec.safety is None:
            return self._trial_impl(exp, i, drive)
        from ..machine.gates import Guard

        guard = getattr(self, "_guard", None)
        if guard is None or guard.exp is not exp or i == 0:      # a new run
            guard = self._guard = Guard(exp)
        data, m, y = self._trial_impl(exp, i, guard.input(i, drive))
        guard.output(i, m, y)
        return data, m, y

    def _trial_impl(self, exp, i, drive):
        """Run trial i with a drive that passed the gates; a session's machine has none."""
        raise NotImplementedError(f"plant kind '{self.kind}': its trials run outside "
                                  f"ilcbench (ilcbench session)")

    def bind_files(self, base_dir) -> None:
        """Where the spec file is (relative paths of the section resolve there)."""
        self.base_dir = base_dir

    def model_plant(self, data: dict):
        """The model as a plant, its channels the declared ones (Invalid at ``model``)."""
        from pydantic import ValidationError

        if not isinstance(data, dict) or "kind" not in data:
            raise Invalid.at("model", "a plant spec with 'kind:' (e.g. {kind: linear, ...})")
        try:
            cls = PLANTS.get(str(data["kind"]))
        except KeyError as exc:
            raise Invalid.at(("model", "kind"), exc.args[0]) from None
        if getattr(cls, "runs_outside", False):
            raise Invalid.at(("model", "kind"), "a model must be a plant ilcbench simulates")
        data = dict(data)
        if "inputs" in cls.Spec.model_fields:
            data.setdefault("inputs", list(self.spec.inputs))
            data.setdefault("outputs", list(self.spec.outputs))
            data.setdefault("units", dict(self.spec.units))
        try:
            plant = cls(cls.Spec.model_validate(data))
        except ValidationError as exc:
            raise Invalid(*[(("model", *err["loc"]), err["msg"]) for err in exc.errors()]) \
                from None
        except Invalid as exc:
            raise Invalid(*exc.within("model")) from None
        for field, names in (("inputs", plant.input_names), ("outputs", plant.output_names)):
            declared = tuple(getattr(self.spec, field))
            if tuple(names) != declared:
                raise Invalid.at(field, f"the model's {field} are {list(names)}, the declared "
                                        f"{list(declared)}: declare the model's names")
        return plant


# the example's "rig": the linear example plant x+ = A x + B u, y = x1, in plain Python
_SCRIPT = ("import csv, sys\n"
           "rows = list(csv.DictReader(open(sys.argv[1])))\n"
           "x1 = x2 = 0.0\n"
           "with open(sys.argv[2], 'w') as f:\n"
           "    f.write('time,u,y\\n')\n"
           "    for r in rows:\n"
           "        u = float(r['u'])\n"
           "        f.write(f\"{r['t']},{u!r},{x1!r}\\n\")\n"
           "        x1, x2 = 0.6 * x1 + 0.1 * x2 + 0.2 * u, -0.1 * x1 + 0.6 * x2 + 0.1 * u\n")


@PLANTS.register("command", example={
    "plant": {"kind": "command", "inputs": ["u"], "outputs": ["y"],
              "run": ["{python}", "-c", _SCRIPT, "{input}", "{output}"],
              "model": _EXAMPLE["plant"]["model"]},
    "reference": _EXAMPLE["reference"], "grid": _EXAMPLE["grid"]})
class Command(External):
    """A program run per trial: ilcbench writes the input file, runs the program, reads its
    log through the machine's ingest path (:mod:`ilcbench.machine.command`). ``{python}``
    in ``run`` is the interpreter running ilcbench."""

    title = "a program run per trial (a rig script, an external simulator)"
    source = "ILC on a real machine: trials run by a program ilcbench starts"
    Spec = CommandSpec
    runs_program = True

    def keep_records(self, exp, run_dir) -> None:
        from ..machine.command import attach_records, detach_records

        if run_dir is None:
            detach_records(exp)
        else:
            attach_records(exp, run_dir)

    def resolved_spec(self):
        """The section with the directory the program runs in, absolute (a sweep's workers
        get the spec as data)."""
        return self.spec.model_copy(update={"cwd": str(self.cwd)})

    @property
    def cwd(self):
        from pathlib import Path

        return Path(self.spec.cwd or getattr(self, "base_dir", ".")).resolve()

    def _trial_impl(self, exp, i, drive):
        from ..machine.command import program_trial

        return program_trial(exp, i, drive)


class FmuSpec(ExternalSpec):
    path: str = Field(description="the FMU file (relative to the spec file)")
    variables: dict[str, str] = Field(default_factory=dict, description="channel -> the FMU "
                                      "variable's name, where they differ")
    start: dict[str, float] = Field(default_factory=dict, description="start values of the "
                                    "FMU's parameters (the machine's parameter set)")
    interface: Literal["auto", "co-simulation", "model-exchange"] = Field(
        "auto", description="which of the FMU's interfaces runs it (auto: co-simulation if "
        "it has one, else model exchange)")
    tolerance: float = Field(1e-8, gt=0, lt=1, description="model exchange: CVode's relative "
                             "tolerance")
    step_tolerance: float | None = Field(
        1e-3, gt=0, description="co-simulation: warn where the step responses at h and at "
        "h/2 differ by more than this, relative to their peak (null: no step test)")


# what `ilcbench list plant fmu` shows: the section needs an FMU file, so it is not a
# registered example (the tests run every registered example on every law)
_FMU_EXAMPLE = {
    "plant": {"kind": "fmu", "path": "servo.fmu", "inputs": ["u"], "outputs": ["y"],
              "variables": {"u": "force", "y": "pos"}, "start": {"K": 27.5},
              "model": {"kind": "transfer_function", "num": [25.0], "den": [1.0, 7.0, 25.0],
                        "h": 0.01}},
    "reference": _EXAMPLE["reference"], "grid": {"T": 2.0, "h": 0.01}}


@PLANTS.register("fmu", example=None)
class Fmu(External):
    """An FMI 2 or FMI 3 FMU, co-simulation or model exchange (Modelica, Simulink, 20-sim,
    PythonFMU ...) through FMPy: checked against its model description when bound,
    instantiated once, reset before each trial; each input held over a sample
    (:mod:`ilcbench.machine.fmu`)."""

    title = "an FMU (FMI 2 or 3, co-simulation or model exchange) run by FMPy, reset per trial"
    source = "plants exported from Modelica, Simulink, 20-sim, PythonFMU"
    Spec = FmuSpec
    runs_program = True
    listed_example = _FMU_EXAMPLE

    def resolved_spec(self):
        return self.spec.model_copy(update={"path": str(self.file)})

    def bind_files(self, base_dir) -> None:
        """The FMU found and checked against the spec (:func:`ilcbench.machine.fmu.check`):
        every problem an Invalid located in the section."""
        from ..machine.fmu import check

        super().bind_files(base_dir)
        if not self.file.is_file():
            raise Invalid.at("path", f"no FMU at {self.file}")
        self.binding, problems = check(self.spec, self.file)
        if problems:
            raise Invalid(*problems)
        self._grid_warnings = {}

    def instance(self):
        """The FMU instantiated (once per experiment; reset by every run)."""
        from ..machine.fmu import Instance

        if getattr(self, "_instance", None) is None:
            self._instance = Instance(self.binding, self.file, self.spec.tolerance)
        return self._instance

    def drop_instance(self) -> None:
        """Free the instance now (not from the garbage collector, where some FMUs' own
        interpreters crash): the next trial instantiates anew."""
        instance, self._instance = getattr(self, "_instance", None), None
        if instance is not None:
            instance.free()

    def grid_warnings(self, grid) -> list[str]:
        """The step test against the grid's h (:func:`ilcbench.machine.fmu.step_warnings`),
        once per h."""
        from ..machine.fmu import step_warnings

        key = (grid.dt, grid.n)
        if key not in self._grid_warnings:
            self._grid_warnings[key] = step_warnings(self, grid.dt, grid.n)
        return self._grid_warnings[key]

    @property
    def file(self):
        from pathlib import Path

        path = Path(self.spec.path)
        return (path if path.is_absolute() else Path(getattr(self, "base_dir", ".")) / path) \
            .resolve()

    def _trial_impl(self, exp, i, drive):
        from ..machine.fmu import fmu_trial

        return fmu_trial(exp, i, drive)

"""FMU plants (``plant.kind: fmu``): an FMI 2 co-simulation FMU run by FMPy.

The FMU is instantiated once per experiment and reset before every trial (so a sweep's
worker or a long study pays the instantiation once); the parameters' start values
(``plant.start``) are set before initialisation; each sample's input is held over the
communication step h = grid.h (a zero-order hold, as a digital controller drives a plant),
and the outputs are read at every sample. Channels map to FMU variables by name, or
through ``plant.variables``. With ``plant.model`` the model-based laws and ``check`` use
that model; the FMU is the plant.
"""

from __future__ import annotations

import weakref

import numpy as np


class FmuError(Exception):
    """The FMU cannot be loaded or run; the message says why."""


class Instance:
    """One FMU instance: (value references of the inputs and outputs, the FMPy slave)."""

    def __init__(self, machine, inputs, outputs):
        try:
            from fmpy import extract, read_model_description
            from fmpy.fmi2 import FMU2Slave
        except ImportError:
            raise FmuError("plant kind fmu needs FMPy: pip install 'ilcbench[fmu]'") from None
        path = machine.file
        if not path.exists():
            raise FmuError(f"{path}: no such FMU")
        try:
            md = read_model_description(str(path))
        except Exception as exc:  # noqa: BLE001 - FMPy's complaint about the file
            raise FmuError(f"{path}: not an FMU FMPy can read ({exc})") from None
        if md.coSimulation is None or not str(md.fmiVersion).startswith("2"):
            raise FmuError(f"{path}: an FMI 2 co-simulation FMU is needed (this one: FMI "
                           f"{md.fmiVersion}, co-simulation "
                           f"{'yes' if md.coSimulation else 'no'})")
        refs = {v.name: v.valueReference for v in md.modelVariables}
        names = machine.spec.variables

        def ref(channel):
            name = names.get(channel, channel)
            if name not in refs:
                from ..registry import suggest

                raise FmuError(f"{path}: no variable '{name}' for channel '{channel}'"
                               f"{suggest(name, refs)}; its variables: {', '.join(refs)}")
            return refs[name]

        self.inputs = [ref(c) for c in inputs]
        self.outputs = [ref(c) for c in outputs]
        self.start = [(refs[k], float(v)) for k, v in machine.spec.start.items()
                      if k in refs]
        missing = sorted(set(machine.spec.start) - set(refs))
        if missing:
            raise FmuError(f"{path}: plant.start names '{missing[0]}', not a variable of "
                           f"the FMU")
        self.dir = extract(str(path))
        self.slave = FMU2Slave(guid=md.guid, unzipDirectory=self.dir,
                               modelIdentifier=md.coSimulation.modelIdentifier,
                               instanceName="ilcbench")
        self.slave.instantiate()
        self.fresh = True
        weakref.finalize(self, _free, self.slave, self.dir)

    def run(self, u: np.ndarray, h: float) -> np.ndarray:
        """One trial from the FMU's initial state: the outputs at every sample."""
        s = self.slave
        if not self.fresh:
            s.reset()
        self.fresh = False
        if self.start:
            s.setReal([r for r, _ in self.start], [v for _, v in self.start])
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.setReal(self.inputs, list(u[0]))
        s.exitInitializationMode()
        y = np.empty((len(u), len(self.outputs)))
        y[0] = s.getReal(self.outputs)
        for k in range(len(u) - 1):
            s.setReal(self.inputs, list(u[k]))
            s.doStep(currentCommunicationPoint=k * h, communicationStepSize=h)
            y[k + 1] = s.getReal(self.outputs)
        return y


def _free(slave, directory) -> None:
    import shutil

    try:
        slave.terminate()
        slave.freeInstance()
    except Exception:  # noqa: BLE001 - a process leaving: nothing to tell
        pass
    shutil.rmtree(directory, ignore_errors=True)


def fmu_trial(exp, i, drive):
    """Trial i on the FMU: (trial data, what the law sees, the measured outputs)."""
    from .trial import LoggedTrial, measured

    machine, plant = exp.machine, exp.plant
    instance = getattr(machine, "_instance", None)
    if instance is None:
        instance = machine._instance = Instance(machine, list(plant.input_names),
                                                list(plant.output_names))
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

"""A session's learning step, without files: a logged trial onto the grid and measured
(:func:`measure`), and the next input learned from an accepted trial and passed through the
gates (:func:`learn`, :func:`first_input`). The session (:mod:`.session`) keeps the files
and the ledger around these; nothing here reads or writes the session directory.

The next input is the law's update of the input sent in the basis trial and the error
measured then, u_{k+1} = law(u_j, e_j), gated: clipped where a gate clips, refused
(:class:`~ilcbench.machine.gates.GateRefused`) where one refuses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .gates import Gated, GateRefused, apply
from .ingest import Aligned, Clock, Log, ingest
from .trial import LoggedTrial, measured


@dataclass
class Measurement:
    """A logged trial as the session keeps it: on the grid, measured, its metrics row."""

    aligned: Aligned
    y: np.ndarray                     # (N+1, ny) the machine's outputs at t0 + t_k
    row: dict                         # metrics.csv's row (max_error, rms_error, ...)
    implausible: str                  # why the outputs cannot be believed, or ''
    predicted: np.ndarray | None      # the model's outputs for the input sent, if a model


def has_model(exp) -> bool:
    return exp.machine is not None and exp.machine.model is not None


def simulate_model(exp, u: np.ndarray) -> np.ndarray:
    """The model's outputs for the input u (noise-free, from the nominal initial state):
    what the output gate predicts with (:func:`~ilcbench.machine.gates.model_outputs`)."""
    from .gates import model_outputs

    return model_outputs(exp, _drive(exp, u))


def clock(exp, align: str | None = None, trigger: str | None = None,
          t0: float | None = None) -> Clock:
    """The log clock's settings: the spec's ``plant.log`` with a command's options over."""
    settings = getattr(exp.machine.spec, "log", None) if exp.machine is not None else None
    return Clock.of(settings, align, trigger, t0)


def rest(exp) -> np.ndarray:
    """The input before a trial (``safety.rest``, default 0), per input channel."""
    from .gates import per_channel

    safety = exp.spec.safety
    names = list(exp.plant.input_names)
    if safety is None or getattr(safety, "rest", None) is None:
        return np.zeros(len(names))
    return per_channel(safety.rest, names, "rest")


def measure(exp, log: Log, k: int, sent: np.ndarray, log_clock: Clock,
            previous: list | None = None, force: bool = False) -> Measurement:
    """Trial k's log onto the grid (the trial's start from the log's own clock), and what
    the law and the metrics see of it; ``previous``: (name, input) of the inputs sent in
    the trials before (named if the log holds one instead of ``sent``); ``force``: record
    a logged input that is not ``sent``, noted. The outputs' plausibility is judged on the raw log's
    samples over the trial, before any filter."""
    from .gates import check_measured

    plant = exp.plant
    predicted = simulate_model(exp, sent) if has_model(exp) else None
    got = ingest(log, exp.t, list(plant.output_names), list(plant.input_names), plant.units,
                 sent=sent, clock=log_clock, predicted=predicted,
                 hold=exp.law.interpolation == "hold", rest=rest(exp), previous=previous,
                 force=force)
    m = measured(exp, got.y)
    row = exp.record(k, LoggedTrial(sent, exp), m, got.y).row
    start = got.t0 + got.lag
    window = (log.t >= start - 1e-12) & (log.t <= start + float(exp.t[-1]) + 1e-12)
    raw = np.column_stack([log.columns[c][window] for c in plant.output_names])
    implausible = check_measured(exp.spec.safety, raw, list(plant.output_names))
    if implausible:
        implausible += " (judged on the raw log's samples over the trial, counted from its start)"
    return Measurement(got, got.y, row, implausible, predicted)


def learn(exp, y: np.ndarray, sent: np.ndarray, errors: tuple[float, float | None],
          force: bool = False, model_sent: np.ndarray | None = None) -> Gated:
    """The next input learned from a trial that sent ``sent`` and measured ``y``, gated;
    ``errors``: (that trial's e^max, the e^max of the accepted trial before it, or None:
    no growth guard); ``model_sent``: the model's response to ``sent``, if simulated."""
    from ..laws.base import NonFiniteUpdate

    try:
        drive = exp.law.update(_drive(exp, sent), measured(exp, y))[:, :exp.plant.nu]
    except NonFiniteUpdate as exc:      # nothing to send: refused as a gate refuses
        raise GateRefused(f"the learning law's update is not finite ({exc}): the next input "
                          f"is refused", [{"gate": "finite", "action": "refused",
                                           "text": f"the law's update is not finite: {exc}"}]) \
            from None
    predict = None
    if has_model(exp):
        def predict(u):        # the measured output plus the model's response to the change
            base = model_sent if model_sent is not None else simulate_model(exp, sent)
            return y + simulate_model(exp, u) - base
    return apply(exp.spec.safety, drive, sent, exp.engine.h, list(exp.plant.input_names),
                 list(exp.plant.output_names), errors, predict, force)


def first_input(exp) -> Gated:
    """The law's first input u_0, gated as every input is (its change and rate counted from
    the rest value: nothing was sent before it)."""
    u0 = exp.law.initial_drive()[:, :exp.plant.nu]
    predict = (lambda u: simulate_model(exp, u)) if has_model(exp) else None
    return apply(exp.spec.safety, u0, None, exp.engine.h, list(exp.plant.input_names),
                 list(exp.plant.output_names), (0.0, None), predict, False)


def _drive(exp, u):
    return np.asarray(u, float).reshape(len(exp.t), exp.plant.nu)

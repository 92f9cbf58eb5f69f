"""Safety gates: what every input passes before it reaches a machine (the spec's ``safety:``
section, :class:`~ilcbench.spec.model.Safety`): a session's next input, and every trial of
a ``command`` or ``fmu`` plant in ``run``, ``sweep`` and ``tune`` (:class:`Guard`).

In order: the growth guard (the error of the trial just recorded grew more than ``growth``
times over the last accepted one: the learning is going wrong, refuse unless forced), then
per input channel the change from the input last sent ``max |u_{k+1} - u_k| <= change``
(from ``rest`` when nothing was sent yet), the rate ``|du/dt| <= rate`` (its first step is
the move from ``rest`` to u(0): a trial starts from rest), the amplitude ``|u| <= amplitude``,
and last, with a model, the predicted output ``|y| <= output`` (the model's response to the
change of input added to the output just measured: exact for a linear model and a
repeatable machine). A gate listed in ``safety.clip`` clips the input to its limit and
records how much; any other refuses. What clipping gives is checked against every gate
again: an input that breaks one is never sent. A measured output above ``plausible`` is not
believed (:func:`check_measured`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import IlcbenchError

INPUT_LIMITS = ("amplitude", "rate", "change", "rest")     # one value per input channel
OUTPUT_LIMITS = ("output", "plausible")                    # one value per output channel


class GateRefused(IlcbenchError):
    """A gate refused the next input (exit 1); ``decisions`` says which and why."""

    exit_code = 1

    def __init__(self, message: str, decisions: list[dict]):
        super().__init__(message)
        self.decisions = decisions


@dataclass
class Gated:
    u: np.ndarray                                  # the input that passed (N+1, nu)
    decisions: list[dict] = field(default_factory=list)

    @property
    def clipped(self) -> bool:
        return any(d["action"] == "clipped" for d in self.decisions)

    def summary(self) -> str:
        return "; ".join(d["text"] for d in self.decisions) or "every gate passed"


class _Bad(Exception):
    """A limit that does not fit the channels: (where in the field, what is wrong)."""

    def __init__(self, loc: tuple, message: str):
        super().__init__(message)
        self.loc, self.message = loc, message


def _values(limit, names: list[str], default: float) -> np.ndarray:
    if limit is None:
        return np.full(len(names), default)
    if isinstance(limit, dict):
        unknown = [k for k in limit if k not in names]
        if unknown:
            raise _Bad((unknown[0],), f"'{unknown[0]}' is not a channel (channels: "
                                      f"{', '.join(names)})")
        return np.array([float(limit.get(n, default)) for n in names])
    values = np.full(len(names), float(limit)) if np.ndim(limit) == 0 \
        else np.asarray(limit, float)
    if values.shape != (len(names),):
        raise _Bad((), f"expected one value or {len(names)} (one per channel: "
                       f"{', '.join(names)}), got {values.size}")
    return values


def per_channel(limit, names: list[str], what: str, default: float = np.inf) -> np.ndarray:
    """A limit as one value per channel (a number, a list in channel order, a mapping);
    ``default`` where none is given (no limit, or ``rest``'s 0)."""
    from ..errors import UsageError

    try:
        return _values(limit, names, default)
    except _Bad as exc:
        raise UsageError(f"safety.{what}: {exc.message}") from None


def problems(safety, inputs: list[str], outputs: list[str], has_model: bool) \
        -> list[tuple[tuple, str]]:
    """Every problem of the safety section against the plant, each (where in the section,
    what): limits naming real channels in the right number, a rest value inside the
    amplitude limit (clipping to the limit would move it off rest), a model for the output
    gate. ``ilcbench validate`` reports them as ``file:line: safety.FIELD: ...``."""
    found = []
    if safety is None:
        return found
    values = {}
    for name in INPUT_LIMITS + OUTPUT_LIMITS:
        names = inputs if name in INPUT_LIMITS else outputs
        try:
            values[name] = _values(getattr(safety, name, None), names,
                                   0.0 if name == "rest" else np.inf)
        except _Bad as exc:
            found.append(((name, *exc.loc), exc.message))
    if "rest" in values and "amplitude" in values:
        beyond = np.abs(values["rest"]) > values["amplitude"]
        if beyond.any():
            j = int(np.argmax(beyond))
            found.append((("rest",), f"{inputs[j]} rests at {values['rest'][j]:g}, beyond "
                          f"its amplitude limit {values['amplitude'][j]:g}"))
    if safety.output is not None and not has_model:
        found.append((("output",), "needs a model of the machine (plant.model) to predict "
                                   "the next trial's output"))
    return found


def check(safety, inputs: list[str], outputs: list[str], has_model: bool) -> None:
    """The safety section against the plant, before the first trial (UsageError with the
    first of :func:`problems`)."""
    from ..errors import UsageError

    for loc, message in problems(safety, inputs, outputs, has_model):
        if loc == ("output",) and message.startswith("needs a model"):
            raise UsageError(f"safety.output {message}")
        raise UsageError(f"safety.{loc[0]}: {message}")


# what to do about a refusal that the same input would meet again at every trial
HINTS = {name: f" (the same input meets it again: lower the law's gain or its learning "
               f"filter's cutoff, raise safety.{name}, or let the gate clip: safety.clip)"
         for name in ("change", "rate", "amplitude")}
HINTS["output"] = (" (the same input meets it again: lower the law's gain or its learning "
                   "filter's cutoff, or raise safety.output)")


def at_build(safety, machine) -> list[str]:
    """The spec's check of its safety section (:func:`~ilcbench.simulation.experiment.build`):
    for a command or FMU plant, :class:`~ilcbench.errors.Invalid` with every problem
    (located in the section); for a simulated plant the warning that ``run`` does not gate
    it. A session's machine (``kind: external``) is checked the same way, so that
    ``validate`` says what ``session start`` would refuse."""
    from ..errors import Invalid

    if safety is None:
        return []
    if machine is None:
        return ["safety: a simulated plant's trials are not gated (the gates guard what "
                "reaches a machine: `ilcbench session`, plant kinds command and fmu); "
                "`run`, `sweep` and `tune` ignore the section here"]
    found = problems(safety, list(machine.input_names), list(machine.output_names),
                     machine.model is not None)
    if found:
        raise Invalid(*found)
    return []


def rate_limited(u: np.ndarray, limit: np.ndarray, h: float, start=None) -> np.ndarray:
    """u with each step |u_{k+1} - u_k| <= limit h, following u as closely as the limit
    lets it (forward from the first sample; with ``start``, the rest value before it, from
    that)."""
    out = u.copy()
    step = limit * h
    if start is not None:
        out[0] = np.clip(out[0], start - step, start + step)
    for k in range(1, len(out)):
        out[k] = np.clip(out[k], out[k - 1] - step, out[k - 1] + step)
    return out


def _slopes(u: np.ndarray, rest: np.ndarray, h: float) -> np.ndarray:
    """|du/dt| per sample and channel, the first the move from rest to u(0)."""
    return np.abs(np.diff(np.vstack([rest[None, :], u]), axis=0)) / h


def _growth(safety, errors, force: bool, decisions: list) -> None:
    """The growth guard: e^max grew more than ``growth`` times over the last accepted
    trial (refused unless forced)."""
    now, before = errors
    if safety.growth is None or before is None or not before > 0 or \
            not now > safety.growth * before:
        return
    text = (f"growth guard: e^max grew {now / before:.3g}x ({before:.4g} -> {now:.4g}), "
            f"more than the limit {safety.growth:g}x")
    if not force:
        decisions.append({"gate": "growth", "action": "refused", "text": text})
        raise GateRefused(text + "; the learning may be diverging: the next input is "
                          "refused (record a new trial, reject this one, or --force)",
                          decisions)
    decisions.append({"gate": "growth", "action": "forced", "text": text + " (--force)"})


def apply(safety, u_next: np.ndarray, u_last: np.ndarray | None, h: float,
          inputs: list[str], outputs: list[str], errors: tuple[float, float | None],
          predict=None, force: bool = False) -> Gated:
    """Pass ``u_next`` through the gates; :class:`GateRefused` if one refuses.

    ``u_last``: the input sent before, or None when nothing was (the change is then
    measured from ``safety.rest``); ``errors``: (e^max of the trial just recorded, of the
    last accepted before it or None); ``predict(u) -> y``: the model's prediction of the
    next trial's outputs, or None."""
    decisions: list[dict] = []
    if safety is None:
        return Gated(u_next, decisions)
    clip = set(safety.clip)
    u = np.array(u_next, dtype=float)
    rest = per_channel(getattr(safety, "rest", 0.0), inputs, "rest", default=0.0)
    first = u_last is None
    base = np.broadcast_to(rest, u.shape) if first else np.asarray(u_last, float)
    _growth(safety, errors, force, decisions)

    def where(name: str, k: int, j: int) -> str:
        if name == "change" and first:
            return f" (at t = {k * h:.4g} s, from rest {rest[j]:g}: nothing was sent before)"
        if name == "rate" and k == 0:
            return f" (at t = 0, the step from rest {rest[j]:g} to u(0) = {u[0, j]:.4g})"
        return f" (at t = {k * h:.4g} s)"

    def gate(name: str, excess: np.ndarray, fixed, limit: np.ndarray, unit: str):
        """``excess`` (samples, channels) over the limit; ``fixed()`` the clipped input."""
        nonlocal u
        peak = np.max(excess, axis=0)
        worst = int(np.argmax(peak))
        if peak[worst] <= 0:
            return
        k = int(np.argmax(excess[:, worst]))
        channel = inputs[worst]
        text = (f"{name}: {channel} exceeds {limit[worst]:g}{unit} by {peak[worst]:.4g}"
                + where(name, k, worst))
        if name in clip:
            clipped = fixed()
            moved = float(np.max(np.abs(clipped - u)))
            u = clipped
            decisions.append({"gate": name, "action": "clipped", "channel": channel,
                              "moved": moved,
                              "text": text + f"; clipped (by at most {moved:.4g})"})
            return
        decisions.append({"gate": name, "action": "refused", "channel": channel,
                          "text": text})
        raise GateRefused(text + "; the next input is refused" + HINTS[name], decisions)

    change = per_channel(safety.change, inputs, "change")
    rate = per_channel(safety.rate, inputs, "rate")
    amplitude = per_channel(safety.amplitude, inputs, "amplitude")
    gate("change", np.abs(u - base) - change,
         lambda: base + np.clip(u - base, -change, change), change, "")
    gate("rate", _slopes(u, rest, h) - rate, lambda: rate_limited(u, rate, h, rest), rate,
         "/s")
    gate("amplitude", np.abs(u) - amplitude, lambda: np.clip(u, -amplitude, amplitude),
         amplitude, "")
    if any(d["action"] == "clipped" for d in decisions):     # clipping one broke none
        for name, excess, limit in (
                ("change", np.abs(u - base) - change, change),
                ("rate", _slopes(u, rest, h) - rate, rate),
                ("amplitude", np.abs(u) - amplitude, amplitude)):
            over = np.argwhere(excess > 1e-9 * np.maximum(limit, 1.0))   # round-off aside
            if len(over):
                k, j = (int(v) for v in over[0])
                text = (f"{name}: the clipped input still exceeds {limit[j]:g} on "
                        f"{inputs[j]}" + where(name, k, j))
                decisions.append({"gate": name, "action": "refused", "channel": inputs[j],
                                  "text": text})
                raise GateRefused(text + "; the next input is refused", decisions)
    if safety.output is not None:
        lim = per_channel(safety.output, outputs, "output")
        if predict is None:
            from ..errors import UsageError

            raise UsageError("safety.output needs a model of the machine (plant.model)")
        y = predict(u)
        excess = np.max(np.abs(y), axis=0) - lim
        worst = int(np.argmax(excess))
        if excess[worst] > 0:
            text = (f"output: the model predicts |{outputs[worst]}| up to "
                    f"{np.max(np.abs(y[:, worst])):.4g}, above the limit {lim[worst]:g}")
            decisions.append({"gate": "output", "action": "refused",
                              "channel": outputs[worst], "text": text})
            raise GateRefused(text + "; the next input is refused" + HINTS["output"],
                              decisions)
    return Gated(u, decisions)


def check_measured(safety, y: np.ndarray, outputs: list[str], h: float | None = None) -> str:
    """'' if the measured outputs ``y`` (samples, channels) are plausible, else why not:
    the first sample where a channel is above ``safety.plausible`` (or not a number), its
    value and the limit. An output no machine could give is a sensor fault or a runaway:
    learning from it would teach the law a wrong step. ``h``: the sample interval, to say
    the time as well."""
    if safety is None or getattr(safety, "plausible", None) is None:
        return ""
    lim = per_channel(safety.plausible, outputs, "plausible")
    y = np.asarray(y, float).reshape(len(y), len(outputs))
    bad = ~(np.abs(y) <= lim)                 # NaN is not plausible either
    if not bad.any():
        return ""
    k, j = (int(v) for v in np.argwhere(bad)[0])
    at = f"sample {k}" + (f" (t = {k * h:.4g} s)" if h is not None else "")
    peak = float(np.nanmax(np.abs(y[:, j]))) if np.isfinite(y[:, j]).any() else np.nan
    value = y[k, j]
    what = (f"{outputs[j]} = {value:.4g} at {at}, above the plausible limit {lim[j]:g}"
            f" (peak |{outputs[j]}| {peak:.4g})" if np.isfinite(value)
            else f"{outputs[j]} is {value} at {at}")
    return f"plausible: {what}: not believed (a sensor fault or a runaway)"


class Guard:
    """The gates on the trials of a run (``command`` and ``fmu`` plants: ``run``, ``sweep``,
    ``tune``), as a session gates its next input: what was sent last, its measured output
    (where the output gate's prediction starts), the trials' e^max (the growth guard's) and
    the clips so far, noted once per gate in the experiment's warnings (``meta.json``, the
    end of ``ilcbench run``). A refusal is :class:`GateRefused`: the run ends ``failed``
    with its reason, the input unsent."""

    def __init__(self, exp):
        self.exp, self.safety = exp, exp.spec.safety
        self.sent = None            # the drive last sent (N+1, columns), its outputs,
        self.measured = None        # measured and as the model has them
        self.model_sent = None
        self.errors: list[float] = []      # e^max of the iterations (not of probes)
        self.clips: dict[str, dict] = {}

    def input(self, i, drive: np.ndarray) -> np.ndarray:
        """Trial i's drive through the gates (the input columns clipped, or refused)."""
        exp = self.exp
        plant, nu = exp.plant, exp.plant.nu
        drive = np.array(drive, dtype=float)
        main = isinstance(i, int)
        errors = (self.errors[-1], self.errors[-2]) if main and len(self.errors) > 1 \
            else (self.errors[-1] if self.errors else 0.0, None)
        predict = None
        if exp.machine.model is not None:
            def full(u):
                d = drive.copy()
                d[:, :nu] = u
                return d

            if self.sent is None:
                def predict(u):            # nothing measured yet: the model's response
                    return model_outputs(exp, full(u))
            else:
                def predict(u):    # the measured output plus the model's response to the change
                    if self.model_sent is None:
                        self.model_sent = model_outputs(exp, self.sent)
                    return self.measured + model_outputs(exp, full(u)) - self.model_sent
        last = None if self.sent is None else self.sent[:, :nu]
        try:
            gated = apply(self.safety, drive[:, :nu], last, exp.engine.h,
                          list(plant.input_names), list(plant.output_names), errors, predict)
        except GateRefused as exc:
            why = exc.decisions[-1]["text"] if exc.decisions else str(exc)
            if exc.decisions and exc.decisions[-1]["gate"] == "growth":
                why += ": the learning may be diverging"
            raise GateRefused(f"{_label(i)}: the safety gates refused its input, which was "
                              f"not sent: {why}; {_kept(i)}", exc.decisions) from None
        for d in gated.decisions:
            if d["action"] == "clipped":
                self._note(d, str(i) if main else f"{i[0]} (probe {i[1]})")
        drive[:, :nu] = gated.u
        self.sent, self.measured, self.model_sent = drive, None, None
        return drive

    def output(self, i, m, y) -> None:
        """Trial i's measured outputs: refused if not plausible, before the law learns
        from them; its e^max kept for the growth guard."""
        exp = self.exp
        if y is None:               # the trial did not finish (the loop says so)
            return
        reason = check_measured(self.safety, y, list(exp.plant.output_names), exp.engine.h)
        if reason:
            raise GateRefused(f"{_label(i)}: its measured output is refused, not learned "
                              f"from: {reason}; {_kept(i)}",
                              [{"gate": "plausible", "action": "refused", "text": reason}])
        self.measured = np.asarray(y, float)
        if isinstance(i, int):
            from ..simulation.metrics import iteration_metrics

            self.errors.append(iteration_metrics(m.e, exp.channels, exp.tracked)["max_error"])

    def _note(self, decision: dict, label: str) -> None:
        """One warning per gate that clipped: which trials, by how much, the first time."""
        note = self.clips.setdefault(decision["gate"], {
            "trials": [], "moved": 0.0, "text": None,
            "first": decision["text"].split("; clipped")[0]})
        note["trials"].append(label)
        note["moved"] = max(note["moved"], decision.get("moved", 0.0))
        shown = note["trials"][:8] + ["..."] * (len(note["trials"]) > 8)
        text = (f"safety: the {decision['gate']} gate clipped the input of "
                f"{len(note['trials'])} trial(s) (trial {', '.join(shown)}) by at most "
                f"{note['moved']:.4g}; the first: {note['first']}")
        warnings = self.exp.warnings
        if note["text"] in warnings:
            warnings[warnings.index(note["text"])] = text
        else:
            warnings.append(text)
        note["text"] = text


def _label(i) -> str:
    return f"trial {i}" if isinstance(i, int) else f"trial {i[0]}'s probe {i[1]}"


def _kept(i) -> str:
    n = i if isinstance(i, int) else i[0] + 1
    return f"iterations 0..{n - 1} are kept" if n else "no iteration ran"


def model_outputs(exp, drive: np.ndarray) -> np.ndarray:
    """The model's outputs for a drive (noise-free, from the nominal initial state): the
    output gate's prediction."""
    plant = exp.plant
    dist = exp.exogenous if exp.exogenous is not None else np.zeros((exp.engine.N, plant.nx))
    data = exp.engine.run(np.asarray(drive, float).reshape(len(exp.t), -1), exp.x0, dist)
    if not data.ok:
        return np.full((len(exp.t), plant.ny), np.inf)
    return plant.outputs(plant.positions(data.x, data.xdot, data.u + data.u_fb,
                                         plant.p_true))[0]

"""Safety gates: what every next input passes before it reaches a machine (the spec's
``safety:`` section, :class:`~ilcbench.spec.model.Safety`).

In order: the growth guard (the error of the trial just recorded grew more than ``growth``
times over the last accepted one: the learning is going wrong, refuse unless forced), then
per input channel the change from the input last sent ``max |u_{k+1} - u_k| <= change``, the
rate ``|du/dt| <= rate`` and the amplitude ``|u| <= amplitude``, and last, with a model, the
predicted output ``|y| <= output`` (the model's response to the change of input added to the
output just measured: exact for a linear model and a repeatable machine). A gate listed in
``safety.clip`` clips the input to its limit and records how much; any other refuses: the
session keeps the trial and its previous next input, and says why.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class GateRefused(Exception):
    """A gate refused the next input (exit 1); ``decisions`` says which and why."""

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


def per_channel(limit, names: list[str], what: str) -> np.ndarray:
    """A limit as one value per channel (a number, a list in channel order, a mapping)."""
    from ..errors import UsageError

    if limit is None:
        return np.full(len(names), np.inf)
    if isinstance(limit, dict):
        unknown = sorted(set(limit) - set(names))
        if unknown:
            raise UsageError(f"safety.{what}: '{unknown[0]}' is not a channel (channels: "
                             f"{', '.join(names)})")
        return np.array([float(limit.get(n, np.inf)) for n in names])
    values = np.broadcast_to(np.asarray(limit, float), (len(names),)) \
        if np.ndim(limit) == 0 else np.asarray(limit, float)
    if values.shape != (len(names),):
        raise UsageError(f"safety.{what}: expected one value or {len(names)} (one per "
                         f"channel: {', '.join(names)}), got {values.size}")
    return values.astype(float)


def check(safety, inputs: list[str], outputs: list[str], has_model: bool) -> None:
    """The safety section against the plant, before the first trial: every limit names real
    channels in the right number, and the output gate has a model to predict with."""
    from ..errors import UsageError

    if safety is None:
        return
    for name in ("amplitude", "rate", "change"):
        per_channel(getattr(safety, name), inputs, name)
    if safety.output is not None:
        per_channel(safety.output, outputs, "output")
        if not has_model:
            raise UsageError("safety.output needs a model of the machine (plant.model) to "
                             "predict the next trial's output")


def rate_limited(u: np.ndarray, limit: np.ndarray, h: float) -> np.ndarray:
    """u with each step |u_{k+1} - u_k| <= limit h, following u as closely as the limit
    lets it (forward from the first sample)."""
    out = u.copy()
    step = limit * h
    for k in range(1, len(out)):
        out[k] = np.clip(out[k], out[k - 1] - step, out[k - 1] + step)
    return out


def apply(safety, u_next: np.ndarray, u_last: np.ndarray, h: float, inputs: list[str],
          outputs: list[str], errors: tuple[float, float | None], predict=None,
          force: bool = False) -> Gated:
    """Pass ``u_next`` through the gates; :class:`GateRefused` if one refuses.

    ``errors``: (e^max of the trial just recorded, of the last accepted before it or None);
    ``predict(u) -> y``: the model's prediction of the next trial's outputs, or None."""
    decisions: list[dict] = []
    if safety is None:
        return Gated(u_next, decisions)
    clip = set(safety.clip)
    u = np.array(u_next, dtype=float)
    now, before = errors
    if safety.growth is not None and before is not None and before > 0 and \
            now > safety.growth * before:
        text = (f"growth guard: e^max grew {now / before:.3g}x ({before:.4g} -> {now:.4g}), "
                f"more than the limit {safety.growth:g}x")
        if not force:
            decisions.append({"gate": "growth", "action": "refused", "text": text})
            raise GateRefused(text + "; the learning may be diverging: the next input is "
                              "refused (record a new trial, reject this one, or --force)",
                              decisions)
        decisions.append({"gate": "growth", "action": "forced", "text": text + " (--force)"})

    def gate(name: str, excess: np.ndarray, fixed: np.ndarray, limit: np.ndarray, unit: str):
        nonlocal u
        worst = int(np.argmax(excess))
        if excess[worst] <= 0:
            return
        channel = inputs[worst]
        text = (f"{name}: {channel} exceeds {limit[worst]:g}{unit} by {excess[worst]:.4g}")
        if name in clip:
            moved = float(np.max(np.abs(fixed - u)))
            u = fixed
            decisions.append({"gate": name, "action": "clipped", "channel": channel,
                              "text": text + f"; clipped (by at most {moved:.4g})"})
            return
        decisions.append({"gate": name, "action": "refused", "channel": channel,
                          "text": text})
        raise GateRefused(text + "; the next input is refused", decisions)

    lim = per_channel(safety.change, inputs, "change")
    delta = u - u_last
    gate("change", np.max(np.abs(delta), axis=0) - lim,
         u_last + np.clip(delta, -lim, lim), lim, "")
    lim = per_channel(safety.rate, inputs, "rate")
    slope = np.max(np.abs(np.diff(u, axis=0)), axis=0) / h if len(u) > 1 else np.zeros(len(lim))
    gate("rate", slope - lim, rate_limited(u, lim, h), lim, "/s")
    lim = per_channel(safety.amplitude, inputs, "amplitude")
    gate("amplitude", np.max(np.abs(u), axis=0) - lim, np.clip(u, -lim, lim), lim, "")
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
            raise GateRefused(text + "; the next input is refused", decisions)
    return Gated(u, decisions)

"""The learning filter Q of Q-filtered and inverse-model ILC: a Butterworth low-pass applied
along the trial, causal or zero-phase.

* ``phase: zero`` (default): ``scipy.signal.filtfilt(b, a, x, axis=0)``, forward then
  backward, so the phase is zero and the magnitude is |Q|^2. ``ends`` chooses the end
  handling: ``odd`` (scipy's default: odd extension by ``padlen = 3 max(len(a), len(b))``
  samples at both ends; the trial must be longer), ``even``, ``constant`` (the end samples
  repeated), or ``gust`` (Gustafsson's initial conditions, no padding). Results depend on
  this choice near the ends of the trial (measured in the README's learning transient).
* ``phase: causal``: ``scipy.signal.lfilter`` forward only, its initial condition the filter's
  steady state for the first sample (``lfilter_zi`` scaled by x[0]), so a constant input
  passes unchanged; magnitude |Q|, with the filter's phase lag.

The cut-off is in Hz; the filter is designed for the trial's sample rate 1/h.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from ..errors import Invalid
from ..spec.model import StrictModel


class FilterSpec(StrictModel):
    cutoff: float = Field(gt=0, description="cut-off frequency [Hz]")
    order: int = Field(2, ge=1, le=12, description="Butterworth order")
    phase: Literal["zero", "causal"] = Field(
        "zero", description="zero-phase (forward-backward) or causal (forward only)")
    ends: Literal["odd", "even", "constant", "gust"] = Field(
        "odd", description="zero-phase end handling: filtfilt's padding, or Gustafsson's")

    @model_validator(mode="after")
    def _finite(self):
        if not np.isfinite(self.cutoff):
            raise ValueError("cutoff must be finite")
        return self


class LearningFilter:
    """Q as an operator on trial signals (N+1, n) and as a frequency response."""

    def __init__(self, spec: FilterSpec | None, h: float, samples: int, where=("filter",)):
        self.spec, self.h = spec, h
        if spec is None:
            return
        from scipy import signal

        nyquist = 0.5 / h
        if not spec.cutoff < nyquist:
            raise Invalid.at((*where, "cutoff"), f"cutoff {spec.cutoff:g} Hz must be below the "
                             f"Nyquist frequency {nyquist:g} Hz (h = {h:g} s)")
        self.b, self.a = signal.butter(spec.order, spec.cutoff, fs=1.0 / h)
        self.padlen = 3 * max(len(self.a), len(self.b))
        if spec.phase == "zero" and samples <= self.padlen:
            raise Invalid.at((*where, "phase"), f"a zero-phase filter of order {spec.order} "
                             f"needs more than {self.padlen} samples; the trial has {samples}")
        self.zi = signal.lfilter_zi(self.b, self.a)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.spec is None:
            return x
        from scipy import signal

        if self.spec.phase == "zero":
            if self.spec.ends == "gust":
                return signal.filtfilt(self.b, self.a, x, axis=0, method="gust")
            return signal.filtfilt(self.b, self.a, x, axis=0, padtype=self.spec.ends)
        zi = self.zi[:, None] * x[:1]
        return signal.lfilter(self.b, self.a, x, axis=0, zi=zi)[0]

    def response(self, w: np.ndarray) -> np.ndarray:
        """Q(e^{j w h}) at angular frequencies w [rad/s]: B/A (causal) or |B/A|^2 (zero)."""
        if self.spec is None:
            return np.ones_like(w, dtype=complex)
        from scipy import signal

        _, H = signal.freqz(self.b, self.a, worN=w * self.h)
        return np.abs(H) ** 2 + 0j if self.spec.phase == "zero" else H


__all__ = ["FilterSpec", "LearningFilter"]

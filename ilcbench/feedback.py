"""On-line feedback controllers, acting during the trial (Delchev's u_c, Wang's u_fb).

Kernel signature: ``fb(x, ref, m, slot, pm, gains, gear, inertia, bias, A, h, a, out)``
with ref[m, slot] = (p_d, p_d', p_d'') at the current stage time, pm the *model* parameters,
gains = (Kp, Kv) per joint, gear the model's gear ratios (p = q / gear) and A, h, a scratch.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from pydantic import Field

from .errors import Invalid
from .jit import inlined
from .registry import Registry
from .spec.model import FeedbackSpec

FEEDBACK: Registry = Registry("feedback controller")


@inlined
def fb_none(x, ref, m, slot, pm, gains, gear, inertia, bias, A, h, a, out):
    for j in range(out.shape[0]):
        out[j] = 0.0


@inlined
def fb_pd(x, ref, m, slot, pm, gains, gear, inertia, bias, A, h, a, out):
    """u_fb = Kp (p_d - p) + Kv (p_d' - p'),  p = q / gear   (Wang 2000 eq. (63))."""
    n = out.shape[0]
    for j in range(n):
        out[j] = (gains[j] * (ref[m, slot, j] - x[j] / gear[j])
                  + gains[n + j] * (ref[m, slot, n + j] - x[n + j] / gear[j]))


@inlined
def fb_computed_torque(x, ref, m, slot, pm, gains, gear, inertia, bias, A, h, a, out):
    """u_c = A^(q)[q_d'' + Kv (q_d' - q') + Kp (q_d - q)] + h^(q, q')   (Delchev eq. (3))."""
    n = out.shape[0]
    Ah = inertia(x, pm)       # A^(q), row by row
    hh = bias(x, pm)
    for j in range(n):
        a[j] = (gear[j] * ref[m, slot, 2 * n + j]
                + gains[n + j] * (gear[j] * ref[m, slot, n + j] - x[n + j])
                + gains[j] * (gear[j] * ref[m, slot, j] - x[j]))
    for i in range(n):
        s = hh[i]
        for j in range(n):
            s += Ah[i * n + j] * a[j]
        out[i] = s


class Feedback:
    kind: ClassVar[str]
    Spec: ClassVar[type[FeedbackSpec]] = FeedbackSpec
    title: ClassVar[str] = ""
    needs_mechanical: ClassVar[bool] = True
    kernel = staticmethod(fb_none)

    def __init__(self, spec, plant):
        self.spec = spec
        self.plant = plant

    def gains(self) -> np.ndarray:
        return np.zeros(0)


FEEDBACK.base = Feedback


class GainsSpec(FeedbackSpec):
    kp: float | list[float] = Field(0.0, description="position gain Kp (scalar or per joint)")
    kv: float | list[float] = Field(0.0, description="velocity gain Kv (scalar or per joint)")


class _WithGains(Feedback):
    Spec = GainsSpec

    def gains(self) -> np.ndarray:
        n = self.plant.npos
        out = []
        for name in ("kp", "kv"):
            g = np.asarray(getattr(self.spec, name), float)
            if g.ndim == 0:
                g = np.full(n, float(g))
            if g.shape != (n,):
                raise Invalid.at(name, f"expected a scalar or {n} values, got {g.size}")
            out.append(g)
        return np.concatenate(out)


@FEEDBACK.register("none")
class NoFeedback(Feedback):
    title = "no on-line feedback"
    needs_mechanical = False


@FEEDBACK.register("pd")
class PD(_WithGains):
    title = "PD per joint (Wang 2000 eq. (63))"
    kernel = staticmethod(fb_pd)


@FEEDBACK.register("computed_torque")
class ComputedTorque(_WithGains):
    title = "computed torque with the model parameters (Delchev 2012 eq. (3))"
    kernel = staticmethod(fb_computed_torque)

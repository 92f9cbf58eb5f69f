"""The error-shift family of learning laws, one mechanism for all of them:

    v_{i+1}(k) = (1 - gamma) u_i(k) + gamma u_0(k) + sum_terms G(k) s_i(min(k + s, N))

where each term pairs a gain G with a measured signal s (the error e or its rate e') shifted
by s samples; past the end of the trial the last sample is used, which is Wang 2000's
end-of-trial rule (34). Saturation (10)/(42) is applied by :class:`~ilcbench.laws.base.Law`.

Every registered law below is this mechanism with its paper's terms.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from ..errors import Invalid
from ..jit import njit
from ..spec.model import LawSpec, Matrix, StrictModel
from .base import LAWS, Law, as_gain

SIGNALS = {"e": 0, "edot": 1, "ediff": 2}     # the measured signal a term's gain multiplies


@njit(cache=True, error_model="numpy")
def shifted_update(u, measured, u0, gamma, G, codes, shifts, delta, h, out):
    """out = (1 - gamma) u + gamma u0 + sum_t G_t(k) s_t(min(k + shift_t, N)), s_t being e,
    e' or (e(k + delta) - e(k)) / h: the whole family in one pass (``measured`` as
    :func:`~ilcbench.laws.base.measured_arrays`). Both the per-iteration path and the
    compiled blocks (ilcbench.simulation.blocks) call this, so they agree bit for bit."""
    e, edot = measured[0], measured[1]
    n1, nu = out.shape
    ny = e.shape[1]
    if codes.shape[0] == 0:
        for k in range(n1):
            for i in range(nu):
                out[k, i] = (1.0 - gamma) * u[k, i] + gamma * u0[k, i]
    for t in range(codes.shape[0]):     # the first term's pass makes the forgetting part
        code, shift, g = codes[t], shifts[t], G[t]
        signal = edot if code == 1 else e
        for k in range(n1):
            idx = min(k + shift, n1 - 1)
            ahead = min(idx + delta, n1 - 1)
            for i in range(nu):
                acc = 0.0
                if code == 2:
                    for j in range(ny):
                        acc += g[k, i, j] * ((e[ahead, j] - e[idx, j]) / h)
                else:
                    for j in range(ny):
                        acc += g[k, i, j] * signal[idx, j]
                part = (1.0 - gamma) * u[k, i] + gamma * u0[k, i] if t == 0 else out[k, i]
                out[k, i] = part + acc


def shifted_args(u0, gamma, terms, delta_steps, h) -> tuple:
    """The arguments of :func:`shifted_update` after ``measured``, laid out once: terms are
    (gain (N+1, nu, ny), signal name, shift in samples)."""
    return (np.ascontiguousarray(u0, dtype=np.float64), float(gamma),
            np.ascontiguousarray(np.stack([g for g, _, _ in terms]), dtype=np.float64),
            np.array([SIGNALS[name] for _, name, _ in terms], dtype=np.int64),
            np.array([shift for _, _, shift in terms], dtype=np.int64), int(delta_steps),
            float(h))


class ShiftedLaw(Law):
    """Subclasses list ``terms``: (gain field, signal, shift in samples), and say how their
    condition reads: ``condition_form`` (see :func:`ilcbench.analysis.shift_condition`), the
    gain it concerns, its name and equation. ``None``: no condition of the papers applies."""

    forgetting = 0.0
    condition_form: str | None = None
    condition_gain = "L"
    condition_name = ""
    condition_equation = ""

    def __init__(self, spec, plant, grid):
        super().__init__(spec, plant, grid)
        self.delta_steps = self._delta_steps(spec)
        n = self.N + 1
        self.terms = [(as_gain(getattr(spec.gains, name), plant.nu, plant.ny, n, name),
                       signal, shift) for name, signal, shift in self._terms()]
        gamma = float(getattr(spec, "forgetting", 0.0) or 0.0)
        self._args = shifted_args(self.u0, gamma, self.terms, self.delta_steps, self.h)

    def _delta_steps(self, spec) -> int:
        delta = getattr(spec, "delta", None)
        if delta is None:
            return 1
        steps = delta / self.h
        if not steps < 10 * self.N + 10:
            raise Invalid.at("delta", f"delta = {delta} s is longer than the trial "
                                      f"T = {self.N * self.h:g} s")
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps) or round(steps) < 1:
            raise Invalid.at("delta", f"delta = {delta} s must be a whole number (>= 1) of "
                                      f"grid steps h = {self.h:.6g} s (delta/h = {steps:.6g})")
        if round(steps) > self.N:
            raise Invalid.at("delta", f"delta = {delta} s is longer than the trial "
                                      f"T = {self.N * self.h:g} s")
        return int(round(steps))

    def _terms(self):
        raise NotImplementedError

    @property
    def lifted(self) -> bool:     # linear in the error samples: no rate terms
        return not self.uses_rate

    def condition(self, exp, box_position: float = 0.2, box_rate: float = 0.5,
                  samples: int = 200):
        """The paper's condition for this law: rho = max ||I - G M|| (see ``condition_form``).
        On a plant that is itself an Euler discretisation, the shift of one sample is the
        Euler step (Wang 1998 (4))."""
        from ..analysis import Condition, shift_condition

        if self.condition_form is None:
            return Condition.not_applicable(
                "no sufficient condition of the papers applies to this law on a nonlinear "
                "plant (Wang 2000 section 2.2 for P-type)")
        form = self.condition_form
        if form == "integral" and exp.plant.fixed_integrator:
            form = "euler"
        G = as_gain(getattr(self.spec.gains, self.condition_gain), self.plant.nu,
                    self.plant.ny, self.N + 1, self.condition_gain)
        steps = getattr(self, "delta_steps", 1) if form != "rate" else 0
        return shift_condition(exp, G, form, max(1, steps), self.condition_name,
                               self.condition_equation, box_position, box_rate, samples)

    def frequency(self, G, w):
        """(Q, L) of the frequency test: Q = 1 - gamma, L(z) = sum of gain z^shift over the
        error terms (SISO, gains constant in time); None for rate terms."""
        if self.uses_rate or any(name != "e" for _, name, _ in self.terms) or \
                any(np.ptp(g[:, 0, 0]) > 0 for g, _, _ in self.terms):
            return None
        z = np.exp(1j * w * self.h)
        gamma = float(getattr(self.spec, "forgetting", 0.0) or 0.0)
        L = sum(float(g[0, 0, 0]) * z ** shift for g, _, shift in self.terms)
        return np.full_like(z, 1.0 - gamma), L

    def _update_impl(self, u, m):
        return self.compiled_step(u, m)

    def compiled_update(self):
        return shifted_update, self._args


class _Derivative(LawSpec):
    derivative: Literal["exact", "difference"] = Field(
        "exact", description="output rate measured exactly (plus output noise) or by "
        "central differences of the measured outputs")


class LGain(StrictModel):
    L: Matrix = Field(description="learning gain: scalar, vector, inputs x channels matrix, "
                      "or one matrix per sample")


class PDGains(StrictModel):
    lp: Matrix = Field(description="gain on the error")
    ld: Matrix = Field(description="gain on the error rate")


class PTypeSpec(LawSpec):
    gains: LGain
    forgetting: float = Field(0.0, ge=0, lt=1, description="forgetting factor gamma of (7)")


@LAWS.register("p_type", example={"gains": {"L": 0.1}})
class PType(ShiftedLaw):
    """P-type ILC, Wang 2000 eq. (8), and eq. (7) with forgetting factor gamma in [0, 1):

        u_{i+1}(t) = (1 - gamma) u_i(t) + gamma u_0(t) + L (y_d(t) - y_i(t))

    Condition: none of Wang's applies to the non-causal pair (u_i(t), y_i(t)) (section 2.2);
    for a linear plant ``ilcbench check`` evaluates the lifted system.
    """

    Spec = PTypeSpec
    title = "P-type, Wang 2000 (8); with forgetting (7)"
    equation = "u+ = (1-gamma) u + gamma u0 + L e(t)"

    def _terms(self):
        return [("L", "e", 0)]


class DTypeSpec(_Derivative):
    gains: LGain


@LAWS.register("d_type", example={"gains": {"L": 0.001}})
class DType(ShiftedLaw):
    """D-type ILC, Wang 2000 eq. (5):  u_{i+1}(t) = u_i(t) + L (y_d'(t) - y_i'(t)).

    Condition (Arimoto; Heinzinger et al. 1992): ||I - L g_x B|| <= rho < 1.
    """

    Spec = DTypeSpec
    title = "D-type, Wang 2000 (5)"
    equation = "u+ = u + L e'(t)"
    uses_rate = True
    condition_form = "rate"
    condition_name = "||I - L g_x B||"
    condition_equation = "Arimoto / Heinzinger et al. 1992 (D-type)"

    def _terms(self):
        return [("L", "edot", 0)]


class NumericalDSpec(LawSpec):
    gains: LGain
    delta: float | None = Field(None, gt=0, description="Delta [s] (default: one grid step h)")


@LAWS.register("numerical_d", example={"gains": {"L": 0.001}})
class NumericalD(ShiftedLaw):
    """Numerical D-type ILC, Wang 2000 eq. (35) (Remark 3), h the sample interval:

        u_{i+1}(t) = u_i(t) + L (e_i(t + Delta) - e_i(t)) / h

    Its division by h amplifies measurement noise: Wang's section-2 argument.
    Condition: as D-type with the difference quotient, ||I - L/h int_t^{t+Delta} g_x B|| < 1.
    """

    Spec = NumericalDSpec
    title = "numerical D-type, Wang 2000 (35)"
    equation = "u+ = u + L (e(t+Delta) - e(t)) / h"
    condition_form = "difference"
    condition_name = "||I - (L/h) int_t^{t+Delta} g_x B||"
    condition_equation = "Wang 2000 (35) via (13)"

    def _terms(self):
        return [("L", "ediff", 0)]


class PDTypeSpec(_Derivative):
    gains: PDGains


@LAWS.register("pd_type", example={"gains": {"lp": 0.1, "ld": 0.001}})
class PDType(ShiftedLaw):
    """PD-type ILC (Heinzinger et al. 1992, cited in Wang 2000 section 2.2):

        u_{i+1}(t) = u_i(t) + lp e_i(t) + ld e_i'(t)

    Condition: the D part's ||I - ld g_x B|| < 1.
    """

    Spec = PDTypeSpec
    title = "PD-type (Heinzinger et al. 1992)"
    equation = "u+ = u + lp e(t) + ld e'(t)"
    uses_rate = True
    condition_form = "rate"
    condition_gain = "ld"
    condition_name = "||I - L g_x B||"
    condition_equation = "Arimoto / Heinzinger et al. 1992 (D-type)"

    def _terms(self):
        return [("lp", "e", 0), ("ld", "edot", 0)]


class AnticipatorySpec(LawSpec):
    gains: LGain
    delta: float = Field(gt=0, description="anticipation Delta [s], a whole number of steps h")


@LAWS.register("anticipatory", example={"gains": {"L": 0.1}, "delta": 0.1})
class Anticipatory(ShiftedLaw):
    """Anticipatory ILC, Wang 2000 eqs. (4)/(10), with the end-of-trial rule (34):

        v_{i+1}(t) = u_i(t) + L (y_d(t + Delta) - y_i(t + Delta))      t <= T - Delta
        v_{i+1}(t) = u_i(t) + L (y_d(T) - y_i(T))                       t >  T - Delta
        u_{i+1}(t) = sat(v_{i+1}(t))

    Condition (13): ||I - L int_t^{t+Delta} g_x(x) B(x) dmu|| <= rho < 1 for all x, t.
    """

    Spec = AnticipatorySpec
    title = "anticipatory, Wang 2000 (10) + (34)"
    equation = "u+ = sat(u + L e(t + Delta))"
    condition_form = "integral"
    condition_name = "||I - L int_t^{t+Delta} g_x B||"
    condition_equation = "Wang 2000 (13)"

    def _terms(self):
        return [("L", "e", self.delta_steps)]


class SampledDataSpec(LawSpec):
    gains: LGain
    interpolation: Literal["hold", "linear"] | None = Field(
        None, description="hold (default, eq. (41)); linear is not the paper's law")


@LAWS.register("sampled_data", example={"gains": {"L": 0.1}})
class SampledData(ShiftedLaw):
    """Sampled-data anticipatory ILC, Wang 2000 eqs. (41)-(42); Delta = h, the sample interval:

        u_i(t) = u_i(k Delta),  t in [k Delta, (k+1) Delta)                          (41)
        v_{i+1}(k) = u_i(k) + L (y_d(k+1) - y_i(k+1)),  u_{i+1}(k) = sat(v_{i+1}(k))   (42)

    Condition (43): ||I - L int_{k Delta}^{(k+1) Delta} g_x B dtau|| <= rho < 1.
    u(N) is never applied (the hold of sample N starts at the end of the trial).
    """

    Spec = SampledDataSpec
    title = "sampled-data anticipatory, Wang 2000 (41)-(42)"
    equation = "u+(k) = sat(u(k) + L e(k+1)), held over [k, k+1)"
    default_interpolation = "hold"
    condition_form = "integral"
    condition_name = "||I - L int_{kD}^{(k+1)D} g_x B||"
    condition_equation = "Wang 2000 (43)"

    def _terms(self):
        return [("L", "e", 1)]


class OneStepSpec(LawSpec):
    gains: LGain
    interpolation: Literal["hold", "linear"] | None = None


@LAWS.register("one_step", example={"gains": {"L": 0.1}})
class OneStep(ShiftedLaw):
    """One-step-ahead ILC for discrete-time plants, Wang 1998 eq. (3):

        u_{i+1}(k) = u_i(k) + L(k) e_i(k+1)

    Condition (4): ||I - L(k) A(k+1) B(x, k)|| <= rho < 1 for all (x, k).
    u(n) is not needed (Remark 3).
    """

    Spec = OneStepSpec
    title = "one-step-ahead (discrete), Wang 1998 (3)"
    equation = "u+(k) = u(k) + L(k) e(k+1)"
    default_interpolation = "hold"
    condition_form = "euler"
    condition_name = "||I - L(k) A(k+1) B(x,k)||"
    condition_equation = "Wang 1998 (4)"

    def _terms(self):
        return [("L", "e", 1)]

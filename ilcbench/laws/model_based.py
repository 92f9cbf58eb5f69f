"""Delchev 2012's model-based PD-P learning law for robot manipulators.

    u_{l+1} = u_l + L [e_l'' + Lv e_l' + Lp e_l],   L = A^(q)                         (2)

with e = q_d - q and A^ the inertia matrix of the *model* parameter set (L = A^, section 2).
Sufficient condition (5)/(11): ||I - A^(q) A(q)^-1|| < 1, independent of the gains.

Where A^ is evaluated is ambiguous in the text (``inertia_at``):

* ``previous`` (default): on the stored previous trial, A^(q_l(t)), as eq. (10) writes it.
  The whole update is then computed off line between trials, as ILC usually is, and it is
  the reading that reproduces the shapes of Delchev's Figs. 5-7 (see the README).
* ``current``: on the current trial's measured state, on line, A^(q_{l+1}(t)), as the text
  after (2) says (L = L(q_{l+1}(t))). This reading is the law's on-line capability: its drive
  carries the stored error term w_l next to u_l, and its ``input_stage`` kernel applies
  u_l(t) + A^(q(t)) w_l(t) during the trial; the feed-forward actually applied is what is
  stored as u_{l+1}. No other law, nor the loop or the engine, knows about it.

e'' comes from the dynamics (the state derivative the trial recorded) with ``derivative:
exact`` (default), or from central differences of the measured positions.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from ..errors import Invalid
from ..jit import inlined, specialise
from ..spec.model import LawSpec, StrictModel
from .base import LAWS, Law, feedforward


def _per_joint(value, n, name):
    arr = np.asarray(value, float)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        raise Invalid.at(("gains", name), f"expected a scalar or {n} values (one per joint)")
    return arr


inertia = None  # bound per plant by ilcbench.jit.specialise


def pdp_step(u, measured, p, Lp, Lv, gear, out):
    """out[k] = u[k] + A(q[k]; p) w[k], w = gear (e'' + Lv e' + Lp e), for every sample k
    in one pass (``measured`` as :func:`~ilcbench.laws.base.measured_arrays`, x = (q, qd)
    rows); ``inertia`` is bound as a global by :func:`ilcbench.jit.specialise`."""
    x, ep, ep_dot, ep_ddot = measured[2], measured[3], measured[4], measured[5]
    n = u.shape[1]
    w = np.empty(n)
    for k in range(x.shape[0]):
        for j in range(n):
            w[j] = gear[j] * (ep_ddot[k, j] + Lv[j] * ep_dot[k, j] + Lp[j] * ep[k, j])
        A = inertia(x[k], p)
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += A[i * n + j] * w[j]
            out[k, i] = u[k, i] + s


@inlined
def feedforward_online(xt, drive, k, frac, pm, inertia, uf):
    """u_ff(t) = u_l(t) + A^(q(t)) w_l(t): drive = [u_l | w_l], both interpolated."""
    nu = uf.shape[0]
    feedforward(xt, drive, k, frac, pm, inertia, uf)
    Ah = inertia(xt, pm)
    for i in range(nu):
        acc = 0.0
        for j in range(nu):
            acc += Ah[i * nu + j] * (drive[k, nu + j]
                                     + frac * (drive[k + 1, nu + j] - drive[k, nu + j]))
        uf[i] += acc


class PDPGains(StrictModel):
    lp: float | list[float] = Field(0.0, description="Lp: gain on e (scalar or per joint)")
    lv: float | list[float] = Field(0.0, description="Lv: gain on e' (scalar or per joint)")


class PDPSpec(LawSpec):
    gains: PDPGains = Field(default_factory=PDPGains)
    inertia_at: Literal["previous", "current"] = Field(
        "previous", description="evaluate A^ on the stored previous trial (eq. (10)) or on "
        "the current trial, on line (text after eq. (2))")
    derivative: Literal["exact", "difference"] = Field(
        "exact", description="e', e'' from the recorded state and dynamics, or by differences")


@LAWS.register("model_based_pdp", example={"gains": {"lp": 1.0, "lv": 1.0}})
class ModelBasedPDP(Law):
    __doc__ = __doc__
    Spec = PDPSpec
    title = "model-based PD-P, Delchev 2012 (2) with L = A^(q)"
    equation = "u+ = u + A^(q) (e'' + Lv e' + Lp e)"
    needs_mechanical = True
    condition_inputs = ("kind",)       # (5)/(11) holds for all gains

    def __init__(self, spec: PDPSpec, plant, grid):
        super().__init__(spec, plant, grid)
        n = plant.npos
        self.Lp, self.Lv = (_per_joint(getattr(spec.gains, k), n, k) for k in ("lp", "lv"))
        self.online = spec.inertia_at == "current"
        if self.online:
            self.input_stage = feedforward_online
        self.gear = plant.gear(plant.p_model)

    @property
    def drive_width(self) -> int:
        return 2 * self.plant.nu if self.online else self.plant.nu

    def _update_impl(self, u, m):
        # position-signal errors -> joint space (p = q / gear)
        if self.online:
            w = self.gear * (m.ep_ddot + self.Lv * m.ep_dot + self.Lp * m.ep)
            return np.concatenate([u, w], axis=1)
        return self.compiled_step(u, m)

    def compiled_update(self):
        if self.online:        # the on-line part: the drive carries w_l
            return None
        step = specialise(pdp_step, inertia=self.plant.inertia)
        return step, (self.plant.p_model, np.ascontiguousarray(self.Lp, dtype=np.float64),
                      np.ascontiguousarray(self.Lv, dtype=np.float64),
                      np.ascontiguousarray(self.gear, dtype=np.float64))

    def condition(self, exp, **options):
        """Delchev (5)/(11): ||I - A^(q) A(q)^-1|| < 1, over the plant's configurations."""
        from ..analysis import inertia_condition

        return inertia_condition(exp)

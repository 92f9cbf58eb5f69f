"""SEIKO TT3000 SCARA arm, two horizontal links: Delchev 2012 eqs. (6)-(8), Table 1.

    A(q) qdd + b(q, qd) + D qd + f_c = u                                            (6)
    A = [[alpha + 2 beta cos q2, chi + beta cos q2], [chi + beta cos q2, chi]]       (8)
    b = [-beta sin q2 (2 qd1 qd2 + qd2^2), beta qd1^2 sin q2]                        (7)
    D = diag(d1, d2),   f_c = [fc1 sign(qd1), fc2 sign(qd2)]                         (7)

State x = (q1, q2, qd1, qd2) [rad, rad/s]; input u: joint torques [N m]. The arm is horizontal,
so there is no gravity term. Table 1 (values x 1e-2; its header repeats f_c1: the second
column is f_c2) gives the manufacturer's ``standard`` set, simulated as the real robot, and
the identified ``estimated`` set, used by the controller.

Options:

* ``friction: sign`` (as printed) or ``tanh``: ``fc tanh(qd / epsilon)``. The discontinuity
  of sign() at a velocity reversal decides what a fixed-step integrator can reach.
* ``outputs: positions`` (Delchev: y = q) or ``positions_velocities`` (Wang 2000 eq. (62):
  y = (th2/n2, th2'/n2, th3/n3, th3'/n3); the gear ratios n1, n2 are unknown in the paper
  and default to 1, so the outputs are joint angles and rates).

Wang 2000's experiment 2 runs on this same robot (its joints 2 and 3 are q1 and q2 here).
Its eq. (61) has index typos in the inertia matrix, so ilcbench uses Delchev's (alpha, beta,
chi) form of the same dynamics.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import Field

from ..jit import kernel
from ..spec.model import PlantSpec
from .base import PLANTS, Plant

PARAMS = {
    "alpha": "kg m^2: I1 + m1 s1^2 + I2 + m2 (l1^2 + s2^2)",
    "beta": "kg m^2: m2 l1 s2",
    "chi": "kg m^2: I2 + m2 s2^2",
    "d1": "N m s/rad: viscous friction, joint 1",
    "d2": "N m s/rad: viscous friction, joint 2",
    "fc1": "N m: Coulomb friction, joint 1",
    "fc2": "N m: Coulomb friction, joint 2",
    "n1": "-: gear ratio of output 1 (y = q / n)",
    "n2": "-: gear ratio of output 2",
    "epsilon": "rad/s: velocity scale of the tanh friction option",
}
ALPHA, BETA, CHI, D1, D2, FC1, FC2, N1, N2, EPS = range(10)


@kernel
def inertia(x, p):
    c = math.cos(x[1])
    off = p[CHI] + p[BETA] * c
    return (p[ALPHA] + 2.0 * p[BETA] * c, off, off, p[CHI])


@kernel
def _coriolis_viscous(x, p):
    s = math.sin(x[1])
    qd1, qd2 = x[2], x[3]
    return (-p[BETA] * s * (2.0 * qd1 * qd2 + qd2 * qd2) + p[D1] * qd1,
            p[BETA] * qd1 * qd1 * s + p[D2] * qd2)


@kernel
def bias_sign(x, p):
    h = _coriolis_viscous(x, p)
    return (h[0] + p[FC1] * np.sign(x[2]), h[1] + p[FC2] * np.sign(x[3]))


@kernel
def bias_tanh(x, p):
    h = _coriolis_viscous(x, p)
    return (h[0] + p[FC1] * math.tanh(x[2] / p[EPS]), h[1] + p[FC2] * math.tanh(x[3] / p[EPS]))


def _table1(alpha, beta, chi, d1, d2, fc1, fc2):
    values = dict(zip(("alpha", "beta", "chi", "d1", "d2", "fc1", "fc2"),
                      (alpha, beta, chi, d1, d2, fc1, fc2), strict=True))
    return {k: v * 1e-2 for k, v in values.items()} | {"n1": 1.0, "n2": 1.0, "epsilon": 1e-2}


class ScaraSpec(PlantSpec):
    friction: Literal["sign", "tanh"] = Field(
        "sign", description="Coulomb friction as printed (sign) or smoothed (tanh(qd/epsilon))")
    outputs: Literal["positions", "positions_velocities"] = Field(
        "positions", description="y = q (Delchev) or y = (q1, qd1, q2, qd2) (Wang 2000 (62))")


@PLANTS.register("scara", example={
    "plant": {"kind": "scara"},
    "reference": {"kind": "delchev"},
    "grid": {"T": 1.0, "h": 0.01}})
class Scara(Plant):
    title = "SEIKO TT3000 SCARA, joints 1-2 (horizontal)"
    source = "Delchev 2012, eqs. (6)-(8), Table 1"
    Spec = ScaraSpec
    mechanical = True
    PARAMETERS = PARAMS
    PARAMETER_SETS = {
        "standard": _table1(65.962, 15.056, 14.534, 17.29, 12.49, 6.46, 3.44),
        "estimated": _table1(65.553, 14.718, 18.478, 17.29, 12.49, 8.13, 5.51),
    }
    inertia = staticmethod(inertia)
    state_names = ("q1", "q2", "qd1", "qd2")
    input_names = ("u1", "u2")
    position_names = ("q1", "q2")
    units = {"q1": "rad", "q2": "rad", "qd1": "rad/s", "qd2": "rad/s", "u1": "N m", "u2": "N m"}

    def __init__(self, spec: ScaraSpec):
        self.bias = bias_sign if spec.friction == "sign" else bias_tanh
        if spec.outputs == "positions":
            self.layout = (("q1", 0, 0), ("q2", 1, 0))
        else:
            self.layout = (("q1", 0, 0), ("qd1", 0, 1), ("q2", 1, 0), ("qd2", 1, 1))
        super().__init__(spec)

    def _validate_values(self, problems):
        for which, v in (("actual", self.true_values), ("model", self.model_values)):
            # A(q) is positive definite for every q iff chi > 0 and alpha - chi > 2 |beta|...
            # (det = chi (alpha - chi) - beta^2 cos^2 q2 > 0 for all q2).
            if not (v["chi"] > 0 and v["chi"] * (v["alpha"] - v["chi"]) > v["beta"] ** 2):
                problems.append(((which,), "inertia matrix A(q) is not positive "
                                 "definite for every q2 (need chi > 0 and "
                                 "chi (alpha - chi) > beta^2)"))
            if v["n1"] <= 0 or v["n2"] <= 0 or v["epsilon"] <= 0:
                problems.append(((which,), "n1, n2 and epsilon must be > 0"))

    def gear(self, p):
        return np.array([p[N1], p[N2]])

    def inertia_configurations(self, exp, points: int = 401):
        """A(q) depends on q2 only, through z = cos q2: Delchev's Fig. 4 axis, [-1, 1]."""
        z = np.linspace(-1.0, 1.0, points)
        X = np.zeros((points, self.nx))
        X[:, 1] = np.arccos(z)
        return ("z = cos q2", z), X

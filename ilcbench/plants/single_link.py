"""Geared single link driven by a DC motor: Wang 2000 eqs. (53)-(58), Wang 1998 eqs. (21)-(26).

Dynamics (motor side), as printed in both papers::

    (Jm + Jl/n^2) thm'' + (Bm + Bl/n^2) thm' + (M g l / n) sin(thm / n) = u          (53)/(21)
    thl = thm / n                                                                 (54)/(22)

State x = (thm, thm') [rad, rad/s]; input u: motor torque [N m]; outputs y = (thl, thl') =
x / n (58), i.e. link angle [rad] and link rate [rad/s].

Known reading of the texts (docs/papers.md):

* The papers say the link starts "vertically upwards", yet the gravity term ``+Mgl/n sin``
  is that of a hanging pendulum (stable at 0). ilcbench implements the equation as printed.
* "All parameters are unknown" in both experiments. The ``standard`` set below is a
  plausible geared lab link chosen so that the paper's gains satisfy condition (43) with
  margin: with y = x/n, g_x B = (0, 1/(n J))^T, J = Jm + Jl/n^2, so (43) reads
  ``|1 - l1 * Delta / (n J)| <= rho < 1`` with l1 the gain on the *rate* error.
  (The printed (60) pairs
  the gain with the position channel and drops brackets; ilcbench evaluates (43) itself.)
  With l1 = 2, Delta = 50 ms and n J = 0.12 kg m^2 that is rho = 0.17.
* Condition (43) bounds only the diagonal of the lifted learning map ("Delta small
  enough" covers the rest): the damping decides whether the paper's gains also converge
  without transient growth. A torque held for one sample keeps moving an undamped link for
  the rest of the trial; with a lightly damped set (J/B ~ 1 s) the error grows to ~45 rad
  and never settles, although (43) holds. The ``standard`` set therefore has the damping of
  a DC motor on a voltage amplifier (back-EMF): Bm + Bl/n^2 = 0.25 N m s/rad, a mechanical
  time constant J/B = 48 ms, about one sample. Then the position error falls from 1.57 rad
  to ~3e-3 rad within five trials, the paper's "converges nicely", and the Euler
  discretisation of Wang 1998 at Delta = 50 ms is stable (pole 1 - Delta B/J = -0.04; a
  time constant below Delta/2 would make it unstable).
* ``estimated`` differs from ``standard`` by 8-20 % per parameter, in the spirit of Delchev's
  Table 1, so that ``check`` can show what a designer who believes it would compute.

Units: Jm + Jl/n^2 = 1.2e-2 kg m^2 on the motor side; the reference needs up to ~2.4 N m.

Wang 1998's experiment is the Euler discretisation (23)-(24) of (21) with the sample interval
Delta: ``x(k+1) = x(k) + Delta (f(x(k)) + B u(k))``. Its printed (23) garbles the sign of the
bracket; the ``single_link_discrete`` plant derives it from (21) instead, by running this
plant's right-hand side through one forward-Euler step per sample.
"""

from __future__ import annotations

import math

import numpy as np

from ..jit import kernel
from ..spec.model import PlantSpec
from .base import PLANTS, Plant

PARAMS = {
    "Jm": "kg m^2: motor inertia",
    "Bm": "N m s/rad: motor viscous damping",
    "Jl": "kg m^2: link inertia about the joint",
    "Bl": "N m s/rad: link viscous damping",
    "M": "kg: lumped link mass",
    "l": "m: distance of the centre of mass from the axis",
    "g": "m/s^2: gravity",
    "n": "-: gear ratio (motor turns per link turn)",
}
JM, BM, JL, BL, MASS, ELL, GRAV, GEAR = range(8)


@kernel
def inertia(x, p):
    return (p[JM] + p[JL] / (p[GEAR] * p[GEAR]),)


@kernel
def bias(x, p):
    n = p[GEAR]
    return ((p[BM] + p[BL] / (n * n)) * x[1]
            + p[MASS] * p[GRAV] * p[ELL] / n * math.sin(x[0] / n),)


@PLANTS.register("single_link", example={
    "plant": {"kind": "single_link"},
    "reference": {"kind": "wang_single_link"},
    "grid": {"T": 1.0, "h": 0.05},
    "integrator": {"substeps": 5}})
class SingleLink(Plant):
    title = "geared single link, continuous time"
    source = "Wang 2000, eqs. (53)-(58)"
    mechanical = True
    PARAMETERS = PARAMS
    PARAMETER_SETS = {
        "standard": {"Jm": 4.0e-3, "Bm": 0.23, "Jl": 0.80, "Bl": 2.0,
                     "M": 2.0, "l": 0.20, "g": 9.81, "n": 10.0},
        "estimated": {"Jm": 3.5e-3, "Bm": 0.20, "Jl": 0.90, "Bl": 2.4,
                      "M": 1.8, "l": 0.22, "g": 9.81, "n": 10.0},
    }
    inertia = staticmethod(inertia)
    bias = staticmethod(bias)
    state_names = ("theta_m", "omega_m")
    input_names = ("u",)
    position_names = ("theta_l",)
    layout = (("theta_l", 0, 0), ("omega_l", 0, 1))
    units = {"theta_m": "rad", "omega_m": "rad/s", "u": "N m", "theta_l": "rad",
             "omega_l": "rad/s"}

    def _validate_values(self, problems):
        for which, values in (("actual", self.true_values), ("model", self.model_values)):
            for name in ("Jm", "Jl", "n"):
                if not values.get(name, 1.0) > 0:
                    problems.append(((which,), f"parameter {name} must be > 0"))
            if values.get("Jm", 1) + values.get("Jl", 1) <= 0:
                problems.append(((which,), "total inertia must be > 0"))

    def gear(self, p):
        return np.array([p[GEAR]])


class DiscreteSpec(PlantSpec):
    pass


@PLANTS.register("single_link_discrete", example={
    "plant": {"kind": "single_link_discrete"},
    "reference": {"kind": "wang_single_link", "rate": "euler"},
    "grid": {"T": 1.0, "h": 0.05}})
class SingleLinkDiscrete(SingleLink):
    """Wang 1998 eqs. (23)-(26): the Euler discretisation of (21) with step Delta = h.

    The discretisation *is* the plant, so its integrator is fixed (forward Euler, one step per
    sample) whatever the spec's ``integrator`` section says.
    """

    title = "geared single link, Euler-discretised (discrete time)"
    source = "Wang 1998, eqs. (21)-(26)"
    Spec = DiscreteSpec
    fixed_integrator = ("euler", 1)

"""An example plugin plant: a damped pendulum with a torque input.

Use it from a spec as ``plant: {kind: "damped_pendulum:DampedPendulum"}`` with this folder
on ``PYTHONPATH`` (see ``examples/pendulum.yaml``). A plugin module is ordinary Python: naming
it in a spec runs its code, exactly as importing it would.

The interface (see ``ilcbench/plants/base.py``):

* subclass :class:`ilcbench.plants.base.Plant`; ``mechanical = True`` for A(q) qdd + h = u;
* ``PARAMETERS`` (name -> "unit: meaning", packing order) and ``PARAMETER_SETS``;
* numba kernel functions ``inertia(x, p)`` and ``bias(x, p)`` decorated with
  ``ilcbench.jit.kernel``, returning tuples: A(q) row by row (n*n values) and h(q, qd)
  (n values); a mechanical plant's dynamics then follow. A non-mechanical plant gives its
  own ``rhs(t, x, u, p, inertia, bias, A, h, out)`` (``ilcbench.jit.inlined``) instead;
* names: ``state_names``, ``input_names``, ``position_names`` and ``layout`` (output channel
  -> (position index, derivative order)); ``units`` for plot labels.
"""

from __future__ import annotations

import math

from ilcbench.jit import kernel
from ilcbench.plants.base import Plant

M, L, B = range(3)
G_ACC = 9.81


@kernel
def inertia(x, p):
    return (p[M] * p[L] * p[L],)


@kernel
def bias(x, p):
    return (p[B] * x[1] + p[M] * G_ACC * p[L] * math.sin(x[0]),)



class DampedPendulum(Plant):
    title = "damped pendulum (example plugin)"
    source = "examples/damped_pendulum.py"
    mechanical = True
    PARAMETERS = {"m": "kg: bob mass", "l": "m: rod length", "b": "N m s/rad: damping"}
    PARAMETER_SETS = {"standard": {"m": 1.0, "l": 0.5, "b": 0.8},
                      "estimated": {"m": 1.1, "l": 0.5, "b": 0.6}}
    inertia = staticmethod(inertia)
    bias = staticmethod(bias)
    state_names = ("phi", "omega")
    input_names = ("tau",)
    position_names = ("phi",)
    layout = (("phi", 0, 0), ("omega", 0, 1))
    units = {"phi": "rad", "omega": "rad/s", "tau": "N m"}

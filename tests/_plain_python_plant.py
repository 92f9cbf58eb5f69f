"""A plugin plant whose kernel functions are plain Python: a test that ilcbench says so."""
import math

from ilcbench.plants.base import Plant


def inertia(x, p, A):
    A[0, 0] = 1.0

def bias(x, p, h):
    h[0] = math.sin(x[0])

class Bad(Plant):
    mechanical = True
    PARAMETERS = {"m": "kg"}
    PARAMETER_SETS = {"standard": {"m": 1.0}}
    inertia = staticmethod(inertia)
    bias = staticmethod(bias)
    state_names = ("phi", "omega")
    input_names = ("tau",)
    position_names = ("phi",)
    layout = (("phi", 0, 0),)

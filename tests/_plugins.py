"""Plugins for tests: a learning law that breaks at run time (not at validation)."""

import numpy as np

from ilcbench.laws.base import Law
from ilcbench.laws.shifted import PTypeSpec


class FailsWhenNegative(Law):
    """P-type, except that a negative gain raises inside the update (a plugin bug)."""

    Spec = PTypeSpec

    def _update_impl(self, u, m):
        if np.asarray(self.spec.gains.L).sum() < 0:
            raise RuntimeError("this plugin cannot learn with a negative gain")
        return u + np.asarray(self.spec.gains.L, float) * m.e[:, :1]


class WrongShape(Law):
    """Returns one sample too few: the law contract must name it."""

    Spec = PTypeSpec

    def _update_impl(self, u, m):
        return u[:-1]

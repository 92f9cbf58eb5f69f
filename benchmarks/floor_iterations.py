"""The floor of a long learning study: a minimal hand-written numba loop of iterations.

The plant of ``configs/linear_discrete.yaml`` on a 100-sample grid (x+ = A x + B u, y = C x),
the one-step law u+(k) = u(k) + L e(k+1) (Wang 1998 (3)), and per iteration what ilcbench
records of it: the trial, the error, its max and RMS. Nothing generic, nothing stored: what a
careful user would write for this one study. ``make bench`` measures ilcbench against it.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

A = np.array([[0.6, 0.1], [-0.1, 0.6]])
B = np.array([0.2, 0.1])
C = np.array([1.0, 0.0])


@njit(cache=True)
def study(iterations, yd, L, A, B, C, out):
    """``iterations`` + 1 trials; out[i] = (max |e|, rms e) of trial i."""
    n1 = yd.shape[0]
    u = np.zeros(n1)
    e = np.empty(n1)
    for i in range(iterations + 1):
        x0, x1 = 0.0, 0.0
        peak, sq = 0.0, 0.0
        for k in range(n1):
            err = yd[k] - (C[0] * x0 + C[1] * x1)
            e[k] = err
            peak = max(peak, abs(err))
            sq += err * err
            x0, x1 = (A[0, 0] * x0 + A[0, 1] * x1 + B[0] * u[k],
                      A[1, 0] * x0 + A[1, 1] * x1 + B[1] * u[k])
        out[i, 0] = peak
        out[i, 1] = math.sqrt(sq / n1)
        for k in range(n1 - 1):
            u[k] += L * e[k + 1]


def run(iterations: int) -> float:
    """Iterations per second of the hand-written study (after a compiling call)."""
    t = np.linspace(0.0, 1.0, 101)
    yd = np.sin(2 * np.pi * t / 2) ** 2
    out = np.empty((iterations + 1, 2))
    study(1, yd, 3.0, A, B, C, out)
    start = time.perf_counter()
    study(iterations, yd, 3.0, A, B, C, out)
    return (iterations + 1) / (time.perf_counter() - start)


if __name__ == "__main__":
    print(f"{run(100_000):.0f} iterations/s")

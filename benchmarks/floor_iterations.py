"""The floor of a long learning study: hand-written numba loops of iterations.

The plant of ``configs/linear_discrete.yaml`` on a 100-sample grid (x+ = A x + B u, y = C x),
the one-step law u+(k) = u(k) + L e(k+1) (Wang 1998 (3)), and per iteration what ilcbench
records of it: the trial, the error, its max and RMS; nothing stored. Three floors:
``study_loops`` for a plant of any size (loops over the matrices, the target's floor),
``study`` with the two states in scalar registers (an expert's code for this one plant
size), ``study_matrices`` with numpy products inside the numba loop (a first attempt).
``make bench`` measures ilcbench against them.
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


@njit(cache=True)
def study_loops(iterations, yd, L, A, B, C, out):
    """The same study for a plant of any size, as a careful user writes it: loops over the
    matrices' entries, the state in an array, nothing allocated inside the loop."""
    n1, nx = yd.shape[0], A.shape[0]
    u = np.zeros(n1)
    e = np.empty(n1)
    x = np.empty(nx)
    nxt = np.empty(nx)
    for i in range(iterations + 1):
        x[:] = 0.0
        peak, sq = 0.0, 0.0
        for k in range(n1):
            y = 0.0
            for j in range(nx):
                y += C[j] * x[j]
            err = yd[k] - y
            e[k] = err
            peak = max(peak, abs(err))
            sq += err * err
            for r in range(nx):
                acc = B[r] * u[k]
                for j in range(nx):
                    acc += A[r, j] * x[j]
                nxt[r] = acc
            x[:] = nxt
        out[i, 0] = peak
        out[i, 1] = math.sqrt(sq / n1)
        for k in range(n1 - 1):
            u[k] += L * e[k + 1]


@njit(cache=True)
def study_matrices(iterations, yd, L, A, B, C, out):
    """The same study as a user writes it with matrices: x+ = A x + B u as numpy products in
    the numba loop, the error and its statistics by whole-array operations."""
    n1 = yd.shape[0]
    u = np.zeros(n1)
    y = np.empty(n1)
    Bv = B.copy()
    for i in range(iterations + 1):
        x = np.zeros(A.shape[0])
        for k in range(n1):
            y[k] = C @ x
            x = A @ x + Bv * u[k]
        e = yd - y
        out[i, 0] = np.max(np.abs(e))
        out[i, 1] = np.sqrt(np.mean(e * e))
        u[:-1] += L * e[1:]


def run(iterations: int, kernel=study) -> float:
    """Iterations per second of a hand-written study (after a compiling call)."""
    t = np.linspace(0.0, 1.0, 101)
    yd = np.sin(2 * np.pi * t / 2) ** 2
    out = np.empty((iterations + 1, 2))
    kernel(1, yd, 3.0, A, B, C, out)
    start = time.perf_counter()
    kernel(iterations, yd, 3.0, A, B, C, out)
    return (iterations + 1) / (time.perf_counter() - start)


if __name__ == "__main__":
    for kernel in (study, study_loops, study_matrices):
        print(f"{kernel.__name__}: {run(100_000, kernel):.0f} iterations/s")

"""The baseline: Delchev's experiment as a user would write it by hand with scipy.

solve_ivp (RK45, rtol 1e-8, atol 1e-10) on a plain-Python right-hand side: TT3000 plant with
Table 1's standard set and sign friction, computed-torque feedback (3) with the estimated set,
the feed-forward interpolated linearly between samples (np.interp), and the PD-P update (2)
with A^ on the previous trial and q'' from the dynamics. ilcbench is measured against it.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.integrate import solve_ivp

STANDARD = (0.65962, 0.15056, 0.14534, 0.1729, 0.1249, 0.0646, 0.0344)
ESTIMATED = (0.65553, 0.14718, 0.18478, 0.1729, 0.1249, 0.0813, 0.0551)


def inertia(q2, p):
    c = np.cos(q2)
    return np.array([[p[0] + 2 * p[1] * c, p[2] + p[1] * c], [p[2] + p[1] * c, p[2]]])


def bias(q, v, p):
    s = np.sin(q[1])
    return np.array([-p[1] * s * (2 * v[0] * v[1] + v[1] ** 2) + p[3] * v[0]
                     + p[5] * np.sign(v[0]),
                     p[1] * v[0] ** 2 * s + p[4] * v[1] + p[6] * np.sign(v[1])])


def reference(t):
    return (np.array([0.25 - 0.25 * np.cos(2 * t), 0.5 - 0.5 * np.cos(t)]),
            np.array([0.5 * np.sin(2 * t), 0.5 * np.sin(t)]),
            np.array([np.cos(2 * t), 0.5 * np.cos(t)]))


def make_rhs(ts, u, kp, kv):
    def rhs(t, x):
        q, v = x[:2], x[2:]
        qd, vd, ad = reference(t)
        uf = np.array([np.interp(t, ts, u[:, 0]), np.interp(t, ts, u[:, 1])])
        uc = inertia(q[1], ESTIMATED) @ (ad + kv * (vd - v) + kp * (qd - q)) + \
            bias(q, v, ESTIMATED)
        a = np.linalg.solve(inertia(q[1], STANDARD), uf + uc - bias(q, v, STANDARD))
        return np.concatenate([v, a])
    return rhs


def run(iterations=40, N=6283, T=2 * np.pi, kp=1.0, kv=8.0, lp=2.0, lv=8.0):
    """Delchev's learning loop; returns (e_max per iteration, simulation seconds)."""
    ts = np.arange(N + 1) * (T / N)
    qd, vd, ad = reference(ts)
    u = np.zeros((N + 1, 2))
    emax, sim = [], 0.0
    for _ in range(iterations + 1):
        t0 = time.perf_counter()
        rhs = make_rhs(ts, u, kp, kv)
        sol = solve_ivp(rhs, (0.0, ts[-1]), np.zeros(4), method="RK45", t_eval=ts, rtol=1e-8,
                        atol=1e-10)
        x = sol.y.T
        acc = np.array([rhs(t, xi)[2:] for t, xi in zip(ts, x, strict=True)])
        sim += time.perf_counter() - t0
        e = (qd.T - x[:, :2])
        emax.append(float(np.max(np.sqrt(np.sum(e**2, axis=1)))))
        w = (ad.T - acc) + lv * (vd.T - x[:, 2:]) + lp * e
        u = u + np.array([inertia(xi[1], ESTIMATED) @ wi for xi, wi in zip(x, w, strict=True)])
    return emax, sim

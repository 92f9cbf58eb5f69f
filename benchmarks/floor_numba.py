"""The practical floor: a minimal hand-written numba kernel of Delchev's experiment.

Same plant (TT3000, Table 1, sign friction), computed-torque feedback (3) with the estimated
set, feed-forward interpolated linearly between samples, classic RK4 at the sample step,
and the PD-P update (2) with A^ on the previous trial, written with nothing generic: what a
careful user would write for this one experiment. ilcbench's engine is measured against it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

STANDARD = np.array([0.65962, 0.15056, 0.14534, 0.1729, 0.1249, 0.0646, 0.0344])
ESTIMATED = np.array([0.65553, 0.14718, 0.18478, 0.1729, 0.1249, 0.0813, 0.0551])


@njit(cache=True, fastmath=False)
def _accel(q1, q2, v1, v2, u1, u2, p):
    c, s = math.cos(q2), math.sin(q2)
    a11, a12, a22 = p[0] + 2 * p[1] * c, p[2] + p[1] * c, p[2]
    h1 = -p[1] * s * (2 * v1 * v2 + v2 * v2) + p[3] * v1 + p[5] * np.sign(v1)
    h2 = p[1] * v1 * v1 * s + p[4] * v2 + p[6] * np.sign(v2)
    r1, r2 = u1 - h1, u2 - h2
    det = a11 * a22 - a12 * a12
    return (a22 * r1 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det


@njit(cache=True)
def _control(t, q1, q2, v1, v2, uf1, uf2, kp, kv, ph):
    qd1, qd2 = 0.25 - 0.25 * math.cos(2 * t), 0.5 - 0.5 * math.cos(t)
    vd1, vd2 = 0.5 * math.sin(2 * t), 0.5 * math.sin(t)
    ad1, ad2 = math.cos(2 * t), 0.5 * math.cos(t)
    w1 = ad1 + kv * (vd1 - v1) + kp * (qd1 - q1)
    w2 = ad2 + kv * (vd2 - v2) + kp * (qd2 - q2)
    c, s = math.cos(q2), math.sin(q2)
    a11, a12, a22 = ph[0] + 2 * ph[1] * c, ph[2] + ph[1] * c, ph[2]
    h1 = -ph[1] * s * (2 * v1 * v2 + v2 * v2) + ph[3] * v1 + ph[5] * np.sign(v1)
    h2 = ph[1] * v1 * v1 * s + ph[4] * v2 + ph[6] * np.sign(v2)
    return uf1 + a11 * w1 + a12 * w2 + h1, uf2 + a12 * w1 + a22 * w2 + h2


@njit(cache=True, inline="always")
def _step(t, h, s, uk, uk1, kp, kv, p, ph):
    """One RK4 step of :func:`trial` from state s = (q1, q2, v1, v2) at t with the
    feed-forward samples uk, uk1 (pairs) at its ends: (the state at t + h, the
    accelerations at t). ``trial`` keeps its own copy, unchanged since the floor was first
    measured (written with this step it runs 6 % slower)."""
    q1, q2, v1, v2 = s
    ua, ub = _control(t, q1, q2, v1, v2, uk[0], uk[1], kp, kv, ph)
    a1, a2 = _accel(q1, q2, v1, v2, ua, ub, p)
    um1, um2 = 0.5 * (uk[0] + uk1[0]), 0.5 * (uk[1] + uk1[1])
    k1 = (v1, v2, a1, a2)
    ua, ub = _control(t + h / 2, q1 + h / 2 * k1[0], q2 + h / 2 * k1[1],
                      v1 + h / 2 * k1[2], v2 + h / 2 * k1[3], um1, um2, kp, kv, ph)
    s1 = (q1 + h / 2 * k1[0], q2 + h / 2 * k1[1], v1 + h / 2 * k1[2], v2 + h / 2 * k1[3])
    k2 = (s1[2], s1[3]) + _accel(s1[0], s1[1], s1[2], s1[3], ua, ub, p)
    s2 = (q1 + h / 2 * k2[0], q2 + h / 2 * k2[1], v1 + h / 2 * k2[2], v2 + h / 2 * k2[3])
    ua, ub = _control(t + h / 2, s2[0], s2[1], s2[2], s2[3], um1, um2, kp, kv, ph)
    k3 = (s2[2], s2[3]) + _accel(s2[0], s2[1], s2[2], s2[3], ua, ub, p)
    s3 = (q1 + h * k3[0], q2 + h * k3[1], v1 + h * k3[2], v2 + h * k3[3])
    ua, ub = _control(t + h, s3[0], s3[1], s3[2], s3[3], uk1[0], uk1[1], kp, kv, ph)
    k4 = (s3[2], s3[3]) + _accel(s3[0], s3[1], s3[2], s3[3], ua, ub, p)
    return ((q1 + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
             q2 + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]),
             v1 + h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2]),
             v2 + h / 6 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])), (a1, a2))


@njit(cache=True)
def trial(u, h, kp, kv, p, ph, x, acc):
    """One trial: x (N+1, 4) states and acc (N+1, 2) accelerations at the samples."""
    n = u.shape[0] - 1
    q1 = q2 = v1 = v2 = 0.0
    for k in range(n + 1):
        t = k * h
        ua, ub = _control(t, q1, q2, v1, v2, u[k, 0], u[k, 1], kp, kv, ph)
        a1, a2 = _accel(q1, q2, v1, v2, ua, ub, p)
        x[k, 0], x[k, 1], x[k, 2], x[k, 3] = q1, q2, v1, v2
        acc[k, 0], acc[k, 1] = a1, a2
        if k == n:
            break
        um1, um2 = 0.5 * (u[k, 0] + u[k + 1, 0]), 0.5 * (u[k, 1] + u[k + 1, 1])
        k1 = (v1, v2, a1, a2)
        ua, ub = _control(t + h / 2, q1 + h / 2 * k1[0], q2 + h / 2 * k1[1],
                          v1 + h / 2 * k1[2], v2 + h / 2 * k1[3], um1, um2, kp, kv, ph)
        s1 = (q1 + h / 2 * k1[0], q2 + h / 2 * k1[1], v1 + h / 2 * k1[2], v2 + h / 2 * k1[3])
        k2 = (s1[2], s1[3]) + _accel(s1[0], s1[1], s1[2], s1[3], ua, ub, p)
        s2 = (q1 + h / 2 * k2[0], q2 + h / 2 * k2[1], v1 + h / 2 * k2[2], v2 + h / 2 * k2[3])
        ua, ub = _control(t + h / 2, s2[0], s2[1], s2[2], s2[3], um1, um2, kp, kv, ph)
        k3 = (s2[2], s2[3]) + _accel(s2[0], s2[1], s2[2], s2[3], ua, ub, p)
        s3 = (q1 + h * k3[0], q2 + h * k3[1], v1 + h * k3[2], v2 + h * k3[3])
        ua, ub = _control(t + h, s3[0], s3[1], s3[2], s3[3], u[k + 1, 0], u[k + 1, 1], kp, kv,
                          ph)
        k4 = (s3[2], s3[3]) + _accel(s3[0], s3[1], s3[2], s3[3], ua, ub, p)
        q1 += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        q2 += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        v1 += h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        v2 += h / 6 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])


@njit(cache=True)
def trial_batch(u, h, kp, kv, p, ph, x, acc):
    """``trial`` for B combinations at once, in lockstep (u (B, N+1, 2), kp and kv (B,), x
    and acc (B, N+1, .)): the steps of different combinations are independent, so the
    processor overlaps them. ``make bench`` measures what that is worth."""
    B, n = u.shape[0], u.shape[1] - 1
    s = np.zeros((B, 4))
    for k in range(n + 1):
        last = min(k + 1, n)     # at t = T the accelerations only (the step is dropped)
        for b in range(B):
            nxt, a = _step(k * h, h, (s[b, 0], s[b, 1], s[b, 2], s[b, 3]),
                           (u[b, k, 0], u[b, k, 1]), (u[b, last, 0], u[b, last, 1]), kp[b],
                           kv[b], p, ph)
            x[b, k, 0], x[b, k, 1], x[b, k, 2], x[b, k, 3] = s[b, 0], s[b, 1], s[b, 2], s[b, 3]
            acc[b, k, 0], acc[b, k, 1] = a
            s[b, 0], s[b, 1], s[b, 2], s[b, 3] = nxt


def reference(t):
    return (np.stack([0.25 - 0.25 * np.cos(2 * t), 0.5 - 0.5 * np.cos(t)], 1),
            np.stack([0.5 * np.sin(2 * t), 0.5 * np.sin(t)], 1),
            np.stack([np.cos(2 * t), 0.5 * np.cos(t)], 1))


def run(iterations=40, N=6283, T=2 * np.pi, kp=1.0, kv=8.0, lp=2.0, lv=8.0):
    """Delchev's learning loop; returns (e_max per iteration, simulation seconds)."""
    import time

    h = T / N
    t = np.arange(N + 1) * h
    qd, vd, ad = reference(t)
    u = np.zeros((N + 1, 2))
    x, acc = np.empty((N + 1, 4)), np.empty((N + 1, 2))
    emax, sim = [], 0.0
    for _ in range(iterations + 1):
        t0 = time.perf_counter()
        trial(u, h, kp, kv, STANDARD, ESTIMATED, x, acc)
        sim += time.perf_counter() - t0
        e = qd - x[:, :2]
        emax.append(float(np.max(np.sqrt(np.sum(e**2, axis=1)))))
        w = (ad - acc) + lv * (vd - x[:, 2:]) + lp * e
        c = np.cos(x[:, 1])
        a11, a12, a22 = ESTIMATED[0] + 2 * ESTIMATED[1] * c, ESTIMATED[2] + ESTIMATED[1] * c, \
            ESTIMATED[2]
        u = u + np.stack([a11 * w[:, 0] + a12 * w[:, 1], a12 * w[:, 0] + a22 * w[:, 1]], 1)
    return emax, sim


def batch_speedup(B=8, repeats=3, N=6283, T=2 * np.pi):
    """(seconds per trial one at a time, seconds per trial B in lockstep, whether the
    batched trajectories are the single ones bit for bit), the fastest of ``repeats``,
    for B combinations of the sweep's feedback gains and random feed-forwards."""
    import time

    h = T / N
    rng = np.random.default_rng(0)
    u = rng.normal(0.0, 0.01, (B, N + 1, 2))
    kp, kv = np.linspace(0.5, 4.0, B), np.linspace(1.0, 8.0, B)
    xb, ab = np.empty((B, N + 1, 4)), np.empty((B, N + 1, 2))
    x, a = np.empty((N + 1, 4)), np.empty((N + 1, 2))
    trial_batch(u, h, kp, kv, STANDARD, ESTIMATED, xb, ab)
    same = True
    for b in range(B):
        trial(u[b], h, kp[b], kv[b], STANDARD, ESTIMATED, x, a)
        same &= bool(np.array_equal(x, xb[b]) and np.array_equal(a, ab[b]))
    one, batched = np.inf, np.inf
    for _ in range(repeats):           # alternating, so that both see the same machine
        t0 = time.perf_counter()
        for b in range(B):
            trial(u[b], h, kp[b], kv[b], STANDARD, ESTIMATED, x, a)
        one = min(one, (time.perf_counter() - t0) / B)
        t0 = time.perf_counter()
        trial_batch(u, h, kp, kv, STANDARD, ESTIMATED, xb, ab)
        batched = min(batched, (time.perf_counter() - t0) / B)
    return one, batched, same

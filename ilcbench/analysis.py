"""Convergence conditions of the papers, evaluated for a spec's law on its plant.

* Wang 2000 (13)/(43), Wang 1998 (4), D-type: rho = max ||I - L M(x, t)|| with
  M = int_t^{t+Delta} g_x B dtau (anticipatory, sampled-data), h g_x B (one-step on an
  Euler-discretised plant: A(k+1) B(x, k)), g_x B (D-type), (1/h) int g_x B (eq. (35)),
  over the reference trajectory and a box of states around it. Verdict: rho < 1.
* Delchev 2012 (5)/(11): ||I - A^(z) A(z)^-1|| over z = cos q2 in [-1, 1] (his Fig. 4).
* Linear plants: the lifted error map e_{i+1} = (I - P Q) e_i, with Q probed from the law
  itself; spectral radius < 1 means asymptotic, largest singular value < 1 monotonic
  convergence (in the 2-norm over the trial).

The box is +-``box_position`` on position states and +-``box_rate`` on rate states.
"""

from __future__ import annotations

import numpy as np

RATE_LAWS_D = {"d_type": "L", "pd_type": "ld"}
SHIFT_LAWS = {"anticipatory", "sampled_data", "one_step", "numerical_d"}


def check(exp, box_position: float = 0.2, box_rate: float = 0.5, samples: int = 200) -> dict:
    plant, law = exp.plant, exp.law
    kind = law.kind
    if plant.kind == "linear":
        return lifted_check(exp)
    if kind == "model_based_pdp":
        return delchev_check(exp)
    if kind in SHIFT_LAWS or kind in RATE_LAWS_D:
        return shift_check(exp, box_position, box_rate, samples)
    return {"law": kind, "condition": None, "value": None, "verdict": "unknown",
            "note": "no sufficient condition of the papers applies to this law on a "
                    "nonlinear plant (Wang 2000 section 2.2 for P-type)"}


def _gxb(plant, x, p):
    return plant.output_jacobian(x, p) @ plant.input_gain(x, p)


def shift_check(exp, box_position, box_rate, samples) -> dict:
    plant, law, h = exp.plant, exp.law, exp.engine.h
    kind = law.kind
    N = exp.engine.N
    pd, vd, _ = exp.pd
    xd = np.array([plant.desired_state(pd[k], vd[k], plant.p_true) for k in range(N + 1)])
    n = plant.npos
    offsets = np.array(np.meshgrid(*[[-1.0, 0.0, 1.0]] * plant.nx)).reshape(plant.nx, -1).T
    half = np.array([box_position] * n + [box_rate] * (plant.nx - n))
    if kind in RATE_LAWS_D:
        gain_name, steps, name, eq = RATE_LAWS_D[kind], 0, "||I - L g_x B||", \
            "Arimoto / Heinzinger et al. 1992 (D-type)"
    else:
        gain_name, steps = "L", max(1, law.delta_steps if kind != "sampled_data" else 1)
        name = {"anticipatory": "||I - L int_t^{t+Delta} g_x B||",
                "sampled_data": "||I - L int_{kD}^{(k+1)D} g_x B||",
                "one_step": "||I - L(k) A(k+1) B(x,k)||",
                "numerical_d": "||I - (L/h) int_t^{t+Delta} g_x B||"}[kind]
        eq = {"anticipatory": "Wang 2000 (13)", "sampled_data": "Wang 2000 (43)",
              "one_step": "Wang 1998 (4)", "numerical_d": "Wang 2000 (35) via (13)"}[kind]
    from .laws.base import as_gain

    G = as_gain(getattr(law.spec.gains, gain_name), plant.nu, plant.ny, N + 1, gain_name)
    ks = np.unique(np.linspace(0, N - 1 if N > 1 else 0, min(samples, N)).astype(int))
    results = {}
    for label, p in (("true", plant.p_true), ("model", plant.p_model)):
        worst, where = -np.inf, None
        for k in ks:
            for off in offsets:
                x0 = xd[k] + off * half
                if kind in RATE_LAWS_D:
                    M = _gxb(plant, x0, p)
                elif kind == "one_step" or getattr(plant, "fixed_integrator", None):
                    M = h * _gxb(plant, x0, p)     # Euler: A(k+1) B(x, k) = g_x h B(x)
                else:  # trapezoid along the desired path over [t, t + Delta]
                    k2 = min(k + steps, N)
                    x1 = xd[k2] + off * half
                    M = 0.5 * (_gxb(plant, x0, p) + _gxb(plant, x1, p)) * steps * h
                    if kind == "numerical_d":
                        M = M / h
                rho = np.linalg.norm(np.eye(plant.nu) - G[k] @ M, 2)
                if rho > worst:
                    worst, where = rho, (float(exp.t[k]), x0.tolist())
        results[label] = (float(worst), where)
    value, (t_worst, x_worst) = results["true"]
    return {"law": kind, "condition": name, "equation": eq, "value": value,
            "model_value": results["model"][0],
            "worst": {"t": t_worst, "x": x_worst},
            "verdict": "satisfied" if value < 1 else "violated",
            "box": {"position": box_position, "rate": box_rate},
            "note": "value on the true parameter set; model_value is what a designer who "
                    "believes the model set computes"}


def delchev_curve(plant, points: int = 401):
    z = np.linspace(-1.0, 1.0, points)
    values = np.empty(points)
    for i, zi in enumerate(z):
        x = np.zeros(plant.nx)
        x[1] = np.arccos(zi)
        A = np.array(plant.inertia(x, plant.p_true)).reshape(2, 2)
        Ah = np.array(plant.inertia(x, plant.p_model)).reshape(2, 2)
        values[i] = np.linalg.norm(np.eye(2) - Ah @ np.linalg.inv(A), 2)
    return z, values


def delchev_check(exp) -> dict:
    z, values = delchev_curve(exp.plant)
    i = int(np.argmax(values))
    return {"law": exp.law.kind, "condition": "||I - A^(z) A(z)^-1||, z = cos q2",
            "equation": "Delchev 2012 (5)/(11)", "value": float(values[i]),
            "worst": {"z": float(z[i])}, "verdict": "satisfied" if values[i] < 1 else "violated",
            "curve": {"z": z.tolist(), "value": values.tolist()},
            "note": "independent of the learning and feedback gains (Delchev section 4)"}


def lifted_check(exp, max_size: int = 3000) -> dict:
    plant, law = exp.plant, exp.law
    N, h = exp.engine.N, exp.engine.h
    out = {"law": law.kind, "condition": "lifted I - P Q", "equation": "e_{i+1} = (I - PQ) e_i"}
    if getattr(law, "uses_rate", False) or law.kind not in SHIFT_LAWS | {"p_type"}:
        return out | {"value": None, "verdict": "unknown",
                      "note": "the lifted check covers laws that use the error samples only"}
    if N * plant.ny > max_size:
        return out | {"value": None, "verdict": "unknown",
                      "note": f"lifted system too large ({N * plant.ny} > {max_size})"}
    P = plant.lifted(N, h)
    Q = lifted_law(law, plant, N, h, exp.t)
    gamma = float(getattr(law.spec, "forgetting", 0.0) or 0.0)   # Wang (7)
    E = (1.0 - gamma) * np.eye(N * plant.ny) - P @ Q
    rho = float(np.max(np.abs(np.linalg.eigvals(E))))
    norm = float(np.linalg.norm(E, 2))
    verdict = "monotonic" if norm < 1 else ("asymptotic" if rho < 1 else "none")
    exact = plant.time == "discrete" or law.interpolation == "hold"
    return out | {"value": norm, "spectral_radius": rho, "norm": norm, "verdict": verdict,
                  "exact": exact, "note": "norm = largest singular value (monotonic in the "
                  "2-norm if < 1); spectral radius < 1: asymptotic convergence"
                  + ("" if exact else "; P uses a zero-order hold, the law interpolates "
                     "linearly, so this is an approximation")}


def lifted_law(law, plant, N: int, h: float, t) -> np.ndarray:
    """Q with du(0..N-1) = Q e(1..N), probed from the law's own update (it is linear in e)."""
    from .laws import Measured

    ny, nu = plant.ny, plant.nu
    Q = np.zeros((N * nu, N * ny))
    zeros_u = np.zeros((N + 1, nu))

    def response(e):
        m = Measured(t=t, h=h, e=e, edot=np.zeros_like(e), x=np.zeros((N + 1, plant.nx)))
        return law._update_impl(zeros_u, m)[0][:N].ravel()

    offset = response(np.zeros((N + 1, ny)))   # the gamma u_0 term of (7), if any
    for col in range(N * ny):
        e = np.zeros((N + 1, ny))
        e[1 + col // ny, col % ny] = 1.0
        Q[:, col] = response(e) - offset
    return Q

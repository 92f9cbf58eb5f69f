"""Parity with IterativeLearningControl2.jl (IL2): its published test cases (test/runtests.jl,
the double-mass servo under a series PID with a filtered derivative, sampled whole at 50 Hz,
the model with Jl = 1 and the actual plant with Jl = 1.5), reproduced as ilcbench specs.

IL2's lifted operator maps u_0..u_{N-1} to y_0..y_{N-1} with D on its diagonal (zero here);
ilcbench's maps u_0..u_{N-1} to y_1..y_N. For a strictly proper loop the two problems are the
same (IL2's last input reaches no output, like ilcbench's sample N), so the numbers agree to
round-off where the update is the same (norm-optimal, gradient, model-free). IL2's heuristic
law inverts a transfer function converted from state space in Julia; ilcbench inverts the
lifted model exactly, and the two agree to 4e-4 relative (IL2 checks 1e-2 absolute)."""

from __future__ import annotations

import numpy as np
import pytest

from ilcbench import api


def _double_mass(Jl, Jm=1.0, k=100.0, c0=1.0, c1=1.0, c2=1.0):
    """IL2's double_mass_model: force on the motor to motor position, as (num, den) in s."""
    import control

    A = [[0, 1, 0, 0], [-k / Jm, -(c1 + c0) / Jm, k / Jm, c1 / Jm], [0, 0, 0, 1],
         [k / Jl, c1 / Jl, -k / Jl, -(c1 + c2) / Jl]]
    g = control.ss2tf(control.ss(A, [[0], [1], [0], [0]], [[1, 0, 0, 0]], 0))
    return [float(x) for x in g.num[0][0]], [float(x) for x in g.den[0][0]]


FUNNYSIN = "sign(sin(t))*((abs(sin(t)) + 0.01)**0.2 - 0.01**0.2)"


def _spec(law, inject="input", reference=FUNNYSIN, actual=1.5, iterations=4):
    """IL2's problem: the actual plant has load inertia ``actual``, the model 1."""
    (n, d), (nm, dm) = _double_mass(actual), _double_mass(1.0)
    return {"name": "il2", "plant": {
        "kind": "transfer_function", "num": n, "den": d, "model_num": nm, "model_den": dm,
        "h": 0.02, "inject": inject, "loop": "continuous",
        # pid(10, 1, 1, form=:series) * tf(1, [0.02, 1]) = 10 (s + 1)^2 / (s (0.02 s + 1))
        "controller": {"num": [10.0, 20.0, 10.0], "den": [0.02, 1.0, 0.0]}},
        "reference": {"kind": "expression", "position": [reference]},
        "grid": {"T": 9.42, "N": 471},          # t = 0:0.02:3pi, 472 samples
        "law": law, "iterations": iterations, "stop": {"divergence": None}}


def _norms(law, **kw):
    res = api.simulate(_spec(law, **kw))
    return np.asarray(res.columns["norm_error"])


def _q(tau):
    """IL2's Q = c2d(tf(1, [tau, 1]), Ts), applied by lsim_zerophase."""
    return {"s": {"num": [1.0], "den": [tau, 1.0]}, "sampling": "zoh", "phase": "zero",
            "convention": "backward_forward", "ends": "none"}


CASES = {
    # IL2: OptimizationILC(rho=1e-5, lambda=1e-4), the ILC signal at the input
    "OptimizationILC": ({"kind": "norm_optimal", "form": "ql",
                         "weights": {"error": 1.0, "change": 1e-4, "input": 1e-5}}, {},
                        0.5615131021547797, 1e-12),
    "GradientILC(500)": ({"kind": "gradient", "beta": 500.0}, {"iterations": 9},
                         0.8851911872861579, 1e-12),
    "ModelFreeILC(1, 500)": ({"kind": "model_free_gradient", "beta": 500.0,
                              "probe_scale": 1.0}, {"iterations": 9}, 0.9347317369952786,
                             1e-12),
    # HeuristicILC(Q1, 0.5 inv(Gr), :ref) and HeuristicILC(Q3, 0.5 inv(tf(Gu)), :input)
    "HeuristicILC ref": ({"kind": "inverse_model", "alpha": 0.5, "filter": _q(0.05)},
                         {"inject": "reference"}, 0.6358364794186305, 5e-4),
    "HeuristicILC input": ({"kind": "inverse_model", "alpha": 0.5, "filter": _q(0.1)}, {},
                           1.416392979780404, 5e-4),
}


IL2_CONSTRAINED = {"kind": "constrained", "formulation": "il2", "step": 1.0,
                   "weights": {"error": 1000.0, "input": 0.001, "change": 0.0},
                   "bounds": {"input": 25.0, "output": 1.1}}


def test_published_constrained_value():
    """ConstrainedILC(Q = 1000, R = 0.001, |a| <= 25, |yh| <= 1.1, alpha = 1) on the hard
    step reference sign(sin t), model = plant: 4.4544077312015835 (IL2's test, solved there by
    Ipopt when it was written and by OSQP today)."""
    norms = _norms(IL2_CONSTRAINED, reference="sign(sin(t))", actual=1.0)
    assert np.all(np.diff(norms) < 0)
    assert norms[-1] == pytest.approx(4.4544077312015835, rel=1e-6)


@pytest.mark.parametrize("case", list(CASES))
def test_published_values(case):
    """IL2's final ||e|| and its monotone decrease, from ilcbench specs."""
    law, kw, published, rtol = CASES[case]
    norms = _norms(law, **kw)
    assert np.all(np.diff(norms) < 0)
    assert norms[-1] == pytest.approx(published, rel=rtol)


def test_the_conventions_matter():
    """The same first-order Q with scipy's default end handling is far from IL2's numbers:
    the convention is part of the design (docs/laws.md)."""
    law, kw, published, _ = CASES["HeuristicILC ref"]
    odd = {**law, "filter": {**law["filter"], "convention": "forward_backward", "ends": "odd"}}
    assert abs(_norms(odd, **kw)[-1] / published - 1) > 0.1


def test_loop_sampled_whole_differs_from_the_digital_loop():
    """loop: continuous (IL2's c2d(feedback(P*C))) against the digital loop: e0 differs."""
    law = {"kind": "one_step", "gains": {"L": 0.5}}
    whole = _spec(law, iterations=0)
    digital = _spec(law, iterations=0)
    digital["plant"]["loop"] = "digital"
    e_whole = api.simulate(whole).columns["norm_error"][0]
    e_digital = api.simulate(digital).columns["norm_error"][0]
    assert abs(e_whole / e_digital - 1) > 0.05
